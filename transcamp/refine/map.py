"""The map of the training views: 3D points triangulated from the known training poses.

Built from the features of the dataset's graph cache ("triangulation from known poses", as hloc
does it): the training views are paired with their nearest views by pose (and their capture
neighbours), each pair's verified matches come from the graph cache when it holds them or are
computed with ``graph.matching.match_pair`` on undistorted keypoints, tracks are the connected
components of the matches, and ``triangulate.triangulate_tracks`` turns them into points.

Cache layout, inside the graph cache folder (``GraphCache.root``)::

    map-<mhash>/                 mhash: the matching settings (as ``matches-<mhash>``)
        pairs/<pair>.npz         verified matches of training pairs the graph cache lacks (idx, num_inliers,
                                 names), keyed as the graph cache's match files (names and image digests)
        map-<shash>-<digest>.npz the map of one training set: shash hashes the map settings, digest the
                                 training frames (names, image digests, poses, intrinsics, distortion)
        map-<shash>-<digest>.json  its statistics

Every file is written atomically and privately (0600, folders 0700); an interrupted build keeps
the pairs it matched and resumes from them (triangulation itself takes seconds and is redone).
A pair file or map that cannot be read back as written (cut short, a zip CRC-32 that disagrees,
other arrays, observations of views or points it does not have) is deleted with a warning and
built again; :meth:`SceneMap.load` of a damaged map names it and says to delete it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from transcamp.digests import image_digest
from transcamp.errors import TransCampError
from transcamp.graph.cache import GraphCache, canonical, select_pairs
from transcamp.graph.features import Keypoints
from transcamp.graph.matching import match_pair
from transcamp.io import (
    DamagedCacheFile,
    discard_damaged,
    private_dir,
    read_cache_npz,
    write_atomic_json,
    write_atomic_npz,
)
from transcamp.poses import quat_to_matrix
from transcamp.refine.cameras import distortion_of, require_intrinsics, undistorted
from transcamp.refine.settings import RefineSettings
from transcamp.refine.triangulate import connected_tracks, triangulate_tracks

MAP_VERSION = 1
MAP_ARRAYS = ("K", "R", "t", "sizes", "num_kp", "K_image", "dist", "points", "errors", "obs_view", "obs_kp",
              "obs_point")
MAP_SPEC = {"names": ("U", ("V",)), "version": (np.int64, ()), "stats": ("U", ()),
            "K": (np.float64, ("V", 3, 3)), "R": (np.float64, ("V", 3, 3)), "t": (np.float64, ("V", 3)),
            "sizes": (np.int64, ("V", 2)), "num_kp": (np.int64, ("V",)), "K_image": (np.float64, ("V", 3, 3)),
            "dist": (np.float64, ("V", None)), "points": (np.float64, ("P", 3)), "errors": (np.float64, ("P",)),
            "obs_view": (np.int64, ("O",)), "obs_kp": (np.int64, ("O",)), "obs_point": (np.int64, ("O",))}
PAIR_SPEC = {"idx": (np.int32, ("M", 2)), "num_inliers": (np.int64, ()), "names": ("U", (2,))}


def _sha(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _dist_array(frames: Sequence) -> np.ndarray:
    dists = [distortion_of(f) for f in frames]
    n = max([len(d) for d in dists if d is not None], default=4)
    n = 8 if n <= 8 else 14
    out = np.zeros((len(frames), n))
    for i, d in enumerate(dists):
        if d is not None:
            out[i, :len(d)] = d
    return out


def training_digest(frames: Sequence) -> str:
    """Digest of a training set: names, image digests, poses, intrinsics and distortion of every frame."""
    dist = _dist_array(frames)
    rows = [[f.name, image_digest(f.image), np.round(f.q, 9).tolist(), np.round(f.t, 9).tolist(),
             np.round(f.K, 6).tolist(), np.round(d, 9).tolist()] for f, d in zip(frames, dist)]
    return _sha(sorted(rows))[:16]


@dataclass
class SceneMap:
    """Map points and the training views that observe them.

    Views: ``names``, pinhole ``K [V,3,3]`` at feature resolution, world-to-camera ``R [V,3,3]``,
    ``t [V,3]``, feature image ``sizes [V,2]``, keypoint counts ``num_kp [V]``, original
    intrinsics ``K_image`` and distortion ``dist [V,n]`` (to undistort the cached keypoints).
    Points: ``points [P,3]``, mean reprojection ``errors [P]`` (px). Observations:
    ``obs_view``, ``obs_kp``, ``obs_point`` ``[O]``. ``cache`` is the training views' graph cache.
    """

    names: list[str]
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    sizes: np.ndarray
    num_kp: np.ndarray
    K_image: np.ndarray
    dist: np.ndarray
    points: np.ndarray
    errors: np.ndarray
    obs_view: np.ndarray
    obs_kp: np.ndarray
    obs_point: np.ndarray
    stats: dict = field(default_factory=dict)
    path: Path | None = None
    cache: GraphCache | None = field(default=None, repr=False)
    _point_ids: dict = field(default_factory=dict, repr=False)
    _kps: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def centres(self) -> np.ndarray:
        return -np.einsum("vji,vj->vi", self.R, self.t)

    @property
    def axes(self) -> np.ndarray:
        """Optical axes of the views in world coordinates ``[V,3]``."""
        return self.R[:, 2, :].copy()

    def point_ids(self, v: int) -> np.ndarray:
        """Map point of every keypoint of view ``v`` (-1: none)."""
        if v not in self._point_ids:
            ids = np.full(int(self.num_kp[v]), -1, np.int64)
            sel = self.obs_view == v
            ids[self.obs_kp[sel]] = self.obs_point[sel]
            self._point_ids[v] = ids
        return self._point_ids[v]

    def keypoints(self, v: int) -> Keypoints:
        """Undistorted keypoints of view ``v`` (from the graph cache)."""
        if v not in self._kps:
            if self.cache is None:
                raise TransCampError("SceneMap.keypoints: the map was loaded without its graph cache")
            dist = self.dist[v] if np.any(self.dist[v]) else None
            self._kps[v] = undistorted(self.cache.keypoints(self.names[v]), self.K_image[v], dist)
        return self._kps[v]

    def map_keypoints(self, v: int) -> tuple[Keypoints, np.ndarray]:
        """The undistorted keypoints of view ``v`` that observe a map point, and those points."""
        key = ("map", v)
        if key not in self._kps:
            kp, ids = self.keypoints(v), self.point_ids(v)
            sel = np.flatnonzero(ids >= 0)
            sub = dataclasses.replace(kp, xy=kp.xy[sel], desc=kp.desc[sel],
                                      response=None if kp.response is None else kp.response[sel])
            self._kps[key] = (sub, ids[sel])
        return self._kps[key]

    def save(self, path: Path) -> Path:
        arrays = {k: getattr(self, k) for k in MAP_ARRAYS}
        write_atomic_npz(path, private=True, names=np.array(self.names), version=np.int64(MAP_VERSION),
                         stats=np.array(json.dumps(self.stats)), **arrays)
        return path

    @classmethod
    def load(cls, path: Path, cache: GraphCache | None = None) -> SceneMap:
        """The map saved in ``path``; ``io.DamagedCacheFile`` (one line: delete it to rebuild) when it
        cannot be read as written or its observations name views, points or keypoints it lacks."""
        z = read_cache_npz(path, MAP_SPEC)
        if int(z["version"]) != MAP_VERSION:
            raise DamagedCacheFile(path, f"map version {int(z['version'])}, expected {MAP_VERSION}")
        views, points, obs_view = len(z["names"]), len(z["points"]), z["obs_view"]
        if (obs_view.size and (obs_view.min() < 0 or obs_view.max() >= views or z["obs_point"].min() < 0
                               or z["obs_point"].max() >= points or z["obs_kp"].min() < 0
                               or (z["obs_kp"] >= z["num_kp"][obs_view]).any())):
            raise DamagedCacheFile(path, "observations of views, points or keypoints the map does not have")
        try:
            stats = json.loads(str(z["stats"]))
        except ValueError as exc:
            raise DamagedCacheFile(path, f"unreadable statistics ({exc})") from exc
        if not isinstance(stats, dict):
            raise DamagedCacheFile(path, "unreadable statistics (not a mapping)")
        return cls(names=[str(n) for n in z["names"]], stats=stats, path=Path(path), cache=cache,
                   **{k: z[k] for k in MAP_ARRAYS})


def map_folder(cache: GraphCache) -> Path:
    """The map folder of a graph cache's matching settings."""
    return cache.root / f"map-{cache.settings.match_hash()}"


