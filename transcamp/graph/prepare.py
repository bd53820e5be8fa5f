"""`transcamp prepare`: features and matches of a dataset split in its graph cache, plus statistics.

:func:`prepare_graph_cache` is the one entry point: ``transcamp prepare``, training, evaluation,
``localize`` and the benchmarks all call it with a ``graph`` config section, so every setting is
reachable from every command and there is one cache layout: ``CACHE/<dataset>-<hash>/graph/``
(``io.dataset_cache_dir``; the layout inside is described in ``graph.cache``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

from transcamp.config import cache_root, load_config
from transcamp.datasets import load_dataset
from transcamp.errors import TransCampError
from transcamp.graph.cache import PAIR_MODES, GraphCache, GraphSettings, select_pairs
from transcamp.graph.features import METHODS
from transcamp.graph.matching import RANSAC_METHODS
from transcamp.io import dataset_cache_dir, write_atomic_json
from transcamp.refine.map import build_map, format_map_stats
from transcamp.refine.settings import RefineSettings

SETTING_KEYS = tuple(f for f in GraphSettings.__dataclass_fields__)


def graph_settings(graph_cfg: dict) -> GraphSettings:
    """The :class:`GraphSettings` of a config's ``graph`` section."""
    return GraphSettings(**{k: graph_cfg[k] for k in SETTING_KEYS})


def neighbour_count(graph_cfg: dict) -> int:
    """How far apart temporal pairs may be: ``graph.neighbours`` or a whole window's span."""
    if graph_cfg.get("neighbours") is not None:
        return int(graph_cfg["neighbours"])
    return (int(graph_cfg["window"]) - 1) * int(graph_cfg["skip"])


def pair_stride(graph_cfg: dict) -> int:
    """Temporal pairs are a multiple of this apart: ``graph.skip`` when the windows decide the pairs
    (ordered windows take every skip-th frame, so they never read the others), else 1."""
    if graph_cfg.get("neighbours") is not None or graph_cfg.get("unordered"):
        return 1
    return int(graph_cfg["skip"])


def graph_cache_dir(frames: Sequence, cache_root: str | Path) -> Path:
    """The graph cache folder of the dataset ``frames`` come from."""
    return dataset_cache_dir(cache_root, frames) / "graph"


def prepare_graph_cache(frames: Sequence, cache_root: str | Path, graph_cfg: dict, progress: bool = True,
                        pairs: Sequence[tuple[str, str]] | None = None, summary: bool = True,
                        keep: bool = False, persist: bool = True) -> GraphCache:
    """Features and matches of ``frames`` (one split) in the dataset's graph cache -> :class:`GraphCache`.

    Pairs follow ``graph.pairs`` / ``neighbours`` / ``retrieval_pairs`` (temporal pairs a multiple
    of ``graph.skip`` apart: :func:`pair_stride`) unless ``pairs`` names exactly the pairs to match
    (``localizer.Localizer.predict``: only those its windows use). ``summary=False``
    skips the statistics (they read every feature and match file back: ~1 s per 100 frames).
    ``keep``: the returned cache holds the matches it computed in memory (``GraphCache(keep_computed=)``);
    ``persist=False`` (with ``keep``): it only holds them, writing no match files (``GraphCache(persist=)``).
    """
    return prepare_frames(frames, graph_cache_dir(frames, cache_root), graph_settings(graph_cfg),
                          pairs=graph_cfg["pairs"], k=neighbour_count(graph_cfg), stride=pair_stride(graph_cfg),
                          r=int(graph_cfg["retrieval_pairs"]), progress=progress, selected=pairs,
                          workers=graph_cfg.get("workers"), summary=summary, keep=keep, persist=persist)


