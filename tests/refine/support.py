"""Helpers of the refinement tests (the fixtures are in conftest.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transcamp.config import load_config
from transcamp.graph.cache import GraphCache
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
    rng = np.random.default_rng(seed)
    q = np.stack([f.q for f in frames]).astype(np.float64)
    t = np.stack([f.t for f in frames]).astype(np.float64) + rng.normal(0, t_sigma, (len(frames), 3))
    axis = rng.normal(size=(len(frames), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = np.radians(deg) / 2
    dq = np.concatenate([np.full((len(frames), 1), np.cos(half)), np.sin(half) * axis], 1)
    w1, v1 = q[:, :1], q[:, 1:]
    w2, v2 = dq[:, :1], dq[:, 1:]
    out = np.concatenate([w1 * w2 - (v1 * v2).sum(1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)], 1)
    return out * np.sign(out[:, :1]), t
