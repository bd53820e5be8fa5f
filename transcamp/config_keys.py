"""Every config key's default (:data:`DEFAULTS`) and its check: the schema that ``config`` loads,
merges and validates against, and the variants and option names the keys take.

One default and one check per key: ``config.validate_config`` applies the checks, and
``model.network.ModelConfig`` takes the model section's defaults and checks from here.
"""

from __future__ import annotations

import math
from typing import Any

from transcamp.errors import TransCampError

# The network variants (paper Table 4 and the PoseNet floor) and the retrieval baseline.
NETWORK_VARIANTS = ("transcamp", "no-mpnn", "graph", "temporal", "posenet")
ANCHORS_OFF = ("model.anchor=none", "model.anchor_geometry=false", "model.anchor_triangulate=0")
"""``--set`` overrides that turn a config's anchors off (an anchor bank holds one scene's training frames)."""
VARIANTS = NETWORK_VARIANTS + ("retrieval",)
# Variants that regress each image alone: no view graph, windows of one frame.
SINGLE_IMAGE_VARIANTS = ("posenet", "retrieval")
OPTIMIZERS = ("sgd", "adam", "adamw")
FREEZE_MODES = ("all", "partial", "none")
# where a frozen backbone runs on the CPU (transcamp.model.runtime; docs/usage.md, "Speed")
BACKBONE_RUNTIMES = ("auto", "torch", "onnxruntime", "openvino")
FEATURE_METHODS = ("sift", "orb")  # graph.features (graph/features.py)
TWO_VIEW_ESTIMATORS = ("lo-ransac", "magsac", "ransac")  # graph.ransac (graph/matching.py's RANSAC_METHODS)

