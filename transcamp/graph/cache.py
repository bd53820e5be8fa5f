"""The on-disk feature/match cache behind the view graphs (:class:`GraphCache`).

Layout of one dataset's graph cache (``CACHE/<dataset>-<hash>/graph``, see ``io.dataset_cache_dir``)::

    current.json                 settings of the last prepare (read by ``GraphCache(folder)``)
    features-<fhash>/            one ``<name>-<key>.npz`` per frame (xy, desc, size, scale, global, seconds)
    matches-<mhash>/             one ``<sha1 of the two frame keys>.npz`` per matched pair, edge or not
                                 (idx, xy_i, xy_j, num_inliers, num_matches, score, rel_init, seconds, names)
    matches-<mhash>/stats.json   graph statistics of the last prepare
    stats/<key>.json             the statistics of each frame set and pair list summarised
                                 (:meth:`GraphCache.cached_stats`)

``fhash`` hashes the feature settings, ``mhash`` the feature and matching settings, so changing the
matcher keeps the features and changing anything gives new folders (old ones stay until deleted).
A frame's key hashes its name (the path relative to the dataset root, hence one cache folder per
dataset) and its image's bytes (``digests.image_digest``): an image replaced under the same name
gets new feature and match files. Names stay the identity in memory, so a cache answers for the
frames it was given (``frames=``, :meth:`GraphCache.add_frames`, :meth:`GraphCache.prepare`).

Every file is written atomically (``io.write_atomic_*``) and privately (0600, folders 0700): a file
that exists is complete, and an interrupted prepare resumes where it stopped. A file that cannot
be read back as written (cut short, a zip CRC-32 that disagrees, other arrays) is deleted with
a warning and computed again.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from transcamp.digests import image_digest
from transcamp.errors import TransCampError
from transcamp.graph.features import FEATURE_KEYS, GLOBAL_SIZE, Keypoints, feature_arrays
from transcamp.graph.matching import PairMatch
from transcamp.graph.settings import GraphSettings
from transcamp.graph.viewgraph import FIELDS, ViewGraph, build_graph
from transcamp.graph.workers import (
    KEYPOINT_KEYS,
    PAIR_CHUNK,
    features_task,
    keypoints_of,
    pair_arrays,
    pair_match,
    pairs_task,
    read_features,
    read_match_file,
    resolve_workers,
    worker_pool,
)
from transcamp.io import (
    DamagedCacheFile,
    discard_damaged,
    private_dir,
    read_checked_json,
    write_atomic_bytes,
    write_atomic_json,
    write_atomic_npz,
    write_checked_json,
)
from transcamp.lazy_torch import torch
from transcamp.poses import quat_angle, relative_qt

PAIR_MODES = ("temporal", "retrieval", "all")
GRAPH_MEMO = 4096  # windows GraphCache.graph keeps (8 KB each at 4 frames and 32 correspondences)


def _frame_key(name: str, digest: str) -> str:
    """A frame's file name: the end of its name (for people) and a hash of its name and image digest."""
    tail = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[-60:]
    return f"{tail}-{hashlib.sha1(f'{name}|{digest}'.encode()).hexdigest()[:16]}"


def _pair_key(key_a: str, key_b: str) -> str:
    return hashlib.sha1(f"{key_a}\n{key_b}".encode()).hexdigest()[:24]


def canonical(a: str, b: str) -> tuple[str, str]:
    """The stored order of a pair (names sorted)."""
    return (a, b) if a <= b else (b, a)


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
                      workers: int | None = None, computed: dict | None = None) -> FeaturePrefetch:
    """Start computing the missing features of ``frames`` in worker processes and return at once.

    For a caller with other work first (``localize``: the backbone): the features are ready
    (``wait()``) by the time the graph cache is prepared, which then only matches. ``computed``:
    feature arrays by frame name done already with these settings (``FeatureThread.collect()``),
    written first.
    """
    frames = list(frames)
    cache = GraphCache(cache_dir, settings, frames=frames)
    if computed:
        cache.write_features(computed)
    return FeaturePrefetch(cache, frames, workers)


