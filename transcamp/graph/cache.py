"""The on-disk feature/match cache behind the view graphs (:class:`GraphCache`).

Layout of one dataset's graph cache (``CACHE/<dataset>-<hash>/graph``, see ``io.dataset_cache_dir``)::

    current.json                 settings of the last prepare (read by ``GraphCache(folder)``)
    features-<fhash>/            one ``<name>-<sha1>.npz`` per frame (xy, desc, size, scale, global, seconds)
    matches-<mhash>/             one ``<sha1 of the pair>.npz`` per matched pair, edge or not
                                 (idx, xy_i, xy_j, num_inliers, num_matches, score, rel_init, seconds)
    matches-<mhash>/stats.json   graph statistics of the last prepare
    stats/<key>.json             the statistics of each frame set and pair list summarised
                                 (:meth:`GraphCache.cached_stats`)

``fhash`` hashes the feature settings, ``mhash`` the feature and matching settings, so changing the
matcher keeps the features and changing anything gives new folders (old ones stay until deleted).
Every file is written atomically (``io.write_atomic_*``): a file that exists is complete, and an
interrupted prepare resumes where it stopped. Entries are keyed by frame name (the path relative
to the dataset root), hence one cache folder per dataset.
"""

from __future__ import annotations

import atexit
import ctypes
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import re
import signal
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from transcamp.config import DEFAULTS
from transcamp.errors import TransCampError
from transcamp.graph.features import METHODS, Keypoints, extract, load_gray
from transcamp.graph.matching import PairMatch, match_pair
from transcamp.graph.viewgraph import ViewGraph, build_graph
from transcamp.hardware import ENV_WORKERS, fork_guard, resolve_count
from transcamp.io import write_atomic_bytes, write_atomic_json, write_atomic_npz
from transcamp.poses import quat_angle, relative_qt

CACHE_VERSION = 1


PAIR_MODES = ("temporal", "retrieval", "all")


GLOBAL_SIZE = 16


_FEATURE_KEYS = ("features", "max_keypoints", "long_side")
_DEFAULT = DEFAULTS["graph"]


