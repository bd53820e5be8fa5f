"""The anchors' geometric start of training frames, as training draws their anchors, against the start of the
frames a run predicted (its validation or test split), both with the run's fixed ray weights.

A learned correction is fitted to the training frames' starts; if these are more accurate than the starts of
the frames it is asked to correct, it learns to make small fixes where large ones are needed. This prints
the quantiles of both start errors per run and plots their CDFs:

    python scripts/start_distributions.py runs/bench/rays/val-fixed/{fox,roof,bird}/transcamp-seed0 \
        --out docs/figures/start-distributions.png

Each RUN must be an anchored, triangulating run (``model.anchor_triangulate``) with an ``eval-test`` folder
predicted at ``model.correction_scale`` 0 (the start alone), as ``bench accuracy --validation`` writes it.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

QUANTILES = (0.25, 0.5, 0.75, 0.9)


def training_starts(run_dir: Path) -> np.ndarray:
    """The start error of every training frame of ``run_dir`` with its training anchors (the candidates the
    sampler draws its triangulating anchors from), in the data's units."""
    import torch

    from transcamp.anchors import attach_anchors
    from transcamp.config import cache_root
    from transcamp.data import load_parts
    from transcamp.errors import TransCampError
    from transcamp.runs import load_run

    run = load_run(run_dir)
    model, cfg = run.model, run.config
    n = int(getattr(model, "anchor_triangulate", 0))
    if n < 2:
        raise TransCampError(f"{run_dir}: not a triangulating anchored run (model.anchor_triangulate)")
    caches = cache_root(cfg)
    parts = load_parts(cfg, caches, "cpu", progress=False, need_graph=True)
    attach_anchors(model, parts, cfg["train"], caches, cfg["graph"], progress=False)
    part = parts[0]
    idx = torch.as_tensor(part.anchors[:, :n]).unsqueeze(0)
    geom = torch.as_tensor(part.anchor_geometry[:, :n], dtype=torch.float32).unsqueeze(0)
    with torch.no_grad():
        point, inputs = model._triangulated(idx, geom)
    truth = part.normalizer.normalize(np.stack([f.t for f in part.train]))
    start = np.where(inputs[0, :, :1].numpy() > 0.5, point[0].numpy(), model.anchor_pose[idx[0, :, 0], 4:].numpy())
    return np.linalg.norm(start - truth, axis=1) * part.normalizer.scale


def predicted_starts(run_dir: Path) -> np.ndarray:
    """The per-frame translation errors of ``RUN/eval-test`` (the run's validation or test frames)."""
    with open(run_dir / "eval-test" / "per_frame.csv", newline="", encoding="utf-8") as fh:
        return np.array([float(r["translation_error"]) for r in csv.DictReader(fh)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="anchored run folders with an eval-test at scale 0")
    parser.add_argument("--out", type=Path, default=None, help="a PNG of the two CDFs per run")
    args = parser.parse_args(argv)
    from transcamp.errors import TransCampError, one_line

    rows = []
    try:
        for run_dir in args.runs:
            rows.append((run_dir, training_starts(run_dir), predicted_starts(run_dir)))
    except (TransCampError, OSError, KeyError) as exc:
        print(f"start_distributions: {one_line(exc)}", file=sys.stderr)
        return 2
    head = "  ".join(f"q{int(q * 100)}" for q in QUANTILES)
    print(f"{'run':<50} {'frames':<10} {head}")
    for run_dir, train, pred in rows:
        for label, err in (("training", train), ("predicted", pred)):
            qs = "  ".join(f"{v:.4f}" for v in np.quantile(err, QUANTILES))
            print(f"{str(run_dir)[-50:]:<50} {label} {len(err):>4}  {qs}")
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.2), squeeze=False)
        for ax, (run_dir, train, pred) in zip(axes[0], rows):
            for label, err in (("training frames (as trained)", train), ("predicted frames", pred)):
                ax.plot(np.sort(err), np.linspace(0, 1, len(err)), label=f"{label}, n={len(err)}")
            ax.set_xscale("log")
            ax.set_title(run_dir.parent.name if run_dir.name.startswith("transcamp") else run_dir.name)
            ax.set_xlabel("start's translation error")
        axes[0][0].set_ylabel("share of frames")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
