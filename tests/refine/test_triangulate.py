"""Tracks and multi-view triangulation from known poses (synthetic cameras, no images)."""

from __future__ import annotations

import numpy as np

from transcamp.refine.triangulate import connected_tracks, triangulate_tracks

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _cameras(centres):
    """Cameras at ``centres`` looking along +z (world-to-camera R = I, t = -c)."""
    C = np.asarray(centres, dtype=np.float64)
    return np.repeat(K[None], len(C), 0), np.repeat(np.eye(3)[None], len(C), 0), -C


def _project(Ks, R, t, views, X):
    """Pixels of points ``X [n,3]`` in views ``views [n]``."""
    Xc = np.einsum("nij,nj->ni", R[views], X) + t[views]
    return (Xc[:, :2] / Xc[:, 2:]) * Ks[views][:, 0, 0, None] + Ks[views][:, :2, 2]


def test_connected_tracks_merges_chains_and_leaves_isolated_nodes_out():
    labels = connected_tracks(7, np.array([[0, 3], [3, 5], [1, 2]]))
    assert labels[0] == labels[3] == labels[5] == 0
    assert labels[1] == labels[2] == 1
    assert labels[4] == labels[6] == -1
    assert (connected_tracks(3, np.zeros((0, 2), int)) == -1).all()


def test_triangulation_recovers_points_and_filters_bad_observations():
    rng = np.random.default_rng(0)
    Ks, R, t = _cameras([[0, 0, 0], [0.5, 0, 0], [1.0, 0.1, 0]])
    X = rng.uniform(-1, 1, (40, 3)) + [0.5, 0, 5]
    track = np.repeat(np.arange(40), 3)
    view = np.tile(np.arange(3), 40)
    xy = _project(Ks, R, t, view, X[track])
    xy += rng.normal(0, 0.2, xy.shape)
    xy[5] += 40  # an outlier observation: dropped, its track kept with the other two views
    out = triangulate_tracks(track, view, xy, Ks, R, t, max_error=2.0, min_parallax_deg=1.0)
    assert out["keep"].all()
    assert not out["valid"][5] and out["valid"].sum() == len(track) - 1
    err = np.linalg.norm(out["points"] - X, axis=1)
    assert np.median(err) < 0.02
    assert np.median(out["error"][out["valid"]]) < 0.5


def test_triangulation_rejects_points_behind_cameras_and_without_parallax():
    Ks, R, t = _cameras([[0, 0, 0], [1.0, 0, 0], [0, 0, 0.001]])
    X = np.array([[0.5, 0, 5.0], [0.5, 0, 5.0]])
    # track 0: two cameras with a baseline; track 1: two cameras at (almost) the same centre
    track = np.array([0, 0, 1, 1])
    view = np.array([0, 1, 0, 2])
    xy = _project(Ks, R, t, view, X[track])
    out = triangulate_tracks(track, view, xy, Ks, R, t, max_error=2.0, min_parallax_deg=1.5)
    assert out["keep"].tolist() == [True, False]
    # every observation of a point behind the cameras: no map point
    behind = np.array([[0.2, 0.1, -4.0]])
    xy_b = _project(Ks, R, t, np.array([0, 1]), np.repeat(behind, 2, 0))
    out = triangulate_tracks(np.array([0, 0]), np.array([0, 1]), xy_b, Ks, R, t, max_error=2.0,
                             min_parallax_deg=0.5)
    assert not out["keep"].any() and not out["valid"].any()


def test_one_keypoint_per_image_and_track():
    Ks, R, t = _cameras([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]])
    X = np.array([[0.3, 0.2, 4.0]])
    view = np.array([0, 1, 2, 2])
    xy = _project(Ks, R, t, view, np.repeat(X, 4, 0))
    xy[3] += 1.5  # a second keypoint of view 2 in the same track, less consistent
    out = triangulate_tracks(np.zeros(4, int), view, xy, Ks, R, t, max_error=4.0, min_parallax_deg=1.0)
    assert out["keep"][0]
    assert out["valid"].tolist() == [True, True, True, False]
