"""The one prediction path: frames -> windows -> padded batches -> engine -> poses in world units.

``transcamp eval``, ``transcamp localize``, the service and the benchmarks reach it through
``localizer.Localizer``; training validation calls :func:`predict_frames` with its PyTorch model.
Windows are planned once (:func:`plan_windows`), then :func:`predict_windows` cuts them into
:class:`~transcamp.batch.WindowBatch` es and asks an :class:`Engine` for their poses: a PyTorch
model on its device (:class:`TorchEngine`) or a run's network exported to ONNX Runtime
(``exported.ExportedLocalizer``, where nothing imports torch). Both answer
:class:`~transcamp.batch.NodeOutputs`: the networks a normalised ``t``, the retrieval baseline
and the export ``t`` in world units (the baseline also the training image it retrieved).

Windows come from ``windows.test_windows`` (sequential data: every frame in exactly one window,
so every frame gets exactly one prediction) or, for unordered sets (``graph.unordered``), from
``windows.neighbour_windows`` over the frames' descriptors, each frame taking the prediction of
the window it anchors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np
from tqdm import tqdm

from transcamp.batch import NodeOutputs, WindowBatch, to_device, to_tensors, window_batch
from transcamp.errors import TransCampError
from transcamp.lazy_torch import torch
from transcamp.poses import quat_canonical, quat_normalize
from transcamp.windows import neighbour_windows, test_windows

# per-node outputs of a localizer that predictions keep, one value per frame
PER_FRAME_OUTPUTS = ("retrieved", "similarity", "gate")  # gate: model.correction_gate


class Engine(Protocol):
    """What predicts poses from window batches. ``needs_images``: the model fine-tuned its
    backbone and reads images, not embeddings; ``anchor_geometry``: it reads its anchors' two-view
    geometry; ``anchor_model``: what ``anchors.query_anchors`` retrieves those anchors with, from
    numpy embeddings."""

    name: str
    needs_images: bool
    anchor_geometry: bool
    anchor_model: Any

    def predict(self, batch: WindowBatch) -> NodeOutputs: ...


class NumpyAnchors:
    """A PyTorch network's anchor retrieval as ``anchors.query_anchors`` reads it in numpy
    (``takes_arrays``), as it reads an exported network's (``exported.ExportedLocalizer``)."""

    takes_arrays = True

    def __init__(self, model):
        self.model = model
        self.anchor_geometry = True
        self.anchor_feat = model.anchor_feat

    def anchors_per_node(self) -> int:
        return self.model.anchors_per_node()

    def nearest_anchors(self, x: np.ndarray, k: int = 1) -> np.ndarray:
        x = torch.from_numpy(np.asarray(x)).to(self.anchor_feat.device)
        return self.model.nearest_anchors(x, k).cpu().numpy()


class TorchEngine:
    """A PyTorch localizer (a network or the ``RetrievalLocalizer``, in eval mode) on ``device``."""

    name = "pytorch"

    def __init__(self, model, device="cpu"):
        self.model, self.device = model, torch.device(device)
        self.needs_images = getattr(model, "backbone", None) is not None
        self.anchor_geometry = bool(getattr(model, "anchor_geometry", False))
        self.anchor_model = NumpyAnchors(model) if self.anchor_geometry else None

    def predict(self, batch: WindowBatch) -> NodeOutputs:
        with torch.no_grad():
            out = self.model(to_device(to_tensors(batch.arrays()), self.device))
        half = (torch.float16, torch.bfloat16)  # (AMP) read as float32
        arrays = {k: (v.float() if v.dtype in half else v).cpu().numpy() for k, v in out.items()
                  if isinstance(v, torch.Tensor)}
        world = "t_world" in arrays
        return NodeOutputs(arrays["q"], arrays["t_world" if world else "t"], world, arrays.get("attention"),
                           {k: v for k, v in arrays.items() if k in PER_FRAME_OUTPUTS})


@dataclass(frozen=True)
class WindowPlan:
    """The windows of a prediction (lists of indices into the frames) and, for each, the
    positions whose prediction is kept: every frame is kept exactly once."""

    windows: list[list[int]]
    keep: list[list[int]]


def plan_windows(frames: Sequence, window_size: int, skip: int = 1, embeddings=None,
                 unordered: bool = False) -> WindowPlan:
    """Sequential frames: ``test_windows`` (all positions kept). ``unordered`` sets:
    ``neighbour_windows`` on ``embeddings``, keeping only each window's anchor (first) frame."""
    if unordered and len(frames) > 1 and window_size > 1:
        if embeddings is None:
            raise TransCampError("unordered windows need one descriptor per frame")
        desc = embeddings if embeddings.ndim == 2 else embeddings[0]
        windows = [list(map(int, w)) for w in neighbour_windows(np.asarray(desc), window_size)]
        return WindowPlan(windows, [[0] for _ in windows])
    windows = [list(map(int, w)) for w in test_windows(frames, window_size, skip)]
    return WindowPlan(windows, [list(range(len(w))) for w in windows])


def inference_windows(frames: Sequence, window_size: int, skip: int = 1, embeddings=None,
                      unordered: bool = False) -> tuple[list[list[int]], list[list[int]]]:
    """``(windows, kept positions)`` of :func:`plan_windows`."""
    plan = plan_windows(frames, window_size, skip, embeddings, unordered)
    return plan.windows, plan.keep


