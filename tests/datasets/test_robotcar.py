"""RobotCar reader on a fixture in the official layout (Bayer PNGs, stereo.timestamps, gps/ins.csv),
checked against the RobotCar SDK's own camera model and extrinsics files (../shared/data/robotcar_sdk)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import load_dataset, robotcar
from transcamp.errors import TransCampError
from transcamp.graph.features import load_gray
from transcamp.io import demosaic, read_gray, read_rgb

INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
RGB = (200, 100, 30)
T0 = 1403772836000000
# models/stereo_narrow_left.txt, first line: the K of the SDK's undistorted 1280x960 images
FX = FY = 964.828979
CX, CY = 643.788025, 484.407990


@pytest.fixture(scope="module")
def sdk(shared_data):
    """The RobotCar SDK's ``models/`` and ``extrinsics/`` text files."""
    folder = shared_data / "robotcar_sdk"
    needed = [folder / "models" / "stereo_narrow_left.txt", folder / "extrinsics" / "stereo.txt",
              folder / "extrinsics" / "ins.txt"]
    if not all(f.is_file() for f in needed):
        pytest.skip(f"{folder} lacks the RobotCar SDK's models/ and extrinsics/ files")
    return folder


def so3(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The SDK's ``euler_to_so3``: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, from the elementary rotations."""
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def se3(xyzrpy) -> np.ndarray:
    """The SDK's ``build_se3_transform`` of ``x y z roll pitch yaw``."""
    G = np.eye(4)
    G[:3, :3] = so3(*xyzrpy[3:])
    G[:3, 3] = xyzrpy[:3]
    return G


def read_xyzrpy(path) -> list[float]:
    return [float(v) for v in path.read_text().split()]


def mosaic_gbrg(rgb: np.ndarray) -> np.ndarray:
    """Sample an RGB image the way a GBRG sensor does (row 0: G B, row 1: R G)."""
    raw = np.empty(rgb.shape[:2], np.uint8)
    raw[0::2, 0::2] = rgb[0::2, 0::2, 1]
    raw[0::2, 1::2] = rgb[0::2, 1::2, 2]
    raw[1::2, 0::2] = rgb[1::2, 0::2, 0]
    raw[1::2, 1::2] = rgb[1::2, 1::2, 1]
    return raw


def test_demosaic_pattern_is_gbrg():
    rgb = np.empty((16, 20, 3), np.uint8)
    rgb[:] = RGB
    out = demosaic(mosaic_gbrg(rgb))
    assert out.shape == (16, 20, 3)
    assert np.abs(out[2:-2, 2:-2].astype(int) - RGB).max() <= 1
    wrong = cv2.cvtColor(mosaic_gbrg(rgb), cv2.COLOR_BayerGB2RGB)  # the other reading of "GB"
    assert np.abs(wrong[2:-2, 2:-2].astype(int) - RGB).max() > 50


def write_traversal(base, name, rows=11, images=9, early_image=True, size=(8, 6), roll_pitch=(0.0, 0.0)):
    """A traversal driving north at 10 m/s, turning right by 0.1 rad per INS row (every 0.1 s), with
    images halfway between rows (and one before the first row when ``early_image``)."""
    seq = base / name
    (seq / "stereo" / "centre").mkdir(parents=True)
    (seq / "gps").mkdir()
    lines = [INS_HEADER]
    for k in range(rows):
        lines.append(f"{T0 + k * 100000},INS_SOLUTION_GOOD,51.76,-1.26,110.0,{5735100 + k},620050.0,-100.0,30U,"
                     f"10.0,0.0,0.0,{roll_pitch[0]},{roll_pitch[1]},{0.1 * k}")
    (seq / "gps" / "ins.csv").write_text("\n".join(lines) + "\n")
    stamps = ([T0 - 50000] if early_image else []) + [T0 + k * 100000 + 50000 for k in range(images)]
    (seq / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    rgb = np.empty((size[1], size[0], 3), np.uint8)
    rgb[:] = RGB
    for t in stamps:
        cv2.imwrite(str(seq / "stereo" / "centre" / f"{t}.png"), mosaic_gbrg(rgb))
    return seq


@pytest.fixture
def loop(tmp_path):
    for name in robotcar.SPLITS["loop"]["train"] + robotcar.SPLITS["loop"]["test"]:
        write_traversal(tmp_path / "loop", name)
    return tmp_path


def test_loop_split_and_interpolation(loop):
    with pytest.warns(UserWarning, match="frames dropped outside the INS time range: 3"):
        ds = load_dataset("robotcar", loop, scene="loop")
    assert ds.units == "m" and len(ds.frames) == 27 and len(ds.dropped) == 3
    assert {f.sequence for f in ds.split("test")} == {"2014-06-23-15-41-25"}
    assert {f.sequence for f in ds.split("train")} == {"2014-06-26-08-53-56", "2014-06-26-09-24-58"}
    f = ds.split("train")[2]  # halfway between INS rows 2 and 3
    assert f.index == 3 and f.timestamp == pytest.approx((T0 + 250000) * 1e-6)
    assert np.allclose(f.t, [102.5, 50.0, -100.0])  # relative to ORIGIN_NED
    # the slerp midpoint of yaw 0.2 and 0.3, then the fixed INS-to-camera rotation
    assert np.allclose(poses.quat_to_matrix(f.q), so3(0, 0, 0.25) @ robotcar.R_INS_IMAGE, atol=1e-9)
    image = read_rgb(f.image)  # Bayer PNG demosaiced on load
    assert image.shape == (6, 8, 3) and np.abs(image[2:-2, 2:-2].astype(int) - RGB).max() <= 1


def test_local_features_see_the_demosaiced_image(loop):
    """SIFT reads the same pixels as the CNN: the grey of the demosaiced image, not the raw mosaic."""
    f = load_dataset("robotcar", loop, scene="loop").split("train")[2]
    raw = cv2.imread(str(f.image), cv2.IMREAD_UNCHANGED)
    expected = cv2.cvtColor(read_rgb(f.image), cv2.COLOR_RGB2GRAY)
    gray, scale = load_gray(f.image, long_side=None)
    assert np.array_equal(read_gray(f.image), expected) and np.array_equal(gray, expected) and scale == (1.0, 1.0)
    assert not np.array_equal(gray, raw)  # the mosaic alternates G, B, R: a different image


def test_missing_traversal_and_bad_ins(loop):
    import shutil

    shutil.rmtree(loop / "loop" / "2014-06-23-15-41-25")
    with pytest.raises(TransCampError, match=r"test split names sequence\(s\) 2014-06-23-15-41-25"):
        load_dataset("robotcar", loop, scene="loop")
    with pytest.raises(TransCampError, match="unknown --scene 'ring'"):
        load_dataset("robotcar", loop, scene="ring")
    ins = loop / "loop" / "2014-06-26-08-53-56" / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    cols = lines[4].split(",")
    cols[13] = "nan"  # pitch
    ins.write_text("\n".join(lines[:4] + [",".join(cols)]) + "\n")
    with pytest.raises(TransCampError, match=r"ins.csv:5: non-finite INS values"):
        load_dataset("robotcar", loop / "loop", split_every=3)
    ins.write_text("timestamp,northing\n1,2\n")
    with pytest.raises(TransCampError, match=r"ins.csv:1: header lacks column\(s\) easting"):
        load_dataset("robotcar", loop / "loop", split_every=3)


def test_without_sdk_model_K_is_none_and_a_bad_model_is_an_error(loop):
    with pytest.warns(UserWarning, match=r"no models/stereo_narrow_left.txt in .*: K is None, so two-view edges and "
                                         r"pose refinement are off"):
        ds = load_dataset("robotcar", loop, scene="loop")
    assert all(f.K is None for f in ds.frames)
    (loop / "models").mkdir()
    (loop / "models" / "stereo_narrow_left.txt").write_text("983 983 643\n")
    with pytest.raises(TransCampError, match=r"stereo_narrow_left.txt:1: expected 4 numbers, found 3"):
        load_dataset("robotcar", loop, scene="loop")


@pytest.mark.parametrize("size", [(1280, 960), (640, 480), (320, 240), (8, 6)])
def test_K_from_the_sdk_model_scaled_to_the_images(tmp_path, sdk, size):
    """K is the first line of the SDK's models/stereo_narrow_left.txt at 1280x960, scaled per axis."""
    write_traversal(tmp_path, "2014-06-26-08-53-56", rows=3, images=1, early_image=False, size=size)
    (tmp_path / "models").symlink_to(sdk / "models", target_is_directory=True)
    [f] = load_dataset("robotcar", tmp_path, split_every=2).frames
    w, h = size
    assert np.allclose(f.K, [[FX * w / 1280, 0, CX * w / 1280], [0, FY * h / 960, CY * h / 960], [0, 0, 1]],
                       rtol=1e-12, atol=0)
    assert f.distortion is None


def test_sdk_camera_model_axes(sdk):
    """The reader's image-to-camera rotation is the model file's G_camera_image (no translation)."""
    G_camera_image = np.loadtxt(sdk / "models" / "stereo_narrow_left.txt", skiprows=1)
    assert G_camera_image.shape == (4, 4)
    assert np.array_equal(G_camera_image[:3, :3], robotcar.R_STEREO_IMAGE)
    assert np.array_equal(G_camera_image[:3, 3], [0, 0, 0]) and np.array_equal(G_camera_image[3], [0, 0, 0, 1])
    K, source = robotcar.read_models(sdk)
    assert np.array_equal(K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]]) and source.endswith("stereo_narrow_left.txt:1")


