"""How much a trained anchored run's network adds to its pose-part start (docs/training.md, "Triangulated anchors").

Predicts a run's split twice: as trained, and with the pose head's correction switched off (its
last layer zeroed), which returns exactly the pose part each node starts from: the anchor's
pose turned by the two-view rotation, with ``model.anchor_triangulate`` its centre where the
anchors' rays meet, averaged over the votes. Prints both median errors::

    python scripts/anchor_start.py runs/demo/runs/transcamp [--split test]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from transcamp.evaluate import load_run_dataset
from transcamp.metrics import pose_errors
from transcamp.runs import load_run


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="run directory of an anchored `transcamp train`")
    ap.add_argument("--split", default="test")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = load_run(args.run)
    if not getattr(run.model, "anchored", False):
        ap.error(f"{args.run}: not an anchored run (model.anchor: none)")
    frames = load_run_dataset(run)[0].split(args.split)
    q_gt, t_gt = np.stack([f.q for f in frames]), np.stack([f.t for f in frames])
    rows = []
    for label in ("network", "start (correction off)"):
        q, t, _ = run.predict(frames, progress=False)
        te, re = pose_errors(q, t, q_gt, t_gt)
        rows.append(f"{label:24s} median {np.median(te):.3f} / {np.median(re):.2f} deg, "
                    f"mean {te.mean():.3f} / {re.mean():.2f} deg")
        last = run.model.abs_head.mlp[-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
    print(f"{args.run} ({args.split}, {len(frames)} frames; translation in the data's units)")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