def select_pairs(
    frames: Sequence, pairs: str = "temporal", k: int = 7, r: int = 0, descriptors: np.ndarray | None = None,
    stride: int = 1,
) -> list[tuple[str, str]]:
    """Pairs to match, each once in canonical order, sorted by position in ``frames``.

    ``temporal``: frames at most ``k`` apart in their sequence (ordered by index; every frame of
    an unnamed sequence counts as one sequence) — at most ``k`` new pairs per frame, so a window
    of ``k + 1`` consecutive frames is complete — and, with ``stride`` s, only those a multiple of
    s apart (``k / s`` per frame: the pairs of windows taking every s-th frame); plus each
    frame's ``r`` most similar frames by global descriptor. ``retrieval``: each frame's ``k`` most
    similar frames only (unordered sets). ``all``: every pair, ``M (M - 1) / 2`` (small sets only).
    """
    if pairs not in PAIR_MODES:
        raise TransCampError(f"--pairs: unknown mode {pairs!r} (choose from {', '.join(PAIR_MODES)})")
    if k < 0 or r < 0:
        raise TransCampError(f"--neighbours and --retrieval must be >= 0, got {k} and {r}")
    if stride < 1:
        raise TransCampError(f"select_pairs: stride must be >= 1, got {stride}")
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
                for g in seq[i + stride : i + 1 + k : stride]:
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