def prepare_frames(
    frames: Sequence,
    cache_dir: str | Path,
    settings: GraphSettings | None = None,
    pairs: str = "temporal",
    k: int = 7,
    r: int = 0,
    progress: bool = True,
    callback: Callable[[str, str], None] | None = None,
    selected: Sequence[tuple[str, str]] | None = None,
    workers: int | None = None,
    summary: bool = True,
    keep: bool = False,
    stride: int = 1,
    persist: bool = True,
) -> GraphCache:
    """Features for every frame, then matches of the selected pairs (see :func:`select_pairs`).

    Resumable (existing results are reused, the statistics too: :meth:`GraphCache.cached_stats`);
    writes ``stats.json`` next to the matches and
    ``current.json`` in ``cache_dir``. The returned cache has
    ``pairs`` (selected) and ``summary`` (statistics) attributes. ``selected`` replaces the
    pair selection with an explicit list of frame-name pairs. ``workers``: processes for features
    and matching (see :meth:`GraphCache.prepare`); ``keep``, ``persist``: see :class:`GraphCache` (``keep_computed``);
    ``stride``: see :func:`select_pairs`.
    """
    frames = list(frames)
    if not frames:
        raise TransCampError("prepare: no frames to prepare")
    settings = settings or GraphSettings()
    cache = GraphCache(cache_dir, settings, keep_computed=keep, persist=persist)
    cache.prepare(frames, [], progress=progress, callback=callback, workers=workers)
    if selected is None:
        need_glob = pairs == "retrieval" or (pairs == "temporal" and r > 0)
        desc = cache.global_descriptors([f.name for f in frames]) if need_glob else None
        selected = select_pairs(frames, pairs, k, r, desc, stride)
    selected = list(selected)
    feat_run = cache.last_run
    cache.prepare(frames, selected, progress=progress, callback=callback, workers=workers)
    cache.last_run["features_computed"] = feat_run["features_computed"]
    cache.last_run["features_reused"] = feat_run["features_reused"]
    cache.last_run.update(pairs_mode=pairs, k=k, r=r, stride=stride)
    cache.pairs = selected
    cache.summary = {}
    if summary:
        cache.summary = cache.cached_stats(frames, selected)
        write_atomic_json(cache.match_dir / "stats.json", cache.summary, sort_keys=True, private=True)
    write_atomic_json(cache.root / "current.json", {"settings": settings.to_dict()}, sort_keys=True, private=True)
    return cache


def format_stats(st: dict) -> str:
    """Human-readable summary of :meth:`GraphCache.stats`."""

    def q(d, fmt="{:.3g}"):
        return " ".join(f"{k}={fmt.format(v)}" for k, v in d.items()) if d else "-"

    sp, si = st["seconds_per_pair"], st["seconds_per_image"]
    lines = [
        (
            f"frames {st['num_frames']}, pairs {st['num_pairs']}, edges {st['num_edges']} "
            f"({100 * st['edge_fraction']:.0f}% of matched pairs), isolated frames {st['isolated_frames']}"
        ),
        f"edges per node: {q(st['edges_per_node'])}",
        f"m_ij on edges:  {q(st['m_ij_edges'])}",
        f"inliers/edge:   {q(st['inliers_per_edge'])}",
        *([f"two-view pose vs ground truth, {tv['edges']} edges: rotation error [deg] "
           f"{q(tv['rotation_error_deg'])}; translation direction error [deg] {q(tv['direction_error_deg'])}"]
          if (tv := st.get("two_view_vs_ground_truth")) and tv["edges"] else []),
        f"time per image {1000 * si:.1f} ms, per pair {1000 * sp:.1f} ms"
        if si and sp is not None
        else f"time per image {si}, per pair {sp}",
    ]
    return "\n".join(lines)



# --------------------------------------------------------------------------- command line

