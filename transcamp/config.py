"""Run configuration: the defaults of every key, YAML files, ``--set`` overrides and validation;
the model variants and the traits the stages ask of them.

A config is plain data (nested dicts of numbers, strings, booleans and lists): the defaults below,
updated by the preset the file names (``preset: orbit``, ``transcamp/configs/presets/*.yaml``), by a
YAML file (a path or a packaged name, ``transcamp/configs/*.yaml``), then by ``--set section.key=value``
overrides, then validated. Every other module reads its settings from the resolved config; none keeps
defaults of its own (``ModelConfig`` takes the model section's from here).
"""

from __future__ import annotations

import copy
import math
import os
import re
from pathlib import Path
from typing import Any

import yaml

from transcamp.errors import TransCampError, one_line

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PRESET_DIR = CONFIG_DIR / "presets"  # named settings that configs and capture specs name (``preset: orbit``)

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
    # what `transcamp localize` does without being told: refine (`transcamp map` sets it where refinement
    # beat the network's poses on its validation split; `localize --no-refine` overrides it)
    "localize": {"refine": False},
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


# --------------------------------------------------------------------------- variant traits


def needs_graph(variant: str) -> bool:
    """Whether a variant reads view graphs (every network but PoseNet; not retrieval)."""
    return variant not in SINGLE_IMAGE_VARIANTS


def uses_anchors(anchor: str, variant: str) -> bool:
    """Whether a network starts its poses from anchors: ``model.anchor`` set and a variant that
    reads view graphs (PoseNet regresses each image alone, so a config's anchors do not apply)."""
    return anchor != "none" and needs_graph(variant)


def window_size(cfg: dict) -> int:
    """Frames per window at test time: ``graph.window``, 1 for single-image variants."""
    return 1 if not needs_graph(cfg["model"]["variant"]) else int(cfg["graph"]["window"])


def check_correction(scale: float, threshold: float, scale_key: str, threshold_key: str,
                     regressed: bool = False) -> None:
    """The ranges of ``correction_scale`` and ``correction_threshold``, the error naming the key
    they came from (a config's, or ``eval``/``localize``'s option); ``regressed``: the model
    regresses its centre (``anchor_translation: regressed``), so a threshold has nothing to act on."""
    check_model_value("correction_scale", scale, scale_key)
    check_model_value("correction_threshold", threshold, threshold_key)
    if regressed and threshold > 0.0:
        raise TransCampError(f"{threshold_key} needs model.anchor_translation: start (it thresholds the size of the "
                             "start's shift; a model that regresses its centre has no start)")


class RunSettings:
    """What a trained run's config says about prediction, for any object with the run's
    ``config`` and ``variant`` (``runs.Run``, and ``exported.ExportedRun`` without torch)."""

    config: dict
    variant: str

    @property
    def window_size(self) -> int:
        return window_size(self.config)

    @property
    def skip(self) -> int:
        return int(self.config["graph"]["skip"])

    @property
    def unordered(self) -> bool:
        return bool(self.config["graph"].get("unordered", False))

    @property
    def uses_graph(self) -> bool:
        return needs_graph(self.variant)


def trains_backbone(backbone_cfg: dict) -> bool:
    """Whether a backbone section fine-tunes (``freeze`` partial or none)."""
    return backbone_cfg.get("freeze", "all") != "all"


def fine_tunes(cfg: dict) -> bool:
    """Whether the run trains (part of) its backbone: images go through the model, not cached features."""
    return trains_backbone(cfg["backbone"]) and cfg["model"]["variant"] != "retrieval"


def data_sections(cfg: dict) -> list[dict]:
    """The ``data`` section as a list (a config may train on several datasets at once)."""
    return cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]


def cache_root(cfg: dict) -> Path:
    """Where the caches go: ``cache.dir``, else ``$TRANSCAMP_CACHE``, else ``~/.cache/transcamp`` (shared by runs)."""
    if cfg.get("cache", {}).get("dir"):
        return Path(cfg["cache"]["dir"]).expanduser()
    if os.environ.get("TRANSCAMP_CACHE"):
        return Path(os.environ["TRANSCAMP_CACHE"]).expanduser()
    return Path.home() / ".cache" / "transcamp"


# --------------------------------------------------------------------------- loading

