"""Anchor nodes: each node's pose part starts at the pose of a retrieved training frame.

With ``model.anchor: retrieval`` the network does not regress a pose from appearance alone: it
holds the training frames' descriptors and poses (its *anchor bank*) and starts every node's pose
part ``p_i`` at the pose of the training frame most similar to it, with the difference of the two
descriptors as extra input, so that it regresses a correction to a lookup (docs/model.md,
"Anchors"). At prediction the model retrieves the anchor itself (cosine nearest neighbour, as the
retrieval baseline). In training the query is a training frame, so its own nearest neighbours
are itself and the frames next to it in its walk: :func:`anchor_candidates` leaves those out, so
that training anchors are as far from their query as a test frame's are from it, and the sampler
draws one of the ``topk`` best of the rest per node and step.

With ``model.anchor_geometry`` each (anchor, node) pair is also matched like a view-graph edge
(SIFT, verified; the same cache and settings): the two-view relative rotation turns the anchor's
rotation into the node's starting rotation, and the unit direction from the anchor to the node
and the matching score are node inputs (:func:`pair_geometry`). Then the anchors are chosen
outside the model (:func:`query_anchors`), since the pairs must be matched before the forward
pass. With ``model.anchor_triangulate: k`` a node ranks k anchors (k distinct draws among its
candidates in training, its k most similar training frames in prediction) and the model starts
its centre where their rays meet (docs/model.md, "Anchors").
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from transcamp.batch import NO_GEOMETRY
from transcamp.config_keys import DEFAULTS
from transcamp.errors import TransCampError
from transcamp.graph.cache import GraphCache
from transcamp.graph.prepare import graph_cache_dir, graph_settings, prepare_graph_cache
from transcamp.io import dataset_cache_dir
from transcamp.lazy_torch import torch
from transcamp.windows import sequence_groups

GEOMETRY_DIM = 8
"""Per (anchor, node) pair: the node's rotation relative to the anchor (quaternion, w first), the
unit direction from the anchor to the node in the anchor's camera frame, and the score m."""


def anchor_candidates(frames: Sequence, descriptors, topk: int, exclude: int) -> np.ndarray:
    """``[M, topk]`` training anchors of each training frame, most similar first.

    ``descriptors [M, C]`` (numpy or torch) aligned with ``frames``; a frame's candidates are the
    ``topk`` frames of highest cosine similarity, leaving out the frame itself and the frames of
    its own sequence fewer than ``exclude + 1`` positions away (``exclude=0``: only itself). Where
    fewer remain, the list repeats its last entries; a frame with none left (a short walk alone in
    the split) leaves out only itself.
    """
    if isinstance(topk, bool) or not isinstance(topk, (int, np.integer)) or topk < 1:
        raise TransCampError(f"train.anchor_topk must be an integer >= 1, got {topk!r}")
    if isinstance(exclude, bool) or not isinstance(exclude, (int, np.integer)) or exclude < 0:
        raise TransCampError(f"train.anchor_exclude must be an integer >= 0, got {exclude!r}")
    if hasattr(descriptors, "detach"):
        descriptors = descriptors.detach().cpu().numpy()
    desc = np.asarray(descriptors, dtype=np.float64)
    if desc.ndim != 2 or desc.shape[0] != len(frames):
        raise TransCampError(f"anchor candidates need one descriptor per frame: {desc.shape} for {len(frames)} frames")
    unit = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    plain = unit @ unit.T
    np.fill_diagonal(plain, -np.inf)
    if not np.isfinite(plain).any(axis=1).all():
        raise TransCampError("anchor candidates need at least two training frames")
    sim = plain.copy()
    for members in sequence_groups(frames):
        pos = np.asarray(members)
        rank = np.arange(len(members))
        block = sim[np.ix_(pos, pos)]
        block[np.abs(rank[:, None] - rank[None, :]) <= exclude] = -np.inf
        sim[np.ix_(pos, pos)] = block
    lonely = ~np.isfinite(sim).any(axis=1)   # a short walk alone in its split: only itself is left out
    sim[lonely] = plain[lonely]
    order = np.argsort(-sim, axis=1, kind="stable")[:, :topk]
    allowed = np.isfinite(np.take_along_axis(sim, order, axis=1))
    for k in range(1, order.shape[1]):
        order[:, k] = np.where(allowed[:, k], order[:, k], order[:, k - 1])
    return order.astype(np.int64)


