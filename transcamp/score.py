"""``transcamp score``: compare a predicted poses file with a ground-truth poses file.

Prints median/mean errors, recall per threshold and the bookkeeping (missing, ignored and
normalised frames); with ``--out DIR`` also writes ``metrics.json``, ``per_frame.csv``,
``cdf.png`` and ``trajectory.png`` there. Without ``--out`` nothing is written.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from transcamp.errors import TransCampError
from transcamp.metrics import DEFAULT_THRESHOLDS_SPEC, json_safe, parse_thresholds, score_tables
from transcamp.plots import plot_cdf, plot_trajectory
from transcamp.posefile import read_poses


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", required=True, type=Path,
                        help="predicted poses file `name tx ty tz qw qx qy qz` (camera-to-world)")
    parser.add_argument("--gt", required=True, type=Path, help="ground-truth poses file, same format")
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


def _write_outputs(out: Path, args, summary: dict, rows: list[dict], pred, gt) -> None:
    out.mkdir(parents=True, exist_ok=True)
    record = dict(summary, pred=str(args.pred), gt=str(args.gt))
    (out / "metrics.json").write_text(json.dumps(json_safe(record), indent=2, allow_nan=False) + "\n")
    with open(out / "per_frame.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=["name", "translation_error", "rotation_error_deg", "missing"])
        writer.writeheader()
        for r in rows:
            writer.writerow({**r, "missing": int(r["missing"])})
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
    thresholds = parse_thresholds(args.thresholds)
    gt = read_poses(args.gt)
    pred = read_poses(args.pred)
    summary, rows = score_tables(pred, gt, thresholds, units=args.units)
    if summary["num_predicted"] == 0:
        raise TransCampError(f"{args.pred}: no predicted frame name matches {args.gt} "
                             f"(e.g. {pred.names[0]!r} vs {gt.names[0]!r})")
    for w in summary["warnings"]:
        print(f"transcamp score: warning: {w}", file=sys.stderr)
    print(f"transcamp score: {args.pred} vs {args.gt}")
    print(format_summary(summary))
    if args.out is not None:
        _write_outputs(args.out, args, summary, rows, pred, gt)
        print(f"wrote {args.out / 'metrics.json'}, per_frame.csv, cdf.png, trajectory.png")
    return 0
