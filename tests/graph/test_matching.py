"""Matching, verification, m_ij and two-view initialisation against real ground-truth poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from transcamp.config import load_config
from transcamp.config_keys import FEATURE_METHODS, TWO_VIEW_ESTIMATORS
from transcamp.errors import TransCampError
from transcamp.graph.features import METHODS, extract_file
from transcamp.graph.matching import RANSAC_METHODS, invert_rel, match_pair, mutual_ratio_matches
from transcamp.graph.settings import GraphSettings
from transcamp.poses import quat_to_matrix

LONG, NKP = 320, 512


def _angle(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _dir_angle(a, b):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))


@pytest.fixture(scope="module")
def kitti(shared_data):
    root = shared_data / "kitti_seq1"
    K = np.array((root / "calib.txt").read_text().split("\n")[0].split()[:12], float).reshape(3, 4)[:, :3]
    poses = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    ids = (0, 1, 2, 3, 40)
    kps = {i: extract_file(root / "image_l" / f"{i:06d}.png", "sift", NKP, LONG) for i in ids}
    return K, poses, kps


@pytest.fixture(scope="module")
def fox(shared_data):
    root = shared_data / "fox"
    meta = json.loads((root / "transforms.json").read_text())
    frames = sorted(meta["frames"], key=lambda f: f["file_path"])
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]])
    T = [np.array(f["transform_matrix"]) for f in frames]
    R = [t[:3, :3] @ np.diag([1.0, -1.0, -1.0]) for t in T]  # OpenGL -> OpenCV camera axes
    C = [t[:3, 3] for t in T]
    far = int(np.argmin([R[0][:, 2] @ r[:, 2] for r in R]))
    ids = (0, 1, 10, far)
    kps = {
        i: extract_file(root / "images" / f["file_path"].split("\\")[-1], "sift", NKP, LONG)
        for i, f in enumerate(frames)
        if i in ids
    }
    return K, R, C, kps, far


def test_mutual_matches_are_one_to_one(kitti):
    _, _, kps = kitti
    m = mutual_ratio_matches(kps[0].desc, kps[1].desc)
    assert len(m) > 50 and m.dtype == np.int32
    assert len(set(m[:, 0])) == len(m) and len(set(m[:, 1])) == len(m)
    assert (np.diff(m[:, 0]) > 0).all()


def test_mutual_matches_agree_with_opencv_brute_force(kitti):
    """The same pairs as cv2.BFMatcher's two nearest neighbours, ratio test and mutual check."""
    import cv2

    _, _, kps = kitti
    a, b = kps[0].desc, kps[2].desc
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(a, b, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(b, a)}
    want = [(p[0].queryIdx, p[0].trainIdx) for p in fwd
            if p[0].distance < 0.8 * p[1].distance and back[p[0].trainIdx] == p[0].queryIdx]
    got = mutual_ratio_matches(a, b)
    assert len(want) > 30
    # (float32 distances from two formulas: a pair at the ratio's edge may fall either way)
    assert len(set(map(tuple, got.tolist())) ^ set(want)) <= 2

def test_self_match_scores_one(kitti):
    _, _, kps = kitti
    m = match_pair(kps[0], kps[0])
    assert m.score == 1.0 and m.num_inliers == len(kps[0])


def test_kitti_neighbours_connected_distant_not(kitti):
    K, _, kps = kitti
    near = match_pair(kps[0], kps[1], K_i=K, K_j=K)
    mid = match_pair(kps[0], kps[3], K_i=K, K_j=K)
    far = match_pair(kps[0], kps[40], K_i=K, K_j=K)
    assert near.is_edge and near.score > 0.25
    assert near.score > mid.score
    assert far.score == 0 and not far.is_edge and len(far.idx) == 0
    assert near.idx.shape == (near.num_inliers, 2) and near.idx.dtype == np.int32
    assert np.array_equal(near.xy_i, kps[0].xy[near.idx[:, 0]])
    assert np.array_equal(near.xy_j, kps[1].xy[near.idx[:, 1]])
    assert 0 <= near.score <= 1


def test_fox_neighbours_vs_most_distant_view(fox):
    _K, _, _, kps, far = fox
    near = match_pair(kps[0], kps[1])
    distant = match_pair(kps[0], kps[far])
    assert near.score > 0.3
    assert distant.score < 0.05


def test_min_inliers_makes_a_non_edge(kitti):
    _, _, kps = kitti
    full = match_pair(kps[0], kps[1])
    m = match_pair(kps[0], kps[1], min_inliers=full.num_inliers + 1)
    assert m.score == 0 and m.num_inliers == full.num_inliers and len(m.idx) == 0 and m.rel_init is None


def test_orb_and_ransac_paths(shared_data):
    root = shared_data / "kitti_seq1" / "image_l"
    a, b = (extract_file(root / f"{i:06d}.png", "orb", NKP, LONG) for i in (0, 1))
    m = match_pair(a, b, ransac="ransac")
    assert m.is_edge and m.score > 0.1


@pytest.mark.parametrize("ransac, threshold", [("lo-ransac", 2.0), ("lo-ransac", 1.0), ("magsac", 1.0),
                                               ("ransac", 2.0)])
