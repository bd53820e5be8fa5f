"""Dataset readers: every format becomes a :class:`Dataset` of camera-to-world :class:`Frame` s.

``load_dataset(format, root, scene=None, split_every=None, skip_unreadable=False)`` picks the
reader from :data:`FORMATS`, then applies the split: the official one when the format has one,
else (or whenever ``split_every`` is given) the every-k-th protocol of :mod:`.splits`.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from transcamp.datasets.frame import Dataset, Frame
from transcamp.datasets.splits import every_kth
from transcamp.errors import TransCampError

# format -> reader module (imported on use)
FORMATS: dict[str, str] = {
    "7scenes": "transcamp.datasets.sevenscenes",
    "cambridge": "transcamp.datasets.cambridge",
    "robotcar": "transcamp.datasets.robotcar",
    "scannet": "transcamp.datasets.scannet",
    "colmap": "transcamp.datasets.colmap",
    "nerf": "transcamp.datasets.nerf",
    "llff": "transcamp.datasets.llff",
    "kitti": "transcamp.datasets.kitti",
}

__all__ = ["Dataset", "Frame", "FORMATS", "load_dataset"]


def load_dataset(format: str, root, scene: str | None = None, split_every: int | None = None,
                 skip_unreadable: bool = False, holdout_every: int | None = None,
                 test_sequences: list[str] | None = None,
                 holdout_sequences: list[str] | None = None) -> Dataset:
    """Read a dataset from disk with its train/test split assigned to every frame.

    ``holdout_every`` K makes a validation dataset: the test frames are left out and every K-th
    training frame (the every-k-th rule of :mod:`.splits`) takes their place as the "test" split,
    so that settings are chosen without looking at the test frames. ``test_sequences`` names the
    test sequences (every other sequence is training), in place of the official split.
    ``holdout_sequences`` makes a validation dataset by whole sequences: the test frames are left
    out and the named training sequences become the "test" split (7-Scenes-like data, where test
    sequences are separate walks, is validated this way; frames held out of a walk are too easy).
    """
    if holdout_every is not None and holdout_sequences:
        raise TransCampError("data.holdout_every and data.holdout_sequences both choose the validation frames: "
                             "set one of them")
    if format not in FORMATS:
        raise TransCampError(f"unknown --format {format!r}: choose from {', '.join(FORMATS)}")
    root = Path(root).expanduser().absolute()  # frames carry absolute image paths
    if not root.is_dir():
        raise TransCampError(f"--root {root} is not a folder")
    module = importlib.import_module(FORMATS[format])
    dataset = module.read(root, scene=scene, skip_unreadable=skip_unreadable,
                          official_split=split_every is None)
    if not dataset.frames:
        raise TransCampError(f"{format} dataset at {dataset.root}: no usable frames")
    k = split_every if split_every is not None else module.DEFAULT_SPLIT_EVERY
    if any(f.split == "" for f in dataset.frames):
        if k is None:
            raise TransCampError(f"{format} dataset at {dataset.root}: no split; pass --split-every K")
        every_kth(dataset.frames, k)
    if test_sequences:
        missing = sorted(set(test_sequences) - {f.sequence for f in dataset.frames})
        if missing:
            raise TransCampError(f"{format} dataset at {dataset.root}: test_sequences names sequence(s) "
                                 f"{', '.join(missing)} that it does not have")
        for f in dataset.frames:
            f.split = "test" if f.sequence in test_sequences else "train"
    if holdout_every is not None:
        dataset.frames = every_kth([f for f in dataset.frames if f.split == "train"], holdout_every)
        dataset.validation = True
    if holdout_sequences:
        train = [f for f in dataset.frames if f.split == "train"]
        have = {f.sequence for f in train}
        missing = sorted(set(holdout_sequences) - have)
        if missing:
            raise TransCampError(f"{format} dataset at {dataset.root}: holdout_sequences names sequence(s) "
                                 f"{', '.join(missing)} that are not training sequences (training: "
                                 f"{', '.join(sorted(have)) or 'none'})")
        if have <= set(holdout_sequences):
            raise TransCampError(f"{format} dataset at {dataset.root}: holdout_sequences holds out every training "
                                 "sequence; leave at least one to train on")
        for f in train:
            f.split = "test" if f.sequence in holdout_sequences else "train"
        dataset.frames = train
        dataset.validation = True
    dataset.frames.sort(key=lambda f: (f.sequence, f.index, f.name))
    return dataset


def load_section(section: dict, skip_unreadable: bool = False) -> Dataset:
    """The dataset of one ``data`` section of a run config (``format, root, scene, split_every,
    holdout_every, holdout_sequences``); a missing root names the key that set it."""
    if not Path(section["root"]).expanduser().is_dir():
        raise TransCampError(f"data.root: no folder {Path(section['root']).expanduser().absolute()} (point data.root "
                             "at the dataset: --set data.root=PATH; scripts/get_data.sh fetches the public captures)")
    return load_dataset(section["format"], section["root"], scene=section.get("scene"),
                        split_every=section.get("split_every"), skip_unreadable=skip_unreadable,
                        holdout_every=section.get("holdout_every"), test_sequences=section.get("test_sequences"),
                        holdout_sequences=section.get("holdout_sequences"))
