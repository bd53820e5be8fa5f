"""KITTI reader: the real kitti_seq1 drive and the official sequences/poses layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError


def test_kitti_seq1(shared_data):
    ds = load_dataset("kitti", shared_data / "kitti_seq1")
    assert len(ds.frames) == 51 and ds.units == "m"
    assert [f.index for f in ds.split("test")] == list(range(4, 51, 5)) and len(ds.split("train")) == 41
    assert np.allclose(ds.frames[1].t, [-1.401751e-02, -2.820321e-02, 1.198998e00])
    assert np.allclose(poses.quat_to_matrix(ds.frames[0].q), np.eye(3), atol=1e-9)
    assert np.allclose(ds.frames[0].K, [[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
    assert ds.frames[0].name == "image_l/000000.png"
    fwd = ds.frames[-1].t - ds.frames[0].t  # the car drives along the camera's z axis
    assert fwd[2] > 0.9 * np.linalg.norm(fwd)


def write_official(root, n=4):
    seq = root / "sequences" / "07"
    (seq / "image_0").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), np.zeros((4, 12), np.uint8))
    (seq / "calib.txt").write_text("P0: 500 0 6 0 0 500 2 0 0 0 1 0\nP1: 500 0 6 -200 0 500 2 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    (root / "poses").mkdir()
    lines = [f"1 0 0 0 0 1 0 0 0 0 1 {float(i)}" for i in range(n)]
    (root / "poses" / "07.txt").write_text("\n".join(lines) + "\n")
    return root / "poses" / "07.txt"


def test_official_layout_and_bad_input(tmp_path):
    pose_file = write_official(tmp_path)
    ds = load_dataset("kitti", tmp_path, scene="07", split_every=2)
    assert [f.split for f in ds.frames] == ["train", "test"] * 2 and ds.frames[3].timestamp == pytest.approx(0.3)
    assert ds.frames[0].K[0, 0] == 500 and ds.frames[2].t[2] == 2.0 and ds.sequences == ["07"]
    lines = pose_file.read_text().splitlines()
    pose_file.write_text("\n".join(lines[:2] + ["1 0 0 0 0 1 0 0 0 0 1"] + lines[3:]) + "\n")
    with pytest.raises(TransCampError, match=r"07.txt:3: expected 12 numbers, found 11"):
        load_dataset("kitti", tmp_path, scene="07")
    pose_file.write_text("\n".join(lines[:3] + ["1 0 0 0 0 1 0 0 0 0 1 nan"]) + "\n")
    with pytest.raises(TransCampError, match=r"07.txt:4: pose has non-finite values"):
        load_dataset("kitti", tmp_path, scene="07")
    pose_file.write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(TransCampError, match=r"has 3 poses but .*image_0 has 4 images"):
        load_dataset("kitti", tmp_path, scene="07")
