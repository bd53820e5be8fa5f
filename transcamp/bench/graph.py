"""`transcamp bench graph`: cost of view-graph construction on the real captures (fox, kitti_seq1).

For each capture and feature method (SIFT, ORB) it times image loading, feature extraction per
frame and matching + verification per pair over every pair of the first ``--frames`` frames
(essential matrix with the capture's intrinsics, as `transcamp prepare` does; the fundamental-matrix
path is timed on the temporal pairs). It then gives the cost of one window of N = 8, 16, 32, 64
frames with all pairs, N (N - 1) / 2, against temporal pairs capped at k neighbours. Windows up to
``--frames`` are summed from the measured items; larger ones are extrapolated from the mean
per-frame and per-pair cost and flagged ``"extrapolated": true``. Times are wall-clock
(``time.perf_counter``); the process CPU time per image and per pair is recorded too, as a check
on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from transcamp.cliargs import default_capture_data
from transcamp.errors import TransCampError
from transcamp.graph.features import METHODS, extract, load_gray
from transcamp.graph.matching import match_pair
from transcamp.hardware import machine_report

WINDOWS = (8, 16, 32, 64)


def _captures(data: Path, n: int) -> dict[str, tuple[list[Path], np.ndarray]]:
    """Image paths (capture order) and intrinsics of fox and kitti_seq1."""
    out = {}
    fox = data / "fox"
    if (fox / "transforms.json").exists():
        meta = json.loads((fox / "transforms.json").read_text())
        K = np.array(
            [[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]], dtype=np.float64
        )
        out["fox"] = (sorted((fox / "images").glob("*.jpg"))[:n], K)
    kitti = data / "kitti_seq1"
    if (kitti / "calib.txt").exists():
        vals = (kitti / "calib.txt").read_text().split("\n")[0].split()
        vals = [v for v in vals if not v.endswith(":")]
        K = np.array(vals[:12], dtype=np.float64).reshape(3, 4)[:, :3]
        out["kitti_seq1"] = (sorted((kitti / "image_l").glob("*.png"))[:n], K)
    if not out:
        raise TransCampError(f"--data {data}: neither fox/ nor kitti_seq1/ found")
    return out


def _capped_pairs(n: int, k: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + k + 1))]


def _bench_method(paths: list[Path], K: np.ndarray, method: str, args) -> dict:
    kps, t_load, t_ext = [], [], []
    c0 = time.process_time()
    for p in paths:
        t0 = time.perf_counter()
        gray, scale = load_gray(p, args.long_side)
        t1 = time.perf_counter()
        kp = extract(gray, method, args.max_keypoints)
        t_ext.append(time.perf_counter() - t1)
        t_load.append(t1 - t0)
        kp.scale = scale
        kps.append(kp)
    cpu_frame = (time.process_time() - c0) / max(len(paths), 1)
    n = len(kps)
    match_pair(kps[0], kps[1], K_i=K, K_j=K, two_view=True)  # warm-up: one-time imports
    t_pair, edges = {}, 0
    c0 = time.process_time()
    for i in range(n):
        for j in range(i + 1, n):
            t0 = time.perf_counter()
            m = match_pair(kps[i], kps[j], K_i=K, K_j=K, two_view=True)
            t_pair[(i, j)] = time.perf_counter() - t0
            edges += m.is_edge
    cpu_pair = (time.process_time() - c0) / max(len(t_pair), 1)
    t_f = []
    for i, j in _capped_pairs(n, args.neighbours):
        t0 = time.perf_counter()
        match_pair(kps[i], kps[j])
        t_f.append(time.perf_counter() - t0)
    per_frame = float(np.mean(t_load) + np.mean(t_ext))
    per_pair = float(np.mean(list(t_pair.values())))
    windows = []
    for N in WINDOWS:
        all_p, cap_p = N * (N - 1) // 2, len(_capped_pairs(N, args.neighbours))
        if N <= n:
            frame_s = float(np.sum(t_load[:N]) + np.sum(t_ext[:N]))
            s_all = frame_s + sum(t_pair[(i, j)] for i in range(N) for j in range(i + 1, N))
            s_cap = frame_s + sum(t_pair[p] for p in _capped_pairs(N, args.neighbours))
        else:
            s_all, s_cap = N * per_frame + all_p * per_pair, N * per_frame + cap_p * per_pair
        windows.append(
            {
                "N": N,
                "pairs_all": all_p,
                "pairs_capped": cap_p,
                "seconds_all": round(s_all, 4),
                "seconds_capped": round(s_cap, 4),
                "extrapolated": N > n,
            }
        )
    return {
        "frames_measured": n,
        "pairs_measured": len(t_pair),
        "feature_image_size": list(kps[0].size) if kps else None,
        "keypoints_mean": float(np.mean([len(k) for k in kps])),
        "load_ms_per_image": 1000 * float(np.mean(t_load)),
        "extract_ms_per_image": 1000 * float(np.mean(t_ext)),
        "match_ms_per_pair_essential": 1000 * per_pair,
        "cpu_ms_per_image": 1000 * cpu_frame,
        "cpu_ms_per_pair_essential": 1000 * cpu_pair,
        "match_ms_per_pair_fundamental": 1000 * float(np.mean(t_f)) if t_f else None,
        "edge_fraction_all_pairs": edges / max(len(t_pair), 1),
        "windows": windows,
    }


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", type=Path, default=None, help="the shared data folder (default ../shared/data)"
    )
    parser.add_argument("--out", type=Path, default=Path("bench_graph.json"), help="JSON results file")
    parser.add_argument("--frames", type=int, default=16, help="frames measured per capture")
    parser.add_argument("--methods", default="sift,orb", help="comma-separated feature methods")
    parser.add_argument("--long-side", type=int, default=640)
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument(
        "--neighbours", type=int, default=7, metavar="k", help="cap: temporal neighbours per frame"
    )


def run(args: argparse.Namespace) -> int:
    data = args.data or default_capture_data()
    if not data.exists():
        raise TransCampError(f"--data {data}: folder not found")
    if args.frames < 2:
        raise TransCampError(f"--frames must be at least 2, got {args.frames}")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            raise TransCampError(
                f"--methods: unknown feature method {m!r} (choose from {', '.join(METHODS)})"
            )
    result = {
        "command": "transcamp bench graph "
        + " ".join(sys.argv[3:] if sys.argv[1:3] == ["bench", "graph"] else []),
        "machine": machine_report(),
        "settings": {
            "long_side": args.long_side,
            "max_keypoints": args.max_keypoints,
            "neighbours": args.neighbours,
            "frames": args.frames,
        },
        "captures": {},
    }
    for name, (paths, K) in _captures(data, args.frames).items():
        entry = {}
        for m in methods:
            r = _bench_method(paths, K, m, args)
            entry[m] = r
            print(
                f"{name:<11} {m:<4} load {r['load_ms_per_image']:.1f} ms + "
                f"extract {r['extract_ms_per_image']:.1f} ms "
                f"per image ({r['keypoints_mean']:.0f} kp), "
                f"match {r['match_ms_per_pair_essential']:.1f} ms (E) / "
                f"{r['match_ms_per_pair_fundamental']:.1f} ms (F) per pair, "
                f"edges {100 * r['edge_fraction_all_pairs']:.0f}% of all pairs"
            )
            for w in r["windows"]:
                print(
                    f"    N={w['N']:<3} all {w['pairs_all']:>5} pairs {w['seconds_all']:8.2f} s | "
                    f"k={args.neighbours} {w['pairs_capped']:>4} pairs {w['seconds_capped']:7.2f} s"
                    + ("  (extrapolated)" if w["extrapolated"] else "")
                )
        result["captures"][name] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"results written to {args.out}")
    return 0
