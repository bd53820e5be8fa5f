"""The map of the training views: geometry against the rendered depth, caching, resuming, errors."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from refine.support import graph_config
from transcamp.errors import TransCampError
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.refine import RefineSettings, build_map, format_map_stats
from transcamp.refine.map import map_folder, map_path


def test_map_points_lie_on_the_rendered_surfaces(synth_map):
    smap = synth_map.smap
    st = smap.stats
    assert st["points"] == len(smap) > 300 and st["views"] == len(synth_map.train)
    assert st["reprojection_error_px"]["q50"] < 0.5 and st["track_length"]["q50"] >= 3
    assert st["views_without_points"] == 0
    assert "track length" in format_map_stats(st)
    # the depth of each observed point in its view against the synthetic depth map (mm along z)
    rel = []
    for v in range(0, len(smap.names), 8):
        frame = synth_map.train[v]
        depth = cv2.imread(str(frame.image).replace(".color.png", ".depth.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        sel = smap.obs_view == v
        xy = synth_map.train_cache.keypoints(frame.name).original_xy()[smap.obs_kp[sel]]
        X = smap.points[smap.obs_point[sel]]
        z = (X @ smap.R[v].T + smap.t[v])[:, 2]
        d = depth[np.clip(np.round(xy[:, 1]).astype(int), 0, depth.shape[0] - 1),
                  np.clip(np.round(xy[:, 0]).astype(int), 0, depth.shape[1] - 1)]
        ok = d > 0
        rel.append(np.abs(z[ok] - d[ok]) / d[ok])
    assert np.median(np.concatenate(rel)) < 0.01


def test_map_is_cached_and_resumes_after_an_interruption(synth_map):
    settings = RefineSettings(map_neighbours=8)  # more pose pairs than the graph cache and the default map
    done = []
    before = len(list((map_folder(synth_map.train_cache) / "pairs").glob("*.npz")))  # from the session's map

    def interrupt(kind, key):
        done.append(key)
        if len(done) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_map(synth_map.train, synth_map.train_cache, settings, progress=False, callback=interrupt)
    folder = map_folder(synth_map.train_cache)
    assert len(list((folder / "pairs").glob("*.npz"))) == 3 + before
    assert not map_path(synth_map.train_cache, settings, synth_map.train).exists()
    resumed = build_map(synth_map.train, synth_map.train_cache, settings, progress=False,
                        callback=lambda kind, key: done.append(key))
    computed = resumed.stats["pairs_computed"]
    assert computed > 0 and len(done) == 3 + computed  # the three pairs matched before are not redone
    again = build_map(synth_map.train, synth_map.train_cache, settings, progress=False)
    assert again.path == resumed.path and again.stats == resumed.stats  # read back, not rebuilt
    np.testing.assert_array_equal(again.points, resumed.points)
    fresh = build_map(synth_map.train, synth_map.train_cache, settings, progress=False, rebuild=True)
    np.testing.assert_allclose(fresh.points, resumed.points)
    assert resumed.path.parent == folder and resumed.path.with_suffix(".json").exists()


def test_a_single_training_view_gives_an_empty_map(synth_map):
    smap = build_map(synth_map.train[:1], synth_map.train_cache, RefineSettings(), progress=False)
    assert len(smap) == 0 and smap.stats["points"] == 0 and smap.stats["pairs"] == 0


def test_intrinsics_are_required(synth_map, tmp_path):
    no_k = [dataclasses.replace(f, K=None) for f in synth_map.train[:4]]
    cache = prepare_graph_cache(no_k, tmp_path, graph_config(synth_map.root), progress=False)
    with pytest.raises(TransCampError, match="intrinsics"):
        build_map(no_k, cache, RefineSettings(), progress=False)


def test_map_is_keyed_by_the_training_images(synth_map, tmp_path):
    """A training image replaced under the same name gives another map file (and other map pairs),
    built from the new image's features; unchanged, the map is read back, not built again."""
    import shutil

    train = synth_map.train[:8]
    settings = RefineSettings(map_neighbours=3)
    before = build_map(train, synth_map.train_cache, settings, progress=False)
    moved = tmp_path / "moved.color.png"
    shutil.copy(synth_map.train[20].image, moved)
    swapped = [dataclasses.replace(train[0], image=moved)] + train[1:]
    cache = prepare_graph_cache(swapped, synth_map.cache_root, synth_map.graph_cfg, progress=False)
    assert map_path(cache, settings, swapped) != before.path
    after = build_map(swapped, cache, settings, progress=False)
    assert after.path != before.path and after.path.exists() and before.path.exists()
    assert not np.array_equal(cache.keypoints(train[0].name).xy, synth_map.train_cache.keypoints(train[0].name).xy)
    assert not np.array_equal(after.obs_kp[after.obs_view == 0], before.obs_kp[before.obs_view == 0])
    again = build_map(swapped, cache, settings, progress=False, callback=lambda *a: pytest.fail("rebuilt"))
    assert again.stats == after.stats
    assert oct(after.path.stat().st_mode & 0o777) == "0o600"
    assert oct(map_folder(cache).stat().st_mode & 0o777) == "0o700"
