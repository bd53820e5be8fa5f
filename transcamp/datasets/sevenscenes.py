"""Microsoft 7-Scenes (and the synthetic scene, which uses the same layout).

Layout: ``SCENE/seq-XX/frame-XXXXXX.color.png`` (or ``.color.jpg``) with
``frame-XXXXXX.pose.txt``, and ``SCENE/TrainSplit.txt`` / ``TestSplit.txt`` listing
``sequenceN`` (N = XX). Pose convention: each pose file is a 4x4 **camera-to-world** matrix
(KinectFusion, metres, OpenCV camera axes) — used as is. KinectFusion tracked the *depth*
camera; the colour camera sits a few centimetres from it and the two were never calibrated, so,
as DSAC*, ACE and hloc do, the poses are used as the colour camera's. Poses with non-finite values
(a few official frames hold ``inf``) are dropped with a counted warning. A sequence listed in both
split files, a sequence folder without frames and a colour image without its ``pose.txt`` are errors
naming the file or folder (every official frame has both). Intrinsics: the colour camera's as the field reads them,
:data:`COLOR_K` (fx = fy = 525, cx = 320, cy = 240 at 640x480; DSAC*/ACE ``setup_7scenes.py``,
hloc), scaled to the size of the images on disk; 585 (:data:`DEPTH_K`) is the depth camera's
focal length. ``SCENE/intrinsics.txt`` (a 3x3 matrix of the images as stored) overrides it.
Frame names are relative to the scene folder: ``seq-01/frame-000000.color.png``.
"""

from __future__ import annotations

import re
from pathlib import Path

from transcamp.datasets import common
from transcamp.datasets.frame import Dataset, Frame
from transcamp.datasets.splits import check_disjoint, check_sequences_exist, read_sequence_entries
from transcamp.errors import TransCampError

COLOR_K = common.pinhole(525.0, 525.0, 320.0, 240.0)  # the colour images, 640x480
COLOR_SIZE = (640, 480)
DEPTH_K = common.pinhole(585.0, 585.0, 320.0, 240.0)  # the depth camera (KinectFusion), not the images'
DEFAULT_SPLIT_EVERY = None  # official TrainSplit.txt / TestSplit.txt
_SEQ_RE = re.compile(r"^sequence(\d+)$")
_FRAME_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")
_COLOR_RE = re.compile(r"^frame-(\d+)\.color\.(?:png|jpg)$")
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}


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


def read_splits(folder: Path, on_disk: set[str], missing_hint: str = "or pass --split-every K") -> dict[str, str]:
    """``seq-XX -> "train" | "test"`` from ``TrainSplit.txt`` and ``TestSplit.txt``; a missing file
    (``missing_hint`` says what to do), a sequence in both or one that is not in ``on_disk`` is an
    error naming the file and line."""
    listed: dict[str, dict[str, str]] = {}
    for split, fname in SPLIT_FILES.items():
        path = folder / fname
        if not path.exists():
            raise TransCampError(f"7scenes: {path} is missing ({missing_hint})")
        listed[split] = {_sequence_name(e, path): f"{path}:{i}" for i, e in read_sequence_entries(path)}
    check_disjoint(listed)
    for split, fname in SPLIT_FILES.items():
        check_sequences_exist({split: list(listed[split])}, on_disk, f"7scenes {folder / fname}")
    return {seq: split for split, seqs in listed.items() for seq in seqs}


def sequence_frames(seq_dir: Path) -> list[tuple[int, Path, Path]]:
    """``(index, pose file, colour image)`` of each frame of a ``seq-XX`` folder, by name. The image is
    ``.color.png``, else ``.color.jpg`` (it may be missing: readers that open it check). A folder
    without pose files, or a colour image without its pose file, is an error naming it."""
    poses = {p.name[: -len(".pose.txt")]: p for p in seq_dir.glob("frame-*.pose.txt") if _FRAME_RE.match(p.name)}
    for image in sorted(seq_dir.glob("frame-*.color.*")):
        stem = image.name.split(".", 1)[0]
        if _COLOR_RE.match(image.name) and stem not in poses:
            raise TransCampError(f"7scenes: {seq_dir / f'{stem}.pose.txt'} is missing (its image {image.name} "
                                 "is there); every frame needs its pose")
    if not poses:
        raise TransCampError(f"7scenes: {seq_dir} holds no frame-XXXXXX.pose.txt files (unzip its seq-XX.zip "
                             "there, or remove the folder and its split entry)")
    out = []
    for stem, pose_path in sorted(poses.items()):
        image = common.first_existing([seq_dir / f"{stem}.color{ext}" for ext in (".png", ".jpg")])
        out.append((int(_FRAME_RE.match(pose_path.name).group(1)), pose_path, image))
    return out


def read(root: Path, scene: str | None = None, skip_unreadable: bool = False,
         official_split: bool = True) -> Dataset:
    folder = scene_dir(Path(root), scene)
    K_file = folder / "intrinsics.txt"
    K_given = common.check_intrinsics(common.read_matrix(K_file, 3, 3), str(K_file)) if K_file.exists() else None
    on_disk = {p.name for p in folder.glob("seq-*") if p.is_dir()}
    split_of = read_splits(folder, on_disk) if official_split else {s: "" for s in on_disk}
    frames: list[Frame] = []
    skipped: list[str] = []
    dropped: list[str] = []
    for seq in sorted(split_of):
        for index, pose_path, image in sequence_frames(folder / seq):
            name = f"{seq}/{image.name}"
            pose = common.read_matrix_pose(pose_path, image, name, skip_unreadable, skipped, dropped)
            if pose is None:
                continue
            q, t, size = pose
            K = K_given.copy() if K_given is not None else common.scale_intrinsics(
                COLOR_K, COLOR_SIZE, size, f"7scenes colour intrinsics (640x480) for {folder}", image)
            frames.append(Frame(name=name, image=image, q=q, t=t, sequence=seq, index=index,
                                split=split_of[seq], K=K))
    common.warn_left_out("frames dropped for non-finite poses", dropped, folder)
    common.warn_left_out("unreadable images skipped", skipped, folder)
    return Dataset(format="7scenes", root=folder, scene=scene, units="m", frames=frames,
                   skipped=skipped, dropped=dropped)
