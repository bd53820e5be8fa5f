"""LLFF reader: the real bird capture (poses_bounds.npy + the COLMAP model it came from) and bad hwf."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tests.datasets.test_colmap import reprojection_errors
from transcamp import poses
from transcamp.datasets import colmap, load_dataset
from transcamp.datasets.common import DatasetWarning
from transcamp.errors import TransCampError


def test_bird_reads_with_per_image_intrinsics(shared_data, tmp_path):
    """poses_bounds.npy repeats the first camera's focal length (905.9 px) for all 184 images while the
    COLMAP model has one camera per image (793-1037 px): K comes from the model, and COLMAP's points
    project where they were seen (with hwf alone: several pixels off)."""
    root = shared_data / "bird"
    ds = load_dataset("llff", root)
    assert len(ds.frames) == 184 and len(load_dataset("llff", root, split_every=8).split("test")) == 23
    colmap_ds = {f.name: f for f in load_dataset("colmap", root).frames}
    for f in ds.frames:
        g = colmap_ds[f.name]
        assert np.allclose(f.K, g.K) and np.allclose(f.t, g.t) and float(poses.quat_angle(f.q, g.q)) < 1e-9
    assert np.ptp([f.K[0, 0] for f in ds.frames]) > 100
    assert np.median(reprojection_errors(ds, root / "sparse" / "0")) < 1.5
    for p in ("images", "poses_bounds.npy"):  # without the model: K from hwf, for every image
        (tmp_path / p).symlink_to(root / p)
    hwf_only = load_dataset("llff", tmp_path)
    assert all(np.allclose(f.K, [[905.89268806, 0, 272], [0, 905.89268806, 480], [0, 0, 1]]) for f in hwf_only.frames)
    assert np.median(reprojection_errors(hwf_only, root / "sparse" / "0")) > 2


def test_bad_hwf_and_images(shared_data, tmp_path):
    (tmp_path / "images").symlink_to(shared_data / "bird" / "images")
    rows = np.load(shared_data / "bird" / "poses_bounds.npy")
    for col, value, match in [(4, 0.0, r"row 3: hwf = 0 544 905.893: height, width and focal length must be positive"),
                              (14, -1.0, r"row 3: hwf = 960 544 -1"),
                              (15, np.nan, r"row 3 has non-finite values")]:
        bad = rows.copy()
        bad[3, col] = value
        np.save(tmp_path / "poses_bounds.npy", bad)
        with pytest.raises(TransCampError, match=r"poses_bounds.npy: " + match):
            load_dataset("llff", tmp_path)
    bad = rows.copy()
    bad[:, [4, 9]] = bad[:, [9, 4]]  # hwf of 544x960 images read as 960x544
    np.save(tmp_path / "poses_bounds.npy", bad)
    with pytest.raises(TransCampError, match=r"row 0: the intrinsics are for 960x544 images but .*001.jpg is 544x960"):
        load_dataset("llff", tmp_path)
    np.save(tmp_path / "poses_bounds.npy", rows.astype(bool))
    with pytest.raises(TransCampError, match=r"poses_bounds.npy: expected real numbers, found dtype bool"):
        load_dataset("llff", tmp_path)
    (tmp_path / "poses_bounds.npy").write_bytes((shared_data / "bird" / "poses_bounds.npy").read_bytes()[:1000])
    with pytest.raises(TransCampError, match=r"llff: cannot read .*poses_bounds.npy"):
        load_dataset("llff", tmp_path)


def test_images_missing_from_the_model(shared_data, tmp_path):
    root = shared_data / "bird"
    for p in ("images", "poses_bounds.npy"):
        (tmp_path / p).symlink_to(root / p)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    text = tmp_path / "text"
    cams, imgs, _ = colmap.read_model(root / "sparse" / "0", ".bin", points=False)
    imgs = {k: v for k, v in imgs.items() if v.name != "002.jpg"}
    colmap.write_model(text, cams, imgs)
    for n in ("cameras.txt", "images.txt"):
        shutil.copy(text / n, tmp_path / "sparse" / "0" / n)
    with pytest.warns(DatasetWarning, match=r"images not in the COLMAP model \(K from hwf\): 1 \(images/002.jpg\)"):
        ds = load_dataset("llff", tmp_path)
    assert np.isclose(ds.frames[1].K[0, 0], 905.89268806) and not np.isclose(ds.frames[2].K[0, 0], 905.89268806)
