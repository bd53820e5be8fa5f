"""KITTI odometry sequences.

Layouts: ``ROOT/poses.txt`` + ``ROOT/calib.txt`` + images in ``ROOT/image_0/`` (official
left grey camera; ``image_l/`` and ``image_2/`` are accepted too), or the official tree
``ROOT/sequences/SCENE/{calib.txt,image_0/,times.txt}`` with ``ROOT/poses/SCENE.txt``.
Pose convention: one row-major 3x4 **camera-to-world** matrix per line of the left grey camera
(camera 0; OpenCV axes, metres; first pose = identity). Intrinsics: ``P0`` of ``calib.txt``
(``P0: ...`` or the first bare line of 12 numbers) for ``image_0``/``image_l``. For the left colour
camera ``image_2`` K is ``P2``'s and each pose is moved to camera 2's centre (``P2 = K [I | t]`` of
the rectified rig: the centre is ``-t`` in camera 0's axes, a few centimetres to the side). Line ``i`` of
the poses file is frame ``i``, the image ``%06d.png`` (as the devkit reads them): images are matched to
poses by the number in their name, and an image without a pose line, a pose line without its image or a
name that is not a frame number is an error naming the image (the official sequences hold every frame,
so a gap means a lost or an extra file, never a frame to skip). ``times.txt`` holds one timestamp
(seconds) per line. No official split: every 5th frame is test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transcamp import poses as poses_mod
from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 5
IMAGE_DIRS = ("image_0", "image_l", "image_2")
CAMERA_OF_DIR = {"image_0": 0, "image_l": 0, "image_2": 2}


def read_poses(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """c2w (q, t) per line of a KITTI poses file (errors name the line)."""
    lines = common.read_lines(path)
    out = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        values = common.parse_floats(line.split(), path, lineno, 12)
        try:
            out.append(common.c2w_to_qt(values.reshape(3, 4), path, lineno))
        except common.NonFinitePose as exc:
            raise TransCampError(str(exc)) from None
    if not out:
        raise TransCampError(f"{path}: no poses")
    return out


def read_projection(path: Path, camera: int = 0) -> tuple[np.ndarray, int]:
    """(3x4 ``P<camera>``, its line) of a calib.txt: the line ``P<camera>: ...``, or else the
    ``camera``-th bare line of 12 numbers."""
    bare = 0
    for lineno, line in enumerate(common.read_lines(path), 1):
        tokens = line.split()
        if not tokens:
            continue
        if tokens[0].endswith(":"):
            if tokens[0] != f"P{camera}:":
                continue
            tokens = tokens[1:]
        elif bare != camera:
            bare += 1
            continue
        P = common.parse_floats(tokens, path, lineno, 12).reshape(3, 4)
        if not np.isfinite(P).all():
            raise TransCampError(f"{path}:{lineno}: P{camera} has non-finite values")
        return P, lineno
    raise TransCampError(f"{path}: no P{camera} projection matrix")


def read_calib(path: Path, camera: int = 0) -> np.ndarray:
    """K of camera ``camera`` from a calib.txt (see :func:`read_projection`)."""
    P, lineno = read_projection(path, camera)
    K = common.check_intrinsics(P[:, :3], f"{path}:{lineno}")
    if abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 1e-9 or K[2, 2] != 1:
        raise TransCampError(f"{path}:{lineno}: the left 3x3 block of P{camera} is not a camera matrix K")
    return K.copy()


def camera_offset(path: Path, camera: int) -> np.ndarray:
    """Centre of camera ``camera`` in camera 0's axes (rectified rig: ``P = K [I | t]``, centre ``-t``)."""
    P, _ = read_projection(path, camera)
    return -np.linalg.solve(read_calib(path, camera), P[:, 3])


