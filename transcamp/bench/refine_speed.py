"""The ``refine`` stage of `transcamp bench speed`: what geometric refinement adds per query frame.

On a capture (a packaged spec name such as ``fox``, or a spec file; ``bench/captures.py``) with
the capture's own graph and refine settings, as ``eval --refine`` would run it:

1. ``prepare``: features and matches of the training split (the graph cache), timed;
2. ``map``: the map of the training views (``refine.build_map``), timed — both are one-time
   costs per dataset, cached like ``prepare --map`` caches them;
3. ``query_features``: features of the test frames and the matches of their test-time windows —
   what the graph variants pay anyway, reported but not counted as refinement;
4. ``refine``: :func:`~transcamp.refine.pipeline.refine_predictions` of the test frames from
   priors that are the ground truth moved by ``prior_m`` (per axis, in metres, scaled to scene
   units like the field's recall levels) and rotated by ``prior_deg`` — a regressor's error
   level without needing a trained run. Timed ``repeats`` times (the map and the query features
   are in memory and on disk, as in ``eval``); ms per frame is wall time / frames.

The refinement's target: the refine stage adds at most :data:`REFINE_MS_TARGET` ms per frame.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

from transcamp.bench.captures import load_spec, training_spread
from transcamp.config import load_config
from transcamp.datasets import load_section
from transcamp.errors import TransCampError
from transcamp.graph.cache import window_pairs
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.metrics import pose_errors
from transcamp.poses import perturb_poses
from transcamp.refine import RefineSettings, build_map, refine_predictions
from transcamp.windows import test_windows

REFINE_MS_TARGET = 150.0


def _median_errors(q, t, q_gt, t_gt) -> dict:
    te, re_deg = pose_errors(q, t, q_gt, t_gt)
    return {"translation": float(np.median(te)), "rotation_deg": float(np.median(re_deg))}


def measure_refine(capture: str, data: Path, cache_root: Path, repeats: int = 3, frames: int | None = None,
                   prior_m: float = 0.1, prior_deg: float = 5.0, seed: int = 0, progress: bool = True,
                   refine_overrides: dict | None = None) -> dict:
    """Time the refinement of the test frames of ``capture`` (see the module docstring);
    ``refine_overrides`` replace keys of the capture's ``refine`` settings."""
    spec = load_spec(capture)
    root = Path(spec.root) if Path(spec.root).is_absolute() else Path(data) / spec.root
    if not root.is_dir():
        raise TransCampError(f"{spec.path}: root: no folder {root} (give --data, or --refine-capture none to skip "
                             "the refine stage)")
    cfg = load_config(spec.config, spec.data_sets(Path(data)) + list(spec.overrides))
    ds = load_section(cfg["data"])
    train, test = ds.split("train"), ds.split("test")
    if frames:
        test = test[:frames]
    settings = RefineSettings.from_config({**cfg["refine"], **(refine_overrides or {})})
    g = cfg["graph"]

    def say(text: str) -> None:
        if progress:
            print(f"[bench speed] refine on {spec.name}: {text}", file=sys.stderr, flush=True)

    out: dict = {"capture": spec.name, "train_frames": len(train), "test_frames": len(test),
                 "units": ds.units, "settings": settings.to_dict()}
    say("training features and matches ...")
    t0 = time.perf_counter()
    train_cache = prepare_graph_cache(train, cache_root, g, progress=False)
    out["prepare_seconds"] = time.perf_counter() - t0
    say("map of the training views ...")
    t0 = time.perf_counter()
    smap = build_map(train, train_cache, settings, progress=False)
    out["map_seconds"] = time.perf_counter() - t0
    windows = [list(map(int, w)) for w in test_windows(test, int(g["window"]), int(g["skip"]))]
    t0 = time.perf_counter()
    query_cache = prepare_graph_cache(test, cache_root, g, progress=False, pairs=window_pairs(test, windows))
    out["query_features_ms_per_frame"] = 1000 * (time.perf_counter() - t0) / len(test)

    _, scale, how = spec.metric_levels(ds.units, training_spread(np.stack([f.t for f in train])))
    q_gt, t_gt = np.stack([f.q for f in test]), np.stack([f.t for f in test])
    q0, t0_ = perturb_poses(q_gt, t_gt, prior_m * scale, prior_deg, seed)
    out["prior"] = {"translation_sigma_per_axis": prior_m * scale, "rotation_deg": prior_deg, "scale": how,
                    "median_error": _median_errors(q0, t0_, q_gt, t_gt)}
    walls, report = [], None
    for r in range(repeats):
        say(f"refining {len(test)} frames ({r + 1}/{repeats}) ...")
        t1 = time.perf_counter()
        q1, t1_, report = refine_predictions(test, q0, t0_, smap, query_cache, settings, windows)
        walls.append(time.perf_counter() - t1)
    ms = [1000 * w / len(test) for w in walls]
    summary = report.summary()
    out.update(
        ms_per_frame={"median": statistics.median(ms), "min": min(ms), "max": max(ms), "runs": ms},
        refined_share=summary.get("refined_share"), paths=summary.get("paths"),
        refined_median_error=_median_errors(q1, t1_, q_gt, t_gt),
        target={"value": statistics.median(ms), "limit": REFINE_MS_TARGET,
                "met": bool(statistics.median(ms) <= REFINE_MS_TARGET),
                "definition": "refine_predictions wall time per test frame (map and query features excluded)"})
    return out


def format_refine(r: dict) -> str:
    """One paragraph for `bench speed`'s printout."""
    ms = r["ms_per_frame"]
    share = r.get("refined_share")
    return (f"refine on {r['capture']} ({r['test_frames']} test frames, map of {r['train_frames']}): "
            f"{ms['median']:.1f} ms/frame ({ms['min']:.1f}-{ms['max']:.1f}; target <= {r['target']['limit']:g}: "
            f"{'met' if r['target']['met'] else 'MISSED'}), refined {100 * (share or 0):.0f} %, median error "
            f"{r['prior']['median_error']['translation']:.3g} -> {r['refined_median_error']['translation']:.3g} "
            f"{r['units']}; one-time: prepare {r['prepare_seconds']:.1f} s, map {r['map_seconds']:.1f} s; query "
            f"features {r['query_features_ms_per_frame']:.0f} ms/frame (paid by the graph anyway)")
