"""The Frame and Dataset types every reader returns (the contract in docs/architecture.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transcamp.errors import TransCampError


@dataclass
class Frame:
    """One image with its camera-to-world pose (w-first unit quaternion, w >= 0; camera centre).

    Camera axes are OpenCV's (x right, y down, z forward) for every format. ``K`` describes the
    image as stored on disk; ``distortion`` holds its OpenCV coefficients ``(k1, k2, p1, p2[, k3])``
    (8 for COLMAP's FULL_OPENCV) for that ``K``, or None (none known, or a pinhole camera).
    """

    name: str
    image: Path
    q: np.ndarray
    t: np.ndarray
    sequence: str
    index: int
    split: str
    K: np.ndarray | None = None
    timestamp: float | None = None
    distortion: np.ndarray | None = None


@dataclass
class Dataset:
    """The frames of one scene plus what the reader had to leave out.

    ``skipped`` lists images skipped as missing or unreadable (``skip_unreadable``);
    ``dropped`` lists frames left out because their pose was unusable (e.g. non-finite).
    """

    format: str
    root: Path
    scene: str | None
    units: str
    frames: list[Frame]
    skipped: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    validation: bool = False   # the "test" split holds out training frames (``load_dataset(holdout_every=K)``)

    def split(self, name: str) -> list[Frame]:
        """Frames of split ``name`` sorted by (sequence, index); raises when there are none."""
        if name not in ("train", "test"):
            raise TransCampError(f"unknown split {name!r}: use 'train' or 'test'")
        frames = sorted((f for f in self.frames if f.split == name), key=lambda f: (f.sequence, f.index))
        if not frames:
            where = f"{self.root}" + (f" (scene {self.scene})" if self.scene else "")
            raise TransCampError(f"the {name} split of the {self.format} dataset at {where} is empty")
        return frames

    @property
    def sequences(self) -> list[str]:
        """Sequence names in sorted order (``[""]`` for an unordered set)."""
        return sorted({f.sequence for f in self.frames})