def attach_anchors(model, parts: Sequence, train_cfg: dict, cache_root=None, graph_cfg: dict | None = None,
                   progress: bool = True) -> None:
    """Give an anchored model (``model.anchor``) its bank and the run's part its training candidates
    (with ``model.anchor_geometry``, also their matched geometry, in ``cache_root`` with ``graph_cfg``).

    The bank is the training split's plain cached features with its poses (translation
    normalised as the network regresses it); ``train.anchor_topk`` / ``train.anchor_exclude``
    choose the candidates (:func:`anchor_candidates`). A model without anchors is left alone.
    """
    if not getattr(model, "anchored", False):
        return
    if len(parts) != 1:
        raise TransCampError(f"model.anchor trains on one dataset, this config has {len(parts)}: the anchor bank "
                             "holds one scene's training frames")
    part = parts[0]
    feats = part.train_feats[0]
    q = np.stack([f.q for f in part.train])
    t = np.asarray(part.normalizer.normalize(np.stack([f.t for f in part.train])))
    model.set_anchors(feats, q, t)
    defaults = DEFAULTS["train"]  # (a run's config.yaml is read as written: keys may be missing)
    topk = int(train_cfg.get("anchor_topk", defaults["anchor_topk"]))
    draws = max(1, int(getattr(model, "anchor_triangulate", 0)))
    if draws > topk:
        raise TransCampError(f"model.anchor_triangulate {draws} needs train.anchor_topk >= {draws} (each training "
                             f"node triangulates from that many of its {topk} candidates)")
    part.anchors = anchor_candidates(part.train, feats, topk,
                                     int(train_cfg.get("anchor_exclude", defaults["anchor_exclude"])))
    part.anchor_draws = draws
    if getattr(model, "anchor_geometry", False):
        part.anchor_geometry = training_geometry(part, cache_root, graph_cfg, progress)


def pair_geometry(cache, pairs: Sequence[tuple[str, str]]) -> np.ndarray:
    """``[n, 8]`` geometry (:data:`GEOMETRY_DIM`) of ``(anchor name, node name)`` pairs matched in
    ``cache``; :data:`NO_GEOMETRY` (identity, no direction, score 0) where the pair has no verified
    two-view pose."""
    out = np.tile(NO_GEOMETRY, (len(pairs), 1))
    for k, (a, b) in enumerate(pairs):
        m = cache.match(a, b)
        if m is not None and m.rel_init is not None:
            out[k, :7] = m.rel_init
            out[k, 7] = m.score
    return out


def _candidate_pairs(anchor_frames: Sequence, nodes: Sequence, index: np.ndarray) -> list[tuple[str, str]]:
    return [(anchor_frames[j].name, nodes[i].name) for i in range(index.shape[0]) for j in index[i]]


