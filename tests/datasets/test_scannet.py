"""ScanNet export reader on a written fixture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError

K_COLOR = np.array([[1169.6, 0, 646.3], [0, 1167.1, 489.9], [0, 0, 1]])  # a ScanNet colour camera, 1296x968


def write_export(root, n=12, size=(640, 480)):
    for sub in ("color", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), np.zeros((size[1], size[0], 3), np.uint8))
        M = np.eye(4)
        M[:3, 3] = [i, 0, 0]
        np.savetxt(root / "pose" / f"{i}.txt", M)
    K4 = np.eye(4)
    K4[:3, :3] = K_COLOR
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K4)


def test_scannet_export(tmp_path):
    scene = tmp_path / "scene0000_00"
    write_export(scene)
    np.savetxt(scene / "pose" / "3.txt", np.full((4, 4), -np.inf))
    with pytest.warns(UserWarning, match="frames dropped for non-finite poses: 1"):
        ds = load_dataset("scannet", tmp_path, scene="scene0000_00")
    assert [f.index for f in ds.frames] == [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11]  # numeric order, not 0,1,10,11
    assert ds.dropped == ["color/3.jpg"] and ds.sequences == ["scene0000_00"]
    assert [f.index for f in ds.split("test")] == [5, 10]  # 5th and 10th of the 11 kept frames
    (scene / "pose" / "5.txt").write_text("1 0 0\n")
    with pytest.raises(TransCampError, match=r"pose/5.txt: expected a 4x4 matrix"):
        load_dataset("scannet", scene)
    np.savetxt(scene / "pose" / "5.txt", np.r_[np.eye(4)[:3], [[5, 0, 0, 1]]])  # transposed translation
    with pytest.raises(TransCampError, match=r"pose/5.txt: the bottom row of a 4x4 pose must be 0 0 0 1"):
        load_dataset("scannet", scene)


def test_intrinsics_scaled_to_the_exported_size(tmp_path):
    """intrinsic_color.txt is for 1296x968; exports resized to 640x480 get K scaled on both axes."""
    write_export(tmp_path / "full", n=2, size=(1296, 968))
    assert np.allclose(load_dataset("scannet", tmp_path / "full", split_every=2).frames[0].K, K_COLOR)
    write_export(tmp_path / "small", n=2)
    f = load_dataset("scannet", tmp_path / "small", split_every=2).frames[1]  # centre (1, 0, 0), no rotation
    sx, sy = 640 / 1296, 480 / 968
    assert np.allclose(f.K, np.diag([sx, sy, 1]) @ K_COLOR) and f.distortion is None
    X = np.array([1.4, -0.3, 2.0])  # 0.4 m right, 0.3 m up, 2 m ahead
    x_cam = poses.quat_to_matrix(f.q).T @ (X - f.t)
    uv = (f.K @ x_cam)[:2] / x_cam[2]
    full = [646.3 + 1169.6 * 0.2, 489.9 - 1167.1 * 0.15]  # where it is seen in the 1296x968 image
    assert np.allclose(uv, [full[0] * sx, full[1] * sy])
    (tmp_path / "small" / "_info.txt").write_text("m_versionNumber = 4\nm_colorWidth = 640\nm_colorHeight = 480\n")
    assert np.allclose(load_dataset("scannet", tmp_path / "small", split_every=2).frames[1].K, K_COLOR)
    (tmp_path / "small" / "_info.txt").write_text("m_colorWidth = 640\nm_colorHeight = 0\n")
    with pytest.raises(TransCampError, match=r"_info.txt:2: m_colorHeight must be a positive integer"):
        load_dataset("scannet", tmp_path / "small", split_every=2)
    (tmp_path / "small" / "_info.txt").unlink()
    cv2.imwrite(str(tmp_path / "small" / "color" / "1.jpg"), np.zeros((640, 480, 3), np.uint8))
    with pytest.raises(TransCampError, match=r"intrinsic_color.txt \(for 1296x968 colour images\): .*1.jpg is 480x640"):
        load_dataset("scannet", tmp_path / "small", split_every=2)
