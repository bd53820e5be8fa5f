"""The one prediction path: frames -> windows -> padded batches -> localizer -> poses in world units.

Training validation, ``transcamp eval``, ``transcamp localize`` and the benchmarks all call
:func:`predict_frames`. Every localizer answers one interface, ``model(batch) -> dict``: the
networks return ``q`` and a normalised ``t``; the retrieval baseline returns ``t_world`` (its
poses are world units already) and the index of the training image it retrieved. A PyTorch
localizer gets tensors on its device; one with ``takes_arrays = True`` (``exported.ExportedLocalizer``,
a run's network in ONNX Runtime) gets the numpy batch and returns numpy arrays, and then
nothing here imports torch.

Windows come from ``windows.test_windows`` (sequential data: every frame in exactly one window,
so every frame gets exactly one prediction) or, for unordered sets (``graph.unordered``), from
``windows.neighbour_windows`` over the frames' descriptors, each frame taking the prediction of
the window it anchors.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from tqdm import tqdm

from transcamp.batch import NO_GEOMETRY, make_batch, pad_nodes, to_device, to_tensors
from transcamp.errors import TransCampError
from transcamp.lazy_torch import torch
from transcamp.poses import quat_canonical, quat_normalize
from transcamp.windows import neighbour_windows, test_windows

# per-node outputs of a localizer that predictions keep, one value per frame
PER_FRAME_OUTPUTS = ("retrieved", "similarity")

def inference_windows(frames: Sequence, window_size: int, skip: int = 1, embeddings=None,
                      unordered: bool = False) -> tuple[list[list[int]], list[list[int]]]:
    """(windows, for each window the positions whose prediction is kept).

    Sequential frames: ``test_windows`` (all positions kept). ``unordered`` sets:
    ``neighbour_windows`` on ``embeddings``, keeping only each window's anchor (first) frame.
    """
    if unordered and len(frames) > 1 and window_size > 1:
        if embeddings is None:
            raise TransCampError("unordered windows need one descriptor per frame")
        desc = embeddings if embeddings.ndim == 2 else embeddings[0]
        windows = [list(map(int, w)) for w in neighbour_windows(np.asarray(desc), window_size)]
        return windows, [[0] for _ in windows]
    windows = [list(map(int, w)) for w in test_windows(frames, window_size, skip)]
    return windows, [list(range(len(w))) for w in windows]


def _numpy_outputs(model, device):
    """``batch (numpy) -> outputs (numpy)`` of a localizer (see the module docstring)."""
    if getattr(model, "takes_arrays", False):
        return model
    device = torch.device(device)

    def run(batch: dict) -> dict:
        with torch.no_grad():
            out = model(to_device(to_tensors(batch), device))
        half = (torch.float16, torch.bfloat16)  # (AMP) read as float32
        return {k: (v.float() if v.dtype in half else v).cpu().numpy() for k, v in out.items()
                if isinstance(v, torch.Tensor)}

    return run


def predict_frames(model, frames: Sequence, graph_cache, embeddings, normalizer,
                   window_size: int, skip: int = 1, device="cpu",
                   batch_windows: int = 8, progress: bool = False,
                   unordered: bool = False, images=None, anchors=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Predict the pose of every frame exactly once.

    ``embeddings [M,C]`` aligned with ``frames``; ``graph_cache`` a ``prepare.GraphCache`` holding
    the frames (``None`` for variants without a graph); ``normalizer`` the run's
    ``PoseNormalizer``. Returns ``q [M,4]`` (w-first, unit, w >= 0), ``t [M,3]`` in world units
    (float64 numpy) and ``extras``: ``no_edge [M]`` bool (the frame had no edge in its window),
    ``windows`` (list of index lists), ``attention`` (per window ``[n,n]`` numpy, or None),
    ``edges`` (per window ``[n,n]`` bool edge mask of the input graph). ``unordered``: windows of
    each frame and its most similar frames (``neighbour_windows``) instead of capture order.
    ``images`` (a ``preprocess.FrameImages``) feeds images instead of ``embeddings`` to a model
    with a fine-tuned backbone of its own; ``embeddings`` then only order unordered windows.
    ``anchors`` (``anchors.query_anchors``: ``(index [M,k], geometry [M,k,8])``) gives each frame its
    anchors, for a model that reads their two-view geometry (``model.anchor_geometry``).
    """
    frames = list(frames)
    if not frames:
        raise TransCampError("predict_frames: no frames to predict")
    if embeddings.ndim == 3:
        embeddings = embeddings[0]
    if embeddings.shape[0] != len(frames):
        raise TransCampError(f"predict_frames: {embeddings.shape[0]} embeddings for {len(frames)} frames")
    if getattr(model, "backbone", None) is not None and images is None:
        raise TransCampError("predict_frames: this model fine-tuned its backbone and needs the frames' images "
                             "(images=FrameImages(...), e.g. data.image_source(config))")
    if getattr(model, "anchor_geometry", False) and anchors is None:
        raise TransCampError("predict_frames: this model reads its anchors' two-view geometry: pass "
                             "anchors=anchors.query_anchors(...)")
    if anchors is not None and (anchors[0].shape[0] != len(frames) or anchors[1].shape[:2] != anchors[0].shape):
        raise TransCampError(f"predict_frames: anchors for {anchors[0].shape[0]} frames, expected {len(frames)}")
    call = _numpy_outputs(model, device)
    windows, keep = inference_windows(frames, window_size, skip, embeddings, unordered)
    M = len(frames)
    q_out = np.full((M, 4), np.nan)
    t_out = np.full((M, 3), np.nan)
    no_edge = np.zeros(M, bool)
    attention: list[np.ndarray | None] = []
    edges: list[np.ndarray] = []
    per_frame: dict[str, np.ndarray] = {}  # extra per-node outputs (retrieval: retrieved, similarity)
    was_training = getattr(model, "training", False)
    model.eval()
    try:
        starts = range(0, len(windows), batch_windows)
        if progress:
            starts = tqdm(starts, desc="predict", unit="batch", leave=False)
        for start in starts:
            chunk = windows[start:start + batch_windows]
            feats = [images([frames[i] for i in w]) if images is not None else embeddings[w] for w in chunk]
            batch = make_batch(frames, chunk, graph_cache, feats, arrays=True)
            if anchors is not None:
                batch["anchor_index"] = pad_nodes([anchors[0][w] for w in chunk], batch["node_mask"].shape)
                batch["anchor_geom"] = pad_nodes([anchors[1][w] for w in chunk], batch["node_mask"].shape, NO_GEOMETRY)
            out = call(batch)
            q = out["q"].astype(np.float32)
            world = "t_world" in out
            t = np.asarray(out["t_world"] if world else out["t"], dtype=np.float64)
            node_extras = {k: v for k, v in out.items() if k in PER_FRAME_OUTPUTS}
            att = out.get("attention")
            em = batch["edge_mask"]
            for b, w in enumerate(chunk):
                n = len(w)
                off_diag = em[b, :n, :n] & ~np.eye(n, dtype=bool)
                for pos in keep[start + b]:
                    i = w[pos]
                    q_out[i] = q[b, pos]
                    t_out[i] = t[b, pos]
                    no_edge[i] = not off_diag[pos].any()
                    for key, value in node_extras.items():
                        per_frame.setdefault(key, np.zeros(M, value.dtype))[i] = value[b, pos]
                attention.append(att[b, :n, :n] if att is not None else None)
                edges.append(em[b, :n, :n])
    finally:
        model.train(was_training)
    if np.isnan(q_out).any():
        missing = [frames[i].name for i in np.flatnonzero(np.isnan(q_out[:, 0]))[:5]]
        raise TransCampError(f"predict_frames: windows left frames without a prediction, e.g. {missing}")
    q_out = np.asarray(quat_canonical(quat_normalize(q_out)), dtype=np.float64)
    if not world and normalizer is not None:
        t_out = np.asarray(normalizer.denormalize(t_out), dtype=np.float64)
    return q_out, t_out, {"no_edge": no_edge, "windows": windows, "attention": attention, "edges": edges,
                          **per_frame}

