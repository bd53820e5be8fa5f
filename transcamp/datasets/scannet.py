"""ScanNet exports (``reader.py --export_color_images --export_poses --export_intrinsics``).

Layout: ``SCENE/color/<i>.jpg``, ``SCENE/pose/<i>.txt`` and ``SCENE/intrinsic/intrinsic_color.txt``
(4x4; its 3x3 block is K of the colour camera). ``ROOT`` is one such scene folder, or holds
several (``--scene`` picks one). Pose convention: each pose file is a 4x4 **camera-to-world**
matrix of the colour camera (OpenCV axes, metres), used as is; ScanNet marks lost tracking with
``-inf`` poses: those frames are dropped with a counted warning. Intrinsics: ``intrinsic_color.txt``
is for the sensor's colour size, 1296x968 (:data:`COLOR_SIZE`; ``m_colorWidth``/``m_colorHeight`` of
the C++ exporter's ``_info.txt`` when present); K is scaled to the exported images (exports resized
to e.g. 640x480 are common). No distortion. Frames are ordered by the number in the file name; no
official split (every 5th frame is test).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 5
COLOR_SIZE = (1296, 968)  # ScanNet's colour camera; intrinsic_color.txt is for this size


def color_size(folder: Path) -> tuple[int, int]:
    """The size intrinsic_color.txt is for: from ``_info.txt`` (C++ SensReader) or :data:`COLOR_SIZE`."""
    info = folder / "_info.txt"
    if not info.exists():
        return COLOR_SIZE
    values = {}
    for lineno, line in enumerate(common.read_lines(info), 1):
        key, _, value = line.partition("=")
        if key.strip() in ("m_colorWidth", "m_colorHeight"):
            v = common.parse_floats(value.split(), info, lineno, 1)[0]
            if not (np.isfinite(v) and v > 0 and v == int(v)):
                raise TransCampError(f"{info}:{lineno}: {key.strip()} must be a positive integer")
            values[key.strip()] = int(v)
    if len(values) != 2:
        raise TransCampError(f"{info}: lacks m_colorWidth and m_colorHeight")
    return values["m_colorWidth"], values["m_colorHeight"]


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = Path(root) / scene if scene else Path(root)
    for sub in ("color", "pose"):
        if not (folder / sub).is_dir():
            raise TransCampError(f"scannet: {folder / sub} is missing (expected color/, pose/, intrinsic/)")
    intr = folder / "intrinsic" / "intrinsic_color.txt"
    K = common.check_intrinsics(common.read_matrix(intr, 4, 4)[:3, :3], str(intr)) if intr.exists() else None
    stated = color_size(folder) if K is not None else None
    frames: list[Frame] = []
    skipped: list[str] = []
    dropped: list[str] = []
    for pose_path in common.sorted_numeric(list((folder / "pose").glob("*.txt"))):
        stem = pose_path.stem
        image = common.first_existing([folder / "color" / f"{stem}{ext}" for ext in (".jpg", ".png")])
        name = f"color/{image.name}"
        pose = common.read_matrix_pose(pose_path, image, name, skip_unreadable, skipped, dropped)
        if pose is None:
            continue
        q, t, size = pose
        index = int(stem) if stem.isdigit() else len(frames)
        K_image = None if K is None else common.scale_intrinsics(
            K, stated, size, f"{intr} (for {stated[0]}x{stated[1]} colour images)", image)
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence=scene or folder.name, index=index,
                            split="", K=K_image))
    if not frames and not dropped and not skipped:
        raise TransCampError(f"scannet: no pose files in {folder / 'pose'}")
    common.warn_left_out("frames dropped for non-finite poses", dropped, folder)
    common.warn_left_out("unreadable images skipped", skipped, folder)
    return Dataset(format="scannet", root=folder, scene=scene, units="m", frames=frames,
                   skipped=skipped, dropped=dropped)
