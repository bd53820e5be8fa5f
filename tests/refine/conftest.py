"""Fixtures of the refinement tests: the synthetic scene's graph caches and map, built once."""

from __future__ import annotations

import pytest

from refine.support import SynthMap, graph_config
from transcamp.datasets import load_dataset
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.refine import RefineSettings, build_map


@pytest.fixture(scope="session")
def synth_map(synth_scene, tmp_path_factory) -> SynthMap:
    cache_root = tmp_path_factory.mktemp("refine-cache")
    ds = load_dataset("7scenes", synth_scene)
    train, test = ds.split("train"), ds.split("test")
    cfg = graph_config(synth_scene)
    train_cache = prepare_graph_cache(train, cache_root, cfg, progress=False)
    test_cache = prepare_graph_cache(test, cache_root, cfg, progress=False)
    smap = build_map(train, train_cache, RefineSettings(), progress=False)
    return SynthMap(synth_scene, cache_root, cfg, train, test, train_cache, test_cache, smap)
