"""`transcamp demo`: the whole pipeline on the built-in synthetic scene, TransCamP against PoseNet
and nearest-image retrieval.

Stages, each skipped when its result is already in ``--out`` (so an interrupted demo resumes):

1. ``synth`` – render the scene into ``OUT/scene`` (7Scenes layout);
2. ``prepare`` – embeddings, features and matches of both splits into ``OUT/cache``
   (``data.load_parts``; training and evaluation read them back);
3. ``train`` – ``transcamp`` and ``posenet`` with the packaged ``synth`` config into
   ``OUT/runs/VARIANT`` (resumed from its checkpoint when cut short). On a CPU with two or more
   cores, PoseNet trains in a second process while TransCamP trains, and that process then
   builds the map of the training views that ``--refine`` needs (each single-threaded);
4. ``eval`` – ``transcamp eval`` of both runs into ``OUT/eval/VARIANT``, and of the transcamp
   run with ``--refine`` (geometric refinement against the training views) into
   ``OUT/eval/transcamp-refine``, and of the ``retrieval`` baseline (the pose of the most
   similar training image: no training) into ``OUT/eval/retrieval``;
5. the side-by-side table (printed, ``OUT/table.txt``), ``OUT/summary.json`` (metrics, stage
   times), ``OUT/cdf.png`` (both methods, paper Fig. 4) and ``OUT/trajectory.png``.

``--out`` must be new, empty or a demo's folder (holding only the entries above); ``--force``
runs in any folder (writing only those entries). A demo folder of the other mode or seed is
refused: its scene is another one.

``--fast`` is a much smaller version (a tiny scene, a few steps) that checks the plumbing.
On CPU the demo runs PyTorch with ``--threads`` threads (default 1): on small, contended
machines several OpenMP threads spin against each other and training gets many times slower.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import signal
import time
from pathlib import Path

import cv2
import torch

from transcamp.config import cache_root, load_config
from transcamp.data import load_parts
from transcamp.datasets import load_section
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.hardware import resolve_device, single_threaded_children, usable_cores
from transcamp.io import OutputKind, check_output, write_atomic_text
from transcamp.metrics import json_safe
from transcamp.plots import plot_cdf, plot_trajectory
from transcamp.refine import RefineSettings
from transcamp.refine.runs import config_map
from transcamp.runs import checkpoint_step
from transcamp.synth import synthesize
from transcamp.training.loop import train
from transcamp.view import write_view

VARIANTS = ("transcamp", "posenet")
REFINED = "transcamp+refine"  # the transcamp run, evaluated with --refine (shown beside the raw poses)
BASELINE = "retrieval"        # nearest training image: no training, shown beside the networks
DEMO_FOLDER = OutputKind("a demo's outputs", folder=True, names=(
    "scene", "cache", "runs", "eval", "table.txt", "summary.json", "cdf.png", "trajectory.png", "view.html"))

SETTINGS = {
    "full": {"scene": {"num_sequences": 4, "frames_per_sequence": 100, "test_sequences": 1},
             "overrides": []},
    "fast": {"scene": {"num_sequences": 3, "frames_per_sequence": 12, "test_sequences": 1},
             "overrides": ["train.steps=12", "train.batch=4", "graph.window=4", "graph.max_keypoints=256",
                           "model.hidden_dim=32", "model.heads=2", "backbone.augment_copies=0"]},
}


def _scene(out: Path, params: dict, seed: int) -> tuple[Path, bool]:
    """Render the scene unless ``out/scene`` already holds it with the same parameters."""

    scene = out / "scene"
    meta = scene / "synth.json"
    if meta.is_file():
        have = json.loads(meta.read_text())
        want = dict(params, seed=seed)
        if all(have.get(k) == v for k, v in want.items()):
            return scene, False
        held = ", ".join(f"{k}={have.get(k)}" for k in want)
        raise TransCampError(f"--out {out}: {meta} holds another scene ({held}); "
                             "choose another --out for this demo mode")
    synthesize(scene, seed=seed, progress=False, **params)
    return scene, True


def demo_config(scene: Path, cache: Path, variant: str, mode: str, device: str) -> dict:
    """The packaged ``synth`` config pointed at the demo's scene and cache."""

    overrides = [f"data.root={scene}", f"cache.dir={cache}", f"model.variant={variant}",
                 f"train.device={device}"] + SETTINGS[mode]["overrides"]
    cfg = load_config("synth", overrides)
    steps = int(cfg["train"]["steps"])
    cfg = load_config(cfg, [f"train.eval_every={steps}", f"train.checkpoint_every={max(1, steps // 3)}"])
    return cfg


