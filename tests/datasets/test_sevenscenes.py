"""7-Scenes reader: the real stairs sample and written fixtures for the error cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import load_dataset, sevenscenes
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError


def test_stairs_sample(shared_data):
    ds = load_dataset("7scenes", shared_data / "7scenes_sample", scene="stairs")
    assert len(ds.frames) == 12 and ds.units == "m" and ds.sequences == ["seq-01", "seq-02", "seq-03", "seq-04"]
    # TrainSplit.txt lists sequence2, sequence3; TestSplit.txt sequence1, sequence4
    assert {f.sequence for f in ds.split("train")} == {"seq-02", "seq-03"}
    assert [f.name for f in ds.split("test")][:3] == [f"seq-01/frame-00000{i}.color.jpg" for i in range(3)]
    f = ds.split("test")[0]
    M = np.loadtxt(shared_data / "7scenes_sample/stairs/seq-01/frame-000000.pose.txt")
    assert np.allclose(poses.quat_to_matrix(f.q), M[:3, :3], atol=1e-4) and np.allclose(f.t, M[:3, 3])
    assert np.allclose(f.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]]) and f.q[0] >= 0  # the colour camera's
    ds4 = load_dataset("7scenes", shared_data / "7scenes_sample/stairs", split_every=3)
    assert [f.index for f in ds4.split("test")] == [2, 2, 2, 2]


def write_scene(root, seqs=(1, 2), frames=3, train=(1,), test=(2,), size=(8, 6)):
    for s in seqs:
        for i in range(frames):
            d = root / f"seq-{s:02d}"
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"frame-{i:06d}.color.png"), np.zeros((size[1], size[0], 3), np.uint8))
            M = np.eye(4)
            M[:3, 3] = [s, i, 0]
            np.savetxt(d / f"frame-{i:06d}.pose.txt", M)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{s}\n" for s in train))
    (root / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in test))


def test_intrinsics_file_and_inf_pose(tmp_path):
    write_scene(tmp_path)
    np.savetxt(tmp_path / "intrinsics.txt", [[100, 0, 4], [0, 100, 3], [0, 0, 1]])
    M = np.eye(4)
    M[0, 0] = np.inf
    np.savetxt(tmp_path / "seq-02/frame-000001.pose.txt", M)
    with pytest.warns(UserWarning, match=r"frames dropped for non-finite poses: 1 \(seq-02/frame-000001"):
        ds = load_dataset("7scenes", tmp_path)
    assert len(ds.frames) == 5 and ds.dropped == ["seq-02/frame-000001.color.png"]
    assert np.allclose(ds.frames[0].K, [[100, 0, 4], [0, 100, 3], [0, 0, 1]])
    assert [f.index for f in ds.split("test")] == [0, 2]


def test_bad_pose_shape_names_file(tmp_path):
    write_scene(tmp_path)
    (tmp_path / "seq-01/frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(TransCampError, match=r"seq-01/frame-000002.pose.txt: expected a 4x4 matrix"):
        load_dataset("7scenes", tmp_path)
    (tmp_path / "seq-01/frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    with pytest.raises(TransCampError, match=r"frame-000002.pose.txt:3: not a number"):
        load_dataset("7scenes", tmp_path)
    (tmp_path / "seq-01/frame-000002.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(TransCampError, match=r"frame-000002.pose.txt: the 3x3 block is not a rotation"):
        load_dataset("7scenes", tmp_path)


def test_missing_sequence_missing_image_empty_split(tmp_path):
    write_scene(tmp_path, test=(2, 5))
    with pytest.raises(TransCampError, match=r"test split names sequence\(s\) seq-05 that are not on disk"):
        load_dataset("7scenes", tmp_path)
    write_scene(tmp_path)
    (tmp_path / "seq-01/frame-000001.color.png").unlink()
    with pytest.raises(TransCampError, match=r"seq-01/frame-000001.color.png is missing"):
        load_dataset("7scenes", tmp_path)
    with pytest.warns(UserWarning, match="unreadable images skipped: 1"):
        ds = load_dataset("7scenes", tmp_path, skip_unreadable=True)
    assert ds.skipped == ["seq-01/frame-000001.color.png"] and len(ds.frames) == 5
    for i in range(3):
        (tmp_path / f"seq-02/frame-{i:06d}.color.png").write_bytes(b"")
    with pytest.warns(UserWarning):
        ds = load_dataset("7scenes", tmp_path, skip_unreadable=True)
    with pytest.raises(TransCampError, match="the test split .* is empty"):
        ds.split("test")
    (tmp_path / "TestSplit.txt").write_text("seq2\n")
    with pytest.raises(TransCampError, match=r"TestSplit.txt: expected entries like 'sequence1'"):
        load_dataset("7scenes", tmp_path)


def test_colour_intrinsics_project_a_known_point(tmp_path):
    """Default K is the colour camera's (525 at 640x480), scaled to images stored at 320x240."""
    write_scene(tmp_path, size=(320, 240))
    ds = load_dataset("7scenes", tmp_path)
    f = ds.frames[4]  # seq-02/frame-000001: identity rotation, centre (2, 1, 0)
    assert np.allclose(sevenscenes.COLOR_K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    assert np.allclose(sevenscenes.DEPTH_K[0, 0], 585)
    X = np.array([2.3, 0.8, 1.5])  # world point, 0.3 m right, 0.2 m up, 1.5 m ahead of that camera
    x_cam = poses.quat_to_matrix(f.q).T @ (X - f.t)
    uv = (f.K @ x_cam)[:2] / x_cam[2]
    expected = 0.5 * np.array([320 + 525 * 0.3 / 1.5, 240 - 525 * 0.2 / 1.5])  # in the 640x480 image, halved
    assert np.allclose(uv, expected) and f.distortion is None
    (tmp_path / "seq-01/frame-000000.color.png").write_bytes(cv2.imencode(".png", np.zeros((240, 300, 3)))[1])
    with pytest.raises(TransCampError, match=r"7scenes colour intrinsics \(640x480\).*frame-000000.color.png is 300"):
        load_dataset("7scenes", tmp_path)


def test_sequence_in_both_splits(tmp_path):
    write_scene(tmp_path, seqs=(1, 2, 3), train=(1, 2), test=(3, 2))
    with pytest.raises(TransCampError, match=r"TestSplit.txt:2: seq-02 is in the test split but also in the train "
                                             r"split \(.*TrainSplit.txt:2\)"):
        load_dataset("7scenes", tmp_path)


def test_transposed_pose_and_bad_bottom_row(tmp_path):
    write_scene(tmp_path)
    pose = tmp_path / "seq-02/frame-000001.pose.txt"
    M = np.loadtxt(pose)
    np.savetxt(pose, M.T)  # translation (2, 1, 0) in the bottom row
    with pytest.raises(TransCampError, match=r"frame-000001.pose.txt: the bottom row of a 4x4 pose must be 0 0 0 1, "
                                             r"found 2 1 0 1 \(transposed"):
        load_dataset("7scenes", tmp_path)
    M[3] = 9
    np.savetxt(pose, M)
    with pytest.raises(TransCampError, match=r"frame-000001.pose.txt: the bottom row .* found 9 9 9 9"):
        load_dataset("7scenes", tmp_path)


def test_truncated_image_is_unreadable(tmp_path):
    write_scene(tmp_path)
    image = tmp_path / "seq-01/frame-000002.color.png"
    image.write_bytes(image.read_bytes()[:-20])
    with pytest.raises(TransCampError, match=r"frame-000002.color.png is unreadable: the PNG data has no IEND"):
        load_dataset("7scenes", tmp_path)
    with pytest.warns(DatasetWarning, match="unreadable images skipped: 1"):
        ds = load_dataset("7scenes", tmp_path, skip_unreadable=True)
    assert ds.skipped == ["seq-01/frame-000002.color.png"] and len(ds.frames) == 5


def test_empty_sequence_and_missing_pose_file_are_named(tmp_path):
    """A listed sequence folder without frames, or a colour image without its pose.txt, is an error
    naming the folder or file, not frames left out without a word."""
    write_scene(tmp_path, seqs=(1, 2, 3), train=(1, 3))
    for f in (tmp_path / "seq-03").iterdir():
        f.unlink()
    with pytest.raises(TransCampError, match=r"^7scenes: .*seq-03 holds no frame-XXXXXX.pose.txt files"):
        load_dataset("7scenes", tmp_path)
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")
    (tmp_path / "seq-03").rmdir()
    assert len(load_dataset("7scenes", tmp_path).frames) == 6
    (tmp_path / "seq-02/frame-000001.pose.txt").unlink()
    with pytest.raises(TransCampError, match=r"^7scenes: .*seq-02/frame-000001.pose.txt is missing \(its image "
                                             r"frame-000001.color.png is there\)"):
        load_dataset("7scenes", tmp_path)
    with pytest.raises(TransCampError, match=r"seq-02/frame-000001.pose.txt is missing"):
        load_dataset("7scenes", tmp_path, split_every=2)
