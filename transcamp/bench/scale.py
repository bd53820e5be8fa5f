"""`transcamp bench scale`: does every stage grow linearly with the number of frames?

For each frame count ``N`` (``--frames``, default 1000,2000,4000) a synthetic scene of ``N``
frames is rendered (sequences of ``--sequence-length`` frames, every fifth sequence held out as
test, so train and test grow together) and the pipeline runs on it stage by stage, each timed
with its peak memory:

* ``embeddings`` – frozen-backbone features of every frame (``data.embed``);
* ``features`` – local features of every frame (the graph cache, worker processes);
* ``matches`` – matching and verification of the temporal pairs of every split
  (``prepare_graph_cache``);
* ``train_epoch`` – ``transcamp train`` for one epoch: ``ceil(train frames / (window * batch))``
  steps (reading the caches back, and the end-of-training evaluation on the test split);
* ``eval`` – ``transcamp eval`` of the run on the test split.

Written per ``N``: wall seconds and CPU seconds (this process and its workers), peak
resident-set growth of this process (MB; sampled) per stage, the peak RSS of the worker processes
(``RUSAGE_CHILDREN``, over the whole run), and bytes of cache per frame (embeddings, features,
matches). Then, per stage, a least-squares line
``seconds = a + b N`` with its R², and the growth exponent ``log(t_max / t_min) / log(N_max /
N_min)`` (1 = linear; a CPU-time exponent above :data:`SUPERLINEAR` is flagged: CPU time hardly
depends on other jobs sharing the machine, wall time does), and projections for a 7-Scenes scene
and for RobotCar LOOP from those lines. Resumable: each ``N`` is written to ``OUT/scale-N.json``
when done and reused when the settings match.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from transcamp.bench.speed import PeakMemory
from transcamp.cliargs import parse_size
from transcamp.config import load_config
from transcamp.data import embed
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.graph.cache import GraphCache
from transcamp.graph.prepare import graph_cache_dir, graph_settings, prepare_graph_cache
from transcamp.hardware import machine_report
from transcamp.io import dataset_cache_dir, write_atomic_json
from transcamp.metrics import json_safe
from transcamp.synth import synthesize
from transcamp.training.loop import train

STAGES = ("embeddings", "features", "matches", "train_epoch", "eval")
SUPERLINEAR = 1.15
# training frames of the datasets the projections are for (paper Sec. 4; 7-Scenes: 1k-7k per scene)
PROJECTIONS = {"7scenes_scene_4k": 4000, "7scenes_largest_7k": 7000, "robotcar_loop_20k": 20000}
BASE_OVERRIDES = ("backbone.augment_copies=0", "train.device=cpu")


def cpu_seconds() -> float:
    """CPU seconds of this process and all its children so far: ended children (``RUSAGE_CHILDREN``)
    plus the live ones (worker pools: ``/proc``). A difference of two readings is a stage's CPU
    time, which unlike wall time barely depends on what else the machine runs."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    ended = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = own.ru_utime + own.ru_stime + ended.ru_utime + ended.ru_stime
    me, hz = os.getpid(), os.sysconf("SC_CLK_TCK")
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == me:
            total += (int(fields[11]) + int(fields[12])) / hz
    return total


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file()) if Path(folder).is_dir() else 0


