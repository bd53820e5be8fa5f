"""Two-view estimators against the ground truth of real captures (docs/viewgraph.md, "Estimator").

On pairs of a capture's **training** frames (1, 3 and 7 frames apart in file order, the first
120 training frames), SIFT is matched as the view graph matches it (the capture's packaged
config: keypoints, resolution, ratio test), then each OpenCV estimator of ``graph.ransac``
fits the essential matrix at each threshold of ``--thresholds`` (pixels at the matching
resolution), and :func:`transcamp.graph.matching.pose_from_essential` decomposes it.
Printed per estimator: ms per pair (fit and decomposition, one thread), the median / 90th
percentile / mean angle between estimated and true relative rotation, the median angle of the
translation direction, and the pairs with fewer than ``min_inliers`` inliers (not an edge)::

    python scripts/two_view_estimators.py fox roof bird kitti_seq1 [--thresholds 1,2] [--data DIR] [--cache DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from transcamp.bench.captures import load_spec
from transcamp.config import load_config
from transcamp.datasets import load_dataset
from transcamp.graph.matching import RANSAC_METHODS, _to_normalized, mutual_ratio_matches, pose_from_essential
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.graph.workers import _blas_threads
from transcamp.poses import quat_to_matrix


def _angle(cos: float) -> float:
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def capture_errors(name: str, data: Path, cache: Path, thresholds=(1.0, 2.0), steps=(1, 3, 7),
                   limit: int = 120) -> dict:
    spec = load_spec(name)
    cfg = load_config(spec.config, [*spec.data_sets(data), *spec.overrides])
    d = cfg["data"]
    ds = load_dataset(d["format"], d["root"], d["scene"], split_every=d["split_every"])
    frames = sorted([f for f in ds.frames if f.split == "train"], key=lambda f: (f.sequence, f.index, f.name))[:limit]
    graph_cfg = cfg["graph"]
    gcache = prepare_graph_cache(frames, cache, graph_cfg, progress=False, pairs=[], summary=False)
    kps = {f.name: gcache.keypoints(f.name) for f in frames}
    out = {(m, thr): {"ms": [], "rot": [], "dir": []} for m in RANSAC_METHODS for thr in thresholds}
    for i, a in enumerate(frames):
        for k in steps:
            if i + k >= len(frames):
                continue
            b = frames[i + k]
            ka, kb = kps[a.name], kps[b.name]
            m = mutual_ratio_matches(ka.desc, kb.desc, graph_cfg["ratio"])
            if len(m) < graph_cfg["min_inliers"]:
                continue
            Ki, Kj = ka.scaled_intrinsics(a.K), kb.scaled_intrinsics(b.K)
            n_i, n_j = _to_normalized(ka.xy[m[:, 0]], Ki), _to_normalized(kb.xy[m[:, 1]], Kj)
            focal = float(np.mean([Ki[0, 0], Ki[1, 1], Kj[0, 0], Kj[1, 1]]))
            Ra, Rb = (np.asarray(quat_to_matrix(np.asarray(f.q, np.float64))) for f in (a, b))
            R_gt = Ra.T @ Rb
            t_gt = Ra.T @ (np.asarray(b.t) - np.asarray(a.t))
            t_gt = t_gt / max(np.linalg.norm(t_gt), 1e-12)
            for (method, thr), rec in out.items():
                t0 = time.perf_counter()
                try:
                    E, mask = cv2.findEssentialMat(n_i, n_j, np.eye(3), method=RANSAC_METHODS[method], prob=0.999,
                                                   threshold=thr / focal, maxIters=10000)
                except cv2.error:
                    E, mask = None, None
                if E is None or mask is None or int(mask.sum()) < graph_cfg["min_inliers"]:
                    rec["ms"].append(1e3 * (time.perf_counter() - t0))
                    rec["rot"].append(np.nan)
                    rec["dir"].append(np.nan)
                    continue
                inl = mask.ravel().astype(bool)
                R, t = pose_from_essential(E[:3], n_i[inl], n_j[inl])
                rec["ms"].append(1e3 * (time.perf_counter() - t0))
                R_ij, t_ij = R.T, -R.T @ t
                rec["rot"].append(_angle((np.trace(R_ij.T @ R_gt) - 1) / 2))
                rec["dir"].append(_angle(float(t_ij @ t_gt / max(np.linalg.norm(t_ij), 1e-12))))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("captures", nargs="+", help="packaged capture specs (fox, roof, bird, kitti_seq1) or spec files")
    ap.add_argument("--data", type=Path, default=Path("../shared/data"), help="folder of the captures")
    ap.add_argument("--thresholds", default="1,2", help="RANSAC thresholds to try, comma-separated [px]")
    ap.add_argument("--cache", type=Path, default=Path("runs/bench/accuracy/cache"), help="graph cache root")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    _blas_threads(1)
    for name in args.captures:
        res = capture_errors(name, args.data, args.cache, [float(v) for v in args.thresholds.split(",")])
        print(f"{name}: {len(next(iter(res.values()))['ms'])} pairs of training frames")
        print("  estimator @ px   ms/pair  rotation median / p90 / mean [deg]  > 5 deg  "
              "direction median [deg]  no edge")
        for (method, thr), rec in res.items():
            rot, dirs = np.array(rec["rot"]), np.array(rec["dir"])
            print(f"  {method:9s} @ {thr:<4g} {np.mean(rec['ms']):7.2f}  {np.nanmedian(rot):8.3f} / "
                  f"{np.nanpercentile(rot, 90):6.3f} / {np.nanmean(rot):6.3f}  {int((rot > 5).sum()):7d}"
                  f"  {np.nanmedian(dirs):22.2f}  {int(np.isnan(rot).sum()):7d}")


if __name__ == "__main__":
    main()
