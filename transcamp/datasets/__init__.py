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
                 skip_unreadable: bool = False) -> Dataset:
    """Read a dataset from disk with its train/test split assigned to every frame."""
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
    dataset.frames.sort(key=lambda f: (f.sequence, f.index, f.name))
    return dataset
