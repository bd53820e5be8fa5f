"""Image loading, normalisers and photometric augmentation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from transcamp.datasets import Frame
from transcamp.embeddings import cache_key
from transcamp.errors import TransCampError
from transcamp.preprocess import ImageNormalizer, PhotometricAugment, PoseNormalizer, augmented_copy, load_image


def test_load_image_keeps_aspect(tmp_path, shared_data):
    img = load_image(shared_data / "7scenes_sample/stairs/seq-01/frame-000000.color.jpg")
    assert img.shape == (256, 341, 3) and img.dtype == np.uint8
    cv2.imwrite(str(tmp_path / "g.png"), np.full((370, 1226), 7, np.uint8))
    grey = load_image(tmp_path / "g.png")
    assert grey.shape == (256, 848, 3) and (grey == 7).all()
    bgr = np.zeros((480, 640, 3), np.uint8)
    bgr[..., 2] = 255  # red in OpenCV's BGR
    cv2.imwrite(str(tmp_path / "r.png"), bgr)
    assert tuple(load_image(tmp_path / "r.png", short_side=None)[0, 0]) == (255, 0, 0)
    with pytest.raises(TransCampError, match=r"image .*missing.png does not exist"):
        load_image(tmp_path / "missing.png")
    (tmp_path / "bad.jpg").write_bytes(b"garbage")
    with pytest.raises(TransCampError, match=r"image .*bad.jpg is unreadable"):
        load_image(tmp_path / "bad.jpg")


def _frame(path, t=(0.0, 0.0, 0.0)):
    return Frame("x", path, np.array([1.0, 0, 0, 0]), np.asarray(t, float), "", 0, "train")


def test_image_normalizer(tmp_path):
    norm = ImageNormalizer.for_backbone("resnet34")
    x = norm(np.full((4, 6, 3), 255, np.uint8))
    assert x.shape == (3, 4, 6) and x.dtype == torch.float32
    assert torch.allclose(x[:, 0, 0], torch.tensor([(1 - 0.485) / 0.229, (1 - 0.456) / 0.224, (1 - 0.406) / 0.225]))
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (50, 100, 150)
    img[:, 32:] = (150, 200, 250)
    cv2.imwrite(str(tmp_path / "a.png"), img[..., ::-1])
    fitted = ImageNormalizer().fit([_frame(tmp_path / "a.png")])
    assert np.allclose(fitted.mean * 255, [100, 150, 200], atol=0.5)
    assert np.allclose(fitted.std * 255, 50, atol=0.5)
    y = fitted(img)
    assert abs(float(y.mean())) < 1e-3
    assert ImageNormalizer.from_dict(fitted.to_dict()).to_dict() == fitted.to_dict()


def test_pose_normalizer_single_scale():
    t = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0], [2, 4, 0]], float)
    pn = PoseNormalizer.fit([_frame(None, x) for x in t])
    assert np.allclose(pn.mean, [1, 2, 0]) and np.isclose(pn.scale, np.sqrt(5))
    tn = pn.normalize(t)
    assert np.isclose(np.sqrt((tn**2).sum(1).mean()), 1.0)
    # one scalar scale: directions between cameras are unchanged
    d, dn = t[3] - t[0], tn[3] - tn[0]
    assert np.allclose(d / np.linalg.norm(d), dn / np.linalg.norm(dn))
    back = PoseNormalizer.from_dict(pn.to_dict())
    assert np.allclose(back.denormalize(torch.tensor(tn)).numpy(), t)
    q, _ = pn.normalize_pose(np.array([-0.5, 0.5, 0.5, 0.5]), t[0])
    assert q[0] > 0
    assert PoseNormalizer.fit(np.zeros((2, 3))).scale == 1.0
    with pytest.raises(TransCampError, match="at least one training frame"):
        PoseNormalizer.fit([])


def test_photometric_augment_is_colour_only():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (32, 40, 3), dtype=np.uint8)
    img[:, 20:] = 230  # an edge at column 20
    aug = PhotometricAugment(0.4, 0.4, 0.4, 0.1)
    a = aug(img, np.random.default_rng(1))
    b = aug(img, np.random.default_rng(1))
    assert a.shape == img.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, img)
    # geometry kept: the flat region stays flat and the edge stays at column 20
    assert a[:, 21:].std(axis=(0, 1)).max() < 1.0
    grad = np.abs(np.diff(a.astype(float).mean(2), axis=1)).mean(0)
    assert np.abs(a[:, 20:].astype(int) - a[0, 20]).max() <= 1 and grad[19] >= grad[20:].max()
    assert np.array_equal(PhotometricAugment(0, 0, 0, 0)(img, np.random.default_rng(2)), img)


def test_crop_augmentation_zooms_into_the_same_view():
    img = np.zeros((60, 80, 3), np.uint8)
    img[20:40, 30:50] = 200  # a bright square in the middle
    plain = augmented_copy(img, "f", 1, seed=0)
    cropped = augmented_copy(img, "f", 1, seed=0, crop=0.3)
    assert cropped.shape == img.shape and np.array_equal(cropped, augmented_copy(img, "f", 1, seed=0, crop=0.3))
    # the colour jitter is the one of the plain copy; the crop enlarges the square
    assert np.array_equal(plain, augmented_copy(img, "f", 1, seed=0, crop=0.0))
    assert (cropped > 100).sum() > (plain > 100).sum()
    # crops get their own feature caches; crop 0 keeps the folders of earlier versions
    assert cache_key("b", "imagenet", 256, 1, 0) == "b-imagenet-s256-aug1-seed0"
    assert cache_key("b", "imagenet", 256, 1, 0, 0.1) == "b-imagenet-s256-aug1-seed0-crop0.1"


def test_runs_written_before_augment_crop_load_without_it():
    """A run's config.yaml is read as written: one from before ``backbone.augment_crop`` means no crop."""
    from transcamp.config import load_config
    from transcamp.data import image_source

    cfg = load_config("synth", ["data.root=/x", "backbone.freeze=partial", "backbone.augment_crop=0.2"])
    assert image_source(cfg).crop == 0.2
    del cfg["backbone"]["augment_crop"]
    assert image_source(cfg).crop == 0.0
