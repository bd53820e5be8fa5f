"""`transcamp pretrain`: train on many synthetic rooms, for `transcamp train --init-from` on a scene.

The paper pretrains on ScanNet before fine-tuning on each scene. Offline, the stand-in is the
built-in renderer: ``--rooms N`` rooms (scene seeds ``--first-seed`` .. ``+N-1``; each seed
gives other textures, objects and walks in a room of the same size), the last walk of each held
out (scored at the end of pretraining, in ``run/metrics.jsonl``), trained as one run on the list
of rooms (each room keeps its own translation normaliser). Everything lands in ``--out``:

- ``rooms/room-SEED`` – the rendered rooms (7Scenes layout), reused when already there;
- ``cache/`` – their embeddings and view graphs;
- ``run/`` – the pretraining run; ``transcamp train --init-from OUT/run`` starts a scene from it.

An interrupted pretraining resumes where it stopped (rooms rendered, caches and the run's
checkpoint are kept): run the same command again. The demo's room is seed 0, so the default
``--first-seed 1000`` never pretrains on the scene it is later scored on.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from transcamp.config import load_config
from transcamp.config_keys import ANCHORS_OFF
from transcamp.errors import TransCampError
from transcamp.runs import checkpoint_step
from transcamp.synth import synthesize
from transcamp.training.loop import train


def render_rooms(out: Path, rooms: int, first_seed: int, sequences: int, frames: int,
                 progress: bool = True) -> list[Path]:
    """Render (or reuse) the rooms; returns their folders."""
    if rooms < 1:
        raise TransCampError(f"--rooms must be >= 1, got {rooms}")
    if sequences < 2:
        raise TransCampError(f"--sequences must be >= 2 (the last walk of each room is held out), got {sequences}")
    params = {"num_sequences": sequences, "frames_per_sequence": frames, "test_sequences": 1}
    roots = []
    for i in range(rooms):
        seed = first_seed + i
        root = out / "rooms" / f"room-{seed}"
        meta = root / "synth.json"
        have = json.loads(meta.read_text()) if meta.is_file() else None
        if have is None or any(have.get(k) != v for k, v in dict(params, seed=seed).items()):
            if progress:
                print(f"pretrain: rendering room {i + 1}/{rooms} (seed {seed})", flush=True)
            synthesize(root, seed=seed, depth=False, progress=progress, force=True, **params)
        roots.append(root)
    return roots


def pretrain_config(config: str, overrides: list[str], roots: list[Path], cache: Path) -> dict:
    """``config`` plus ``overrides`` with ``data`` replaced by the rooms (7Scenes layout).

    Without anchors (``model.anchor: none``): an anchor bank holds one scene's training frames, so
    the scene trained afterwards takes these weights with ``--set model.anchor=none`` too."""
    cfg = load_config(config, overrides)
    if cfg["model"].get("anchor", "none") != "none":  # anchors belong to one scene's training frames
        cfg = load_config(cfg, list(ANCHORS_OFF))
    cfg["data"] = [{"format": "7scenes", "root": str(r.absolute())} for r in roots]
    cfg = load_config(cfg, [f"cache.dir={cache.absolute()}"])
    steps = int(cfg["train"]["steps"])
    return load_config(cfg, [f"train.eval_every={steps}"])


def pretrain(out: str | Path, rooms: int, config: str = "synth", overrides: list[str] | None = None,
             first_seed: int = 1000, sequences: int = 4, frames: int = 100, progress: bool = True) -> dict:
    """Render, prepare and train (each step resumed when already done); returns a summary."""
    out = Path(out)  # created by the first room rendered
    start = time.perf_counter()
    roots = render_rooms(out, rooms, first_seed, sequences, frames, progress)
    rendered = time.perf_counter() - start
    cfg = pretrain_config(config, list(overrides or []), roots, out / "cache")
    run_dir = out / "run"
    no_anchor = "".join(f" --set {s}" for s in ANCHORS_OFF)
    if progress:
        print(f"pretrain: without anchors (one scene's training frames each); fine-tune with{no_anchor}", flush=True)
    done = checkpoint_step(run_dir)
    steps = int(cfg["train"]["steps"])
    if done >= steps:
        action = f"reused (step {done})"
    else:
        resume = (run_dir / "checkpoint.pt").is_file()
        if resume and load_config(run_dir / "config.yaml") != cfg:
            raise TransCampError(f"--out {out}: {run_dir} was pretrained with other settings (rooms, config or "
                                 "--set); run the same command to resume it, or choose another --out")
        train(cfg, run_dir, resume=resume, progress=progress)
        action = f"resumed from step {done}" if resume else "trained"
    summary = {"out": str(out), "rooms": rooms, "seeds": [first_seed, first_seed + rooms - 1],
               "train_frames": rooms * (sequences - 1) * frames, "steps": steps, "run": str(run_dir),
               "training": action,
               "seconds": {"render": round(rendered, 1), "total": round(time.perf_counter() - start, 1)},
               "init_from": f"transcamp train --init-from {run_dir}{no_anchor} ..."}
    (out / "pretrain.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def configure_parser(parser) -> None:
    parser.add_argument("--out", required=True, help="folder for the rooms, their caches and the run")
    parser.add_argument("--rooms", type=int, required=True, help="number of synthetic rooms to train on")
    parser.add_argument("--config", default="synth", help="training config (default: the packaged synth)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value (repeatable); the model section must match the "
                             "config the scene is later trained with")
    parser.add_argument("--first-seed", type=int, default=1000, help="scene seed of the first room (default 1000)")
    parser.add_argument("--sequences", type=int, default=4, help="walks per room, the last held out (default 4)")
    parser.add_argument("--frames", type=int, default=100, help="frames per walk (default 100)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    summary = pretrain(args.out, args.rooms, args.config, args.overrides, args.first_seed, args.sequences,
                       args.frames, progress=not args.no_progress)
    print(json.dumps(summary))
    return 0
