"""The one prediction path: frames -> windows -> padded batches -> model -> poses in world units.

Training validation, ``transcamp eval``, ``transcamp localize`` and the benchmarks all call
:func:`predict_frames`; :func:`load_run` reads a run directory written by ``transcamp train``.

Windows come from ``windows.test_windows`` (sequential data: every frame in exactly one window,
so every frame gets exactly one prediction) or, for unordered sets (``graph.unordered``), from
``windows.neighbour_windows`` over the frames' descriptors, each frame taking the prediction of
the window it anchors.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from transcamp.errors import TransCampError

NO_GRAPH_VARIANTS = ("posenet",)


def window_graph(graph_cache, names: Sequence[str]):
    """The ViewGraph of one window; isolated nodes when there is no graph cache (PoseNet)."""
    from transcamp.viewgraph import empty_graph

    if graph_cache is None:
        return empty_graph(len(names), 1, list(names))
    return graph_cache.graph(list(names))


def assemble_batch(window_frames: Sequence[Sequence], graphs: Sequence, node_features: Sequence[torch.Tensor],
                   normalizers: Sequence | None = None) -> dict:
    """Model batch from per-window frames, ViewGraphs and ``[n,C]`` features (or ``[n,3,H,W]``
    images, which become ``batch["images"]``, for a model with its own backbone).

    ``normalizers`` (one per window) adds the targets ``q_gt``/``t_gt`` (translation normalised).
    """
    from transcamp.viewgraph import collate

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


def inference_windows(frames: Sequence, window_size: int, skip: int = 1, embeddings: torch.Tensor | None = None,
                      unordered: bool = False) -> tuple[list[list[int]], list[list[int]]]:
    """(windows, for each window the positions whose prediction is kept).

    Sequential frames: ``test_windows`` (all positions kept). ``unordered`` sets:
    ``neighbour_windows`` on ``embeddings``, keeping only each window's anchor (first) frame.
    """
    from transcamp.windows import neighbour_windows, test_windows

    if unordered and len(frames) > 1 and window_size > 1:
        if embeddings is None:
            raise TransCampError("unordered windows need one descriptor per frame")
        desc = embeddings if embeddings.dim() == 2 else embeddings[0]
        windows = [list(map(int, w)) for w in neighbour_windows(desc.numpy(), window_size)]
        return windows, [[0] for _ in windows]
    windows = [list(map(int, w)) for w in test_windows(frames, window_size, skip)]
    return windows, [list(range(len(w))) for w in windows]


@torch.no_grad()
def predict_frames(model, frames: Sequence, graph_cache, embeddings: torch.Tensor, normalizer,
                   window_size: int, skip: int = 1, device: str | torch.device = "cpu",
                   batch_windows: int = 8, progress: bool = False,
                   unordered: bool = False, images=None) -> tuple[np.ndarray, np.ndarray, dict]:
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
    """
    from transcamp.poses import quat_canonical, quat_normalize

    frames = list(frames)
    if not frames:
        raise TransCampError("predict_frames: no frames to predict")
    if embeddings.dim() == 3:
        embeddings = embeddings[0]
    if embeddings.shape[0] != len(frames):
        raise TransCampError(f"predict_frames: {embeddings.shape[0]} embeddings for {len(frames)} frames")
    if _is_retrieval(model):
        return _predict_retrieval(model, embeddings)
    if getattr(model, "backbone", None) is not None and images is None:
        raise TransCampError("predict_frames: this model fine-tuned its backbone and needs the frames' images "
                             "(images=FrameImages(...), e.g. train.image_source(config))")
    device = torch.device(device)
    windows, keep = inference_windows(frames, window_size, skip, embeddings, unordered)
    M = len(frames)
    q_out = np.full((M, 4), np.nan)
    t_out = np.full((M, 3), np.nan)
    no_edge = np.zeros(M, bool)
    attention: list[np.ndarray | None] = []
    edges: list[np.ndarray] = []
    was_training = model.training
    model.eval()
    try:
        starts = range(0, len(windows), batch_windows)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc="predict", unit="batch", leave=False)
        for start in starts:
            chunk = windows[start:start + batch_windows]
            feats = [images([frames[i] for i in w]) if images is not None else embeddings[w] for w in chunk]
            batch = to_device(make_batch(frames, chunk, graph_cache, feats), device)
            out = model(batch)
            q = out["q"].float().cpu().numpy()
            t = out["t"].float().cpu().numpy()
            att = out.get("attention")
            att = att.float().cpu().numpy() if isinstance(att, torch.Tensor) else None
            em = batch["edge_mask"].cpu().numpy()
            for b, w in enumerate(chunk):
                n = len(w)
                off_diag = em[b, :n, :n] & ~np.eye(n, dtype=bool)
                for pos in keep[start + b]:
                    i = w[pos]
                    q_out[i] = q[b, pos]
                    t_out[i] = t[b, pos]
                    no_edge[i] = not off_diag[pos].any()
                attention.append(att[b, :n, :n] if att is not None else None)
                edges.append(em[b, :n, :n])
    finally:
        model.train(was_training)
    if np.isnan(q_out).any():
        missing = [frames[i].name for i in np.flatnonzero(np.isnan(q_out[:, 0]))[:5]]
        raise TransCampError(f"predict_frames: windows left frames without a prediction, e.g. {missing}")
    q_out = np.asarray(quat_canonical(quat_normalize(q_out)), dtype=np.float64)
    t_out = np.asarray(normalizer.denormalize(t_out), dtype=np.float64) if normalizer is not None else t_out
    return q_out, t_out, {"no_edge": no_edge, "windows": windows, "attention": attention, "edges": edges}


# --------------------------------------------------------------------------- retrieval


