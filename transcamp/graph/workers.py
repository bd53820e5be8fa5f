"""What one feature file or match file holds, computed alike in the parent and in the worker pool.

:class:`transcamp.graph.cache.GraphCache` writes the files; the functions here compute their
arrays (:func:`transcamp.graph.features.feature_arrays`, :func:`pair_arrays`) and read them back checked
(:func:`read_features`, :func:`read_keypoints`, :func:`read_match_file`: a damaged file raises
``io.DamagedCacheFile``), and :func:`worker_pool` runs them in forked processes.
"""

from __future__ import annotations

import atexit
import ctypes
import multiprocessing as mp
import signal
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from transcamp import lazy_torch
from transcamp.graph.features import GLOBAL_SIZE, Keypoints, feature_arrays
from transcamp.graph.matching import PairMatch, match_pair
from transcamp.graph.settings import GraphSettings
from transcamp.hardware import ENV_WORKERS, fork_guard, resolve_count
from transcamp.io import ArraySpec, DamagedCacheFile, read_cache_npz

KEYPOINT_KEYS = ("xy", "desc", "size", "scale", "response")
MATCH_SPEC: dict[str, ArraySpec] = {
    "idx": (np.int32, ("M", 2)), "xy_i": (np.float32, ("M", 2)), "xy_j": (np.float32, ("M", 2)),
    "num_inliers": (np.int64, ()), "num_matches": (np.int64, ()), "score": (np.float64, ()),
    "rel_init": (np.float32, (None,)), "seconds": (np.float64, ()), "names": ("U", (2,)),
}


def feature_spec(method: str) -> dict[str, ArraySpec]:
    """The arrays of a feature file of ``method`` (:func:`~transcamp.graph.features.feature_arrays`)."""
    desc = (np.uint8, ("K", 32)) if method == "orb" else (np.float32, ("K", 128))
    return {"xy": (np.float32, ("K", 2)), "desc": desc, "size": (np.int64, (2,)), "scale": (np.float64, (2,)),
            "response": (np.float32, ("K",)), "glob": (np.float32, (GLOBAL_SIZE * GLOBAL_SIZE,)),
            "seconds": (np.float64, ()), "name": ("U", ())}


def read_features(path: str | Path, method: str, keys=KEYPOINT_KEYS) -> dict[str, np.ndarray]:
    """Arrays ``keys`` of a feature file, checked (``io.DamagedCacheFile`` when it is damaged)."""
    return read_cache_npz(path, feature_spec(method), keys)


def keypoints_of(arrays: dict[str, np.ndarray], method: str) -> Keypoints:
    """The :class:`Keypoints` of a feature file's arrays (:data:`KEYPOINT_KEYS`)."""
    return Keypoints(arrays["xy"], arrays["desc"], tuple(int(v) for v in arrays["size"]),
                     tuple(float(v) for v in arrays["scale"]), method, arrays["response"])


def read_keypoints(path: str | Path, method: str) -> Keypoints:
    """The keypoints stored in a feature file (``io.DamagedCacheFile`` when it is damaged)."""
    return keypoints_of(read_features(path, method), method)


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


def pair_match(z) -> PairMatch:
    """The :class:`PairMatch` of a match file's arrays (an open ``.npz`` or :func:`pair_arrays`' dict)."""
    rel = z["rel_init"]
    return PairMatch(z["idx"], z["xy_i"], z["xy_j"], int(z["num_inliers"]), int(z["num_matches"]),
                     float(z["score"]), rel if rel.size else None)


MATCH_MEMO_BYTES = 256 << 20  # match files read are kept in memory up to this many bytes of arrays
_MATCH_MEMO: OrderedDict[tuple, tuple[PairMatch, float]] = OrderedDict()
_MATCH_MEMO_SIZE = [0]


def _match_nbytes(m: PairMatch) -> int:
    return m.idx.nbytes + m.xy_i.nbytes + m.xy_j.nbytes + 256


def read_match_file(path: Path, names: tuple[str, str] | None = None) -> tuple[PairMatch, float] | None:
    """The match and its seconds of a match file, None when there is none; ``io.DamagedCacheFile``
    when it is damaged: unreadable, other arrays than :data:`MATCH_SPEC`, indices below 0, a
    relative pose of other than 7 numbers, or not the pair ``names`` (canonical order) when given.

    Kept in a process-wide memory (least recently used first out, up to :data:`MATCH_MEMO_BYTES`),
    keyed by the file's path, size and modification time: a benchmark trains a dozen runs of one
    capture in one process, and each run's caches and anchors would read the same files again
    (2-3 ms each: 7-10 s a run on roof's 2,400 pairs).
    """
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    key = (str(path), st.st_size, st.st_mtime_ns)
    hit = _MATCH_MEMO.get(key)
    if hit is not None:
        _MATCH_MEMO.move_to_end(key)
        return hit
    z = read_cache_npz(path, MATCH_SPEC)
    if z["rel_init"].size not in (0, 7) or (z["idx"] < 0).any():
        raise DamagedCacheFile(path, "its indices or relative pose are not those of a match")
    if names is not None and tuple(str(n) for n in z["names"]) != tuple(names):
        raise DamagedCacheFile(path, f"it holds the pair {tuple(str(n) for n in z['names'])}, expected {names}")
    hit = pair_match(z), float(z["seconds"])
    for arr in (hit[0].idx, hit[0].xy_i, hit[0].xy_j, hit[0].rel_init):
        if arr is not None:
            arr.flags.writeable = False  # (shared by every reader of the file)
    _MATCH_MEMO[key] = hit
    _MATCH_MEMO_SIZE[0] += _match_nbytes(hit[0])
    while _MATCH_MEMO_SIZE[0] > MATCH_MEMO_BYTES and _MATCH_MEMO:
        _MATCH_MEMO_SIZE[0] -= _match_nbytes(_MATCH_MEMO.popitem(last=False)[1][0])
    return hit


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
    if lazy_torch.loaded():  # as DataLoader workers do (torch re-creates its pool after a fork)
        lazy_torch.torch.set_num_threads(1)
    _blas_threads(1)  # OpenBLAS shuts its threads down before a fork: safe to set here


def features_task(args: tuple) -> dict[str, np.ndarray]:
    return feature_arrays(*args)


def _worker_keypoints(path: str, method: str) -> Keypoints:
    if path in _WORKER_KP:
        _WORKER_KP.move_to_end(path)
        return _WORKER_KP[path]
    kp = _WORKER_KP[path] = read_keypoints(path, method)
    while len(_WORKER_KP) > 32:
        _WORKER_KP.popitem(last=False)
    return kp


def pairs_task(args: tuple) -> list[dict[str, np.ndarray]]:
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
