"""Does a learned gate trust the starts that are good? Its calibration against the start's true error.

A run with ``model.correction_gate: learned`` predicts, per node, the share ``g`` of its learned
correction it takes (``start ⊕ g·Δ``; docs/model.md, *Anchors*). This predicts each run's split
twice, with the start alone (``correction_scale`` 0) and as trained, and plots each frame's gate
against its start's true error (translation; rotation where the centre is regressed,
``model.anchor_translation: regressed``, and only the rotation is gated), marking the frames where the
gated correction beat the start. A calibrated gate opens on the starts that are off and stays shut
on the good ones. Prints, per run, the mean gate on the worst fifth of the starts and on the rest,
and the rank correlation of gate and start error. Use validation runs (``bench accuracy --validation``)::

    python scripts/gate_calibration.py runs/bench/gate/val-gate/*/transcamp-seed0 \\
        [--out docs/figures/gate-calibration.png] [--split test] [--skip 1]
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from transcamp.errors import TransCampError
from transcamp.evaluate import load_run_dataset
from transcamp.io import write_atomic_bytes
from transcamp.localizer import Localizer
from transcamp.metrics import pose_errors
from transcamp.runs import load_run


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two equal-length arrays (0 where either is constant)."""
    ra, rb = np.argsort(np.argsort(a)).astype(float), np.argsort(np.argsort(b)).astype(float)
    if ra.std() == 0 or rb.std() == 0:
        return 0.0
    return float(np.corrcoef(ra, rb)[0, 1])


def calibration(run_dir: str, split: str, skip: int | None) -> dict:
    """``{"start", "gated", "gate", "unit", "label"}`` per frame of one gated run's split."""
    run = load_run(run_dir)
    if not getattr(run.model, "gated", False):
        raise TransCampError(f"{run_dir}: this run has no learned gate (train it with model.correction_gate=learned)")
    frames = load_run_dataset(run)[0].split(split)
    q_gt, t_gt = np.stack([f.q for f in frames]), np.stack([f.t for f in frames])
    regressed = bool(run.model.regressed_translation)
    errors = {}
    for name, scale in (("start", 0.0), ("gated", 1.0)):
        run.set_correction(scale, 0.0)
        pred = Localizer(run).predict(frames, skip=skip)
        te, re = pose_errors(pred.q, pred.t, q_gt, t_gt)
        errors[name] = re if regressed else te
        if name == "gated":
            errors["gate"] = np.asarray(pred.extras["gate"], float)
    path = Path(run_dir)
    unit = "rotation [deg]" if regressed else "translation"
    return {**errors, "unit": unit, "label": f"{path.parent.name}/{path.name}"}


def summary(c: dict) -> str:
    """One line: the mean gate on the worst fifth of the starts and the rest, and the rank correlation."""
    order = np.argsort(c["start"])
    k = max(1, len(order) // 5)
    rest = c["gate"][order[:-k]].mean() if len(order) > k else float("nan")
    return (f"{c['label']}: {len(order)} frames; mean gate on the worst fifth of the starts "
            f"{c['gate'][order[-k:]].mean():.3f}, on the rest {rest:.3f}; rank correlation of gate and start "
            f"{c['unit']} error {rank_correlation(c['gate'], c['start']):+.2f}; gated closer than the start on "
            f"{100 * np.mean(c['gated'] < c['start']):.0f} % of frames")


def plot(path: str | Path, runs: list[dict]) -> Path:
    """One panel per run: gate against the start's error (log scale), green where the gated output is closer."""
    cols = min(4, len(runs))
    rows = -(-len(runs) // cols)
    fig = Figure(figsize=(3.6 * cols, 3.0 * rows))
    for i, c in enumerate(runs):
        ax = fig.add_subplot(rows, cols, i + 1)
        better = c["gated"] < c["start"]
        x = np.maximum(c["start"], 1e-4)
        ax.scatter(x[better], c["gate"][better], s=12, c="tab:green", label="gated closer")
        ax.scatter(x[~better], c["gate"][~better], s=12, c="tab:red", label="start closer")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(c["label"], fontsize=9)
        ax.set_xlabel(f"start's {c['unit']} error", fontsize=8)
        ax.set_ylabel("gate g", fontsize=8)
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=110, format="png")
    return write_atomic_bytes(path, buffer.getvalue())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run folders trained with model.correction_gate=learned")
    ap.add_argument("--split", default="test", help="split to predict (a validation run's held-out frames: test)")
    ap.add_argument("--skip", type=int, default=1, help="windows take every skip-th frame (default 1)")
    ap.add_argument("--out", default="docs/figures/gate-calibration.png", help="the PNG to write")
    args = ap.parse_args(argv)
    try:
        runs = [calibration(r, args.split, args.skip) for r in args.runs]
    except TransCampError as exc:
        ap.exit(2, f"error: {exc}\n")
    for c in runs:
        print(summary(c))
    print(f"wrote {plot(args.out, runs)}")


if __name__ == "__main__":
    main()
