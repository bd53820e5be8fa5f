"""Peer pose formats: each fixture is written as its project writes it, from one known pose.

The known pose is camera-to-world: 30 degrees about an oblique axis, camera centre (1, -2, 3).
World-to-camera formats get ``R^T`` and ``-R^T c``, w-last formats ``(x, y, z, w)``; every reader
must give back the known pose (1e-9), and the centre must equal ``-R_wc^T t_wc`` computed here
with numpy alone (no transcamp geometry), so that a convention slip cannot cancel itself out.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from transcamp.datasets import kitti
from transcamp.errors import TransCampError
from transcamp.formats import FORMATS, candidates, detect, read_table
from transcamp.posefile import cambridge_to_camera_to_world, read_pose_csv, write_poses

AXIS = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
ANGLE = math.radians(30.0)
CENTRE = np.array([1.0, -2.0, 3.0])
Q_C2W = np.array([math.cos(ANGLE / 2), *(math.sin(ANGLE / 2) * AXIS)])  # w-first
NAME = "seq-01/frame-000000.color.png"


def rodrigues(axis, angle) -> np.ndarray:
    """Rotation matrix by Rodrigues' formula (independent of transcamp.poses)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def quat_matrix(q) -> np.ndarray:
    """Rotation matrix of a w-first unit quaternion (Hamilton), written out here for the checks."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


R_C2W = rodrigues(AXIS, ANGLE)
R_W2C = R_C2W.T
T_W2C = -R_W2C @ CENTRE
Q_W2C = Q_C2W * [1, -1, -1, -1]


def test_known_pose_is_consistent():
    assert np.allclose(quat_matrix(Q_C2W), R_C2W, atol=1e-15)
    assert np.allclose(-R_W2C.T @ T_W2C, CENTRE, atol=1e-15)


def assert_known_pose(table, name=NAME, atol=1e-9, centre=CENTRE, rotation=R_C2W):
    i = table.index()[name]
    assert np.allclose(quat_matrix(table.q[i]), rotation, rtol=0, atol=atol)
    assert np.allclose(table.t[i], centre, rtol=0, atol=atol)
    assert table.q[i][0] >= 0 and abs(np.linalg.norm(table.q[i]) - 1) < 1e-12


def ace_quaternion(R_w2c) -> tuple[float, float, float, float]:
    """ACE / DSAC* test scripts: the world-to-camera rotation by cv2.Rodrigues, then axis-angle -> q."""
    rot, _ = cv2.Rodrigues(R_w2c)
    angle = float(np.linalg.norm(rot))
    axis = rot / angle
    xyz = math.sin(angle * 0.5) * axis
    return math.cos(angle * 0.5), xyz[0].item(), xyz[1].item(), xyz[2].item()


# --------------------------------------------------------------------------- fixtures, as written


def write_hloc(path: Path, name=NAME) -> Path:
    """hloc localize_sfm.py: f'{name} {qvec} {tvec}' with cam_from_world quat (w first), translation."""
    qvec = " ".join(map(str, Q_W2C.tolist()))
    tvec = " ".join(map(str, T_W2C.tolist()))
    other_q = " ".join(map(str, [0.5, 0.5, -0.5, 0.5]))
    path.write_text(f"{name} {qvec} {tvec}\nseq-01/frame-000001.color.png {other_q} 0.25 0.5 4.0\n")
    return path


def write_ace(path: Path) -> Path:
    """nianticlabs/ace test_ace.py pose_log line: name q_w q_x q_y q_z t0 t1 t2 r_err t_err inliers."""
    q_w, q_x, q_y, q_z = ace_quaternion(R_W2C)
    t = T_W2C
    name = "seq-01-frame-000000.color.png"
    path.write_text(f"{name} {q_w} {q_x} {q_y} {q_z} {t[0]} {t[1]} {t[2]} {1.25} {0.031} {1874}\n")
    return path


def write_dsacstar(path: Path) -> Path:
    """vislearn/dsacstar test.py pose_log line: '%s %f %f %f %f %f %f %f %f %f'."""
    q_w, q_x, q_y, q_z = ace_quaternion(R_W2C)
    t = T_W2C
    path.write_text("%s %f %f %f %f %f %f %f %f %f\n" % (
        "seq-01-frame-000000.color.png", q_w, q_x, q_y, q_z, t[0], t[1], t[2], 1.25, 0.031))
    return path


def write_colmap_text(folder: Path) -> Path:
    """COLMAP images.txt (and cameras.txt): header, pose line, POINTS2D line."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("# Camera list with one line of data per camera:\n"
                                        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                                        "# Number of cameras: 1\n1 PINHOLE 640 480 500 500 320 240\n")
    nums = " ".join(repr(float(v)) for v in (*Q_W2C, *T_W2C))
    (folder / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        "# Number of images: 2, mean observations per image: 1\n"
        f"7 {nums} 1 {NAME}\n"
        "100.5 200.25 -1 300 40 12\n"
        f"8 1 0 0 0 0 0 0 1 seq-01/frame-000001.color.png\n"
        "\n")
    return folder / "images.txt"


