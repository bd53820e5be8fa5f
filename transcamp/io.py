"""Files on disk: atomic writes of every kind, and the one image reader.

Every file the package writes goes to a temporary name in the same folder and is renamed with
``os.replace``, so a file that exists is complete and an interrupted command leaves no half file.

:func:`read_rgb` and :func:`read_gray` are the only image decoders: the CNN (``preprocess``) and
the local features (``graph.features``) see the same pixels, RobotCar's raw Bayer images are
demosaiced for both, and an image cut short on disk is refused with its name instead of being
decoded half grey.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from transcamp.errors import TransCampError

# RobotCar's stereo cameras write raw Bayer PNGs under ``stereo/<camera>/<timestamp>.png``.
BAYER_CODE = cv2.COLOR_BayerGR2RGB
BAYER_CAMERA_FOLDERS = ("centre", "left", "right")


# --------------------------------------------------------------------------- atomic writes


def write_atomic_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (never a half file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_atomic_text(path: str | Path, text: str) -> Path:
    return write_atomic_bytes(path, text.encode("utf-8"))


def write_atomic_json(path: str | Path, obj: Any, indent: int | None = 2, sort_keys: bool = False) -> Path:
    return write_atomic_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")


def write_atomic_npz(path: str | Path, **arrays) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_atomic_bytes(path, buf.getvalue())


def write_atomic_npy(path: str | Path, array: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return write_atomic_bytes(path, buf.getvalue())


def write_atomic_torch(path: str | Path, obj: Any) -> Path:
    """``torch.save`` of ``obj`` (tensors and plain data only, see ``runs``) written atomically."""
    import torch  # (on use: readers and `transcamp localize`'s early features must not wait for torch)

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_atomic_bytes(path, buf.getvalue())


def check_output_file(path: str | Path, option: str) -> Path:
    """An output that must be a file: refuse an existing folder before any work is done."""
    path = Path(path)
    if path.is_dir():
        raise TransCampError(f"{option} {path}: is a folder, expected a file name")
    return path


def check_output_dir(path: str | Path, option: str) -> Path:
    """An output that must be a folder: refuse an existing file before any work is done."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TransCampError(f"{option} {path}: is a file, expected a folder")
    return path


# --------------------------------------------------------------------------- images


def is_bayer_path(path: str | Path) -> bool:
    """Whether ``path`` is a raw RobotCar stereo image (``.../stereo/<camera>/<timestamp>.png``)."""
    path = Path(path)
    return (path.parent.name in BAYER_CAMERA_FOLDERS and path.parent.parent.name == "stereo"
            and path.stem.isdigit())


def demosaic(raw: np.ndarray) -> np.ndarray:
    """Raw Bayer image (HxW uint8) -> HxWx3 RGB uint8."""
    return cv2.cvtColor(np.ascontiguousarray(raw), BAYER_CODE)


def _truncated(data: np.ndarray) -> str | None:
    """Why an encoded JPEG or PNG is cut short, or None (other formats are not checked)."""
    head = data[:8].tobytes()
    tail = data[-64:].tobytes().rstrip(b"\x00\r\n ")
    if head[:3] == b"\xff\xd8\xff" and not tail.endswith(b"\xff\xd9"):
        return "the JPEG data ends before its end-of-image marker (file cut short?)"
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail[-12:]:
        return "the PNG data has no IEND chunk (file cut short?)"
    return None


def truncation(path: str | Path) -> str | None:
    """Why the JPEG or PNG file ``path`` is cut short, or None; reads only its first and last bytes."""
    with open(path, "rb") as fh:
        head = fh.read(8)
        end = fh.seek(0, os.SEEK_END)
        fh.seek(max(end - 64, len(head)))
        tail = fh.read()
    return _truncated(np.frombuffer(head + tail, dtype=np.uint8)) if head else None


def _decode(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file (uint8; as stored, or grey with ``IMREAD_GRAYSCALE``); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise TransCampError(f"image {path} does not exist")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise TransCampError(f"image {path}: cannot read it ({exc})") from exc
    if data.size:
        why = _truncated(data)
        if why:
            raise TransCampError(f"image {path} is unreadable: {why}")
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise TransCampError(f"image {path} is unreadable (not a decodable image file)")
    if image.dtype != np.uint8:
        image = (image / (np.iinfo(image.dtype).max / 255.0)).round().astype(np.uint8)
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """Full-resolution HxWx3 uint8 RGB; grey images replicated, RobotCar Bayer images demosaiced."""
    image = _decode(path)
    if image.ndim == 2:
        return demosaic(image) if is_bayer_path(path) else np.repeat(image[:, :, None], 3, 2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_gray(path: str | Path) -> np.ndarray:
    """Full-resolution HxW uint8 grey; RobotCar Bayer images are demosaiced first, as in :func:`read_rgb`."""
    if is_bayer_path(path):
        return cv2.cvtColor(demosaic(_decode(path)), cv2.COLOR_RGB2GRAY)
    return _decode(path, cv2.IMREAD_GRAYSCALE)


# --------------------------------------------------------------------------- cache folders


def dataset_cache_dir(cache_root: str | Path, frames) -> Path:
    """The cache folder of the dataset ``frames`` come from (frame names are only unique per dataset).

    Named after the dataset root (each image path minus its frame name) and a hash of it.
    """
    roots = set()
    for f in frames:
        image = str(Path(f.image).resolve())
        roots.add(image[: -len(f.name)] if image.endswith(f.name) else str(Path(image).parent))
    first = sorted(roots)[0].rstrip("/\\")
    digest = hashlib.sha1("\n".join(sorted(roots)).encode()).hexdigest()[:10]
    return Path(cache_root) / f"{Path(first).name or 'data'}-{digest}"
