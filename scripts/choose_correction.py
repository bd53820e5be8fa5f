"""How much of a trained anchored run's learned correction to keep at prediction.

An anchored node starts from its pose part (the anchor's pose turned by the two-view rotation,
its centre where the anchors' rays meet with ``model.anchor_triangulate``) and the pose head adds a
learned correction ``d`` (with ``model.anchor_translation: regressed``, to the rotation only: the
centre is regressed). At prediction the model adds ``s · d · max(0, 1 − τ/|d_t|)``:
``model.correction_scale`` s shrinks every correction alike, ``model.correction_threshold`` τ
(normalised translation units) soft-thresholds it by the size of its shift, so that a node the
network would move only a little keeps its start. This predicts the runs' split at every (τ, s)
asked for (s = 0: the start alone; τ = 0, s = 1: the network as trained), prints the median and mean errors
averaged over the runs (seeds), the quantiles of ``|d_t|``, and the setting that the rule picks:
the smallest sum of the two medians, each relative to the network as trained, where it beats the
start alone by more than ``--margin`` of the start's sum (else the start: validation splits of a
few dozen frames do not tell apart smaller differences). Choose on a validation run
(``bench accuracy --validation``), never on test. With both the start and the network in the
grid it also prints, per run, where the correction helps: on the frames whose start is worst::

    python scripts/choose_correction.py runs/bench/val/roof/transcamp-seed0 ... \\
        [--scales 0,0.5,1] [--thresholds 0,0.05,0.1] [--skip 1]

``--ray-sigmas 0,0.5,1,2`` scores the start alone instead, at each ``model.anchor_ray_sigma_deg``
(the robust ray intersection; 0: least squares). The start does not depend on training, so any
trained anchored run of the capture gives it; the seeds give the same figures.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from transcamp.errors import TransCampError
from transcamp.evaluate import load_run_dataset
from transcamp.localizer import Localizer
from transcamp.metrics import pose_errors
from transcamp.runs import load_run


def settings_grid(scales: list[float], thresholds: list[float]) -> list[tuple[float, float]]:
    """(τ, s) pairs: every threshold with every scale above 0, and the start alone (s = 0) once."""
    grid = [(0.0, 0.0)] if 0.0 in scales else []
    grid += [(tau, s) for tau in thresholds for s in scales if s > 0]
    if (0.0, 1.0) not in grid:
        grid.append((0.0, 1.0))   # the reference row: the network as trained
    return grid


def _shift_hook(store: list):
    def hook(_module, _inputs, out):
        store.append(torch.linalg.vector_norm(out[..., 4:], dim=-1).flatten())
    return hook


def _split(run_dir: str, split: str):
    """``(run, frames, q_gt, t_gt)`` of a run's split."""
    run = load_run(run_dir)
    frames = load_run_dataset(run)[0].split(split)
    return run, frames, np.stack([f.q for f in frames]), np.stack([f.t for f in frames])


def _errors(run, frames, q_gt, t_gt, skip: int | None) -> tuple[np.ndarray, np.ndarray]:
    pred = Localizer(run).predict(frames, skip=skip)
    return pose_errors(pred.q, pred.t, q_gt, t_gt)


def run_errors(run_dir: str, split: str, grid: list[tuple[float, float]], skip: int | None):
    """``([len(grid), 4]`` median and mean translation and rotation errors, ``|d_t|`` of every node) of one run."""
    run, frames, q_gt, t_gt = _split(run_dir, split)
    rows, shifts, per_frame = [], [], {}
    for k, (tau, s) in enumerate(grid):
        run.set_correction(s, tau)   # (refuses a run without anchors)
        measure = k == 0 and not run.model.regressed_translation   # (a regressed centre's d_t is no shift)
        handle = run.model.abs_head.mlp.register_forward_hook(_shift_hook(shifts)) if measure else None
        te, re = _errors(run, frames, q_gt, t_gt, skip)
        if handle is not None:
            handle.remove()
        rows.append((np.median(te), np.median(re), te.mean(), re.mean()))
        per_frame[(tau, s)] = re if run.model.regressed_translation else te
    print(f"{run_dir}: {split}, {len(frames)} frames")
    if (0.0, 0.0) in per_frame:
        unit = "R (deg)" if run.model.regressed_translation else "t"
        print("  " + where_it_helps(per_frame[(0.0, 0.0)], per_frame[(0.0, 1.0)], unit))
    return np.asarray(rows), torch.cat(shifts).numpy() if shifts else np.zeros(0)