def write_colmap_binary(folder: Path) -> Path:
    """COLMAP images.bin: uint64 count; per image uint32 id, 4+3 doubles, uint32 camera, name\\0,
    uint64 point count, (double x, double y, int64 id) per point."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.bin").write_bytes(struct.pack("<QiiQQ4d", 1, 1, 1, 640, 480, 500, 500, 320, 240))
    data = struct.pack("<Q", 1) + struct.pack("<I7dI", 3, *Q_W2C, *T_W2C, 1) + NAME.encode() + b"\0"
    data += struct.pack("<Q", 2) + struct.pack("<ddq", 1.5, 2.5, -1) + struct.pack("<ddq", 3.5, 4.5, 17)
    (folder / "images.bin").write_bytes(data)
    return folder / "images.bin"


def kapture_table(path: Path, header: str, rows, padding) -> None:
    """kapture/io/csv.py table_to_file: version line, header, values right-justified, ', '-joined."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# kapture format: 1.1", header]
    for row in rows:
        lines.append(", ".join(str(v).rjust(padding[i]) for i, v in enumerate(row)))
    path.write_text("\n".join(lines) + "\n")


POSE_PAD = [4] * 7


def write_kapture(root: Path) -> Path:
    """A kapture with a camera posed directly (ts 0), one through a rig (ts 1), one unposed (ts 2)."""
    sensors = root / "sensors"
    kapture_table(sensors / "sensors.txt", "# sensor_id, name, sensor_type, [sensor_params]+",
                  [["cam0", "", "camera", "PINHOLE", 640, 480, 500, 500, 320, 240]], [3] * 10)
    # rig -> camera: 90 degrees about z and an offset; world -> rig chosen so that world -> camera is the known pose
    R_rc = rodrigues(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    t_rc = np.array([0.1, 0.0, -0.2])
    q_rc = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    R_wr = R_rc.T @ R_W2C
    t_wr = R_rc.T @ (T_W2C - t_rc)
    q_wr = cv2.Rodrigues(R_wr)[0].ravel()
    angle = float(np.linalg.norm(q_wr))
    q_wr = [math.cos(angle / 2), *(math.sin(angle / 2) * q_wr / angle)]
    kapture_table(sensors / "rigs.txt", "# rig_id, sensor_id, qw, qx, qy, qz, tx, ty, tz",
                  [["rig", "cam0", *q_rc, *t_rc]], [3, 3] + POSE_PAD)
    kapture_table(sensors / "trajectories.txt", "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz",
                  [[0, "cam0", *Q_W2C, *T_W2C], [1, "rig", *q_wr, *t_wr]], [8, 3] + POSE_PAD)
    kapture_table(sensors / "records_camera.txt", "# timestamp, device_id, image_path",
                  [[0, "cam0", "query/q0.jpg"], [1, "cam0", "query/q1.jpg"], [2, "cam0", "query/q2.jpg"]],
                  [8, 3, 3])
    return root


def matrix_text(M: np.ndarray) -> str:
    """7-Scenes pose.txt: four tab-separated rows, each with a trailing tab."""
    return "".join("\t".join(repr(float(v)) for v in row) + "\t\n" for row in M)


C2W = np.vstack([np.hstack([R_C2W, CENTRE[:, None]]), [0, 0, 0, 1]])


def write_7scenes(scene: Path) -> Path:
    seq = scene / "seq-01"
    seq.mkdir(parents=True)
    (seq / "frame-000000.pose.txt").write_text(matrix_text(C2W))
    (seq / "frame-000001.pose.txt").write_text(matrix_text(np.eye(4)))
    bad = np.full((4, 4), np.inf)  # a few official frames hold inf
    (seq / "frame-000002.pose.txt").write_text(matrix_text(bad))
    return scene


def write_cambridge(path: Path) -> Path:
    """dataset_test.txt: 3 header lines, then 'ImageFile X Y Z W P Q R' (centre, world-to-camera q)."""
    vals = " ".join(repr(float(v)) for v in (*CENTRE, *Q_W2C))
    path.write_text(f"Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
                    f"seq1/frame00001.png {vals}\nseq1/frame00002.png 0 0 0 1 0 0 0\n")
    return path


def write_kitti(path: Path) -> Path:
    rows = [np.eye(4)[:3].ravel(), C2W[:3].ravel()]
    path.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows))
    return path


