"""Cambridge reader on files written in the official layout from the real pose values."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import cambridge, load_dataset
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"


def rows(shared_data, scene, split):
    with open(shared_data / "poses_only" / "cambridge" / f"{scene}_{split}.csv") as fh:
        return list(csv.DictReader(fh))


def write_list(path, entries):
    lines = [f"{r['img_path'].split('/', 1)[1]} {r['t1']} {r['t2']} {r['t3']} {r['q1']} {r['q2']} {r['q3']} {r['q4']}"
             for r in entries]
    path.write_text(HEADER + "\n".join(lines) + "\n")


def write_images(root, entries, size=(16, 9)):
    for r in entries:
        p = root / r["img_path"].split("/", 1)[1]
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.zeros((size[1], size[0], 3), np.uint8))


@pytest.fixture
def kings(shared_data, tmp_path):
    """KingsCollege with 5 train and 4 test frames of the real file, with tiny images."""
    train, test = rows(shared_data, "KingsCollege", "train")[:5], rows(shared_data, "KingsCollege", "test")[:4]
    write_images(tmp_path, train + test)
    write_list(tmp_path / "dataset_train.txt", train)
    write_list(tmp_path / "dataset_test.txt", test)
    return tmp_path, train, test


def measured(x_u: np.ndarray, r: float) -> np.ndarray:
    """VisualSFM's distorted (measured) normalised point of the undistorted ``x_u``: x_u = x_d (1 + r |x_d|^2)."""
    x_d = x_u.copy()
    for _ in range(100):
        x_d = x_u / (1 + r * (x_d**2).sum())
    return x_d


def write_nvm(path, cams, point=None):
    """An NVM_V3 file as VisualSFM writes it: cameras (name focal q c r 0), then points with measurements
    ``image feature x y`` in pixels relative to the image centre."""
    lines = ["NVM_V3", "", str(len(cams))]
    for name, f, q, c, r in cams:
        lines.append(f"{name} {f!r} {' '.join(map(repr, q))} {' '.join(map(repr, c))} {r!r} 0")
    lines += ["", "1" if point is not None else "0"]
    if point is not None:
        X, cam, m = point
        lines.append(f"{' '.join(map(repr, X))} 200 100 50 1 {cam} 0 {m[0]!r} {m[1]!r}")
    path.write_text("\n".join(lines + ["", "0", ""]))


def test_official_layout_convention(kings):
    root, train, test = kings
    ds = load_dataset("cambridge", root)
    assert len(ds.split("train")) == 5 and len(ds.split("test")) == 4
    assert ds.sequences == ["seq7", "seq8"] and {f.sequence for f in ds.split("test")} == {"seq7"}
    f = next(f for f in ds.frames if f.name == train[0]["img_path"].split("/", 1)[1])
    q_file = np.array([float(train[0][k]) for k in ("q1", "q2", "q3", "q4")])
    assert np.allclose(f.t, [float(train[0][k]) for k in ("t1", "t2", "t3")])  # centre kept
    R_w2c = poses.quat_to_matrix(q_file)
    assert np.allclose(poses.quat_to_matrix(f.q), R_w2c.T, atol=1e-6) and f.q[0] >= 0  # rotation inverted
    assert f.sequence == "seq8" and f.index == 1 and f.K is None and f.distortion is None  # no NVM file


@pytest.mark.parametrize("scene", ["KingsCollege", "ShopFacade", "GreatCourt"])
def test_gravity_proves_world_to_camera(shared_data, tmp_path, scene):
    """In these z-up reconstructions the camera's y axis (image down) must point down the world z."""
    write_list(tmp_path / "dataset_train.txt", rows(shared_data, scene, "train"))
    entries = cambridge.read_list(tmp_path / "dataset_train.txt")
    R = poses.quat_to_matrix(np.stack([q for _, q, _, _ in entries]))
    assert np.median(R[:, 2, 1]) < -0.95  # c2w column y, world z component
    R_wrong = np.transpose(R, (0, 2, 1))  # had the reader not inverted the quaternion
    assert np.median(R_wrong[:, 2, 1]) > -0.8


