"""NeRF ``transforms.json`` captures (instant-ngp, nerfstudio, NeRF-synthetic).

Pose convention: ``transform_matrix`` is a 4x4 **camera-to-world** matrix in OpenGL camera axes
(x right, y up, z back); the reader flips the camera's y and z axes to OpenCV's (x right,
y down, z forward). Intrinsics: ``fl_x, fl_y, cx, cy`` (top level or per frame), else
``camera_angle_x`` (focal = w / (2 tan(angle/2))) with the principal point at the centre. They are
for images of ``w`` x ``h`` (default: the image's size) and are scaled to the image on disk
(nerfstudio's downscaled ``images_4`` keep the full-resolution ``w, h``). Distortion: OpenCV's
``k1, k2, p1, p2`` (and ``k3`` when given) of the ``OPENCV`` model (the default); fisheye and
equirectangular cameras get K = None with a counted warning. ``file_path`` may use backslashes and
may omit the extension (NeRF-synthetic: ``./train/r_0`` -> ``.png``); a path that leaves the folder
is an error, and so is an image listed twice. Units are the capture's (SfM scene units). One file
``transforms.json`` is one unordered-or-sequential set without an official split (frames sorted by
path, every-4th is test as for ``fox``); ``transforms_train.json`` + ``transforms_test.json`` give
the official split of NeRF-synthetic scenes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 4
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
UNSUPPORTED_MODELS = ("OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE")


def gl_to_cv(c2w_gl: np.ndarray) -> np.ndarray:
    """OpenGL-axes camera-to-world -> OpenCV-axes camera-to-world (same centre)."""
    M = np.array(c2w_gl, dtype=np.float64)
    M[:3, :3] = M[:3, :3] @ common.GL_TO_CV
    return M


def _load_json(path: Path) -> dict:
    text = common.read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TransCampError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    except RecursionError:
        raise TransCampError(f"{path}: JSON nested too deeply") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise TransCampError(f"{path}: expected an object with a non-empty 'frames' list")
    return data


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(meta: dict, key: str, source: str, default: float | None = None) -> float | None:
    """``meta[key]`` as a float (a JSON number), ``default`` when absent; anything else is an error."""
    if key not in meta:
        return default
    v = meta[key]
    if not _is_number(v) or not math.isfinite(float(v)):
        raise TransCampError(f"{source}: '{key}' must be a finite number, found {v!r}")
    return float(v)


def _matrix(value, source: str) -> np.ndarray:
    """A 4x4 JSON array of numbers; anything else (strings, booleans, other shapes) is an error."""
    if not (isinstance(value, list) and len(value) == 4
            and all(isinstance(r, list) and len(r) == 4 and all(_is_number(x) for x in r) for r in value)):
        found = f"a list of {len(value)}" if isinstance(value, list) else f"a {type(value).__name__}"
        raise TransCampError(f"{source}: transform_matrix must be a 4x4 array of numbers, found {found}")
    return np.array(value, dtype=np.float64)


def opencv_model(meta: dict, source: str) -> bool:
    """Whether the camera is OpenCV's pinhole + ``k1, k2, p1, p2[, k3]`` (not fisheye, equirectangular or
    with a ``k4``); an unknown ``camera_model`` is an error."""
    model = meta.get("camera_model", "OPENCV")
    if meta.get("is_fisheye") is True or (isinstance(model, str) and model.upper() in UNSUPPORTED_MODELS):
        return False
    if not isinstance(model, str) or model.upper() not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise TransCampError(f"{source}: unknown camera_model {model!r} (expected OPENCV, PINHOLE, OPENCV_FISHEYE "
                             "or EQUIRECTANGULAR)")
    return _number(meta, "k4", source, 0.0) == 0.0


def camera(meta: dict, size: tuple[int, int], source: str,
           image: Path | str = "the image") -> tuple[np.ndarray | None, np.ndarray | None]:
    """(K of the image on disk of ``size``, OpenCV distortion or None) from transforms.json keys of an
    :func:`opencv_model` camera; ``(None, None)`` without a focal length."""
    w = _number(meta, "w", source)
    h = _number(meta, "h", source)
    # the size the intrinsics are for: as stated, a missing side from the image's aspect ratio
    if w is None and h is None:
        w, h = float(size[0]), float(size[1])
    elif w is None:
        w = h * size[0] / size[1]
    elif h is None:
        h = w * size[1] / size[0]
    fx = _number(meta, "fl_x", source)
    if fx is None:
        angle = _number(meta, "camera_angle_x", source)
        if angle is None:
            return None, None
        if not 0 < angle < math.pi:
            raise TransCampError(f"{source}: camera_angle_x {angle:g} is not an angle in (0, pi) radians")
        fx = 0.5 * w / math.tan(0.5 * angle)
    fy = _number(meta, "fl_y", source, fx)
    K = common.pinhole(fx, fy, _number(meta, "cx", source, w / 2), _number(meta, "cy", source, h / 2))
    K = common.scale_intrinsics(common.check_intrinsics(K, source), (w, h), size, source, image)
    coeffs = [_number(meta, k, source, 0.0) for k in DISTORTION_KEYS]
    dist = np.array(coeffs if coeffs[4] != 0.0 else coeffs[:4]) if any(coeffs) else None
    return K, dist


def _resolve(folder: Path, file_path: str, source: str) -> tuple[Path, str]:
    """(image path, name); a path without extension gets the existing ``.png``/``.jpg`` (else ``.png``)."""
    image, name = common.inside_root(folder, file_path, source)
    if image.suffix.lower() not in (".png", ".jpg", ".jpeg", ".exr") and not image.exists():
        ext = next((e for e in (".png", ".jpg") if image.with_name(image.name + e).exists()), ".png")
        return image.with_name(image.name + ext), name + ext
    return image, name


def read_transforms(path: Path, folder: Path, split: str, skip_unreadable: bool, skipped: list[str],
                    unsupported: list[str] | None = None, listed: dict[str, str] | None = None) -> list[Frame]:
    data = _load_json(path)
    listed = {} if listed is None else listed
    unsupported = [] if unsupported is None else unsupported
    frames = []
    for i, entry in enumerate(data["frames"]):
        source = f"{path}: frames[{i}]"
        if not isinstance(entry, dict):
            raise TransCampError(f"{source} is a {type(entry).__name__}, expected an object with "
                                 "'file_path' and 'transform_matrix'")
        if "file_path" not in entry or "transform_matrix" not in entry:
            raise TransCampError(f"{source} lacks 'file_path' or 'transform_matrix'")
        if not isinstance(entry["file_path"], str):
            raise TransCampError(f"{source}: file_path must be a string, found {entry['file_path']!r}")
        image, name = _resolve(folder, entry["file_path"], source)
        if name in listed:
            raise TransCampError(f"{source}: image {name} is listed twice (also in {listed[name]})")
        listed[name] = source
        M = _matrix(entry["transform_matrix"], source)
        if not np.isfinite(M).all():
            raise TransCampError(f"{source}: pose has non-finite values ({entry['file_path']})")
        try:
            q, t = common.c2w_to_qt(gl_to_cv(M), path)
        except TransCampError as exc:
            raise TransCampError(f"{exc} (frames[{i}], {entry['file_path']})") from None
        size = common.check_image(image, skip_unreadable, skipped, name, context=source)
        if size is None:
            continue
        meta = {**data, **entry}
        K = dist = None
        if opencv_model(meta, source):
            K, dist = camera(meta, size, source, image)
        else:
            unsupported.append(name)
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence="", index=0, split=split, K=K,
                            distortion=dist))
    return frames


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = Path(root) / scene if scene else Path(root)
    skipped: list[str] = []
    unsupported: list[str] = []
    listed: dict[str, str] = {}
    if (folder / "transforms.json").exists():
        frames = read_transforms(folder / "transforms.json", folder, "", skip_unreadable, skipped, unsupported)
    elif (folder / "transforms_train.json").exists() and (folder / "transforms_test.json").exists():
        frames = []
        for split in ("train", "test"):
            frames += read_transforms(folder / f"transforms_{split}.json", folder, split if official_split else "",
                                      skip_unreadable, skipped, unsupported, listed)
    else:
        raise TransCampError(f"nerf: no transforms.json (or transforms_train/test.json) in {folder}")
    frames.sort(key=lambda f: f.name)
    for i, f in enumerate(frames):
        f.index = i
    common.warn_left_out("unreadable images skipped", skipped, folder)
    common.warn_left_out("frames of a fisheye or equirectangular camera (K is None)", unsupported, folder)
    return Dataset(format="nerf", root=folder, scene=scene, units="scene units", frames=frames, skipped=skipped)
