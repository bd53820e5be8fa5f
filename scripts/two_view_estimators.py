"""Two-view estimators against the ground truth of real captures (docs/viewgraph.md, "Estimator").

On pairs of a capture's **training** frames (1, 3 and 7 frames apart in file order, the first
120 training frames), :func:`transcamp.graph.matching.match_pair` matches and verifies the
capture's cached SIFT as the view graph does (the capture's packaged config: keypoints,
resolution, ratio test, two-view pose), once with each estimator of ``graph.ransac`` at each
threshold of ``--thresholds`` (pixels at the matching resolution). Printed per estimator: ms per
pair (the whole ``match_pair``, one thread; its mutual nearest neighbours, timed alone too, cost
the same for every estimator), the median / 90th percentile / mean angle between estimated and true relative
rotation, the median angle of the translation direction, and the pairs with fewer than
``min_inliers`` inliers (not an edge)::

    python scripts/two_view_estimators.py fox roof bird kitti_seq1 [--thresholds 1,2] [--data DIR] [--cache DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from transcamp.bench.captures import load_spec
from transcamp.cliargs import default_capture_data
from transcamp.config import load_config
from transcamp.datasets import load_dataset
from transcamp.graph.matching import RANSAC_METHODS, match_pair, mutual_ratio_matches
from transcamp.graph.prepare import graph_settings, prepare_graph_cache
from transcamp.graph.workers import _blas_threads
from transcamp.poses import quat_to_matrix


def _angle(cos: float) -> float:
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def capture_errors(name: str, data: Path, cache: Path, thresholds=(1.0, 2.0), steps=(1, 3, 7),
                   limit: int = 120) -> dict:
    """Per ``(estimator, threshold)``: ms of each pair's ``match_pair`` and its rotation and direction
    errors against the ground truth (NaN where the pair is not an edge); and the mean ms of the
    mutual nearest neighbours alone, the part of ``match_pair`` every estimator shares."""
    spec = load_spec(name)
    cfg = load_config(spec.config, [*spec.data_sets(data), *spec.overrides])
    d = cfg["data"]
    ds = load_dataset(d["format"], d["root"], d["scene"], split_every=d["split_every"])
    frames = sorted([f for f in ds.frames if f.split == "train"], key=lambda f: (f.sequence, f.index, f.name))[:limit]
    gcache = prepare_graph_cache(frames, cache, cfg["graph"], progress=False, pairs=[], summary=False)
    kps = {f.name: gcache.keypoints(f.name) for f in frames}
    kwargs = {**graph_settings(cfg["graph"]).match_kwargs(), "two_view": True}
    out = {(m, thr): {"ms": [], "rot": [], "dir": []} for m in RANSAC_METHODS for thr in thresholds}
    nn_ms: list[float] = []
    for i, a in enumerate(frames):
        for k in steps:
            if i + k >= len(frames):
                continue
            b = frames[i + k]
            ka, kb = kps[a.name], kps[b.name]
            t0 = time.perf_counter()
            tentative = len(mutual_ratio_matches(ka.desc, kb.desc, kwargs["ratio"]))
            nn_ms.append(1e3 * (time.perf_counter() - t0))
            if tentative < kwargs["min_inliers"]:
                continue  # too few tentative matches: not an edge for any estimator
            Ra, Rb = (np.asarray(quat_to_matrix(np.asarray(f.q, np.float64))) for f in (a, b))
            R_gt = Ra.T @ Rb
            t_gt = Ra.T @ (np.asarray(b.t) - np.asarray(a.t))
            for (method, thr), rec in out.items():
                t0 = time.perf_counter()
                m = match_pair(ka, kb, K_i=a.K, K_j=b.K, **{**kwargs, "ransac": method, "threshold": thr})
                rec["ms"].append(1e3 * (time.perf_counter() - t0))
                if m.rel_init is None:
                    rec["rot"].append(np.nan)
                    rec["dir"].append(np.nan)
                    continue
                R_ij = np.asarray(quat_to_matrix(m.rel_init[:4].astype(np.float64)))
                t_ij = m.rel_init[4:].astype(np.float64)
                rec["rot"].append(_angle((np.trace(R_ij.T @ R_gt) - 1) / 2))
                rec["dir"].append(_angle(float(t_ij @ t_gt / max(np.linalg.norm(t_ij) * np.linalg.norm(t_gt), 1e-12))))
    return out, float(np.mean(nn_ms))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("captures", nargs="+", help="packaged capture specs (fox, roof, bird, kitti_seq1) or spec files")
    ap.add_argument("--data", type=Path, default=None,
                    help="folder of the captures (default: data/, else ../shared/data)")
    ap.add_argument("--thresholds", default="1,2", help="RANSAC thresholds to try, comma-separated [px]")
    ap.add_argument("--cache", type=Path, default=Path("runs/bench/accuracy/cache"), help="graph cache root")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    _blas_threads(1)
    for name in args.captures:
        res, nn_ms = capture_errors(name, args.data or default_capture_data(), args.cache,
                                    [float(v) for v in args.thresholds.split(",")])
        print(f"{name}: {len(next(iter(res.values()))['ms'])} pairs of training frames; mutual nearest "
              f"neighbours alone {nn_ms:.2f} ms a pair")
        print("  estimator @ px   ms/pair  rotation median / p90 / mean [deg]  > 5 deg  "
              "direction median [deg]  no edge")
        for (method, thr), rec in res.items():
            rot, dirs = np.array(rec["rot"]), np.array(rec["dir"])
            print(f"  {method:9s} @ {thr:<4g} {np.mean(rec['ms']):7.2f}  {np.nanmedian(rot):8.3f} / "
                  f"{np.nanpercentile(rot, 90):6.3f} / {np.nanmean(rot):6.3f}  {int((rot > 5).sum()):7d}"
                  f"  {np.nanmedian(dirs):22.2f}  {int(np.isnan(rot).sum()):7d}")


if __name__ == "__main__":
    main()