def _prepare(cfg: dict, device: str, progress: bool) -> str:
    """Embeddings and view-graph caches of both splits (what training would compute first)."""

    parts = load_parts(cfg, cache_root(cfg), torch.device(device), progress, need_graph=True)
    st = parts[0].graph.summary
    if not st:
        return f"{len(parts[0].train)} train + {len(parts[0].test)} test frames"
    return (f"{len(parts[0].train)} train + {len(parts[0].test)} test frames; train graph: {st['num_edges']} edges of "
            f"{st['num_pairs']} pairs, {st['isolated_frames']} isolated frames")


def _train(cfg: dict, run_dir: Path, progress: bool) -> str:
    """Train, resume or skip a run; returns what was done."""

    steps = int(cfg["train"]["steps"])
    if (run_dir / "checkpoint.pt").is_file():
        done = checkpoint_step(run_dir)
        if done >= steps or cfg["model"]["variant"] == BASELINE:  # retrieval: stored at step 0, nothing to train
            return f"reused (step {done})"
        train(cfg, run_dir, resume=True, progress=progress)
        return f"resumed from step {done}"
    train(cfg, run_dir, progress=progress)
    return "trained"


def _side_job(cfg: dict, run_dir: str, map_cfg: dict) -> dict:
    """The second process of the demo: train PoseNet, then build the refinement map of the
    training views (``map_cfg``: the TransCamP run's config, whose ``refine`` and ``graph``
    sections ``eval --refine`` reads); returns what it did and the seconds of each part."""
    cv2.setNumThreads(1)  # one thread for everything (OpenMP and OpenBLAS: single_threaded_children)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    action = _train(cfg, Path(run_dir), progress=False)
    t1 = time.perf_counter()
    train = load_section(map_cfg["data"]).split("train")
    config_map(map_cfg["graph"], train, RefineSettings.from_config(map_cfg["refine"]), cache_root(map_cfg),
               progress=False)
    return {"action": action, "train_seconds": t1 - t0, "map_seconds": time.perf_counter() - t1}


def _fmt(v, digits: int = 3) -> str:
    return "n/a" if v is None or v != v else f"{v:.{digits}f}"


def side_by_side(summaries: dict[str, dict]) -> str:
    """Table: one column per method, rows median/mean translation and rotation, recall levels."""
    labels = list(summaries)
    first = summaries[labels[0]]
    u = first["units"]["translation"]
    rows = [(f"median translation [{u}]", "median_translation_error", 3),
            (f"mean translation [{u}]", "mean_translation_error", 3),
            ("median rotation [deg]", "median_rotation_error_deg", 2),
            ("mean rotation [deg]", "mean_rotation_error_deg", 2)]
    width = max(12, *(len(lab) for lab in labels))
    lines = [f"{'':28}" + "".join(f"{lab:>{width + 2}}" for lab in labels)]
    for title, key, d in rows:
        lines.append(f"{title:28}" + "".join(f"{_fmt(summaries[lab][key], d):>{width + 2}}" for lab in labels))
    for th in first["thresholds"]:
        title = f"recall {th['translation']:g} {u}, {th['rotation_deg']:g} deg [%]"
        vals = [100 * summaries[lab]["recall"][th["key"]] for lab in labels]
        lines.append(f"{title:28}" + "".join(f"{_fmt(v, 1):>{width + 2}}" for v in vals))
    lines.append(f"{'test frames':28}" + "".join(f"{summaries[lab]['num_frames']:>{width + 2}}" for lab in labels))
    return "\n".join(lines)