def write_tum(path: Path) -> Path:
    """TUM RGB-D: '# timestamp tx ty tz qx qy qz qw', camera-to-world, quaternion w last."""
    w, x, y, z = Q_C2W.tolist()
    tx, ty, tz = CENTRE.tolist()
    path.write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
                    f"1305031102.175304 {tx!r} {ty!r} {tz!r} {x!r} {y!r} {z!r} {w!r}\n"
                    "1305031102.211214 0 0 0 0 0 0 1\n")
    return path


# --------------------------------------------------------------------------- each format


def test_hloc(tmp_path):
    path = write_hloc(tmp_path / "results.txt")
    table, fmt = read_table(path)
    assert fmt == "hloc" and len(table) == 2
    assert_known_pose(table)
    second = table.index()["seq-01/frame-000001.color.png"]
    R = quat_matrix([0.5, 0.5, -0.5, 0.5])
    assert np.allclose(table.t[second], -R.T @ [0.25, 0.5, 4.0], atol=1e-12)


def test_ace(tmp_path):
    table, fmt = read_table(write_ace(tmp_path / "poses_7scenes_chess_.txt"))
    assert fmt == "ace"
    assert_known_pose(table, "seq-01-frame-000000.color.png")


def test_dsacstar_six_decimals(tmp_path):
    path = write_dsacstar(tmp_path / "poses_chess_.txt")
    table, fmt = read_table(path)
    assert fmt == "dsacstar"
    # '%f' keeps 6 decimals: the pose is known to that precision ...
    assert_known_pose(table, "seq-01-frame-000000.color.png", atol=1e-5)
    # ... and is the exact conversion of the numbers written
    tokens = path.read_text().split()
    q, t = np.array(tokens[1:5], float), np.array(tokens[5:8], float)
    R_wc = quat_matrix(q)
    assert_known_pose(table, "seq-01-frame-000000.color.png", centre=-R_wc.T @ t, rotation=R_wc.T)


def test_colmap_text_file_and_folder(tmp_path):
    images = write_colmap_text(tmp_path / "sparse" / "0")
    for path in (images, tmp_path, tmp_path / "sparse" / "0"):
        table, fmt = read_table(path)
        assert fmt == "colmap" and table.names == [NAME, "seq-01/frame-000001.color.png"]
        assert_known_pose(table)
    assert table.lines == [5, 7]


def test_colmap_binary(tmp_path):
    images = write_colmap_binary(tmp_path / "model")
    for path in (images, tmp_path / "model"):
        table, fmt = read_table(path)
        assert fmt == "colmap" and table.names == [NAME]
        assert_known_pose(table)


def test_kapture_direct_rig_and_unposed(tmp_path):
    root = write_kapture(tmp_path / "kapture")
    for path in (root, root / "sensors", root / "sensors" / "trajectories.txt"):
        table, fmt = read_table(path)
        assert fmt == "kapture" and table.names == ["query/q0.jpg", "query/q1.jpg"]
        assert_known_pose(table, "query/q0.jpg")
        assert_known_pose(table, "query/q1.jpg")  # world -> rig -> camera composed
        assert "1 image(s) have no pose in trajectories.txt (query/q2.jpg)" in table.warnings[0]


def test_7scenes_folder(tmp_path):
    scene = write_7scenes(tmp_path / "chess")
    table, fmt = read_table(scene)
    assert fmt == "7scenes"
    assert table.names == [NAME, "seq-01/frame-000001.color.png"]
    assert_known_pose(table)
    assert "dropped 1 frame(s) with non-finite poses (seq-01/frame-000002.color.png)" in table.warnings[0]


