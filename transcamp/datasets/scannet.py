"""ScanNet exports (``reader.py --export_color_images --export_poses --export_intrinsics``).

Layout: ``SCENE/color/<i>.jpg``, ``SCENE/pose/<i>.txt`` and ``SCENE/intrinsic/intrinsic_color.txt``
(4x4; its 3x3 block is K of the colour images). ``ROOT`` is one such scene folder, or holds
several (``--scene`` picks one). Pose convention: each pose file is a 4x4 **camera-to-world**
matrix (OpenCV axes, metres), used as is; ScanNet marks lost tracking with ``-inf`` poses:
those frames are dropped with a counted warning. Frames are ordered by the number in the file
name; no official split (every 5th frame is test).
"""

from __future__ import annotations

from pathlib import Path

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.errors import TransCampError

DEFAULT_SPLIT_EVERY = 5


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = Path(root) / scene if scene else Path(root)
    for sub in ("color", "pose"):
        if not (folder / sub).is_dir():
            raise TransCampError(f"scannet: {folder / sub} is missing (expected color/, pose/, intrinsic/)")
    intr = folder / "intrinsic" / "intrinsic_color.txt"
    K = common.read_matrix(intr, 4, 4)[:3, :3] if intr.exists() else None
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
        q, t = pose
        index = int(stem) if stem.isdigit() else len(frames)
        frames.append(Frame(name=name, image=image, q=q, t=t, sequence=scene or folder.name, index=index,
                            split="", K=None if K is None else K.copy()))
    if not frames and not dropped and not skipped:
        raise TransCampError(f"scannet: no pose files in {folder / 'pose'}")
    common.warn_left_out("frames dropped for non-finite poses", dropped, folder)
    common.warn_left_out("unreadable images skipped", skipped, folder)
    return Dataset(format="scannet", root=folder, scene=scene, units="m", frames=frames,
                   skipped=skipped, dropped=dropped)