def _train_and_eval(configs: dict, out: Path, device: str, progress: bool, side, times: dict,
                    actions: dict) -> dict:
    """Train (or take from the second process, ``side``) and evaluate each variant and the retrieval
    baseline (the bar a pose regressor must clear, Sattler et al. 2019; nothing to train)."""
    results = {}
    for variant in (*VARIANTS, BASELINE):
        t0 = time.perf_counter()
        if variant == "posenet" and side is not None:
            done = side.get()
            actions["train_posenet"] = done["action"]
            times["train_posenet"], times["map"] = done["train_seconds"], done["map_seconds"]
            times["wait_second_process"] = time.perf_counter() - t0
            print(f"[demo] train posenet (second process): {done['action']} ({done['train_seconds']:.1f} s), "
                  f"then the map ({done['map_seconds']:.1f} s); waited {times['wait_second_process']:.1f} s",
                  flush=True)
        else:
            actions[f"train_{variant}"] = _train(configs[variant], out / "runs" / variant, progress)
            times[f"train_{variant}"] = time.perf_counter() - t0
            print(f"[demo] train {variant}: {actions[f'train_{variant}']} ({times[f'train_{variant}']:.1f} s)",
                  flush=True)
        t0 = time.perf_counter()
        results[variant] = evaluate_run(out / "runs" / variant, "test", out / "eval" / variant, device,
                                        progress=False)
        times[f"eval_{variant}"] = time.perf_counter() - t0
        print(f"[demo] eval {variant}: median {results[variant].summary['median_translation_error']:.3f} "
              f"{results[variant].units}, {results[variant].summary['median_rotation_error_deg']:.2f} deg "
              f"({times[f'eval_{variant}']:.1f} s)", flush=True)
    return results


