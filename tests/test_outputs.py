"""Every command's ``--out``: never one of its inputs, never another kind of file without ``--force``,
checked before any work; a full disk is one line naming the file (``transcamp.io.check_output``)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import copy_test_images, tiny_overrides

from transcamp import cli
from transcamp.posefile import read_poses, write_poses

NO_SPACE = "No space left on device (free space, or choose another --out)"


def one_error_line(capsys, command: str) -> str:
    """The error line a failed command printed last on stderr, checked to be its only error and no traceback
    (before it: only notes, such as localize's first export of the run)."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines and lines[-1].startswith(f"transcamp {command}: error: "), lines
    assert not [ln for ln in lines[:-1] if "error" in ln.lower() or "Traceback" in ln], lines
    return lines[-1]


@pytest.fixture
def full_disk(monkeypatch):
    """``full_disk(name)``: from then on, atomic writes of files called ``name`` write to /dev/full,
    so that the kernel answers ENOSPC as on a full disk (their temporary file is a link to it)."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    real, names = tempfile.mkstemp, set()

    def mkstemp(*args, **kwargs):
        fd, tmp = real(*args, **kwargs)
        if kwargs.get("prefix") in {f".{n}." for n in names}:
            os.close(fd)
            os.unlink(tmp)
            os.symlink("/dev/full", tmp)
            fd = os.open(tmp, os.O_WRONLY)
        return fd, tmp

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    return names.add


@pytest.fixture
def fake_run(tmp_path) -> Path:
    """A folder with a run's file names: the --out checks refuse before anything reads them."""
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.yaml", "normalizer.json", "checkpoint.pt"):
        (run / name).write_text("never read\n")
    return run


@pytest.fixture
def images(tmp_path) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(folder / name), np.full((24, 32, 3), 100, np.uint8))
    return folder


def poses_file(path: Path) -> Path:
    return write_poses(path, ["a.png"], [[1.0, 0, 0, 0]], [[0.0, 1, 2]], comment="a poses file")


