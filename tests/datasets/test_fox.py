"""NeRF, COLMAP and LLFF readers on the real fox capture, with an epipolar proof of the conventions.

SIFT matches between fox frames 0014 and 0019, verified by RANSAC, must satisfy x2^T F x1 = 0
with F built from the poses and intrinsics the reader returns (sub-pixel), while a wrong
convention (not inverting world-to-camera, or keeping OpenGL axes) gives tens of pixels.
"""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import colmap, llff, load_dataset
from transcamp.errors import TransCampError

SCALE = 0.5  # SIFT on half-resolution images (fast; K scaled accordingly)
PAIR = ("images/0014.jpg", "images/0019.jpg")  # frames 10 and 14 of the capture


@pytest.fixture(scope="module")
def fox(shared_data):
    return shared_data / "fox"


@pytest.fixture(scope="module")
def matches(fox):
    """RANSAC-verified SIFT correspondences (x1, x2) in half-resolution pixels."""
    grey = [cv2.resize(cv2.imread(str(fox / p), cv2.IMREAD_GRAYSCALE), None, fx=SCALE, fy=SCALE,
                       interpolation=cv2.INTER_AREA) for p in PAIR]
    sift = cv2.SIFT_create(2000)
    (k1, d1), (k2, d2) = (sift.detectAndCompute(g, None) for g in grey)
    good = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.75 * b.distance]
    x1 = np.float64([k1[m.queryIdx].pt for m in good])
    x2 = np.float64([k2[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 1.0, 0.999)
    keep = mask.ravel() == 1
    assert keep.sum() > 100
    return x1[keep], x2[keep]


def fundamental(R1, c1, R2, c2, K):
    """F of two camera-to-world poses (R, centre) sharing K: x2^T F x1 = 0."""
    R = R2.T @ R1
    t = R2.T @ (c1 - c2)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    return Ki.T @ tx @ R @ Ki


def epipolar_residual(F, x1, x2) -> float:
    """Median symmetric point-to-epipolar-line distance (pixels)."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    l2, l1 = h1 @ F.T, h2 @ F
    e = np.abs((h2 * l2).sum(1))
    return float(np.median(0.5 * (e / np.hypot(l2[:, 0], l2[:, 1]) + e / np.hypot(l1[:, 0], l1[:, 1]))))


def pair_residual(dataset, matches, wrong: str | None = None) -> float:
    frames = {f.name: f for f in dataset.frames}
    f1, f2 = frames[PAIR[0]], frames[PAIR[1]]
    K = np.diag([SCALE, SCALE, 1.0]) @ f1.K
    R1, R2 = poses.quat_to_matrix(f1.q), poses.quat_to_matrix(f2.q)
    c1, c2 = f1.t, f2.t
    if wrong == "not-inverted":  # read c2w as if it were world-to-camera
        R1, R2, c1, c2 = R1.T, R2.T, -R1.T @ c1, -R2.T @ c2
    elif wrong == "gl-axes":  # keep OpenGL camera axes
        G = np.diag([1.0, -1.0, -1.0])
        R1, R2 = R1 @ G, R2 @ G
    return epipolar_residual(fundamental(R1, c1, R2, c2, K), *matches)


def test_nerf_fox_frames_and_split(fox):
    ds = load_dataset("nerf", fox)
    assert len(ds.frames) == 67 and ds.units == "scene units"
    assert [f.name for f in ds.frames][:2] == ["images/0001.jpg", "images/0002.jpg"]  # backslashes resolved
    test = [f.index for f in ds.split("test")]
    assert test == list(range(3, 67, 4)) and len(test) == 16 and len(ds.split("train")) == 51
    q = np.stack([f.q for f in ds.frames])
    assert np.allclose(np.linalg.norm(q, axis=1), 1) and (q[:, 0] >= 0).all()
    meta = json.loads((fox / "transforms.json").read_text())
    M = np.array(meta["frames"][0]["transform_matrix"])
    R = poses.quat_to_matrix(ds.frames[0].q)
    assert np.allclose(R, M[:3, :3] @ np.diag([1, -1, -1]), atol=1e-6)
    assert np.allclose(ds.frames[0].t, M[:3, 3])
    assert np.allclose(ds.frames[0].K, [[1375.52, 0, 554.558], [0, 1374.49, 965.268], [0, 0, 1]])


def test_nerf_epipolar_on_fox(fox, matches):
    ds = load_dataset("nerf", fox)
    good = pair_residual(ds, matches)
    assert good < 1.0, good
    assert pair_residual(ds, matches, "gl-axes") > 10
    assert pair_residual(ds, matches, "not-inverted") > 10


def _colmap_from_transforms(fox, out, binary: bool):
    """A COLMAP model written straight from transforms.json (independently of the nerf reader)."""
    meta = json.loads((fox / "transforms.json").read_text())
    cams = {1: colmap.Camera(1, "OPENCV", int(meta["w"]), int(meta["h"]),
                             np.array([meta[k] for k in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")]))}
    images = {}
    for i, fr in enumerate(meta["frames"], 1):
        c2w = np.array(fr["transform_matrix"])
        R_c2w = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        R_w2c = R_c2w.T
        t_w2c = -R_w2c @ c2w[:3, 3]
        name = fr["file_path"].replace("\\", "/").split("/")[-1]
        images[i] = colmap.Image(i, poses.matrix_to_quat(R_w2c), t_w2c, 1, name,
                                 np.array([[10.0, 20.0]]), np.array([-1]))
    pts = {1: colmap.Point3D(1, np.array([0.1, 0.2, 0.3]), np.array([1, 2, 3], np.uint8), 0.5,
                             np.array([1, 2]), np.array([0, 0]))}
    (out / "images").symlink_to(fox / "images")
    colmap.write_model(out / "sparse" / "0", cams, images, pts, binary=binary)
    return cams, images, pts


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_epipolar_on_fox(fox, matches, tmp_path, binary):
    cams, images, pts = _colmap_from_transforms(fox, tmp_path, binary)
    ds = load_dataset("colmap", tmp_path)
    assert len(ds.frames) == 67 and ds.frames[0].name == "images/0001.jpg"
    assert len(ds.split("test")) == 16
    assert pair_residual(ds, matches) < 1.0
    assert pair_residual(ds, matches, "not-inverted") > 10
    nerf = {f.name: f for f in load_dataset("nerf", fox).frames}
    for f in ds.frames:
        assert np.allclose(f.t, nerf[f.name].t, atol=1e-6)
        assert float(poses.quat_angle(f.q, nerf[f.name].q)) < 1e-6
    folder, ext = colmap.find_model(tmp_path)
    c2, i2, p2 = colmap.read_model(folder, ext)
    assert ext == (".bin" if binary else ".txt")
    assert c2[1].model == "OPENCV" and np.allclose(c2[1].params, cams[1].params)
    assert np.allclose(i2[5].qvec, images[5].qvec) and np.allclose(i2[5].xys, [[10, 20]])
    assert np.allclose(p2[1].xyz, [0.1, 0.2, 0.3]) and list(p2[1].image_ids) == [1, 2]


def test_colmap_bad_input(tmp_path):
    model = tmp_path / "sparse"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 100 80 50 50 50\n")
    (model / "images.txt").write_text("")
    with pytest.raises(TransCampError, match=r"cameras.txt:1: expected 4 numbers"):
        load_dataset("colmap", tmp_path)
    (model / "cameras.txt").write_text("1 PINHOLE 100 80 50 50 50 40\n")
    (model / "images.txt").write_text("# c\n1 1 0 0 0 0 0 nan 1 a.png\n\n")
    with pytest.raises(TransCampError, match=r"images.txt:2: pose has non-finite values"):
        load_dataset("colmap", tmp_path)
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(TransCampError, match=r"a.png is missing"):
        load_dataset("colmap", tmp_path)
    (model / "cameras.bin").write_bytes(b"\x01\x00")
    (model / "images.bin").write_bytes(b"")
    with pytest.raises(TransCampError, match=r"cameras.bin: truncated"):
        load_dataset("colmap", tmp_path)


def test_llff_from_fox_poses(fox, tmp_path):
    """poses_bounds.npy written in LLFF's [down, right, back] axes reads back as the nerf poses."""
    nerf = load_dataset("nerf", fox)
    rows = []
    for f in nerf.frames:
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = poses.quat_to_matrix(f.q), f.t
        hwf = np.array([[1920.0], [1080.0], [f.K[0, 0]]])
        rows.append(np.concatenate([np.concatenate([llff.cv_to_llff(c2w), hwf], 1).ravel(), [0.1, 10.0]]))
    (tmp_path / "images").symlink_to(fox / "images")
    np.save(tmp_path / "poses_bounds.npy", np.stack(rows))
    ds = load_dataset("llff", tmp_path)
    assert len(ds.frames) == 67 and len(ds.split("test")) == 16
    for a, b in zip(ds.frames, nerf.frames):
        assert a.name == b.name and np.allclose(a.t, b.t) and float(poses.quat_angle(a.q, b.q)) < 1e-7
    assert np.isclose(ds.frames[0].K[0, 0], 1375.52) and np.isclose(ds.frames[0].K[0, 2], 540.0)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((67, 15)))
    with pytest.raises(TransCampError, match=r"poses_bounds.npy: expected an \[N, 17\] array"):
        load_dataset("llff", tmp_path)


def _tiny_png(path, size=(8, 6)):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((size[1], size[0], 3), 128, np.uint8))


