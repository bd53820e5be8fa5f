"""Cambridge reader on files written in the official layout from the real pose values."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from transcamp import poses
from transcamp.datasets import cambridge, load_dataset
from transcamp.errors import TransCampError

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"


def rows(shared_data, scene, split):
    with open(shared_data / "poses_only" / "cambridge" / f"{scene}_{split}.csv") as fh:
        return list(csv.DictReader(fh))


def write_list(path, entries):
    lines = [f"{r['img_path'].split('/', 1)[1]} {r['t1']} {r['t2']} {r['t3']} {r['q1']} {r['q2']} {r['q3']} {r['q4']}"
             for r in entries]
    path.write_text(HEADER + "\n".join(lines) + "\n")


@pytest.fixture
def kings(shared_data, tmp_path):
    """KingsCollege with 5 train and 4 test frames of the real file, with tiny images."""
    train, test = rows(shared_data, "KingsCollege", "train")[:5], rows(shared_data, "KingsCollege", "test")[:4]
    for r in train + test:
        p = tmp_path / r["img_path"].split("/", 1)[1]
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.zeros((6, 8, 3), np.uint8))
    write_list(tmp_path / "dataset_train.txt", train)
    write_list(tmp_path / "dataset_test.txt", test)
    return tmp_path, train, test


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
    assert f.sequence == "seq8" and f.index == 1 and f.K is None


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