def sdk_camera_to_world(sdk, northing, easting, down, roll, pitch, yaw) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV image axes) of the SDK's chain (ProjectLaserIntoCamera):
    ``G_camera_ins = G(stereo.txt) G(ins.txt)``, image axes by the model's ``G_camera_image``."""
    extrinsics = sdk / "extrinsics"
    G_camera_ins = se3(read_xyzrpy(extrinsics / "stereo.txt")) @ se3(read_xyzrpy(extrinsics / "ins.txt"))
    G_camera_image = np.loadtxt(sdk / "models" / "stereo_narrow_left.txt", skiprows=1)
    G_world_ins = se3([northing, easting, down, roll, pitch, yaw])
    return G_world_ins @ np.linalg.inv(G_camera_ins) @ G_camera_image


def test_camera_pose_follows_the_sdk_extrinsics(tmp_path, sdk):
    """Orientation: the SDK's INS-to-camera chain, so that a far point projects where the SDK's
    pinhole projection puts it; position: the INS's (the lever arm is not applied)."""
    assert read_xyzrpy(sdk / "extrinsics" / "stereo.txt") == [0.0] * 6  # the frame the extrinsics are given in
    assert read_xyzrpy(sdk / "extrinsics" / "ins.txt") == list(robotcar.SDK_INS_EXTRINSICS)
    roll, pitch = 0.03, -0.02
    write_traversal(tmp_path, "2014-06-26-08-53-56", early_image=False, roll_pitch=(roll, pitch))
    (tmp_path / "models").symlink_to(sdk / "models", target_is_directory=True)
    frames = load_dataset("robotcar", tmp_path, split_every=3).frames
    assert len(frames) == 9
    for f in frames:  # halfway between INS rows f.index and f.index + 1
        ins = [5735100 + f.index + 0.5, 620050.0, -100.0, roll, pitch, 0.1 * f.index + 0.05]
        G = sdk_camera_to_world(sdk, *ins)
        R = poses.quat_to_matrix(f.q)
        assert np.allclose(R, G[:3, :3], atol=1e-9)
        assert np.allclose(f.t + robotcar.ORIGIN_NED, ins[:3], atol=1e-9)
        direction = G[:3, :3] @ [0.3, -0.1, 1.0]  # a point at infinity, 0.3 right and 0.1 up per metre ahead
        x = f.K @ R.T @ direction
        assert np.allclose(x[:2] / x[2], [(CX + FX * 0.3) * 8 / 1280, (CY - FY * 0.1) * 6 / 960], atol=1e-9)


