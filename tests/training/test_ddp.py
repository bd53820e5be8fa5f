"""DDP on CPU: two gloo processes train a few steps with synchronised gradients."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from helpers import tiny_overrides


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, jobs: list[tuple[str, list[str], str]], out_dir: str) -> None:
    """Each rank trains every job in turn, in one process group (spawning once for all of them)."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from transcamp.config import load_config
    from transcamp.training.loop import train

    for name, overrides, run_dir in jobs:
        result = train(load_config("synth", overrides), run_dir, progress=False)
        torch.save({"state": result.model.state_dict(), "step": result.step}, Path(out_dir) / f"{name}-rank{rank}.pt")
    dist.destroy_process_group()


CASES = {"frozen": (6, ()), "fine-tuned": (2, ("backbone.freeze=partial",))}


@pytest.fixture(scope="module")
def ddp_runs(synth_scene, tmp_path_factory):
    """Both cases trained by two gloo processes, spawned once."""
    from transcamp.config import cache_root, load_config
    from transcamp.data import load_parts

    out = tmp_path_factory.mktemp("ddp")
    jobs = []
    for name, (steps, extra) in CASES.items():
        overrides = tiny_overrides(synth_scene, synth_scene.parent / "train-cache", *extra, steps=steps)
        cfg = load_config("synth", overrides)
        load_parts(cfg, cache_root(cfg), "cpu", progress=False)  # warm the caches once
        jobs.append((name, overrides, str(out / name)))
    mp.spawn(_worker, args=(2, _free_port(), jobs, str(out)), nprocs=2, join=True)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_ddp_two_cpu_processes(ddp_runs, case):
    """Both ranks end with the same weights (with a fine-tuned backbone too: its gradients are
    synchronised like the rest)."""
    steps, extra = CASES[case]
    a = torch.load(ddp_runs / f"{case}-rank0.pt", weights_only=False)
    b = torch.load(ddp_runs / f"{case}-rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == steps
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
    assert any(k.startswith("backbone.") for k in a["state"]) == bool(extra)
    run_dir = ddp_runs / case
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == steps
    for k, v in ckpt["model"].items():
        assert torch.equal(v, a["state"][k])
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == list(range(1, steps + 1))  # rank 0 alone writes


@pytest.mark.slow
def test_torchrun_cli(synth_scene, tmp_path):
    """The documented recipe: ``torchrun --nproc_per_node 2 -m transcamp.cli train ...``."""
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    sets = [a for o in tiny_overrides(synth_scene, synth_scene.parent / "train-cache") for a in ("--set", o)]
    out = tmp_path / "tr"
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", str(_free_port()), "-m", "transcamp.cli",
           "train", "--config", "synth", "--out", str(out), "--no-progress", *sets]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert torch.load(out / "checkpoint.pt", weights_only=False)["step"] == 6