def map_path(cache: GraphCache, settings: RefineSettings, frames: Sequence) -> Path:
    """The file of the map of training ``frames`` with the map settings of ``settings``."""
    h = _sha({"version": MAP_VERSION, **settings.map_dict()})[:10]
    return map_folder(cache) / f"map-{h}-{training_digest(frames)}.npz"


def map_pairs(frames: Sequence, neighbours: int, max_angle_deg: float) -> list[tuple[str, str]]:
    """Training pairs of the map: each view with its ``neighbours`` nearest views by camera centre
    among those whose optical axis is within ``max_angle_deg``, plus its capture neighbours."""
    if len(frames) < 2:
        return []
    C = np.stack([f.t for f in frames])
    A = np.stack([np.asarray(quat_to_matrix(np.asarray(f.q, np.float64)))[:, 2] for f in frames])
    D = np.linalg.norm(C[:, None] - C[None], axis=-1)
    D[A @ A.T < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(D, np.inf)
    out = set(select_pairs(frames, "temporal", k=min(neighbours, len(frames) - 1)))
    for i in range(len(frames)):
        for j in np.argsort(D[i], kind="stable")[:neighbours]:
            if np.isfinite(D[i, j]):
                out.add(canonical(frames[i].name, frames[j].name))
    return sorted(out)


def _pair_file(cache: GraphCache, folder: Path, a: str, b: str) -> Path:
    return folder / "pairs" / f"{cache.pair_key(a, b)}.npz"


def _pair_idx(cache: GraphCache, folder: Path, a: str, b: str) -> np.ndarray | None:
    """Cached verified matches ``[M,2]`` of ``(a, b)`` (canonical order): graph cache first, then map
    pairs; None when neither has them (a damaged map pair file is deleted: matched again)."""
    m = cache.match(a, b)
    if m is not None:
        return m.idx
    path = _pair_file(cache, folder, a, b)
    if not path.exists():
        return None
    try:
        z = read_cache_npz(path, PAIR_SPEC)
        if tuple(str(n) for n in z["names"]) != (a, b) or (z["idx"] < 0).any():
            raise DamagedCacheFile(path, "not the matches of this pair")
        return z["idx"]
    except DamagedCacheFile as exc:
        discard_damaged(exc)
    return None


def build_map(frames: Sequence, cache: GraphCache, settings: RefineSettings | None = None, progress: bool = True,
              callback: Callable[[str, str], None] | None = None, rebuild: bool = False) -> SceneMap:
    """The map of the training ``frames`` (features in ``cache``): loaded when built before, else built.

    ``callback(kind, key)`` runs after each matched pair is written (``kind`` "map-pair").
    """
    settings = settings or RefineSettings()
    frames = sorted(frames, key=lambda f: f.name)
    if not frames:
        raise TransCampError("refine: no training frames to build a map from")
    require_intrinsics(frames, "training")
    folder = map_folder(cache)
    private_dir(folder / "pairs")
    target = map_path(cache, settings, frames)
    if target.exists() and not rebuild:
        try:
            smap = SceneMap.load(target, cache)
            if smap.names != [f.name for f in frames]:
                raise DamagedCacheFile(target, "the map of other views")
            return smap
        except DamagedCacheFile as exc:
            discard_damaged(exc)
    t0 = time.perf_counter()
    dist = _dist_array(frames)
    kps = [undistorted(cache.keypoints(f.name), f.K, d if np.any(d) else None) for f, d in zip(frames, dist)]
    pos = {f.name: i for i, f in enumerate(frames)}
    pairs = map_pairs(frames, settings.map_neighbours, settings.map_view_angle)
    todo = [p for p in pairs if _pair_idx(cache, folder, *p) is None]
    kw = cache.settings.match_kwargs()
    for a, b in tqdm(todo, desc="map pairs", unit="pair", disable=not progress, leave=False):
        i, j = pos[a], pos[b]
        m = match_pair(kps[i], kps[j], K_i=frames[i].K, K_j=frames[j].K, **{**kw, "two_view": False})
        write_atomic_npz(_pair_file(cache, folder, a, b), private=True, idx=m.idx,
                         num_inliers=np.int64(m.num_inliers), names=np.array([a, b]))
        if callback:
            callback("map-pair", f"{a}|{b}")
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in kps])])
    edges = []
    used_pairs = 0
    for a, b in pairs:
        idx = _pair_idx(cache, folder, a, b)
        if idx is None or len(idx) == 0:
            continue
        used_pairs += 1
        edges.append(np.stack([offsets[pos[a]] + idx[:, 0], offsets[pos[b]] + idx[:, 1]], 1))
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    labels = connected_tracks(int(offsets[-1]), edges)
    nodes = np.flatnonzero(labels >= 0)
    _, track = np.unique(labels[nodes], return_inverse=True)
    view = np.searchsorted(offsets, nodes, side="right") - 1
    kp = nodes - offsets[view]
    Kf = np.stack([k.scaled_intrinsics(f.K) for k, f in zip(kps, frames)])
    Rwc = np.stack([np.asarray(quat_to_matrix(np.asarray(f.q, np.float64))) for f in frames])
    R = np.transpose(Rwc, (0, 2, 1))
    t = -np.einsum("vij,vj->vi", R, np.stack([f.t for f in frames]))
    xy = np.concatenate([k.xy for k in kps])[nodes] if len(nodes) else np.zeros((0, 2), np.float32)
    tri = triangulate_tracks(track, view, xy, Kf, R, t, settings.map_max_error, settings.min_parallax_deg,
                             settings.min_track)
    kept = np.flatnonzero(tri["keep"])
    new_id = np.full(len(tri["keep"]), -1, np.int64)
    new_id[kept] = np.arange(len(kept))
    ok = tri["valid"]
    obs_point = new_id[track[ok]]
    err = tri["error"][ok]
    counts = np.bincount(obs_point, minlength=len(kept))
    errors = np.bincount(obs_point, weights=err, minlength=len(kept)) / np.maximum(counts, 1)
    smap = SceneMap(names=[f.name for f in frames], K=Kf, R=R, t=t,
                    sizes=np.array([k.size for k in kps], np.int64).reshape(-1, 2),
                    num_kp=np.array([len(k) for k in kps], np.int64),
                    K_image=np.stack([np.asarray(f.K, np.float64) for f in frames]), dist=dist,
                    points=tri["points"][kept], errors=errors, obs_view=view[ok].astype(np.int64),
                    obs_kp=kp[ok].astype(np.int64), obs_point=obs_point, cache=cache)
    smap.stats = map_statistics(smap, err, tri["parallax"][kept], num_tracks=len(tri["keep"]), pairs=len(pairs),
                                used_pairs=used_pairs, computed=len(todo), seconds=time.perf_counter() - t0)
    smap.path = smap.save(target)
    write_atomic_json(target.with_suffix(".json"), smap.stats, sort_keys=True, private=True)
    return smap


