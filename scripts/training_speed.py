"""Per-step costs of training a benchmark run, with and without the savings of the parallel
benchmark (CHANGELOG.md, 0.1.0, "parallel benchmark"), on one thread:

- the optimiser step, fused (``build_optimizer``) against torch's per-tensor loop;
- assembling a training window's graph, remembered (``GraphCache.graph``) against built again;
- reading a match file, remembered for the process (``read_match_file``) against ``np.load``.

::

    python scripts/training_speed.py RUN_DIR [--steps 100] [--out speed.json]

RUN_DIR is a trained run whose graph cache still exists (e.g. one of ``make bench-accuracy``'s).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from transcamp.graph import workers
from transcamp.graph.cache import GraphCache
from transcamp.graph.prepare import graph_cache_dir
from transcamp.runs import load_run
from transcamp.training.optim import build_optimizer, param_groups
from transcamp.windows import train_windows


def _ms(fn, n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e3 * (time.perf_counter() - t0) / n


def optimizer_ms(model, cfg: dict, steps: int) -> dict:
    groups = param_groups(model)
    params = [p for g in groups for p in g["params"]]
    for p in params:
        p.grad = torch.randn_like(p)
    fused = build_optimizer(groups, cfg["optim"])
    loop = type(fused)(params, lr=1e-4, weight_decay=1e-4, foreach=False)
    return {"tensors": len(params), "parameters": sum(p.numel() for p in params),
            "fused_is_used": bool(fused.defaults.get("fused")),
            "fused_ms": _ms(fused.step, steps), "per_tensor_ms": _ms(loop.step, steps)}


def graph_ms(cache: GraphCache, windows: list[list[str]]) -> dict:
    def rebuild():  # (the matches stay in the cache's memory: this is the assembly alone)
        for names in windows:
            cache._graphs.clear()
            cache.graph(names)

    def memo():
        for names in windows:
            cache.graph(names)

    return {"windows": len(windows), "built_ms_per_window": _ms(rebuild, 3) / len(windows),
            "remembered_ms_per_window": _ms(memo, 3) / len(windows)}


def read_ms(cache: GraphCache, pairs: list[tuple[str, str]]) -> dict:
    paths = [cache.pair_path(a, b) for a, b in pairs if cache.has_pair(a, b)]

    def load():
        for p in paths:
            with np.load(p) as z:
                workers.pair_match(z)

    def memo():
        for p in paths:
            workers.read_match_file(p)

    return {"files": len(paths), "np_load_ms": _ms(load, 2) / max(len(paths), 1),
            "remembered_ms": _ms(memo, 2) / max(len(paths), 1)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--steps", type=int, default=100, help="optimiser steps timed")
    ap.add_argument("--out", type=Path, default=None, help="write the figures here too (JSON)")
    args = ap.parse_args(argv)
    run = load_run(args.run_dir)
    torch.set_num_threads(1)
    cfg = run.config
    frames = run.training_frames()
    cache = GraphCache(graph_cache_dir(frames, Path(cfg["cache"]["dir"])), frames=frames)
    g = cfg["graph"]
    drawn = train_windows(frames, int(g["window"]), int(g["skip"]), num=200, rng=0)
    windows = [[frames[i].name for i in w] for w in drawn]
    pairs = sorted({(a, b) for w in windows for k, a in enumerate(w) for b in w[k + 1:]})
    out = {
        "run": str(args.run_dir),
        "optimizer": optimizer_ms(run.model, cfg, args.steps),
        "match_files": read_ms(cache, pairs[:400]),
        "window_graphs": graph_ms(cache, windows),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