def read_times(path: Path) -> list[float]:
    """One timestamp (seconds) per line of a times.txt."""
    out = []
    for lineno, line in enumerate(common.read_lines(path), 1):
        tokens = line.split()
        if not tokens:
            continue
        value = float(common.parse_floats(tokens, path, lineno, 1)[0])
        if not np.isfinite(value):
            raise TransCampError(f"{path}:{lineno}: the timestamp is not finite")
        out.append(value)
    return out


def frame_images(image_dir: Path, pose_file: Path, count: int) -> list[Path]:
    """The image of each pose line ``0 .. count-1`` of ``pose_file``: ``image_dir/%06d.png`` (or ``.jpg``),
    matched by the number in the name. Any other name, a second image of one frame, an image without a
    pose line or a pose line without an image is an error naming the image and both counts."""
    by_index: dict[int, Path] = {}
    for image in sorted(p for p in image_dir.iterdir() if p.suffix.lower() in (".png", ".jpg")):
        stem = image.stem
        if not (stem.isascii() and stem.isdigit()):
            raise TransCampError(f"kitti: {image} is not named by its frame number: the poses of {pose_file} "
                                 "are the images 000000.png, 000001.png, ... in line order")
        index = int(stem)
        if index in by_index:
            raise TransCampError(f"kitti: {image} and {by_index[index].name} are both frame {index}; keep one")
        by_index[index] = image
    extra = sorted(i for i in by_index if i >= count)
    lacking = [i for i in range(count) if i not in by_index]
    if extra or lacking:
        which = (f"{by_index[extra[0]]} has no pose line" if extra
                 else f"{image_dir / f'{lacking[0]:06d}.png'} is missing (pose line {lacking[0] + 1})")
        raise TransCampError(f"kitti: {which}: {pose_file} has {count} poses, {image_dir} has {len(by_index)} "
                             f"images ({len(lacking)} frame(s) without an image, {len(extra)} image(s) past the "
                             "last pose); the poses are the images 000000.png, 000001.png, ... in line order")
    return [by_index[i] for i in range(count)]


def _layout(root: Path, scene: str | None) -> tuple[Path, Path, Path]:
    """(poses file, calib file, sequence folder)."""
    if scene:
        seq = root / "sequences" / scene
        return root / "poses" / f"{scene}.txt", seq / "calib.txt", seq
    return root / "poses.txt", root / "calib.txt", root


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    root = Path(root)
    pose_file, calib_file, seq_dir = _layout(root, scene)
    for path in (pose_file, calib_file):
        if not path.exists():
            raise TransCampError(f"kitti: {path} is missing")
    image_dir = next((seq_dir / d for d in IMAGE_DIRS if (seq_dir / d).is_dir()), None)
    if image_dir is None:
        raise TransCampError(f"kitti: no image folder ({', '.join(IMAGE_DIRS)}) in {seq_dir}")
    poses = read_poses(pose_file)
    images = frame_images(image_dir, pose_file, len(poses))
    times = None
    if (seq_dir / "times.txt").exists():
        times = read_times(seq_dir / "times.txt")
        if len(times) != len(poses):
            raise TransCampError(f"kitti: {seq_dir / 'times.txt'} has {len(times)} entries, expected {len(poses)}")
    camera = CAMERA_OF_DIR[image_dir.name]
    K = read_calib(calib_file, camera)
    if camera != 0:  # poses are camera 0's: move each to this camera's centre
        offset = camera_offset(calib_file, camera)
        poses = [(q, t + poses_mod.quat_to_matrix(q) @ offset) for q, t in poses]
    sequence = scene or ""
    frames: list[Frame] = []
    skipped: list[str] = []
    for i, (image, (q, t)) in enumerate(zip(images, poses)):
        name = image.relative_to(seq_dir).as_posix()
        if not common.check_image(image, skip_unreadable, skipped, name):
            continue
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence=sequence, index=i, split="",
                            K=K.copy(), timestamp=times[i] if times else None))
    common.warn_left_out("unreadable images skipped", skipped, seq_dir)
    return Dataset(format="kitti", root=seq_dir, scene=scene, units="m", frames=frames, skipped=skipped)
