"""Refinement of predicted poses on the synthetic scene: precision, rejection, degenerate input, windows."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

import transcamp.refine.absolute as absolute
from refine.support import graph_config, perturbed
from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.metrics import pose_errors
from transcamp.refine import RefineSettings, build_map, read_report, refine_predictions
from transcamp.refine.cameras import View
from transcamp.refine.pipeline import owners, retrieved_poses
from transcamp.windows import test_windows as tiling


def _gt(frames):
    return np.stack([f.q for f in frames]), np.stack([f.t for f in frames])


def test_synthetic_scene_refines_to_rendering_precision(synth_map, tmp_path):
    test = synth_map.test
    q0, t0 = perturbed(test, 0.1, 3.0)
    q1, t1, report = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, RefineSettings(),
                                        tiling(test, 4))
    te0, _ = pose_errors(q0, t0, *_gt(test))
    te, re = pose_errors(q1, t1, *_gt(test))
    assert np.median(te0) > 0.1
    assert np.median(te) < 0.005 and np.median(re) < 0.1 and te.max() < 0.02  # metres, degrees
    s = report.summary()
    assert s["refined_share"] == 1.0 and s["paths"]["absolute"] == len(test) and s["inliers_median"] > 50
    rows = read_report(report.write_csv(tmp_path / "refine.csv"))
    assert [r["name"] for r in rows] == [f.name for f in test] and {r["path"] for r in rows} == {"absolute"}
    assert all(int(r["inliers"]) >= 30 for r in rows)


@pytest.mark.parametrize("override, reason", [({"min_inliers": 10**6}, "inliers"),
                                              ({"min_inlier_ratio": 1.0}, "inlier ratio"),
                                              ({"max_shift": 1e-3}, "shift"),
                                              ({"max_rotation_deg": 0.01}, "rotation")])
def test_rejected_estimates_return_the_prior_exactly(synth_map, override, reason):
    test = synth_map.test[:6]
    q0, t0 = perturbed(test, 0.1, 3.0, seed=1)
    settings = RefineSettings(**override)
    q1, t1, report = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, settings,
                                        tiling(test, 3))
    assert (report.paths == "prior").all()
    assert np.array_equal(q1, q0) and np.array_equal(t1, t0)
    assert all(reason in r.reason for r in report.results)


def test_no_matches_falls_back_to_the_prior(synth_map, tmp_path):
    blank = tmp_path / "blank" / "blank.png"
    blank.parent.mkdir()
    cv2.imwrite(str(blank), np.full((256, 341, 3), 128, np.uint8))
    frame = dataclasses.replace(synth_map.test[0], name="blank.png", image=blank)
    cache = prepare_graph_cache([frame], tmp_path / "cache", synth_map.graph_cfg, progress=False)
    q0, t0 = _gt([synth_map.test[0]])
    q1, t1, report = refine_predictions([frame], q0, t0, synth_map.smap, cache)
    assert report.results[0].path == "prior" and report.results[0].reason == "no keypoints"
    assert np.array_equal(q1, q0) and np.array_equal(t1, t0)


def test_points_behind_the_camera_fall_back_to_the_prior(synth_map):
    frame = synth_map.test[3]
    # the prior looks the other way: the map points it should see are behind it
    turn = np.array([0.0, 0.0, 1.0, 0.0])  # 180 degrees about the camera's y axis
    w1, v1, w2, v2 = frame.q[0], frame.q[1:], turn[0], turn[1:]
    q_back = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])[None]
    q1, t1, report = refine_predictions([frame], q_back, frame.t[None], synth_map.smap, synth_map.test_cache)
    assert report.results[0].path == "prior" and report.results[0].reason
    assert np.array_equal(q1, q_back) and np.array_equal(t1, frame.t[None])
    # correspondences with every 3D point behind the prior camera: whatever PnP finds is far from the prior
    kp = synth_map.test_cache.keypoints(frame.name)
    query = absolute.Query(frame.name, kp, frame.K, frame.q, frame.t)
    prior = query.prior
    rng = np.random.default_rng(0)
    Xc = np.concatenate([rng.uniform(-1, 1, (60, 2)), rng.uniform(-4, -2, (60, 1))], 1)
    X = (Xc - prior.t) @ prior.R  # camera -> world
    x = np.stack([prior.K[0, 0] * Xc[:, 0] / -Xc[:, 2], prior.K[1, 1] * Xc[:, 1] / -Xc[:, 2]], 1) + prior.K[:2, 2]
    est, mask = absolute.estimate(query, x, X, RefineSettings(), initial=prior)
    reason = absolute.acceptance(est, prior, int(mask.sum()), len(x), 0.5, RefineSettings())
    assert reason  # rejected: no pose, or one far from the prior


def test_a_single_training_view_and_an_empty_map_keep_the_prior(synth_map):
    smap = build_map(synth_map.train[:1], synth_map.train_cache, RefineSettings(), progress=False)
    q0, t0 = perturbed(synth_map.test[:3], 0.05, 1.0)
    q1, t1, report = refine_predictions(synth_map.test[:3], q0, t0, smap, synth_map.test_cache,
                                        windows=[[0, 1, 2]])
    assert (report.paths == "prior").all() and {r.reason for r in report.results} == {"empty map"}
    assert np.array_equal(q1, q0) and np.array_equal(t1, t0)


def test_the_window_rescues_a_frame_that_fails_alone(synth_map, monkeypatch):
    test = synth_map.test[:8]
    weak = test[2].name
    real = absolute.correspondences

    def few(query, smap, views, kw, verify=False):
        corr = real(query, smap, views, kw, verify)
        return corr[:10] if query.name == weak else corr

    monkeypatch.setattr(absolute, "correspondences", few)
    q0, t0 = perturbed(test, 0.1, 3.0, seed=2)
    windows = tiling(test, 4)
    alone = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, RefineSettings(window=False),
                               windows)
    joint = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, RefineSettings(), windows)
    assert alone[2].results[2].path == "prior" and "inliers" in alone[2].results[2].reason
    res = joint[2].results[2]
    assert res.path == "rescued" and res.window_inliers >= 15
    te, _ = pose_errors(joint[0], joint[1], *_gt(test))
    assert te[2] < 0.01
    for i in range(len(test)):  # frames localized alone keep their own pose by default
        if i != 2:
            assert joint[2].results[i].path == "absolute"
            np.testing.assert_array_equal(joint[1][i], alone[1][i])
    every = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache,
                               RefineSettings(window_adjust="all"), windows)
    assert {r.path for r in every[2].results} <= {"window", "rescued", "absolute"}
    assert (pose_errors(every[0], every[1], *_gt(test))[0] < 0.01).all()


def test_a_frame_with_a_wrong_prior_is_localized_from_its_neighbours_views(synth_map):
    """A prior turned 120 deg away points at no overlapping view: the retry from the views around a
    localized window neighbour localizes the frame by its own PnP (path ``neighbour``)."""
    test = synth_map.test[:8]
    q0, t0 = perturbed(test, 0.1, 3.0, seed=3)
    turn = np.array([np.cos(np.radians(60)), 0.0, np.sin(np.radians(60)), 0.0])  # 120 deg about the camera y axis
    w1, v1, w2, v2 = q0[2, 0], q0[2, 1:], turn[0], turn[1:]
    q0[2] = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    windows = tiling(test, 4)
    off = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache,
                             RefineSettings(neighbour_views=False, window=False), windows)[2]
    assert off.results[2].path == "prior"
    q1, t1, report = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, RefineSettings(),
                                        windows)
    res = report.results[2]
    assert res.path == "neighbour" and res.inliers >= 30 and "views " in res.reason
    te, re_deg = pose_errors(q1, t1, *_gt(test))
    assert te[2] < 0.01 and re_deg[2] < 0.5
    assert report.summary()["paths"]["neighbour"] == 1 and report.refined[2]


def test_overlapping_windows_refine_each_frame_once():
    assert owners([[0, 1, 2], [1, 2, 3], [5]], 6) == [0, 0, 0, 1, -1, 2]


def test_query_intrinsics_and_settings_are_checked(synth_map):
    frames = [dataclasses.replace(synth_map.test[0], K=None)]
    q0, t0 = _gt(frames)
    with pytest.raises(TransCampError, match="intrinsics"):
        refine_predictions(frames, q0, t0, synth_map.smap, synth_map.test_cache)
    with pytest.raises(TransCampError, match="unknown setting"):
        RefineSettings.from_config({"bogus": 1})
    with pytest.raises(TransCampError, match="window_adjust"):
        RefineSettings(window_adjust="some")
    with pytest.raises(TransCampError, match="refine.views"):
        load_config("synth", ["data.root=x", "refine.views=0"])
    assert load_config("synth", ["data.root=x", "refine.window=false"])["refine"]["window"] is False
    assert graph_config(synth_map.root)["long_side"] == 240


def test_view_projection_and_pose_round_trip(synth_map):
    f = synth_map.test[0]
    kp = synth_map.test_cache.keypoints(f.name)
    view = View.from_pose(kp.scaled_intrinsics(f.K), f.q, f.t)
    np.testing.assert_allclose(view.centre, f.t, atol=1e-12)
    q, c = absolute.pose_of(view)
    np.testing.assert_allclose(q, f.q * np.sign(f.q[0]), atol=1e-9)
    np.testing.assert_allclose(c, f.t, atol=1e-12)


def _nearest_training_poses(synth_map, frames):
    """What retrieval would return at best: the pose of the training frame nearest each frame."""
    C = np.stack([f.t for f in synth_map.train])
    near = [int(np.argmin(np.linalg.norm(C - f.t, axis=1))) for f in frames]
    return (np.stack([synth_map.train[j].q for j in near]).astype(np.float64),
            np.stack([synth_map.train[j].t for j in near]).astype(np.float64))


def test_a_frame_rejected_from_its_prior_is_localized_from_its_retrieved_image(synth_map):
    """A prior 5 m off is beyond the shift bound: the retry from the views around the retrieved
    training image localizes the frame (path ``retrieved``); without the fallback it keeps the prior."""
    test = synth_map.test[:4]
    q0, t0 = perturbed(test, 0.1, 3.0, seed=4)
    t0[1] += np.array([5.0, 0.0, 0.0])
    retrieved = _nearest_training_poses(synth_map, test)
    settings = RefineSettings(window=False)
    off = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache,
                             dataclasses.replace(settings, retrieval_fallback=False), retrieved=retrieved)[2]
    assert off.results[1].path == "prior"
    q1, t1, report = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, settings,
                                        retrieved=retrieved)
    res = report.results[1]
    assert res.path == "retrieved" and res.inliers >= 30 and "retrieved" in res.reason
    assert res.shift == pytest.approx(np.linalg.norm(t1[1] - t0[1]))
    te, re_deg = pose_errors(q1, t1, *_gt(test))
    assert te[1] < 0.01 and re_deg[1] < 0.5
    assert [r.path for i, r in enumerate(report.results) if i != 1] == ["absolute"] * 3
    assert report.summary()["paths"]["retrieved"] == 1
    # a retrieved pose equal to the prior is not tried twice: same rejection, same pose
    same = refine_predictions(test[1:2], q0[1:2], t0[1:2], synth_map.smap, synth_map.test_cache, settings,
                              retrieved=(q0[1:2], t0[1:2]))
    assert same[2].results[0].path == "prior" and same[2].results[0].reason == off.results[1].reason
    assert np.array_equal(same[1], t0[1:2])
    with pytest.raises(TransCampError, match="retrieved poses"):
        refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, retrieved=(q0[:2], t0[:2]))


def test_accepted_poses_choose_their_views_again(synth_map):
    """With ``reselect`` an accepted pose selects the views once more and is estimated from those; the
    views a frame reports are then the ones its first estimate selects, and the poses stay as precise."""
    test = synth_map.test
    q0, t0 = perturbed(test, 0.3, 8.0, seed=5)
    once = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache,
                              RefineSettings(window=False, reselect=0))
    again = refine_predictions(test, q0, t0, synth_map.smap, synth_map.test_cache, RefineSettings(window=False))
    changed = 0
    assert (once[2].paths == "absolute").sum() >= 0.8 * len(test)
    for r0, r1 in zip(once[2].results, again[2].results):
        assert r1.path == r0.path
        if r0.path != "absolute":
            continue
        chosen = [synth_map.smap.names[int(v)] for v in absolute.select_views(synth_map.smap, r0.estimate,
                                                                            RefineSettings())]
        assert set(r1.views) in (set(chosen), set(r0.views))
        changed += set(r1.views) != set(r0.views)
    assert changed > 0
    ok = once[2].refined
    te0 = pose_errors(once[0], once[1], *_gt(test))[0][ok]
    te1 = pose_errors(again[0], again[1], *_gt(test))[0][ok]
    assert np.median(te1) < 0.005 and te1.max() < 0.02 and np.median(te1) <= 1.2 * np.median(te0)


def test_retrieved_poses_are_the_nearest_training_frames_by_cosine(synth_map):
    train = synth_map.train[:5]
    rng = np.random.default_rng(0)
    d_train = rng.normal(size=(5, 8))
    d_query = 3.0 * d_train[[4, 0, 2]] + 0.01 * rng.normal(size=(3, 8))  # scaled: cosine, not distance
    q, t = retrieved_poses(d_query, d_train, train)
    for row, j in enumerate([4, 0, 2]):
        np.testing.assert_array_equal(q[row], train[j].q)
        np.testing.assert_array_equal(t[row], train[j].t)
    with pytest.raises(TransCampError, match="refine.reselect"):
        RefineSettings(reselect=-1)
    with pytest.raises(TransCampError, match="refine.retrieval_fallback"):
        load_config("synth", ["data.root=x", "refine.retrieval_fallback=3"])
