"""`transcamp bench accuracy`: every variant trained and evaluated on the real captures.

Each capture is a YAML spec (``bench.captures``: format, root, split rule, base config and
overrides, recall levels, validation rule); the packaged ones (``fox``, ``kitti_seq1``, ``roof``,
``bird``, ``synth``) are named with ``--captures``, any other spec file is given with
``--capture PATH``. For each capture the graph cache and the frozen-backbone embeddings are
prepared once (``data.load_parts``), then every variant and seed is trained with the same config
and budget (``training.loop.train``) and scored on the test frames by ``evaluate.evaluate_run`` (``transcamp eval``;
with ``--test-skip S`` its ``--skip S``: test windows take every S-th test frame, whatever
``graph.skip`` training used). Writes ``OUT/results.json``, ``OUT/results.md``
(one table per capture; with several seeds each figure is the mean over seeds, ± their standard
deviation) and ``OUT/<capture>_cdf.png`` (all variants, errors of all seeds pooled); each run
lives in ``OUT/<capture>/<variant>-seed<S>`` (``retrieval``: one run, it has no seed).

Resumable: a run whose ``bench.json`` exists is reused when its config matches, an unfinished
run resumes from its checkpoint; ``--force`` retrains. Settings that only change prediction
(``refine``, ``model.correction_scale`` and ``correction_threshold``) evaluate a trained run
again without training it. ``--validation`` benchmarks on the
training frames only (every k-th training frame held out, the same k as the protocol), for
choosing settings without looking at the test frames: the spec's validation rule becomes
``data.holdout_every`` (the test frames are left out), which works for every reader.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from transcamp.anchors import attach_anchors
from transcamp.bench.captures import CaptureSpec, load_spec, packaged_names, training_spread
from transcamp.bench.jobs import resolve_jobs, run_all
from transcamp.bench.records import bench_run, check_run_dir, reused_record
from transcamp.bench.report import aggregate, write_markdown
from transcamp.cliargs import default_capture_data
from transcamp.config import needs_graph
from transcamp.config_keys import VARIANTS
from transcamp.data import load_parts
from transcamp.errors import TransCampError
from transcamp.hardware import machine_report, resolve_device
from transcamp.mapping import MapRequest
from transcamp.metrics import DEFAULT_THRESHOLDS, json_safe
from transcamp.model.build import build_network, model_config
from transcamp.plots import plot_cdf
from transcamp.refine.runs import config_map
from transcamp.refine.settings import RefineSettings
from transcamp.view import write_view

DEFAULT_CAPTURES = "fox,kitti_seq1"
REFINE_SUFFIX = "+refine"  # VARIANT+refine: the same run, evaluated with `transcamp eval --refine`
AUTO = "auto"  # `transcamp map`'s choice on the capture's training split, in place of the spec's preset and overrides
BENCH_VARIANTS = VARIANTS + tuple(v + REFINE_SUFFIX for v in VARIANTS) + (AUTO,)
FAILURE_RULE = ("a frame a method does not localize counts as an infinite error (as hloc counts it); every "
                "variant here gives every frame a pose")
def _names(text: str, allowed, argument: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in items if s not in allowed]
    if bad or not items:
        raise TransCampError(
            f"{argument} {text!r}: unknown {', '.join(bad) or 'empty list'} "
            f"(choose from {', '.join(allowed)})"
        )
    return list(dict.fromkeys(items))


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise TransCampError(f"--seed {text!r}: expected an integer or a list like 0,1,2") from None
    if not seeds:
        raise TransCampError("--seed: no seed given")
    return list(dict.fromkeys(seeds))


def _capture_sets(sets: list[str], capture: str, names: list[str]) -> list[str]:
    """``--set KEY=V`` for every capture and ``--set CAPTURE:KEY=V`` for one."""
    out = []
    for text in sets:
        head, _, rest = text.partition("=")
        if ":" in head:
            name, key = head.split(":", 1)
            if name not in names:
                raise TransCampError(f"--set {text}: unknown capture {name!r} (one of {', '.join(names)})")
            if name == capture:
                out.append(f"{key}={rest}")
        else:
            out.append(text)
    return out


# --------------------------------------------------------------------------- command


def command_line(args: argparse.Namespace, captures: list[str], variants: list[str], seeds: list[int]) -> str:
    """The command that reproduces this benchmark (every option explicit)."""
    packaged = [c for c in captures if c in packaged_names() and not any(Path(p).stem == c for p in args.specs)]
    parts = [
        "transcamp",
        "bench",
        "accuracy",
        "--captures",
        ",".join(packaged),
        "--variants",
        ",".join(variants),
        "--seed",
        ",".join(map(str, seeds)),
    ]
    for path in args.specs:
        parts += ["--capture", str(path)]
    if args.data is not None:
        parts += ["--data", str(args.data)]
    parts += ["--out", str(args.out)]
    if args.steps is not None:
        parts += ["--steps", str(args.steps)]
    for text in args.overrides:
        parts += ["--set", text]
    parts += ["--test-skip", str(args.test_skip)] if args.test_skip is not None else []
    parts += ["--validation"] if args.validation else []
    parts += ["--device", args.device] if args.device != "auto" else []
    parts += ["--cache", str(args.cache)] if args.cache is not None else []
    parts += ["--threads", str(args.threads)] if args.threads != 1 else []
    parts += ["--jobs", str(args.jobs)] if args.jobs is not None else []
    return " ".join(shlex.quote(p) for p in parts)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", type=Path, default=None, help="folder of the captures (default: data/, else ../shared/data)"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("bench_accuracy"), help="output folder (default bench_accuracy)"
    )
    parser.add_argument(
        "--captures",
        default=None,
        help=f"comma-separated packaged captures, of {', '.join(packaged_names())} (default {DEFAULT_CAPTURES} "
        "when no --capture is given)",
    )
    parser.add_argument(
        "--capture",
        dest="specs",
        action="append",
        default=[],
        metavar="SPEC",
        help="a capture spec file (YAML, see transcamp.bench.captures; repeatable), after --captures",
    )
    parser.add_argument(
        "--variants", default=",".join(VARIANTS),
        help="comma-separated variants (default: every trained variant and retrieval); VARIANT+refine scores the "
        "same run with `transcamp eval --refine` (e.g. transcamp+refine, retrieval+refine); auto is `transcamp map`'s "
        "choice (presets trained on the capture's validation split, the chosen one on its training frames; the "
        "spec's preset and overrides unused, --steps its full training)"
    )
    parser.add_argument(
        "--steps", type=int, default=None, help="training steps of every variant (default: config's)"
    )
    parser.add_argument("--seed", default="0", help="seed, or several (0,1,2) to average over (default 0)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="[CAPTURE:]KEY=VALUE",
        help="config override for every variant (repeatable; CAPTURE: limits it to one capture)",
    )
    parser.add_argument(
        "--test-skip",
        type=int,
        default=None,
        metavar="S",
        help="test windows take every S-th test frame (default: the run's localize.skip, else graph.skip, as "
        "`transcamp eval`); with --set graph.skip=k-1 and --test-skip 1, training and test "
        "windows span the same capture time under the every-k-th protocol",
    )
    parser.add_argument(
        "--validation",
        action="store_true",
        help="train on part of the training frames, score on the rest (test frames unseen)",
    )
    parser.add_argument("--force", action="store_true", help="retrain and re-evaluate runs already in --out")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    parser.add_argument("--cache", type=Path, default=None, help="cache root (default OUT/cache)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: the models are tiny, and on shared cores several threads per "
        "process oversubscribe them: 100 kitti steps took 6 s with 1 thread, 122 s with 2 beside another job)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs trained at once, each in its own process (default: one per --threads usable cores on the "
        "CPU, 1 on a GPU); with several, no progress bars",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _budget(cfg: dict, test_skip: int | None) -> dict:
    keys = (
        ("steps", "train", "steps"),
        ("batch", "train", "batch"),
        ("windows_per_epoch", "train", "windows_per_epoch"),
        ("window", "graph", "window"),
        ("skip", "graph", "skip"),
        ("optimizer", "optim", "name"),
        ("lr_start", "optim", "lr_start"),
        ("lr_end", "optim", "lr_end"),
        ("weight_decay", "optim", "weight_decay"),
        ("backbone", "backbone", "name"),
        ("backbone_weights", "backbone", "weights"),
        ("short_side", "backbone", "short_side"),
    )
    return {name: cfg[section][key] for name, section, key in keys} | {"test_skip": test_skip}


def _prepare(cfg: dict, cache: Path, variants: list[str], device: str, progress: bool, record: Path):
    """Embeddings, view graphs, the anchors' pairs and the refinement's map of the capture, once for
    all variants; (parts, seconds to build)."""

    need_graph = any(needs_graph(v) for v in variants)
    print(
        f"[bench accuracy] caches (embeddings{', view graphs' if need_graph else ''}) in {cache}", flush=True
    )
    start = time.perf_counter()
    parts = load_parts(cfg, cache, resolve_device(str(device)), progress, need_graph)
    # the anchors' pairs and the refinement's map too, before runs side by side would each match them
    if need_graph and cfg["model"].get("anchor", "none") != "none" and cfg["model"].get("anchor_geometry"):
        net = build_network("transcamp", model_config(cfg), int(parts[0].train_feats.shape[-1]), cfg["backbone"])
        attach_anchors(net, parts, cfg["train"], cache, cfg["graph"], progress)
    if any(v.endswith(REFINE_SUFFIX) for v in variants):
        config_map(cfg["graph"], parts[0].train, RefineSettings.from_config(cfg.get("refine")), cache, progress)
    seconds = time.perf_counter() - start
    if record.is_file():
        seconds = json.loads(record.read_text())["seconds"]
    else:
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"seconds": seconds, "note": "first build of the caches in this --out"}))
    return parts, seconds


@dataclass
class CapturePlan:
    """One capture's results entry so far, and its runs: ``(variant, seed, bench_run's arguments)``."""

    entry: dict
    units: str
    test_frames: int
    recall_key: str
    level_keys: list[str]
    runs: list[tuple[str, int, tuple]] = field(default_factory=list)


def plan_capture(args, spec: CaptureSpec, names: list[str], variants: list[str], seeds: list[int], data: Path,
                 out: Path, cache: Path) -> CapturePlan:
    """Caches of one capture (prepared here, once for all variants), its entry and its runs."""
    capture = spec.name

    root = Path(spec.root) if Path(spec.root).is_absolute() else data / spec.root
    if not root.is_dir():
        raise TransCampError(f"{spec.path}: root: no folder {root} (scripts/get_data.sh fetches the captures into "
                             "data/; see --data)")
    if args.validation and spec.validation_every is None:
        raise TransCampError(f"--validation: {spec.path} has no validation rule (validation: {{every: K}})")
    user_sets = _capture_sets(args.overrides, capture, names)
    under = [f"cache.dir={cache}", f"train.device={args.device}"]
    under += [f"data.holdout_every={spec.validation_every}"] if args.validation else []
    under += [f"train.steps={args.steps}"] if args.steps is not None else []

    def config(variant: str, seed: int) -> dict:
        return spec.resolve(data, [*user_sets, f"model.variant={variant}", f"train.seed={seed}"], under)

    if AUTO in variants and args.validation:
        raise TransCampError("--variants auto: not with --validation (transcamp map holds out its own validation "
                             "frames of the training split)")

    def auto(seed: int) -> MapRequest:
        # map spaces its windows itself (mapping.window_sets): the rows' graph.skip is not passed on
        own = tuple(s for s in user_sets if s.split("=", 1)[0].strip() != "graph.skip")
        return MapRequest(data=spec.data_section(data), base=spec.config, sets=(f"cache.dir={cache}", *own,
                          f"train.seed={seed}"), steps=args.steps, holdout_every=spec.validation_every,
                          test_skip=args.test_skip)

    planned = []
    for variant in variants:
        base, refine = variant.removesuffix(REFINE_SUFFIX), variant.endswith(REFINE_SUFFIX)
        for seed in seeds[:1] if base == "retrieval" else seeds:
            run_dir = out / capture / (base if base == "retrieval" else f"{base}-seed{seed}")
            request = auto(seed) if base == AUTO else None
            planned.append((variant, seed, config("transcamp" if request else base, seed), run_dir, refine, request))
            if not args.force and request is None:  # a clash is reported before the caches are prepared
                check_run_dir(planned[-1][2], run_dir, refine)

    print(f"[bench accuracy] {capture}", flush=True)
    progress = not args.no_progress
    parts, prepare_seconds = _prepare(
        config("transcamp", seeds[0]), cache, variants, args.device, progress, out / capture / "prepare.json"
    )
    part = parts[0]
    levels, scale, scale_note = spec.metric_levels(part.units, training_spread(np.stack([f.t for f in part.train])))
    th = spec.recall
    thresholds = tuple(dict.fromkeys((th, *levels, *DEFAULT_THRESHOLDS)))
    entry: dict = {
        "spec": str(spec.path),
        "protocol": spec.protocol() + (f"; validation: every {spec.validation_every}th training frame held out, "
                                       "test frames unused" if args.validation else ""),
        "split_every": spec.split if isinstance(spec.split, int) else None,
        "units": part.units,
        "field_levels": [{"key": t.key, "translation": t.translation, "rotation_deg": t.rotation_deg}
                         for t in levels],
        "field_scale": {"units_per_metre": scale, "note": scale_note},
        "failures": FAILURE_RULE,
        "train_frames": len(part.train),
        "test_frames": len(part.test),
        "recall_threshold": {"key": th.key, "translation": th.translation, "rotation_deg": th.rotation_deg},
        "recall_note": spec.recall_note,
        "preset": spec.preset,
        "overrides": [*spec.overrides, *user_sets],
        "prepare_seconds": prepare_seconds,
        "budget": _budget(config("transcamp", seeds[0]), args.test_skip),
        "variants": {},
    }
    plan = CapturePlan(entry, part.units, len(part.test), th.key, [t.key for t in levels])
    del parts
    plan.runs = [(variant, seed, (cfg, run_dir, thresholds, args.device, args.force, progress, args.test_skip,
                                  refine, request)) for variant, seed, cfg, run_dir, refine, request in planned]
    return plan


def finish_capture(plan: CapturePlan, records: dict[tuple[str, int], dict], out: Path, capture: str,
                   validation: bool, seeds: list[int]) -> dict:
    """Aggregate one capture's runs and plot its CDF -> its results entry."""
    entry, curves = plan.entry, {}
    for variant in dict.fromkeys(v for v, _, _ in plan.runs):
        mine = [records[(variant, seed)] for v, seed, _ in plan.runs if v == variant]
        entry["variants"][variant] = aggregate(mine, plan.recall_key, plan.level_keys)
        curves[variant] = (
            np.concatenate([r["translation_errors"] for r in mine]),
            np.concatenate([r["rotation_errors_deg"] for r in mine]),
        )
    title = f"{capture}: {'validation' if validation else 'test'} errors, {plan.test_frames} frames" + (
        f" x {len(seeds)} seeds" if len(seeds) > 1 else ""
    )
    entry["cdf"] = str(plot_cdf(out / f"{capture}_cdf.png", curves, units=plan.units, title=title))
    entry["view"] = str(capture_view(plan, records, out, capture, seeds[0]))
    entry["seconds"] = entry["prepare_seconds"] + sum(  # (a +refine row scores a run trained for another row)
        v["eval_seconds"] + (0 if name.endswith(REFINE_SUFFIX) else v["train_seconds"])
        for name, v in entry["variants"].items()
    )
    return entry