def run_demo(out: str | Path = "runs/demo", fast: bool = False, device: str = "auto", threads: int | None = 1,
             seed: int = 0, progress: bool = True, force: bool = False) -> dict:
    """Run (or resume) the demo in ``out``; returns the summary written to ``out/summary.json``.
    ``force``: run in an ``out`` that holds other files too (:data:`DEMO_FOLDER`)."""

    if threads is not None:
        if threads < 1:
            raise TransCampError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    mode = "fast" if fast else "full"
    out = check_output(out, "--out", DEMO_FOLDER, force=force)
    out.mkdir(parents=True, exist_ok=True)
    device = str(resolve_device(device))
    start = time.perf_counter()
    times: dict[str, float] = {}
    actions: dict[str, str] = {}

    t0 = time.perf_counter()
    scene, rendered = _scene(out, SETTINGS[mode]["scene"], seed)
    times["synth"] = time.perf_counter() - t0
    actions["synth"] = "rendered" if rendered else "reused"
    print(f"[demo] scene {scene}: {actions['synth']} ({times['synth']:.1f} s)", flush=True)

    t0 = time.perf_counter()
    graph_stats = _prepare(demo_config(scene, out / "cache", VARIANTS[0], mode, device), device, progress)
    times["prepare"] = time.perf_counter() - t0
    print(f"[demo] prepare (embeddings, features, matches): {graph_stats} ({times['prepare']:.1f} s)", flush=True)

    configs = {v: demo_config(scene, out / "cache", v, mode, device) for v in (*VARIANTS, BASELINE)}
    pool = side = None
    posenet_done = checkpoint_step(out / "runs" / "posenet") >= int(configs["posenet"]["train"]["steps"])
    if device == "cpu" and usable_cores() >= 2 and not posenet_done:  # (a rerun: nothing for it to train)
        with single_threaded_children():
            # Ctrl-C reaches the first process only, which then ends the pool
            pool = mp.get_context("spawn").Pool(1, initializer=signal.signal, initargs=(signal.SIGINT, signal.SIG_IGN))
        side = pool.apply_async(_side_job, (configs["posenet"], str(out / "runs" / "posenet"), configs["transcamp"]))
        pool.close()
        print("[demo] train posenet, then the map of the training views: in a second process", flush=True)
    try:
        results = _train_and_eval(configs, out, device, progress, side, times, actions)
    finally:
        if pool is not None:
            pool.terminate()  # no-op once the second process is done; stops it when the first failed
            pool.join()


    t0 = time.perf_counter()
    refined = REFINED.removesuffix("+refine")
    results[REFINED] = evaluate_run(out / "runs" / refined, "test", out / "eval" / f"{refined}-refine", device,
                                    progress=False, refine=True)
    times["eval_refine"] = time.perf_counter() - t0
    share = results[REFINED].summary["refine"]["refined_share"]
    print(f"[demo] eval {REFINED} (map of the training views, then per-frame and window refinement): median "
          f"{results[REFINED].summary['median_translation_error']:.3f} {results[REFINED].units}, "
          f"{results[REFINED].summary['median_rotation_error_deg']:.2f} deg, {100 * share:.0f} % of frames refined "
          f"({times['eval_refine']:.1f} s)", flush=True)

    summaries = {v: r.summary for v, r in results.items()}
    table = side_by_side(summaries)
    units = results[VARIANTS[0]].units
    plot_cdf(out / "cdf.png", {v: (r.translation_errors, r.rotation_errors_deg) for v, r in results.items()},
             units=units, title="synthetic scene, test split: TransCamP (raw and refined) vs PoseNet and retrieval")
    plot_trajectory(out / "trajectory.png", results[VARIANTS[0]].t_gt, {v: r.t for v, r in results.items()},
                    units=units, title="synthetic scene, test trajectory (top-down)")
    t0 = time.perf_counter()
    view, notes = write_view(out / "runs" / refined, [results[v].out_dir for v in (REFINED, *VARIANTS[1:], BASELINE)],
                             out / "view.html")
    times["view"] = time.perf_counter() - t0
    for note in notes:
        print(f"[demo] view.html: {note}", flush=True)
    times["total"] = time.perf_counter() - start
    a, b, r = (summaries[v] for v in (*VARIANTS, BASELINE))
    beats = {"median_translation": a["median_translation_error"] < b["median_translation_error"],
             "median_rotation": a["median_rotation_error_deg"] < b["median_rotation_error_deg"]}
    beats_retrieval = {"median_translation": a["median_translation_error"] < r["median_translation_error"],
                       "median_rotation": a["median_rotation_error_deg"] < r["median_rotation_error_deg"]}
    summary = {"mode": mode, "device": device, "threads": torch.get_num_threads(), "seed": seed,
               "scene": str(scene), "seconds": {k: round(v, 2) for k, v in times.items()}, "actions": actions,
               "transcamp_beats_posenet": beats, "transcamp_beats_retrieval": beats_retrieval,
               "metrics": {v: {k: s[k] for k in ("median_translation_error", "mean_translation_error",
                                                  "median_rotation_error_deg", "mean_rotation_error_deg",
                                                  "recall", "num_frames")} for v, s in summaries.items()},
               "eval_dirs": {v: str(r.out_dir) for v, r in results.items()},
               "refine": {k: v for k, v in results[REFINED].summary["refine"].items() if k not in ("raw", "settings")}}
    write_atomic_text(out / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    write_atomic_text(out / "table.txt", table + "\n")
    print()
    print(table)
    print()
    verdict = "beats" if all(beats.values()) else "does not beat"
    verdict_r = "beats" if all(beats_retrieval.values()) else "does not beat"
    print(f"[demo] transcamp {verdict} posenet ({beats}) and {verdict_r} retrieval ({beats_retrieval}) on median "
          f"errors; total {times['total']:.1f} s; "
          f"wrote {out / 'table.txt'}, summary.json, cdf.png, trajectory.png, {view.name} (open it in a browser)")
    scale = float(configs["transcamp"]["model"].get("correction_scale", 1.0))
    if scale < 1.0:
        print(f"[demo] transcamp adds {scale:g} x its learned correction to the anchors' geometric start "
              "(model.correction_scale, chosen on the validation walks: docs/training.md, \"Shrinking the "
              "correction\")", flush=True)
    return summary


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="demo folder (default runs/demo)")
    parser.add_argument("--fast", action="store_true", help="a much smaller version (plumbing check, < 1 minute)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--threads", type=int, default=1,
                        help="PyTorch CPU threads (default 1; see the module docs); 0 keeps PyTorch's default")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--force", action="store_true", help="run in an --out folder that holds other files too")


def run(args: argparse.Namespace) -> int:
    if args.threads < 0:
        raise TransCampError(f"--threads must be >= 0 (0: PyTorch's default), got {args.threads}")
    run_demo(args.out, args.fast, args.device, args.threads or None, args.seed, progress=not args.quiet,
             force=args.force)
    return 0
