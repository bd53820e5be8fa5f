"""One localizer behind every command: a trained run's prediction, held in memory.

``Localizer.from_run(RUN)`` loads the run once and decides its engine once (``predict.Engine``):
ONNX Runtime from the run's cached export where ``exported.why_not`` has no reason against it
(the first time, the run is loaded in PyTorch, exported and read back), else PyTorch on the
device. :meth:`Localizer.predict` then owns the sequence every command ran on its own before:
the frames' local features (in worker processes, while the backbone runs) -> their embeddings
-> the windows, planned once (``predict.plan_windows``) -> the view graph of exactly the pairs
those windows read -> the anchors of a model that matches them -> the network -> with a
:class:`~transcamp.cliargs.RefineRequest`, the refinement against the map of the training views.

``transcamp localize``, ``transcamp eval``, the benchmarks and ``transcamp serve`` all predict
through it; :meth:`Localizer.localize_images` localizes images already in memory (the service's
frames), as ``localize`` localizes a folder holding them as PNG files.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from transcamp.anchors import query_anchors
from transcamp.cliargs import RefineRequest
from transcamp.confidence import assess, rule_of
from transcamp.datasets import Frame
from transcamp.embeddings import BackboneEncoder, embed
from transcamp.errors import TransCampError
from transcamp.exported import network_path, prediction_device, read_exported_run, read_run_config, why_not
from transcamp.graph.cache import prefetch_features, window_pairs
from transcamp.graph.prepare import graph_cache_dir, graph_settings, prepare_graph_cache
from transcamp.hardware import resolve_device
from transcamp.posefile import Confidence
from transcamp.predict import Engine, TorchEngine, WindowPlan, plan_windows, predict_windows
from transcamp.refine.runs import check_refine, refine_run_predictions, run_settings
from transcamp.runs import Run, load_run, run_folder

__all__ = ["ENGINES", "Localization", "Localizer", "Prediction", "RefineRequest"]

ENGINES = ("auto", "torch", "onnx")


def check_intrinsics(K, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """A 3x3 camera matrix of finite numbers with positive focal lengths and rows 2-3 ``[0 fy cy]``
    ``[0 0 1]``, as the dataset readers require, and with ``size`` (w, h) its principal point inside
    images of that size (else K is for another size); ``where`` names its source in the message."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise TransCampError(f"{where}: expected a 3x3 matrix of finite numbers, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise TransCampError(f"{where}: the focal lengths fx = {K[0, 0]:g}, fy = {K[1, 1]:g} must be positive "
                             "(pixels)")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise TransCampError(f"{where}: expected a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got rows "
                             f"2-3 {K[1].tolist()} {K[2].tolist()}")
    if size is not None and not (0 <= K[0, 2] <= size[0] and 0 <= K[1, 2] <= size[1]):
        raise TransCampError(f"{where}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                             f"{size[0]}x{size[1]} images: is K for another image size?")
    return K


def frame_name(path: Path, root: Path) -> str:
    """A query image's name: its path relative to the input folder."""
    return Path(path).relative_to(root).as_posix()


def query_frames(paths: Sequence[Path], root: Path, sequential: bool, K: np.ndarray | None = None,
                 distortion: np.ndarray | None = None) -> list:
    """Frames of query images (identity placeholder poses), in the given order (:func:`frame_name`)."""
    return [Frame(name=frame_name(p, root), image=Path(p).resolve(), q=np.array([1.0, 0, 0, 0]),
                  t=np.zeros(3), sequence="query" if sequential else "", index=i, split="test", K=K,
                  distortion=distortion)
            for i, p in enumerate(paths)]


def training_camera(train: Sequence, paths: Sequence[Path]) -> tuple[np.ndarray, np.ndarray | None]:
    """``(K, distortion)`` of the run's training views, for a refinement without intrinsics:
    the one camera they share, for query images of their size; else one line saying to give
    ``--intrinsics``."""
    from PIL import Image

    cams = [f for f in train if f.K is not None]
    if not cams:
        raise TransCampError("--refine needs --intrinsics: the run's training views have no camera matrix")
    K, dist = cams[0].K, cams[0].distortion
    same = all(np.allclose(f.K, K) and (f.distortion is None) == (dist is None)
               and (dist is None or np.allclose(f.distortion, dist)) for f in cams)
    if len(cams) < len(train) or not same:
        raise TransCampError("--refine needs --intrinsics: the run's training views have more than one camera")
    with Image.open(cams[0].image) as im:
        size = im.size
    for p in paths:
        with Image.open(p) as im:
            if im.size != size:
                raise TransCampError(f"--refine needs --intrinsics for image {p}: it is {im.size[0]}x{im.size[1]}, "
                                     f"the training camera's images {size[0]}x{size[1]}")
    return np.asarray(K, np.float64), dist


def export_for_later(run: Run, key: Path | None) -> Run | None:
    """After loading ``run`` in PyTorch where it could predict from an ONNX export but none is
    cached: write one (a warning where that fails) and return the run predicting from it (None:
    it stays in PyTorch), so that this and every later localize of the run give the same poses.
    ``key``: the export's path, from the run's files as they were before the run was loaded."""
    from transcamp.export import cache_network  # (torch: loaded with the run already)

    try:
        path = cache_network(run, key)
    except Exception as exc:  # noqa: BLE001 - the export only saves time: any failure keeps PyTorch
        print(f"transcamp: warning: the network stays in PyTorch: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None
    print(f"transcamp: exported the network to {path}; later localizes of this run skip PyTorch", file=sys.stderr)
    return read_exported_run(run.run_dir, run.config)


@dataclass
class Prediction:
    """What :meth:`Localizer.predict` computed for its frames (in their order).

    ``q``, ``t``: the poses (camera-to-world, quaternion w x y z, the training data's units),
    refined where a refinement was asked for, ``q_raw``, ``t_raw`` the network's; ``extras``:
    ``predict.predict_windows``' (``no_edge``, ``inliers``, ``windows``, ``attention``, ``edges``);
    ``plan``: the windows and the positions each one gave a pose to; ``graph``: whether a view
    graph was built (windows of one frame, or a variant without graph, have none); ``report``:
    the ``RefineReport``; ``timings``: seconds per stage.
    """

    q: np.ndarray
    t: np.ndarray
    q_raw: np.ndarray
    t_raw: np.ndarray
    extras: dict
    plan: WindowPlan
    graph: bool
    report: Any = None
    timings: dict = field(default_factory=dict)

    @property
    def windows(self) -> list[list[int]]:
        return self.plan.windows

    def confidence(self, cfg: dict) -> Confidence:
        """Each pose's confidence by the rule of config ``cfg`` (``confidence.assess``): what localize,
        eval and serve report for the same frames."""
        window_matches = self.extras["inliers"] if self.graph else np.zeros(len(self.q), np.int64)
        return assess(window_matches, None if self.report is None else self.report.results, rule_of(cfg))


@dataclass
class Localization:
    """Poses of images localized in memory (:meth:`Localizer.localize_images`), in their order.

    ``names``; ``q [M,4]`` (w x y z) and ``t [M,3]``: world-from-camera (camera-to-world) in the
    training data's units; ``no_edge [M]``: the frame had no verified match in its window;
    ``inliers [M]``: its refinement's PnP inliers where refined, else its verified matches with
    the other frames of its window; ``paths``: the refinement path of each frame (None without a
    refinement); ``windows``: the names of the window each pose was predicted in; ``timings``:
    seconds per stage; ``engine``: what predicted them; ``confidence``: each pose's
    (:meth:`Prediction.confidence`).
    """

    names: list[str]
    q: np.ndarray
    t: np.ndarray
    no_edge: np.ndarray
    inliers: np.ndarray
    paths: list[str | None]
    windows: list[list[str]]
    timings: dict
    engine: str
    confidence: Confidence | None = None


class Localizer:
    """A trained run ready to localize frames: its engine, device, refinement and caches.

    Built by :meth:`from_run` (or around a ``runs.Run`` already loaded in PyTorch). ``cache_dir``
    overrides the run's own cache root (``cache.dir``, ``$TRANSCAMP_CACHE``): the training views'
    embeddings, the refinement's map, the anchors' features; ``data_index``: the dataset whose
    training views the refinement maps; ``workers``: processes for local features and matching
    (``graph.workers``; 1: in the calling thread, as a threaded server wants); ``resident``: keep
    the backbone loaded from one call to the next (a service; else a call loads it where
    embeddings are missing from the cache, as a command does).
    """

    def __init__(self, run: Run, engine: Engine | None = None, device="cpu", refine: RefineRequest | None = None,
                 correction: dict | None = None, cache_dir: str | Path | None = None, data_index: int = 0,
                 workers: int | None = None, resident: bool = False):
        self.run = run
        self.device = device
        self.engine = engine if engine is not None else TorchEngine(run.model, device)
        self.correction = run.set_correction(**(correction or {}))
        self.refine = refine
        if refine is not None:
            run_settings(run, refine.settings)  # (settings checked before any work)
        self.cache_dir = run.cache_dir(cache_dir)
        self.data_index = int(data_index)
        self.graph_cfg = {**run.config["graph"], **({"workers": int(workers)} if workers is not None else {})}
        self._train: dict[int, list] = {}
        self.resident = resident
        self._encoder: BackboneEncoder | None = None
        self._lock = threading.Lock()

    @classmethod
    def from_run(cls, path: str | Path, engine: str = "auto", device: str = "auto",
                 refine: RefineRequest | None = None, correction: dict | None = None,
                 cache_dir: str | Path | None = None, data_index: int = 0, workers: int | None = None,
                 resident: bool = False, option: str = "--run") -> Localizer:
        """The run in ``path`` (its folder or its ``checkpoint.pt``) with its engine: ``auto`` (ONNX
        Runtime where it can, see the module doc), ``torch`` or ``onnx`` (an error naming the
        reason where the run cannot). ``correction``: ``{"scale": S, "threshold": T}`` for an
        anchored run (``Run.set_correction``; None keeps the run's). ``option`` names the argument
        ``path`` came from, for the messages."""
        if engine not in ENGINES:
            raise TransCampError(f"--engine {engine!r}: choose {', '.join(ENGINES)}")
        run_dir = run_folder(path, option)
        cfg = read_run_config(run_dir)
        device = prediction_device(device)
        if engine == "torch":
            reason = "--engine torch"
        elif cfg is None:
            reason = "its config.yaml cannot be read"
        else:
            reason = why_not(cfg, device, refine is not None, correction)
        if engine == "onnx" and reason is not None:
            raise TransCampError(f"--engine onnx: run {run_dir} cannot predict in ONNX Runtime here: {reason}")
        exported = read_exported_run(run_dir, cfg) if reason is None else None
        if exported is None:
            try:
                key = network_path(run_dir)  # (before loading: the export is kept only under the files it was made of)
            except OSError:
                key = None  # (load_run says what is missing)
            torch_device = resolve_device(device)
            run = load_run(path, torch_device, option=option)
            exported = export_for_later(run, key) if reason is None else None
            if exported is None:
                return cls(run, TorchEngine(run.model, torch_device), torch_device, refine, correction, cache_dir,
                           data_index, workers, resident)
        return cls(exported, exported.model, "cpu", refine, correction, cache_dir, data_index, workers, resident)

    @property
    def variant(self) -> str:
        return self.run.variant

    def window_settings(self, window: int | None = None, skip: int | None = None) -> tuple[int, int]:
        """``(frames per window, skip)``: the run's unless given; windows of one frame for a variant
        without graph."""
        window = self.run.window_size if window is None else int(window)
        skip = self.run.skip if skip is None else int(skip)
        if window < 1 or skip < 1:
            raise TransCampError(f"--window and --skip must be >= 1, got {window} and {skip}")
        return (window if self.run.uses_graph else 1), skip

    def training_frames(self, data_index: int = 0) -> list:
        """The training split of the run's dataset ``data[data_index]`` (read once)."""
        with self._lock:
            if data_index not in self._train:
                self._train[data_index] = self.run.training_frames(data_index)
            return self._train[data_index]

    def encoder(self) -> BackboneEncoder | None:
        """The backbone kept loaded for a ``resident`` localizer (loaded on first use), else None."""
        if not self.resident:
            return None
        with self._lock:
            if self._encoder is None:
                b = self.run.config["backbone"]
                self._encoder = BackboneEncoder(b["name"], b["weights"], b["short_side"], self.device, b.get("runtime"),
                                                b.get("threads"))
            return self._encoder

    def predict(self, frames: Sequence, cache_root: str | Path | None = None, window: int | None = None,
                skip: int | None = None, unordered: bool | None = None, normalizer=None, persist: bool = True,
                computed: dict | None = None, train_frames: Sequence | None = None,
                progress: bool = False) -> Prediction:
        """The poses of ``frames`` (one prediction each), their features and matches in the caches
        under ``cache_root`` (default: the run's own, where its datasets' frames are cached).

        ``window``, ``skip``, ``unordered``: the windows (default: the run's; windows of one
        frame for a variant without graph); ``normalizer``: the translation normaliser of another
        dataset of the run; ``persist=False``: ``cache_root`` is thrown away afterwards (matches
        held in memory only); ``computed``: local features of frames by name, done already with the
        run's settings (``FeatureThread.collect()``); ``train_frames``: the refinement's training
        views (default: the run's dataset ``data_index``).
        """
        run = self.run
        frames = list(frames)
        clock = {"start": time.perf_counter()}
        window, skip = self.window_settings(window, skip)
        unordered = run.unordered if unordered is None else bool(unordered)
        cache_root = self.cache_dir if cache_root is None else Path(cache_root)
        if self.refine is not None:
            train_frames = self.training_frames(self.data_index) if train_frames is None else list(train_frames)
            check_refine(frames, train_frames, self.refine.settings, run)
        settings = graph_settings(self.graph_cfg)
        features = None  # local features in worker processes while the backbone runs (docs/usage.md, "Speed")
        if run.uses_graph and window > 1:
            features = prefetch_features(graph_cache_dir(frames, cache_root), settings, frames,
                                         self.graph_cfg.get("workers"), computed)
        emb = embed(frames, cache_root, run.config["backbone"], self.device, progress=progress, as_numpy=True,
                    encoder=self.encoder())[0]
        clock["embeddings"] = time.perf_counter()
        plan = plan_windows(frames, window, skip, emb, unordered)
        graph = None
        if features is not None:
            features.wait()
            graph = prepare_graph_cache(frames, cache_root, self.graph_cfg, progress,
                                        pairs=window_pairs(frames, plan.windows), summary=False, keep=True,
                                        persist=persist)
        clock["graph"] = time.perf_counter()
        anchors = None
        if self.engine.anchor_geometry:
            anchors = query_anchors(self.engine.anchor_model, frames, emb, self.training_frames(), cache_root,
                                    self.graph_cfg, progress, anchor_cache_root=self.cache_dir, persist=persist)
        clock["anchors"] = time.perf_counter()
        q, t, extras = predict_windows(self.engine, frames, plan, graph, emb,
                                       normalizer if normalizer is not None else run.normalizer,
                                       progress=progress, images=run.image_source(), anchors=anchors)
        clock["network"] = time.perf_counter()
        report = None
        q_raw, t_raw = q, t
        if self.refine is not None:
            queries = graph if graph is not None else prepare_graph_cache(frames, cache_root, self.graph_cfg,
                                                                            progress, pairs=[])
            q, t, report = refine_run_predictions(run, frames, q, t, plan.windows, query_cache=queries,
                                                  cache_dir=self.cache_dir, overrides=self.refine.settings,
                                                  progress=progress, train_frames=train_frames,
                                                  query_embeddings=emb)
            clock["refine"] = time.perf_counter()
        stages = list(clock)
        timings = {s: clock[s] - clock[p] for p, s in zip(stages, stages[1:])}
        timings["total"] = time.perf_counter() - clock["start"]
        return Prediction(q, t, q_raw, t_raw, extras, plan, graph is not None, report, timings)

    def localize_images(self, images: Sequence[tuple[str, np.ndarray]], K: np.ndarray | None = None,
                        sequential: bool = True, window: int | None = None, skip: int | None = None) -> Localization:
        """Localize ``images`` (``(name, RGB uint8 HxWx3)`` pairs) held in memory, as ``localize``
        localizes a folder of these images saved as PNG files under their names (``--sequential``
        or ``--unordered``, ``--window``, ``--skip``, ``--intrinsics K``), in a cache thrown away
        afterwards. Without ``K`` a refinement takes the training views' camera."""
        if not images:
            raise TransCampError("localize_images: no images")
        names = [str(n) for n, _ in images]
        if len(set(names)) != len(names):
            raise TransCampError("localize_images: image names are not unique")
        if K is not None:
            K = check_intrinsics(K, "intrinsics")
        with tempfile.TemporaryDirectory(prefix="transcamp-images-") as tmp:
            folder = Path(tmp) / "images"
            paths = []
            for name, rgb in images:
                rgb = np.asarray(rgb)
                if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                    raise TransCampError(f"image {name}: expected RGB uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
                path = folder / name
                if Path(name).is_absolute() or ".." in Path(name).parts or not path.name:
                    raise TransCampError(f"image name {name!r}: a relative file name (no absolute path, no '..')")
                ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                if not ok:
                    raise TransCampError(f"image {name}: cannot encode it as PNG")
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data.tobytes())
                paths.append(path)
            distortion = None
            if self.refine is not None and K is None:
                K, distortion = training_camera(self.training_frames(self.data_index), paths)
            frames = query_frames(paths, folder, sequential, K, distortion)
            pred = self.predict(frames, Path(tmp) / "cache", window, skip, unordered=not sequential, persist=False)
        no_edge = np.asarray(pred.extras["no_edge"], bool) if pred.graph else np.zeros(len(frames), bool)
        confidence = pred.confidence(self.run.config)
        paths_taken = list(confidence.paths) if pred.report is not None else [None] * len(frames)
        owner = {w[pos]: [names[i] for i in w] for w, kept in zip(pred.plan.windows, pred.plan.keep) for pos in kept}
        return Localization(names, pred.q, pred.t, no_edge, confidence.inliers, paths_taken,
                            [owner[i] for i in range(len(names))], pred.timings, self.engine.name, confidence)
