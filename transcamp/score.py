"""``transcamp score``: compare predicted poses with ground truth, each in its own format.

Both sides are read as their projects write them (``--pred-format``, ``--gt-format``, default
``auto``; see :mod:`transcamp.formats`) and converted to camera-to-world before any error is
computed. Frames are matched by name, except where the peers' own rules say otherwise: KITTI
files are matched by line, so their lengths must match (as evo requires); TUM trajectories are
associated by timestamp within ``--t-max-diff`` (as evo does); a 7-Scenes scene folder as ground
truth is scored on its test split (``--split``). Prints median/mean errors, recall per threshold
and the bookkeeping (missing, ignored and normalised frames); with ``--out DIR`` also writes
``metrics.json``, ``per_frame.csv``, ``cdf.png`` and ``trajectory.png`` there. Without ``--out``
nothing is written.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import unicodedata
from pathlib import Path

import numpy as np

from transcamp.datasets.sevenscenes import SPLIT_FILES
from transcamp.errors import TransCampError
from transcamp.formats import AUTO, FORMAT_CHOICES, read_table, timestamps
from transcamp.io import OutputKind, check_output, files_of, write_atomic_text
from transcamp.metrics import DEFAULT_THRESHOLDS_SPEC, json_safe, parse_thresholds, score_tables
from transcamp.plots import plot_cdf, plot_trajectory
from transcamp.posefile import PoseTable


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", required=True, type=Path,
                        help="predicted poses: a file or folder in --pred-format")
    parser.add_argument("--gt", required=True, type=Path, help="ground-truth poses: a file or folder in --gt-format")
    parser.add_argument("--pred-format", default=AUTO, choices=FORMAT_CHOICES,
                        help="format of --pred, as its project writes it (default: auto, when only one fits)")
    parser.add_argument("--gt-format", default=AUTO, choices=FORMAT_CHOICES,
                        help="format of --gt (default: auto)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for metrics.json, per_frame.csv, cdf.png, trajectory.png "
                             "(default: print only)")
    parser.add_argument("--force", action="store_true",
                        help="write into an --out folder that holds other files (never over --pred or --gt)")
    parser.add_argument("--thresholds", default=DEFAULT_THRESHOLDS_SPEC,
                        help="recall levels 'T,Rdeg' separated by ';' (T in m, cm, mm or dataset units) "
                             f"(default: {DEFAULT_THRESHOLDS_SPEC})")
    parser.add_argument("--units", default="m",
                        help="name of the translation unit, e.g. 'm' or 'scene units' (default: m)")
    parser.add_argument("--split", choices=SPLITS, default=None,
                        help="a 7-Scenes scene folder as --gt is scored on the sequences of its TestSplit.txt; "
                             "'train': TrainSplit.txt's, 'all': every frame (default: test)")
    parser.add_argument("--t-max-diff", type=float, default=None, metavar="SECONDS",
                        help="TUM trajectories (both sides tum) are associated by timestamp, one-to-one, nearest "
                             f"first, within this many seconds (default: {T_MAX_DIFF}, as evo)")


T_MAX_DIFF = 0.01
"""Default ``--t-max-diff`` in seconds: evo's ``--t_max_diff``."""

SPLITS = ("test", "train", "all")
MAX_PAIRS = 10_000_000
"""Candidate timestamp pairs beyond which ``--t-max-diff`` is refused as far wider than a frame interval."""


def _fmt(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}f}" if v == v else "n/a"


def format_summary(summary: dict) -> str:
    """The human-readable table that ``score`` (and ``eval``) print."""
    u = summary["units"]["translation"]
    lines = [
        f"frames in ground truth   {summary['num_frames']}",
        f"predicted                {summary['num_predicted']}",
        f"missing (failures)       {summary['num_missing']}",
    ]
    if "num_ignored" in summary:
        lines += [
            f"ignored (not in GT)      {summary['num_ignored']}",
            f"normalised quaternions   {summary['num_normalized_pred']} in predictions, "
            f"{summary['num_normalized_gt']} in ground truth",
        ]
    lines += [
        "",
        f"{'':24} {'median':>10} {'mean':>10} {'max':>10}",
        f"{f'translation [{u}]':24} {_fmt(summary['median_translation_error']):>10} "
        f"{_fmt(summary['mean_translation_error']):>10} {_fmt(summary['max_translation_error']):>10}",
        f"{'rotation [deg]':24} {_fmt(summary['median_rotation_error_deg'], 3):>10} "
        f"{_fmt(summary['mean_rotation_error_deg'], 3):>10} {_fmt(summary['max_rotation_error_deg'], 3):>10}",
        "",
        "recall (both errors within; missing frames fail)",
    ]
    for th in summary["thresholds"]:
        r = summary["recall"][th["key"]]
        level = f"{th['translation']:g} {u}, {th['rotation_deg']:g} deg"
        lines.append(f"  {level:22} {_fmt(100 * r, 1):>6} %")
    return "\n".join(lines)


