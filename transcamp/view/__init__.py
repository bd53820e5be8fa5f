"""`transcamp view RUN [--eval DIR ...] --out FILE.html`: one self-contained page of a run's map and its localizations.

The page (docs/view.md) opens offline, from a file or a mail attachment: plotly's JavaScript
bundle, the data and the thumbnails are all inside it. It shows, in one rotatable 3D scene
(plotly ``Scatter3d``, WebGL):

* the run's refinement map (``refine.map``: read from the graph cache, built only with
  ``--build-map``), at most ``max_points`` points drawn at random, each coloured by the pixel of
  the training image at its first observation (per-image colours where the keypoints are not
  cached);
* the training cameras as grey frustums;
* the evaluated frames of each ``--eval`` folder (``transcamp eval``'s files): ground truth,
  network (``predictions_raw.txt`` with ``--refine``, else ``predictions.txt``) and refined poses
  as frustums of three styles, and a line from each ground truth to each estimate coloured by
  its translation error;
* one window's view graph (the frames of a test window, edges between their ground-truth centres
  coloured and widened by ``m_ij``, the graph cache's match score), chosen in a list.

Beside the scene: a panel that shows the camera clicked (thumbnail, errors, inliers, refinement
path and reason, window), filters (estimate, error above a threshold, refinement path), and each
eval's summary table and ``cdf.png``. Thumbnails are JPEG, at most ``thumb_px`` pixels on their
long side, all together at most ``THUMB_BUDGET`` bytes (smaller ones are made when they would
exceed it), so that a 1,000-frame capture stays under :data:`~transcamp.view.scene.PAGE_BOUND_MB` (docs/view.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from transcamp.io import check_output, write_atomic_text
from transcamp.runs import RUN_FILES
from transcamp.view.page import render_page
from transcamp.view.scene import MAX_POINTS, THUMB_BUDGET, THUMB_PX, VIEW_FILE, collect


def write_view(run_dir: str | Path, eval_dir, out: str | Path, max_points: int = MAX_POINTS,
               thumb_px: int = THUMB_PX, thumb_budget: int = THUMB_BUDGET, cache_dir: str | Path | None = None,
               build_map: bool = False, progress: bool = False, force: bool = False) -> tuple[Path, list[str]]:
    """Write the page of ``run_dir`` and its eval folder(s) ``eval_dir`` (one path or several) to ``out``.

    Returns the page's path and its notes (what it could not show and why). ``out`` is checked
    first (``io.check_output``): never one of the inputs, nor another kind of file unless ``force``.
    """
    out = Path(out)
    folders = [Path(eval_dir)] if isinstance(eval_dir, (str, Path)) else [Path(d) for d in eval_dir]
    run_dir = Path(run_dir)
    check_output(out, "--out", VIEW_FILE, [run_dir / n for n in RUN_FILES]
                 + [d / n for d in folders for n in ("metrics.json", "cdf.png")], force)
    view = collect(run_dir, folders, max_points, thumb_px, thumb_budget, cache_dir, build_map, progress)
    return write_atomic_text(out, render_page(view)), view.notes


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, metavar="RUN", help="run directory written by `transcamp train`")
    parser.add_argument("--eval", dest="evals", action="append", type=Path, default=[], metavar="DIR",
                        help="a `transcamp eval` output folder of the run (repeatable: several variants on one "
                             "dataset; default RUN/eval-test)")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.html", help="the page to write")
    parser.add_argument("--max-points", type=int, default=MAX_POINTS, metavar="N",
                        help=f"map points drawn at most, chosen at random (default {MAX_POINTS:,})")
    parser.add_argument("--thumb-px", type=int, default=THUMB_PX, metavar="PX",
                        help=f"thumbnails' long side in pixels (default {THUMB_PX}; 0: none); all thumbnails "
                             f"together take at most {THUMB_BUDGET // 2**20} MiB, smaller ones are made past that")
    parser.add_argument("--build-map", action="store_true",
                        help="triangulate the refinement map when none is cached (matches training pairs: minutes)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache root (default: the run's cache.dir, $TRANSCAMP_CACHE or ~/.cache/transcamp)")
    parser.add_argument("--force", action="store_true", help="replace an --out file that is not a transcamp view page")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    path, notes = write_view(args.run, args.evals or [Path(args.run) / "eval-test"], args.out, args.max_points,
                             args.thumb_px, cache_dir=args.cache, build_map=args.build_map, progress=not args.quiet,
                             force=args.force)
    for note in notes:
        print(f"transcamp view: note: {note}", file=sys.stderr)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB); open it in a browser")
    return 0


