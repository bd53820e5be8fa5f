"""COLMAP reader: K and distortion of the images on disk (the real bird model, written fixtures),
paths kept inside the folder, malformed models."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import colmap, load_dataset
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError


def reprojection_errors(ds, model_dir, every=10):
    """Median distance (px) between COLMAP's observations and the projection of their 3D points with
    each frame's K and pose, for every ``every``-th frame."""
    _, imgs, pts = colmap.read_model(model_dir, ".bin")
    by_name = {f"images/{im.name}": im for im in imgs.values()}
    out = []
    for f in ds.frames[::every]:
        im = by_name[f.name]
        seen = im.point3d_ids >= 0
        X = np.stack([pts[i].xyz for i in im.point3d_ids[seen]])
        R = poses.quat_to_matrix(f.q)
        uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R.T)[0], -R.T @ f.t, f.K, f.distortion)
        out.append(float(np.median(np.linalg.norm(uv.reshape(-1, 2) - im.xys[seen], axis=1))))
    return np.array(out)


def test_bird_points_project_where_colmap_saw_them(shared_data):
    ds = load_dataset("colmap", shared_data / "bird")
    assert len(ds.frames) == 184 and len(ds.split("test")) == 46
    assert len(load_dataset("colmap", shared_data / "bird", split_every=8).split("test")) == 23
    f = ds.frames[0]
    assert f.name == "images/001.jpg" and np.allclose(f.K, [[905.89268806, 0, 272], [0, 905.89268806, 480], [0, 0, 1]])
    assert f.distortion is None  # SIMPLE_PINHOLE
    assert np.median(reprojection_errors(ds, shared_data / "bird" / "sparse" / "0")) < 1.5


def write_fixture(root, model="SIMPLE_RADIAL", params=(64.0, 32.0, 24.0, -0.08), stated=(64, 48), disk=(32, 24),
                  names=("a.png", "b.png"), binary=False):
    """Two images seen by one camera; point 1 is observed by image 1 at the pixel COLMAP's model gives."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    for n in names:
        p = root / "images" / n
        if p.parent.is_relative_to(root / "images"):
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), np.zeros((disk[1], disk[0], 3), np.uint8))
    cams = {1: colmap.Camera(1, model, stated[0], stated[1], np.array(params))}
    X = np.array([0.3, -0.2, 2.0])  # identity pose: camera coordinates = world coordinates
    x, y = X[:2] / X[2]
    f, cx, cy, k = params if model == "SIMPLE_RADIAL" else (params[0], params[2], params[3], 0.0)
    r = 1 + k * (x * x + y * y)  # COLMAP's SIMPLE_RADIAL: x_d = x (1 + k r^2)
    xy = np.array([[f * x * r + cx, f * y * r + cy]])
    images = {i: colmap.Image(i, np.array([1.0, 0, 0, 0]), np.array([0.0, 0, -i + 1]), 1, n, xy, np.array([1]))
              for i, n in enumerate(names, 1)}
    pts = {1: colmap.Point3D(1, X, np.zeros(3, np.uint8), 0.1, np.array([1]), np.array([0]))}
    shutil.rmtree(root / "sparse", ignore_errors=True)
    colmap.write_model(root / "sparse" / "0", cams, images, pts, binary=binary)
    return X, xy[0]


@pytest.mark.parametrize("binary", [False, True])
def test_distortion_and_scale_project_a_point_to_its_observation(tmp_path, binary):
    """The model's camera is 64x48 (SIMPLE_RADIAL), the images on disk 32x24: K halves, k1 is kept,
    and OpenCV projects the 3D point to COLMAP's observation / 2."""
    X, xy = write_fixture(tmp_path, binary=binary)
    f = load_dataset("colmap", tmp_path, split_every=2).frames[0]
    assert np.allclose(f.K, [[32, 0, 16], [0, 32, 12], [0, 0, 1]]) and np.allclose(f.distortion, [-0.08, 0, 0, 0])
    uv, _ = cv2.projectPoints(X[None], np.zeros(3), np.zeros(3), f.K, f.distortion)
    assert np.allclose(uv.ravel(), xy / 2)


