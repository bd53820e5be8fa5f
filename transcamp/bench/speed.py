"""`transcamp bench speed`: inference frames/s and peak memory, per stage and window size.

For every window size ``N`` one window of ``N`` synthetic frames (rendered at ``--size``,
341x256 by default) goes through:

* ``backbone`` – the frozen CNN on the ``N`` images, in the runtime ``auto`` picks (what every
  variant pays); ``backbone_runtimes`` times it in every installed runtime side by side
  (``torch_contiguous``: the first PyTorch path, ``torch``: channels_last + inference_mode,
  ``onnxruntime``, ``openvino``), interleaved in one process, with ``--backbone-threads``;
* ``graph_construction`` – local features of the ``N`` images, then matching and geometric
  verification of every pair of the window (``N (N - 1) / 2`` pairs, the test-time tiling;
  essential matrix with the scene's intrinsics, as in training) and assembly of the view graph;
  split into ``features`` and ``matching``;
* ``posenet``, ``transcamp``, ``transcamp_no_temporal`` (the ``graph`` variant) – the network
  after the backbone, on the precomputed features and graph;
* ``end_to_end`` – features + matching + backbone + TransCamP network, per frame (the sum of
  the stage medians; peak memory the largest of the stages').

``refine`` (``--refine-capture SPEC``, default ``fox`` under ``--data``; ``none`` skips it) times
the geometric refinement per query frame on a real capture (``bench.refine_speed``).

``localize`` (``--localize-frames M``, 0 skips it) measures ``transcamp localize`` as a whole
process, from images on disk to the poses file: ``M`` frames rendered at ``--size``, a run of the
packaged ``--localize-config`` (untrained: speed does not depend on the weights), a fresh cache,
``--sequential`` and ``--unordered`` alternating, ``--localize-repeats`` times each; frames/s =
``M`` / wall time (median, min, max), next to the start-up time in a fresh process (``import
transcamp.localize``, with and without the PyTorch modules).

Times are medians over ``--repeats`` runs (after one warm-up for the networks); memory is the peak over the timed
runs: on CUDA ``torch.cuda.max_memory_allocated``, on CPU the peak resident-set growth sampled
from ``/proc/self/statm`` (``peak_rss_delta_mb``; ``resource.getrusage`` elsewhere) plus the
``tracemalloc`` peak of Python/numpy allocations. Targets (the project's): the network after
the backbone (graph + temporal layers) adds at most 15 % to the backbone's time per frame at
``N = 8``; end-to-end localisation reaches 5 frames/s. When a target is missed the JSON gets a
``profile`` of one end-to-end window (cProfile, top functions by own time).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from transcamp.batch import to_tensors
from transcamp.bench.refine_speed import format_refine, measure_refine
from transcamp.cliargs import default_capture_data, parse_size
from transcamp.config import load_config
from transcamp.config_keys import ANCHORS_OFF, DEFAULTS
from transcamp.embeddings import BackboneEncoder, torch_threads
from transcamp.errors import TransCampError
from transcamp.exported import bank_path, network_path
from transcamp.graph.cache import GraphSettings
from transcamp.graph.features import extract, load_gray
from transcamp.graph.matching import match_pair
from transcamp.graph.viewgraph import build_graph, collate
from transcamp.hardware import cpu_model, machine_report, resolve_device
from transcamp.localize import read_engine
from transcamp.metrics import json_safe
from transcamp.model import build_backbone, build_model
from transcamp.model.backbones import OUT_DIMS
from transcamp.model.build import build_network, model_config
from transcamp.model.runtime import describe, installed, resolve_runtime, resolve_threads
from transcamp.preprocess import ImageNormalizer, PoseNormalizer, load_image
from transcamp.runs import save_checkpoint, write_run_files
from transcamp.synth import synthesize

OVERHEAD_LIMIT = 0.15
FPS_TARGET = 5.0
NETWORKS = {"posenet": "posenet", "transcamp": "transcamp", "transcamp_no_temporal": "graph"}
RUNTIME_ROWS = ("torch_contiguous", "torch", "onnxruntime", "openvino")
LOCALIZE_MODES = ("sequential", "unordered")
# the engine a localize named in its poses file -> how the record says it (localizer.Localizer.from_run)
ENGINE_NAMES = {"onnxruntime": "ONNX Runtime, from the run's cached export (no torch imported)",
                "pytorch": "PyTorch"}


class PeakMemory:
    """Peak memory growth of a block: CUDA allocator, or sampled RSS and tracemalloc on CPU.

    ``python=False`` leaves tracemalloc off (it slows Python-heavy blocks such as training);
    ``interval``: seconds between RSS samples.
    """

    def __init__(self, device, python: bool = True, interval: float = 0.001):
        self.device = device
        self.python, self.interval = python, interval
        self.rss_mb = None
        self.py_mb = None
        self.cuda_mb = None

    @staticmethod
    def _rss() -> int:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _sample(self) -> None:
        while not self._stop.is_set():
            self._peak = max(self._peak, self._rss())
            self._stop.wait(self.interval)

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._cuda0 = torch.cuda.memory_allocated(self.device)
        self._base = self._peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        if self.python:
            tracemalloc.start()
        return self

    def __exit__(self, *exc):
        py_peak = 0
        if self.python:
            _, py_peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, self._rss())
        self.rss_mb = (self._peak - self._base) / 2**20
        self.py_mb = py_peak / 2**20
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.cuda_mb = (torch.cuda.max_memory_allocated(self.device) - self._cuda0) / 2**20
        return False

    def as_dict(self) -> dict:
        out = {"peak_rss_delta_mb": round(self.rss_mb, 2), "tracemalloc_peak_mb": round(self.py_mb, 2)}
        if self.cuda_mb is not None:
            out["cuda_peak_allocated_mb"] = round(self.cuda_mb, 2)
        return out


def timed(fn: Callable[[], object], repeats: int, device, frames: int, warmup: bool = True) -> tuple[dict, object]:
    """Median seconds of ``fn`` over ``repeats`` runs (after a warm-up), its peak memory, its last result."""

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    if warmup:
        fn()
        sync()
    seconds = []
    with PeakMemory(device) as mem:
        for _ in range(repeats):
            t0 = time.perf_counter()
            value = fn()
            sync()
            seconds.append(time.perf_counter() - t0)
    s = statistics.median(seconds)
    return {"seconds": s, "ms_per_frame": 1000 * s / frames, "fps": frames / s if s > 0 else float("inf"),
            **mem.as_dict()}, value


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, frames: int) -> dict:
    """Median (and range of) ms per frame of each ``fn``, timed in turn (rotating order) after a warm-up each."""
    for fn in fns.values():
        fn()
    seconds: dict[str, list[float]] = {k: [] for k in fns}
    keys = list(fns)
    for r in range(repeats):
        for k in keys[r % len(keys):] + keys[:r % len(keys)]:
            t0 = time.perf_counter()
            fns[k]()
            seconds[k].append(time.perf_counter() - t0)
    out = {}
    for k, v in seconds.items():
        s = statistics.median(v)
        out[k] = {"seconds": s, "ms_per_frame": 1000 * s / frames, "fps": frames / s if s > 0 else float("inf"),
                  "ms_per_frame_range": [1000 * min(v) / frames, 1000 * max(v) / frames]}
    return out


def render_frames(folder: Path, count: int, size: tuple[int, int], seed: int = 0) -> list[Path]:
    """``count`` consecutive frames of the synthetic scene (one hand-held sequence)."""

    synthesize(folder, seed=seed, num_sequences=1, frames_per_sequence=count, test_sequences=0, size=size,
               depth=False)
    return sorted((folder / "seq-01").glob("frame-*.color.png"))


class Pipeline:
    """The stages of one window, from image files to poses."""

    def __init__(self, paths: list[Path], backbone_name: str, weights: str, device, graph_settings, model_cfg: dict,
                 short_side: int, runtime: str | None = None, backbone_threads: int | None = None,
                 compare_runtimes: bool = True):
        self.device = device
        self.settings = graph_settings
        self.backbone_threads = resolve_threads(backbone_threads)
        self.runtime = resolve_runtime(runtime, device, weights)
        names = [r for r in RUNTIME_ROWS[1:] if r == self.runtime or (compare_runtimes and device.type == "cpu"
                                                                      and installed(r))]
        self.encoders = {r: BackboneEncoder(backbone_name, weights, short_side, device, r, self.backbone_threads)
                         for r in names}
        self.backbone = build_backbone(backbone_name, weights, "all").to(device).eval()
        norm = ImageNormalizer.for_backbone(backbone_name)
        self.images = [load_image(p, short_side) for p in paths]
        self.image_tensors = torch.stack([norm(img) for img in self.images])
        self.paths = paths
        self.K = np.loadtxt(paths[0].parents[1] / "intrinsics.txt") if graph_settings.use_intrinsics else None
        dim = self.backbone.out_dim
        self.networks = {key: build_model(variant, backbone="none", feature_dim=dim, **model_cfg).to(device).eval()
                         for key, variant in NETWORKS.items()}

    def features(self, n: int) -> list:
        s = self.settings
        out = []
        for p in self.paths[:n]:
            gray, scale = load_gray(p, s.long_side)
            kp = extract(gray, s.features, s.max_keypoints)
            kp.scale = scale
            out.append(kp)
        return out

    def matching(self, keypoints: list):
        s = self.settings
        n = len(keypoints)
        matches = {(i, j): match_pair(keypoints[i], keypoints[j], K_i=self.K, K_j=self.K, **s.match_kwargs())
                   for i in range(n) for j in range(i + 1, n)}
        return build_graph([kp.size for kp in keypoints], matches, s.corr_per_edge)

    def embed(self, n: int, runtime: str | None = None):
        """Pooled features of the first ``n`` images (uint8 on disk -> features) in ``runtime`` (default: auto's)."""
        if runtime == "torch_contiguous":  # the first PyTorch path: contiguous tensors, no_grad
            with torch.no_grad(), torch_threads(self.backbone_threads):
                return self.backbone(self.image_tensors[:n].to(self.device))[0]
        return self.encoders[runtime or self.runtime].encode(self.images[:n]).to(self.device)

    def runtime_rows(self) -> list[str]:
        return (["torch_contiguous"] if self.device.type == "cpu" else []) + list(self.encoders)

    def batch(self, graph, feats) -> dict:
        batch = to_tensors(collate([graph]))
        n = feats.shape[0]
        batch["features"] = feats.reshape(1, n, -1).float()
        batch["order"] = torch.arange(n).reshape(1, n)
        return {k: v.to(self.device) for k, v in batch.items()}

    def network(self, key: str, batch: dict):
        with torch.no_grad():
            return self.networks[key](batch)

    def end_to_end(self, n: int):
        graph = self.matching(self.features(n))
        return self.network("transcamp", self.batch(graph, self.embed(n)))


def profile_window(pipe: Pipeline, n: int, top: int = 12) -> dict:
    """cProfile of one end-to-end window: the functions with the most own time."""
    prof = cProfile.Profile()
    prof.enable()
    pipe.end_to_end(n)
    prof.disable()
    stats = pstats.Stats(prof)
    total = sum(v[2] for v in stats.stats.values())
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]
    entries = [{"function": f"{Path(f).name}:{line}({name})", "calls": int(v[1]), "own_seconds": round(v[2], 4),
                "share": round(v[2] / total, 3) if total else None} for (f, line, name), v in rows]
    return {"window": n, "total_seconds": round(total, 4), "top_own_time": entries}


