"""The data of a view page: a run's map, training cameras, evaluated frames, windows and thumbnails
(:func:`collect` -> :class:`ViewData`), read from the run, its eval folders and the caches."""

from __future__ import annotations

import base64
import csv
import json
import math
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from transcamp.config import cache_root, data_sections, window_size
from transcamp.datasets import load_section
from transcamp.embeddings import embed
from transcamp.errors import TransCampError, one_line
from transcamp.graph.cache import GraphCache
from transcamp.graph.prepare import graph_cache_dir, graph_settings
from transcamp.io import OutputKind, read_rgb
from transcamp.posefile import read_poses
from transcamp.poses import quat_to_matrix
from transcamp.predict import inference_windows
from transcamp.refine.map import SceneMap, map_path
from transcamp.refine.pipeline import format_report, owners, read_report
from transcamp.refine.runs import config_map, run_settings
from transcamp.runs import find_run_dir
from transcamp.score import format_summary

GENERATOR = "transcamp view"
MAX_POINTS = 20_000
THUMB_PX = 128
THUMB_QUALITY = 70
THUMB_BUDGET = 8 * 2**20      # base64 characters of all thumbnails together
PAGE_BOUND_MB = 15            # the stated bound for a 1,000-frame capture (docs/view.md)
FRUSTUM_SHARE = 0.04          # frustum depth, as a share of the scene's extent
EDGE_CLASSES = (1 / 3, 2 / 3)  # m_ij limits between the thin, middle and wide edges of the view graph
GT_COLOUR = "#2ca02c"
TRAIN_COLOUR = "#9a9a9a"
# (network, refined) colours of the estimates of each --eval folder, in order
EVAL_COLOURS = (("#ff7f0e", "#1f77b4"), ("#d62728", "#9467bd"), ("#8c564b", "#e377c2"), ("#bcbd22", "#17becf"))
ERROR_SCALE = [[0.0, "#1a9850"], [0.5, "#fee08b"], [1.0, "#d73027"]]
GRAPH_SCALE = [[0.0, "#9ecae1"], [1.0, "#08306b"]]


def is_view_page(path: Path) -> bool:
    """Whether ``path`` is a page this command wrote (its head names the generator)."""
    with open(path, "rb") as fh:
        return f'<meta name="generator" content="{GENERATOR}">'.encode() in fh.read(4096)


VIEW_FILE = OutputKind("a transcamp view page", accepts=is_view_page)


@dataclass
class Cameras:
    """Named cameras: camera-to-world ``q [N,4]``, centres ``t [N,3]`` (NaN: no pose), ``K [N,3,3]``
    and image ``sizes [N,2]`` (w, h) of the image as stored, and an index into the page's thumbnails."""

    names: list[str]
    q: np.ndarray
    t: np.ndarray
    K: np.ndarray
    sizes: np.ndarray
    thumbs: list[int] = field(default_factory=list)
    sequences: list[str] = field(default_factory=list)


@dataclass
class Estimate:
    """One estimate of the evaluated frames (``q``, ``t`` NaN where the eval has none) and its errors."""

    label: str
    eval_index: int
    refined: bool
    q: np.ndarray
    t: np.ndarray
    te: np.ndarray
    re: np.ndarray


@dataclass
class EvalInfo:
    """One ``--eval`` folder: its label, summary table, CDF (a data URI) and per-frame refine rows."""

    folder: Path
    label: str
    summary: str
    cdf: str
    rows: list[dict | None]


@dataclass
class ViewData:
    """Everything the page shows (:func:`render_page` turns it into HTML)."""

    title: str
    units: str
    notes: list[str]
    points: np.ndarray
    colours: list[str]
    train: Cameras
    frames: Cameras
    estimates: list[Estimate]
    evals: list[EvalInfo]
    windows: list[dict]
    frame_window: list[int]
    thumbs: list[str]
    train_points: list[int] = field(default_factory=list)


# --------------------------------------------------------------------------- images