DEFAULTS: dict[str, Any] = {
    "data": {
        "format": "7scenes",
        "root": None,
        "scene": None,
        "split_every": None,
        "holdout_every": None,
        "test_sequences": None,
        "holdout_sequences": None,  # validation: these training sequences are the "test" split
    },
    "cache": {"dir": None},
    # what `transcamp localize` (and eval, serve) do without being told: refine (`transcamp map` sets it where
    # refinement beat the network's poses on its validation split; `localize --no-refine` overrides it), and
    # the query windows' skip (null: graph.skip; 1 where graph.skip spaces the training windows as consecutive
    # query frames are spaced, as `transcamp map` and the every-k-th configs do; localize --skip overrides it)
    "localize": {"refine": False, "skip": None},
    "backbone": {
        "name": "efficientnet_lite0",
        "weights": "imagenet",
        "short_side": 256,
        "batch_size": 16,
        "augment_copies": 0,
        "augment_crop": 0.0,        # augmented copies also zoom in by up to this share of each side
        "freeze": "all",
        "lr_scale": 1.0,
        "train_bn": False,
        "runtime": "auto",          # frozen backbone on the CPU: auto, torch, onnxruntime or openvino
        "threads": None,            # threads of the frozen backbone (null: the usable cores)
    },
    "graph": {
        "window": 8,
        "skip": 1,
        "unordered": False,
        "pairs": "temporal",
        "neighbours": None,
        "retrieval_pairs": 0,
        "features": "sift",
        "max_keypoints": 1024,
        "long_side": 640,
        "ratio": 0.8,
        "min_inliers": 15,
        "ransac": "lo-ransac",      # OpenCV USAC_DEFAULT; magsac / ransac (docs/viewgraph.md, "Estimator")
        "threshold": 2.0,           # [px at the matching resolution]; lo-ransac at 1 px fits degenerate E on some pairs
        "use_intrinsics": True,
        "two_view": False,
        "corr_per_edge": 32,
        "n_ref": None,
        "workers": None,            # processes for features and matching in prepare (null: the usable cores)
    },
    # the network (model.network.ModelConfig takes its defaults from here; MODEL_CHECKS checks each key)
    "model": {
        "variant": "transcamp",
        "hidden_dim": 256,
        "heads": 4,
        "mpnn_layers": 2,
        "graph_layers": 2,
        "temporal_layers": 2,
        "attention_scope": "edges",     # edges | global
        "use_corr": True,               # correspondence statistics in the MPNN messages
        "use_fmap": False,              # also sample backbone feature maps at keypoints (images)
        "norm": "layer",                # layer | batch (graph transformer)
        "ffn_mult": 2,
        "dropout": 0.0,                 # the paper trains without dropout
        "edge_head": "edge",            # edge | nodes (forced nodes without graph layers)
        "input_norm": "none",           # none | l2: image features scaled to length sqrt(C) first
        "anchor": "none",               # none | retrieval: pose parts start at retrieved training poses
        "anchor_votes": 1,              # prediction: average over the anchors of the k nearest training frames
        "anchor_frame": "camera",       # camera | world: the frame of the regressed correction
        "anchor_geometry": False,       # two-view geometry of each (anchor, node) pair as input
        "anchor_triangulate": 0,        # >= 2: centre starts where the rays from the k nearest anchors meet
        "anchor_ray_sigma_deg": 0.0,    # > 0: that meeting point robust to wrong rays (Cauchy scale, degrees)
        "anchor_ray_weights": "fixed",  # fixed | learned: the graph weights each anchor's ray of that meeting point
        "anchor_translation": "start",  # start | regressed: the centre corrects the start, or is regressed
        "correction_scale": 1.0,        # anchored prediction: p + s * correction (prediction only)
        "correction_threshold": 0.0,    # anchored prediction: corrections soft-thresholded by their shift
        "correction_gate": "none",      # none | learned: each node gates its correction, start + g * correction
    },
    "loss": {
        "alpha": 1.0,
        "alpha_t": 1.0,
        "beta": 1.0,
        "beta_t": 1.0,
        "rho": "huber",
        "rot_distance": "geodesic",
        "edge_supervision": "consistency",
        "huber_delta": 1.0,
    },
    "optim": {
        "name": "sgd",
        "lr_start": 1.0e-3,
        "lr_end": 1.0e-5,
        "momentum": 0.9,
        "nesterov": False,
        "weight_decay": 0.0,
        "grad_clip": None,
        # the learned ray weights' (model.anchor_ray_weights) learning rate over the rest's: at 1 they stayed
        # near 1 on roof's validation split (0.198 su against 0.063 at 10; BENCHMARKS.md, "Learned ray weights")
        "ray_lr_scale": 10.0,
    },
    "train": {
        "steps": 2000,
        "batch": 8,
        "windows_per_epoch": None,
        "eval_every": 500,
        "checkpoint_every": 500,
        "log_every": 10,
        "seed": 0,
        "amp": False,               # mixed precision on CUDA (on the CPU only with amp_cpu)
        "amp_cpu": False,           # also autocast on the CPU (bfloat16): measured up to 10x slower there
        "amp_dtype": "bfloat16",
        "device": "auto",
        "threads": 1,               # PyTorch threads of the network (training, eval, localize); null: PyTorch's
        "loader_workers": None,     # processes building training batches (null: 1 when fine-tuning on >= 2 cores)
        "ema": None,                # decay of an exponential moving average of the weights (null: none)
        "reverse_windows": 0.0,     # probability that a training window is given in reverse time order
        "anchor_topk": 8,           # model.anchor: a training node's anchor is drawn from its topk candidates ...
        "anchor_exclude": 5,        # ... leaving out the frames of its own walk this many positions around it
    },
    # geometric refinement of predicted poses against a map of the training views (docs/refine.md);
    # pixel thresholds are in feature-image pixels (graph.long_side)
    "refine": {
        "map_neighbours": 6,        # training views each training view is matched with for the map (by pose)
        "map_view_angle": 60.0,     # max angle [deg] between optical axes of map pairs and query views
        "map_max_error": 4.0,       # max reprojection error [px] of a map observation
        "min_parallax_deg": 1.0,    # min triangulation angle of a map point
        "min_track": 2,             # min observations of a map point
        "views": 4,                 # training views matched with each query (nearest to its prior pose)
        "view_angle": 60.0,         # max angle [deg] between the prior's optical axis and a view's
        "verify": False,            # epipolar check of each query-view match before PnP (LO-RANSAC verifies anyway)
        "threshold": 4.0,           # LO-RANSAC reprojection threshold [px]
        "min_inliers": 30,          # accept a pose with at least this many 2D-3D inliers ...
        "min_inlier_ratio": 0.2,    # ... and this share of the 2D-3D matches
        "max_shift": None,          # ... and its centre at most this far from the prior (world units) ...
        "max_shift_extent": 0.25,   # ... default: this share of the training cameras' extent (diagonal)
        "max_rotation_deg": 45.0,   # ... and its rotation at most this far from the prior
        "reselect": 2,              # rounds of choosing the views again around an accepted pose (0: off)
        "retrieval_fallback": True, # a frame rejected from its prior is tried from its nearest training image
        "window": True,             # joint refinement of each prediction window
        "neighbour_views": True,    # in a window, retry a rejected frame from views around a localized neighbour
        "window_adjust": "rescued", # frames the window adjustment moves: rescued, all or none
        "window_min_inliers": 15,   # 2D-3D inliers (own + via neighbours) to rescue a frame in its window
        "window_iterations": 5,     # Levenberg-Marquardt iterations of the window adjustment
        "window_max_change": 3.0,   # max change [px, median reprojection] the window adjustment may cost a frame
        "ransac_iterations": 10000,
        "seed": 0,
    },
    # the per-frame confidence of a pose (transcamp/confidence.py): ``ok`` when a refined pose has at least
    # min_inliers PnP inliers at min_inlier_ratio of its 2D-3D matches (a frame the refinement rejected, path
    # prior, never), or an unrefined pose min_window_matches verified matches with its window; `transcamp map`
    # chooses the three on its validation split, holding the frames passed to `precision` within the level
    # defaults: chosen on the pooled validation splits of fox, kitti_seq1, roof and bird (BENCHMARKS.md, "Confidence")
    "confidence": {
        "min_inliers": 40,
        "min_inlier_ratio": 0.5,
        "min_window_matches": 500,
        "translation": None,        # level [world units]; null: the median distance of a training frame to its nearest
        "rotation_deg": 5.0,        # ... and this rotation
        "precision": 0.95,          # share of passed validation frames within the level
    },
}