def _match_pairs(nodes: Sequence, anchor_frames: Sequence, index: np.ndarray, cache_root, graph_cfg: dict,
                 progress: bool, sources: Sequence[tuple[Path, list[tuple[str, str]]]] = (),
                 persist: bool = True) -> np.ndarray:
    """Match every node with its anchors ``index [M,k]`` and read back their geometry ``[M,k,8]``.

    ``sources``: graph cache folders that may hold some of the frames' features already, each with
    its ``(name there, name here)`` pairs (:meth:`GraphCache.adopt_features`); ``persist=False``:
    write no match files (a cache thrown away afterwards). The pairs always get their two-view
    poses, whatever ``graph.two_view`` says of the windows' edges: the geometry is those poses, and
    without them every anchor's start silently fell back to its raw pose."""
    graph_cfg = {**graph_cfg, "two_view": True}
    used = sorted({int(j) for j in index.flatten()})
    frames = {f.name: f for f in [anchor_frames[j] for j in used] + list(nodes)}
    pairs = _candidate_pairs(anchor_frames, nodes, index)
    wanted = sorted({(a, b) if a <= b else (b, a) for a, b in pairs if a != b})
    if sources:
        target = GraphCache(graph_cache_dir(list(frames.values()), cache_root), graph_settings(graph_cfg),
                            frames=list(frames.values()))
        for folder, names in sources:
            target.adopt_features(folder, [(there, here) for there, here in names if here in frames])
    cache = prepare_graph_cache(list(frames.values()), cache_root, graph_cfg, progress=progress, pairs=wanted,
                                summary=False, keep=True, persist=persist)
    return pair_geometry(cache, pairs).reshape(index.shape[0], index.shape[1], GEOMETRY_DIM)


def training_geometry(part, cache_root, graph_cfg: dict, progress: bool = True) -> np.ndarray:
    """``[M,K,8]`` geometry of every training frame with each of its anchor candidates (``part.anchors``)."""
    return _match_pairs(part.train, part.train, part.anchors, cache_root, graph_cfg, progress)


def query_anchors(model, frames: Sequence, descriptors, anchor_frames: Sequence | None,
                  cache_root, graph_cfg: dict, progress: bool = False,
                  anchor_cache_root=None, persist: bool = True) -> tuple | None:
    """Anchors of ``frames`` for :func:`transcamp.predict.predict_frames` (``anchors=``), or None when
    the model retrieves its own (no ``model.anchor_geometry``).

    ``(index [M,k], geometry [M,k,8])``: each frame's ``model.anchors_per_node()`` most similar training
    frames and the two-view geometry of each pair, matched in the training dataset's graph cache.
    ``anchor_frames`` is the run's training split, in the bank's order. Frames from another folder
    (``localize``) are matched under names prefixed with a digest of their folder, so that they
    never collide with a training frame of the same relative name. Their features, and the
    training frames' when ``anchor_cache_root`` (the run's own cache) holds them, are taken from
    those caches instead of being extracted again. ``persist=False``: the pairs' match files are
    not written (``cache_root`` is thrown away afterwards).
    """
    if not getattr(model, "anchor_geometry", False):
        return None
    if anchor_frames is None or len(anchor_frames) != model.anchor_feat.shape[0]:
        got = "none" if anchor_frames is None else len(anchor_frames)
        raise TransCampError(f"this run's anchors are matched with its training images: expected its "
                             f"{model.anchor_feat.shape[0]} training frames, got {got}")
    desc = descriptors if descriptors.ndim == 2 else descriptors[0]
    arrays = getattr(model, "takes_arrays", False)
    if arrays:
        index = model.nearest_anchors(np.asarray(desc), model.anchors_per_node())
    else:
        index = model.nearest_anchors(desc.to(model.anchor_feat.device), model.anchors_per_node()).cpu().numpy()
    nodes = list(frames)
    folder = dataset_cache_dir(Path("."), nodes)  # (only compared: which dataset the frames come from)
    sources = []
    if folder != dataset_cache_dir(Path("."), anchor_frames):
        digest = hashlib.sha1(str(folder).encode()).hexdigest()[:10]
        nodes = [dataclasses.replace(f, name=f"@{digest}/{f.name}") for f in nodes]
        sources.append((graph_cache_dir(frames, cache_root), [(f.name, n.name) for f, n in zip(frames, nodes)]))
        if anchor_cache_root is not None:
            own = graph_cache_dir(anchor_frames, anchor_cache_root)
            sources.append((own, [(f.name, f.name) for f in anchor_frames]))
    geometry = _match_pairs(nodes, anchor_frames, index, cache_root, graph_cfg, progress, sources, persist)
    return (index, geometry) if arrays else (torch.as_tensor(index), torch.as_tensor(geometry))
