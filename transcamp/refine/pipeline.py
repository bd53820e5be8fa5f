"""The refinement API: predicted poses (the prior) + the map -> refined poses and a per-frame report.

:func:`refine_predictions` is what ``eval --refine``, ``localize --refine`` and the benchmarks
call. Every frame is refined alone (``absolute``); a frame rejected from its prior is tried again
from its nearest training image by global descriptor when ``retrieved`` poses are given; then each
window is refined jointly (``window``) when ``settings.window`` and windows are given. A frame's
``path`` in the report says where its pose comes from: ``absolute`` (its own PnP), ``window``
(its PnP pose adjusted with its window), ``retrieved`` (rejected from its prior; its own PnP
succeeded from the views around its retrieved training image), ``neighbour`` (its own PnP
succeeded from the training views around a localized window neighbour), ``rescued`` (posed
through its window's neighbours' matches) or ``prior`` (every estimate rejected: the prediction
is returned unchanged, bit for bit).
"""

from __future__ import annotations

import csv
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from transcamp.errors import TransCampError
from transcamp.graph.cache import GraphCache
from transcamp.io import write_atomic_text
from transcamp.refine.absolute import FrameResult, Query, max_shift, refine_frame, refine_from
from transcamp.refine.cameras import distortion_of, require_intrinsics, undistorted
from transcamp.refine.map import SceneMap
from transcamp.refine.settings import RefineSettings
from transcamp.refine.window import refine_window

PATHS = ("absolute", "window", "retrieved", "neighbour", "rescued", "prior")
REPORT_COLUMNS = ("name", "path", "reason", "matches", "inliers", "inlier_ratio", "window_inliers", "shift",
                  "rotation_deg", "views", "ms", "cpu_ms")


@dataclass
class RefineReport:
    """Per-frame results of a refinement (``results``, in frame order) and its settings."""

    results: list[FrameResult]
    settings: RefineSettings
    bound: float
    seconds: float
    map_stats: dict = field(default_factory=dict)

    @property
    def paths(self) -> np.ndarray:
        return np.array([r.path for r in self.results])

    @property
    def refined(self) -> np.ndarray:
        """``[M]`` bool: the frame's pose came from geometry (any path but ``prior``)."""
        return self.paths != "prior"

    def rows(self) -> list[dict]:
        return [r.row() for r in self.results]

    def summary(self) -> dict:
        """Counts per path, share refined, inliers and time per frame (ms, map building excluded)."""
        n = len(self.results)
        ms = np.array([r.ms for r in self.results]) if n else np.zeros(0)
        cpu = np.array([r.cpu_ms for r in self.results]) if n else np.zeros(0)
        inl = np.array([r.inliers for r in self.results if r.path != "prior"])
        return {"frames": n, "paths": {p: int((self.paths == p).sum()) for p in PATHS},
                "refined_share": float(self.refined.mean()) if n else 0.0,
                "inliers_median": float(np.median(inl)) if inl.size else None,
                "ms_per_frame": float(ms.mean()) if n else None,
                "ms_per_frame_median": float(np.median(ms)) if n else None,
                "cpu_ms_per_frame": float(cpu.mean()) if n else None,
                "seconds": self.seconds, "max_shift": self.bound, "settings": self.settings.to_dict(),
                "map": {k: self.map_stats.get(k) for k in ("points", "views", "observations")}}

    def write_csv(self, path: str | Path) -> Path:
        """The per-frame report: one row per frame, columns :data:`REPORT_COLUMNS`."""
        lines = [",".join(REPORT_COLUMNS)]
        for row in self.rows():
            cells = []
            for k in REPORT_COLUMNS:
                v = row[k]
                v = repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)
                cells.append(f'"{v}"' if ("," in v or '"' in v) else v)
            lines.append(",".join(cells))
        return write_atomic_text(path, "\n".join(lines) + "\n")


