"""Measure one training lever on the synthetic scene: train ``synth.yaml`` plus overrides, score it.

The protocol of docs/training.md, "Levers on the synthetic scene": settings are chosen on
*validation walks* (``--split val``: ``--val-scene``, the same room and training walks as the
demo's scene with two further random test walks in place of its test walk), and only the chosen
default is scored on the demo's held-out test walk (``--split test``: ``--scene``). Every run
appends one JSON row to ``--out``; a row already there (same label, split and seed) is not run
again, so an interrupted sweep resumes.

    python scripts/synth_levers.py --make-val-scene
    python scripts/synth_levers.py --label base --seeds 0,1,2
    python scripts/synth_levers.py --label global --seeds 0,1,2 --set model.attention_scope=global
    python scripts/synth_levers.py --summary

``--make-val-scene`` renders the validation scene: ``synthesize(seed=0, 6 walks, 3 of them test)``
gives the demo's three training walks and its test walk (byte-identical) plus two more random
test walks; the demo's test walk (seq-04) is then deleted and TestSplit.txt lists the other two.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import torch

from transcamp.config import load_config
from transcamp.synth import synthesize
from transcamp.training.loop import train


def _done(out: Path) -> set[tuple]:
    if not out.is_file():
        return set()
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    return {(r["label"], r["split"], r["seed"]) for r in rows}


def make_val_scene(folder: Path) -> None:
    """The validation scene of the module doc (the same room and training walks as the demo)."""
    synthesize(folder, seed=0, num_sequences=6, frames_per_sequence=100, test_sequences=3, depth=False)
    shutil.rmtree(folder / "seq-04")
    (folder / "TestSplit.txt").write_text("sequence5\nsequence6\n")


def summary(out: Path) -> str:
    """Markdown table of ``--out``: per label and split, each seed's median errors and their mean."""
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["label"], r["split"]), []).append(r)
    lines = ["| label | split | seeds | median t [m] / r [deg] per seed | mean over seeds | s per run |",
             "|---|---|---|---|---|---|"]
    for (label, split), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        t = [r.get(f"{split}_median_translation_error", float("nan")) for r in rs]
        a = [r.get(f"{split}_median_rotation_error_deg", float("nan")) for r in rs]
        per = ", ".join(f"{x:.3f} / {y:.2f}" for x, y in zip(t, a))
        secs = sum(r["seconds"] for r in rs) / len(rs)
        lines.append(f"| {label} | {split} | {','.join(str(r['seed']) for r in rs)} | {per} | "
                     f"{sum(t) / len(t):.3f} / {sum(a) / len(a):.2f} | {secs:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="runs/demo/scene", help="the demo's scene (make demo): --split test")
    ap.add_argument("--val-scene", default="runs/levers/valscene", help="the validation scene: --split val")
    ap.add_argument("--cache", default="runs/levers/cache")
    ap.add_argument("--runs", default="runs/levers/runs")
    ap.add_argument("--out", default="runs/levers/results.jsonl")
    ap.add_argument("--label", help="name of the lever (required unless --summary)")
    ap.add_argument("--summary", action="store_true", help="print the table of --out and stop")
    ap.add_argument("--make-val-scene", action="store_true", help="render --val-scene and stop")
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--variant", default="transcamp")
    ap.add_argument("--config", default="synth")
    ap.add_argument("--init-from", default=None)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    args = ap.parse_args(argv)
    if args.make_val_scene:
        make_val_scene(Path(args.val_scene))
        return
    if args.summary:
        print(summary(Path(args.out)))
        return
    if not args.label:
        ap.error("--label is required")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for seed in [int(s) for s in args.seeds.split(",")]:
        if (args.label, args.split, seed) in _done(out):
            print(f"{args.label} {args.split} seed {seed}: done already")
            continue
        scene = args.val_scene if args.split == "val" else args.scene
        sets = [f"data.root={Path(scene).absolute()}", f"cache.dir={Path(args.cache).absolute()}",
                f"model.variant={args.variant}", f"train.seed={seed}"]
        cfg = load_config(args.config, sets + args.overrides)
        steps = int(cfg["train"]["steps"])
        cfg = load_config(cfg, [f"train.eval_every={steps}", f"train.checkpoint_every={steps}"])
        run_dir = Path(args.runs) / f"{args.label}-{args.split}-s{seed}"
        shutil.rmtree(run_dir, ignore_errors=True)  # a run cut short is redone from the start
        t0 = time.perf_counter()
        res = train(cfg, run_dir, progress=False, init_from=args.init_from)
        row = {"label": args.label, "split": args.split, "seed": seed, "variant": args.variant,
               "overrides": args.overrides, "init_from": args.init_from, "steps": res.step,
               "seconds": round(time.perf_counter() - t0, 1),
               **{k.replace("test_", f"{args.split}_", 1): v for k, v in res.metrics.items()}}
        with out.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        key = f"{args.split}_median"
        print(f"{args.label} {args.split} seed {seed}: {row.get(key + '_translation_error', float('nan')):.3f} m "
              f"{row.get(key + '_rotation_error_deg', float('nan')):.2f} deg, {row['seconds']} s", flush=True)


if __name__ == "__main__":
    main()
