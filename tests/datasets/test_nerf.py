"""NeRF transforms.json reader: intrinsics of the images on disk (the real roof capture, written
fixtures), distortion, paths kept inside the folder, malformed JSON."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tests.datasets.test_fox import epipolar_residual, fundamental
from transcamp import poses
from transcamp.datasets import common, load_dataset
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError

META = {"fl_x": 1676.08, "fl_y": 1676.22, "cx": 961.43, "cy": 530.84, "w": 1920, "h": 1080, "camera_model": "OPENCV",
        "k1": 0.088, "k2": -0.181, "p1": 0.00089, "p2": -0.00018}


def opencv_project(x_cam, m):
    """OpenCV's pinhole + (k1, k2, p1, p2, k3) model written out, in the pixels of the w x h image."""
    x, y = x_cam[0] / x_cam[2], x_cam[1] / x_cam[2]
    r2 = x * x + y * y
    k1, k2, p1, p2, k3 = (m.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3"))
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.array([m["fl_x"] * xd + m["cx"], m["fl_y"] * yd + m["cy"]])


def write_capture(root, meta, size=(480, 270), n=2):
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i:04d}.png"), np.zeros((size[1], size[0], 3), np.uint8))
        M = np.eye(4)
        M[:3, 3] = [i, 0, 0]
        frames.append({"file_path": f"images/{i:04d}.png", "transform_matrix": M.tolist()})
    (root / "transforms.json").write_text(json.dumps({**meta, "frames": frames}))
    return frames


def test_intrinsics_of_the_images_on_disk_project_a_known_point(tmp_path):
    """w, h = 1920x1080 in the file, images stored at 480x270 (nerfstudio's downscale): K is scaled,
    the OpenCV distortion is read, and a point projects to where the full-resolution camera sees it / 4."""
    for meta in (META, {**META, "k3": 0.02}):
        write_capture(tmp_path, meta)
        f = load_dataset("nerf", tmp_path, split_every=2).frames[1]  # centre (1, 0, 0), OpenGL identity
        assert np.allclose(f.K, [[1676.08 / 4, 0, 961.43 / 4], [0, 1676.22 / 4, 530.84 / 4], [0, 0, 1]])
        assert np.allclose(f.distortion, [meta[k] for k in ("k1", "k2", "p1", "p2", "k3") if k in meta])
        X = np.array([1.9, 0.4, -3.0])  # 0.9 right, 0.4 up (OpenGL y), 3 ahead (OpenGL -z)
        R = poses.quat_to_matrix(f.q)
        uv, _ = cv2.projectPoints(X[None], cv2.Rodrigues(R.T)[0], -R.T @ f.t, f.K, f.distortion)
        seen = opencv_project(np.array([0.9, -0.4, 3.0]), meta)  # in OpenCV axes, full resolution
        assert np.allclose(uv.ravel(), seen / 4, atol=1e-6)


def test_other_cameras_and_bad_values(tmp_path):
    write_capture(tmp_path, {"camera_angle_x": 2 * np.arctan(0.5), "w": 16, "h": 12}, size=(8, 6))
    f = load_dataset("nerf", tmp_path, split_every=2).frames[0]
    assert np.allclose(f.K, [[8, 0, 4], [0, 8, 3], [0, 0, 1]]) and f.distortion is None  # f = 16 / 2 at 16x12, / 2
    write_capture(tmp_path, {**META, "camera_model": "OPENCV_FISHEYE", "k3": 0.1, "k4": 0.01})
    with pytest.warns(DatasetWarning, match=r"fisheye or equirectangular camera \(K is None\): 2"):
        ds = load_dataset("nerf", tmp_path, split_every=2)
    assert all(f.K is None and f.distortion is None for f in ds.frames)
    for bad, match in [({"camera_model": "KANNALA"}, r"unknown camera_model 'KANNALA'"),
                       ({"fl_x": "1676"}, r"'fl_x' must be a finite number, found '1676'"),
                       ({"fl_x": True}, r"'fl_x' must be a finite number"),
                       ({"fl_x": -3.0}, r"invalid intrinsics"),
                       ({"w": 1080, "h": 1920}, r"the intrinsics are for 1080x1920 images but .*0000.png is 480x270")]:
        write_capture(tmp_path, {**META, **bad})
        with pytest.raises(TransCampError, match=r"transforms.json: frames\[0\]: .*" + match):
            load_dataset("nerf", tmp_path, split_every=2)


