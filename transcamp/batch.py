"""Windows of frames -> padded model batches, the same for training and prediction.

A batch is a dict of tensors of B windows padded to N nodes (``docs/architecture.md``): the
view-graph tensors of ``graph.viewgraph.collate``, node features (cached embeddings) or images
(a fine-tuned backbone), the frame order, and in training the targets ``q_gt`` / ``t_gt``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from transcamp.anchors import NO_GEOMETRY
from transcamp.graph.viewgraph import collate, empty_graph


def window_graph(graph_cache, names: Sequence[str]):
    """The ViewGraph of one window; isolated nodes when there is no graph cache (PoseNet)."""
    if graph_cache is None:
        return empty_graph(len(names), 1, list(names))
    return graph_cache.graph(list(names))


def assemble_batch(window_frames: Sequence[Sequence], graphs: Sequence, node_features: Sequence[torch.Tensor],
                   normalizers: Sequence | None = None) -> dict:
    """Model batch from per-window frames, ViewGraphs and ``[n,C]`` features (or ``[n,3,H,W]``
    images, which become ``batch["images"]``, for a model with its own backbone).

    ``normalizers`` (one per window) adds the targets ``q_gt``/``t_gt`` (translation normalised).
    """
    batch = collate(list(graphs))
    B, N = batch["node_mask"].shape
    feats = torch.zeros((B, N) + tuple(node_features[0].shape[1:]), dtype=torch.float32)
    order = torch.zeros(B, N, dtype=torch.long)
    for b, f in enumerate(node_features):
        feats[b, : f.shape[0]] = f
        order[b, : f.shape[0]] = torch.arange(f.shape[0])
    batch["images" if feats.dim() == 5 else "features"], batch["order"] = feats, order
    if normalizers is not None:
        q_gt = torch.zeros(B, N, 4)
        q_gt[..., 0] = 1
        t_gt = torch.zeros(B, N, 3)
        for b, (win, norm) in enumerate(zip(window_frames, normalizers)):
            q = np.stack([f.q for f in win])
            t = np.stack([f.t for f in win])
            if norm is not None:
                t = np.asarray(norm.normalize(t))
            q_gt[b, : len(win)] = torch.as_tensor(q, dtype=torch.float32)
            t_gt[b, : len(win)] = torch.as_tensor(t, dtype=torch.float32)
        batch["q_gt"], batch["t_gt"] = q_gt, t_gt
    return batch


def make_batch(frames: Sequence, windows: Sequence[Sequence[int]], graph_cache, node_features: Sequence[torch.Tensor],
               normalizer=None, targets: bool = False) -> dict:
    """Model batch of ``windows`` (lists of indices into ``frames``) from one graph cache.

    ``node_features[b]`` is the ``[n_b, C]`` feature (or ``[n_b,3,H,W]`` image) of window ``b``'s
    frames; ``graph_cache``
    ``None`` gives graphs of isolated nodes (the PoseNet variant needs no matching);
    ``targets`` adds ``q_gt``/``t_gt`` (translation normalised with ``normalizer``).
    """
    window_frames = [[frames[i] for i in w] for w in windows]
    graphs = [window_graph(graph_cache, [f.name for f in win]) for win in window_frames]
    norms = [normalizer] * len(windows) if targets else None
    return assemble_batch(window_frames, graphs, node_features, norms)


def to_device(batch: dict, device: torch.device | str) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}



def pad_nodes(rows: Sequence[torch.Tensor], shape: tuple, fill=None) -> torch.Tensor:
    """Per-window ``[n_b, ...]`` tensors padded to ``[B, N, ...]`` (zeros, or the row ``fill``)."""
    out = torch.zeros(tuple(shape) + tuple(rows[0].shape[1:]), dtype=rows[0].dtype)
    if fill is not None:
        out[:] = torch.as_tensor(fill, dtype=out.dtype)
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
            anchors.append(torch.as_tensor(part.anchors[rows, pick], dtype=torch.long))
            if part.anchor_geometry is not None:
                geometry.append(torch.as_tensor(part.anchor_geometry[rows, pick]))
    batch = assemble_batch(frames, graphs, feats, norms)
    if anchors:
        batch["anchor_index"] = pad_nodes(anchors, batch["node_mask"].shape)
    if geometry:
        batch["anchor_geom"] = pad_nodes(geometry, batch["node_mask"].shape, NO_GEOMETRY)
    return batch, [[f.name for f in win] for win in frames]

