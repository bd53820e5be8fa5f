"""Run folders: checkpoints hold plain data, are read without running code, and bad ones get one clear error."""

from __future__ import annotations

import json
import os
import runpy
import shutil
from pathlib import Path

import pytest
import torch

from transcamp import cli
from transcamp.errors import TransCampError
from transcamp.runs import CHECKPOINT_FORMAT, load_checkpoint, load_run, read_weights_file

MARKER = "transcamp-test-pwned"


class Payload:
    """An object whose unpickling runs a shell command (what a hostile shared checkpoint holds)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def hostile_copy(run_dir: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of a real run whose checkpoint also carries the payload."""
    bad = tmp_path / "hostile-run"
    shutil.copytree(run_dir, bad)
    marker = tmp_path / MARKER
    ckpt = torch.load(bad / "checkpoint.pt", weights_only=True)
    ckpt["extra"] = Payload(marker)
    torch.save(ckpt, bad / "checkpoint.pt")
    return bad, marker


def test_a_written_checkpoint_is_plain_data(run_dir):
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)  # raises on any other object
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["variant"] == "transcamp"
    assert load_run(run_dir).normalizers[0].to_dict() == ckpt["normalizers"][0]


def test_planted_object_never_runs(run_dir, tmp_path, capsys):
    bad, marker = hostile_copy(run_dir, tmp_path)
    with pytest.raises(TransCampError, match="could run code"):
        load_checkpoint(bad / "checkpoint.pt")
    commands = [
        ["eval", "--run", str(bad), "--out", str(tmp_path / "ev"), "--quiet"],
        ["localize", "--checkpoint", str(bad), "--images", str(tmp_path), "--out", str(tmp_path / "p.txt")],
        ["export", "--run", str(bad), "--format", "torchscript", "--out", str(tmp_path / "m.pt")],
        ["train", "--resume", "--out", str(bad), "--no-progress"],
        ["train", "--config", str(bad / "config.yaml"), "--init-from", str(bad), "--out", str(tmp_path / "new"),
         "--no-progress"],
    ]
    for argv in commands:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "could run code" in err, (argv, err)
    assert not marker.exists()


def test_wrong_structure_and_garbage_are_named(run_dir, tmp_path):
    bad = tmp_path / "run"
    shutil.copytree(run_dir, bad)
    ckpt = torch.load(bad / "checkpoint.pt", weights_only=True)
    del ckpt["variant"]
    torch.save(ckpt, bad / "checkpoint.pt")
    with pytest.raises(TransCampError, match=r"--run .*'variant' is missing"):
        load_run(bad)
    torch.save([1, 2], bad / "checkpoint.pt")
    with pytest.raises(TransCampError, match="not a transcamp checkpoint"):
        load_run(bad)
    (bad / "checkpoint.pt").write_bytes(b"not a zip file")
    with pytest.raises(TransCampError, match="cannot read the checkpoint"):
        read_weights_file(bad / "checkpoint.pt", "--init-from")
    ckpt["variant"], ckpt["format"] = "transcamp", 1
    torch.save(ckpt, bad / "checkpoint.pt")
    with pytest.raises(TransCampError, match="checkpoint format 1"):
        load_run(bad, option="--checkpoint")


def test_training_speed_script_times_each_saving(run_dir, tmp_path, capsys):
    """``scripts/training_speed.py`` (the per-step savings of CHANGELOG.md, 0.1.0) on a trained run."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "training_speed.py"
    main = runpy.run_path(str(script), run_name="training_speed")["main"]
    main([str(run_dir), "--steps", "3", "--out", str(tmp_path / "speed.json")])
    out = json.loads((tmp_path / "speed.json").read_text())
    assert out == json.loads(capsys.readouterr().out)
    assert out["optimizer"]["tensors"] > 10 and out["optimizer"]["fused_ms"] > 0
    assert out["match_files"]["files"] > 0 and out["window_graphs"]["windows"] == 200
    assert all(v > 0 for part in ("match_files", "window_graphs") for k, v in out[part].items() if k.endswith("ms")
               or k.endswith("window"))
