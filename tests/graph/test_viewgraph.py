"""ViewGraph assembly and the padded batch (collate) on real KITTI frames."""

from __future__ import annotations

import numpy as np
import pytest

from transcamp.errors import TransCampError
from transcamp.graph.features import extract_file
from transcamp.graph.matching import match_pair
from transcamp.graph.viewgraph import build_graph, collate, empty_graph, graph_from_keypoints, sample_indices
from transcamp.poses import quat_multiply

IDS = (0, 1, 2, 3, 40)


@pytest.fixture(scope="module")
def kitti(shared_data):
    root = shared_data / "kitti_seq1"
    K = np.array((root / "calib.txt").read_text().split("\n")[0].split()[:12], float).reshape(3, 4)[:, :3]
    kps = [extract_file(root / "image_l" / f"{i:06d}.png", "sift", 512, 320) for i in IDS]
    return K, kps


@pytest.fixture(scope="module")
def graph(kitti):
    K, kps = kitti
    return graph_from_keypoints(kps, kc=16, names=[str(i) for i in IDS], K_i=K, K_j=K, two_view=True)


def test_adjacency_symmetric_with_unit_diagonal(graph):
    n = len(IDS)
    assert graph.scores.shape == (n, n) and graph.scores.dtype == np.float32
    assert np.array_equal(graph.scores, graph.scores.T)
    assert np.array_equal(np.diag(graph.scores), np.ones(n, np.float32))
    assert np.array_equal(graph.edge_mask, graph.edge_mask.T) and graph.edge_mask.diagonal().all()
    assert ((graph.scores > 0) == graph.edge_mask).all()
    assert graph.scores[0, 1] > graph.scores[0, 3] > 0
    assert not graph.edge_mask[0, 4] and graph.scores[0, 4] == 0  # frame 0 vs 40
    assert graph.num_edges == int(np.triu(graph.edge_mask, 1).sum())


def test_correspondences_sampled_normalised_and_swapped(graph, kitti):
    K, kps = kitti
    kc = 16
    assert graph.corr.shape == (5, 5, kc, 4) and graph.corr_mask.shape == (5, 5, kc)
    assert not graph.corr_mask[np.arange(5), np.arange(5)].any()
    assert (np.abs(graph.corr[graph.corr_mask]) <= 1).all()
    assert (graph.corr[~graph.corr_mask] == 0).all()
    for i, j in zip(*np.nonzero(np.triu(graph.edge_mask, 1))):
        k = graph.corr_mask[i, j].sum()
        assert k == min(kc, graph.num_inliers[i, j])
        assert np.array_equal(graph.corr[j, i, :k], graph.corr[i, j, :k][:, [2, 3, 0, 1]])
    m = match_pair(kps[0], kps[1], K_i=K, K_j=K, two_view=True)  # verified as the graph verified it
    w, _h = kps[0].size
    px = (graph.corr[0, 1, :, 0] + 1) * w / 2 - 0.5
    assert np.allclose(px[graph.corr_mask[0, 1]], m.xy_i[sample_indices(len(m.idx), kc), 0], atol=1e-3)


def test_rel_init_identity_and_inverse(graph):
    ident = np.array([1, 0, 0, 0, 0, 0, 0], np.float32)
    assert (graph.rel_init[~graph.edge_mask] == ident).all()
    assert (graph.rel_init[np.arange(5), np.arange(5)] == ident).all()
    q01, q10 = graph.rel_init[0, 1, :4].astype(np.float64), graph.rel_init[1, 0, :4].astype(np.float64)
    assert np.allclose(np.abs(quat_multiply(q01, q10)), [1, 0, 0, 0], atol=1e-5)
    assert not np.allclose(graph.rel_init[0, 1], ident)


def test_sample_indices_deterministic_and_spread():
    assert np.array_equal(sample_indices(5, 8), np.arange(5))
    s = sample_indices(100, 8)
    assert len(s) == 8 and s[0] == 0 and s[-1] == 99 and len(set(s)) == 8
    assert np.array_equal(s, sample_indices(100, 8))


def test_missing_pairs_are_non_edges(kitti):
    _, kps = kitti
    m = match_pair(kps[0], kps[1])
    g = build_graph([kp.size for kp in kps[:3]], {(0, 1): m}, kc=8)
    assert g.edge_mask[0, 1] and not g.edge_mask[0, 2] and not g.edge_mask[1, 2]
    with pytest.raises(TransCampError):
        build_graph([kp.size for kp in kps[:3]], {(1, 0): m})


def test_collate_pads_with_masks(graph):
    small = empty_graph(2, kc=16)
    b = collate([graph, small])
    assert b["node_mask"].shape == (2, 5) and b["node_mask"].dtype == np.bool_
    assert b["node_mask"][1].tolist() == [True, True, False, False, False]
    assert b["adj"].shape == (2, 5, 5) and b["adj"].dtype == np.float32
    np.testing.assert_array_equal(b["adj"][0], graph.scores)
    assert b["adj"][1].diagonal().tolist() == [1, 1, 0, 0, 0]
    assert not b["edge_mask"][1, 2:].any() and not b["edge_mask"][1, :, 2:].any()
    assert b["edge_mask"][1, :2, :2].diagonal().all()
    assert b["corr"].shape == (2, 5, 5, 16, 4) and b["corr_mask"].shape == (2, 5, 5, 16)
    assert not b["corr_mask"][1].any()
    assert b["rel_init"].shape == (2, 5, 5, 7)
    assert (b["rel_init"][1, 3, 4] == np.array([1.0, 0, 0, 0, 0, 0, 0])).all()
    np.testing.assert_array_equal(b["adj"], b["adj"].transpose(0, 2, 1))


def test_collate_rejects_mixed_kc_and_empty(graph):
    with pytest.raises(TransCampError):
        collate([graph, empty_graph(2, kc=4)])
    with pytest.raises(TransCampError):
        collate([])