def capture_view(plan: CapturePlan, records: dict[tuple[str, int], dict], out: Path, capture: str,
                 seed: int) -> Path:
    """``OUT/CAPTURE_view.html``: every variant's eval of ``seed`` (retrieval's only run) on one page,
    over the map and training cameras of the first variant's run (docs/view.md). A run's eval folder
    is the refined one where its record was refined (``+refine`` rows, and ``auto`` where map chose to)."""
    evals, first = [], None
    for variant, s, job in plan.runs:
        if s != seed and not variant.startswith("retrieval"):
            continue
        run_dir = job[1]
        first = first or run_dir
        evals.append(run_dir / ("eval-test-refine" if records[(variant, s)].get("refine") else "eval-test"))
    page, notes = write_view(first, list(dict.fromkeys(evals)), out / f"{capture}_view.html")
    for note in notes:
        print(f"[bench accuracy] {capture}: {page.name}: {note}", flush=True)
    return page


def _report_run(where: str, record: dict, reused: bool, units: str) -> None:
    s = record["summary"]
    print(
        f"[bench accuracy]   {where}{'reused' if reused else 'done'}: median "
        f"{s['median_translation_error']:.3f} {units}, {s['median_rotation_error_deg']:.2f} deg "
        f"(train {record['train_seconds']:.0f} s, eval {record['eval_seconds']:.0f} s)",
        flush=True,
    )