def test_lever_arm_left_out_costs_what_the_docs_say(tmp_path, sdk):
    """The positions are the INS's: the camera centre is 2.09 m away (1.76 m of it horizontal), and
    between two frames whose heading differs by theta their offset is wrong by 2 sin(theta/2) 1.76 m."""
    G_ins_camera = np.linalg.inv(se3(read_xyzrpy(sdk / "extrinsics" / "ins.txt")))
    lever = G_ins_camera[:3, 3]
    assert np.allclose(robotcar.CAMERA_IN_INS, lever, atol=1e-12)
    assert np.linalg.norm(lever) == pytest.approx(2.092, abs=5e-4)
    assert np.hypot(*lever[:2]) == pytest.approx(1.763, abs=5e-4)
    turn = [2 * np.sin(np.radians(theta) / 2) * np.hypot(*lever[:2]) for theta in (10, 90, 180)]
    assert np.allclose(turn, [0.31, 2.49, 3.53], atol=5e-3)
    write_traversal(tmp_path, "2014-06-26-08-53-56", early_image=False)
    a, *_, b = load_dataset("robotcar", tmp_path, split_every=3).frames  # yaw 0.05 and 0.85
    centre = {f.name: sdk_camera_to_world(sdk, *(f.t + robotcar.ORIGIN_NED), 0, 0, 0.1 * f.index + 0.05)[:3, 3]
              for f in (a, b)}
    error = np.linalg.norm((centre[b.name] - centre[a.name]) - (b.t - a.t))
    assert error == pytest.approx(2 * np.sin(0.8 / 2) * np.hypot(*lever[:2]), rel=1e-9)


def test_duplicate_and_bad_timestamps(loop):
    stamps = loop / "loop" / "2014-06-26-08-53-56" / "stereo.timestamps"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join(lines + [lines[2]]) + "\n")
    with pytest.raises(TransCampError, match=r"stereo.timestamps:11: timestamp \d+ is listed twice \(also line 3\)"):
        load_dataset("robotcar", loop, scene="loop")
    for bad in ("1_403_772_836_000_000 1", "99999999999999999999 1", "-5 1"):
        stamps.write_text("\n".join(lines[:3] + [bad]) + "\n")
        with pytest.raises(TransCampError, match=r"stereo.timestamps:4: (expected an integer|.* out of range)"):
            load_dataset("robotcar", loop, scene="loop")