def _merge(base: dict, update: dict, where: str, free_form: bool = False) -> dict:
    """Deep-merge ``update`` into a copy of ``base``; unknown keys are errors naming ``where``."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if key not in base and not free_form:
            known = ", ".join(sorted(base))
            raise TransCampError(f"{where}: unknown config key {key!r} (known: {known})")
        if isinstance(base.get(key), dict) and key != "data":
            if not isinstance(value, dict):
                raise TransCampError(f"{where}: {key!r} must be a mapping, got {value!r}")
            out[key] = _merge(base[key], value, f"{where}: {key}", free_form=free_form or key == "model")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _merge_data(value: Any, where: str) -> dict | list[dict]:
    """``data`` as one section or a list of sections, each completed with the defaults."""
    items = value if isinstance(value, list) else [value]
    if not items:
        raise TransCampError(f"{where}: data: the list of datasets is empty")
    out = []
    for i, item in enumerate(items):
        label = f"{where}: data" + (f"[{i}]" if isinstance(value, list) else "")
        if not isinstance(item, dict):
            raise TransCampError(f"{label} must be a mapping (format, root, scene, split_every, holdout_every)")
        out.append(_merge(DEFAULTS["data"], item, label))
    return out if isinstance(value, list) else out[0]


_SCI = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")


def _numbers(node: Any) -> Any:
    """YAML 1.1 reads ``1e-3`` as a string: turn such strings into floats (all sections but data)."""
    if isinstance(node, dict):
        return {k: (v if k == "data" else _numbers(v)) for k, v in node.items()}
    if isinstance(node, list):
        return [_numbers(v) for v in node]
    if isinstance(node, str) and _SCI.match(node.strip()):
        return float(node)
    return node


def find_config(spec: str | Path) -> Path:
    """A config file: a path, or the name of a packaged config (``synth`` / ``synth.yaml``)."""
    path = Path(spec)
    if path.is_file():
        return path
    name = path.name if path.suffix in (".yaml", ".yml") else f"{path.name}.yaml"
    packaged = CONFIG_DIR / name
    if packaged.is_file() and (len(path.parts) == 1):
        return packaged
    avail = ", ".join(sorted(p.name for p in CONFIG_DIR.glob("*.yaml")))
    raise TransCampError(f"--config: no such file {spec!r} (packaged configs: {avail})")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TransCampError(f"{path}: invalid YAML: {one_line(exc)}") from None
    except OSError as exc:
        raise TransCampError(f"{path}: cannot read: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise TransCampError(f"{path}: a config must be a mapping of sections")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=c`` -> (["a", "b"], value parsed as YAML: numbers, booleans, null, lists)."""
    if "=" not in text:
        raise TransCampError(f"--set {text!r}: expected KEY=VALUE, e.g. --set train.steps=100")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".")]
    if not key.strip() or any(not p for p in parts):
        raise TransCampError(f"--set {text!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise TransCampError(f"--set {text!r}: cannot parse value: {one_line(exc)}") from None
    if isinstance(value, str) and (value.lower() in ("nan", "inf", "-inf") or _SCI.match(value.strip())):
        value = float(value)
    return parts, value


def apply_override(cfg: dict, text: str) -> dict:
    """Set one ``a.b=c`` override in ``cfg`` (checked against the known keys)."""
    parts, value = parse_override(text)
    cfg = copy.deepcopy(cfg)
    node: Any = cfg
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        path = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise TransCampError(f"--set {text}: {path}: index out of range (data has {len(node)} entries)")
            key: Any = int(part)
        else:
            key = part
            free = depth >= 1 and parts[0] == "model"
            if key not in node and not free:
                known = ", ".join(sorted(str(k) for k in node))
                raise TransCampError(f"--set {text}: unknown config key {path!r} (known here: {known})")
        if last:
            if isinstance(node.get(key) if isinstance(node, dict) else None, dict) and not isinstance(value, dict) \
                    and not (parts[0] == "data" and depth == 0):
                raise TransCampError(f"--set {text}: {path!r} is a section; set one of its keys "
                                     f"({path}.KEY=VALUE)")
            node[key] = value
        else:
            if not isinstance(node[key], (dict, list)):
                raise TransCampError(f"--set {text}: {path!r} is a value, not a section")
            node = node[key]
    return cfg


def preset_names() -> list[str]:
    """The packaged presets (``transcamp/configs/presets/*.yaml``)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def load_preset(name: Any, where: str = "preset") -> dict:
    """A preset's settings: sections as in a config, without ``data`` (a preset fits any capture)."""
    path = PRESET_DIR / f"{name}.yaml"
    if not isinstance(name, str) or not name or "/" in name or not path.is_file():
        raise TransCampError(f"{where}: unknown preset {name!r} (one of {', '.join(preset_names())})")
    values = _read_yaml(path)
    for key in ("data", "preset"):
        if key in values:
            raise TransCampError(f"{path}: a preset holds settings for any capture, not {key!r}")
    return values


def load_config(spec: str | Path | dict | None = None, overrides: list[str] = (), preset: str | None = None) -> dict:
    """Defaults <- preset <- YAML file (path or packaged name) <- ``--set`` overrides, then validated.

    The preset is the file's ``preset: NAME``, replaced by ``preset`` (a capture spec's) and by
    ``--set preset=NAME``; its settings lie under the file's own, so a file refines its preset.
    """
    cfg = copy.deepcopy(DEFAULTS)
    where = "config"
    if isinstance(spec, dict):
        user = dict(spec)
    elif spec is not None:
        path = find_config(spec)
        where = str(path)
        user = _read_yaml(path)
    else:
        user = {}
    name, name_where = user.pop("preset", None), f"{where}: preset"
    if preset is not None:
        name, name_where = preset, "preset"
    sets = []
    for text in overrides:
        if text.split("=", 1)[0].strip() == "preset":
            name, name_where = parse_override(text)[1], f"--set {text}"
        else:
            sets.append(text)
    if name is not None:
        cfg = _merge(cfg, load_preset(name, name_where), f"preset {name}")
    data = user.get("data")
    cfg = _merge(cfg, {k: v for k, v in user.items() if k != "data"}, where)
    if data is not None:
        cfg["data"] = _merge_data(data, where)
    origins = {}
    for text in sets:
        cfg = apply_override(cfg, text)
        origins[text.split("=", 1)[0].strip()] = f"--set {text}"
    if isinstance(cfg["data"], list):
        cfg["data"] = _merge_data(cfg["data"], where)
    cfg = _numbers(cfg)
    validate_config(cfg, where, origins)
    return cfg


def validate_config(cfg: dict, where: str = "config", origins: dict[str, str] | None = None) -> None:
    """Types and ranges of the keys that training relies on.

    ``origins`` maps a dotted key to the ``--set`` that gave its value, so that an error names the
    override rather than the file.
    """
    origins = origins or {}

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            source = origins.get(key.replace("data[0]", "data"), origins.get(key, where))
            raise TransCampError(f"{source}: {key}: {msg}")

    def number(key: str, value, positive: bool = False, integer: bool = False) -> None:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if integer:
            ok = ok and float(value).is_integer()
        need(ok and (not positive or value > 0), key,
             f"expected a {'positive ' if positive else ''}{'integer' if integer else 'number'}, got {value!r}")

    for i, d in enumerate(cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]):
        need(isinstance(d.get("format"), str), f"data[{i}].format", "a dataset format is required")
        for key in ("split_every", "holdout_every"):
            if d.get(key) is not None:
                need(isinstance(d[key], int) and not isinstance(d[key], bool) and d[key] >= 2, f"data[{i}].{key}",
                     f"expected an integer >= 2, got {d[key]!r}")
        for key in ("test_sequences", "holdout_sequences"):
            if d.get(key) is not None:
                need(isinstance(d[key], list) and all(isinstance(n, str) for n in d[key]), f"data[{i}].{key}",
                     f"expected a list of sequence names, got {d[key]!r}")
        need(d.get("root") is not None, f"data[{i}].root",
             "the dataset root is required (set it in the config or with --set data.root=PATH)")
    for key, value in cfg["model"].items():
        try:
            check_model_value(key, value)
        except TransCampError as exc:
            raise TransCampError(f"{origins.get(f'model.{key}', where)}: {exc}") from None
    need(cfg["optim"]["name"] in OPTIMIZERS, "optim.name",
         f"unknown optimizer {cfg['optim']['name']!r} (one of {', '.join(OPTIMIZERS)})")
    for key in ("lr_start", "lr_end"):
        number(f"optim.{key}", cfg["optim"][key], positive=True)
    for key in ("steps", "batch", "eval_every", "checkpoint_every", "log_every"):
        number(f"train.{key}", cfg["train"][key], positive=True, integer=True)
    number("train.seed", cfg["train"]["seed"], integer=True)
    number("train.reverse_windows", cfg["train"]["reverse_windows"])
    need(0 <= cfg["train"]["reverse_windows"] <= 1, "train.reverse_windows", "must be a probability in [0, 1]")
    if cfg["train"]["ema"] is not None:
        number("train.ema", cfg["train"]["ema"])
        need(0 < cfg["train"]["ema"] < 1, "train.ema", f"the EMA decay must be in (0, 1), got {cfg['train']['ema']!r}")
    for key in ("window", "skip"):
        number(f"graph.{key}", cfg["graph"][key], positive=True, integer=True)
    number("train.anchor_topk", cfg["train"]["anchor_topk"], positive=True, integer=True)
    number("train.anchor_exclude", cfg["train"]["anchor_exclude"], integer=True)
    need(cfg["train"]["anchor_exclude"] >= 0, "train.anchor_exclude", "must be >= 0")
    number("backbone.augment_copies", cfg["backbone"]["augment_copies"], integer=True)
    need(cfg["backbone"]["freeze"] in FREEZE_MODES, "backbone.freeze",
         f"unknown freeze mode {cfg['backbone']['freeze']!r} (one of {', '.join(FREEZE_MODES)})")
    number("backbone.lr_scale", cfg["backbone"]["lr_scale"], positive=True)
    need(cfg["backbone"]["augment_copies"] >= 0, "backbone.augment_copies", "must be >= 0")
    number("backbone.augment_crop", cfg["backbone"]["augment_crop"])
    need(0 <= cfg["backbone"]["augment_crop"] < 0.5, "backbone.augment_crop", "must be in [0, 0.5)")
    need(cfg["train"]["device"] in ("auto", "cpu", "cuda") or str(cfg["train"]["device"]).startswith("cuda:"),
         "train.device", f"expected auto, cpu or cuda, got {cfg['train']['device']!r}")
    need(cfg["train"]["amp_dtype"] in ("bfloat16", "float16"), "train.amp_dtype", "bfloat16 or float16")
    for key in ("alpha", "alpha_t", "beta", "beta_t"):
        number(f"loss.{key}", cfg["loss"][key])
    for section, key in BOOLEAN_KEYS:
        value = cfg[section][key]
        need(isinstance(value, bool), f"{section}.{key}", f"expected true or false, got {value!r}")
    for key in ("max_keypoints", "min_inliers", "corr_per_edge"):
        number(f"graph.{key}", cfg["graph"][key], positive=True, integer=True)
    for key in ("long_side", "n_ref", "neighbours"):
        if cfg["graph"][key] is not None:
            number(f"graph.{key}", cfg["graph"][key], positive=key != "neighbours", integer=True)
    for key in ("ratio", "threshold"):
        number(f"graph.{key}", cfg["graph"][key], positive=True)
    for section, key in (("train", "threads"), ("backbone", "threads"), ("graph", "workers")):
        if cfg[section][key] is not None:
            number(f"{section}.{key}", cfg[section][key], positive=True, integer=True)
    if cfg["train"]["loader_workers"] is not None:
        number("train.loader_workers", cfg["train"]["loader_workers"], integer=True)
        need(cfg["train"]["loader_workers"] >= 0, "train.loader_workers", "must be >= 0")
    need(cfg["graph"]["features"] in FEATURE_METHODS, "graph.features",
         f"unknown feature method {cfg['graph']['features']!r} (one of {', '.join(FEATURE_METHODS)})")
    need(cfg["graph"]["ransac"] in TWO_VIEW_ESTIMATORS, "graph.ransac",
         f"unknown two-view estimator {cfg['graph']['ransac']!r} (one of {', '.join(TWO_VIEW_ESTIMATORS)})")
    need(cfg["backbone"]["runtime"] in BACKBONE_RUNTIMES, "backbone.runtime",
         f"unknown runtime {cfg['backbone']['runtime']!r} (one of {', '.join(BACKBONE_RUNTIMES)})")
    ref = cfg["refine"]
    for key in ("map_neighbours", "min_track", "views", "min_inliers", "window_min_inliers", "window_iterations",
                "ransac_iterations", "reselect"):
        number(f"refine.{key}", ref[key], positive=key not in ("window_iterations", "reselect"), integer=True)
    for key in ("map_view_angle", "map_max_error", "view_angle", "threshold", "max_shift_extent", "max_rotation_deg",
                "window_max_change"):
        number(f"refine.{key}", ref[key], positive=True)
    for key in ("min_parallax_deg", "min_inlier_ratio", "seed"):
        number(f"refine.{key}", ref[key])
    need(ref["reselect"] >= 0, "refine.reselect", f"expected an integer >= 0, got {ref['reselect']!r}")
    need(ref["min_track"] >= 2, "refine.min_track", "a map point needs at least 2 observations")
    need(0 <= ref["min_inlier_ratio"] <= 1, "refine.min_inlier_ratio", "must be in [0, 1]")
    if ref["max_shift"] is not None:
        number("refine.max_shift", ref["max_shift"], positive=True)
    for key in ("window", "verify", "neighbour_views", "retrieval_fallback"):
        need(isinstance(ref[key], bool), f"refine.{key}", f"expected true or false, got {ref[key]!r}")
    need(ref["window_adjust"] in ("rescued", "all", "none"), "refine.window_adjust",
         f"expected rescued, all or none, got {ref['window_adjust']!r}")
    for key, value in cfg["confidence"].items():
        need(key in CONFIDENCE_CHECKS, f"confidence.{key}", f"unknown key (known: {', '.join(CONFIDENCE_CHECKS)})")
        test, valid = CONFIDENCE_CHECKS[key]
        need(test(value), f"confidence.{key}", f"expected {valid}, got {value!r}")

