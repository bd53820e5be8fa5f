"""ScanNet export reader on a written fixture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError


def write_export(root, n=12):
    for sub in ("color", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), np.zeros((6, 8, 3), np.uint8))
        M = np.eye(4)
        M[:3, 3] = [i, 0, 0]
        np.savetxt(root / "pose" / f"{i}.txt", M)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt",
               [[1170, 0, 647, 0], [0, 1170, 483, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def test_scannet_export(tmp_path):
    scene = tmp_path / "scene0000_00"
    write_export(scene)
    np.savetxt(scene / "pose" / "3.txt", np.full((4, 4), -np.inf))
    with pytest.warns(UserWarning, match="frames dropped for non-finite poses: 1"):
        ds = load_dataset("scannet", tmp_path, scene="scene0000_00")
    assert [f.index for f in ds.frames] == [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11]  # numeric order, not 0,1,10,11
    assert ds.dropped == ["color/3.jpg"] and ds.sequences == ["scene0000_00"]
    assert np.allclose(ds.frames[0].K, [[1170, 0, 647], [0, 1170, 483], [0, 0, 1]])
    assert [f.index for f in ds.split("test")] == [5, 10]  # 5th and 10th of the 11 kept frames
    (scene / "pose" / "5.txt").write_text("1 0 0\n")
    with pytest.raises(TransCampError, match=r"pose/5.txt: expected a 4x4 matrix"):
        load_dataset("scannet", scene)