def window_pairs(frames: Sequence, windows: Sequence[Sequence[int]]) -> list[tuple[str, str]]:
    """The frame pairs inside the windows: the only pairs prediction reads, hence the only ones to match
    (``localizer.Localizer.predict``, refine's query cache)."""
    pairs = {canonical(frames[a].name, frames[b].name) for w in windows for a in w for b in w if a != b}
    return sorted(pairs)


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
    ``frames``: the frames it answers for (:meth:`add_frames`; :meth:`prepare` adds its own).
    """

    def __init__(
        self, cache_dir: str | Path, settings: GraphSettings | None = None, keypoint_memo: int = 128,
        keep_computed: bool = False, persist: bool = True, frames: Sequence = (),
    ):
        """``keep_computed``: hold the matches :meth:`prepare` computes in memory, for a caller
        that reads them back at once (``localize``: 1-2 ms a pair saved), as well as writing them.
        ``persist=False`` (needs ``keep_computed``): only hold them, never write match files, for a
        cache that is thrown away afterwards (``localize`` without ``--cache``: writing took the
        parent 3-5 ms a pair, more than the pool took to compute one)."""
        if not persist and not keep_computed:
            raise ValueError("GraphCache(persist=False) needs keep_computed=True: the matches would be lost")
        self.root = Path(cache_dir)
        self.keep_computed = keep_computed
        self.persist = persist
        if settings is None:
            cur = self.root / "current.json"
            if not cur.exists():
                raise TransCampError(f"{cur}: no prepared graph cache here (run `transcamp prepare` first)")
            try:
                settings = GraphSettings.from_dict(json.loads(cur.read_text())["settings"])
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise TransCampError(f"{cur}: unreadable cache settings ({exc}); delete it and run "
                                     "`transcamp prepare` again") from exc
        self.settings = settings
        self.feature_dir = self.root / f"features-{settings.feature_hash()}"
        self.match_dir = self.root / f"matches-{settings.match_hash()}"
        try:
            private_dir(self.root)
            for d, keys in ((self.feature_dir, FEATURE_KEYS), (self.match_dir, None)):
                private_dir(d)
                meta = d / "settings.json"
                if not meta.exists():
                    sd = settings.to_dict()
                    write_atomic_json(meta, {k: sd[k] for k in keys} if keys else sd, sort_keys=True, private=True)
        except OSError as exc:
            raise TransCampError(f"{self.root}: cannot create the cache folder ({exc})") from exc
        self._frames: dict[str, object] = {}
        self._digests: dict[str, str] = {}
        self._keys: dict[str, str] = {}
        self._kp: OrderedDict[str, Keypoints] = OrderedDict()
        self._kp_memo = keypoint_memo
        self._sizes: dict[str, tuple[int, int]] = {}
        self._pairs: dict[tuple[str, str], PairMatch | None] = {}
        self._pair_seconds: dict[tuple[str, str], float | None] = {}
        self._graphs: OrderedDict[tuple, ViewGraph] = OrderedDict()
        self.last_run: dict = {}
        self.pairs: list[tuple[str, str]] = []
        self.summary: dict = {}
        self.add_frames(frames)

    # frames and paths -----------------------------------------------------
    def add_frames(self, frames: Sequence) -> None:
        """Answer for ``frames`` (by name) from now on: their files are keyed by name and image bytes.

        A frame whose image changed since it was added gets new keys, and what this cache
        remembered in memory is forgotten."""
        for f in frames:
            digest = image_digest(f.image)
            if self._digests.get(f.name, digest) != digest:
                for memo in (self._kp, self._sizes, self._pairs, self._pair_seconds, self._graphs):
                    memo.clear()
            self._frames[f.name], self._digests[f.name] = f, digest
            self._keys[f.name] = _frame_key(f.name, digest)

    def frame_key(self, name: str) -> str:
        """The on-disk key of frame ``name`` (its name and image digest)."""
        key = self._keys.get(name)
        if key is None:
            raise TransCampError(f"graph cache {self.root}: frame {name!r} is not one of the frames it was given "
                                 "(GraphCache(frames=) or add_frames)")
        return key

    def feature_path(self, name: str) -> Path:
        return self.feature_dir / f"{self.frame_key(name)}.npz"

    def pair_key(self, a: str, b: str) -> str:
        """The on-disk key of the pair of frames ``a``, ``b`` (either order): from both frames' keys."""
        a, b = canonical(a, b)
        return _pair_key(self.frame_key(a), self.frame_key(b))

    def pair_path(self, a: str, b: str) -> Path:
        return self.match_dir / f"{self.pair_key(a, b)}.npz"

    def has_features(self, name: str) -> bool:
        return name in self._keys and self.feature_path(name).exists()

    def has_pair(self, a: str, b: str) -> bool:
        """Whether the pair was matched (False for a frame this cache was not given)."""
        if a not in self._keys or b not in self._keys:
            return False
        return (not self.persist and self._pairs.get(canonical(a, b)) is not None) or self.pair_path(a, b).exists()

    # features -------------------------------------------------------------
    def adopt_features(self, source_dir: str | Path, names: Sequence[tuple[str, str]]) -> int:
        """Take the feature files another graph cache folder already holds for the same images, so
        that they are not extracted again: ``names`` are ``(name there, name here)`` pairs (those
        whose frame here is not among this cache's frames are left out). Only files of the same
        feature settings are taken (hard links, or copies across file systems); frames this cache
        has already are left alone. Returns how many were taken."""
        source = Path(source_dir) / self.feature_dir.name
        if not source.is_dir() or source.resolve() == self.feature_dir.resolve():
            return 0
        taken = 0
        for there, here in names:
            if here not in self._digests:
                continue
            src, dst = source / f"{_frame_key(there, self._digests[here])}.npz", self.feature_path(here)
            if dst.exists() or not src.is_file():
                continue
            try:
                os.link(src, dst)
            except OSError:
                write_atomic_bytes(dst, src.read_bytes(), private=True)
            taken += 1
        return taken

    def write_features(self, computed: dict[str, dict[str, np.ndarray]]) -> int:
        """Write feature files computed elsewhere (:class:`~transcamp.graph.features.FeatureThread`
        with these settings), by frame name; frames this cache has already are left alone."""
        todo = [name for name in computed if not self.has_features(name)]
        for name in todo:
            write_atomic_npz(self.feature_path(name), private=True, **computed[name])
        return len(todo)

    def _checked_feature_path(self, name: str) -> Path:
        path = self.feature_path(name)
        if not path.exists():
            raise TransCampError(f"{path}: no cached features for frame {name!r} (run `transcamp prepare`)")
        return path

    def _features(self, name: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Arrays ``keys`` of a frame's feature file; a damaged file is computed again."""
        path = self._checked_feature_path(name)
        try:
            return read_features(path, self.settings.features, keys)
        except DamagedCacheFile as exc:
            self._rebuild_features(name, exc)
            return read_features(path, self.settings.features, keys)

    def _rebuild_features(self, name: str, exc: DamagedCacheFile) -> None:
        discard_damaged(exc)
        self._kp.pop(name, None)
        self._sizes.pop(name, None)
        frame = self._frames[name]
        write_atomic_npz(self.feature_path(name), private=True, **feature_arrays(self.settings, frame.image, name))

    def keypoints(self, name: str) -> Keypoints:
        """Cached keypoints of a frame (kept in a small in-memory LRU)."""
        if name in self._kp:
            self._kp.move_to_end(name)
            return self._kp[name]
        kp = keypoints_of(self._features(name, KEYPOINT_KEYS), self.settings.features)
        self._kp[name] = kp
        while len(self._kp) > self._kp_memo:
            self._kp.popitem(last=False)
        return kp

    def size(self, name: str) -> tuple[int, int]:
        """``(w, h)`` of a frame's feature image."""
        if name not in self._sizes:
            self._sizes[name] = tuple(int(v) for v in self._features(name, ("size",))["size"])
        return self._sizes[name]

    def global_descriptors(self, names: Sequence[str]) -> np.ndarray:
        out = [self._features(n, ("glob",))["glob"] for n in names]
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
        """The match file of ``(a, b)`` (canonical order); a damaged one is matched again."""
        try:
            return read_match_file(self.pair_path(a, b), (a, b))
        except DamagedCacheFile as exc:
            discard_damaged(exc)
        arrays = self._compute_pair(self._frames[a], self._frames[b])
        if self.persist:
            write_atomic_npz(self.pair_path(a, b), private=True, **arrays)
        return pair_match(arrays), float(arrays["seconds"])

    def match(self, a: str, b: str) -> PairMatch | None:
        """Cached match of frames ``a`` and ``b`` seen from ``a``; None when never computed (also
        where a frame is not one this cache was given)."""
        if a not in self._keys or b not in self._keys:
            return None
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
        ``frames`` are added to the frames this cache answers for (:meth:`add_frames`). A damaged
        feature file is computed again, also one that a worker process found (then the work
        left resumes).
        """
        frames = list(frames)
        self.add_frames(frames)
        repaired: set[Path] = set()
        while True:
            try:
                return self._prepare(frames, pairs, progress, callback, workers)
            except DamagedCacheFile as exc:
                name = next((f.name for f in frames if self.feature_path(f.name).absolute() == exc.path), None)
                if name is None or exc.path in repaired:
                    raise
                repaired.add(exc.path)
                self._rebuild_features(name, exc)

    def _prepare(self, frames: list, pairs: Sequence[tuple[str, str]], progress: bool,
                 callback: Callable[[str, str], None] | None, workers: int | None) -> dict:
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
                results = pool.imap(features_task, [(self.settings, str(Path(f.image).absolute()), f.name)
                                                     for f in todo_f])
            for f, arrays in zip(todo_f, results):
                write_atomic_npz(self.feature_path(f.name), private=True, **arrays)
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
                chunks = pool.imap(pairs_task, [(self.settings, jobs[i:i + size]) for i in range(0, len(jobs), size)])
            done = iter(todo_p)
            for chunk in chunks:
                for arrays, (a, b) in zip(chunk, done):
                    if self.persist:
                        write_atomic_npz(self.pair_path(a, b), private=True, **arrays)
                    self._graphs.clear()
                    for key in ((a, b), (b, a)):
                        self._pairs.pop(key, None)
                    if self.keep_computed:  # (the arrays are those of the canonical order)
                        key = canonical(a, b)
                        self._pairs[key], self._pair_seconds[key] = pair_match(arrays), float(arrays["seconds"])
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
        """The window of frames ``names`` (in this order); pairs never matched are non-edges.

        Windows are remembered (up to :data:`GRAPH_MEMO` of them, until a pair is computed again):
        training draws the same few hundred windows every epoch, and assembling one costs 0.6 ms.
        The graphs returned are shared, so they are read, never written."""
        key = (tuple(names), kc)
        g = self._graphs.get(key)
        if g is not None:
            self._graphs.move_to_end(key)
            return g
        names = list(names)
        sizes = [self.size(n) for n in names]
        matches = {}
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                m = self.match(names[i], names[j])
                if m is not None:
                    matches[(i, j)] = m
        g = self._graphs[key] = build_graph(sizes, matches, kc or self.settings.corr_per_edge, names)
        for f in FIELDS:
            getattr(g, f).flags.writeable = False
        while len(self._graphs) > GRAPH_MEMO:
            self._graphs.popitem(last=False)
        return g

    # statistics -----------------------------------------------------------
    def cached_stats(self, frames: Sequence, pairs: Sequence[tuple[str, str]]) -> dict:
        """:meth:`stats`, or those of the same frames (names, images and poses) and
        pairs summarised before, when the last :meth:`prepare` computed nothing.

        Training and evaluation prepare the same splits again and again, and the statistics read
        every match file back (2-3 ms each: 4-6 s for 2,000 pairs). Match files never change once
        written, and one that is missing is computed again, which recomputes the statistics. A
        damaged statistics file (its digest disagrees) is summarised again.
        """
        digest = hashlib.sha1()
        for f in frames:
            digest.update(self.frame_key(f.name).encode() + b"\0")
            for v in (getattr(f, "q", None), getattr(f, "t", None)):
                digest.update(b"-" if v is None else np.asarray(v, np.float64).tobytes())
        digest.update("\n".join(f"{a}\0{b}" for a, b in pairs).encode())
        path = self.root / "stats" / f"{self.settings.match_hash()}-{digest.hexdigest()[:20]}.json"
        computed = self.last_run.get("features_computed", 1) + self.last_run.get("pairs_computed", 1)
        if computed == 0 and path.exists():
            try:
                stored = read_checked_json(path)
                if not isinstance(stored, dict):
                    raise DamagedCacheFile(path, "not the statistics of a graph")
                return {**stored, "last_run": self.last_run}
            except DamagedCacheFile as exc:
                discard_damaged(exc)
        st = self.stats(frames, pairs)
        private_dir(path.parent)
        write_checked_json(path, st)  # (in its own order, which the summary prints keep)
        return st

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
                z = self._features(n, ("xy", "seconds"))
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
