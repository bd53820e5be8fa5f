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
    with pytest.raises(TransCampError, match=r"image_0/000003.png has no pose line: .*07.txt has 3 poses, .*image_0 "
                                             r"has 4 images"):
        load_dataset("kitti", tmp_path, scene="07")


def test_images_are_matched_to_pose_lines_by_frame_number(tmp_path):
    """Line i of the poses file is the image %06d.png of index i: a lost frame plus an extra image (same
    count) is refused naming the image, not read with every later frame shifted by one pose."""
    write_official(tmp_path, n=6)
    images = tmp_path / "sequences" / "07" / "image_0"
    (images / "000002.png").rename(images / "000006.png")
    with pytest.raises(TransCampError, match=r"^kitti: .*image_0/000006.png has no pose line: .*07.txt has 6 poses, "
                                             r".*has 6 images \(1 frame\(s\) without an image, 1 image\(s\) past"):
        load_dataset("kitti", tmp_path, scene="07")
    (images / "000006.png").unlink()
    with pytest.raises(TransCampError, match=r"^kitti: .*image_0/000002.png is missing \(pose line 3\): .*6 poses"):
        load_dataset("kitti", tmp_path, scene="07")
    cv2.imwrite(str(images / "000002.jpg"), np.zeros((4, 12), np.uint8))
    cv2.imwrite(str(images / "000003.jpg"), np.zeros((4, 12), np.uint8))
    with pytest.raises(TransCampError, match=r"000003.(png|jpg) and 000003.(png|jpg) are both frame 3"):
        load_dataset("kitti", tmp_path, scene="07")
    (images / "000003.jpg").rename(images / "left.png")
    with pytest.raises(TransCampError, match=r"image_0/left.png is not named by its frame number"):
        load_dataset("kitti", tmp_path, scene="07")
    (images / "left.png").unlink()
    for i in range(6):  # unpadded names sort as 0, 1, 10, 11, 2, ...: the number decides
        next(images.glob(f"{i:06d}.*")).unlink()
    for i in range(12):
        cv2.imwrite(str(images / f"{i}.png"), np.zeros((4, 12), np.uint8))
    (tmp_path / "poses" / "07.txt").write_text("".join(f"1 0 0 0 0 1 0 0 0 0 1 {i}\n" for i in range(12)))
    (images.parent / "times.txt").unlink()
    ds = load_dataset("kitti", tmp_path, scene="07")
    assert [(f.name, f.index, f.t[2]) for f in ds.frames][9:] == [(f"image_0/{i}.png", i, i) for i in (9, 10, 11)]


def test_times_and_calib_errors(tmp_path):
    write_official(tmp_path)
    times = tmp_path / "sequences" / "07" / "times.txt"
    times.write_text("0.0\n0.1\nnoon\n0.3\n")
    with pytest.raises(TransCampError, match=r"times.txt:3: not a number"):
        load_dataset("kitti", tmp_path, scene="07")
    times.write_text("0.0 0.1\n0.2\n0.3\n0.4\n")
    with pytest.raises(TransCampError, match=r"times.txt:1: expected 1 numbers, found 2"):
        load_dataset("kitti", tmp_path, scene="07")
    times.unlink()
    calib = tmp_path / "sequences" / "07" / "calib.txt"
    calib.write_text("P1: 500 0 6 0 0 500 2 0 0 0 1 0\n")
    with pytest.raises(TransCampError, match=r"calib.txt: no P0 projection matrix"):
        load_dataset("kitti", tmp_path, scene="07")
    calib.write_text("P0: 500 0 6 0 0 500 2 0 1 0 1 0\n")
    with pytest.raises(TransCampError, match=r"calib.txt:1: the left 3x3 block of P0 is not a camera matrix K"):
        load_dataset("kitti", tmp_path, scene="07")


def test_colour_camera_uses_P2_and_its_centre(tmp_path):
    """image_2 (left colour camera): K from P2, pose moved to camera 2's centre; P2 maps a world point
    (through camera 0's pose) to the same pixel as the frame's K and pose."""
    seq = tmp_path / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.zeros((4, 12, 3), np.uint8))
    P0 = np.array([[718.856, 0, 607.1928, 0], [0, 718.856, 185.2157, 0], [0, 0, 1, 0]])
    P2 = np.array([[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887],
                   [0, 0, 1, 0.003779761]])  # KITTI odometry sequence 00
    (seq / "calib.txt").write_text("".join(f"P{k}: {' '.join(map(repr, P.ravel().tolist()))}\n"
                                           for k, P in ((0, P0), (1, P0), (2, P2), (3, P2))))
    c2w0 = np.eye(4)
    c2w0[:3, :3] = poses.quat_to_matrix(poses.quat_normalize(np.array([0.9, 0.1, -0.3, 0.2])))
    c2w0[:3, 3] = [1.0, -0.5, 3.0]
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "00.txt").write_text(
        "\n".join(" ".join(map(repr, M[:3].ravel().tolist())) for M in (np.eye(4), c2w0)) + "\n")
    f = load_dataset("kitti", tmp_path, scene="00").frames[1]
    assert f.name == "image_2/000001.png" and np.allclose(f.K, P2[:, :3])
    X = c2w0[:3, :3] @ [2.0, -1.0, 15.0] + c2w0[:3, 3]  # a world point 15 m ahead of camera 0
    x0 = np.linalg.inv(c2w0) @ np.r_[X, 1.0]
    seen = P2 @ x0
    R = poses.quat_to_matrix(f.q)
    x2 = R.T @ (X - f.t)
    assert np.allclose((f.K @ x2)[:2] / x2[2], seen[:2] / seen[2], atol=1e-6)
    assert 0.05 < np.linalg.norm(f.t - c2w0[:3, 3]) < 0.07  # ~6 cm between the grey and colour cameras
