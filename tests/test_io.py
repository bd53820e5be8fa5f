"""transcamp.io: atomic writes and the one image reader (truncated files refused with their name)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp.errors import TransCampError
from transcamp.io import check_output_dir, check_output_file, read_gray, read_rgb, write_atomic_json, write_atomic_text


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
    with pytest.raises(TransCampError, match="--out .* is a file"):
        check_output_dir(tmp_path / "f.txt", "--out")
    with pytest.raises(TransCampError, match="--out .* is a folder"):
        check_output_file(tmp_path, "--out")
    assert check_output_dir(tmp_path / "new", "--out") == tmp_path / "new"
