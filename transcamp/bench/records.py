"""One run of `transcamp bench accuracy`: train it (or resume it, or reuse it), evaluate it, and
keep its record (``bench.json``; ``bench-refine.json`` for a ``+refine`` row).

A run folder is reused when the config it was trained with matches, leaving out the settings in
:data:`IGNORED_KEYS` (where and how fast it computes) and the prediction-only ones
(:data:`IGNORED_SECTIONS`, :data:`PREDICTION_KEYS`): when only those differ it is evaluated again,
not trained again. A folder of another config is an error that names the difference.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import torch

from transcamp.bench.report import STATS
from transcamp.config import load_config, uses_anchors
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.io import write_atomic_json
from transcamp.metrics import json_safe
from transcamp.training.loop import train

# settings that change where or how fast a run computes, not what it computes
IGNORED_KEYS = (("train", "device"), ("cache", "dir"), ("train", "threads"), ("graph", "workers"),
                ("backbone", "runtime"), ("backbone", "threads"))
IGNORED_SECTIONS = ("refine",)  # settings that do not change what training computes
# prediction-only settings of an anchored model (docs/model.md, "Anchors"): a run trained with other
# values is reused, and evaluated again with these
PREDICTION_KEYS = (("model", "correction_scale"), ("model", "correction_threshold"))


def _plain(cfg: dict, prediction: bool = False) -> dict:
    """``cfg`` without the keys a comparison leaves out (``prediction``: the prediction-only ones are kept)."""
    cfg = json.loads(json.dumps(cfg, sort_keys=True, default=str))
    for section, key in IGNORED_KEYS + (() if prediction else PREDICTION_KEYS):
        cfg.get(section, {}).pop(key, None)
    for section in () if prediction else IGNORED_SECTIONS:
        cfg.pop(section, None)
    return cfg


def _correction(cfg: dict) -> dict | None:
    """``evaluate_run(correction=)`` of an anchored network's config (None for the other variants)."""
    model = cfg["model"]
    if not uses_anchors(model.get("anchor", "none"), model["variant"]):
        return None
    return {"scale": float(model.get("correction_scale", 1.0)),
            "threshold": float(model.get("correction_threshold", 0.0))}


def _plain_refine(cfg: dict) -> dict:
    """The refine settings a record was evaluated with (a refine evaluation is redone when they change)."""
    return json.loads(json.dumps(cfg.get("refine") or {}, sort_keys=True, default=str))


