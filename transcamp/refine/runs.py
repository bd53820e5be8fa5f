"""Refinement for a trained run: its training frames -> the map -> refined predictions.

The glue ``transcamp eval --refine`` and ``transcamp localize --refine`` share: settings from
the run's ``refine`` config section (defaults for runs trained before it existed) updated by
``overrides``, the training split of the run's dataset with its graph cache (prepared when
missing: variants without a view graph never needed one), the map, the retrieval fallback's
poses (the nearest training image by the run's backbone embeddings), then
:func:`~transcamp.refine.pipeline.refine_predictions`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from transcamp.graph.cache import window_pairs
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.refine.cameras import require_intrinsics
from transcamp.refine.map import SceneMap, build_map
from transcamp.refine.pipeline import RefineReport, refine_predictions, retrieved_poses
from transcamp.refine.settings import RefineSettings


def check_refine(frames: Sequence, train_frames: Sequence, overrides: dict | None = None, run=None) -> None:
    """Fail early (before predicting) when ``--refine`` cannot work: intrinsics, settings."""
    require_intrinsics(frames, "query")
    require_intrinsics(train_frames, "training")
    if run is not None:
        run_settings(run, overrides)


def run_settings(run, overrides: dict | None = None) -> RefineSettings:
    """The run config's ``refine`` section (if any; keys this version no longer has are ignored)
    updated by ``overrides`` (checked: an unknown key is an error)."""
    known = set(RefineSettings.__dataclass_fields__)
    stored = {k: v for k, v in (run.config.get("refine") or {}).items() if k in known}
    return RefineSettings.from_config({**stored, **(overrides or {})})


def config_map(graph_cfg: dict, train_frames: Sequence, settings: RefineSettings, cache_dir: str | Path,
               progress: bool = True) -> SceneMap:
    """The map of ``train_frames`` with the features of ``graph_cfg`` (a config's ``graph``
    section) in the graph cache under ``cache_dir``; built once, then read back."""
    require_intrinsics(train_frames, "training")
    cache = prepare_graph_cache(train_frames, cache_dir, graph_cfg, progress)
    return build_map(train_frames, cache, settings, progress)


def run_map(run, train_frames: Sequence, settings: RefineSettings, cache_dir: str | Path | None = None,
            progress: bool = True) -> SceneMap:
    """The map of the run's training views (built once per dataset and feature setting, then cached)."""
    return config_map(run.config["graph"], train_frames, settings, run.cache_dir(cache_dir), progress)


def refine_run_predictions(run, frames: Sequence, q: np.ndarray, t: np.ndarray,
                           windows: Sequence[Sequence[int]] | None = None, query_cache=None,
                           cache_dir: str | Path | None = None, data_index: int = 0, overrides: dict | None = None,
                           progress: bool = True, train_frames: Sequence | None = None,
                           query_embeddings=None) -> tuple[np.ndarray, np.ndarray, RefineReport]:
    """Refine a run's predictions of ``frames``; ``query_cache`` holds their features (default:
    the dataset's graph cache, prepared for ``frames`` with the run's graph settings),
    ``query_embeddings [M,C]`` their backbone embeddings (default: from the run's cache)."""
    require_intrinsics(frames, "query")
    settings = run_settings(run, overrides)
    train_frames = run.training_frames(data_index) if train_frames is None else list(train_frames)
    smap = run_map(run, train_frames, settings, cache_dir, progress)
    if query_cache is None:  # (the window refinement reads the pairs of the windows)
        query_cache = prepare_graph_cache(frames, run.cache_dir(cache_dir), run.config["graph"], progress,
                                          pairs=None if windows is None else window_pairs(frames, windows))
    retrieved = None
    if settings.retrieval_fallback and len(frames):
        if query_embeddings is None:
            query_embeddings = run.embeddings(frames, cache_dir=cache_dir, progress=progress)
        retrieved = retrieved_poses(query_embeddings, run.embeddings(train_frames, cache_dir=cache_dir,
                                                                     progress=progress), train_frames)
    return refine_predictions(frames, q, t, smap, query_cache, settings, windows, progress, retrieved)
