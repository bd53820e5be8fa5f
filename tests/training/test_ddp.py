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


def _worker(rank: int, world: int, port: int, overrides: list[str], run_dir: str, out_dir: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from transcamp.config import load_config
    from transcamp.training.loop import train

    result = train(load_config("synth", overrides), run_dir, progress=False)
    torch.save({"state": result.model.state_dict(), "step": result.step}, Path(out_dir) / f"rank{rank}.pt")
    dist.destroy_process_group()


@pytest.mark.parametrize("steps, extra", [(6, ()), (2, ("backbone.freeze=partial",))], ids=["frozen", "fine-tuned"])
def test_ddp_two_cpu_processes(synth_scene, tmp_path, steps, extra):
    """Both ranks end with the same weights (with a fine-tuned backbone too: its gradients are
    synchronised like the rest)."""
    from transcamp.config import cache_root, load_config
    from transcamp.data import load_parts

    overrides = tiny_overrides(synth_scene, synth_scene.parent / "train-cache", *extra, steps=steps)
    cfg = load_config("synth", overrides)
    load_parts(cfg, cache_root(cfg), "cpu", progress=False)  # warm the caches once
    run_dir = tmp_path / "ddp"
    mp.spawn(_worker, args=(2, _free_port(), overrides, str(run_dir), str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=False)
    b = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == steps
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
    assert any(k.startswith("backbone.") for k in a["state"]) == bool(extra)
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
