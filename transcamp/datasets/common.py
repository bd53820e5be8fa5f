"""Parsing helpers shared by the readers: text and numbers with file/line errors, pose checks,
paths kept inside the dataset root, images (readable, not cut short, their size) and intrinsics."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
from PIL import Image

from transcamp import poses
from transcamp.errors import TransCampError
from transcamp.io import truncation

# OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward): flip y and z.
GL_TO_CV = np.diag([1.0, -1.0, -1.0])
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")  # in a text file: a corrupt or binary file


class DatasetWarning(UserWarning):
    """Frames or images a reader left out (counted in the warning and in the Dataset)."""


class NonFinitePose(TransCampError):
    """A pose with inf/nan values; readers of per-frame pose files drop such frames."""


def where(path: Path, line: int | None = None) -> str:
    return f"{path}:{line}" if line is not None else f"{path}"


def read_text(path: Path, what: str = "") -> str:
    """A UTF-8 text file (a byte-order mark is allowed); a missing, unreadable or non-UTF-8 file, or
    one holding control characters (binary or corrupt), is one clear error naming it and the line."""
    label = f"{what} {path}" if what else f"{path}"
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TransCampError(f"cannot read {label}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        hint = " (UTF-16? save it as UTF-8)" if data[:2] in (b"\xff\xfe", b"\xfe\xff") or b"\0" in data[:64] else ""
        raise TransCampError(f"{path}:{line}: not UTF-8 text (byte {exc.start}){hint}") from None
    bad = _CONTROL.search(text)
    if bad:
        line = text.count("\n", 0, bad.start()) + 1
        hint = " (UTF-16? save it as UTF-8)" if bad.group() == "\0" else ""
        raise TransCampError(f"{path}:{line}: control character {bad.group()!r} in a text file{hint}")
    return text


def read_lines(path: Path, what: str = "") -> list[str]:
    """The lines of a UTF-8 text file (see :func:`read_text`), split at ``\\n`` (and ``\\r\\n``) only,
    so that line numbers are an editor's (``str.splitlines`` also splits at form feeds and others)."""
    lines = read_text(path, what).split("\n")
    if lines[-1] == "":
        lines.pop()
    lines = [ln.removesuffix("\r") for ln in lines]
    for i, ln in enumerate(lines, 1):
        if "\r" in ln:
            raise TransCampError(f"{path}:{i}: a carriage return inside a line (old Mac line ends?)")
    return lines


def parse_floats(tokens: list[str], path: Path, line: int | None, count: int | None = None) -> np.ndarray:
    """Tokens -> float64 array; wrong count or non-numbers raise naming ``path:line``.

    Plain decimal notation only (``inf``/``nan`` pass, for the callers to judge): Python's
    ``float`` would also take ``1_000`` and non-ASCII digits.
    """
    if count is not None and len(tokens) != count:
        raise TransCampError(f"{where(path, line)}: expected {count} numbers, found {len(tokens)}")
    try:
        for x in tokens:
            if "_" in x or not x.isascii():
                raise ValueError(f"could not convert string to float: {x!r}")
        values = np.array([float(x) for x in tokens], dtype=np.float64)
    except ValueError as exc:
        raise TransCampError(f"{where(path, line)}: not a number ({exc})") from None
    return values


def parse_int(token: str, path: Path, line: int | None, lo: int | None = None, hi: int | None = None) -> int:
    """A decimal integer token (optionally in ``[lo, hi)``); anything else raises naming ``path:line``."""
    if not (token.isascii() and token.lstrip("+-").isdigit() and len(token) - len(token.lstrip("+-")) <= 1):
        raise TransCampError(f"{where(path, line)}: expected an integer, found {token!r}")
    value = int(token)
    if (lo is not None and value < lo) or (hi is not None and value >= hi):
        raise TransCampError(f"{where(path, line)}: {value} is out of range [{lo}, {hi})")
    return value


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """A whitespace-separated ``rows x cols`` matrix file (blank lines ignored)."""
    lines = [(i, ln.split()) for i, ln in enumerate(read_lines(path), 1) if ln.strip()]
    if len(lines) != rows:
        raise TransCampError(f"{path}: expected a {rows}x{cols} matrix, found {len(lines)} non-empty lines")
    return np.stack([parse_floats(tok, path, i, cols) for i, tok in lines])


