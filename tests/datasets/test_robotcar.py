"""RobotCar reader on a fixture in the official layout (Bayer PNGs, stereo.timestamps, gps/ins.csv)."""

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


def write_traversal(base, name, rows=11, images=9, early_image=True):
    seq = base / name
    (seq / "stereo" / "centre").mkdir(parents=True)
    (seq / "gps").mkdir()
    lines = [INS_HEADER]
    for k in range(rows):  # 1 m per 0.1 s northwards, turning right by 0.1 rad per row
        lines.append(f"{T0 + k * 100000},INS_SOLUTION_GOOD,51.76,-1.26,110.0,{5735100 + k},620050.0,-100.0,30U,"
                     f"10.0,0.0,0.0,0.0,0.0,{0.1 * k}")
    (seq / "gps" / "ins.csv").write_text("\n".join(lines) + "\n")
    stamps = ([T0 - 50000] if early_image else []) + [T0 + k * 100000 + 50000 for k in range(images)]
    (seq / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    rgb = np.empty((6, 8, 3), np.uint8)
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
    R = poses.quat_to_matrix(f.q)
    yaw = 0.25  # slerp midpoint of 0.2 and 0.3
    assert np.allclose(R[:, 2], [np.cos(yaw), np.sin(yaw), 0], atol=1e-9)  # camera z = vehicle forward
    assert np.allclose(R[:, 1], [0, 0, 1], atol=1e-9)  # camera y = down
    assert np.allclose(R[:, 0], [-np.sin(yaw), np.cos(yaw), 0], atol=1e-9)  # camera x = right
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


SDK_MODEL = ("983.044006 983.044006 643.646973 493.378998\n"  # fx fy cx cy, then G_camera_image
             "0 0 1 0\n1 0 0 0\n0 1 0 0\n0 0 0 1\n")


def test_sdk_camera_model_gives_K(loop):
    with pytest.warns(UserWarning, match=r"no models/stereo_narrow_left.txt in .*: K is None, so two-view edges and "
                                         r"pose refinement are off"):
        ds = load_dataset("robotcar", loop, scene="loop")
    assert all(f.K is None for f in ds.frames)
    (loop / "models").mkdir()
    (loop / "models" / "stereo_narrow_left.txt").write_text(SDK_MODEL)
    ds = load_dataset("robotcar", loop, scene="loop")
    f = ds.split("train")[2]
    s = np.array([8 / 1280, 6 / 960, 1.0])  # the fixture's 8x6 images are the 1280x960 ones downscaled
    assert np.allclose(f.K, np.diag(s) @ [[983.044006, 0, 643.646973], [0, 983.044006, 493.378998], [0, 0, 1]])
    assert f.distortion is None
    yaw = 0.25  # a point 10 m ahead of the vehicle, 1 m to its right, 0.5 m below the camera
    X = f.t + 10 * np.array([np.cos(yaw), np.sin(yaw), 0]) + np.array([-np.sin(yaw), np.cos(yaw), 0]) + [0, 0, 0.5]
    x_cam = poses.quat_to_matrix(f.q).T @ (X - f.t)
    uv = (f.K @ x_cam)[:2] / x_cam[2]
    assert np.allclose(uv, s[:2] * [643.646973 + 983.044006 * 0.1, 493.378998 + 983.044006 * 0.05])
    (loop / "models" / "stereo_narrow_left.txt").write_text("983 983 643\n")
    with pytest.raises(TransCampError, match=r"stereo_narrow_left.txt:1: expected 4 numbers, found 3"):
        load_dataset("robotcar", loop, scene="loop")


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