@dataclass(frozen=True)
class GraphSettings:
    """Everything that changes the cached features, matches or assembled graphs."""

    features: str = _DEFAULT["features"]
    max_keypoints: int = _DEFAULT["max_keypoints"]
    long_side: int | None = _DEFAULT["long_side"]
    ratio: float = _DEFAULT["ratio"]
    min_inliers: int = _DEFAULT["min_inliers"]
    ransac: str = _DEFAULT["ransac"]
    threshold: float = _DEFAULT["threshold"]
    n_ref: int | None = _DEFAULT["n_ref"]
    use_intrinsics: bool = _DEFAULT["use_intrinsics"]
    two_view: bool = _DEFAULT["two_view"]
    corr_per_edge: int = _DEFAULT["corr_per_edge"]

    def __post_init__(self) -> None:
        if self.features not in METHODS:
            raise TransCampError(
                f"--features: unknown method {self.features!r} (choose from {', '.join(METHODS)})"
            )
        if self.max_keypoints < 1:
            raise TransCampError(f"--max-keypoints must be positive, got {self.max_keypoints}")
        if not 0 < self.ratio <= 1:
            raise TransCampError(f"--ratio must be in (0, 1], got {self.ratio}")
        if self.min_inliers < 1:
            raise TransCampError(f"--min-inliers must be positive, got {self.min_inliers}")
        if self.corr_per_edge < 1:
            raise TransCampError(f"corr_per_edge must be positive, got {self.corr_per_edge}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphSettings:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def feature_hash(self) -> str:
        return _hash({k: getattr(self, k) for k in _FEATURE_KEYS})

    def match_hash(self) -> str:
        d = self.to_dict()
        d.pop("corr_per_edge")
        return _hash(d)

    def match_kwargs(self) -> dict:
        return {
            "ratio": self.ratio,
            "min_inliers": self.min_inliers,
            "two_view": self.two_view,
            "ransac": self.ransac,
            "threshold": self.threshold,
            "n_ref": self.n_ref,
        }


def _hash(d: dict) -> str:
    blob = json.dumps({"version": CACHE_VERSION, **d}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def _frame_key(name: str) -> str:
    tail = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[-60:]
    return f"{tail}-{hashlib.sha1(name.encode()).hexdigest()[:10]}"


def _pair_key(a: str, b: str) -> str:
    return hashlib.sha1(f"{a}\n{b}".encode()).hexdigest()[:24]


def global_descriptor(kp_gray: np.ndarray) -> np.ndarray:
    """Cheap global descriptor: 16x16 grey thumbnail, zero mean, unit norm (cosine = dot)."""

    g = (
        cv2.resize(kp_gray, (GLOBAL_SIZE, GLOBAL_SIZE), interpolation=cv2.INTER_AREA)
        .astype(np.float32)
        .ravel()
    )
    g -= g.mean()
    return (g / max(float(np.linalg.norm(g)), 1e-6)).astype(np.float32)


def canonical(a: str, b: str) -> tuple[str, str]:
    """The stored order of a pair (names sorted)."""
    return (a, b) if a <= b else (b, a)


# --------------------------------------------------------------------------- one item (serial and pool alike)


def feature_arrays(settings: GraphSettings, image: str | Path, name: str) -> dict[str, np.ndarray]:
    """The feature file of one image: local features, global descriptor, time taken."""
    t0 = time.perf_counter()
    gray, scale = load_gray(image, settings.long_side)
    kp = extract(gray, settings.features, settings.max_keypoints)
    glob = global_descriptor(gray)
    sec = time.perf_counter() - t0
    return dict(xy=kp.xy, desc=kp.desc, size=np.array(kp.size, np.int64), scale=np.array(scale, np.float64),
                response=kp.response, glob=glob, seconds=np.float64(sec), name=np.array(name))


def read_keypoints(path: str | Path, method: str) -> Keypoints:
    """The keypoints stored in a feature file."""
    with np.load(path) as z:
        return Keypoints(z["xy"], z["desc"], tuple(int(v) for v in z["size"]), tuple(float(v) for v in z["scale"]),
                         method, z["response"])


def pair_arrays(settings: GraphSettings, kp_a: Keypoints, kp_b: Keypoints, K_a, K_b, a: str,
                b: str) -> dict[str, np.ndarray]:
    """The match file of frames ``a`` and ``b`` (canonical order): verified matches, score, time taken."""
    use_k = settings.use_intrinsics and K_a is not None and K_b is not None
    t0 = time.perf_counter()
    m = match_pair(kp_a, kp_b, K_i=K_a if use_k else None, K_j=K_b if use_k else None, **settings.match_kwargs())
    sec = time.perf_counter() - t0
    rel = np.zeros(0, np.float32) if m.rel_init is None else m.rel_init
    return dict(idx=m.idx, xy_i=m.xy_i, xy_j=m.xy_j, num_inliers=np.int64(m.num_inliers),
                num_matches=np.int64(m.num_matches), score=np.float64(m.score), rel_init=rel,
                seconds=np.float64(sec), names=np.array([a, b]))


def _pair_match(z) -> PairMatch:
    """The :class:`PairMatch` of a match file's arrays (an open ``.npz`` or :func:`pair_arrays`' dict)."""
    rel = z["rel_init"]
    return PairMatch(z["idx"], z["xy_i"], z["xy_j"], int(z["num_inliers"]), int(z["num_matches"]),
                     float(z["score"]), rel if rel.size else None)


# --------------------------------------------------------------------------- process pool

# Features and matching run in a pool of forked processes: fork copies the already imported
# modules (no worker imports torch again) and costs milliseconds; the workers never touch torch's
# or the runtimes' thread pools, and each runs OpenCV and BLAS single-threaded (one process per
# core instead of threads fighting over the cores). Workers only compute (the functions above);
# the parent writes every file, in the serial order, so the cache, the callbacks and what an
# interrupted prepare leaves behind are those of the serial path.

PAIR_CHUNK = 4   # pairs per task: consecutive pairs share frames, a worker keeps their keypoints
_POOL: list = []  # [(workers, Pool)] while a pool is open
_WORKER_KP: OrderedDict[str, Keypoints] = OrderedDict()


def resolve_workers(workers: int | None = None) -> int:
    """Processes for features and matching: ``workers``, else ``$TRANSCAMP_WORKERS``, else the usable cores."""
    return resolve_count(workers, ENV_WORKERS, "graph.workers")


def _blas_threads(n: int) -> None:
    """Limit OpenBLAS (numpy's matrix products) to ``n`` threads in this process, where it is found."""
    libs = set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 6 and "openblas" in parts[-1].lower() and ".so" in parts[-1]:
                    libs.add(parts[-1])
    except OSError:
        return
    for lib in libs:
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for symbol in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                       "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(handle, symbol, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                break


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which ends the pool
    torch.set_num_threads(1)  # as DataLoader workers do (torch re-creates its pool after a fork)
    _blas_threads(1)  # OpenBLAS shuts its threads down before a fork: safe to set here


def _features_task(args: tuple) -> dict[str, np.ndarray]:
    return feature_arrays(*args)


def _worker_keypoints(path: str, method: str) -> Keypoints:
    if path in _WORKER_KP:
        _WORKER_KP.move_to_end(path)
        return _WORKER_KP[path]
    kp = _WORKER_KP[path] = read_keypoints(path, method)
    while len(_WORKER_KP) > 32:
        _WORKER_KP.popitem(last=False)
    return kp


def _pairs_task(args: tuple) -> list[dict[str, np.ndarray]]:
    settings, jobs = args
    done = []
    for path_a, path_b, K_a, K_b, a, b in jobs:
        kp_a, kp_b = _worker_keypoints(path_a, settings.features), _worker_keypoints(path_b, settings.features)
        done.append(pair_arrays(settings, kp_a, kp_b, K_a, K_b, a, b))
    return done


def worker_pool(workers: int):
    """The process pool of ``workers`` processes (kept open for the next prepare), or None: serial.

    Serial where ``fork`` is not available (Windows) or on macOS, where forking a process that
    loaded system frameworks is unsafe.
    """
    if workers <= 1 or "fork" not in mp.get_all_start_methods() or sys.platform == "darwin":
        return None
    if _POOL and _POOL[0][0] == workers:
        return _POOL[0][1]
    close_pool()
    with fork_guard():
        pool = mp.get_context("fork").Pool(workers, initializer=_init_worker)
    _POOL.append((workers, pool))
    return pool


def close_pool() -> None:
    """End the worker processes (also done at exit)."""
    while _POOL:
        _, pool = _POOL.pop()
        pool.terminate()
        pool.join()


atexit.register(close_pool)


class FeaturePrefetch:
    """Local features of frames computed by the worker pool in the background (see :func:`prefetch_features`)."""

    def __init__(self, cache: GraphCache, frames: Sequence, workers: int | None):
        self.error: BaseException | None = None
        worker_pool(resolve_workers(workers))  # forked now, from this thread, before other work starts threads

        def work():
            try:
                cache.prepare(frames, [], progress=False, workers=workers)
            except BaseException as exc:  # noqa: BLE001 - re-raised by wait()
                self.error = exc

        self._thread = threading.Thread(target=work, name="transcamp-features", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        """Block until every feature file is written; re-raise what failed."""
        self._thread.join()
        if self.error is not None:
            raise self.error


def prefetch_features(cache_dir: str | Path, settings: GraphSettings, frames: Sequence,
                      workers: int | None = None) -> FeaturePrefetch:
    """Start computing the missing features of ``frames`` in worker processes and return at once.

    For a caller with other work first (``localize``: the backbone): the features are ready
    (``wait()``) by the time the graph cache is prepared, which then only matches.
    """
    return FeaturePrefetch(GraphCache(cache_dir, settings), list(frames), workers)


def select_pairs(
    frames: Sequence, pairs: str = "temporal", k: int = 7, r: int = 0, descriptors: np.ndarray | None = None
) -> list[tuple[str, str]]:
    """Pairs to match, each once in canonical order, sorted by position in ``frames``.

    ``temporal``: frames at most ``k`` apart in their sequence (ordered by index; every frame of
    an unnamed sequence counts as one sequence) — at most ``k`` new pairs per frame, so a window
    of ``k + 1`` consecutive frames is complete; plus each frame's ``r`` most similar frames by
    global descriptor. ``retrieval``: each frame's ``k`` most similar frames only (unordered sets).
    ``all``: every pair, ``M (M - 1) / 2`` (small sets only).
    """
    if pairs not in PAIR_MODES:
        raise TransCampError(f"--pairs: unknown mode {pairs!r} (choose from {', '.join(PAIR_MODES)})")
    if k < 0 or r < 0:
        raise TransCampError(f"--neighbours and --retrieval must be >= 0, got {k} and {r}")
    names = [f.name for f in frames]
    pos = {n: i for i, n in enumerate(names)}
    if len(pos) != len(names):
        raise TransCampError("prepare: frame names are not unique")
    out: set[tuple[str, str]] = set()
    if pairs == "all":
        out = {canonical(a, b) for i, a in enumerate(names) for b in names[i + 1 :]}
    if pairs == "temporal" and k > 0:
        seqs: dict[str, list] = {}
        for f in frames:
            seqs.setdefault(f.sequence, []).append(f)
        for seq in seqs.values():
            seq = sorted(seq, key=lambda f: (f.index, f.name))
            for i, f in enumerate(seq):
                for g in seq[i + 1 : i + 1 + k]:
                    out.add(canonical(f.name, g.name))
    nr = k if pairs == "retrieval" else (r if pairs == "temporal" else 0)
    if nr > 0 and len(names) > 1:
        if descriptors is None or len(descriptors) != len(names):
            raise TransCampError("select_pairs: retrieval pairs need one global descriptor per frame")
        sim = descriptors @ descriptors.T
        np.fill_diagonal(sim, -np.inf)
        for i in range(len(names)):
            order = np.lexsort((np.arange(len(names)), -sim[i]))[:nr]
            out.update(canonical(names[i], names[j]) for j in order)
    return sorted(out, key=lambda p: (min(pos[p[0]], pos[p[1]]), max(pos[p[0]], pos[p[1]])))


def _quantiles(x: Iterable[float]) -> dict:
    x = np.asarray(list(x), dtype=np.float64)
    if x.size == 0:
        return {}
    qs = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)
    return {f"q{int(q * 100):02d}": float(v) for q, v in zip(qs, np.quantile(x, qs))} | {
        "mean": float(x.mean())
    }


class GraphCache:
    """Features and matches of a frame set on disk; ``graph(names)`` assembles a window.

    ``settings`` None reads those of the last prepare in ``cache_dir`` (``current.json``).
    """

    def __init__(
        self, cache_dir: str | Path, settings: GraphSettings | None = None, keypoint_memo: int = 128,
        keep_computed: bool = False,
    ):
        """``keep_computed``: hold the matches :meth:`prepare` computes in memory, for a caller
        that reads them back at once (``localize``: 1-2 ms a pair saved), as well as writing them."""
        self.root = Path(cache_dir)
        self.keep_computed = keep_computed
        if settings is None:
            cur = self.root / "current.json"
            if not cur.exists():
                raise TransCampError(f"{cur}: no prepared graph cache here (run `transcamp prepare` first)")
            try:
                settings = GraphSettings.from_dict(json.loads(cur.read_text())["settings"])
            except (ValueError, KeyError, TypeError) as exc:
                raise TransCampError(f"{cur}: unreadable cache settings ({exc})") from exc
        self.settings = settings
        self.feature_dir = self.root / f"features-{settings.feature_hash()}"
        self.match_dir = self.root / f"matches-{settings.match_hash()}"
        try:
            for d, keys in ((self.feature_dir, _FEATURE_KEYS), (self.match_dir, None)):
                d.mkdir(parents=True, exist_ok=True)
                meta = d / "settings.json"
                if not meta.exists():
                    sd = settings.to_dict()
                    write_atomic_json(meta, {k: sd[k] for k in keys} if keys else sd, sort_keys=True)
        except OSError as exc:
            raise TransCampError(f"{self.root}: cannot create the cache folder ({exc})") from exc
        self._kp: OrderedDict[str, Keypoints] = OrderedDict()
        self._kp_memo = keypoint_memo
        self._sizes: dict[str, tuple[int, int]] = {}
        self._pairs: dict[tuple[str, str], PairMatch | None] = {}
        self._pair_seconds: dict[tuple[str, str], float | None] = {}
        self.last_run: dict = {}
        self.pairs: list[tuple[str, str]] = []
        self.summary: dict = {}

    # paths ----------------------------------------------------------------
    def feature_path(self, name: str) -> Path:
        return self.feature_dir / f"{_frame_key(name)}.npz"

    def pair_path(self, a: str, b: str) -> Path:
        return self.match_dir / f"{_pair_key(*canonical(a, b))}.npz"

    def has_features(self, name: str) -> bool:
        return self.feature_path(name).exists()

    def has_pair(self, a: str, b: str) -> bool:
        return self.pair_path(a, b).exists()

    # features -------------------------------------------------------------
    def adopt_features(self, source_dir: str | Path, names: Sequence[tuple[str, str]]) -> int:
        """Take the feature files another graph cache folder already holds for the same images, so
        that they are not extracted again: ``names`` are ``(name there, name here)`` pairs. Only
        files of the same feature settings are taken (hard links, or copies across file systems);
        frames this cache has already are left alone. Returns how many were taken."""
        source = Path(source_dir) / self.feature_dir.name
        if not source.is_dir() or source.resolve() == self.feature_dir.resolve():
            return 0
        taken = 0
        for there, here in names:
            src, dst = source / f"{_frame_key(there)}.npz", self.feature_path(here)
            if dst.exists() or not src.is_file():
                continue
            try:
                os.link(src, dst)
            except OSError:
                write_atomic_bytes(dst, src.read_bytes())
            taken += 1
        return taken

    def _checked_feature_path(self, name: str) -> Path:
        path = self.feature_path(name)
        if not path.exists():
            raise TransCampError(f"{path}: no cached features for frame {name!r} (run `transcamp prepare`)")
        return path

    def _load_features(self, name: str) -> np.lib.npyio.NpzFile:
        return np.load(self._checked_feature_path(name))

    def keypoints(self, name: str) -> Keypoints:
        """Cached keypoints of a frame (kept in a small in-memory LRU)."""
        if name in self._kp:
            self._kp.move_to_end(name)
            return self._kp[name]
        kp = read_keypoints(self._checked_feature_path(name), self.settings.features)
        self._kp[name] = kp
        while len(self._kp) > self._kp_memo:
            self._kp.popitem(last=False)
        return kp

    def size(self, name: str) -> tuple[int, int]:
        """``(w, h)`` of a frame's feature image."""
        if name not in self._sizes:
            with self._load_features(name) as z:
                self._sizes[name] = tuple(int(v) for v in z["size"])
        return self._sizes[name]

    def global_descriptors(self, names: Sequence[str]) -> np.ndarray:
        out = []
        for n in names:
            with self._load_features(n) as z:
                out.append(z["glob"])
        return np.stack(out) if out else np.zeros((0, GLOBAL_SIZE * GLOBAL_SIZE), np.float32)

    # matches --------------------------------------------------------------
    def _pair_job(self, fa, fb) -> tuple:
        """A pool job of frames ``fa``, ``fb`` (canonical order): feature files, intrinsics, names."""
        a, b = (fa, fb) if fa.name <= fb.name else (fb, fa)
        return (str(self._checked_feature_path(a.name).absolute()), str(self._checked_feature_path(b.name).absolute()),
                a.K, b.K, a.name, b.name)

    def _compute_pair(self, fa, fb) -> dict[str, np.ndarray]:
        a, b = (fa, fb) if fa.name <= fb.name else (fb, fa)
        return pair_arrays(self.settings, self.keypoints(a.name), self.keypoints(b.name), a.K, b.K, a.name, b.name)

    def _read_pair(self, a: str, b: str) -> tuple[PairMatch, float] | None:
        path = self.pair_path(a, b)
        if not path.exists():
            return None
        with np.load(path) as z:
            return _pair_match(z), float(z["seconds"])

    def match(self, a: str, b: str) -> PairMatch | None:
        """Cached match of frames ``a`` and ``b`` seen from ``a``; None when never computed."""
        if (a, b) not in self._pairs:
            key = canonical(a, b)
            if key not in self._pairs:
                r = self._read_pair(*key)
                self._pairs[key] = None if r is None else r[0]
                self._pair_seconds[key] = None if r is None else r[1]
            if key != (a, b):
                # both directions are memoised: training windows ask for each pair many times
                m = self._pairs[key]
                self._pairs[(a, b)] = None if m is None else m.swapped()
        return self._pairs[(a, b)]

    # prepare --------------------------------------------------------------
    def prepare(
        self,
        frames: Sequence,
        pairs: Sequence[tuple[str, str]],
        progress: bool = True,
        callback: Callable[[str, str], None] | None = None,
        workers: int | None = None,
    ) -> dict:
        """Compute what is missing: features of ``frames``, then the matches of ``pairs``.

        ``callback(kind, key)`` runs after each item is written (``kind`` is "features" or "pair").
        ``workers``: processes (None: ``$TRANSCAMP_WORKERS``, else the usable cores; 1: serial);
        the cache written is the same either way. Returns counts of computed and reused items.
        """

        by_name = {f.name: f for f in frames}
        todo_f = [f for f in frames if not self.has_features(f.name)]
        for p in pairs:
            for n in p:
                if n not in by_name:
                    raise TransCampError(f"prepare: pair {p} names a frame that is not in the frame list")
        todo_p = [p for p in pairs if not self.has_pair(*p)]
        n_workers = resolve_workers(workers)
        pool = worker_pool(n_workers) if max(len(todo_f), len(todo_p)) > 1 else None
        with tqdm(total=len(todo_f), desc="features", unit="img", disable=not progress or not todo_f,
                  file=sys.stderr) as bar:
            if pool is None:
                results = (feature_arrays(self.settings, f.image, f.name) for f in todo_f)
            else:
                results = pool.imap(_features_task, [(self.settings, str(Path(f.image).absolute()), f.name)
                                                     for f in todo_f])
            for f, arrays in zip(todo_f, results):
                write_atomic_npz(self.feature_path(f.name), **arrays)
                bar.update()
                if callback:
                    callback("features", f.name)
        with tqdm(total=len(todo_p), desc="matches", unit="pair", disable=not progress or not todo_p,
                  file=sys.stderr) as bar:
            if pool is None:
                chunks = ([self._compute_pair(by_name[a], by_name[b])] for a, b in todo_p)
            else:
                jobs = [self._pair_job(by_name[a], by_name[b]) for a, b in todo_p]
                size = max(1, min(PAIR_CHUNK, len(jobs) // (2 * n_workers)))
                chunks = pool.imap(_pairs_task, [(self.settings, jobs[i:i + size]) for i in range(0, len(jobs), size)])
            done = iter(todo_p)
            for chunk in chunks:
                for arrays, (a, b) in zip(chunk, done):
                    write_atomic_npz(self.pair_path(a, b), **arrays)
                    for key in ((a, b), (b, a)):
                        self._pairs.pop(key, None)
                    if self.keep_computed:
                        self._pairs[(a, b)], self._pair_seconds[(a, b)] = _pair_match(arrays), float(arrays["seconds"])
                    bar.update()
                    if callback:
                        callback("pair", f"{a}|{b}")
        self.last_run = {
            "features_computed": len(todo_f),
            "features_reused": len(frames) - len(todo_f),
            "pairs_computed": len(todo_p),
            "pairs_reused": len(pairs) - len(todo_p),
            "workers": n_workers if pool is not None else 1,
        }
        return self.last_run

    def graph(self, names: Sequence[str], kc: int | None = None) -> ViewGraph:
        """The window of frames ``names`` (in this order); pairs never matched are non-edges."""
        names = list(names)
        sizes = [self.size(n) for n in names]
        matches = {}
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                m = self.match(names[i], names[j])
                if m is not None:
                    matches[(i, j)] = m
        return build_graph(sizes, matches, kc or self.settings.corr_per_edge, names)

    # statistics -----------------------------------------------------------
    def cached_stats(self, frames: Sequence, pairs: Sequence[tuple[str, str]]) -> tuple[dict, bool]:
        """``(statistics, reused)``: :meth:`stats`, or those of the same frames (names and poses) and
        pairs summarised before, when the last :meth:`prepare` computed nothing.

        Training and evaluation prepare the same splits again and again, and the statistics read
        every match file back (2-3 ms each: 4-6 s for 2,000 pairs). Match files never change once
        written, and one that is missing is computed again, which recomputes the statistics.
        """
        digest = hashlib.sha1()
        for f in frames:
            digest.update(f.name.encode() + b"\0")
            for v in (getattr(f, "q", None), getattr(f, "t", None)):
                digest.update(b"-" if v is None else np.asarray(v, np.float64).tobytes())
        digest.update("\n".join(f"{a}\0{b}" for a, b in pairs).encode())
        path = self.root / "stats" / f"{self.settings.match_hash()}-{digest.hexdigest()[:20]}.json"
        computed = self.last_run.get("features_computed", 1) or self.last_run.get("pairs_computed", 1)
        if not computed and path.exists():
            try:
                return {**json.loads(path.read_text()), "last_run": self.last_run}, True
            except ValueError:
                pass  # (a damaged file: summarised again below)
        st = self.stats(frames, pairs)
        write_atomic_json(path, st, sort_keys=True)
        return st, False

    def stats(self, frames: Sequence, pairs: Sequence[tuple[str, str]]) -> dict:
        """Graph statistics over ``pairs``: degrees, m_ij and inliers of edges, times."""
        names = [f.name for f in frames]
        by_name = {f.name: f for f in frames}
        degree = dict.fromkeys(names, 0)
        scores, inliers, pair_sec, all_scores, checked = [], [], [], [], []
        for a, b in pairs:
            m = self.match(a, b)
            if m is None:
                continue
            pair_sec.append(self._pair_seconds[canonical(a, b)])
            all_scores.append(m.score)
            if m.is_edge:
                degree[a] += 1
                degree[b] += 1
                scores.append(m.score)
                inliers.append(m.num_inliers)
                if m.rel_init is not None:
                    checked.append((m.rel_init, by_name[a], by_name[b]))
        rot_err, dir_err = (list(e) for e in _two_view_errors(checked))
        img_sec, nkp = [], []
        for n in names:
            if self.has_features(n):
                with self._load_features(n) as z:
                    img_sec.append(float(z["seconds"]))
                    nkp.append(len(z["xy"]))
        deg = np.array(list(degree.values()), dtype=np.float64)
        return {
            "settings": self.settings.to_dict(),
            "cache": {"features": str(self.feature_dir), "matches": str(self.match_dir)},
            "num_frames": len(names),
            "num_pairs": len(pairs),
            "num_pairs_matched": len(pair_sec),
            "num_edges": len(scores),
            "edge_fraction": len(scores) / max(len(pair_sec), 1),
            "isolated_frames": int((deg == 0).sum()),
            "edges_per_node": _quantiles(deg),
            "m_ij_edges": _quantiles(scores),
            "inliers_per_edge": _quantiles(inliers),
            "keypoints_per_image": _quantiles(nkp),
            "two_view_vs_ground_truth": {"edges": len(rot_err), "rotation_error_deg": _quantiles(rot_err),
                                         "direction_error_deg": _quantiles(dir_err)},
            "seconds_per_image": float(np.mean(img_sec)) if img_sec else None,
            "seconds_per_pair": float(np.mean(pair_sec)) if pair_sec else None,
            "seconds_total": float(np.sum(img_sec) + np.sum(pair_sec)),
            "last_run": self.last_run,
        }


def two_view_errors(rel_init: np.ndarray, fa, fb) -> tuple[float, float] | None:
    """(rotation error, translation direction error) in degrees of an edge's two-view pose
    ``T_ab = T_a^-1 T_b`` against the frames' ground-truth poses; None without finite poses.

    A check of the view graph: how well the essential-matrix poses that start the edges
    (``graph.two_view``) agree with the dataset's poses.
    """
    rot, direction = _two_view_errors([(rel_init, fa, fb)])
    return (float(rot[0]), float(direction[0])) if len(rot) else None


def _two_view_errors(edges: Sequence[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`two_view_errors` of many ``(rel_init, frame_a, frame_b)`` at once (one vectorised
    pose computation); edges whose frames lack finite poses are left out."""
    keep, poses = [], []
    for rel, fa, fb in edges:
        p = [getattr(f, key, None) for f in (fa, fb) for key in ("q", "t")]
        p = [np.asarray(x, dtype=np.float64) if x is not None else None for x in p]
        if all(x is not None and np.isfinite(x).all() for x in p):
            keep.append(np.asarray(rel, dtype=np.float64))
            poses.append(p)
    if not keep:
        return np.zeros(0), np.zeros(0)
    rel = np.stack(keep)
    q_gt, t_gt = relative_qt(*(torch.from_numpy(np.stack([p[k] for p in poses])) for k in range(4)))
    rot = np.degrees(quat_angle(q_gt, torch.from_numpy(rel[:, :4])).numpy())
    t_gt, t_est = t_gt.numpy(), rel[:, 4:7]
    norms = np.linalg.norm(t_gt, axis=1) * np.linalg.norm(t_est, axis=1)
    cos = np.clip((t_gt * t_est).sum(1) / np.maximum(norms, 1e-300), -1.0, 1.0)
    direction = np.where(norms < 1e-12, np.nan, np.degrees(np.arccos(cos)))
    return rot, direction