def test_bad_lines(kings):
    root, train, _ = kings
    text = (root / "dataset_train.txt").read_text().splitlines()
    (root / "dataset_train.txt").write_text("\n".join(text[:4] + [text[5] + " 1.0"]) + "\n")
    with pytest.raises(TransCampError, match=r"dataset_train.txt:5: expected 'path X Y Z W P Q R'"):
        load_dataset("cambridge", root)
    bad = text[4].rsplit(" ", 1)[0] + " inf"
    (root / "dataset_train.txt").write_text("\n".join(text[:3] + [bad]) + "\n")
    with pytest.raises(TransCampError, match=r"dataset_train.txt:4: pose has non-finite values"):
        load_dataset("cambridge", root)
    (root / "dataset_train.txt").write_text("\n".join(text) + "\n")
    (root / train[2]["img_path"].split("/", 1)[1]).unlink()
    with pytest.raises(TransCampError, match=r"frame00003.png is missing \(listed in .*dataset_train.txt:6\)"):
        load_dataset("cambridge", root)


def test_nvm_intrinsics_project_a_point_to_its_measurement(shared_data, tmp_path):
    """K and distortion from reconstruction.nvm, at images stored at 480x270 (the published 1920x1080 / 4):
    OpenCV's projection of a reconstructed point lands where VisualSFM measured it."""
    train, test = rows(shared_data, "KingsCollege", "train")[:3], rows(shared_data, "KingsCollege", "test")[:2]
    write_images(tmp_path, train + test, size=(480, 270))
    write_list(tmp_path / "dataset_train.txt", train)
    write_list(tmp_path / "dataset_test.txt", test)
    focal, r = 1671.3, -0.04
    cams = [(e["img_path"].split("/", 1)[1].replace(".png", ".jpg"), focal + 10 * i,
             [float(e[k]) for k in ("q1", "q2", "q3", "q4")], [float(e[k]) for k in ("t1", "t2", "t3")], r)
            for i, e in enumerate(train + test)]
    e = train[1]
    R_w2c = poses.quat_to_matrix(np.array([float(e[k]) for k in ("q1", "q2", "q3", "q4")]))
    c = np.array([float(e[k]) for k in ("t1", "t2", "t3")])
    x_u = np.array([0.45, 0.25])  # near the image corner, where the distortion matters most
    X = c + R_w2c.T @ (6.0 * np.array([*x_u, 1.0]))
    m = (focal + 10) * measured(x_u, r)  # pixels from the centre of the 1920x1080 image
    write_nvm(tmp_path / "reconstruction.nvm", cams, (X, 1, m))
    ds = load_dataset("cambridge", tmp_path)
    f = next(f for f in ds.frames if f.name == e["img_path"].split("/", 1)[1])
    assert np.allclose(f.K, [[(focal + 10) / 4, 0, 240], [0, (focal + 10) / 4, 135], [0, 0, 1]])
    R = poses.quat_to_matrix(f.q)
    uv, _ = cv2.projectPoints(X[None], cv2.Rodrigues(R.T)[0], -R.T @ f.t, f.K, f.distortion)
    assert np.abs(uv.ravel() - (m + [960, 540]) / 4).max() < 0.01  # measured pixel, at the stored size
    uv0, _ = cv2.projectPoints(X[None], cv2.Rodrigues(R.T)[0], -R.T @ f.t, f.K, None)
    assert np.abs(uv0.ravel() - (m + [960, 540]) / 4).max() > 2  # ignoring the distortion is visibly off
    assert all(g.K is not None for g in ds.frames)


def test_nvm_to_opencv_inverts_visualsfm_distortion():
    W, H, f = 1920, 1080, 1670.0
    u, v = np.meshgrid(np.linspace(0, W, 17), np.linspace(0, H, 9))
    m = np.stack([u.ravel() - W / 2, v.ravel() - H / 2], 1)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    for r in (-0.1, -0.03, 0.02, 0.1):
        x_d = m / f
        x_u = x_d * (1 + r * (x_d**2).sum(1, keepdims=True))
        dist = cambridge.nvm_to_opencv(r, f, np.hypot(W / 2, H / 2))
        uv, _ = cv2.projectPoints(np.c_[x_u, np.ones(len(x_u))], np.zeros(3), np.zeros(3), K, dist)
        assert np.abs(uv.reshape(-1, 2) - m - [W / 2, H / 2]).max() < 0.01, r
    assert cambridge.nvm_to_opencv(0.0, f, 1000) is None
    with pytest.raises(ValueError, match="folds the image over"):
        cambridge.nvm_to_opencv(-2.0, f, np.hypot(W / 2, H / 2))