def _is_retrieval(model) -> bool:
    from transcamp.model.retrieval import RetrievalLocalizer

    return isinstance(model, RetrievalLocalizer)


def _predict_retrieval(model, embeddings: torch.Tensor) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pose of the nearest training descriptor (the retrieval baseline)."""
    idx, sim = model.nearest(embeddings)
    q = model.q[idx].double().numpy()
    t = model.t[idx].double().numpy()
    M = q.shape[0]
    extras = {"no_edge": np.ones(M, bool), "windows": [[i] for i in range(M)], "attention": [None] * M,
              "edges": [np.ones((1, 1), bool)] * M, "retrieved": idx.numpy(), "similarity": sim.numpy()}
    return q, t, extras


# --------------------------------------------------------------------------- runs


@dataclass
class Run:
    """A trained run read back from its directory.

    ``model`` is a ``torch.nn.Module`` in eval mode (or a ``RetrievalLocalizer``); ``config``
    the resolved training config; ``normalizer`` the ``PoseNormalizer`` of the (first) training
    dataset; ``step`` the optimisation steps done; ``feature_dim`` the embedding size.
    """

    run_dir: Path
    model: Any
    config: dict
    normalizer: Any
    variant: str
    step: int
    feature_dim: int

    @property
    def window_size(self) -> int:
        return 1 if self.variant in ("posenet", "retrieval") else int(self.config["graph"]["window"])

    @property
    def skip(self) -> int:
        return int(self.config["graph"]["skip"])

    @property
    def unordered(self) -> bool:
        return bool(self.config["graph"].get("unordered", False))

    @property
    def uses_graph(self) -> bool:
        return self.variant not in NO_GRAPH_VARIANTS + ("retrieval",)

    def cache_dir(self, override: str | Path | None = None) -> Path:
        from transcamp.train import resolve_cache_dir

        return Path(override) if override is not None else resolve_cache_dir(self.config, self.run_dir)

    def embeddings(self, frames: Sequence, device: str | torch.device = "cpu", cache_dir=None,
                   progress: bool = True) -> torch.Tensor:
        """``[M,C]`` backbone features of ``frames`` with this run's backbone, from the same
        per-dataset cache folder as training (frame names are only unique within a dataset)."""
        from transcamp.train import embed

        return embed(frames, self.cache_dir(cache_dir), self.config["backbone"], device, progress=progress)[0]

    def image_source(self):
        """The image loader its model needs (``FrameImages``) when the run fine-tuned its backbone, else None."""
        if getattr(self.model, "backbone", None) is None:
            return None
        from transcamp.train import image_source

        return image_source(self.config)

    def graph_cache(self, frames: Sequence, cache_dir=None, progress: bool = True):
        """The view-graph cache of ``frames`` with this run's graph settings (None when unused)."""
        if not self.uses_graph:
            return None
        from transcamp.train import prepare_graph_cache

        return prepare_graph_cache(frames, self.cache_dir(cache_dir), self.config["graph"], progress=progress)

    def predict(self, frames: Sequence, device: str | torch.device = "cpu", cache_dir=None,
                progress: bool = True, normalizer=None, skip: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
        """Embeddings + graph (from the run's caches) + :func:`predict_frames` in one call.

        ``normalizer`` overrides the run's own (e.g. for another dataset of a multi-dataset run);
        ``skip`` the run's ``graph.skip`` (windows take every skip-th frame of ``frames``).
        """
        emb = self.embeddings(frames, device, cache_dir, progress)
        graph = self.graph_cache(frames, cache_dir, progress)
        model = self.model.to(device) if isinstance(self.model, torch.nn.Module) else self.model
        return predict_frames(model, frames, graph, emb, normalizer if normalizer is not None else self.normalizer,
                              self.window_size, self.skip if skip is None else int(skip), device, progress=progress,
                              unordered=self.unordered,
                              images=self.image_source())


def load_run(run_dir: str | Path, device: str | torch.device = "cpu") -> Run:
    """Read ``config.yaml``, ``normalizer.json`` and ``checkpoint.pt`` of a training run.

    Applies the run's ``train.threads`` (CPU threads of PyTorch) to this process as well.
    """
    import json

    import yaml

    from transcamp.preprocess import PoseNormalizer

    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    for path in (run_dir / "config.yaml", run_dir / "normalizer.json", ckpt_path):
        if not path.is_file():
            raise TransCampError(f"--run {run_dir}: {path.name} is missing (is this a `transcamp train` run?)")
    try:
        config = yaml.safe_load((run_dir / "config.yaml").read_text())
        normalizer = PoseNormalizer.from_dict(json.loads((run_dir / "normalizer.json").read_text()))
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise TransCampError(f"--run {run_dir}: cannot read the run: {type(exc).__name__}: {exc}") from exc
    variant = ckpt["variant"]
    threads = (config.get("train") or {}).get("threads")
    if threads:
        torch.set_num_threads(int(threads))  # the run's CPU thread count also serves eval and localize
    model = model_from_checkpoint(ckpt, device)
    return Run(run_dir, model, config, normalizer, variant, int(ckpt.get("step", 0)), int(ckpt["feature_dim"]))


def model_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu"):
    """Rebuild the model stored in a checkpoint dict (weights loaded, eval mode)."""
    if ckpt["variant"] == "retrieval":
        return build_retrieval(ckpt["retrieval"])
    from transcamp.train import build_network

    backbone = (ckpt.get("config") or {}).get("backbone")
    model = build_network(ckpt["variant"], ckpt["model_config"], ckpt["feature_dim"], backbone, load_weights=False)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval()


def build_retrieval(state: dict):
    """A ``RetrievalLocalizer`` from stored training descriptors and world-unit poses."""
    from transcamp.model.retrieval import RetrievalLocalizer

    return RetrievalLocalizer(state["descriptors"], state["q"], state["t"])