def test_camera_models(tmp_path):
    cases = [("PINHOLE", (60.0, 62.0, 32.0, 24.0), None),
             ("RADIAL", (64.0, 32.0, 24.0, 0.1, -0.02), [0.1, -0.02, 0, 0]),
             ("OPENCV", (60.0, 62.0, 32.0, 24.0, 0.1, -0.02, 0.001, 0.002), [0.1, -0.02, 0.001, 0.002]),
             ("FULL_OPENCV", (60.0, 62.0, 32.0, 24.0, 0.1, -0.02, 0.001, 0.002, 0.01, 0.02, 0.03, 0.04),
              [0.1, -0.02, 0.001, 0.002, 0.01, 0.02, 0.03, 0.04])]
    for i, (model, params, dist) in enumerate(cases):
        write_fixture(tmp_path / str(i), model, params, disk=(64, 48))
        f = load_dataset("colmap", tmp_path / str(i), split_every=2).frames[0]
        assert np.allclose(f.K, colmap.Camera(1, model, 64, 48, np.array(params)).K())
        assert (f.distortion is None) if dist is None else np.allclose(f.distortion, dist), model
    write_fixture(tmp_path / "fisheye", "OPENCV_FISHEYE", (60.0, 62.0, 32.0, 24.0, 0.1, 0, 0, 0), disk=(64, 48))
    with pytest.warns(DatasetWarning, match=r"fisheye/FOV/thin-prism camera \(K is None\): 2"):
        ds = load_dataset("colmap", tmp_path / "fisheye", split_every=2)
    assert all(f.K is None for f in ds.frames)


def test_paths_outside_duplicates_and_bad_cameras(tmp_path):
    root = tmp_path / "scene"
    for names in (("a.png", "../../outside/secret.png"), ("a.png", "/etc/passwd")):
        write_fixture(root, names=names)
        with pytest.raises(TransCampError, match=r"images.txt:5: the path .* leaves the dataset root"):
            load_dataset("colmap", root, split_every=2)
    write_fixture(root, names=("a.png", "sub/../a.png"))
    with pytest.raises(TransCampError, match=r"images.txt:5: image sub/../a.png is listed twice \(also .*txt:3\)"):
        load_dataset("colmap", root, split_every=2)
    write_fixture(root, names=("a.png", "../../outside/secret.png"), binary=True)
    with pytest.raises(TransCampError, match=r"images.bin \(image 2\): the path .* leaves the dataset root"):
        load_dataset("colmap", root, split_every=2)
    write_fixture(root, disk=(48, 64))
    with pytest.raises(TransCampError, match=r"cameras.txt \(camera 1, 64x48\): the intrinsics are for 64x48 images "
                                             r"but .*a.png is 48x64"):
        load_dataset("colmap", root, split_every=2)
    model = root / "sparse" / "0"
    for text, match in [("1 PINHOLE 0 48 1 1 1 1\n", r"cameras.txt:1: camera 1 needs a positive size"),
                        ("1 PINHOLE 64 48 nan 1 1 1\n", r"cameras.txt:1: camera 1 needs .* finite parameters"),
                        ("1 PINHOLE 64 48.5 1 1 1 1\n", r"cameras.txt:1: expected an integer, found '48.5'")]:
        write_fixture(root)
        (model / "cameras.txt").write_text(text)
        with pytest.raises(TransCampError, match=match):
            load_dataset("colmap", root, split_every=2)
    write_fixture(root, binary=True)
    data = bytearray((model / "images.bin").read_bytes())
    data[8 + 64] = 0xFF  # first byte of the first image's name
    (model / "images.bin").write_bytes(bytes(data))
    with pytest.raises(TransCampError, match=r"images.bin: the name at byte 72 is not UTF-8"):
        load_dataset("colmap", root, split_every=2)
    (model / "images.bin").write_bytes(b"\x01" + b"\0" * 7 + b"\0" * 64 + b"a\0" + b"\xff" * 8)
    with pytest.raises(TransCampError, match=r"images.bin: truncated at byte 82 \(needs 18446744073709551615 rec"):
        load_dataset("colmap", root, split_every=2)