def test_dsacstar_ace_poses_folders(tmp_path):
    """DSAC*/ACE split folders: test/poses/<name>.pose.txt (7-Scenes) or <name>.txt (Cambridge) + test/rgb/."""
    test = tmp_path / "7scenes_chess" / "test"
    (test / "poses").mkdir(parents=True)
    (test / "poses" / "seq-01-frame-000000.pose.txt").write_text(matrix_text(C2W))
    table, _ = read_table(test, "7scenes")
    assert_known_pose(table, "seq-01-frame-000000.color.png")
    camb = tmp_path / "Cambridge_KingsCollege" / "test"
    (camb / "poses").mkdir(parents=True)
    (camb / "rgb").mkdir()
    (camb / "poses" / "seq1_frame00001.txt").write_text(" ".join(map(str, C2W[0])) + "\n" + matrix_text(C2W[1:]))
    (camb / "rgb" / "seq1_frame00001.png").write_bytes(b"")
    table, fmt = read_table(camb)
    assert fmt == "7scenes"
    assert_known_pose(table, "seq1_frame00001.png")


def test_cambridge(tmp_path):
    table, fmt = read_table(write_cambridge(tmp_path / "dataset_test.txt"))
    assert fmt == "cambridge" and table.names == ["seq1/frame00001.png", "seq1/frame00002.png"]
    assert_known_pose(table, "seq1/frame00001.png")


def test_kitti(tmp_path):
    table, fmt = read_table(write_kitti(tmp_path / "06.txt"))
    assert fmt == "kitti" and table.names == ["000000", "000001"]
    assert_known_pose(table, "000001")


def test_tum(tmp_path):
    table, fmt = read_table(write_tum(tmp_path / "groundtruth.txt"))
    assert fmt == "tum" and table.names == ["1305031102.175304", "1305031102.211214"]
    assert_known_pose(table, "1305031102.175304")
    assert np.array_equal(table.q[1], [1, 0, 0, 0])  # (x, y, z, w) = (0, 0, 0, 1) is the identity


def test_poses(tmp_path):
    path = write_poses(tmp_path / "pred.txt", [NAME, "000001"], [Q_C2W, [1, 0, 0, 0]], [CENTRE, [0, 0, 0]])
    table, fmt = read_table(path)
    assert fmt == "poses"
    assert_known_pose(table)


# --------------------------------------------------------------------------- detection and errors


def test_every_fixture_detected_as_its_own_format_only(tmp_path):
    fixtures = {
        "hloc": write_hloc(tmp_path / "hloc.txt"),
        "ace": write_ace(tmp_path / "ace.txt"),
        "dsacstar": write_dsacstar(tmp_path / "dsac.txt"),
        "colmap": write_colmap_text(tmp_path / "colmap"),
        "kapture": write_kapture(tmp_path / "kapture"),
        "7scenes": write_7scenes(tmp_path / "scene"),
        "cambridge": write_cambridge(tmp_path / "dataset_test.txt"),
        "kitti": write_kitti(tmp_path / "kitti.txt"),
        "tum": write_tum(tmp_path / "tum.txt"),
        "poses": write_poses(tmp_path / "poses.txt", [NAME], [Q_C2W], [CENTRE]),
    }
    fixtures["colmap-bin"] = write_colmap_binary(tmp_path / "bin")
    assert set(FORMATS) == {k for k in fixtures if k != "colmap-bin"}
    for fmt, path in fixtures.items():
        assert candidates(path) == [fmt.removesuffix("-bin")], fmt


def test_ambiguous_and_unknown(tmp_path):
    same = tmp_path / "identity.txt"
    same.write_text("a.png 0 0 0 1 0 0 0\n")  # identity in poses order, 180 deg about z in hloc order
    with pytest.raises(TransCampError, match=r"ambiguous, it could be poses or hloc .* pass --pred-format poses"):
        detect(same, "--pred-format")
    assert read_table(same, "poses")[1] == "poses"
    junk = tmp_path / "junk.txt"
    junk.write_text("hello world\n")
    with pytest.raises(TransCampError, match=r"junk\.txt: cannot tell the pose format \(its first data line has 2 f"):
        read_table(junk)
    with pytest.raises(TransCampError, match=r"nope\.txt: no such file"):
        read_table(tmp_path / "nope.txt")