def name_normalisation_mismatches(pred: PoseTable, gt: PoseTable) -> list[tuple[str, str]]:
    """``(predicted, ground-truth)`` names that differ only in Unicode normalisation (NFC vs NFD)."""
    gt_names = set(gt.names)
    by_nfc = {unicodedata.normalize("NFC", n): n for n in gt.names}
    return [(n, by_nfc[key]) for n in pred.names
            if n not in gt_names and (key := unicodedata.normalize("NFC", n)) in by_nfc]


def _normalisation_warning(pred: PoseTable, pairs: list[tuple[str, str]]) -> str:
    p, g = pairs[0]
    return (f"{pred.source}: {len(pairs)} predicted name(s) differ from a ground-truth name only in Unicode "
            f"normalisation, so they do not match (e.g. {ascii(p)} vs {ascii(g)}); write both files with the "
            "same normalisation (NFC)")


def associate(pred_stamps, gt_stamps, t_max_diff: float = T_MAX_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(pred, gt)`` of timestamps paired one-to-one within ``t_max_diff`` seconds, in ground-truth
    row order. The candidate pairs are taken by increasing time difference (ties: the earlier row),
    as the TUM benchmark's ``associate.py`` does; evo uses the same tolerance (default 0.01 s)."""
    pred_stamps = np.asarray(pred_stamps, dtype=np.float64)
    gt_stamps = np.asarray(gt_stamps, dtype=np.float64)
    order = np.argsort(gt_stamps, kind="stable")
    lo = np.searchsorted(gt_stamps[order], pred_stamps - t_max_diff, side="left")
    hi = np.searchsorted(gt_stamps[order], pred_stamps + t_max_diff, side="right")
    counts = hi - lo
    total = int(counts.sum())
    if total > MAX_PAIRS:
        raise TransCampError(f"--t-max-diff {t_max_diff:g}: {total} candidate timestamp pairs; choose a tolerance "
                             f"below the frame interval (default {T_MAX_DIFF:g} s)")
    p = np.repeat(np.arange(pred_stamps.size), counts)
    g = order[np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(total)]
    diff = np.abs(pred_stamps[p] - gt_stamps[g])
    within = diff <= t_max_diff
    p, g, diff = p[within], g[within], diff[within]
    pred_free = np.ones(pred_stamps.size, dtype=bool)
    gt_free = np.ones(gt_stamps.size, dtype=bool)
    pairs = []
    for k in np.lexsort((g, p, diff)):
        if pred_free[p[k]] and gt_free[g[k]]:
            pred_free[p[k]] = gt_free[g[k]] = False
            pairs.append((g[k], p[k]))
    pairs.sort()
    gt_rows = np.array([a for a, _ in pairs], dtype=int)
    pred_rows = np.array([b for _, b in pairs], dtype=int)
    return pred_rows, gt_rows


def _select_split(args, pred: PoseTable, gt: PoseTable) -> tuple[PoseTable, PoseTable, dict, list[str]]:
    """A 7-Scenes scene folder as ground truth: its ``--split`` (default test) and the predictions of it."""
    if "split" not in gt.extra:
        if args.split is not None:
            raise TransCampError(f"--split {args.split}: {args.gt} has no TrainSplit.txt / TestSplit.txt (only a "
                                 "7-Scenes scene folder as --gt has splits); leave --split out")
        return pred, gt, {}, []
    split = args.split or "test"
    if split == "all":
        return pred, gt, {"split": "all"}, [f"scored on every frame of {args.gt}, both splits (--split all)"]
    keep = np.array([s == split for s in gt.extra["split"]], dtype=bool)
    if not keep.any():
        raise TransCampError(f"--split {split}: no ground-truth frame of {args.gt} is in the {split} split")
    outside = {n for n, k in zip(gt.names, keep) if not k}
    left_out = sum(n in outside for n in pred.names)
    if left_out == len(pred):
        raise TransCampError(f"{args.pred}: every prediction is of a frame outside the {split} split of {args.gt}; "
                             "pass --split train or --split all to score them")
    if left_out:
        pred = pred.select([n not in outside for n in pred.names])
    gt = gt.select(keep)
    sequences = ", ".join(sorted({n.split("/", 1)[0] for n in gt.names}))
    others = f", {left_out} prediction(s) of other frames left out" if left_out else ""
    note = (f"scored on the {split} split ({SPLIT_FILES[split]}: {sequences}): {len(gt)} of {len(keep)} "
            f"ground-truth frames{others}; --split all scores every frame")
    return pred, gt, {"split": split}, [note]


def _associate_tables(args, pred: PoseTable, gt: PoseTable) -> tuple[PoseTable, PoseTable, dict, list[str]]:
    """TUM on both sides: the associated pairs, the prediction renamed to its ground-truth timestamp."""
    t_max_diff = T_MAX_DIFF if args.t_max_diff is None else args.t_max_diff
    pred_rows, gt_rows = associate(timestamps(pred), timestamps(gt), t_max_diff)
    if not pred_rows.size:
        raise TransCampError(f"{args.pred}: no predicted timestamp is within --t-max-diff {t_max_diff:g} s of one "
                             f"in {args.gt} (e.g. {pred.names[0]} vs {gt.names[0]}); are both in seconds?")
    associated = pred.select(pred_rows)
    associated.names = [gt.names[i] for i in gt_rows]
    unassociated = len(pred) - pred_rows.size
    if unassociated:
        associated.warnings.append(f"{args.pred}: ignored {unassociated} prediction(s) with no ground-truth "
                                   f"timestamp within {t_max_diff:g} s")
    record = {"t_max_diff": t_max_diff, "associated": int(pred_rows.size), "predictions": len(pred),
              "ground_truth": len(gt)}
    note = (f"associated {pred_rows.size} of {len(pred)} predicted timestamps with ground truth ({len(gt)} poses) "
            f"within {t_max_diff:g} s (one-to-one, nearest first); only associated frames are scored")
    return associated, gt.select(gt_rows), {"association": record, "num_ignored": unassociated}, [note]


def apply_peer_rules(args, pred: PoseTable, pred_format: str, gt: PoseTable,
                     gt_format: str) -> tuple[PoseTable, PoseTable, dict, list[str]]:
    """The tables to score by name, after the rules of the peers' formats; with the summary entries
    and the lines that say what was scored."""
    if args.t_max_diff is not None and not (math.isfinite(args.t_max_diff) and args.t_max_diff >= 0):
        raise TransCampError(f"--t-max-diff: expected seconds >= 0, got {args.t_max_diff:g}")
    if pred_format == gt_format == "kitti" and len(pred) != len(gt):
        raise TransCampError(f"{args.pred}: {len(pred)} KITTI poses but {args.gt} has {len(gt)}: KITTI poses are "
                             "matched by line, so both files need one line per frame (as evo requires)")
    if pred_format == gt_format == "tum":
        return _associate_tables(args, pred, gt)
    if args.t_max_diff is not None:
        raise TransCampError(f"--t-max-diff: applies to TUM trajectories on both sides, not {pred_format} vs "
                             f"{gt_format}; leave it out")
    return _select_split(args, pred, gt)


SCORE_FOLDER = OutputKind("a score's outputs", folder=True,
                          names=("metrics.json", "per_frame.csv", "cdf.png", "trajectory.png"))


def _write_outputs(out: Path, args, summary: dict, rows: list[dict], pred, gt) -> None:
    out.mkdir(parents=True, exist_ok=True)
    record = dict(summary, pred=str(args.pred), gt=str(args.gt))
    write_atomic_text(out / "metrics.json", json.dumps(json_safe(record), indent=2, allow_nan=False) + "\n")
    buffer = io.StringIO(newline="")
    writer = csv.DictWriter(buffer, fieldnames=["name", "translation_error", "rotation_error_deg", "missing"])
    writer.writeheader()
    for r in rows:
        writer.writerow({**r, "missing": int(r["missing"])})
    write_atomic_text(out / "per_frame.csv", buffer.getvalue())
    predicted = [r for r in rows if not r["missing"]]
    te = np.array([r["translation_error"] for r in predicted])
    re_deg = np.array([r["rotation_error_deg"] for r in predicted])
    label = args.pred.stem
    units = summary["units"]["translation"]
    plot_cdf(out / "cdf.png", {label: (te, re_deg)}, units=units,
             num_missing={label: summary["num_missing"]}, title=f"{args.pred.name} vs {args.gt.name}")
    pred_index = pred.index()
    t_pred = np.array([pred.t[pred_index[n]] if n in pred_index else [np.nan] * 3 for n in gt.names])
    plot_trajectory(out / "trajectory.png", gt.t, {label: t_pred}, units=units, title=args.gt.name)


def run(args: argparse.Namespace) -> int:
    if args.out is not None:
        check_output(args.out, "--out", SCORE_FOLDER, files_of(args.pred, args.gt), args.force)
    thresholds = parse_thresholds(args.thresholds)
    gt, gt_format = read_table(args.gt, args.gt_format, option="--gt-format")
    pred, pred_format = read_table(args.pred, args.pred_format, option="--pred-format")
    pred, gt, scope, notes = apply_peer_rules(args, pred, pred_format, gt, gt_format)
    summary, rows = score_tables(pred, gt, thresholds, units=args.units)
    summary.update(scope)
    mismatched = name_normalisation_mismatches(pred, gt)
    if summary["num_predicted"] == 0:
        hint = f"; {_normalisation_warning(pred, mismatched)}" if mismatched else ""
        raise TransCampError(f"{args.pred}: no predicted frame name matches {args.gt} "
                             f"(e.g. {pred.names[0]!r} vs {gt.names[0]!r}){hint}")
    if mismatched:
        summary["warnings"].append(_normalisation_warning(pred, mismatched))
    for w in summary["warnings"]:
        print(f"transcamp score: warning: {w}", file=sys.stderr)
    print(f"transcamp score: {args.pred} ({pred_format}) vs {args.gt} ({gt_format})")
    for note in notes:
        print(note)
    print(format_summary(summary))
    if args.out is not None:
        _write_outputs(args.out, args, summary, rows, pred, gt)
        print(f"wrote {args.out / 'metrics.json'}, per_frame.csv, cdf.png, trajectory.png")
    return 0