def _resized(rgb: np.ndarray, px: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    s = min(1.0, px / max(h, w))
    if s >= 1.0:
        return rgb
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def _jpeg(rgb: np.ndarray, quality: int = THUMB_QUALITY) -> str:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise TransCampError("transcamp view: OpenCV could not encode a thumbnail as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode("ascii")


def encode_thumbnails(images: list[np.ndarray | None], px: int = THUMB_PX, budget: int = THUMB_BUDGET) -> list[str]:
    """JPEG data URIs of ``images`` (RGB, at most ``px`` on the long side; None gives ""), made smaller
    (to at most 32 px) until all of them together take at most ``budget`` characters."""
    small = [None if im is None else _resized(im, px) for im in images]
    while True:
        out = ["" if im is None else _jpeg(im) for im in small]
        total = sum(len(s) for s in out)
        if total <= budget or px <= 32:
            return out
        px = max(32, int(px * math.sqrt(budget / total) * 0.95))
        small = [None if im is None else _resized(im, px) for im in small]


class Images:
    """Reads each frame's image at most once, keeping only a copy of at most ``px`` pixels on its long
    side and its size (a thousand full-resolution images would not fit in memory)."""

    def __init__(self, frames, px: int):
        self.paths = {f.name: f.image for f in frames}
        self.px = max(1, px)
        self.small: dict[str, np.ndarray | None] = {}
        self.sizes: dict[str, tuple[int, int] | None] = {}

    def full(self, name: str) -> np.ndarray | None:
        """The image at full resolution (None when unreadable)."""
        try:
            image = read_rgb(self.paths[name])
        except TransCampError:
            image = None
        self.sizes[name] = None if image is None else (image.shape[1], image.shape[0])
        self.small[name] = None if image is None else _resized(image, self.px)
        return image

    def thumb(self, name: str) -> np.ndarray | None:
        if name not in self.small:
            self.full(name)
        return self.small[name]

    def size(self, name: str) -> tuple[int, int] | None:
        self.thumb(name)
        return self.sizes[name]


# --------------------------------------------------------------------------- geometry

def frustum_polylines(q: np.ndarray, t: np.ndarray, K: np.ndarray, sizes: np.ndarray, depth: float) -> np.ndarray:
    """``[N*12, 3]``: each camera's frustum as one polyline of 12 rows (NaN rows are gaps): the image
    rectangle at ``depth`` in front of the centre and its four edges to the centre (OpenCV axes)."""
    n = len(t)
    out = np.full((n, 12, 3), np.nan)
    ok = np.isfinite(t).all(1) & np.isfinite(q).all(1)
    if not ok.any():
        return out.reshape(-1, 3)
    w, h = sizes[ok, 0].astype(np.float64), sizes[ok, 1].astype(np.float64)
    uv = np.stack([np.stack([np.zeros_like(w), np.zeros_like(h)], 1), np.stack([w, np.zeros_like(h)], 1),
                   np.stack([w, h], 1), np.stack([np.zeros_like(w), h], 1)], 1)          # [n,4,2]
    pix = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1)
    rays = np.einsum("nij,nkj->nki", np.linalg.inv(K[ok]), pix)
    local = rays / rays[..., 2:3] * depth
    R = np.asarray(quat_to_matrix(q[ok].astype(np.float64)))
    corners = np.einsum("nij,nkj->nki", R, local) + t[ok, None, :]
    c = t[ok]
    p1, p2, p3, p4 = (corners[:, i] for i in range(4))
    gap = np.full_like(c, np.nan)
    out[ok] = np.stack([p1, p2, p3, p4, p1, c, p2, gap, p3, c, p4, gap], 1)
    return out.reshape(-1, 3)


def default_intrinsics(size) -> np.ndarray:
    """A pinhole for an image without intrinsics: focal length = width (53 degrees across)."""
    w, h = float(size[0]), float(size[1])
    return np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]])


# --------------------------------------------------------------------------- reading a run and its evals

def _read_config(run_dir: Path) -> dict:
    import yaml

    path = run_dir / "config.yaml"
    try:
        cfg = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise TransCampError(f"RUN {run_dir}: cannot read config.yaml ({one_line(exc)})") from None
    if not isinstance(cfg, dict) or not isinstance(cfg.get("graph"), dict) or "data" not in cfg:
        raise TransCampError(f"RUN {run_dir}: config.yaml is not a transcamp run config")
    return cfg


def _read_metrics(folder: Path) -> dict:
    path = folder / "metrics.json"
    if not path.is_file():
        raise TransCampError(f"--eval {folder}: no metrics.json (is this a `transcamp eval` folder? run "
                             f"`transcamp eval --run RUN --out {folder}` first)")
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise TransCampError(f"{path}: unreadable ({one_line(exc)}); run `transcamp eval` again") from None
    for key in ("variant", "split", "units", "skip"):
        if key not in metrics:
            raise TransCampError(f"{path}: no {key!r} (written by an older transcamp eval?); run `transcamp eval` "
                                 "again")
    return metrics


