"""The view graph of one window (dense ``N x N``) and the padded batch the model consumes.

``scores`` holds ``m_ij`` (0 on non-edges, 1 on the diagonal); ``edge_mask`` is True on verified
edges and self loops; ``corr`` holds up to ``Kc`` verified correspondences per edge as
``(x_i, y_i, x_j, y_j)`` in ``[-1, 1]`` (``align_corners=False`` convention of each image), chosen
deterministically: all when an edge has at most ``Kc``, else ``Kc`` evenly spaced along the inliers
sorted by keypoint index in the first image of the pair as matched (keypoints are sorted strongest
first, so the sample spans strong and weak keypoints). ``(j, i)`` holds the same sample swapped.
The diagonal has no correspondences (``corr_mask`` False). ``rel_init`` is the identity
``(1,0,0,0,0,0,0)`` unless two-view initialisation gave ``T_ij``; ``(j, i)`` then holds its inverse.

:func:`collate` pads windows to the largest ``N``: padded nodes have ``node_mask`` False, no edges
and **no self loops** (``edge_mask`` all False on their rows and columns, ``adj`` 0), identity
``rel_init`` and no correspondences.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from transcamp.errors import TransCampError
from transcamp.graph.features import Keypoints, normalize_xy
from transcamp.graph.matching import PairMatch, match_pair

FIELDS = ("scores", "edge_mask", "corr", "corr_mask", "rel_init", "num_inliers")


@dataclass
class ViewGraph:
    """One window of ``N`` frames (see module docstring for each array)."""

    scores: np.ndarray
    edge_mask: np.ndarray
    corr: np.ndarray
    corr_mask: np.ndarray
    rel_init: np.ndarray
    num_inliers: np.ndarray
    names: list[str] = field(default_factory=list)

    @property
    def num_nodes(self) -> int:
        return int(self.scores.shape[0])

    @property
    def num_edges(self) -> int:
        """Undirected edges, self loops excluded."""
        return int((np.triu(self.edge_mask, 1)).sum())

    def equals(self, other: ViewGraph) -> bool:
        """Exact equality of every array and of the names."""
        return self.names == other.names and all(
            np.array_equal(getattr(self, f), getattr(other, f)) for f in FIELDS
        )


def sample_indices(m: int, kc: int) -> np.ndarray:
    """Deterministic sample of ``min(m, kc)`` positions out of ``m``, evenly spaced."""
    if m <= kc:
        return np.arange(m)
    return np.round(np.linspace(0, m - 1, kc)).astype(np.int64)


def empty_graph(n: int, kc: int = 32, names: list[str] | None = None) -> ViewGraph:
    """A graph of ``n`` isolated nodes (self loops only)."""
    rel = np.zeros((n, n, 7), np.float32)
    rel[..., 0] = 1
    return ViewGraph(
        np.eye(n, dtype=np.float32),
        np.eye(n, dtype=bool),
        np.zeros((n, n, kc, 4), np.float32),
        np.zeros((n, n, kc), bool),
        rel,
        np.zeros((n, n), np.int32),
        list(names or []),
    )


def build_graph(
    sizes: list[tuple[int, int]],
    matches: dict[tuple[int, int], PairMatch],
    kc: int = 32,
    names: list[str] | None = None,
) -> ViewGraph:
    """Assemble a window from per-pair matches.

    ``sizes[i]`` is the ``(w, h)`` of frame i's feature image; ``matches[(i, j)]`` with ``i < j`` are
    the matches of the pair (missing pairs are non-edges).
    """
    if kc < 1:
        raise TransCampError(f"corr_per_edge must be positive, got {kc}")
    n = len(sizes)
    g = empty_graph(n, kc, names)
    for (i, j), m in matches.items():
        if not (0 <= i < j < n):
            raise TransCampError(f"build_graph: pair ({i}, {j}) must satisfy 0 <= i < j < {n}")
        g.num_inliers[i, j] = g.num_inliers[j, i] = m.num_inliers
        if not m.is_edge:
            continue
        g.scores[i, j] = g.scores[j, i] = np.float32(m.score)
        g.edge_mask[i, j] = g.edge_mask[j, i] = True
        sel = sample_indices(len(m.idx), kc)
        a, b = normalize_xy(m.xy_i[sel], sizes[i]), normalize_xy(m.xy_j[sel], sizes[j])
        k = len(sel)
        g.corr[i, j, :k] = np.concatenate([a, b], 1)
        g.corr[j, i, :k] = np.concatenate([b, a], 1)
        g.corr_mask[i, j, :k] = g.corr_mask[j, i, :k] = True
        if m.rel_init is not None:
            g.rel_init[i, j] = m.rel_init
            g.rel_init[j, i] = m.rel_inverse
    return g


def graph_from_keypoints(
    keypoints: list[Keypoints], kc: int = 32, names: list[str] | None = None, **match_kwargs
) -> ViewGraph:
    """Match every pair of a window directly (no cache); ``match_kwargs`` go to ``match_pair``."""

    matches = {
        (i, j): match_pair(keypoints[i], keypoints[j], **match_kwargs)
        for i in range(len(keypoints))
        for j in range(i + 1, len(keypoints))
    }
    return build_graph([kp.size for kp in keypoints], matches, kc, names)


def collate(graphs: list[ViewGraph]) -> dict:
    """Pad windows to the largest ``N`` -> dict of numpy arrays (the model batch's graph part).

    Keys: ``node_mask [B,N]`` bool, ``adj [B,N,N]`` float32, ``edge_mask [B,N,N]`` bool,
    ``corr [B,N,N,Kc,4]`` float32, ``corr_mask [B,N,N,Kc]`` bool, ``rel_init [B,N,N,7]`` float32,
    ``num_inliers [B,N,N]`` int32.
    """

    if not graphs:
        raise TransCampError("collate: empty list of graphs")
    kcs = {g.corr.shape[2] for g in graphs}
    if len(kcs) != 1:
        raise TransCampError(f"collate: graphs have different corr_per_edge sizes {sorted(kcs)}")
    kc = kcs.pop()
    B, N = len(graphs), max(g.num_nodes for g in graphs)
    node_mask = np.zeros((B, N), bool)
    adj = np.zeros((B, N, N), np.float32)
    edge_mask = np.zeros((B, N, N), bool)
    corr = np.zeros((B, N, N, kc, 4), np.float32)
    corr_mask = np.zeros((B, N, N, kc), bool)
    rel = np.zeros((B, N, N, 7), np.float32)
    rel[..., 0] = 1
    inl = np.zeros((B, N, N), np.int32)
    for b, g in enumerate(graphs):
        n = g.num_nodes
        node_mask[b, :n] = True
        adj[b, :n, :n] = g.scores
        edge_mask[b, :n, :n] = g.edge_mask
        corr[b, :n, :n] = g.corr
        corr_mask[b, :n, :n] = g.corr_mask
        rel[b, :n, :n] = g.rel_init
        inl[b, :n, :n] = g.num_inliers
    out = {
        "node_mask": node_mask,
        "adj": adj,
        "edge_mask": edge_mask,
        "corr": corr,
        "corr_mask": corr_mask,
        "rel_init": rel,
        "num_inliers": inl,
    }
    return out