def test_paths_outside_the_folder_are_refused(tmp_path, monkeypatch):
    root, outside = tmp_path / "capture", tmp_path / "outside"
    write_capture(root, META)
    outside.mkdir()
    cv2.imwrite(str(outside / "secret.jpg"), np.zeros((270, 480, 3), np.uint8))
    opened = []
    real = common.image_size
    monkeypatch.setattr(common, "image_size", lambda p: opened.append(p) or real(p))
    meta = json.loads((root / "transforms.json").read_text())
    for rel in ("../outside/secret.jpg", "../../outside/secret.jpg", str(outside / "secret.jpg"),
                "../../../../etc/passwd", "images\\..\\..\\outside\\secret.jpg"):
        meta["frames"][1]["file_path"] = rel
        (root / "transforms.json").write_text(json.dumps(meta))
        opened.clear()
        with pytest.raises(TransCampError, match=r"transforms.json: frames\[1\]: the path .* leaves the dataset root"):
            load_dataset("nerf", root, split_every=2)
        assert all(p.is_relative_to(root) for p in opened)  # nothing outside was opened
    meta["frames"][1]["file_path"] = meta["frames"][0]["file_path"]
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(TransCampError, match=r"frames\[1\]: image images/0000.png is listed twice \(also in .*\[0\]"):
        load_dataset("nerf", root, split_every=2)


def test_malformed_json(tmp_path):
    write_capture(tmp_path, META)
    path = tmp_path / "transforms.json"
    meta = json.loads(path.read_text())
    eye = np.eye(4).tolist()
    for frames, match in [([1, 2], r"frames\[0\] is a int, expected an object"),
                          ([{"file_path": 3, "transform_matrix": eye}], r"frames\[0\]: file_path must be a string"),
                          ([{"file_path": "images/0000.png", "transform_matrix": [[True, 0, 0, 0]] + eye[1:]}],
                           r"frames\[0\]: transform_matrix must be a 4x4 array of numbers"),
                          ([{"file_path": "images/0000.png", "transform_matrix": eye[:3] + [[9, 9, 9, 9]]}],
                           r"the bottom row of a 4x4 pose must be 0 0 0 1, found 9 9 9 9 \(frames\[0\]")]:
        path.write_text(json.dumps({**meta, "frames": frames}))
        with pytest.raises(TransCampError, match=r"transforms.json(: | )" + match):
            load_dataset("nerf", tmp_path, split_every=2)
    path.write_bytes(json.dumps(meta).encode("utf-16"))
    with pytest.raises(TransCampError, match=r"transforms.json:1: not UTF-8 text .*UTF-16"):
        load_dataset("nerf", tmp_path, split_every=2)


def test_roof_intrinsics_match_the_stored_images(shared_data):
    """roof: transforms.json states 1920x1080, the PNGs are 480x270. With K scaled, RANSAC-verified SIFT
    matches of two frames fit the epipolar geometry of the ground-truth poses to a fraction of a pixel;
    the unscaled K is off by tens of pixels."""
    ds = load_dataset("nerf", shared_data / "roof")
    assert len(ds.frames) == 302 and len(ds.split("test")) == 75  # every 4th (the README's benchmark uses 8)
    assert len(load_dataset("nerf", shared_data / "roof", split_every=8).split("test")) == 37
    meta = json.loads((shared_data / "roof" / "transforms.json").read_text())
    f = ds.frames[0]
    assert common.image_size(f.image) == (480, 270)
    assert np.allclose(f.K, np.diag([0.25, 0.25, 1]) @ [[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]],
                                                        [0, 0, 1]])
    assert np.allclose(f.distortion, [meta[k] for k in ("k1", "k2", "p1", "p2")])
    a, b = (next(g for g in ds.frames if g.name == f"images/frame_{i:05d}.png") for i in (100, 104))
    grey = [cv2.imread(str(g.image), cv2.IMREAD_GRAYSCALE) for g in (a, b)]
    sift = cv2.SIFT_create(2000)
    (k1, d1), (k2, d2) = (sift.detectAndCompute(g, None) for g in grey)
    good = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.75 * n.distance]
    x1 = np.float64([k1[m.queryIdx].pt for m in good])
    x2 = np.float64([k2[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(0)
    keep = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 1.0, 0.999)[1].ravel() == 1
    x1, x2 = x1[keep], x2[keep]
    assert keep.sum() > 100
    u1, u2 = (cv2.undistortPoints(x.reshape(-1, 1, 2), a.K, a.distortion, P=a.K).reshape(-1, 2) for x in (x1, x2))
    R1, R2 = poses.quat_to_matrix(a.q), poses.quat_to_matrix(b.q)
    assert epipolar_residual(fundamental(R1, a.t, R2, b.t, a.K), u1, u2) < 0.3
    assert epipolar_residual(fundamental(R1, a.t, R2, b.t, np.diag([4.0, 4.0, 1]) @ a.K), x1, x2) > 10