def _per_frame(folder: Path) -> dict[str, dict]:
    path = folder / "per_frame.csv"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            return {row["name"]: row for row in csv.DictReader(fh)}
    except (OSError, KeyError, csv.Error) as exc:
        raise TransCampError(f"{path}: unreadable ({one_line(exc)}); run `transcamp eval` again") from None


def _summary_text(metrics: dict, folder: Path) -> str:
    """The scores of ``transcamp score`` for this folder, and the refine report's line."""
    try:
        text = format_summary(metrics)
        return text + ("\n\n" + format_report(metrics["refine"]) if "refine" in metrics else "")
    except (KeyError, TypeError) as exc:
        raise TransCampError(f"{folder / 'metrics.json'}: incomplete ({exc!r} missing); run `transcamp eval` "
                             "again") from None


def _section_of(cfg: dict, names: list[str], split: str, folder: Path):
    """The dataset of the run holding the eval's frames (``data`` sections tried in order)."""
    for section in data_sections(cfg):
        ds = load_section(section)
        have = {f.name for f in ds.frames if f.split == split}
        if set(names) <= have:
            return ds
    raise TransCampError(f"--eval {folder}: its frames are in none of the run's datasets (split {split}); give an "
                         "eval folder of this run")


def _cameras(frames, images: Images) -> Cameras:
    sizes, Ks = [], []
    for f in frames:
        size = images.size(f.name)
        if size is None:
            size = (2 * float(f.K[0, 2]), 2 * float(f.K[1, 2])) if f.K is not None else (640, 480)
        sizes.append(size)
        Ks.append(np.asarray(f.K, np.float64) if f.K is not None else default_intrinsics(size))
    n = len(frames)
    return Cameras(names=[f.name for f in frames],
                   q=np.stack([np.asarray(f.q, np.float64) for f in frames]) if n else np.zeros((0, 4)),
                   t=np.stack([np.asarray(f.t, np.float64) for f in frames]) if n else np.zeros((0, 3)),
                   K=np.stack(Ks) if n else np.zeros((0, 3, 3)), sizes=np.array(sizes, np.float64).reshape(-1, 2),
                   sequences=[f.sequence for f in frames])


def _map(cfg: dict, train: list, settings, root: Path, build: bool, progress: bool) -> tuple[SceneMap | None, str]:
    """The run's refinement map from the graph cache (built with ``build``), or None and why."""
    if build:
        return config_map(cfg["graph"], train, settings, root, progress), ""
    folder = graph_cache_dir(train, root)
    gs = graph_settings(cfg["graph"])
    if (folder / f"map-{gs.match_hash()}").is_dir():
        cache = GraphCache(folder, gs, frames=train)
        path = map_path(cache, settings, train)
        if path.is_file():
            return SceneMap.load(path, cache), ""
    return None, (f"no refinement map is cached for this run in {folder}: no points are drawn (pass --build-map "
                  "to triangulate one, or evaluate with `transcamp eval --refine`)")


