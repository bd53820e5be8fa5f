"""Microsoft 7-Scenes (and the synthetic scene, which uses the same layout).

Layout: ``SCENE/seq-XX/frame-XXXXXX.color.png`` (or ``.color.jpg``) with
``frame-XXXXXX.pose.txt``, and ``SCENE/TrainSplit.txt`` / ``TestSplit.txt`` listing
``sequenceN`` (N = XX). Pose convention: each pose file is a 4x4 **camera-to-world** matrix
(KinectFusion, metres, OpenCV camera axes) — used as is. Poses with non-finite values (a few
official frames hold ``inf``) are dropped with a counted warning. Intrinsics: the Kinect default
(fx = fy = 585, cx = 320, cy = 240 at 640x480) unless ``SCENE/intrinsics.txt`` holds a 3x3 matrix.
Frame names are relative to the scene folder: ``seq-01/frame-000000.color.png``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.datasets.splits import check_sequences_exist, read_sequence_list
from transcamp.errors import TransCampError

KINECT_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
DEFAULT_SPLIT_EVERY = None  # official TrainSplit.txt / TestSplit.txt
_SEQ_RE = re.compile(r"^sequence(\d+)$")
_FRAME_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")


def scene_dir(root: Path, scene: str | None) -> Path:
    """The folder holding seq-XX/ (``root/scene``, or ``root`` itself)."""
    folder = root / scene if scene else root
    if not folder.is_dir():
        raise TransCampError(f"7scenes: scene folder {folder} does not exist")
    if not any(folder.glob("seq-*")):
        hint = "" if scene else " (pass --scene for a folder of scenes)"
        raise TransCampError(f"7scenes: no seq-XX folders in {folder}{hint}")
    return folder


def _sequence_name(entry: str, path: Path) -> str:
    m = _SEQ_RE.match(entry)
    if not m:
        raise TransCampError(f"{path}: expected entries like 'sequence1', found {entry!r}")
    return f"seq-{int(m.group(1)):02d}"


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = scene_dir(Path(root), scene)
    K = common.read_matrix(folder / "intrinsics.txt", 3, 3) if (folder / "intrinsics.txt").exists() else KINECT_K
    on_disk = {p.name for p in folder.glob("seq-*") if p.is_dir()}
    if official_split:
        split_of: dict[str, str] = {}
        listed = {}
        for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
            path = folder / fname
            if not path.exists():
                raise TransCampError(f"7scenes: {path} is missing (or pass --split-every K)")
            listed[split] = [_sequence_name(e, path) for e in read_sequence_list(path)]
            split_of.update({s: split for s in listed[split]})
        check_sequences_exist(listed, on_disk, f"7scenes {folder}")
    else:
        split_of = {s: "" for s in on_disk}
    frames: list[Frame] = []
    skipped: list[str] = []
    dropped: list[str] = []
    for seq in sorted(split_of):
        for pose_path in sorted((folder / seq).glob("frame-*.pose.txt")):
            m = _FRAME_RE.match(pose_path.name)
            if not m:
                continue
            stem = pose_path.name[: -len(".pose.txt")]
            image = common.first_existing([folder / seq / f"{stem}.color{ext}" for ext in (".png", ".jpg")])
            name = f"{seq}/{image.name}"
            pose = common.read_matrix_pose(pose_path, image, name, skip_unreadable, skipped, dropped)
            if pose is None:
                continue
            q, t = pose
            frames.append(Frame(name=name, image=image, q=q, t=t, sequence=seq, index=int(m.group(1)),
                                split=split_of[seq], K=K.copy()))
    common.warn_left_out("frames dropped for non-finite poses", dropped, folder)
    common.warn_left_out("unreadable images skipped", skipped, folder)
    return Dataset(format="7scenes", root=folder, scene=scene, units="m", frames=frames,
                   skipped=skipped, dropped=dropped)