def startup_seconds(network: bool = True) -> float:
    """Wall time of a fresh process that loads ``transcamp localize``'s modules (the command's
    start-up, which it spends describing the images in a thread): with torch and the network
    modules that a run in PyTorch loads, or (``network=False``) only those of a run that predicts
    from its ONNX export."""
    code = "import transcamp.localize" + ("; import transcamp.export, transcamp.model.build" if network else "")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return time.perf_counter() - t0


def untrained_run(run_dir: Path, config: str, data_root: Path) -> Path:
    """A run folder of the packaged ``config`` with untrained weights (for timing only).

    Without anchors (``model.anchor``): an untrained run has no training frames for a bank, so the
    localize figure leaves out the anchors' matching (``TransCamP.anchors_per_node()`` pairs per frame)."""
    cfg = load_config(config, [f"data.root={data_root}", "train.steps=1", *ANCHORS_OFF])
    mc = model_config(cfg)
    dim = OUT_DIMS[cfg["backbone"]["name"]]
    net = build_network(cfg["model"]["variant"], mc, dim, cfg["backbone"])
    run_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run_dir / "checkpoint.pt", {"variant": cfg["model"]["variant"], "model": net.state_dict(),
                                                "model_config": mc, "feature_dim": dim, "step": 0, "config": cfg})
    write_run_files(run_dir, cfg, PoseNormalizer())
    return run_dir