def predict_windows(engine: Engine, frames: Sequence, plan: WindowPlan, graph_cache, embeddings, normalizer,
                    batch_windows: int = 8, progress: bool = False, images=None,
                    anchors=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Predict the pose of every frame exactly once, in the windows of ``plan``.

    ``embeddings [M,C]`` aligned with ``frames``; ``graph_cache`` a ``prepare.GraphCache`` holding
    the frames (``None`` for variants without a graph); ``normalizer`` the ``PoseNormalizer`` of
    an engine's normalised translations. Returns ``q [M,4]`` (w-first, unit, w >= 0), ``t [M,3]`` in
    world units (float64 numpy) and ``extras``: ``no_edge [M]`` bool (the frame had no edge in its
    window), ``inliers [M]`` (its verified matches with the other frames of its window),
    ``windows`` (list of index lists), ``attention`` (per window ``[n,n]`` numpy, or None),
    ``edges`` (per window ``[n,n]`` bool edge mask of the input graph). ``images`` (a
    ``preprocess.FrameImages``) feeds images instead of ``embeddings`` to a model with a
    fine-tuned backbone of its own; ``embeddings`` then only order unordered windows. ``anchors``
    (``anchors.query_anchors``: ``(index [M,k], geometry [M,k,8])``) gives each frame its anchors,
    for a model that reads their two-view geometry (``model.anchor_geometry``).
    """
    frames = list(frames)
    if not frames:
        raise TransCampError("predict_frames: no frames to predict")
    if embeddings.ndim == 3:
        embeddings = embeddings[0]
    if embeddings.shape[0] != len(frames):
        raise TransCampError(f"predict_frames: {embeddings.shape[0]} embeddings for {len(frames)} frames")
    if engine.needs_images and images is None:
        raise TransCampError("predict_frames: this model fine-tuned its backbone and needs the frames' images "
                             "(images=FrameImages(...), e.g. data.image_source(config))")
    if engine.anchor_geometry and anchors is None:
        raise TransCampError("predict_frames: this model reads its anchors' two-view geometry: pass "
                             "anchors=anchors.query_anchors(...)")
    if anchors is not None and (anchors[0].shape[0] != len(frames) or anchors[1].shape[:2] != anchors[0].shape):
        raise TransCampError(f"predict_frames: anchors for {anchors[0].shape[0]} frames, expected {len(frames)}")
    windows, keep = plan.windows, plan.keep
    M = len(frames)
    q_out = np.full((M, 4), np.nan)
    t_out = np.full((M, 3), np.nan)
    no_edge = np.zeros(M, bool)
    inliers = np.zeros(M, np.int64)
    attention: list[np.ndarray | None] = []
    edges: list[np.ndarray] = []
    per_frame: dict[str, np.ndarray] = {}  # extra per-node outputs (retrieval: retrieved, similarity)
    world = False
    starts = range(0, len(windows), batch_windows)
    if progress:
        starts = tqdm(starts, desc="predict", unit="batch", leave=False)
    for start in starts:
        chunk = windows[start:start + batch_windows]
        feats = [images([frames[i] for i in w]) if images is not None else embeddings[w] for w in chunk]
        batch = window_batch(frames, chunk, graph_cache, feats, anchors)
        out = engine.predict(batch)
        q = out.q.astype(np.float32)
        world = out.world
        t = np.asarray(out.t, dtype=np.float64)
        em = batch.edge_mask
        for b, w in enumerate(chunk):
            n = len(w)
            off_diag = em[b, :n, :n] & ~np.eye(n, dtype=bool)
            for pos in keep[start + b]:
                i = w[pos]
                q_out[i] = q[b, pos]
                t_out[i] = t[b, pos]
                no_edge[i] = not off_diag[pos].any()
                inliers[i] = int(batch.num_inliers[b, pos, :n][off_diag[pos]].sum())
                for key, value in out.per_node.items():
                    per_frame.setdefault(key, np.zeros(M, value.dtype))[i] = value[b, pos]
            attention.append(out.attention[b, :n, :n] if out.attention is not None else None)
            edges.append(em[b, :n, :n])
    if np.isnan(q_out).any():
        missing = [frames[i].name for i in np.flatnonzero(np.isnan(q_out[:, 0]))[:5]]
        raise TransCampError(f"predict_frames: windows left frames without a prediction, e.g. {missing}")
    q_out = np.asarray(quat_canonical(quat_normalize(q_out)), dtype=np.float64)
    if not world and normalizer is not None:
        t_out = np.asarray(normalizer.denormalize(t_out), dtype=np.float64)
    return q_out, t_out, {"no_edge": no_edge, "inliers": inliers, "windows": windows, "attention": attention,
                          "edges": edges, **per_frame}


def predict_frames(model, frames: Sequence, graph_cache, embeddings, normalizer,
                   window_size: int, skip: int = 1, device="cpu",
                   batch_windows: int = 8, progress: bool = False,
                   unordered: bool = False, images=None, anchors=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`predict_windows` of a PyTorch ``model`` on ``device`` (training validation), in the
    windows of :func:`plan_windows`; the model is put in eval mode meanwhile."""
    was_training = getattr(model, "training", False)
    model.eval()
    try:
        plan = plan_windows(list(frames), window_size, skip, embeddings, unordered) if len(frames) else None
        return predict_windows(TorchEngine(model, device), frames, plan, graph_cache, embeddings, normalizer,
                               batch_windows, progress, images, anchors)
    finally:
        model.train(was_training)
