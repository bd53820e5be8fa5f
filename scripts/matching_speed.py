"""Per-image and per-pair costs behind localize's matching (CHANGELOG.md, 0.1.0, "Faster matching").

Times, on one thread, on the feature files of a prepared graph cache and the images they came from:
SIFT extraction of one image, the mutual nearest neighbours of ``graph.matching`` against
``cv2.BFMatcher``, ``pose_from_essential`` against ``cv2.recoverPose`` (and how often they
choose the same pose), a whole ``match_pair``, and reading one match file back::

    python scripts/matching_speed.py CACHE/<dataset>-<hash>/graph --intrinsics DIR/intrinsics.txt [--root DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from transcamp.graph.cache import GraphCache
from transcamp.graph.features import extract, load_gray
from transcamp.graph.matching import _nn2_float, _to_normalized, match_pair, mutual_ratio_matches, pose_from_essential
from transcamp.graph.workers import _blas_threads, read_keypoints


def _ms(fn, items) -> float:
    t0 = time.perf_counter()
    for it in items:
        fn(*it)
    return 1e3 * (time.perf_counter() - t0) / max(len(items), 1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("graph_dir", help="a graph cache folder (CACHE/<dataset>-<hash>/graph)")
    ap.add_argument("--intrinsics", required=True, help="3x3 camera matrix of the images as stored")
    ap.add_argument("--root", help="the dataset root the frame names are relative to (default: the intrinsics' folder)")
    ap.add_argument("--pairs", type=int, default=60)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    _blas_threads(1)
    cache = GraphCache(args.graph_dir)
    files = sorted(cache.feature_dir.glob("*.npz"))
    if len(files) < 8:
        raise SystemExit(f"{cache.feature_dir}: need at least 8 feature files, found {len(files)}")
    K = np.loadtxt(args.intrinsics)
    kps = [read_keypoints(f, cache.settings.features) for f in files[: args.pairs + 4]]
    pairs = [(kps[i], kps[i + 3]) for i in range(len(kps) - 4)]
    bf = cv2.BFMatcher(cv2.NORM_L2)

    def brute(a, b):
        bf.knnMatch(a.desc, b.desc, k=2)
        bf.match(b.desc, a.desc)

    geo, same = [], 0
    for a, b in pairs:
        m = mutual_ratio_matches(a.desc, b.desc)
        if len(m) < 15:
            continue
        n_i = _to_normalized(a.xy[m[:, 0]], a.scaled_intrinsics(K))
        n_j = _to_normalized(b.xy[m[:, 1]], b.scaled_intrinsics(K))
        E, mask = cv2.findEssentialMat(n_i, n_j, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.999,
                                       threshold=1.0 / a.scaled_intrinsics(K)[0, 0], maxIters=10000)
        if E is None:
            continue
        inl = mask.ravel().astype(bool)
        geo.append((E[:3], n_i[inl], n_j[inl]))
        _, R, t, _ = cv2.recoverPose(E[:3], n_i[inl], n_j[inl], np.eye(3))
        R2, t2 = pose_from_essential(E[:3], n_i[inl], n_j[inl])
        same += bool(np.allclose(R, R2) and np.allclose(t.ravel(), t2))
    root = Path(args.root) if args.root else Path(args.intrinsics).parent
    paths = [root / str(np.load(f)["name"]) for f in files[:20]]
    grey = [load_gray(p, cache.settings.long_side) for p in paths if p.is_file()]
    match_files = sorted(cache.match_dir.glob("*.npz"))[: args.pairs]
    rows = {
        "sift_per_image": _ms(lambda g: extract(g[0], cache.settings.features, cache.settings.max_keypoints),
                              [(g,) for g in grey]) if grey else None,
        "nearest_neighbours": _ms(lambda a, b: _nn2_float(a.desc, b.desc), pairs),
        "cv2_bfmatcher": _ms(brute, pairs),
        "pose_from_essential": _ms(pose_from_essential, geo),
        "cv2_recover_pose": _ms(lambda E, a, b: cv2.recoverPose(E, a, b, np.eye(3)), geo),
        "match_pair": _ms(lambda a, b: match_pair(a, b, K_i=K, K_j=K, two_view=True), pairs),
        "read_match_file": _ms(lambda f: dict(np.load(f)), [(f,) for f in match_files]),
    }
    for k, v in rows.items():
        print(f"{k:22s} {'-' if v is None else f'{v:.1f} ms'}")
    print(f"pose_from_essential chose recoverPose's pose on {same} of {len(geo)} pairs")


if __name__ == "__main__":
    main()