def test_errors_name_format_file_and_line(tmp_path):
    path = write_hloc(tmp_path / "results.txt")
    path.write_text(path.read_text() + "seq-01/frame-000002.color.png 1 0 0 0 1 2\n")
    with pytest.raises(TransCampError, match=r"^hloc: .*results\.txt:3: expected 8 fields `name qw qx qy qz tx ty tz`, "
                                             r"got 7$"):
        read_table(path, "hloc")
    (tmp_path / "r3.txt").write_text("a.png 0.5 0.5 -0.5 0.5 1 2 3\nb.png 0.5 0.5 -0.5 0.5 1 2 3 4\n")
    with pytest.raises(TransCampError, match=r"cannot tell the pose format"):
        read_table(tmp_path / "r3.txt")  # no format fits every line
    bad = tmp_path / "bad.txt"
    bad.write_text("a.png 0.5 0.5 -0.5 0.5 1 2 nan\n")
    with pytest.raises(TransCampError, match=r"^hloc: .*bad\.txt:1: tz is not finite"):
        read_table(bad, "hloc")


def test_wrong_format_says_what_the_file_looks_like(tmp_path):
    path = write_hloc(tmp_path / "results.txt")
    looks = r"; it looks like hloc \(hloc: `name qw qx qy qz tx ty tz` per line\): pass --pred-format hloc"
    with pytest.raises(TransCampError, match=r"^ace: .*results\.txt:1: expected 11 fields .*" + looks):
        read_table(path, "ace", option="--pred-format")
    with pytest.raises(TransCampError, match=r"^kitti: .*it looks like hloc"):
        read_table(path, "kitti")
    # a read that succeeds in the wrong column order still warns
    table, _ = read_table(path, "poses", option="--pred-format")
    assert any("read as poses; it looks like hloc" in w and "--pred-format hloc" in w for w in table.warnings)
    with pytest.raises(TransCampError, match=r"^7scenes: .*not a folder"):
        read_table(path, "7scenes")


def test_kapture_errors(tmp_path):
    root = write_kapture(tmp_path / "k")
    (root / "sensors" / "records_camera.txt").unlink()
    with pytest.raises(TransCampError, match=r"^kapture: .*records_camera\.txt: missing"):
        read_table(root, "kapture")
    root = write_kapture(tmp_path / "k2")
    traj = root / "sensors" / "trajectories.txt"
    traj.write_text(traj.read_text() + "2, cam0, 1, 0, 0\n")
    with pytest.raises(TransCampError, match=r"^kapture \(detected\): .*trajectories\.txt:5: expected 9 comma-sep"):
        read_table(root)


def test_bom_and_crlf_tolerated(tmp_path):
    path = write_hloc(tmp_path / "results.txt")
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes().replace(b"\n", b"\r\n"))
    table, fmt = read_table(path)
    assert fmt == "hloc" and table.names[0] == NAME
    assert_known_pose(table)


# --------------------------------------------------------------------------- real data


def test_tum_real_groundtruth(shared_data):
    path = shared_data / "poses_only/tum/freiburg1_xyz-groundtruth.txt"
    table, fmt = read_table(path)
    assert fmt == "tum"
    raw = np.loadtxt(path)
    assert len(table) == len(raw) and table.names[0] == path.read_text().splitlines()[3].split()[0]
    assert np.allclose(table.t, raw[:, 1:4], atol=0)
    R = np.stack([quat_matrix(np.roll(r, 1)) for r in raw[:, 4:8]])
    assert np.allclose(np.stack([quat_matrix(q) for q in table.q]), R, atol=1e-12)
    # hand-held camera, camera-to-world: the image "down" axis (+y) stays roughly along one world axis
    assert np.linalg.norm(R[:, :, 1].mean(0)) > 0.9