def _differences(a, b, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ; keys only one side has (a newer default) are not compared."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) & set(b)):
            out += _differences(a[key], b[key], f"{prefix}{key}.")
        return out
    return [] if a == b else [f"{prefix[:-1]} ({a!r} vs {b!r})"]


def config_differences(stored: dict, cfg: dict, prediction: bool = False) -> list[str]:
    """The dotted keys (with both values) where two configs differ in what training computes, leaving out
    where and how fast it runs; ``prediction``: the prediction-only settings too (refine, the correction)."""
    return _differences(_plain(stored, prediction), _plain(cfg, prediction))


def _check_same(stored: dict, cfg: dict, run_dir: Path) -> None:
    diff = config_differences(stored, cfg)
    if diff:
        raise TransCampError(
            f"{run_dir} holds a run of another configuration ({'; '.join(diff[:3])}): "
            "pass --force to retrain it or choose another --out"
        )


def _stored(cfg: dict, run_dir: Path, refine: bool) -> dict | None:
    """The run's stored record (for a ``+refine`` run whose record is missing: the trained run's,
    with no recall yet), checked to hold the same config; None when the run is new."""
    marker = run_dir / ("bench-refine.json" if refine else "bench.json")
    stored = json.loads(marker.read_text()) if marker.is_file() else None
    if stored is None and refine and (run_dir / "bench.json").is_file():
        stored = {**json.loads((run_dir / "bench.json").read_text()), "summary": {"recall": {}}}  # trained already
    if stored is not None:
        _check_same(stored["config"], cfg, run_dir)
    return stored


def check_run_dir(cfg: dict, run_dir: Path, refine: bool) -> None:
    """Raise as :func:`bench_run` would when ``run_dir`` holds a run (finished or cut short) of
    another config: called for every planned run before any cache is prepared."""
    if _stored(cfg, run_dir, refine) is None and (run_dir / "checkpoint.pt").is_file():
        _check_same(load_config(run_dir / "config.yaml"), cfg, run_dir)


def _reusable(stored: dict, cfg: dict, thresholds, test_skip: int | None, refine: bool) -> bool:
    """Whether a stored record already scores the run as asked (test skip, refinement, recall levels)."""
    same_refine = not refine or _plain_refine(stored["config"]) == _plain_refine(cfg)
    same_prediction = _correction(stored["config"]) == _correction(cfg)
    return stored.get("test_skip") == test_skip and same_refine and same_prediction and all(
        t.key in stored["summary"]["recall"] for t in thresholds)


def reused_record(cfg: dict, run_dir: Path, thresholds, device: str, force: bool, progress: bool,
                  test_skip: int | None = None, refine: bool = False, auto=None) -> dict | None:
    """:func:`bench_run`'s record when it would reuse the run as it is (same arguments), else None;
    raises as it would when ``run_dir`` holds a run of another config. Nothing is reused under
    ``force``: a ``+refine`` record is then decided by :func:`bench_run`, after the trained run it
    scores has been retrained (which deletes that record) or left alone."""
    if force:
        return None
    if auto is not None:
        chosen = auto.chosen(run_dir)
        if chosen is None:
            return None
        cfg, refine = chosen
    stored = _stored(cfg, run_dir, refine)
    return stored if stored is not None and _reusable(stored, cfg, thresholds, test_skip, refine) else None


def bench_run(
    cfg: dict,
    run_dir: Path,
    thresholds,
    device: str,
    force: bool,
    progress: bool,
    test_skip: int | None = None,
    refine: bool = False,
    auto=None,
) -> tuple[dict, bool]:
    """Train (or resume) and evaluate one run; returns its record and whether it was reused.

    ``test_skip``: the skip of the test windows (``transcamp eval --skip``); None: the run's own.
    ``refine``: evaluate with ``transcamp eval --refine`` (record ``bench-refine.json``, outputs in
    ``eval-test-refine``); the trained run is the same as without.
    ``auto``: a `transcamp map` request (``mapping.MapRequest``; ``cfg`` unused): the run is the map it
    makes in ``run_dir``, trained and evaluated as its choice says (with or without refinement); its
    training time is the map's, candidates included.
    """

    if auto is not None:
        stored = reused_record(cfg, run_dir, thresholds, device, force, progress, test_skip, refine, auto)
        if stored is not None:
            return stored, True
        if force and run_dir.exists():
            shutil.rmtree(run_dir)
        cfg, refine, seconds, choice = auto.localizer(run_dir, device, progress)
        record, _ = bench_run(cfg, run_dir, thresholds, device, False, progress, test_skip, refine)
        record.update(train_seconds=seconds, choice=choice)
        write_atomic_json(run_dir / ("bench-refine.json" if refine else "bench.json"), json_safe(record), indent=1)
        return record, False
    marker = run_dir / ("bench-refine.json" if refine else "bench.json")
    if force and run_dir.exists() and not refine:
        shutil.rmtree(run_dir)
    stored = _stored(cfg, run_dir, refine)
    if stored is not None:
        if _reusable(stored, cfg, thresholds, test_skip, refine):
            return stored, True
        train_seconds, step, resume = stored["train_seconds"], stored["step"], stored["resumed"]
    else:
        resume = (run_dir / "checkpoint.pt").is_file()
        if resume:
            _check_same(load_config(run_dir / "config.yaml"), cfg, run_dir)
        start = time.perf_counter()
        step = train(cfg, run_dir, resume=resume, progress=progress).step
        train_seconds = time.perf_counter() - start
    start = time.perf_counter()
    ev = evaluate_run(run_dir, "test", out_dir=run_dir / ("eval-test-refine" if refine else "eval-test"), device=device,
                      thresholds=thresholds, refine=refine,
                      progress=progress, skip=test_skip, correction=_correction(cfg))
    summary, names = ev.summary, ev.names
    te, re_deg = ev.translation_errors, ev.rotation_errors_deg
    eval_seconds = time.perf_counter() - start
    record = {
        "config": cfg,
        "variant": cfg["model"]["variant"],
        "seed": int(cfg["train"]["seed"]),
        "step": step,
        "resumed": resume,
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        "test_skip": test_skip,
        "torch_threads": torch.get_num_threads(),  # (in a --jobs worker: --threads, set by bench.jobs)
        "summary": {k: summary.get(k) for k in (*STATS, "num_frames", "units", "graph")},
        "refine": {k: v for k, v in summary["refine"].items() if k not in ("raw", "settings")} if refine else None,
        "names": names,
        "translation_errors": [float(x) for x in te],
        "rotation_errors_deg": [float(x) for x in re_deg],
    }
    write_atomic_json(marker, json_safe(record), indent=1)
    return record, False