def scene_layout(frames: int, sequence_length: int) -> dict:
    """``synthesize`` arguments for ``frames`` frames: whole sequences, every fifth one test."""
    if frames < 2 * sequence_length:
        raise TransCampError(f"--frames {frames}: at least two sequences of --sequence-length {sequence_length}")
    sequences = max(2, round(frames / sequence_length))
    return {"num_sequences": sequences, "frames_per_sequence": sequence_length,
            "test_sequences": max(1, sequences // 5)}


def run_one(n: int, folder: Path, size: tuple[int, int], sequence_length: int, overrides: list[str],
            progress: bool = True) -> dict:
    """Every stage on a scene of ``n`` frames rendered into ``folder`` (removed afterwards)."""
    layout = scene_layout(n, sequence_length)
    scene, cache, run_dir = folder / "scene", folder / "cache", folder / "run"

    def say(text: str) -> None:
        if progress:
            print(f"[bench scale] N={n}: {text}", file=sys.stderr, flush=True)

    out: dict = {"frames": n, "layout": layout, "stages": {}}
    say(f"rendering {layout['num_sequences']} sequences of {sequence_length} ...")
    t0 = time.perf_counter()
    synthesize(scene, seed=0, size=size, depth=False, **layout)
    out["render_seconds"] = time.perf_counter() - t0
    cfg = load_config("synth", [f"data.root={scene}", f"cache.dir={cache}", *BASE_OVERRIDES, *overrides])
    ds = load_dataset("7scenes", scene)
    train_f, test_f = ds.split("train"), ds.split("test")
    frames = train_f + test_f
    out.update(train_frames=len(train_f), test_frames=len(test_f))
    window, batch = int(cfg["graph"]["window"]), int(cfg["train"]["batch"])
    steps = math.ceil(len(train_f) / (window * batch))
    cfg = load_config(cfg, [f"train.steps={steps}", f"train.eval_every={steps}", f"train.checkpoint_every={steps}"])
    out["epoch_steps"] = steps

    def stage(name: str, fn) -> None:
        say(f"{name} ...")
        with PeakMemory(torch.device("cpu"), python=False, interval=0.005) as mem:
            t, c = time.perf_counter(), cpu_seconds()
            fn()
            seconds, cpu = time.perf_counter() - t, cpu_seconds() - c
        out["stages"][name] = {"seconds": seconds, "ms_per_frame": 1000 * seconds / n, "cpu_seconds": cpu,
                               "cpu_ms_per_frame": 1000 * cpu / n, "peak_rss_delta_mb": round(mem.rss_mb, 1),
                               "load_average_after": os.getloadavg()[0]}

    stage("embeddings", lambda: embed(frames, cache, cfg["backbone"], torch.device("cpu"), progress=False))
    graph_cache = GraphCache(graph_cache_dir(frames, cache), graph_settings(cfg["graph"]))
    stage("features", lambda: graph_cache.prepare(frames, [], progress=False, workers=cfg["graph"].get("workers")))

    def matches():
        for split in (train_f, test_f):
            out.setdefault("pairs", 0)
            out["pairs"] += len(prepare_graph_cache(split, cache, cfg["graph"], progress=False).pairs)

    stage("matches", matches)
    stage("train_epoch", lambda: train(cfg, run_dir, progress=False))
    stage("eval", lambda: evaluate_run(run_dir, "test", folder / "eval", "cpu", cache, graph_plot=False,
                                       progress=False))
    data_dir = dataset_cache_dir(cache, frames)
    sizes = {"embeddings": folder_bytes(data_dir / "embeddings"), "features": folder_bytes(graph_cache.feature_dir),
             "matches": folder_bytes(graph_cache.match_dir)}
    out["cache_bytes_per_frame"] = {k: v / n for k, v in sizes.items()}
    out["cache_bytes_per_frame"]["total"] = sum(sizes.values()) / n
    out["children_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return out


def fit(ns: list[int], seconds: list[float]) -> dict:
    """``seconds = a + b N`` by least squares, its R², and the growth exponent between the ends."""
    x, y = np.asarray(ns, float), np.asarray(seconds, float)
    b, a = np.polyfit(x, y, 1) if len(x) >= 2 else (y[0] / x[0], 0.0)
    pred = a + b * x
    ss = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float(((y - pred) ** 2).sum()) / ss if ss > 0 else 1.0
    lo, hi = int(np.argmin(x)), int(np.argmax(x))
    exponent = math.log(y[hi] / y[lo]) / math.log(x[hi] / x[lo]) if x[hi] > x[lo] and y[lo] > 0 else None
    return {"intercept_seconds": float(a), "seconds_per_frame": float(b), "r2": r2, "growth_exponent": exponent,
            "superlinear": bool(exponent is not None and exponent > SUPERLINEAR)}


def summarize(rows: list[dict]) -> dict:
    """Per-stage fits of wall and CPU time, and projections from the wall-time lines (seconds at
    the frame counts of :data:`PROJECTIONS`). Growth is judged on CPU time (robust to other jobs)."""
    rows = sorted(rows, key=lambda r: r["frames"])
    ns = [r["frames"] for r in rows]
    fits = {s: fit(ns, [r["stages"][s]["seconds"] for r in rows]) for s in STAGES}
    cpu_fits = {s: fit(ns, [r["stages"][s]["cpu_seconds"] for r in rows]) for s in STAGES}
    proj = {}
    for label, frames in PROJECTIONS.items():
        per = {s: max(0.0, f["intercept_seconds"] + f["seconds_per_frame"] * frames) for s, f in fits.items()}
        proj[label] = {"frames": frames, "seconds": per, "total_seconds": sum(per.values()),
                       "total_hours": sum(per.values()) / 3600}
    return {"fits": fits, "cpu_fits": cpu_fits, "projections": proj,
            "superlinear_stages": [s for s, f in cpu_fits.items() if f["superlinear"]]}


def bench(frames: list[int], out: Path, size: tuple[int, int] = (341, 256), sequence_length: int = 200,
          overrides: list[str] | None = None, progress: bool = True, keep: bool = False) -> dict:
    """Run (or reuse) every frame count and write ``OUT/scale.json``; returns it."""
    overrides = list(overrides or [])
    settings = {"size": list(size), "sequence_length": sequence_length, "overrides": overrides,
                "base_overrides": list(BASE_OVERRIDES), "version": 2}
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in frames:
        path = out / f"scale-{n}.json"
        if path.is_file():
            stored = json.loads(path.read_text())
            if stored.get("settings") == settings:
                if progress:
                    print(f"[bench scale] N={n}: reused {path}", file=sys.stderr, flush=True)
                rows.append(stored)
                continue
        work = out / f"work-{n}"
        shutil.rmtree(work, ignore_errors=True)
        row = run_one(n, work, size, sequence_length, overrides, progress)
        row["settings"] = settings
        write_atomic_json(path, json_safe(row))
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
        rows.append(row)
    result = {"command": "transcamp bench scale " + " ".join(sys.argv[3:]) if sys.argv[1:3] == ["bench", "scale"]
              else None, "hardware": machine_report(), "settings": settings, "rows": rows, **summarize(rows),
              "gpu": "not measured here (no GPU on this machine); see docs/usage.md"}
    write_atomic_json(out / "scale.json", json_safe(result))
    return result


def format_result(result: dict) -> str:
    rows = result["rows"]
    lines = ["seconds per stage (ms per frame)", f"{'N':>6}" + "".join(f"{s:>22}" for s in STAGES)
             + f"{'cache B/frame':>16}"]
    for r in rows:
        lines.append(f"{r['frames']:>6}" + "".join(
            f"{r['stages'][s]['seconds']:>12.1f} ({r['stages'][s]['ms_per_frame']:>6.1f})" for s in STAGES)
            + f"{r['cache_bytes_per_frame']['total']:>16.0f}")
    for kind in ("fits", "cpu_fits"):
        lines.append(f"{'wall' if kind == 'fits' else 'CPU'} seconds = a + b N: " + "; ".join(
            f"{s} b={1000 * f['seconds_per_frame']:.1f} ms/frame R2={f['r2']:.3f} exponent="
            + (f"{f['growth_exponent']:.2f}" if f["growth_exponent"] is not None else "-") for s, f in
            result[kind].items()))
    bad = result["superlinear_stages"]
    lines.append(f"super-linear stages (CPU-time exponent > {SUPERLINEAR}): {', '.join(bad) if bad else 'none'}")
    for label, p in result["projections"].items():
        lines.append(f"projection {label} ({p['frames']} frames, one epoch): {p['total_hours']:.2f} h")
    return "\n".join(lines)


def _frames(text: str) -> list[int]:
    try:
        out = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise TransCampError(f"--frames {text!r}: expected comma-separated integers, e.g. 1000,2000,4000") from None
    if not out:
        raise TransCampError(f"--frames {text!r}: no frame count")
    return out


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", default="1000,2000,4000", help="frame counts N (default 1000,2000,4000)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench/scale"), help="output folder")
    parser.add_argument("--size", default="341x256", help="image size WxH (default 341x256)")
    parser.add_argument("--sequence-length", type=int, default=200, help="frames per sequence (default 200)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override the synth config (repeatable)")
    parser.add_argument("--keep", action="store_true", help="keep the rendered scenes and caches")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    size = parse_size(args.size, "--size")
    if args.sequence_length < 8:
        raise TransCampError(f"--sequence-length must be >= 8, got {args.sequence_length}")
    result = bench(_frames(args.frames), args.out, size, args.sequence_length, args.overrides,
                   progress=not args.quiet, keep=args.keep)
    print(format_result(result))
    print(f"wrote {args.out / 'scale.json'}")
    return 0