def test_nerf_variants_and_bad_input(tmp_path):
    eye = np.eye(4).tolist()
    frames = [{"file_path": "./train/r_0", "transform_matrix": eye},
              {"file_path": "train\\r_1.png", "transform_matrix": eye}]
    _tiny_png(tmp_path / "train" / "r_0.png")
    _tiny_png(tmp_path / "train" / "r_1.png")
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 2 * np.arctan(0.5), "frames": frames}))
    ds = load_dataset("nerf", tmp_path, split_every=2)
    assert [f.name for f in ds.frames] == ["train/r_0.png", "train/r_1.png"]
    assert np.allclose(ds.frames[0].K, [[8, 0, 4], [0, 8, 3], [0, 0, 1]])  # f = w / (2 tan(a/2)) = 8
    assert [f.split for f in ds.frames] == ["train", "test"]
    bad = {"fl_x": 5, "frames": [{"file_path": "train/r_0.png", "transform_matrix": [[1, 0, 0], [0, 1, 0]]}]}
    (tmp_path / "transforms.json").write_text(json.dumps(bad))
    with pytest.raises(TransCampError, match=r"transforms.json: frames\[0\]: transform_matrix must be a 4x4 array"):
        load_dataset("nerf", tmp_path)
    (tmp_path / "transforms.json").write_text("{\"frames\": [\n oops")
    with pytest.raises(TransCampError, match=r"transforms.json:2: invalid JSON"):
        load_dataset("nerf", tmp_path)
    frames.append({"file_path": "train/missing.png", "transform_matrix": eye})
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 5, "frames": frames}))
    with pytest.raises(TransCampError, match=r"missing.png is missing"):
        load_dataset("nerf", tmp_path)
    with pytest.warns(UserWarning, match=r"unreadable images skipped: 1"):
        ds = load_dataset("nerf", tmp_path, skip_unreadable=True)
    assert ds.skipped == ["train/missing.png"] and len(ds.frames) == 2
    (tmp_path / "train" / "r_1.png").write_bytes(b"not a png")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load_dataset("nerf", tmp_path, skip_unreadable=True)
    assert ds.skipped == ["train/r_1.png", "train/missing.png"]
    with pytest.raises(TransCampError, match=r"the test split .* is empty"):
        ds.split("test")
