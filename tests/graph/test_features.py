"""Local features on real images: shapes, determinism, resizing and coordinate conventions."""

from __future__ import annotations

import numpy as np
import pytest

from transcamp.errors import TransCampError
from transcamp.graph.features import extract, extract_file, load_gray, normalize_xy


@pytest.fixture(scope="module")
def kitti_img(shared_data):
    return shared_data / "kitti_seq1" / "image_l" / "000000.png"


def test_load_gray_resizes_long_side_and_keeps_scale(kitti_img):
    gray, (sx, sy) = load_gray(kitti_img, long_side=320)
    assert gray.dtype == np.uint8 and gray.ndim == 2
    assert gray.shape[1] == 320 and gray.shape[0] == round(370 * 320 / 1226)
    assert sx == pytest.approx(1226 / 320) and sy == pytest.approx(370 / gray.shape[0])
    full, scale = load_gray(kitti_img, long_side=4000)
    assert full.shape == (370, 1226) and scale == (1.0, 1.0)


def test_load_gray_missing_file_names_it(tmp_path):
    with pytest.raises(TransCampError, match="nope.png"):
        load_gray(tmp_path / "nope.png")


@pytest.mark.parametrize("method,dim,dtype", [("sift", 128, np.float32), ("orb", 32, np.uint8)])
def test_extract_shapes_and_determinism(kitti_img, method, dim, dtype):
    gray, _ = load_gray(kitti_img, 320)
    kp = extract(gray, method, max_keypoints=300)
    assert 100 < len(kp) <= 300
    assert kp.xy.dtype == np.float32 and kp.xy.shape == (len(kp), 2)
    assert kp.desc.dtype == dtype and kp.desc.shape == (len(kp), dim)
    assert kp.size == (gray.shape[1], gray.shape[0])
    assert (
        (kp.xy >= -0.5).all() and (kp.xy[:, 0] < gray.shape[1]).all() and (kp.xy[:, 1] < gray.shape[0]).all()
    )
    assert (np.diff(kp.response) <= 0).all()
    again = extract(gray, method, max_keypoints=300)
    assert np.array_equal(kp.xy, again.xy) and np.array_equal(kp.desc, again.desc)


def test_extract_rejects_bad_input():
    with pytest.raises(TransCampError):
        extract(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(TransCampError, match="features"):
        extract(np.zeros((10, 10), np.uint8), method="surf")


def test_blank_image_has_no_keypoints():
    kp = extract(np.full((64, 64), 128, np.uint8))
    assert len(kp) == 0 and kp.desc.shape == (0, 128)


def test_normalized_coordinates_follow_align_corners_false():
    xy = np.array([[-0.5, -0.5], [99.5, 49.5], [49.5, 24.5]], np.float32)
    assert np.allclose(normalize_xy(xy, (100, 50)), [[-1, -1], [1, 1], [0, 0]])


def test_scale_round_trip_to_original_pixels_and_intrinsics(kitti_img):
    kp = extract_file(kitti_img, "sift", 200, long_side=320)
    K = np.array([[707.09, 0, 601.89], [0, 707.09, 183.11], [0, 0, 1]])
    X = np.array([1.0, -0.5, 8.0])
    u_orig = (K @ X)[:2] / X[2]
    u_feat = (kp.scaled_intrinsics(K) @ X)[:2] / X[2]
    kp.xy = u_feat[None].astype(np.float32)
    assert np.allclose(kp.original_xy()[0], u_orig, atol=1e-3)