def run_plans(plans: dict[str, CapturePlan], jobs: int, threads: int) -> dict[str, dict]:
    """Train and score every planned run, ``jobs`` at a time (:mod:`transcamp.bench.jobs`); the
    ``+refine`` runs once the others have ended, since they score runs trained by those."""
    planned = [(capture, *run) for refine in (False, True) for capture, plan in plans.items()
               for run in plan.runs if run[2][7] is refine]
    records: dict[str, dict] = {c: {} for c in plans}
    order = []
    for capture, variant, seed, call in planned:  # runs already done are read here, with no worker started
        record = reused_record(*call)
        if record is None:
            order.append((capture, variant, seed, call))
            continue
        records[capture][(variant, seed)] = record
        _report_run(f"{capture} {variant} seed {seed} ", record, True, plans[capture].units)
    jobs = max(1, min(jobs, len(order)))
    if jobs > 1:  # (several runs at once: no progress bars, one line as each ends)
        order = [(c, v, s, (*a[:5], False, *a[6:])) for c, v, s, a in order]
        print(f"[bench accuracy] {len(order)} runs, {jobs} at a time", flush=True)
    count = [0]

    def started(i: int) -> None:
        capture, variant, seed, call = order[i]
        if jobs <= 1:
            print(f"[bench accuracy] ({i + 1}/{len(order)}) {capture} {variant} seed {seed}: {call[1]}", flush=True)

    def finished(i: int, result) -> None:
        capture, variant, seed, call = order[i]
        count[0] += 1
        where = "" if jobs <= 1 else f"({count[0]}/{len(order)}) {capture} {variant} seed {seed} "
        _report_run(where, *result, plans[capture].units)

    results = run_all(bench_run, [call for *_, call in order], jobs, threads, started, finished,
                      phases=[int(call[7]) for *_, call in order])
    for (capture, variant, seed, _), (record, _) in zip(order, results):
        records[capture][(variant, seed)] = record
    return records


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    packaged = args.captures if args.captures is not None else None if args.specs else DEFAULT_CAPTURES
    specs = [load_spec(n) for n in _names(packaged, packaged_names(), "--captures")] if packaged is not None else []
    specs += [load_spec(p) for p in args.specs]
    captures = [s.name for s in specs]
    if len(set(captures)) != len(captures):
        raise TransCampError(f"--captures/--capture: a capture is named twice ({', '.join(captures)})")
    variants = _names(args.variants, BENCH_VARIANTS, "--variants")
    seeds = _seeds(args.seed)
    for name in ("steps", "test_skip"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise TransCampError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.threads < 1:
        raise TransCampError(f"--threads must be positive, got {args.threads}")
    if args.jobs is not None and args.jobs < 1:
        raise TransCampError(f"--jobs must be positive, got {args.jobs}")
    jobs = resolve_jobs(args.jobs, args.threads, args.device)
    torch.set_num_threads(args.threads)
    data = (args.data or default_capture_data()).resolve()
    out = args.out.resolve()
    cache = (args.cache or out / "cache").resolve()
    out.mkdir(parents=True, exist_ok=True)
    results = {
        "command": command_line(args, captures, variants, seeds),
        "hardware": machine_report(),
        "seeds": seeds,
        "validation": bool(args.validation),
        "captures": {},
    }
    plans = {spec.name: plan_capture(args, spec, captures, variants, seeds, data, out, cache) for spec in specs}
    records = run_plans(plans, jobs, args.threads)
    for name, plan in plans.items():
        results["captures"][name] = finish_capture(plan, records[name], out, name, args.validation, seeds)
    results["jobs"] = jobs
    results["seconds_total"] = sum(c["seconds"] for c in results["captures"].values())
    results["seconds_this_invocation"] = time.perf_counter() - started
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=2) + "\n")
    md = write_markdown(out / "results.md", results)
    print(md.read_text())
    print(
        f"[bench accuracy] wrote {out / 'results.json'}, {md} and the CDF plots "
        f"({results['seconds_this_invocation']:.0f} s)"
    )
    return 0