def where_it_helps(start: np.ndarray, network: np.ndarray, unit: str = "t") -> str:
    """Mean error (``unit``: translation, or rotation where the centre is regressed and only the
    rotation is corrected) of the start and of the network as trained on the worst fifth of the
    starts and on the rest, and on how many frames the network is closer."""
    order = np.argsort(start)
    k = max(1, len(start) // 5)
    worst, rest = order[-k:], order[:-k]
    text = (f"worst fifth of the starts ({k} frames): mean {unit} {start[worst].mean():.3f} -> "
            f"{network[worst].mean():.3f}")
    if len(rest):
        text += f"; the rest: {start[rest].mean():.3f} -> {network[rest].mean():.3f}"
    return text + f" (start -> network); the network is closer on {100 * np.mean(network < start):.0f} % of frames"


def start_by_sigma(run_dir: str, split: str, sigmas: list[float], skip: int | None) -> None:
    """Print the start alone's median and mean errors at each ray sigma (degrees)."""
    run, frames, q_gt, t_gt = _split(run_dir, split)
    if not getattr(run.model, "anchor_triangulate", 0):
        raise TransCampError(f"{run_dir}: not a triangulating run (model.anchor_triangulate: 0)")
    run.set_correction(0.0)
    print(f"{run_dir}: {split}, {len(frames)} frames; the start alone")
    print(f"{'sigma':>6}  median t / R (deg)  mean t / R (deg)")
    for sigma in sigmas:
        run.model.ray_sigma = math.radians(sigma)
        te, re = _errors(run, frames, q_gt, t_gt, skip)
        print(f"{sigma:6.3g}  {np.median(te):9.3f} / {np.median(re):5.2f}  {te.mean():8.3f} / {re.mean():5.2f}")


def _numbers(text: str, option: str, ap: argparse.ArgumentParser, upper: float | None) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        ap.error(f"{option}: expected comma-separated numbers, got {text!r}")
    if not values or any(not (v >= 0.0 and (upper is None or v <= upper)) for v in values):
        ap.error(f"{option}: every value must be in {f'[0, {upper:g}]' if upper is not None else '[0, inf)'}, "
                 f"got {text!r}")
    return values


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories of anchored `transcamp train`s (seeds of one setting)")
    ap.add_argument("--split", default="test", help="the split to predict (a --validation run's test split is "
                                                    "its holdout of training frames)")
    ap.add_argument("--skip", type=int, default=1, help="windows take every skip-th frame (the table's "
                                                        "--test-skip 1; 0: the run's graph.skip)")
    ap.add_argument("--scales", default="0,0.5,1", help="comma-separated correction scales s in [0, 1]")
    ap.add_argument("--margin", type=float, default=0.05, help="how much better than the start alone (a share "
                                                                 "of its relative sum) the pick must be")
    ap.add_argument("--thresholds", default="0", help="comma-separated thresholds τ >= 0 (normalised units)")
    ap.add_argument("--ray-sigmas", default=None, help="comma-separated anchor_ray_sigma_deg values: score the start "
                                                       "alone at each instead")
    args = ap.parse_args(argv)
    if args.ray_sigmas is not None:
        sigmas = _numbers(args.ray_sigmas, "--ray-sigmas", ap, None)
        torch.set_num_threads(1)
        try:
            for r in args.runs:
                start_by_sigma(r, args.split, sigmas, args.skip or None)
        except TransCampError as e:
            raise SystemExit(f"choose_correction.py: {e}") from None
        return
    grid = settings_grid(_numbers(args.scales, "--scales", ap, 1.0),
                         _numbers(args.thresholds, "--thresholds", ap, None))
    torch.set_num_threads(1)
    try:
        per_run = [run_errors(r, args.split, grid, args.skip or None) for r in args.runs]
    except TransCampError as e:
        raise SystemExit(f"choose_correction.py: {e}") from None
    med = np.mean([m for m, _ in per_run], axis=0)
    shifts = np.concatenate([s for _, s in per_run])
    ref = med[grid.index((0.0, 1.0))]
    score = (med[:, :2] / np.maximum(ref[:2], 1e-12)).sum(axis=1)
    best = int(np.argmin(score))
    if (0.0, 0.0) in grid:
        start = grid.index((0.0, 0.0))
        best = best if score[best] < score[start] * (1.0 - args.margin) else start
    if len(shifts):   # (none where the centre is regressed)
        qs = np.quantile(shifts, [0.25, 0.5, 0.75, 0.9])
        print(f"|d_t| of the nodes (normalised units): quartiles {qs[0]:.3g} {qs[1]:.3g} {qs[2]:.3g}, "
              f"90% {qs[3]:.3g}")
    print(f"{'tau':>6} {'scale':>6}  median t / R (deg)  mean t / R (deg)  relative sum of medians   "
          f"(t in data units, {len(args.runs)} runs)")
    for i, (tau, s) in enumerate(grid):
        mark = "  <- chosen" if i == best else ""
        print(f"{tau:6.3g} {s:6.2f}  {med[i, 0]:9.3f} / {med[i, 1]:5.3f}  {med[i, 2]:8.3f} / {med[i, 3]:5.3f}  "
              f"{score[i]:24.3f}{mark}")


if __name__ == "__main__":
    main()
