"""Helpers of the refinement tests (the fixtures are in conftest.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transcamp.config import load_config
from transcamp.graph.cache import GraphCache
from transcamp.poses import perturb_poses
from transcamp.refine import SceneMap


@dataclass
class SynthMap:
    root: Path
    cache_root: Path
    graph_cfg: dict
    train: list
    test: list
    train_cache: GraphCache
    test_cache: GraphCache
    smap: SceneMap


def graph_config(root: Path) -> dict:
    """Small view-graph settings (features at 240 px of the 341x256 images: scaled keypoints)."""
    return load_config("synth", [f"data.root={root}", "graph.window=4", "graph.max_keypoints=384",
                                 "graph.long_side=240"])["graph"]


def perturbed(frames, t_sigma: float, deg: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses of ``frames`` moved by about ``t_sigma`` and rotated by ``deg`` degrees."""
    return perturb_poses(np.stack([f.q for f in frames]), np.stack([f.t for f in frames]), t_sigma, deg, seed)