def measure_localize(run_dir: Path, scene: Path, frames: int, repeats: int, modes=LOCALIZE_MODES,
                     progress: bool = True) -> dict:
    """``transcamp localize`` of the ``frames`` images of ``scene/seq-01`` as a whole process, per mode.

    A first, untimed run writes the network's ONNX export (``transcamp.exported``; its wall time is
    ``first_run_seconds``), as a user's first localize of a run does; the export is removed afterwards."""
    out: dict = {"frames": frames, "startup_seconds": [], "startup_exported_seconds": [], "definition": (
        "wall time of `python -m transcamp localize` (fresh process, fresh cache) from images on disk to the poses "
        "file, after a first run that cached the network's ONNX export; fps = frames / wall time")}
    walls: dict[str, list[float]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="transcamp-localize-bench-") as tmp:
        for r in range(-1, repeats):
            for mode in modes[:1] if r < 0 else modes:
                cmd = [sys.executable, "-m", "transcamp", "localize", "--checkpoint", str(run_dir), "--images",
                       str(scene / "seq-01"), "--glob", "*.color.png", "--intrinsics", str(scene / "intrinsics.txt"),
                       "--out", str(Path(tmp) / f"{mode}-{r}.txt"), f"--{mode}", "--device", "cpu", "--quiet"]
                if progress:
                    label = "first run (export)" if r < 0 else f"{r + 1}/{repeats}"
                    print(f"[bench speed] localize {mode} {label} ...", file=sys.stderr, flush=True)
                t0 = time.perf_counter()
                done = subprocess.run(cmd, capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if done.returncode != 0:
                    raise TransCampError(f"bench speed: transcamp localize failed: {done.stderr.strip()[-2000:]}")
                if r < 0:
                    out["first_run_seconds"] = wall
                    out["network"] = ENGINE_NAMES.get(read_engine(Path(tmp) / f"{mode}-{r}.txt"), "unknown")
                    continue
                walls[mode].append(wall)
            if r >= 0:
                out["startup_seconds"].append(startup_seconds())
                out["startup_exported_seconds"].append(startup_seconds(network=False))
    network_path(run_dir).unlink(missing_ok=True)
    bank_path(network_path(run_dir)).unlink(missing_ok=True)
    out["command"] = " ".join(cmd[2:]).replace(str(Path(tmp)), "OUT")
    for mode, v in walls.items():
        med = statistics.median(v)
        out[mode] = {"seconds": v, "median_seconds": med, "fps": frames / med,
                     "fps_range": [frames / max(v), frames / min(v)]}
    return out


def bench(windows: list[int], repeats: int = 3, device: str = "auto", size: tuple[int, int] = (341, 256),
          backbone: str = "efficientnet_lite0", weights: str = "imagenet", model_cfg: dict | None = None,
          features: str = "sift", max_keypoints: int = 1024, threads: int | None = None, profile: bool = True,
          progress: bool = True, runtime: str | None = None, backbone_threads: int | None = None,
          localize_frames: int = 0, localize_repeats: int = 3, localize_config: str = "synth",
          localize_modes=LOCALIZE_MODES, refine_capture: str | None = None, data: Path | None = None,
          refine_frames: int | None = None) -> dict:
    """Measure every stage at every window size (and ``transcamp localize``); returns the JSON-ready result.

    ``threads``: PyTorch's threads for the networks (None: PyTorch's default); the backbone runs
    with ``backbone_threads`` (None: the usable cores) in ``runtime`` (None: auto).
    ``refine_capture``: also time the refine stage on that capture under ``data``
    (``bench.refine_speed``; at most ``refine_frames`` test frames).
    """

    if not windows or any(n < 1 for n in windows):
        raise TransCampError(f"--windows must be positive integers, got {windows}")
    if repeats < 1:
        raise TransCampError(f"--repeats must be >= 1, got {repeats}")
    if localize_frames < 0 or localize_frames == 1 or localize_repeats < 1:
        raise TransCampError(f"--localize-frames must be 0 or >= 2 and --localize-repeats >= 1, got "
                             f"{localize_frames} and {localize_repeats}")
    if threads:
        torch.set_num_threads(threads)
    dev = resolve_device(device)
    model_cfg = dict(model_cfg or {})
    settings = GraphSettings(features=features, max_keypoints=max_keypoints, long_side=max(size))
    result: dict = {
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "hardware": machine_report(), "torch_threads": torch.get_num_threads(), "image_size": list(size),
        "backbone": backbone, "graph_settings": settings.to_dict(), "repeats": repeats,
        "model": {"defaults": "transcamp.model.ModelConfig", **model_cfg},
        "command": ("transcamp bench speed " + " ".join(sys.argv[3:])) if sys.argv[1:3] == ["bench", "speed"]
        else None,
        "windows": {},
    }
    with tempfile.TemporaryDirectory(prefix="transcamp-speed-") as tmp:
        paths = render_frames(Path(tmp) / "scene", max(max(windows), 2, localize_frames), size)
        short = min(size)
        pipe = Pipeline(paths, backbone, weights, dev, settings, model_cfg, short, runtime, backbone_threads)
        result["backbone_runtime"] = describe(pipe.runtime, pipe.backbone_threads)
        result["backbone_threads"] = pipe.backbone_threads
        result["model"]["parameters"] = {k: int(sum(p.numel() for p in m.parameters()))
                                         for k, m in pipe.networks.items()}
        for n in windows:
            if progress:
                print(f"[bench speed] window {n} ...", file=sys.stderr, flush=True)
            row: dict = {}
            row["backbone"], feats = timed(lambda n=n: pipe.embed(n), repeats, dev, n)
            row["backbone"]["runtime"] = pipe.runtime
            row["backbone_runtimes"] = interleaved(
                {r: (lambda n=n, r=r: pipe.embed(n, r)) for r in pipe.runtime_rows()}, repeats, n)
            row["features"], kps = timed(lambda n=n: pipe.features(n), repeats, dev, n, warmup=False)
            row["matching"], graph = timed(lambda kps=kps: pipe.matching(kps), repeats, dev, n, warmup=False)
            row["matching"].update(pairs=n * (n - 1) // 2, edges=graph.num_edges)
            graph_ms = row["features"]["ms_per_frame"] + row["matching"]["ms_per_frame"]
            row["graph_construction"] = {"ms_per_frame": graph_ms, "fps": 1000.0 / max(graph_ms, 1e-9)}
            batch = pipe.batch(graph, feats)
            for key in NETWORKS:
                row[key] = timed(lambda key=key, batch=batch: pipe.network(key, batch), repeats, dev, n)[0]
            parts = ("features", "matching", "backbone", "transcamp")
            stages_ms = sum(row[k]["ms_per_frame"] for k in parts)
            row["stages_sum"] = {"ms_per_frame": stages_ms, "fps": 1000.0 / max(stages_ms, 1e-9),
                                 "definition": "sum of the stage medians " + " + ".join(parts)}
            row["end_to_end"] = timed(lambda n=n: pipe.end_to_end(n), repeats, dev, n, warmup=False)[0]
            row["end_to_end"]["definition"] = ("one window measured as a whole: features, matching of every pair, "
                                               "backbone, TransCamP network (images already decoded)")
            bb = row["backbone"]["ms_per_frame"]
            row["network_overhead_vs_backbone"] = {
                key: row[key]["ms_per_frame"] / bb if bb > 0 else None for key in NETWORKS}
            result["windows"][str(n)] = row
        ref = "8" if "8" in result["windows"] else str(min(windows))
        r = result["windows"][ref]
        overhead = r["network_overhead_vs_backbone"]["transcamp"]
        e2e = r["end_to_end"]["fps"]
        result["targets"] = {
            "window": int(ref),
            "graph_temporal_overhead": {"value": overhead, "limit": OVERHEAD_LIMIT,
                                        "met": bool(overhead <= OVERHEAD_LIMIT),
                                        "definition": "TransCamP network time (after the backbone) / backbone time, "
                                                      "per frame"},
            "end_to_end_fps": {"value": e2e, "limit": FPS_TARGET, "met": bool(e2e >= FPS_TARGET),
                               "definition": "one window measured end to end (features, matching, backbone, "
                                             "TransCamP network), frames/s"},
        }
        targets = result["targets"]
        missed = not (targets["graph_temporal_overhead"]["met"] and targets["end_to_end_fps"]["met"])
        if profile and missed:
            result["profile"] = profile_window(pipe, int(ref))
        if localize_frames:
            run_dir = untrained_run(Path(tmp) / "run", localize_config, Path(tmp) / "scene")
            loc = measure_localize(run_dir, Path(tmp) / "scene", localize_frames, localize_repeats, localize_modes,
                                   progress)
            loc.update(config=localize_config, image_size=list(size))
            result["localize"] = loc
            fps = min(loc[m]["fps"] for m in localize_modes)
            result["targets"]["localize_fps"] = {
                "value": fps, "limit": FPS_TARGET, "met": bool(fps >= FPS_TARGET),
                "definition": "transcamp localize as a whole process (median over repeats, the slower mode), frames/s"}
        if refine_capture:
            result["refine"] = measure_refine(refine_capture, data or default_capture_data(), Path(tmp) / "cache",
                                              repeats, refine_frames, progress=progress)
            result["targets"]["refine_ms_per_frame"] = result["refine"]["target"]
    return result


def format_result(result: dict) -> str:
    """A table of ms/frame per stage and window, and the targets."""
    keys = ["backbone", "features", "matching", "posenet", "transcamp", "transcamp_no_temporal", "end_to_end"]
    lines = [f"device {result['device']} ({result['device_name']}), {result['torch_threads']} threads, "
             f"images {result['image_size'][0]}x{result['image_size'][1]}; ms per frame (fps end to end)",
             f"{'N':>4}" + "".join(f"{k:>24}" for k in keys)]
    for n, row in result["windows"].items():
        lines.append(f"{n:>4}" + "".join(f"{row[k]['ms_per_frame']:>24.2f}" for k in keys[:-1])
                     + f"{row['end_to_end']['ms_per_frame']:>14.2f} ({row['end_to_end']['fps']:.1f}/s)")
    t = result["targets"]
    o, f = t["graph_temporal_overhead"], t["end_to_end_fps"]
    lines.append(f"target at N={t['window']}: network overhead {100 * o['value']:.1f} % of the backbone "
                 f"(limit {100 * o['limit']:.0f} %: {'met' if o['met'] else 'MISSED'}); end to end "
                 f"{f['value']:.2f} frames/s (target {f['limit']:g}: {'met' if f['met'] else 'MISSED'})")
    rows = result["windows"].values()
    rt_keys = [k for k in RUNTIME_ROWS if any(k in row.get("backbone_runtimes", {}) for row in rows)]
    if rt_keys:
        lines.append(f"backbone ms per frame by runtime ({result.get('backbone_threads')} threads; "
                     f"used: {result.get('backbone_runtime')})")
        lines.append(f"{'N':>4}" + "".join(f"{k:>20}" for k in rt_keys))
        for n, row in result["windows"].items():
            rts = row.get("backbone_runtimes", {})
            lines.append(f"{n:>4}" + "".join(f"{rts[k]['ms_per_frame']:>20.1f}" if k in rts else f"{'-':>20}"
                                             for k in rt_keys))
    loc = result.get("localize")
    if loc:
        modes = [m for m in LOCALIZE_MODES if m in loc]
        lines.append(f"transcamp localize, {loc['frames']} frames {loc['image_size'][0]}x{loc['image_size'][1]} "
                     f"({loc['config']} run), whole process: " + "; ".join(
                         f"{m} {loc[m]['fps']:.2f} frames/s ({lo:.2f}-{hi:.2f}, {loc[m]['median_seconds']:.1f} s)"
                         for m in modes for lo, hi in [loc[m]["fps_range"]])
                     + f"; start-up {statistics.median(loc['startup_seconds']):.1f} s with torch, "
                     f"{statistics.median(loc['startup_exported_seconds']):.1f} s without")
        t = result["targets"]["localize_fps"]
        lines.append(f"target: localize {t['value']:.2f} frames/s (target {t['limit']:g}: "
                     f"{'met' if t['met'] else 'MISSED'})")
    if "refine" in result:
        lines.append(format_refine(result["refine"]))
    if "profile" in result:
        lines.append(f"profile of one window (N={result['profile']['window']}), top own time:")
        for e in result["profile"]["top_own_time"][:8]:
            lines.append(f"  {e['own_seconds']:8.3f} s  {100 * (e['share'] or 0):5.1f} %  {e['function']}")
    return "\n".join(lines)


def _parse_windows(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise TransCampError(f"--windows {text!r}: expected comma-separated integers, e.g. 8,16,32,64") from None
    if not out or any(n < 1 for n in out):
        raise TransCampError(f"--windows {text!r}: window sizes must be >= 1")
    return out


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/bench/speed.json"), help="JSON file to write")
    parser.add_argument("--windows", default="8,16,32,64", help="window sizes N (default 8,16,32,64)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (default 3)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--threads", type=int, default=DEFAULTS["train"]["threads"] or 0,
                        help="PyTorch CPU threads of the networks (default: train.threads' default, 1; 0: PyTorch's "
                             "choice)")
    parser.add_argument("--backbone-threads", type=int, default=0,
                        help="threads of the backbone (default: the usable cores)")
    parser.add_argument("--runtime", default=None, choices=("auto", "torch", "onnxruntime", "openvino"),
                        help="backbone runtime of the pipeline (default: $TRANSCAMP_RUNTIME or auto); every installed "
                             "runtime is timed side by side anyway")
    parser.add_argument("--localize-frames", type=int, default=51, metavar="M",
                        help="time `transcamp localize` of M rendered frames as a whole process (0: skip; default 51)")
    parser.add_argument("--localize-repeats", type=int, default=3, help="runs per localize mode (default 3)")
    parser.add_argument("--localize-config", default="synth",
                        help="packaged config of the (untrained) run localize uses (default synth; kitti for "
                             "KITTI-size images)")
    parser.add_argument("--localize-modes", default="sequential,unordered", help="localize modes to time")
    parser.add_argument("--refine-capture", default="fox", metavar="SPEC",
                        help="time the refine stage on this capture (packaged spec name or file; default fox; "
                             "none: skip)")
    parser.add_argument("--refine-frames", type=int, default=0, metavar="Q",
                        help="refine at most Q test frames of the capture (default: all)")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder of the captures (default: data/, else ../shared/data)")
    parser.add_argument("--size", default="341x256", help="image size WxH (default 341x256, the paper's)")
    parser.add_argument("--backbone", default="efficientnet_lite0", help="backbone (default efficientnet_lite0)")
    parser.add_argument("--features", default="sift", choices=("sift", "orb"))
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--hidden-dim", type=int, default=None, help="model hidden size (default ModelConfig's)")
    parser.add_argument("--no-profile", action="store_true", help="no cProfile section when a target is missed")


def run(args: argparse.Namespace) -> int:
    model_cfg = {"hidden_dim": args.hidden_dim} if args.hidden_dim else {}
    modes = [m.strip() for m in args.localize_modes.split(",") if m.strip()]
    if not modes or any(m not in LOCALIZE_MODES for m in modes):
        raise TransCampError(f"--localize-modes {args.localize_modes!r}: choose from {', '.join(LOCALIZE_MODES)}")
    result = bench(_parse_windows(args.windows), args.repeats, args.device, parse_size(args.size, "--size"),
                   args.backbone, model_cfg=model_cfg, features=args.features, max_keypoints=args.max_keypoints,
                   threads=args.threads or None, profile=not args.no_profile, runtime=args.runtime,
                   backbone_threads=args.backbone_threads or None, localize_frames=args.localize_frames,
                   localize_repeats=args.localize_repeats, localize_config=args.localize_config, localize_modes=modes,
                   refine_capture=None if args.refine_capture in ("", "none") else args.refine_capture,
                   data=args.data, refine_frames=args.refine_frames or None)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    print(format_result(result))
    print(f"wrote {args.out}")
    return 0