def test_kitti_real_through_world_to_camera_formats(shared_data, tmp_path):
    """KITTI ground truth written as hloc and as COLMAP (world-to-camera) reads back to itself."""
    table, fmt = read_table(shared_data / "poses_only/kitti/06.txt")
    assert fmt == "kitti" and len(table) == 1101
    ref = kitti.read_poses(shared_data / "poses_only/kitti/06.txt")
    assert np.allclose(table.t, [t for _, t in ref], atol=0) and np.allclose(table.q, [q for q, _ in ref], atol=1e-15)
    R = np.stack([quat_matrix(q) for q in table.q])
    t_w2c = -np.einsum("nji,nj->ni", R, table.t)
    q_w2c = table.q * [1, -1, -1, -1]
    lines = [f"{n} {' '.join(map(str, q.tolist()))} {' '.join(map(str, t.tolist()))}"
             for n, q, t in zip(table.names, q_w2c, t_w2c)]
    (tmp_path / "hloc.txt").write_text("\n".join(lines) + "\n")
    back, fmt = read_table(tmp_path / "hloc.txt")
    assert fmt == "hloc"
    assert np.allclose(back.t, table.t, atol=1e-9) and np.allclose(back.q, table.q, atol=1e-12)


def test_7scenes_sample_matches_csv(shared_data):
    table, fmt = read_table(shared_data / "7scenes_sample/stairs")
    assert fmt == "7scenes" and len(table) == 12
    csv = {}
    for split in ("train", "test"):
        t = read_pose_csv(shared_data / f"poses_only/7scenes/stairs_{split}.csv")
        csv.update({n.removeprefix("stairs/"): (q, c) for n, q, c in zip(t.names, t.q, t.t)})
    for name, q, t in zip(table.names, table.q, table.t):
        assert name.endswith(".color.jpg")  # the sample's images, as the dataset reader names them
        q_csv, t_csv = csv[name.replace(".color.jpg", ".color.png")]
        assert np.allclose(quat_matrix(q), quat_matrix(q_csv), atol=1e-4) and np.allclose(t, t_csv, atol=1e-6)


def test_cambridge_dataset_txt_from_real_values(shared_data, tmp_path):
    """The Cambridge CSV keeps dataset_*.txt's values: written back in that layout, the cambridge
    format gives the same camera-to-world poses as cambridge_to_camera_to_world."""
    raw = read_pose_csv(shared_data / "poses_only/cambridge/ShopFacade_test.csv")
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    lines += [f"{n.split('/', 1)[1]} {' '.join(map(repr, [*t.tolist(), *q.tolist()]))}"
              for n, q, t in zip(raw.names, raw.q, raw.t)]
    (tmp_path / "dataset_test.txt").write_text("\n".join(lines) + "\n")
    table, fmt = read_table(tmp_path / "dataset_test.txt")
    expected = cambridge_to_camera_to_world(raw)
    assert fmt == "cambridge" and len(table) == len(raw)
    assert np.allclose(table.t, expected.t, atol=0) and np.allclose(table.q, expected.q, atol=1e-12)


# --------------------------------------------------------------------------- peers' rules


def test_kapture_pose_given_twice_is_an_error(tmp_path):
    """Two trajectories.txt rows for one (timestamp, device) are refused naming both lines, not the later kept."""
    root = write_kapture(tmp_path / "k")
    traj = root / "sensors" / "trajectories.txt"
    traj.write_text(traj.read_text() + "0, cam0, 1, 0, 0, 0, 0, 0, 0\n")
    with pytest.raises(TransCampError, match=r"^kapture \(detected\): .*trajectories\.txt:5: a second pose for "
                                             r"\(timestamp, device\) = \(0, cam0\), first on line 3"):
        read_table(root)
    root = write_kapture(tmp_path / "k2")
    rigs = root / "sensors" / "rigs.txt"
    rigs.write_text(rigs.read_text() + "rig, cam0, 1, 0, 0, 0, 0, 0, 0\n")
    with pytest.raises(TransCampError, match=r"rigs\.txt:4: a second pose for \(rig, sensor\) = \(rig, cam0\), first "
                                             r"on line 3"):
        read_table(root, "kapture")


