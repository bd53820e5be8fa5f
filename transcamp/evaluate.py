"""`transcamp eval`: predict every frame of a split with a trained run and score it.

Writes into ``--out`` (default ``RUN/eval-SPLIT``):

* ``predictions.txt`` – poses file ``name tx ty tz qw qx qy qz`` (camera-to-world), each line ending
  with the pose's confidence as ``localize`` writes it;
* ``ground_truth.txt`` – the split's true poses, same format (so ``transcamp score`` re-scores);
* ``metrics.json`` – the keys of ``transcamp score`` plus ``run``, ``variant``, ``split`` and
  ``graph`` (edges in the input graphs, edges surviving the graph transformer, frames without edges);
* ``per_frame.csv`` – ``name, sequence, translation_error, rotation_error_deg, no_edge`` (and ``gate``,
  the share of its correction each frame took, for a model with ``model.correction_gate: learned``), the
  refine columns below, then the confidence ``inliers, matches, inlier_ratio, path, ok``
  (``posefile.Confidence``; empty: none);
* ``cdf.png`` (paper Fig. 4), ``trajectory.png`` (top-down, ground truth vs prediction);
* ``graph.png`` – one window's view graph before (``m_ij``) and after (final attention), for
  variants with graph-transformer layers (``--no-graph-plot`` skips it).

``--out`` may be a new or empty folder or one holding only these files (an earlier eval); any
other folder is refused unless ``--force`` (``transcamp.io.check_output``).

With ``--refine`` (docs/refine.md) ``predictions.txt`` holds the refined poses and everything above
scores them; ``predictions_raw.txt`` keeps the network's poses, ``refine.csv`` is the per-frame
refine report (path taken, inliers, shift from the prior, time), ``metrics.json`` gains ``refine``
(the report's summary and the raw poses' scores) and ``per_frame.csv`` the raw errors and paths.

An edge *survives* when its final attention, in either direction, is at least half of the share
a uniform attention would give it: ``a_ij * |N(i)| >= 0.5`` with ``N(i)`` the neighbours of ``i``
including itself.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from transcamp.cliargs import (
    RefineRequest,
    add_correction_arguments,
    add_refine_arguments,
    correction_request,
    refine_request,
)
from transcamp.config import data_sections
from transcamp.datasets import load_section
from transcamp.errors import TransCampError
from transcamp.io import OutputKind, check_output, write_atomic_text
from transcamp.localizer import Localizer
from transcamp.metrics import DEFAULT_THRESHOLDS, DEFAULT_THRESHOLDS_SPEC, json_safe, parse_thresholds, score_tables
from transcamp.plots import plot_cdf, plot_trajectory
from transcamp.posefile import read_poses, write_poses
from transcamp.preprocess import PoseNormalizer
from transcamp.refine import format_report
from transcamp.runs import RUN_FILES, run_folder
from transcamp.score import format_summary
from transcamp.view import write_view

SURVIVAL_SHARE = 0.5
CONFIDENCE_COLUMNS = ("inliers", "matches", "inlier_ratio", "path", "ok")
EVAL_FOLDER = OutputKind("an eval's outputs", folder=True, names=(
    "predictions.txt", "ground_truth.txt", "metrics.json", "per_frame.csv", "cdf.png", "trajectory.png", "graph.png",
    "predictions_raw.txt", "refine.csv", "view.html"))


@dataclass
class EvalResult:
    """What :func:`evaluate_run` computed and wrote."""

    out_dir: Path
    summary: dict
    names: list[str]
    q: np.ndarray
    t: np.ndarray
    translation_errors: np.ndarray
    rotation_errors_deg: np.ndarray
    no_edge: np.ndarray
    variant: str
    units: str
    t_gt: np.ndarray
    files: dict[str, Path] = field(default_factory=dict)
    refine: Any = None              # RefineReport with --refine (q, t are then the refined poses)
    q_raw: np.ndarray | None = None  # the network's poses (== q, t without --refine)
    t_raw: np.ndarray | None = None


def load_run_dataset(run, data_index: int = 0):
    """The dataset the run was trained on (``data[data_index]`` of its config) and its normaliser."""

    sections = data_sections(run.config)
    if not 0 <= data_index < len(sections):
        raise TransCampError(f"--data {data_index}: the run has {len(sections)} dataset(s) (0..{len(sections) - 1})")
    d = sections[data_index]
    ds = load_section(d)
    return ds, run.normalizers[data_index] if data_index < len(run.normalizers) else PoseNormalizer.fit(
        ds.split("train"))


def surviving_edges(attention: np.ndarray | None, edges: np.ndarray, share: float = SURVIVAL_SHARE) -> np.ndarray:
    """``[n,n]`` bool: input edges (self loops excluded) whose final attention kept them (see module doc)."""
    n = edges.shape[0]
    off = edges & ~np.eye(n, dtype=bool)
    if attention is None:
        return off
    deg = edges.sum(1, keepdims=True).clip(min=1)
    keep = (attention * deg) >= share
    return off & (keep | keep.T)


def graph_statistics(extras: dict, model_has_graph: bool) -> dict:
    """Edges in the input windows, edges surviving the graph transformer, isolated frames."""
    edges_in = survived = 0
    for att, em in zip(extras["attention"], extras["edges"]):
        n = em.shape[0]
        edges_in += int(np.triu(em & ~np.eye(n, dtype=bool), 1).sum())
        if model_has_graph and att is not None:
            survived += int(np.triu(surviving_edges(att, em), 1).sum())
    return {
        "windows": len(extras["windows"]),
        "edges_in": edges_in,
        "edges_surviving": survived if model_has_graph else None,
        "survival_rule": f"a_ij * |N(i)| >= {SURVIVAL_SHARE} in either direction",
        "frames_without_edges": int(np.asarray(extras["no_edge"]).sum()),
    }


def _has_graph_layers(model) -> bool:
    return len(getattr(model, "graph", None) or []) > 0


def plot_graph(path, attention: np.ndarray, edges: np.ndarray, scores: np.ndarray, title: str = "") -> Path:
    """One window: input edges weighted by ``m_ij`` (left) and final attention (right).

    Nodes sit on a circle in window order. On the right, surviving edges are solid, pruned edges
    dotted grey, and (global attention) non-edges with more than a uniform share dashed red.
    """

    n = edges.shape[0]
    angle = np.pi / 2 - 2 * np.pi * np.arange(n) / n
    xy = np.stack((np.cos(angle), np.sin(angle)), 1)
    sym = 0.5 * (attention + attention.T)
    keep = surviving_edges(attention, edges)
    off = edges & ~np.eye(n, dtype=bool)
    deg = edges.sum(1, keepdims=True).clip(min=1)
    added = ~edges & ~np.eye(n, dtype=bool) & ((attention * deg >= 1.0) | (attention * deg >= 1.0).T)
    fig = Figure(figsize=(11, 5))
    axes = fig.subplots(1, 2)
    amax = max(float(sym[off].max()) if off.any() else 0.0, 1e-9)
    for k, ax in enumerate(axes):
        for i in range(n):
            for j in range(i + 1, n):
                seg = xy[[i, j]]
                if k == 0 and off[i, j]:
                    ax.plot(seg[:, 0], seg[:, 1], "-", color="tab:blue", lw=0.5 + 4 * float(scores[i, j]),
                            alpha=0.7)
                elif k == 1 and off[i, j]:
                    if keep[i, j]:
                        ax.plot(seg[:, 0], seg[:, 1], "-", color="tab:green", lw=0.5 + 4 * float(sym[i, j]) / amax,
                                alpha=0.8)
                    else:
                        ax.plot(seg[:, 0], seg[:, 1], ":", color="grey", lw=0.8)
                elif k == 1 and added[i, j]:
                    ax.plot(seg[:, 0], seg[:, 1], "--", color="tab:red", lw=1.0)
        ax.scatter(xy[:, 0], xy[:, 1], s=80, c="black", zorder=3)
        for i in range(n):
            ax.annotate(str(i), xy[i] * 1.12, ha="center", va="center", fontsize=9)
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.3, 1.3)
        ax.set_aspect("equal")
        ax.axis("off")
    axes[0].set_title(f"input view graph: {int(np.triu(off, 1).sum())} edges (width ~ m_ij)")
    axes[1].set_title(f"after graph transformer: {int(np.triu(keep, 1).sum())} edges survive (width ~ attention)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def _pick_window(extras: dict, requested: int | None) -> int | None:
    windows = extras["windows"]
    usable = [k for k, a in enumerate(extras["attention"]) if a is not None and len(windows[k]) > 1]
    if requested is not None:
        if not 0 <= requested < len(windows):
            raise TransCampError(f"--graph-window {requested}: there are {len(windows)} windows "
                                 f"(0..{len(windows) - 1})")
        return requested if requested in usable else None
    if not usable:
        return None
    return max(usable, key=lambda k: (int(extras["edges"][k].sum()), -k))


def evaluate_run(run_dir: str | Path, split: str = "test", out_dir: str | Path | None = None, device: str = "auto",
                 cache_dir: str | Path | None = None, thresholds=None, graph_plot: bool = True,
                 graph_window: int | None = None, data_index: int = 0, progress: bool = True,
                 label: str | None = None, skip: int | None = None, refine: RefineRequest | None = None,
                 correction: dict | None = None, force: bool = False) -> EvalResult:
    """Predict and score ``split`` of the run's dataset; write the files listed in the module doc.

    ``skip``: windows take every skip-th frame of the split (default: the run's query skip, ``localize.skip``,
    else ``graph.skip``).
    Under an every-k-th protocol, a run trained with ``graph.skip = k - 1`` and evaluated with
    ``skip=1`` sees training and test windows whose frames are k capture frames apart.
    The run predicts in PyTorch (``Localizer.from_run(engine="torch")``: the poses of the network
    as trained). ``refine``: refine the predictions against the map of the training views
    (``RefineRequest``; True: with the run's settings). ``correction``: ``{"scale": S, "threshold": T}`` for an
    anchored run (:meth:`Run.set_correction`; None keeps the run's). ``force``: write into an
    ``out_dir`` that holds other files (:data:`EVAL_FOLDER`).
    """

    if skip is not None and int(skip) < 1:
        raise TransCampError(f"--skip must be >= 1, got {skip}")
    run_dir = Path(run_dir)
    folder = run_folder(run_dir, "--run")
    out = check_output(out_dir if out_dir is not None else folder / f"eval-{split}", "--out", EVAL_FOLDER,
                       [folder / n for n in RUN_FILES], force)
    refine = RefineRequest.of(refine)
    loc = Localizer.from_run(run_dir, "torch", device, refine, correction, cache_dir, data_index)
    run, shrink = loc.run, loc.correction
    skip = run.skip if skip is None else int(skip)
    ds, normalizer = load_run_dataset(run, data_index)
    frames = ds.split(split)
    pred = loc.predict(frames, skip=skip, normalizer=normalizer,
                       train_frames=ds.split("train") if refine is not None else None, progress=progress)
    q, t, q_raw, t_raw, report, extras = pred.q, pred.t, pred.q_raw, pred.t_raw, pred.report, pred.extras
    out.mkdir(parents=True, exist_ok=True)
    names = [f.name for f in frames]
    units = ds.units
    header = (f"transcamp eval: run {run_dir} (variant {run.variant}, step {run.step}), split {split} of "
              f"{ds.format} {ds.root}, windows of {run.window_size} frames with skip {skip}; "
              f"translation in {units}")
    confidence = pred.confidence(run.config)
    pred_path = write_poses(out / "predictions.txt", names, q, t, comment=header, confidence=confidence)
    q_gt = np.stack([f.q for f in frames])
    t_gt = np.stack([f.t for f in frames])
    gt_path = write_poses(out / "ground_truth.txt", names, q_gt, t_gt,
                          comment=f"ground truth of split {split} of {ds.format} {ds.root}")
    summary, rows = score_tables(read_poses(pred_path), read_poses(gt_path),
                                 thresholds or DEFAULT_THRESHOLDS, units=units)
    raw_rows = rows
    if report is not None:
        raw_path = write_poses(out / "predictions_raw.txt", names, q_raw, t_raw, comment=header + " (before --refine)")
        raw_summary, raw_rows = score_tables(read_poses(raw_path), read_poses(gt_path),
                                             thresholds or DEFAULT_THRESHOLDS, units=units)
        summary["refine"] = {**report.summary(), "raw": raw_summary, "report": str(report.write_csv(
            out / "refine.csv"))}
    has_graph = _has_graph_layers(run.model)
    summary.update(pred=str(pred_path), gt=str(gt_path), run=str(run_dir), variant=run.variant, step=run.step,
                   split=split, skip=skip, graph=graph_statistics(extras, has_graph))
    if shrink:
        summary["correction"] = shrink
    write_atomic_text(out / "metrics.json", json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    te = np.array([r["translation_error"] for r in rows])
    re_deg = np.array([r["rotation_error_deg"] for r in rows])
    no_edge = np.asarray(extras["no_edge"], bool)
    te_raw = np.array([r["translation_error"] for r in raw_rows])
    re_raw = np.array([r["rotation_error_deg"] for r in raw_rows])
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer)
    extra = ["raw_translation_error", "raw_rotation_error_deg", "refine_path"] if report is not None else []
    gate = extras.get("gate")
    writer.writerow(["name", "sequence", "translation_error", "rotation_error_deg", "no_edge"]
                    + (["gate"] if gate is not None else []) + extra + list(CONFIDENCE_COLUMNS))
    for k, (f, a, b, ne) in enumerate(zip(frames, te, re_deg, no_edge)):
        more = [repr(float(te_raw[k])), repr(float(re_raw[k])), report.results[k].path] if report else []
        gated = [repr(float(gate[k]))] if gate is not None else []
        c = confidence.fields(k)
        writer.writerow([f.name, f.sequence, repr(float(a)), repr(float(b)), int(ne)] + gated + more +
                        [c["inliers"], "" if c["matches"] is None else c["matches"],
                         "" if c["ratio"] is None else repr(c["ratio"]), c["path"], int(c["ok"])])
    write_atomic_text(out / "per_frame.csv", buffer.getvalue())
    label = label or run.variant
    files = {"predictions": pred_path, "ground_truth": gt_path, "metrics": out / "metrics.json",
             "per_frame": out / "per_frame.csv"}
    curves, tracks = {label: (te, re_deg)}, {label: t}
    if report is not None:
        files.update(predictions_raw=out / "predictions_raw.txt", refine=out / "refine.csv")
        curves, tracks = {label: (te_raw, re_raw), f"{label}+refine": (te, re_deg)}, {label: t_raw,
                                                                                       f"{label}+refine": t}
    files["cdf"] = plot_cdf(out / "cdf.png", curves, units=units,
                            title=f"{label} on {split} ({len(frames)} frames)")
    files["trajectory"] = plot_trajectory(out / "trajectory.png", t_gt, tracks, units=units,
                                          title=f"{label}: {split} trajectory (top-down)")
    if graph_plot and has_graph:
        k = _pick_window(extras, graph_window)
        if k is not None:
            w = extras["windows"][k]
            graph = run.graph_cache(frames, run.cache_dir(cache_dir), progress=False).graph([names[i] for i in w])
            files["graph"] = plot_graph(out / "graph.png", extras["attention"][k], extras["edges"][k], graph.scores,
                                        title=f"{label}: window {k} ({names[w[0]]} ... {names[w[-1]]})")
    return EvalResult(out, summary, names, q, t, te, re_deg, no_edge, run.variant, units, t_gt, files, report,
                      q_raw, t_raw)


def format_table(result: EvalResult) -> str:
    """The printed summary: ``transcamp score``'s table plus the view-graph figures."""

    g = result.summary["graph"]
    lines = [format_summary(result.summary), "",
             f"view graphs: {g['windows']} windows, {g['edges_in']} edges, "
             f"{g['frames_without_edges']} frames without edges"]
    if g["edges_surviving"] is not None:
        lines.append(f"edges surviving the graph transformer: {g['edges_surviving']} of {g['edges_in']} "
                     f"({g['survival_rule']})")
    if "refine" in result.summary:
        raw = result.summary["refine"]["raw"]
        lines.append(f"{format_report(result.summary['refine'])}; before refinement: median "
                     f"{raw['median_translation_error']:.4g} {result.units} / "
                     f"{raw['median_rotation_error_deg']:.3g} deg")
    return "\n".join(lines)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, type=Path, help="run directory written by `transcamp train`")
    parser.add_argument("--split", default="test", choices=("train", "test"), help="split to evaluate (default test)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default RUN/eval-SPLIT)")
    parser.add_argument("--force", action="store_true",
                        help="write into an --out folder that holds other files than an eval's")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache root (default: the run's cache.dir, $TRANSCAMP_CACHE or ~/.cache/transcamp)")
    parser.add_argument("--data", type=int, default=0, metavar="I",
                        help="which dataset of a multi-dataset run (index into data:, default 0)")
    parser.add_argument("--thresholds", default=DEFAULT_THRESHOLDS_SPEC,
                        help=f"recall levels 'T,Rdeg' separated by ';' (default: {DEFAULT_THRESHOLDS_SPEC})")
    parser.add_argument("--skip", type=int, default=None, metavar="S",
                        help="windows take every S-th frame of the split (default: the run's localize.skip, else "
                             "graph.skip); "
                             "e.g. 1 for a run trained with graph.skip=k-1 under an every-k-th test protocol")
    parser.add_argument("--graph-window", type=int, default=None, metavar="K",
                        help="window drawn in graph.png (default: the one with the most edges)")
    parser.add_argument("--no-graph-plot", action="store_true", help="do not write graph.png")
    parser.add_argument("--no-view", action="store_true",
                        help="do not write view.html (the interactive 3D page of the map and the poses, docs/view.md)")
    add_refine_arguments(parser, "refine the poses geometrically against a map of the training views (needs "
                                 "intrinsics; see docs/refine.md): predictions.txt refined, predictions_raw.txt raw, "
                                 "refine.csv")
    add_correction_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    result = evaluate_run(args.run, args.split, args.out, args.device, args.cache,
                          parse_thresholds(args.thresholds), graph_plot=not args.no_graph_plot,
                          graph_window=args.graph_window, data_index=args.data, progress=not args.quiet,
                          skip=args.skip, refine=refine_request(args),
                          correction=correction_request(args), force=args.force)
    if not args.no_view:
        result.files["view"], notes = write_view(args.run, result.out_dir, result.out_dir / "view.html",
                                                 cache_dir=args.cache, progress=not args.quiet, force=args.force)
        result.summary.setdefault("warnings", []).extend(f"view.html: {note}" for note in notes)
    for w in result.summary.get("warnings", []):
        print(f"transcamp eval: warning: {w}", file=sys.stderr)
    print(f"transcamp eval: {args.run} ({result.variant}) on split {args.split}")
    print(format_table(result))
    print(f"wrote {', '.join(sorted(p.name for p in result.files.values()))} to {result.out_dir}")
    return 0
