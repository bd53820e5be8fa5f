"""`transcamp info`: summarise a dataset on disk as JSON (checks a local copy before training).

Every image is checked as the readers load it (``common.check_image``: its header reads and a JPEG
or PNG is not cut short), so a broken copy fails here, or is counted in ``skipped`` with
``--skip-unreadable``, instead of at training time.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from transcamp.datasets import FORMATS, Dataset, load_dataset
from transcamp.datasets.common import image_size


def summary(dataset: Dataset) -> dict:
    """The JSON-ready summary printed by the command."""
    frames = dataset.frames
    t = np.stack([f.t for f in frames])
    lo, hi = t.min(0), t.max(0)
    seqs: dict[str, int] = {}
    for f in frames:
        seqs[f.sequence] = seqs.get(f.sequence, 0) + 1
    size = image_size(frames[0].image)
    return {
        "format": dataset.format,
        "root": str(dataset.root),
        "scene": dataset.scene,
        "num_frames": len(frames),
        "splits": {s: sum(f.split == s for f in frames) for s in ("train", "test")},
        "sequences": dict(sorted(seqs.items())),
        "pose_extent": {"min": lo.round(6).tolist(), "max": hi.round(6).tolist(),
                        "diagonal": round(float(np.linalg.norm(hi - lo)), 6)},
        "units": dataset.units,
        "has_intrinsics": all(f.K is not None for f in frames),
        "has_distortion": any(f.distortion is not None for f in frames),
        "image_size": list(size) if size else None,
        "skipped": len(dataset.skipped),
        "dropped": len(dataset.dropped),
    }


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", required=True, choices=list(FORMATS), help="dataset format")
    parser.add_argument("--root", required=True, help="dataset folder")
    parser.add_argument("--scene", default=None, help="scene inside ROOT (7scenes, cambridge; loop|full for robotcar)")
    parser.add_argument("--split-every", type=int, default=None, metavar="K",
                        help="every K-th frame of each sequence is test (overrides the official split)")
    parser.add_argument("--skip-unreadable", action="store_true",
                        help="skip missing or unreadable images (counted) instead of failing")


def run(args: argparse.Namespace) -> int:
    dataset = load_dataset(args.format, args.root, scene=args.scene, split_every=args.split_every,
                           skip_unreadable=args.skip_unreadable)
    print(json.dumps(summary(dataset), indent=2))
    return 0