DATA_KEYS = set(DEFAULTS["data"])

BOOLEAN_KEYS = (("backbone", "train_bn"), ("graph", "unordered"), ("graph", "use_intrinsics"), ("graph", "two_view"),
                ("optim", "nesterov"), ("train", "amp"), ("train", "amp_cpu"),
                ("localize", "refine"))


def _integer(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _number(value: Any, low: float = 0.0, high: float = math.inf, open_high: bool = False) -> bool:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and low <= value <= high
    return ok and not (open_high and value == high)


def _one_of(*options: str) -> tuple:
    return (lambda value: value in options), f"one of {', '.join(options)}"


def _flag() -> tuple:
    return (lambda value: isinstance(value, bool)), "true or false"


# one check per key of the model section: (test, what a valid value is); ModelConfig applies the same
MODEL_CHECKS: dict[str, tuple] = {
    "variant": _one_of(*VARIANTS),
    "hidden_dim": (lambda v: _integer(v, 2) and v % 2 == 0, "an even integer >= 2"),
    "heads": (lambda v: _integer(v, 1), "an integer >= 1"),
    "mpnn_layers": (_integer, "an integer >= 0"),
    "graph_layers": (_integer, "an integer >= 0"),
    "temporal_layers": (_integer, "an integer >= 0"),
    "attention_scope": _one_of("edges", "global"),
    "use_corr": _flag(),
    "use_fmap": _flag(),
    "norm": _one_of("layer", "batch"),
    "ffn_mult": (lambda v: _integer(v, 1), "an integer >= 1"),
    "dropout": (lambda v: _number(v, 0.0, 1.0, open_high=True), "a number in [0, 1)"),
    "edge_head": _one_of("edge", "nodes"),
    "input_norm": _one_of("none", "l2"),
    "anchor": _one_of("none", "retrieval"),
    "anchor_votes": (lambda v: _integer(v, 1), "an integer >= 1"),
    "anchor_frame": _one_of("camera", "world"),
    "anchor_geometry": _flag(),
    "anchor_triangulate": (lambda v: _integer(v) and v != 1, "0 (off) or an integer >= 2 anchors"),
    "anchor_ray_sigma_deg": (_number, "a number >= 0 (0: plain least squares)"),
    "anchor_translation": _one_of("start", "regressed"),
    "correction_scale": (lambda v: _number(v, 0.0, 1.0),
                         "in [0, 1] (0: the anchors' start alone, 1: the correction as trained)"),
    "correction_threshold": (_number, ">= 0 (normalised translation units; 0: off)"),
    "correction_gate": _one_of("none", "learned"),
    "anchor_ray_weights": _one_of("fixed", "learned"),
}
assert set(MODEL_CHECKS) == set(DEFAULTS["model"])
# one check per key of the confidence section: (test, what a valid value is)
CONFIDENCE_CHECKS: dict[str, tuple] = {
    "min_inliers": (_integer, "an integer >= 0"),
    "min_inlier_ratio": (lambda v: _number(v, 0.0, 1.0), "a number in [0, 1]"),
    "min_window_matches": (_integer, "an integer >= 0"),
    "translation": (lambda v: v is None or (_number(v) and v > 0), "null or a number > 0"),
    "rotation_deg": (lambda v: _number(v) and v > 0, "a number > 0"),
    "precision": (lambda v: _number(v, 0.0, 1.0), "a number in [0, 1]"),
}
assert set(CONFIDENCE_CHECKS) == set(DEFAULTS["confidence"])
# ModelConfig's backbone fields: set in the backbone section, never in the model section
BACKBONE_MODEL_KEYS = ("backbone", "backbone_weights", "freeze", "train_bn", "feature_dim")


def check_model_value(key: str, value: Any, name: str | None = None) -> None:
    """The check of one model key (:data:`MODEL_CHECKS`); the error names ``name`` (default ``model.KEY``)."""
    name = name or f"model.{key}"
    if key not in MODEL_CHECKS:
        if key in BACKBONE_MODEL_KEYS:
            raise TransCampError(f"{name}: the backbone is set in the backbone section (backbone.name, "
                                 "backbone.weights, backbone.freeze)")
        raise TransCampError(f"unknown config key {name!r} (known: {', '.join(sorted(MODEL_CHECKS))})")
    test, valid = MODEL_CHECKS[key]
    if not test(value):
        unknown = f"unknown {key} {value!r}: " if valid.startswith("one of") else ""
        raise TransCampError(f"{unknown}{name} must be {valid}, got {value!r}")
