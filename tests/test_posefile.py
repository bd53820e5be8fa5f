"""Poses files and pose-only CSV tables: round trip, validation messages, real data conventions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from transcamp.errors import TransCampError
from transcamp.posefile import (
    CENTRE_AND_WORLD_TO_CAMERA,
    WORLD_TO_CAMERA,
    TableBuilder,
    cambridge_to_camera_to_world,
    read_columns,
    read_pose_csv,
    read_poses,
    write_poses,
)
from transcamp.poses import quat_angle, quat_inverse, quat_to_matrix, random_rotation_quat

GOOD = "a.png 1 2 3 1 0 0 0\n"


def test_round_trip(tmp_path):
    gen = torch.Generator().manual_seed(0)
    q = random_rotation_quat(50, gen).numpy()
    t = torch.randn((50, 3), generator=gen, dtype=torch.float64).numpy() * 100
    names = [f"seq-01/frame-{i:06d}.png" for i in range(50)]
    path = write_poses(tmp_path / "sub" / "p.txt", names, q, t, comment="two\nlines")
    text = path.read_text()
    assert text.startswith("# two\n# lines\n# name tx ty tz qw qx qy qz")
    table = read_poses(path)
    assert table.names == names
    assert np.array_equal(table.t, t)
    assert np.allclose(table.q, q, rtol=0, atol=1e-15)  # renormalised: last bit may move
    assert table.lines[0] == 4 and table.warnings == [] and table.num_normalized == 0


def test_write_canonicalises_and_normalises(tmp_path):
    write_poses(tmp_path / "p.txt", ["x"], [[-2.0, 0, 0, 0]], [[0, 0, 0]])
    assert np.array_equal(read_poses(tmp_path / "p.txt").q, [[1.0, 0, 0, 0]])
    with pytest.raises(TransCampError, match="frame name"):
        write_poses(tmp_path / "p.txt", ["a b"], [[1.0, 0, 0, 0]], [[0, 0, 0]])
    with pytest.raises(TransCampError, match="non-finite"):
        write_poses(tmp_path / "p.txt", ["a"], [[1.0, 0, 0, 0]], [[np.nan, 0, 0]])


def test_comments_blank_lines_and_negative_w(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("# header\n\n  a.png 1 2 3 -1 0 0 0   # trailing comment\r\nb.png 0 0 0 0 0 0 2\n")
    table = read_poses(p)
    assert table.names == ["a.png", "b.png"]
    assert np.array_equal(table.q, [[1.0, 0, 0, 0], [0, 0, 0, 1.0]])
    assert table.lines == [3, 4]
    assert table.normalized_lines == [4]
    assert "normalised 1 non-unit" in table.warnings[0] and "4 (|q|=2)" in table.warnings[0]


def test_small_rounding_is_not_reported(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("a 0 0 0 0.7071 0.7071 0 0\n")
    table = read_poses(p)
    assert table.num_normalized == 0
    assert np.linalg.norm(table.q[0]) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("content,message", [
    ("a.png 1 2 3 1 0 0\n", r"p\.txt:1: expected 8 fields"),
    (GOOD + "b.png 1 2 3 1 0 0 0 9\n", r"p\.txt:2: expected 8 fields .* got 9"),
    (GOOD + "# c\nb.png 1 x 3 1 0 0 0\n", r"p\.txt:3: ty is not a number: 'x'"),
    (GOOD + "b.png 1 2 nan 1 0 0 0\n", r"p\.txt:2: tz is not finite"),
    (GOOD + "b.png 1 2 3 inf 0 0 0\n", r"p\.txt:2: qw is not finite"),
    (GOOD + "b.png 1 2 3 0 0 0 0\n", r"p\.txt:2: quaternion has zero norm"),
    ("\n" + GOOD + GOOD, r"p\.txt:3: duplicate name 'a.png' \(first on line 2\)"),
    ("# only a comment\n\n", r"p\.txt: no poses"),
    ("", r"p\.txt: no poses"),
])
def test_malformed_files(tmp_path, content, message):
    p = tmp_path / "p.txt"
    p.write_text(content)
    with pytest.raises(TransCampError, match=message):
        read_poses(p)


def test_missing_directory_and_binary(tmp_path):
    with pytest.raises(TransCampError, match=r"nope\.txt: no such file"):
        read_poses(tmp_path / "nope.txt")
    with pytest.raises(TransCampError, match="not a file"):
        read_poses(tmp_path)
    (tmp_path / "b.txt").write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(TransCampError, match=r"b\.txt: not a UTF-8"):
        read_poses(tmp_path / "b.txt")


def test_byte_order_mark_is_not_part_of_the_first_name(tmp_path):
    p = tmp_path / "p.txt"
    p.write_bytes(b"\xef\xbb\xbf" + b"a.png 1 2 3 1 0 0 0\r\nb.png 0 0 0 1 0 0 0\r\n")
    assert read_poses(p).names == ["a.png", "b.png"]
    c = tmp_path / "c.csv"
    c.write_bytes(b"\xef\xbb\xbfscene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4\ns,test,seq-01,a.png,0,0,0,1,0,0,0\n")
    assert read_pose_csv(c).names == ["a.png"]


def test_read_columns_any_order_and_extra_columns(tmp_path):
    p = tmp_path / "tum.txt"
    p.write_text("# timestamp tx ty tz qx qy qz qw\n12.5 1 2 3 0 0 0.6 0.8\n")
    table = read_columns(p, "timestamp tx ty tz qx qy qz qw")
    assert table.names == ["12.5"] and np.allclose(table.q, [[0.8, 0, 0, 0.6]]) and np.array_equal(table.t, [[1, 2, 3]])
    p.write_text("a 1 0 0 0 4 5 6 0.5 0.1 77\n")
    table = read_columns(p, "name qw qx qy qz tx ty tz r t n")
    assert np.array_equal(table.t, [[4, 5, 6]])
    p.write_text("a 1 0 0 0 4 5 6\n")
    with pytest.raises(TransCampError, match=r"tum\.txt:1: expected 11 fields `name qw qx qy qz tx ty tz r t n`, got"):
        read_columns(p, "name qw qx qy qz tx ty tz r t n")


def test_builder_conventions(tmp_path):
    gen = torch.Generator().manual_seed(1)
    q = random_rotation_quat(5, gen).numpy()
    t = torch.randn((5, 3), generator=gen, dtype=torch.float64).numpy()
    R = quat_to_matrix(q)
    q_w2c, t_w2c = quat_inverse(q), -np.einsum("nji,nj->ni", R, t)
    for convention, (qq, tt) in ((WORLD_TO_CAMERA, (q_w2c, t_w2c)), (CENTRE_AND_WORLD_TO_CAMERA, (q_w2c, t))):
        builder = TableBuilder(tmp_path / "x", convention)
        for i in range(5):
            builder.add_values(i + 1, f"f{i}", tt[i], -2.0 * qq[i])  # any sign and scale: same rotation
        table = builder.build()
        assert np.allclose(quat_angle(table.q, q), 0, atol=1e-6) and np.allclose(table.t, t, atol=1e-12)
        assert (table.q[:, 0] >= 0).all() and table.num_normalized == 5
    builder = TableBuilder(tmp_path / "x")
    with pytest.raises(TransCampError, match=r"x:3: pose is not finite"):
        builder.add_values(3, "a", [0, 0, np.inf], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="unknown pose convention"):
        TableBuilder(tmp_path / "x", "c2w")


def test_select_and_index(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("a 0 0 0 1 0 0 0\nb 1 0 0 1 0 0 0\nc 2 0 0 1 0 0 0\n")
    table = read_poses(p)
    assert table.index() == {"a": 0, "b": 1, "c": 2}
    sub = table.select([2, 0])
    assert sub.names == ["c", "a"] and sub.lines == [3, 1] and np.array_equal(sub.t[:, 0], [2, 0])
    assert table.select(np.array([False, True, False])).names == ["b"]


def test_csv_errors(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("scene,split,img_path\n")
    with pytest.raises(TransCampError, match=r"c\.csv:1: expected header"):
        read_pose_csv(p)
    header = "scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4\n"
    p.write_text(header + "s,test,seq-01,a.png,0,0,0,1,0,0,0\ns,test,seq-01,b.png,0,0,0,1,0,0\n")
    with pytest.raises(TransCampError, match=r"c\.csv:3: expected 11"):
        read_pose_csv(p)
    p.write_text(header + "s,test,seq-01,a.png,0,0,0,0,0,0,0\n")
    with pytest.raises(TransCampError, match=r"c\.csv:2: quaternion has zero norm"):
        read_pose_csv(p)
    p.write_text(header + "s,test,seq-01,a.png,0,0,abc,1,0,0,0\n")
    with pytest.raises(TransCampError, match=r"c\.csv:2: t3 is not a number"):
        read_pose_csv(p)
    p.write_text("")
    with pytest.raises(TransCampError, match="empty file"):
        read_pose_csv(p)


def test_7scenes_csv_matches_pose_txt(shared_data):
    """The 7Scenes CSV holds camera-to-world poses: the same as the official pose.txt matrices."""
    table = read_pose_csv(shared_data / "poses_only/7scenes/stairs_train.csv")
    test = read_pose_csv(shared_data / "poses_only/7scenes/stairs_test.csv")
    assert len(table) == 2000 and len(test) == 1000
    assert set(table.extra["split"]) == {"train"} and table.extra["scene"][0] == "stairs"
    index = {n: (tab, i) for tab in (table, test) for n, i in tab.index().items()}
    files = sorted((shared_data / "7scenes_sample/stairs").glob("seq-*/*.pose.txt"))
    assert files
    for f in files:
        T = np.loadtxt(f)
        name = f"stairs/{f.parent.name}/{f.name.replace('.pose.txt', '.color.png')}"
        tab, i = index[name]
        assert np.allclose(quat_to_matrix(tab.q[i]), T[:3, :3], atol=1e-4)
        assert np.allclose(tab.t[i], T[:3, 3], atol=1e-6)


def test_cambridge_csv_convention(shared_data):
    """Cambridge values: t is the camera centre and q is world-to-camera (VisualSFM)."""
    raw = read_pose_csv(shared_data / "poses_only/cambridge/KingsCollege_test.csv")
    assert len(raw) == 343
    seq = np.array(raw.extra["seq"]) == raw.extra["seq"][0]
    steps = np.linalg.norm(np.diff(raw.t[seq], axis=0), axis=1)
    # hand-held video sampled at 2 Hz: walking steps of a metre at most
    assert 0.3 < np.median(steps) < 1.5 and steps.max() < 2.0
    # the same frames read as world-to-camera translations would jump by metres
    R = quat_to_matrix(raw.q[seq])
    alt = -np.einsum("nji,nj->ni", R, raw.t[seq])
    assert np.median(np.linalg.norm(np.diff(alt, axis=0), axis=1)) > np.median(steps)
    c2w = cambridge_to_camera_to_world(raw)
    assert np.array_equal(c2w.t, raw.t) and (c2w.q[:, 0] >= 0).all()
    assert np.allclose(quat_angle(c2w.q, raw.q * [1, -1, -1, -1]), 0, atol=1e-12)
    # camera-to-world: every camera's image "down" axis (+y) points along the same world axis
    down = quat_to_matrix(c2w.q)[:, :, 1]
    assert np.linalg.norm(down.mean(0)) > 0.95
    assert np.linalg.norm(quat_to_matrix(raw.q)[:, :, 1].mean(0)) < 0.8


def test_cambridge_nonunit_quaternions_reported(shared_data):
    table = read_pose_csv(shared_data / "poses_only/cambridge/Street_test.csv")
    assert table.num_normalized == 26
    assert "normalised 26 non-unit quaternion(s) on line(s) 57 (|q|=0.9975)" in table.warnings[0]
    assert "and 16 more" in table.warnings[0]
    assert set(table.extra) == {"scene", "split", "seq"} and len(table.extra["seq"]) == len(table)
    assert len(table.select(np.arange(3))) == 3
    assert np.allclose(np.linalg.norm(table.q, axis=1), 1.0, atol=1e-12)


def test_write_poses_refuses_a_confidence_of_another_length(tmp_path):
    from transcamp.posefile import Confidence

    conf = Confidence(np.array([1]), np.array([2]), np.array([0.5]), ["absolute"], np.array([True]))
    with pytest.raises(TransCampError, match="2 names but 1 confidences"):
        write_poses(tmp_path / "p.txt", ["a", "b"], np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((2, 3)),
                    confidence=conf)