def test_nvm_missing_partial_and_bad(kings):
    root, train, test = kings
    with pytest.warns(DatasetWarning, match=r"no .*reconstruction.nvm: K is None, so two-view edges and pose "
                                            r"refinement are off"):
        load_dataset("cambridge", root)
    names = [r["img_path"].split("/", 1)[1] for r in train + test]
    cams = [(n.replace(".png", ".jpg"), 1670.0, [1.0, 0, 0, 0], [0.0, 0, 0], 0.0) for n in names[1:]]
    write_nvm(root / "reconstruction.nvm", cams)
    with pytest.warns(DatasetWarning, match=rf"images without a camera in reconstruction.nvm \(K is None\): 1 "
                                            rf"\({names[0]}\)"):
        ds = load_dataset("cambridge", root)
    by_name = {f.name: f for f in ds.frames}
    assert by_name[names[0]].K is None and by_name[names[1]].K[0, 0] == pytest.approx(1670 * 16 / 1920)
    assert by_name[names[1]].distortion is None  # r = 0
    nvm = (root / "reconstruction.nvm").read_text().splitlines()
    for bad, match in [(["NVM_V3 FixedK 1 2 3 4"] + nvm[1:], r"nvm:1: NVM calibration options"),
                       (nvm[:3] + ["x 1670 1 0 0 0 0 0 0 0"] + nvm[4:], r"nvm:4: expected 'NAME FOCAL"),
                       (nvm[:3] + [nvm[3].replace(" 1670.0 ", " -5 ")] + nvm[4:], r"nvm:4: invalid camera"),
                       (nvm[:5], r"reconstruction.nvm: ends after 2 of 8 cameras"),
                       (["NVM_V2"] + nvm[1:], r"nvm:1: expected the header NVM_V3")]:
        (root / "reconstruction.nvm").write_text("\n".join(bad) + "\n")
        with pytest.raises(TransCampError, match=match):
            load_dataset("cambridge", root)
    write_nvm(root / "reconstruction.nvm", cams)
    (root / names[2]).write_bytes(cv2.imencode(".png", np.zeros((16, 9, 3), np.uint8))[1])  # portrait
    with pytest.raises(TransCampError, match=rf"nvm:5 \(NVM focal lengths are for the published 1920x1080 images\)"
                                             rf": .* but .*{names[2]} is 9x16"):
        load_dataset("cambridge", root)


def test_paths_outside_and_listed_twice(kings, tmp_path_factory):
    root, train, test = kings
    outside = tmp_path_factory.mktemp("outside")
    cv2.imwrite(str(outside / "secret.png"), np.zeros((6, 8, 3), np.uint8))
    text = (root / "dataset_train.txt").read_text().splitlines()
    for rel in ("../../outside/secret.png", str(outside / "secret.png"), "seq8/../../x.png"):
        (root / "dataset_train.txt").write_text("\n".join(text[:4] + [f"{rel} 1 2 3 1 0 0 0"]) + "\n")
        with pytest.raises(TransCampError, match=r"dataset_train.txt:5: the path .* leaves the dataset root"):
            load_dataset("cambridge", root)
    (root / "dataset_train.txt").write_text("\n".join(text) + "\n")
    dup = (root / "dataset_test.txt").read_text().splitlines()
    (root / "dataset_test.txt").write_text("\n".join(dup + [text[3]]) + "\n")
    with pytest.raises(TransCampError, match=r"dataset_test.txt:8: image seq8/.* is listed twice \(also at "
                                             r".*dataset_train.txt:4\)"):
        load_dataset("cambridge", root)