def test_localize_never_writes_over_an_input(fake_run, images, tmp_path, capsys):
    K = tmp_path / "K.txt"
    np.savetxt(K, [[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    (tmp_path / "link.txt").symlink_to(images / "b.png")
    for out in (images / "a.png", tmp_path / "link.txt", fake_run / "checkpoint.pt", fake_run / "config.yaml", K):
        before = out.read_bytes()
        for force in ([], ["--force"]):
            assert cli.main(["localize", "--checkpoint", str(fake_run), "--images", str(images), "--intrinsics", str(K),
                             "--out", str(out), "--quiet", *force]) == 2
            assert "is the input file" in one_error_line(capsys, "localize"), (out, force)
        assert out.read_bytes() == before


def test_an_existing_out_of_another_kind_needs_force(fake_run, images, tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    assert cli.main(["localize", "--checkpoint", str(fake_run), "--images", str(images), "--out", str(notes)]) == 2
    assert "is not a poses file" in (err := one_error_line(capsys, "localize")) and "--force" in err
    assert cli.main(["localize", "--checkpoint", str(fake_run), "--images", str(images), "--out", str(notes),
                     "--force"]) == 2
    assert "--out" not in one_error_line(capsys, "localize")  # past the --out check: the fake run is refused
    src = poses_file(tmp_path / "src.txt")
    assert cli.main(["convert", "--in", str(src), "--out", str(notes)]) == 2
    assert "is not a poses file" in one_error_line(capsys, "convert") and notes.read_text() == "my notes\n"
    assert cli.main(["convert", "--in", str(src), "--out", str(notes), "--force"]) == 0
    assert cli.main(["convert", "--in", str(src), "--out", str(notes)]) == 0  # a poses file now: replaced
    assert read_poses(notes).names == ["a.png"]
    capsys.readouterr()
    folder = tmp_path / "score"
    folder.mkdir()
    (folder / "mine.txt").write_text("x")
    assert cli.main(["score", "--pred", str(src), "--gt", str(src), "--out", str(folder)]) == 2
    assert "holds 'mine.txt'" in one_error_line(capsys, "score")
    assert cli.main(["score", "--pred", str(src), "--gt", str(src), "--out", str(folder), "--force"]) == 0
    assert (folder / "metrics.json").is_file() and (folder / "mine.txt").read_text() == "x"
    capsys.readouterr()
    assert cli.main(["eval", "--run", str(fake_run), "--out", str(folder)]) == 2
    assert "--out" in one_error_line(capsys, "eval")  # refused before the run is read
    assert cli.main(["eval", "--run", str(fake_run), "--out", str(fake_run)]) == 2
    assert "holds 'checkpoint.pt'" in one_error_line(capsys, "eval")


def test_missing_folders_are_made_and_a_file_above_is_refused(tmp_path, capsys):
    src = poses_file(tmp_path / "src.txt")
    assert cli.main(["convert", "--in", str(src), "--out", str(tmp_path / "a" / "b" / "out.txt")]) == 0
    assert cli.main(["score", "--pred", str(src), "--gt", str(src), "--out", str(tmp_path / "c" / "d")]) == 0
    capsys.readouterr()
    assert cli.main(["convert", "--in", str(src), "--out", str(src / "out.txt")]) == 2
    assert f"{src} is a file, not a folder" in one_error_line(capsys, "convert")
    assert cli.main(["score", "--pred", str(src), "--gt", str(src), "--out", str(src)]) == 2
    assert "is a file, expected a folder" in one_error_line(capsys, "score")


def test_export_out_is_checked_before_any_work(fake_run, tmp_path, capsys):
    (tmp_path / "notes.pt").write_text("notes")
    for out, fmt, needle in [(tmp_path, "onnx", "is a folder"), (fake_run / "checkpoint.pt", "torchscript", "input"),
                             (tmp_path / "m.pt", "onnx", "needs a name ending .onnx"),
                             (tmp_path / "m.onnx", "torchscript", "not ending .onnx"),
                             (tmp_path / "notes.pt", "torchscript", "is not a transcamp export")]:
        assert cli.main(["export", "--run", str(fake_run), "--format", fmt, "--out", str(out)]) == 2
        assert needle in one_error_line(capsys, "export"), out
    assert (fake_run / "checkpoint.pt").read_text() == "never read\n"


def test_a_full_disk_is_one_line_naming_the_file(full_disk, tmp_path, capsys):
    src = poses_file(tmp_path / "src.txt")
    out = tmp_path / "out.txt"
    full_disk("out.txt")
    assert cli.main(["convert", "--in", str(src), "--out", str(out)]) == 2
    assert one_error_line(capsys, "convert") == f"transcamp convert: error: cannot write {out}: {NO_SPACE}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.txt"]  # no temporary file left behind


def test_a_full_disk_in_eval_localize_and_train(full_disk, run_dir, synth_scene, tmp_path, capsys):
    full_disk("predictions.txt")
    assert cli.main(["eval", "--run", str(run_dir), "--out", str(tmp_path / "eval"), "--quiet", "--device", "cpu"]) == 2
    assert one_error_line(capsys, "eval").endswith(f"cannot write {tmp_path / 'eval' / 'predictions.txt'}: {NO_SPACE}")

    query = copy_test_images(tmp_path, synth_scene, 3)
    full_disk("poses.txt")
    out = tmp_path / "poses.txt"
    assert cli.main(["localize", "--checkpoint", str(run_dir), "--images", str(query), "--out", str(out), "--quiet",
                     "--device", "cpu"]) == 2
    assert one_error_line(capsys, "localize").endswith(f"cannot write {out}: {NO_SPACE}") and not out.exists()

    full_disk("checkpoint.pt")
    sets = [a for o in tiny_overrides(synth_scene, synth_scene.parent / "train-cache", steps=2) for a in ("--set", o)]
    train_dir = tmp_path / "run"
    assert cli.main(["train", "--config", "synth", "--out", str(train_dir), "--no-progress", *sets]) == 2
    assert one_error_line(capsys, "train") == (f"transcamp train: error: cannot write {train_dir / 'checkpoint.pt'}: "
                                               f"{NO_SPACE}")
    assert not [p for p in train_dir.iterdir() if p.name.endswith(".tmp")]
