"""Parsing helpers shared by the readers: numbers with file/line errors, pose checks, images."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from transcamp import poses
from transcamp.errors import TransCampError

# OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward): flip y and z.
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


class DatasetWarning(UserWarning):
    """Frames or images a reader left out (counted in the warning and in the Dataset)."""


class NonFinitePose(TransCampError):
    """A pose with inf/nan values; readers of per-frame pose files drop such frames."""


def where(path: Path, line: int | None = None) -> str:
    return f"{path}:{line}" if line is not None else f"{path}"


def read_lines(path: Path, what: str = "") -> list[str]:
    """The lines of a text file; an unreadable or missing file is one clear error naming it."""
    try:
        return path.read_text().splitlines()
    except OSError as exc:
        raise TransCampError(f"cannot read {what + ' ' if what else ''}{path}: {exc.strerror or exc}") from None


def parse_floats(tokens: list[str], path: Path, line: int | None, count: int | None = None) -> np.ndarray:
    """Tokens -> float64 array; wrong count or non-numbers raise naming ``path:line``."""
    if count is not None and len(tokens) != count:
        raise TransCampError(f"{where(path, line)}: expected {count} numbers, found {len(tokens)}")
    try:
        values = np.array([float(x) for x in tokens], dtype=np.float64)
    except ValueError as exc:
        raise TransCampError(f"{where(path, line)}: not a number ({exc})") from None
    return values


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """A whitespace-separated ``rows x cols`` matrix file (blank lines ignored)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise TransCampError(f"cannot read {path}: {exc.strerror or exc}") from None
    lines = [(i, ln.split()) for i, ln in enumerate(text.splitlines(), 1) if ln.strip()]
    if len(lines) != rows:
        raise TransCampError(f"{path}: expected a {rows}x{cols} matrix, found {len(lines)} non-empty lines")
    return np.stack([parse_floats(tok, path, i, cols) for i, tok in lines])


def c2w_to_qt(M: np.ndarray, path: Path, line: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world 3x4/4x4 matrix -> (q w-first w>=0, t), after validity checks.

    Non-finite values raise :class:`NonFinitePose`; a block that is not close to a rotation
    raises :class:`TransCampError`. Slight drift (file rounding) is removed by SVD projection.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape not in ((3, 4), (4, 4)):
        raise TransCampError(f"{where(path, line)}: expected a 3x4 or 4x4 pose, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise NonFinitePose(f"{where(path, line)}: pose has non-finite values")
    R = M[:3, :3]
    if not bool(poses.is_rotation(R, tol=2e-2)):
        raise TransCampError(f"{where(path, line)}: the 3x3 block is not a rotation matrix")
    q = poses.matrix_to_quat(poses.orthonormalize(R))
    return q, M[:3, 3].copy()


def w2c_quat_to_qt(q_w2c: np.ndarray, t_w2c: np.ndarray | None = None, center: np.ndarray | None = None,
                   path: Path | None = None, line: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera quaternion (+ translation ``x_cam = R x_w + t``, or the centre) -> c2w (q, t)."""
    values = np.concatenate([q_w2c, t_w2c if t_w2c is not None else center])
    if not np.isfinite(values).all():
        raise TransCampError(f"{where(path, line)}: pose has non-finite values")
    norm = float(np.linalg.norm(q_w2c))
    if not 0.9 < norm < 1.1:
        raise TransCampError(f"{where(path, line)}: quaternion norm {norm:.3f} is not close to 1")
    if t_w2c is not None:
        pose = poses.Pose.from_world_to_camera(np.asarray(q_w2c, float), np.asarray(t_w2c, float))
        q, t = pose.numpy()
        return q, t
    q_c2w = poses.quat_canonical(poses.quat_inverse(poses.quat_normalize(np.asarray(q_w2c, float))))
    return q_c2w, np.asarray(center, dtype=np.float64).copy()


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the image header, or None when missing/unreadable."""
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError, ValueError):
        return None


def check_image(path: Path, skip_unreadable: bool, skipped: list[str], name: str | None = None,
                context: str = "") -> bool:
    """True when the image header reads; else raise, or record it in ``skipped`` when allowed."""
    if image_size(path) is not None:
        return True
    reason = "missing" if not path.exists() else "unreadable"
    if not skip_unreadable:
        hint = f" (listed in {context})" if context else ""
        raise TransCampError(f"image {path} is {reason}{hint}; pass --skip-unreadable to skip such images")
    skipped.append(name or str(path))
    return False


def first_existing(candidates: list[Path]) -> Path:
    """The first candidate that exists, else the first one (reported as missing when checked)."""
    return next((c for c in candidates if c.exists()), candidates[0])


def read_matrix_pose(pose_path: Path, image: Path, name: str, skip_unreadable: bool, skipped: list[str],
                     dropped: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """``(q, t)`` of a 4x4 camera-to-world pose file (7Scenes, ScanNet) whose image is ``image``.

    None when the frame is left out: a non-finite pose is recorded in ``dropped``, an unreadable
    image in ``skipped`` (or raises, see :func:`check_image`).
    """
    try:
        q, t = c2w_to_qt(read_matrix(pose_path, 4, 4), pose_path)
    except NonFinitePose:
        dropped.append(name)
        return None
    if not check_image(image, skip_unreadable, skipped, name, context=str(pose_path)):
        return None
    return q, t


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
