"""Windows of frames -> padded model batches, the same for training and prediction.

A batch is a dict of B windows padded to N nodes (``docs/architecture.md``): the view-graph
arrays of ``graph.viewgraph.collate``, node features (cached embeddings) or images (a fine-tuned
backbone), the frame order, and in training the targets ``q_gt`` / ``t_gt``. It is assembled in
numpy (:func:`assemble_arrays`, what an exported network in ONNX Runtime reads) and handed to a
PyTorch model as tensors (:func:`to_tensors`). Prediction holds it as a :class:`WindowBatch`
(:func:`window_batch`) and an engine answers it with :class:`NodeOutputs` (``predict.Engine``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from transcamp.graph.viewgraph import collate, empty_graph
from transcamp.lazy_torch import torch

# the two-view geometry ``qw qx qy qz dx dy dz m`` of an anchor without a verified match: padding too
NO_GEOMETRY = np.array([1, 0, 0, 0, 0, 0, 0, 0], dtype=np.float32)


def window_graph(graph_cache, names: Sequence[str]):
    """The ViewGraph of one window; isolated nodes when there is no graph cache (PoseNet)."""
    if graph_cache is None:
        return empty_graph(len(names), 1, list(names))
    return graph_cache.graph(list(names))


def assemble_arrays(window_frames: Sequence[Sequence], graphs: Sequence, node_features: Sequence,
                    normalizers: Sequence | None = None) -> dict:
    """Model batch (numpy arrays) from per-window frames, ViewGraphs and ``[n,C]`` features (or
    ``[n,3,H,W]`` images, which become ``batch["images"]``, for a model with its own backbone);
    features may be numpy arrays or CPU tensors.

    ``normalizers`` (one per window) adds the targets ``q_gt``/``t_gt`` (translation normalised).
    """
    batch = collate(list(graphs))
    B, N = batch["node_mask"].shape
    feats = np.zeros((B, N) + tuple(node_features[0].shape[1:]), dtype=np.float32)
    order = np.zeros((B, N), dtype=np.int64)
    for b, f in enumerate(node_features):
        feats[b, : f.shape[0]] = np.asarray(f)
        order[b, : f.shape[0]] = np.arange(f.shape[0])
    batch["images" if feats.ndim == 5 else "features"], batch["order"] = feats, order
    if normalizers is not None:
        q_gt = np.zeros((B, N, 4), np.float32)
        q_gt[..., 0] = 1
        t_gt = np.zeros((B, N, 3), np.float32)
        for b, (win, norm) in enumerate(zip(window_frames, normalizers)):
            q = np.stack([f.q for f in win])
            t = np.stack([f.t for f in win])
            if norm is not None:
                t = np.asarray(norm.normalize(t))
            q_gt[b, : len(win)] = q
            t_gt[b, : len(win)] = t
        batch["q_gt"], batch["t_gt"] = q_gt, t_gt
    return batch


def assemble_batch(window_frames: Sequence[Sequence], graphs: Sequence, node_features: Sequence,
                   normalizers: Sequence | None = None) -> dict:
    """:func:`assemble_arrays` as torch tensors."""
    return to_tensors(assemble_arrays(window_frames, graphs, node_features, normalizers))


def make_batch(frames: Sequence, windows: Sequence[Sequence[int]], graph_cache, node_features: Sequence,
               normalizer=None, targets: bool = False, arrays: bool = False) -> dict:
    """Model batch of ``windows`` (lists of indices into ``frames``) from one graph cache.

    ``node_features[b]`` is the ``[n_b, C]`` feature (or ``[n_b,3,H,W]`` image) of window ``b``'s
    frames; ``graph_cache``
    ``None`` gives graphs of isolated nodes (the PoseNet variant needs no matching);
    ``targets`` adds ``q_gt``/``t_gt`` (translation normalised with ``normalizer``); ``arrays``
    keeps the numpy arrays (:func:`assemble_arrays`) instead of tensors.
    """
    window_frames = [[frames[i] for i in w] for w in windows]
    graphs = [window_graph(graph_cache, [f.name for f in win]) for win in window_frames]
    norms = [normalizer] * len(windows) if targets else None
    batch = assemble_arrays(window_frames, graphs, node_features, norms)
    return batch if arrays else to_tensors(batch)


@dataclass
class WindowBatch:
    """The numpy arrays of ``B`` windows padded to ``N`` nodes, what every engine predicts from.

    The view graph (``graph.viewgraph.collate``), node ``features [B,N,C]`` (cached embeddings) or
    ``images [B,N,3,H,W]`` (a model with its own backbone), the frame ``order [B,N]``, and for a
    model that matches its anchors ``anchor_index [B,N,k]`` with their ``anchor_geom [B,N,k,8]``.
    """

    node_mask: np.ndarray
    adj: np.ndarray
    edge_mask: np.ndarray
    corr: np.ndarray
    corr_mask: np.ndarray
    rel_init: np.ndarray
    num_inliers: np.ndarray
    order: np.ndarray
    features: np.ndarray | None = None
    images: np.ndarray | None = None
    anchor_index: np.ndarray | None = None
    anchor_geom: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The batch as the dict a model reads (absent inputs left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


@dataclass
class NodeOutputs:
    """An engine's answer to a :class:`WindowBatch`: ``q [B,N,4]``, ``t [B,N,3]`` in world units
    when ``world`` (else normalised by the run's ``PoseNormalizer``), the final ``attention
    [B,N,N]`` where the network has one, and per-node extras (the retrieval baseline's
    ``retrieved`` training image and its ``similarity``)."""

    q: np.ndarray
    t: np.ndarray
    world: bool
    attention: np.ndarray | None = None
    per_node: dict[str, np.ndarray] = field(default_factory=dict)


def window_batch(frames: Sequence, windows: Sequence[Sequence[int]], graph_cache, node_features: Sequence,
                 anchors: tuple | None = None) -> WindowBatch:
    """The :class:`WindowBatch` of ``windows`` (lists of indices into ``frames``): as
    :func:`make_batch` without targets, plus each node's anchors from ``anchors``
    (``anchors.query_anchors``: ``(index [M,k], geometry [M,k,8])`` over ``frames``)."""
    arrays = make_batch(frames, windows, graph_cache, node_features, arrays=True)
    if anchors is not None:
        shape = arrays["node_mask"].shape
        arrays["anchor_index"] = pad_nodes([anchors[0][w] for w in windows], shape)
        arrays["anchor_geom"] = pad_nodes([anchors[1][w] for w in windows], shape, NO_GEOMETRY)
    return WindowBatch(**arrays)


def to_tensors(batch: dict) -> dict:
    """The numpy arrays of a batch as torch tensors (shared memory, no copy)."""
    return {k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v) for k, v in batch.items()}


def to_device(batch: dict, device: torch.device | str) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}



def pad_nodes(rows: Sequence[np.ndarray], shape: tuple, fill=None) -> np.ndarray:
    """Per-window ``[n_b, ...]`` arrays padded to ``[B, N, ...]`` (zeros, or the row ``fill``)."""
    rows = [np.asarray(r) for r in rows]
    out = np.zeros(tuple(shape) + rows[0].shape[1:], dtype=rows[0].dtype)
    if fill is not None:
        out[:] = np.asarray(fill, dtype=out.dtype)
    for b, r in enumerate(rows):
        out[b, : r.shape[0]] = r
    return out


def batch_from_items(parts: list, items) -> tuple[dict, list[list[str]]]:
    """The training batch of sampler items and, per window, its frame names.

    Nodes carry cached features, or images when the backbone is fine-tuned; with anchor picks the
    batch has ``anchor_index [B,N]``, each node's anchor among the training frames (padding: 0), or
    ``[B,N,k]`` with k picks per node (``part.anchor_draws``)."""
    frames, graphs, feats, norms, anchors, geometry = [], [], [], [], [], []
    for p, w, sel, pick in items:
        part = parts[p]
        win = [part.train[i] for i in w]
        frames.append(win)
        graphs.append(window_graph(part.graph, [f.name for f in win]))
        if part.images is not None:
            feats.append(part.images(win, sel))
        else:
            feats.append(part.train_feats[torch.as_tensor(sel), torch.as_tensor(w)])
        norms.append(part.normalizer)
        if pick is not None:
            rows = np.asarray(w).reshape((-1,) + (1,) * (np.ndim(pick) - 1))  # a list of picks per node: [n, k]
            anchors.append(np.asarray(part.anchors[rows, pick], dtype=np.int64))
            if part.anchor_geometry is not None:
                geometry.append(np.asarray(part.anchor_geometry[rows, pick]))
    batch = assemble_arrays(frames, graphs, feats, norms)
    if anchors:
        batch["anchor_index"] = pad_nodes(anchors, batch["node_mask"].shape)
    if geometry:
        batch["anchor_geom"] = pad_nodes(geometry, batch["node_mask"].shape, NO_GEOMETRY)
    return to_tensors(batch), [[f.name for f in win] for win in frames]

