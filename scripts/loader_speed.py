"""Fine-tuning time per step with `train.loader_workers` 0 and 1, alternating (CHANGELOG.md, "Training batches").

Usage: ``python scripts/loader_speed.py WORK_DIR [STEPS]``: renders a small synthetic scene into
WORK_DIR (once), then trains ``--config synth`` with ``backbone.freeze=partial``,
``backbone.augment_copies=2`` and ``train.batch=2`` for STEPS steps (default 10), twice per
setting in the order 0, 1, 0, 1, each in a fresh run folder, and prints seconds per step (the
training loop, its final evaluation included) and a JSON line.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from transcamp.config import load_config
from transcamp.synth import synthesize
from transcamp.training.loop import train


def main(argv: list[str]) -> int:
    work = Path(argv[0])
    steps = int(argv[1]) if len(argv) > 1 else 10
    scene = work / "scene"
    if not (scene / "synth.json").is_file():
        synthesize(scene, seed=0, num_sequences=3, frames_per_sequence=60, test_sequences=1)
    out: dict[int, list[float]] = {0: [], 1: []}
    for rep in range(2):
        for workers in (0, 1):
            run_dir = work / f"run-{rep}-{workers}"
            shutil.rmtree(run_dir, ignore_errors=True)
            cfg = load_config("synth", [f"data.root={scene}", f"cache.dir={work / 'cache'}", "backbone.freeze=partial",
                                        "backbone.augment_copies=2", f"train.steps={steps}",
                                        f"train.eval_every={steps}", f"train.checkpoint_every={steps}",
                                        f"train.loader_workers={workers}", "train.device=cpu", "train.batch=2"])
            t0 = time.perf_counter()
            result = train(cfg, run_dir, progress=False)
            out[workers].append(result.seconds / steps)
            print(f"workers {workers}: {result.seconds / steps:.3f} s/step (training loop {result.seconds:.1f} s, "
                  f"total {time.perf_counter() - t0:.1f} s)", flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