@pytest.mark.parametrize("j", [1, 2, 3])
def test_two_view_matches_kitti_ground_truth(kitti, j, ransac, threshold):
    """Every estimator at a threshold it is used with (the default, and the fox spec's MAGSAC at 1 px)."""
    K, poses, kps = kitti
    m = match_pair(kps[0], kps[j], K_i=K, K_j=K, two_view=True, ransac=ransac, threshold=threshold)
    assert m.rel_init is not None and m.rel_init.shape == (7,)
    Ri, Rj = poses[0][:, :3], poses[j][:, :3]
    R_gt = Ri.T @ Rj
    t_gt = Ri.T @ (poses[j][:, 3] - poses[0][:, 3])
    R = quat_to_matrix(m.rel_init[:4].astype(np.float64))
    assert _angle(R.T @ R_gt) < 2.0
    assert np.linalg.norm(m.rel_init[4:]) == pytest.approx(1, abs=1e-5)
    assert _dir_angle(m.rel_init[4:], t_gt) < 10.0  # forward motion: the sign of t is checked


def test_two_view_rotation_sign_on_fox(fox):
    """A 30-degree turn: R_ij must be R_i^T R_j, not its inverse."""
    K, R, C, kps, _ = fox
    m = match_pair(kps[0], kps[10], K_i=K, K_j=K, two_view=True)
    R_gt = R[0].T @ R[10]
    R_est = quat_to_matrix(m.rel_init[:4].astype(np.float64))
    assert _angle(R_gt) > 15
    assert _angle(R_est.T @ R_gt) < 5.0
    assert _angle(R_est @ R_gt) > 20.0
    assert _dir_angle(m.rel_init[4:], R[0].T @ (C[10] - C[0])) < 15.0


def test_invert_rel_and_swapped(kitti):
    K, _, kps = kitti
    m = match_pair(kps[0], kps[2], K_i=K, K_j=K, two_view=True)
    back = invert_rel(invert_rel(m.rel_init))
    assert np.allclose(back, m.rel_init, atol=1e-5)
    s = m.swapped()
    assert np.array_equal(s.idx, m.idx[:, ::-1]) and s.score == m.score
    R = quat_to_matrix(m.rel_init[:4].astype(np.float64))
    R_inv = quat_to_matrix(s.rel_init[:4].astype(np.float64))
    assert np.allclose(R @ R_inv, np.eye(3), atol=1e-5)
    assert np.allclose(R @ s.rel_init[4:] + m.rel_init[4:], 0, atol=1e-5)


def test_an_unknown_estimator_is_refused_naming_the_setting(kitti):
    _, _, kps = kitti
    with pytest.raises(TransCampError, match="unknown method 'prosac'.*lo-ransac, magsac, ransac"):
        match_pair(kps[0], kps[1], ransac="prosac")
    with pytest.raises(TransCampError, match="--ransac: unknown method 'prosac'"):
        GraphSettings(ransac="prosac")
    # a config names the setting as soon as it is read, before any work is done
    assert tuple(RANSAC_METHODS) == TWO_VIEW_ESTIMATORS and METHODS == FEATURE_METHODS
    for key, value in (("graph.ransac", "prosac"), ("graph.features", "surf")):
        with pytest.raises(TransCampError, match=rf"--set {key}={value}: {key}: unknown .*'{value}'"):
            load_config("fox", ["data.root=x", f"{key}={value}"])


def test_no_intrinsics_no_rel_init(kitti):
    _, _, kps = kitti
    assert match_pair(kps[0], kps[1], two_view=True).rel_init is None


def test_ransac_failure_is_a_non_edge_not_a_crash(kitti, monkeypatch):
    """USAC raises cv2.error ('!model.empty()') on some degenerate pairs: that pair is a non-edge."""
    import cv2

    import transcamp.graph.matching as matching

    def failing(*args, **kwargs):
        raise cv2.error("model.empty()")

    monkeypatch.setattr(matching.cv2, "findFundamentalMat", failing)
    monkeypatch.setattr(matching.cv2, "findEssentialMat", failing)
    K, _, kp = kitti
    for kwargs in ({}, {"K_i": K, "K_j": K}):
        m = match_pair(kp[0], kp[1], **kwargs)
        assert not m.is_edge and m.score == 0.0 and len(m.idx) == 0


@pytest.mark.parametrize("case", ["kitti-1", "kitti-3", "fox-1", "fox-10"])
def test_pose_from_essential_chooses_as_recover_pose(kitti, fox, case):
    """The decomposition OpenCV's recoverPose picks, on real pairs with a baseline."""
    import cv2

    from transcamp.graph.matching import _to_normalized, pose_from_essential

    name, j = case.split("-")
    K, kps = (kitti[0], kitti[2]) if name == "kitti" else (fox[0], fox[3])
    a, b = kps[0], kps[int(j)]
    pairs = mutual_ratio_matches(a.desc, b.desc)
    n_i = _to_normalized(a.xy[pairs[:, 0]], a.scaled_intrinsics(K))
    n_j = _to_normalized(b.xy[pairs[:, 1]], b.scaled_intrinsics(K))
    E, mask = cv2.findEssentialMat(n_i, n_j, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-3)
    inl = mask.ravel().astype(bool)
    _, R_cv, t_cv, _ = cv2.recoverPose(E[:3], n_i[inl], n_j[inl], np.eye(3))
    R, t = pose_from_essential(E[:3], n_i[inl], n_j[inl])
    assert np.allclose(R, R_cv) and np.allclose(t, t_cv.ravel())
