"""LLFF captures (``poses_bounds.npy`` + ``images/``, e.g. the NeRF real forward-facing scenes).

``poses_bounds.npy`` is ``[N, 17]``: a row-major 3x5 matrix ``[R | t | hwf]`` then the near/far
depth bounds. Pose convention: ``[R | t]`` is **camera-to-world** with the camera axes in LLFF's
order ``[down, right, back]``; the reader reorders the columns to OpenCV's
``[right, down, forward] = [c1, c0, -c2]``. ``hwf`` = image height, width and focal length in
pixels of the full-resolution images (positive and finite, else an error naming the row). LLFF's
``imgs2poses.py`` writes the *first* COLMAP camera's ``hwf`` into every row, so when the COLMAP
model it was made from is in the folder (``sparse/0/``, as LLFF leaves it) K and distortion come
from that model per image (by name; :func:`colmap.intrinsics`); otherwise K is built from ``hwf``
(principal point at the centre, no distortion). Either way K is scaled to the size of each image
in ``images/`` (an image that is not a resize of the stated size is an error). Rows match the
sorted images of ``images/``. Units are the capture's (SfM scene units); no official split (every
4th frame is test).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transcamp.datasets import colmap, common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 4
IMAGE_EXTS = (".png", ".jpg", ".jpeg")


def llff_to_cv(pose3x4: np.ndarray) -> np.ndarray:
    """LLFF ``[down, right, back | t]`` -> OpenCV ``[right, down, forward | t]`` (3x4, c2w)."""
    R = pose3x4[:, :3]
    return np.concatenate([np.stack([R[:, 1], R[:, 0], -R[:, 2]], axis=1), pose3x4[:, 3:4]], axis=1)


def cv_to_llff(c2w_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`llff_to_cv` (for writing LLFF files)."""
    R = c2w_cv[:3, :3]
    return np.concatenate([np.stack([R[:, 1], R[:, 0], -R[:, 2]], axis=1), c2w_cv[:3, 3:4]], axis=1)


def _model_cameras(folder: Path) -> tuple[dict[str, colmap.Camera], Path] | None:
    """({image name: camera}, cameras file) of the COLMAP model next to poses_bounds.npy, or None."""
    model_folder = folder / "sparse" / "0"
    ext = next((e for e in (".bin", ".txt") if all((model_folder / f"{n}{e}").exists() for n in ("cameras", "images"))),
               None)
    if ext is None:
        return None
    cams, imgs, _ = colmap.read_model(model_folder, ext, points=False)
    return {im.name: cams[im.camera_id] for im in imgs.values() if im.camera_id in cams}, model_folder / f"cameras{ext}"


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = Path(root) / scene if scene else Path(root)
    path = folder / "poses_bounds.npy"
    try:
        arr = np.load(path)
    except FileNotFoundError:
        raise TransCampError(f"llff: {path} is missing") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt .npy header (ast.literal_eval) raises assorted errors
        raise TransCampError(f"llff: cannot read {path}: {type(exc).__name__}: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise TransCampError(f"{path}: expected an [N, 17] array, got shape {arr.shape}")
    image_dir = folder / "images"
    if not image_dir.is_dir():
        raise TransCampError(f"llff: {image_dir} is missing")
    images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if len(images) != len(arr):
        raise TransCampError(f"llff: {path} has {len(arr)} poses but {image_dir} has {len(images)} images")
    model = _model_cameras(folder)
    not_in_model: list[str] = []
    frames: list[Frame] = []
    skipped: list[str] = []
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise TransCampError(f"{path}: expected real numbers, found dtype {arr.dtype}")
    for i, (row, image) in enumerate(zip(arr.astype(np.float64), images)):
        m = row[:15].reshape(3, 5)
        source = f"{path}: row {i}"
        if not np.isfinite(row).all():
            raise TransCampError(f"{source} has non-finite values")
        q, t = common.c2w_to_qt(llff_to_cv(m[:, :4]), source)
        h, w, f = m[:, 4]
        if not (h > 0 and w > 0 and f > 0):
            raise TransCampError(f"{source}: hwf = {h:g} {w:g} {f:g}: height, width and focal length must be positive")
        name = f"images/{image.name}"
        size = common.check_image(image, skip_unreadable, skipped, name, context=source)
        if size is None:
            continue
        cam = model[0].get(image.name) if model is not None else None
        K = dist = None
        if cam is not None:
            K, dist = colmap.intrinsics(cam, size, model[1], image)
        elif model is not None:
            not_in_model.append(name)
        if K is None:
            K = common.scale_intrinsics(common.pinhole(f, f, w / 2, h / 2), (w, h), size, source, image)
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence="", index=i, split="", K=K,
                            distortion=dist))
    common.warn_left_out("unreadable images skipped", skipped, folder)
    common.warn_left_out("images not in the COLMAP model (K from hwf)", not_in_model, folder)
    return Dataset(format="llff", root=folder, scene=scene, units="scene units", frames=frames, skipped=skipped)