def point_colours(smap: SceneMap, keep: np.ndarray, read: Callable[[str], np.ndarray | None]) -> tuple[list[str], int]:
    """``#rrggbb`` of map points ``keep``: the pixel of the training image (``read(name)``, RGB) at
    each point's first observation (per-image colours where its keypoints or image cannot be
    read); and how many points got a per-image colour."""
    first = np.full(len(smap.points), -1, np.int64)
    order = np.argsort(smap.obs_point, kind="stable")
    pts, at = np.unique(smap.obs_point[order], return_index=True)
    first[pts] = order[at]
    out = np.zeros((len(keep), 3), np.uint8)
    fallback = 0
    views = smap.obs_view[first[keep]]
    kps = smap.obs_kp[first[keep]]
    for v in np.unique(views):
        sel = np.flatnonzero(views == v)
        name = smap.names[int(v)]
        image = read(name)
        xy = None
        if image is not None and smap.cache is not None:
            try:
                xy = smap.cache.keypoints(name).original_xy()[kps[sel]]
            except TransCampError:
                xy = None
        if xy is None:
            hue = int(179 * ((int(v) * 0.618034) % 1.0))
            out[sel] = cv2.cvtColor(np.array([[[hue, 200, 230]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
            fallback += len(sel)
            continue
        h, w = image.shape[:2]
        x = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
        y = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
        out[sel] = image[y, x]
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in out.tolist()], fallback


def _windows(cfg: dict, split_frames: list, skip: int, root: Path, progress: bool) -> list[list[int]]:
    """The test windows ``transcamp eval`` predicted (indices into ``split_frames``)."""
    emb = None
    if cfg["graph"].get("unordered") and len(split_frames) > 1:
        emb = embed(split_frames, root, cfg["backbone"], "cpu", progress=progress, as_numpy=True)[0]
    return inference_windows(split_frames, window_size(cfg), skip, emb, bool(cfg["graph"].get("unordered")))[0]


def _window_graphs(cfg: dict, split_frames: list, windows: list[list[int]], root: Path) -> tuple[list[dict], str]:
    """Each window's edges ``[a, b, m_ij, inliers]`` (positions in the window) from the graph cache."""
    folder = graph_cache_dir(split_frames, root)
    gs = graph_settings(cfg["graph"])
    if window_size(cfg) < 2 or not (folder / f"features-{gs.feature_hash()}").is_dir():
        return [], "no view graphs: the evaluated frames have no cached features (a variant without view graphs)"
    cache = GraphCache(folder, gs, frames=split_frames)
    out = []
    try:
        for w in windows:
            g = cache.graph([split_frames[i].name for i in w])
            a, b = np.nonzero(np.triu(g.edge_mask, 1))
            out.append([[int(i), int(j), round(float(g.scores[i, j]), 4), int(g.num_inliers[i, j])]
                        for i, j in zip(a, b)])
    except TransCampError as exc:
        return [], f"no view graphs: {one_line(exc)}"
    return [{"frames": list(w), "edges": e} for w, e in zip(windows, out)], ""


def _pose_file(folder: Path, name: str, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``names`` from ``folder/name`` (NaN rows for names it lacks)."""
    table = read_poses(folder / name)
    index = table.index()
    q = np.full((len(names), 4), np.nan)
    t = np.full((len(names), 3), np.nan)
    for k, n in enumerate(names):
        if n in index:
            q[k], t[k] = table.q[index[n]], table.t[index[n]]
    return q, t


def _errors(rows: dict[str, dict], names: list[str], key: str) -> np.ndarray:
    return np.array([float(rows[n][key]) if n in rows and rows[n].get(key) not in (None, "") else np.nan
                     for n in names])


def _labels(folders: list[Path], metrics: list[dict]) -> list[str]:
    """Each eval's label: its variant, with the run folder's name where two evals share a variant."""
    variants = [m["variant"] for m in metrics]
    return [v if variants.count(v) == 1 else f"{v} ({f.resolve().parent.name}/{f.name})"
            for v, f in zip(variants, folders)]


def _map_points(smap: SceneMap, train: list, images: Images, max_points: int,
                seed: int) -> tuple[np.ndarray, list[str], list[int], str]:
    """At most ``max_points`` map points (drawn at random), their colours, each training view's
    observations, and the note that says so."""
    if not len(smap.points):
        return np.zeros((0, 3)), [], [0] * len(train), "map: it holds no points"
    keep = np.arange(len(smap.points)) if len(smap.points) <= max_points else np.sort(
        np.random.default_rng(seed).choice(len(smap.points), max_points, replace=False))
    colours, fallback = point_colours(smap, keep, images.full)
    observed = dict(zip(smap.names, np.bincount(smap.obs_view, minlength=len(smap.names)).tolist()))
    note = (f"map: {len(keep):,} of {len(smap.points):,} points drawn (at most {max_points:,}, drawn at random), "
            "coloured by the pixel of their first observation"
            + (f" ({fallback:,} by image: keypoints not cached)" if fallback else ""))
    return smap.points[keep], colours, [int(observed.get(f.name, 0)) for f in train], note


def _read_eval(folder: Path, metrics: dict, label: str, index: int, names: list[str]) -> tuple[list[Estimate],
                                                                                             EvalInfo]:
    """One eval folder: its estimates of ``names`` (network and refined poses with ``--refine``)
    with their errors (``per_frame.csv``), its refine rows, summary and CDF."""
    rows = _per_frame(folder)
    kinds = [("predictions_raw.txt", "raw_", False, label), ("predictions.txt", "", True, f"{label}+refine")] \
        if "refine" in metrics else [("predictions.txt", "", False, label)]
    estimates = []
    for file, prefix, refined, name in kinds:
        q, t = _pose_file(folder, file, names)
        estimates.append(Estimate(name, index, refined, q, t, _errors(rows, names, f"{prefix}translation_error"),
                                  _errors(rows, names, f"{prefix}rotation_error_deg")))
    report = {r["name"]: r for r in read_report(folder / "refine.csv")} if (folder / "refine.csv").is_file() else {}
    cdf = folder / "cdf.png"
    uri = "data:image/png;base64," + base64.b64encode(cdf.read_bytes()).decode() if cdf.is_file() else ""
    return estimates, EvalInfo(folder, label, _summary_text(metrics, folder), uri, [report.get(n) for n in names])


def collect(run_dir: str | Path, eval_dirs, max_points: int = MAX_POINTS, thumb_px: int = THUMB_PX,
            thumb_budget: int = THUMB_BUDGET, cache_dir: str | Path | None = None, build_map: bool = False,
            progress: bool = False, seed: int = 0) -> ViewData:
    """Read the run, its map, the eval folders and the images into a :class:`ViewData`."""
    run_dir = find_run_dir(run_dir, "RUN")
    folders = [Path(d) for d in ([eval_dirs] if isinstance(eval_dirs, (str, Path)) else list(eval_dirs))]
    if not folders:
        folders = [run_dir / "eval-test"]
    for d in folders:
        if not d.is_dir():
            raise TransCampError(f"--eval {d}: no such folder (run `transcamp eval --run {run_dir}` first, or name "
                                 "its --out folder)")
    if max_points < 0:
        raise TransCampError(f"--max-points {max_points}: must be >= 0")
    if thumb_px < 0:
        raise TransCampError(f"--thumb-px {thumb_px}: must be >= 0 (0: no thumbnails)")
    cfg = _read_config(run_dir)
    root = Path(cache_dir) if cache_dir is not None else cache_root(cfg)
    metrics = [_read_metrics(d) for d in folders]
    gts = [read_poses(d / "ground_truth.txt") for d in folders]
    ds = _section_of(cfg, gts[0].names, metrics[0]["split"], folders[0])
    by_name = {f.name: f for f in ds.frames}
    names: list[str] = []
    seen: set[str] = set()
    for d, gt in zip(folders, gts):
        missing = [n for n in gt.names if n not in by_name]
        if missing:
            raise TransCampError(f"--eval {d}: frame {missing[0]!r} is not in the run's dataset {ds.root}; give eval "
                                 "folders of runs on one dataset")
        for n in gt.names:
            if n not in seen:
                seen.add(n)
                names.append(n)
    notes = []
    train = ds.split("train")
    stored = (metrics[0].get("refine") or {}).get("settings")
    settings = run_settings(types.SimpleNamespace(config={"refine": stored} if stored else cfg))
    smap, why = _map(cfg, train, settings, root, build_map, progress)
    if why:
        notes.append(why)
    images = Images(train + [by_name[n] for n in names], thumb_px)
    points, colours, train_points = np.zeros((0, 3)), [], [0] * len(train)
    if smap is not None:
        points, colours, train_points, note = _map_points(smap, train, images, max_points, seed)
        notes.append(note)
    every = [f.name for f in train] + names
    small = [images.thumb(n) for n in every]
    thumbs = encode_thumbnails(small, thumb_px, thumb_budget) if thumb_px else []
    unread = sum(im is None for im in small)
    if unread:
        notes.append(f"{unread} images could not be read: their cameras have no thumbnail")
    train_cams = _cameras(train, images)
    frames = _cameras([by_name[n] for n in names], images)
    train_cams.thumbs = list(range(len(train))) if thumbs else [-1] * len(train)
    frames.thumbs = [len(train) + k for k in range(len(names))] if thumbs else [-1] * len(names)
    estimates, evals = [], []
    for e, (d, m, label) in enumerate(zip(folders, metrics, _labels(folders, metrics))):
        more, info = _read_eval(d, m, label, e, names)
        estimates += more
        evals.append(info)
    split_frames = ds.split(metrics[0]["split"])
    windows = _windows(cfg, split_frames, int(metrics[0]["skip"]), root, progress)
    graphs, why = _window_graphs(cfg, split_frames, windows, root)
    if why:
        notes.append(why)
    position = {n: k for k, n in enumerate(names)}
    own = owners(windows, len(split_frames))
    frame_window = [-1] * len(names)
    for i, f in enumerate(split_frames):
        if f.name in position:
            frame_window[position[f.name]] = own[i]
    for g in graphs:
        g["frames"] = [position.get(split_frames[i].name, -1) for i in g["frames"]]
    title = f"transcamp view: {run_dir} ({', '.join(ev.label for ev in evals)}) on {ds.format} {ds.root}"
    return ViewData(title, metrics[0]["units"]["translation"], notes, points, colours, train_cams, frames, estimates,
                    evals, graphs, frame_window, thumbs, train_points)