# flag -> graph key, for the flags that set one graph setting each (None: keep the config's value)
_FLAGS = {"features": "features", "max_keypoints": "max_keypoints", "neighbours": "neighbours", "pairs": "pairs",
          "retrieval": "retrieval_pairs", "ratio": "ratio", "min_inliers": "min_inliers", "ransac": "ransac",
          "threshold": "threshold", "corr_per_edge": "corr_per_edge", "n_ref": "n_ref"}


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", required=True, help="dataset format (as for `transcamp info`)")
    parser.add_argument("--root", required=True, type=Path, help="dataset root folder")
    parser.add_argument("--scene", default=None, help="scene inside the root, where the format has scenes")
    parser.add_argument("--split", default="train", choices=("train", "test", "all"))
    parser.add_argument("--split-every", type=int, default=None, metavar="K",
                        help="every K-th frame is test (formats without an official split)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache root, as cache.dir of a training config (default: $TRANSCAMP_CACHE or "
                             "~/.cache/transcamp); the graph cache goes to CACHE/<dataset>-<hash>/graph")
    parser.add_argument("--config", default=None,
                        help="take the graph section of this training config (path or packaged name)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="graph.KEY=VALUE",
                        help="override a graph setting, e.g. --set graph.threshold=2 (repeatable)")
    parser.add_argument("--features", default=None, choices=METHODS)
    parser.add_argument("--max-keypoints", type=int, default=None)
    parser.add_argument("--long-side", type=int, default=None, help="images resized to this long side (0: as stored)")
    parser.add_argument("--neighbours", type=int, default=None, metavar="k",
                        help="temporal neighbours per frame (default: window size - 1); retrieval neighbours "
                             "with --pairs retrieval")
    parser.add_argument("--pairs", default=None, choices=PAIR_MODES)
    parser.add_argument("--retrieval", type=int, default=None, metavar="r",
                        help="extra retrieval neighbours per frame with --pairs temporal")
    parser.add_argument("--ratio", type=float, default=None, help="Lowe ratio test")
    parser.add_argument("--min-inliers", type=int, default=None, help="fewer verified inliers: not an edge")
    parser.add_argument("--ransac", default=None, choices=tuple(RANSAC_METHODS),
                        help="robust estimator of the two-view geometry (default lo-ransac)")
    parser.add_argument("--threshold", type=float, default=None, help="RANSAC threshold in pixels")
    parser.add_argument("--corr-per-edge", type=int, default=None, help="correspondences kept per edge in the graph")
    parser.add_argument("--n-ref", type=int, default=None, help="normalising count of m_ij (default: max_keypoints)")
    parser.add_argument("--no-intrinsics", action="store_true", help="fundamental matrix even when K is known")
    parser.add_argument("--two-view", action="store_true", help="initialise edges with the two-view relative pose")
    parser.add_argument("--map", action="store_true",
                        help="also triangulate the map of the training views (for --refine, docs/refine.md) and "
                             "report its points, track lengths and reprojection error")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> dict:
    """The resolved config of ``transcamp prepare``'s flags: defaults <- --config <- flags <- --set."""
    sets = [f"data.format={args.format}", f"data.root={args.root}"]
    for flag, key in _FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            sets.append(f"graph.{key}={value}")
    if args.long_side is not None:
        sets.append(f"graph.long_side={args.long_side or 'null'}")
    if args.no_intrinsics:
        sets.append("graph.use_intrinsics=false")
    if args.two_view:
        sets.append("graph.two_view=true")
    if args.cache is not None:
        sets.append(f"cache.dir={args.cache}")
    for text in args.overrides:
        if not text.strip().startswith(("graph.", "refine.")):
            raise TransCampError(f"--set {text}: prepare takes graph and refine settings only (graph.KEY=VALUE)")
    return load_config(args.config, sets + list(args.overrides))


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    ds = load_dataset(args.format, args.root, scene=args.scene, split_every=args.split_every)
    frames = ds.frames if args.split == "all" else ds.split(args.split)
    cache = prepare_graph_cache(frames, cache_root(cfg), cfg["graph"], progress=not args.quiet)
    print(format_stats(cache.summary))
    print(f"graph cache in {cache.root}; statistics written to {cache.match_dir / 'stats.json'}")
    if args.map:
        train = ds.split("train")
        if args.split != "train":
            cache = prepare_graph_cache(train, cache_root(cfg), cfg["graph"], progress=not args.quiet)
        smap = build_map(train, cache, RefineSettings.from_config(cfg["refine"]), progress=not args.quiet)
        print(format_map_stats(smap.stats, smap.path))
    return 0
