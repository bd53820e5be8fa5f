"""Shared reader helpers: paths kept inside the root, text encodings, strict numbers, pose checks,
image checks that see truncation, intrinsics scaled to the images on disk."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp.datasets import common
from transcamp.datasets.splits import check_disjoint
from transcamp.errors import TransCampError


def test_inside_root(tmp_path):
    root = tmp_path / "scene"
    root.mkdir()
    assert common.inside_root(root, "seq1/a.png", "f:3") == (root / "seq1" / "a.png", "seq1/a.png")
    assert common.inside_root(root, ".\\seq1\\..\\b.png", "f:3") == (root / "b.png", "b.png")
    assert common.inside_root(root, str(root / "c.png"), "f:3")[1] == "c.png"  # absolute but inside
    for bad in ("../outside/secret.jpg", "../../../../etc/passwd", "/etc/passwd", "a/../../x.png", "..", ".", ""):
        with pytest.raises(TransCampError, match=r"^f:3: "):
            common.inside_root(root, bad, "f:3")
    with pytest.raises(TransCampError, match="invalid file path"):
        common.inside_root(root, "a\0b.png", "f:3")


def test_read_text_encodings_and_strict_numbers(tmp_path):
    p = tmp_path / "list.txt"
    p.write_bytes("\ufeffa 1\n".encode())
    assert common.read_lines(p) == ["a 1"]  # a UTF-8 byte-order mark is fine
    p.write_bytes("a 1\nb 2\n".encode("utf-16"))
    with pytest.raises(TransCampError, match=r"list.txt:1: not UTF-8 text .*UTF-16"):
        common.read_lines(p)
    p.write_bytes(b"ok\nbad \xff\n")
    with pytest.raises(TransCampError, match=r"list.txt:2: not UTF-8 text"):
        common.read_lines(p)
    with pytest.raises(TransCampError, match="cannot read"):
        common.read_lines(tmp_path / "nope.txt")
    p.write_bytes(b"a 1\r\nb 2\r\n")
    assert common.read_lines(p) == ["a 1", "b 2"]  # Windows line ends are fine
    for data, match in [(b"a 1\nb\x1c2\n", r"list.txt:2: control character '\\x1c'"),
                        (b"a\x00 1\n", r"list.txt:1: control character '\\x00' in a text file \(UTF-16"),
                        (b"a 1\rb 2\n", r"list.txt:1: a carriage return inside a line")]:
        p.write_bytes(data)
        with pytest.raises(TransCampError, match=match):
            common.read_lines(p)
    assert common.parse_floats(["1", "-2.5e1", "inf"], p, 1).tolist() == [1, -25, np.inf]
    for bad in ("1_0", "\u0661", "x"):
        with pytest.raises(TransCampError, match=r"list.txt:4: not a number"):
            common.parse_floats([bad], p, 4)
    assert common.parse_int("+12", p, 1) == 12
    for bad in ("1.0", "1_0", "--1", "", "\u0661"):
        with pytest.raises(TransCampError, match=r"list.txt:2: expected an integer"):
            common.parse_int(bad, p, 2)
    with pytest.raises(TransCampError, match=r"out of range"):
        common.parse_int("5", p, 2, 0, 5)


def test_bottom_row_of_4x4_poses(tmp_path):
    M = np.eye(4)
    M[:3, 3] = [1, 2, 3]
    q, t = common.c2w_to_qt(M, tmp_path / "p.txt")
    assert np.allclose(t, [1, 2, 3])
    with pytest.raises(TransCampError, match=r"p.txt: the bottom row .* found 1 2 3 1 \(transposed"):
        common.c2w_to_qt(M.T, tmp_path / "p.txt")
    M[3] = 9
    with pytest.raises(TransCampError, match=r"bottom row of a 4x4 pose must be 0 0 0 1, found 9 9 9 9$"):
        common.c2w_to_qt(M, tmp_path / "p.txt")


def test_check_image_sees_truncation(tmp_path):
    for ext in (".jpg", ".png"):
        path = tmp_path / f"im{ext}"
        cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8))
        assert common.check_image(path, False, []) == (64, 48)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        assert common.image_size(path) == (64, 48)  # the header alone still reads
        with pytest.raises(TransCampError, match=rf"im{ext} is unreadable: the .* \(file cut short\?\)"):
            common.check_image(path, False, [])
        skipped: list[str] = []
        assert common.check_image(path, True, skipped, name=f"im{ext}") is None and skipped == [f"im{ext}"]


def test_scale_intrinsics():
    K = common.pinhole(1676.0, 1676.0, 961.4, 530.8)
    assert np.allclose(common.scale_intrinsics(K, (1920, 1080), (480, 270), "t"), np.diag([0.25, 0.25, 1]) @ K)
    assert common.scale_intrinsics(K, (1920, 1080), (1920, 1080), "t") is not K
    K2 = common.scale_intrinsics(K, (1296, 968), (640, 480), "t")  # ScanNet's exporter: both axes
    assert np.isclose(K2[0, 0], 1676 * 640 / 1296) and np.isclose(K2[1, 1], 1676 * 480 / 968)
    assert common.scale_intrinsics(K, (1920, 1080), (854, 480), "t")[0, 0] == pytest.approx(1676 * 854 / 1920)
    with pytest.raises(TransCampError, match=r"t: the intrinsics are for 1920x1080 images but a.png is 1080x1920"):
        common.scale_intrinsics(K, (1920, 1080), (1080, 1920), "t", "a.png")
    with pytest.raises(TransCampError, match="invalid image size 0x1080"):
        common.scale_intrinsics(K, (0, 1080), (10, 10), "t")
    with pytest.raises(TransCampError, match="t: invalid intrinsics"):
        common.check_intrinsics(common.pinhole(np.inf, 1, 0, 0), "t")


def test_check_disjoint():
    check_disjoint({"train": {"a": "x:1"}, "test": {"b": "y:1"}})
    with pytest.raises(TransCampError, match=r"y:2: a is in the test split but also in the train split \(x:1\)"):
        check_disjoint({"train": {"a": "x:1"}, "test": {"b": "y:1", "a": "y:2"}})