def c2w_to_qt(M: np.ndarray, path: Path, line: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world 3x4/4x4 matrix -> (q w-first w>=0, t), after validity checks.

    Non-finite values raise :class:`NonFinitePose`; a 4x4 whose bottom row is not ``0 0 0 1``
    (e.g. a transposed matrix) or a block that is not close to a rotation raise
    :class:`TransCampError`. Slight drift (file rounding) is removed by SVD projection.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape not in ((3, 4), (4, 4)):
        raise TransCampError(f"{where(path, line)}: expected a 3x4 or 4x4 pose, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise NonFinitePose(f"{where(path, line)}: pose has non-finite values")
    if M.shape == (4, 4) and np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        transposed = not M[:3, 3].any() and M[3, 3] == 1
        hint = " (transposed? the translation belongs in the last column)" if transposed else ""
        raise TransCampError(f"{where(path, line)}: the bottom row of a 4x4 pose must be 0 0 0 1, found "
                             f"{' '.join(f'{v:g}' for v in M[3])}{hint}")
    R = M[:3, :3]
    if np.abs(R).max() > 1.5 or not bool(poses.is_rotation(R, tol=2e-2)):
        raise TransCampError(f"{where(path, line)}: the 3x3 block is not a rotation matrix")
    q = poses.matrix_to_quat(poses.orthonormalize(R))
    return q, M[:3, 3].copy()


def w2c_quat_to_qt(q_w2c: np.ndarray, t_w2c: np.ndarray | None = None, center: np.ndarray | None = None,
                   path: Path | None = None, line: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera quaternion (+ translation ``x_cam = R x_w + t``, or the centre) -> c2w (q, t)."""
    values = np.concatenate([q_w2c, t_w2c if t_w2c is not None else center])
    if not np.isfinite(values).all():
        raise TransCampError(f"{where(path, line)}: pose has non-finite values")
    norm = float(np.linalg.norm(q_w2c)) if np.abs(q_w2c).max() < 2 else np.inf
    if not 0.9 < norm < 1.1:
        raise TransCampError(f"{where(path, line)}: quaternion norm {norm:.3f} is not close to 1")
    q_c2w = poses.quat_inverse(poses.quat_normalize(np.asarray(q_w2c, float)))
    if t_w2c is not None:  # the centre -R^T t (as Pose.from_world_to_camera, in numpy)
        return poses.quat_canonical(q_c2w), -poses.quat_to_matrix(q_c2w) @ np.asarray(t_w2c, float)
    return poses.quat_canonical(q_c2w), np.asarray(center, dtype=np.float64).copy()


def inside_root(root: Path, rel: str, source: str, folder: str = "") -> tuple[Path, str]:
    """``(path, name)`` of a file a dataset file names: ``rel`` (backslashes allowed) resolved against
    ``root / folder``, and its path relative to ``root``. An absolute path or ``..`` that leaves
    ``root`` is refused naming ``source`` (``file:line``). The check is on the path as written:
    symbolic links inside the root (e.g. an image folder linked elsewhere) are followed as usual.
    """
    rel = str(rel).replace("\\", "/")
    if not rel.strip() or "\0" in rel:
        raise TransCampError(f"{source}: invalid file path {rel!r}")
    base = os.path.abspath(root)
    full = os.path.normpath(os.path.join(base, folder, rel))
    if full == base or os.path.commonpath([base, full]) != base:
        raise TransCampError(f"{source}: the path {rel!r} leaves the dataset root {root}; "
                             "paths must stay inside it")
    return Path(full), Path(os.path.relpath(full, base)).as_posix()


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the image header, or None when missing/unreadable."""
    try:
        with Image.open(path) as im:
            return im.size
    except Exception:  # noqa: BLE001 - PIL raises assorted errors on corrupt headers; None means unreadable
        return None


def check_image(path: Path, skip_unreadable: bool, skipped: list[str], name: str | None = None,
                context: str = "") -> tuple[int, int] | None:
    """The image's (width, height) when its header reads and it is not cut short (cheap: header
    and last bytes); else raise, or record it in ``skipped`` and return None when allowed."""
    size = image_size(path)
    reason = None
    if size is None:
        reason = "missing" if not path.exists() else "unreadable"
    else:
        try:
            cut = truncation(path)
        except OSError as exc:
            cut = str(exc.strerror or exc)
        if cut:
            reason = f"unreadable: {cut}"
    if reason is None:
        return size
    if not skip_unreadable:
        hint = f" (listed in {context})" if context else ""
        raise TransCampError(f"image {path} is {reason}{hint}; pass --skip-unreadable to skip such images")
    skipped.append(name or str(path))
    return None


def pinhole(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_intrinsics(K: np.ndarray, source: str) -> np.ndarray:
    """``K`` when finite with positive focal lengths, else an error naming ``source``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise TransCampError(f"{source}: invalid intrinsics {np.round(K, 6).tolist()} "
                             "(need finite values and positive focal lengths)")
    return K


def scale_intrinsics(K: np.ndarray, stated: tuple[float, float], disk: tuple[int, int], source: str,
                     image: Path | str = "the image") -> np.ndarray:
    """``K`` of images of size ``stated`` (w, h) expressed for an image on disk of size ``disk``.

    ``fx, cx`` scale with the width ratio and ``fy, cy`` with the height ratio (image corners fixed,
    the convention of COLMAP and hloc). A size that is not a resize of ``stated`` (other aspect
    ratio: cropped or rotated) is an error naming ``source`` and the image.
    """
    sw, sh = float(stated[0]), float(stated[1])
    dw, dh = disk
    if not (np.isfinite([sw, sh]).all() and sw > 0 and sh > 0):
        raise TransCampError(f"{source}: invalid image size {sw:g}x{sh:g}")
    if (sw, sh) == (dw, dh):
        return np.array(K, dtype=np.float64)
    sx, sy = dw / sw, dh / sh
    if abs(sx / sy - 1) > 0.01 and abs(dw - sw * sy) > 1 and abs(dh - sh * sx) > 1:
        raise TransCampError(f"{source}: the intrinsics are for {sw:g}x{sh:g} images but {image} is {dw}x{dh}, "
                             "not a resize of that size (cropped or rotated?)")
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)


def first_existing(candidates: list[Path]) -> Path:
    """The first candidate that exists, else the first one (reported as missing when checked)."""
    return next((c for c in candidates if c.exists()), candidates[0])


def read_matrix_pose(pose_path: Path, image: Path, name: str, skip_unreadable: bool, skipped: list[str],
                     dropped: list[str]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]] | None:
    """``(q, t, image size)`` of a 4x4 camera-to-world pose file (7Scenes, ScanNet) whose image is ``image``.

    None when the frame is left out: a non-finite pose is recorded in ``dropped``, an unreadable
    image in ``skipped`` (or raises, see :func:`check_image`).
    """
    try:
        q, t = c2w_to_qt(read_matrix(pose_path, 4, 4), pose_path)
    except NonFinitePose:
        dropped.append(name)
        return None
    size = check_image(image, skip_unreadable, skipped, name, context=str(pose_path))
    if size is None:
        return None
    return q, t, size


def warn(message: str) -> None:
    """A :class:`DatasetWarning` pointing at the caller of ``load_dataset``."""
    warnings.warn(message, DatasetWarning, stacklevel=4)


def warn_left_out(what: str, names: list[str], root: Path) -> None:
    """One counted warning for the frames/images a reader left out."""
    if names:
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        warnings.warn(f"{root}: {what}: {len(names)} ({shown})", DatasetWarning, stacklevel=3)


def sorted_numeric(paths: list[Path]) -> list[Path]:
    """Paths sorted by the integer in their stem when there is one (0, 1, ..., 10), else by name."""
    def key(p: Path):
        digits = "".join(ch for ch in p.stem.split(".")[0] if ch.isdigit())
        return (int(digits) if digits else -1, p.name)
    return sorted(paths, key=key)