def _quantiles(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {}
    qs = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)
    return {f"q{int(q * 100):02d}": float(v) for q, v in zip(qs, np.quantile(x, qs))} | {"mean": float(x.mean())}


def map_statistics(smap: SceneMap, obs_error, parallax, num_tracks: int, pairs: int, used_pairs: int,
                   computed: int, seconds: float) -> dict:
    """Points, track lengths, reprojection error (px) and parallax of a map, and what building it cost."""
    track_len = np.bincount(smap.obs_point, minlength=len(smap.points))
    per_view = np.bincount(smap.obs_view, minlength=len(smap.names))
    return {"views": len(smap.names), "pairs": pairs, "pairs_with_matches": used_pairs, "pairs_computed": computed,
            "tracks": int(num_tracks), "points": len(smap.points), "observations": int(len(smap.obs_point)),
            "track_length": _quantiles(track_len), "reprojection_error_px": _quantiles(obs_error),
            "parallax_deg": _quantiles(parallax), "points_per_view": _quantiles(per_view),
            "views_without_points": int((per_view == 0).sum()), "seconds": float(seconds)}


def format_map_stats(stats: dict, path: Path | None = None) -> str:
    """Human-readable summary of :func:`map_statistics` (printed by ``transcamp prepare --map``)."""

    def q(d, fmt="{:.3g}"):
        return " ".join(f"{k}={fmt.format(v)}" for k, v in d.items()) if d else "-"

    lines = [f"map: {stats['points']} points from {stats['tracks']} tracks over {stats['views']} training views "
             f"({stats['pairs_with_matches']} of {stats['pairs']} pairs with matches, "
             f"{stats['pairs_computed']} of them matched for the map; built in {stats['seconds']:.1f} s)",
             f"track length:           {q(stats['track_length'])}",
             f"reprojection error [px]: {q(stats['reprojection_error_px'])}",
             f"parallax [deg]:         {q(stats['parallax_deg'])}",
             f"points per view:        {q(stats['points_per_view'])} (views without points: "
             f"{stats['views_without_points']})"]
    if path is not None:
        lines.append(f"map in {path}")
    return "\n".join(lines)