def read_report(path: str | Path) -> list[dict]:
    """Rows of a report written by :meth:`RefineReport.write_csv` (values as strings)."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def format_report(summary: dict) -> str:
    """One line of what refinement did (printed by eval and localize)."""
    p = summary["paths"]
    ms = summary["ms_per_frame"]
    return (f"refine: {100 * summary['refined_share']:.0f}% of {summary['frames']} frames refined "
            f"(absolute {p['absolute']}, window-adjusted {p['window']}, from its retrieved image "
            f"{p.get('retrieved', 0)}, from its neighbours' views "
            f"{p.get('neighbour', 0)}, rescued by their window {p['rescued']}, "
            f"kept the prior {p['prior']}); median inliers {summary['inliers_median']}; "
            f"{'-' if ms is None else f'{ms:.0f}'} ms per frame ({summary['cpu_ms_per_frame'] or 0:.0f} ms CPU)")


def owners(windows: Sequence[Sequence[int]], num: int) -> list[int]:
    """The window that refines each frame: the first one holding it (-1: none)."""
    own = [-1] * num
    for w_id, w in enumerate(windows):
        for i in w:
            if own[i] < 0:
                own[i] = w_id
    return own


def _from_retrieved(query: Query, res: FrameResult, q_r: np.ndarray, t_r: np.ndarray, smap: SceneMap,
                    settings: RefineSettings, match_kwargs: dict, bound: float) -> FrameResult:
    """Per-frame PnP of a frame rejected from its prior, from the views around its retrieved
    training image (accepted by the same criteria, with that image's pose as the prior)."""
    r = refine_from(query, q_r, t_r, smap, settings, match_kwargs, bound)
    if r is None:
        return res
    r.path, r.reason = "retrieved", f"{res.reason}; views around the retrieved training image"
    return r


def retrieved_poses(query_descriptors, train_descriptors, train_frames: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """``(q [M,4], t [M,3])``: the pose of each query's nearest training frame by cosine similarity
    of global descriptors (``[M,C]`` and ``[T,C]``, e.g. the run's backbone embeddings)."""
    from transcamp.model.retrieval import RetrievalLocalizer  # (torch: only the refine of a run loads it)

    train_frames = list(train_frames)
    q = np.stack([np.asarray(f.q, np.float64) for f in train_frames]) if train_frames else np.zeros((0, 4))
    t = np.stack([np.asarray(f.t, np.float64) for f in train_frames]) if train_frames else np.zeros((0, 3))
    idx = RetrievalLocalizer(train_descriptors, q, t).nearest(query_descriptors)[0].numpy()
    return q[idx], t[idx]


def refine_predictions(frames: Sequence, q: np.ndarray, t: np.ndarray, smap: SceneMap, query_cache: GraphCache,
                       settings: RefineSettings | None = None, windows: Sequence[Sequence[int]] | None = None,
                       progress: bool = False, retrieved: tuple[np.ndarray, np.ndarray] | None = None,
                       ) -> tuple[np.ndarray, np.ndarray, RefineReport]:
    """Refine the predicted poses ``q [M,4]``, ``t [M,3]`` (camera-to-world, world units) of ``frames``.

    ``smap`` is the map of the training views (:func:`~transcamp.refine.map.build_map`),
    ``query_cache`` the graph cache holding the frames' features (and, for the window stage,
    their matches); ``windows`` lists of indices into ``frames`` (e.g. ``extras['windows']`` of
    ``predict_frames``). ``retrieved``: ``(q [M,4], t [M,3])``, the pose of each frame's nearest
    training image by global descriptor (:func:`retrieved_poses`), a second prior for the frames
    rejected from theirs (with ``settings.retrieval_fallback``; skipped where it equals the prior).
    Returns ``(q_ref, t_ref, report)``; a frame on the ``prior`` path gets its input pose back exactly.
    """
    t_start = time.perf_counter()
    settings = settings or RefineSettings()
    frames = list(frames)
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if q.shape != (len(frames), 4) or t.shape != (len(frames), 3):
        raise TransCampError(f"refine_predictions: poses {q.shape}/{t.shape} for {len(frames)} frames")
    require_intrinsics(frames, "query")
    if retrieved is not None:
        retrieved = tuple(np.asarray(a, dtype=np.float64) for a in retrieved)
        if retrieved[0].shape != q.shape or retrieved[1].shape != t.shape:
            raise TransCampError(f"refine_predictions: retrieved poses {retrieved[0].shape}/{retrieved[1].shape} "
                                 f"for {len(frames)} frames")
    if smap.cache is not None and (smap.cache.settings.features, smap.cache.settings.max_keypoints) != (
            query_cache.settings.features, query_cache.settings.max_keypoints):
        raise TransCampError(f"refine: the query features ({query_cache.root}) and the map's ({smap.cache.root}) "
                             "come from different feature settings")
    bound = max_shift(smap, settings)
    kw = query_cache.settings.match_kwargs()
    queries, results = [], []
    for i, f in enumerate(tqdm(frames, desc="refine", unit="frame", disable=not progress, leave=False)):
        t0, c0 = time.perf_counter(), time.thread_time()
        kp = undistorted(query_cache.keypoints(f.name), f.K, distortion_of(f))
        query = Query(f.name, kp, np.asarray(f.K, np.float64), q[i].copy(), t[i].copy())
        res = refine_frame(query, smap, settings, kw, bound)
        if res.path == "prior" and retrieved is not None and settings.retrieval_fallback and not (
                np.array_equal(retrieved[0][i], q[i]) and np.array_equal(retrieved[1][i], t[i])):
            res = _from_retrieved(query, res, retrieved[0][i], retrieved[1][i], smap, settings, kw, bound)
        res.ms = 1000 * (time.perf_counter() - t0)
        res.cpu_ms = 1000 * (time.thread_time() - c0)
        queries.append(query)
        results.append(res)
    if settings.window and windows:
        own = owners(windows, len(frames))

        def match(a: str, b: str):
            m = query_cache.match(a, b)
            return None if m is None else m.idx

        for w_id, w in enumerate(windows):
            w = list(w)
            if len(w) < 2:
                continue
            t0, c0 = time.perf_counter(), time.thread_time()
            refine_window([queries[i] for i in w], [results[i] for i in w], smap, match, settings, bound,
                          own=[own[i] == w_id for i in w], match_kwargs=kw)
            owned = max(sum(own[i] == w_id for i in w), 1)
            wall, cpu = 1000 * (time.perf_counter() - t0) / owned, 1000 * (time.thread_time() - c0) / owned
            for i in w:
                if own[i] == w_id:
                    results[i].ms += wall
                    results[i].cpu_ms += cpu
    q_ref, t_ref = q.copy(), t.copy()
    for i, r in enumerate(results):
        if r.path != "prior":
            q_ref[i], t_ref[i] = r.q, r.t
    report = RefineReport(results, settings, bound, time.perf_counter() - t_start, dict(smap.stats))
    return q_ref, t_ref, report
