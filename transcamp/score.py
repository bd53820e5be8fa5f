"""``transcamp score``: compare predicted poses with ground truth, each in its own format.

Both sides are read as their projects write them (``--pred-format``, ``--gt-format``, default
``auto``; see :mod:`transcamp.formats`) and converted to camera-to-world before any error is
computed. Prints median/mean errors, recall per threshold and the bookkeeping (missing, ignored
and normalised frames); with ``--out DIR`` also writes ``metrics.json``, ``per_frame.csv``,
``cdf.png`` and ``trajectory.png`` there. Without ``--out`` nothing is written.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import unicodedata
from pathlib import Path

import numpy as np

from transcamp.errors import TransCampError
from transcamp.formats import AUTO, FORMAT_CHOICES, read_table
from transcamp.io import check_output_dir, write_atomic_text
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
    parser.add_argument("--thresholds", default=DEFAULT_THRESHOLDS_SPEC,
                        help="recall levels 'T,Rdeg' separated by ';' (T in m, cm, mm or dataset units) "
                             f"(default: {DEFAULT_THRESHOLDS_SPEC})")
    parser.add_argument("--units", default="m",
                        help="name of the translation unit, e.g. 'm' or 'scene units' (default: m)")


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
        check_output_dir(args.out, "--out")
    thresholds = parse_thresholds(args.thresholds)
    gt, gt_format = read_table(args.gt, args.gt_format, option="--gt-format")
    pred, pred_format = read_table(args.pred, args.pred_format, option="--pred-format")
    summary, rows = score_tables(pred, gt, thresholds, units=args.units)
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
    print(format_summary(summary))
    if args.out is not None:
        try:
            _write_outputs(args.out, args, summary, rows, pred, gt)
        except OSError as exc:
            raise TransCampError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
        print(f"wrote {args.out / 'metrics.json'}, per_frame.csv, cdf.png, trajectory.png")
    return 0