def test_tum_repeated_timestamp_keeps_the_first_row(tmp_path):
    """The official fr2/desk ground truth repeats a timestamp: the file reads (as evo reads it), the
    first row kept and both lines named; a timestamp that is not a number is a line error."""
    path = write_tum(tmp_path / "groundtruth.txt")
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[2], lines[3].replace(" 0 0 0 0 0 0 1", " 5 0 0 0 0 0 1")]) + "\n")
    table, fmt = read_table(path)
    assert fmt == "tum" and table.names == ["1305031102.175304", "1305031102.211214"] and table.lines == [3, 4]
    assert_known_pose(table, "1305031102.175304")
    assert np.array_equal(table.t[1], [0, 0, 0])
    assert any("kept the first row of 2 repeated frame(s), line 5 repeats 3 (the same pose), 6 repeats 4 "
               "(another pose)" in w for w in table.warnings)
    path.write_text("\n".join(lines[:2] + ["1305031102.17530x 0 0 0 0 0 0 1"]) + "\n")
    with pytest.raises(TransCampError, match=r"^tum \(detected\): .*groundtruth\.txt:3: timestamp is not a finite "
                                             r"number: '1305031102.17530x'"):
        read_table(path)


def test_tum_extension_decides_a_headerless_file(tmp_path):
    text = "".join(ln + "\n" for ln in write_tum(tmp_path / "with_header.txt").read_text().splitlines()[2:])
    (tmp_path / "traj.txt").write_text(text)
    with pytest.raises(TransCampError, match=r"ambiguous, it could be poses or tum"):
        read_table(tmp_path / "traj.txt")
    (tmp_path / "traj.tum").write_text(text)
    table, fmt = read_table(tmp_path / "traj.tum")
    assert fmt == "tum" and candidates(tmp_path / "traj.tum") == ["tum"]
    assert_known_pose(table, "1305031102.175304")
    assert read_table(tmp_path / "traj.txt", "tum")[1] == "tum"


@pytest.mark.parametrize("name,text,message", [
    ("poses_chess.txt", "a.png 1 0 0 0 1 2 3 0.5 0.1 100\nb.png 1 0 0 0 1 2 nan 0.5 0.1 100\n",
     r"^ace \(detected by its 11 fields per line\): .*poses_chess\.txt:2: tz is not finite"),
    ("06.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1 2\n",
     r"^kitti \(detected by its 12 fields per line\): .*06\.txt:2: expected 12 numbers, found 11"),
    ("traj.tum", "1.0 0 0 0 0 0 0 1\n1.1 0 0 0 0 0 0 0\n",
     r"^tum \(detected by its name traj\.tum\): .*traj\.tum:2: quaternion has zero norm"),
    ("trajectories.txt", "0, cam0, 1, 0, 0, 0, 1, 2, 3\n1, cam0, 1, 0, 0, 0, 1, 2\n",
     r"^kapture \(detected by its name trajectories\.txt\): .*trajectories\.txt:2: expected 9 comma-separated"),
])
def test_a_bad_line_in_the_one_format_of_its_shape_gets_its_line_error(tmp_path, name, text, message):
    """No layout fits every line, but the field count (or the name) fits one format only: its precise
    line error, not 'cannot tell the pose format'."""
    path = tmp_path / name
    path.write_text(text)
    if name == "trajectories.txt":
        (tmp_path / "records_camera.txt").write_text("0, cam0, a.png\n")
    with pytest.raises(TransCampError, match=message):
        read_table(path)


def test_7scenes_scene_splits_and_missing_files(tmp_path):
    """A scene folder carries each frame's split; an empty sequence folder or an image without its
    pose file is an error naming it, as in the dataset reader."""
    scene = write_7scenes(tmp_path / "chess")
    (scene / "seq-02").mkdir()
    (scene / "seq-02" / "frame-000000.pose.txt").write_text(matrix_text(np.eye(4)))
    (scene / "TrainSplit.txt").write_text("sequence2\n")
    (scene / "TestSplit.txt").write_text("sequence1\n")
    table, _ = read_table(scene)
    assert table.extra["split"] == ["test", "test", "train"]
    (scene / "TrainSplit.txt").unlink()
    with pytest.raises(TransCampError, match=r"TrainSplit\.txt is missing \(TrainSplit\.txt and TestSplit\.txt go"):
        read_table(scene)
    (scene / "TrainSplit.txt").write_text("sequence2\n")
    (scene / "seq-02" / "frame-000001.color.png").write_bytes(b"")
    with pytest.raises(TransCampError, match=r"seq-02/frame-000001\.pose\.txt is missing \(its image"):
        read_table(scene)
    for f in (scene / "seq-02").iterdir():
        f.unlink()
    with pytest.raises(TransCampError, match=r"seq-02 holds no frame-XXXXXX\.pose\.txt files"):
        read_table(scene, "7scenes")
