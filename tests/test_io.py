"""transcamp.io: atomic writes and the one image reader (truncated files refused with their name)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import cv2
import numpy as np
import pytest

from transcamp.errors import TransCampError
from transcamp.io import (
    OutputKind,
    atomic_path,
    check_output,
    files_of,
    read_gray,
    read_rgb,
    write_atomic_json,
    write_atomic_text,
)


@pytest.fixture
def image() -> np.ndarray:
    rng = np.random.default_rng(0)
    return cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), (5, 5), 2)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_truncated_images_are_refused_with_their_name(tmp_path, image, ext):
    path = tmp_path / f"frame{ext}"
    cv2.imwrite(str(path), image)
    full = read_rgb(path)
    assert full.shape == (48, 64, 3) and read_gray(path).shape == (48, 64)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for reader in (read_rgb, read_gray):
        with pytest.raises(TransCampError, match=rf"{path.name}.*cut short"):
            reader(path)
    path.write_bytes(b"")
    with pytest.raises(TransCampError, match="unreadable"):
        read_rgb(path)
    with pytest.raises(TransCampError, match="does not exist"):
        read_rgb(tmp_path / "missing.png")


def test_grey_and_colour_agree(tmp_path, image):
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), image)
    rgb = read_rgb(path)
    assert np.array_equal(rgb, image[:, :, ::-1])
    assert np.abs(read_gray(path).astype(int) - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)).max() <= 1


def test_atomic_writes_leave_no_partial_file(tmp_path):
    target = tmp_path / "sub" / "out.json"
    write_atomic_json(target, {"a": 1})
    assert target.read_text() == '{\n  "a": 1\n}\n'
    with pytest.raises(TypeError):
        write_atomic_json(target, {"a": object()})      # fails while encoding: the old file stays
    assert target.read_text() == '{\n  "a": 1\n}\n'
    write_atomic_text(target, "new\n")
    assert target.read_text() == "new\n" and sorted(p.name for p in target.parent.iterdir()) == ["out.json"]


def test_output_kind_checks(tmp_path):
    (tmp_path / "f.txt").write_text("x")
    folder, file = OutputKind("a folder", folder=True), OutputKind("a file")
    with pytest.raises(TransCampError, match="--out .* is a file"):
        check_output(tmp_path / "f.txt", "--out", folder)
    with pytest.raises(TransCampError, match="--out .* is a folder"):
        check_output(tmp_path, "--out", file)
    assert check_output(tmp_path / "new", "--out", folder) == tmp_path / "new"


def test_outputs_follow_the_umask_and_private_files_are_0600(tmp_path):
    """Under umask 002 an output is 0664 (shared with the group), a cache's private file 0600
    (the umask is read once, when transcamp.io is imported: hence a fresh interpreter)."""
    code = ("import os, sys; os.umask(0o002); from transcamp.io import write_atomic_text; "
            "write_atomic_text(sys.argv[1], 'x'); write_atomic_text(sys.argv[2], 'x', private=True)")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "out.txt"), str(tmp_path / "cache.txt")], check=True)
    assert stat.S_IMODE((tmp_path / "out.txt").stat().st_mode) == 0o664
    assert stat.S_IMODE((tmp_path / "cache.txt").stat().st_mode) == 0o600


def test_a_failed_or_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "model.onnx"
    target.write_text("old")
    for error in (KeyboardInterrupt, OSError):
        with pytest.raises(error), atomic_path(target) as part:
            part.write_text("half")
            raise error()
        assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]
    with pytest.raises(OSError) as exc, atomic_path(target):
        raise OSError(28, "No space left on device")
    assert exc.value.filename == str(target)  # what the CLI names in its one line


def test_check_output_refuses_inputs_even_with_force(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "frame.png").write_bytes(b"png")
    os.link(data / "frame.png", tmp_path / "linked.txt")
    poses = OutputKind("a poses file", marker="# name")
    for force in (False, True):
        with pytest.raises(TransCampError, match="is the input file .*frame.png"):
            check_output(tmp_path / "linked.txt", "--out", poses, files_of(data), force=force)
    (tmp_path / "old.txt").write_text("# transcamp\n# name tx\nx 1\n")
    assert check_output(tmp_path / "old.txt", "--out", poses, files_of(data)) == tmp_path / "old.txt"
    (tmp_path / "empty.txt").write_text("")
    assert check_output(tmp_path / "empty.txt", "--out", poses) == tmp_path / "empty.txt"
    (tmp_path / "data.txt").write_text("x 1\n# name tx\n")
    with pytest.raises(TransCampError, match="is not a poses file.*--force"):
        check_output(tmp_path / "data.txt", "--out", poses)
    assert check_output(tmp_path / "data.txt", "--out", poses, force=True) == tmp_path / "data.txt"
    outputs = OutputKind("the outputs", folder=True, names=("frame.png", "metrics.json"))
    with pytest.raises(TransCampError, match="writing frame.png there would replace the input file"):
        check_output(data, "--out", outputs, [data / "frame.png"], force=True)
    assert check_output(data, "--out", outputs) == data  # it holds only what the command writes
    (data / ".frame.png.x1.tmp").write_text("")        # a temporary file that a kill left behind
    (data / "mine.txt").write_text("")
    with pytest.raises(TransCampError, match="holds 'mine.txt', not only the outputs"):
        check_output(data, "--out", outputs)
