"""A run's graph network from its cached ONNX export, in ONNX Runtime: prediction without torch.

``import torch`` costs 2-4 CPU-seconds on a small machine, a fifth of a ``transcamp localize`` of
51 KITTI frames. On the CPU, the localizer (``localizer.Localizer``) therefore predicts through here where it can
(:func:`read_exported_run`): the backbone runs from its own export (``model.runtime``), the view
graph and the batches are numpy (``batch.assemble_arrays``), and the graph network runs from the
run's export (``export.ExportedNetwork``: the translation normaliser folded in), so the command
never imports torch.

The export is cached as ``CACHE/networks/<key>.onnx`` (``CACHE`` = ``$TRANSCAMP_CACHE`` or
``~/.cache/transcamp``), where ``key`` hashes the run's ``checkpoint.pt``, ``config.yaml`` and
``normalizer.json``: a retrained or edited run gets a new export. The first localize of a run
writes it (``export.cache_network``, checked against PyTorch to ``export.ATOL``) and already
predicts through it, so every localize of a run gives the same poses; later ones skip torch.

A network that matches its anchors (``model.anchor_geometry``) gets its anchor bank (the
training frames' features) written beside the export (``<key>.bank.npy``), so that the anchors
are retrieved and matched without torch as well (``anchors.query_anchors``).

The cache is checked, not trusted (``model.runtime.read_cached``): ``<key>.json``, written last,
holds the key and the sha256 of the export and its bank, and the ONNX model carries the key in
its metadata (``KEY_PROP``), so that a file copied from another run is recognised even with its
sidecar. Whatever fails the check (a missing sidecar, another key, other bytes) is one warning
line, deleted and exported again: a damaged cache never changes a pose. The folder is private
and the files 0600 (``io.private_dir``).

The localizer runs the network in PyTorch instead (:func:`why_not`, asked once) on a GPU, for a fine-tuned
backbone, for the retrieval baseline, with ``--refine`` or a ``--correction-*`` option, when the
backbone runtime is not ONNX Runtime, or when onnxruntime is not installed.
``TRANSCAMP_RUNTIME=torch`` keeps everything in PyTorch.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import yaml

from transcamp.batch import NodeOutputs, WindowBatch
from transcamp.config import cache_root, fine_tunes
from transcamp.errors import TransCampError
from transcamp.hardware import resolve_device, surely_cpu
from transcamp.model.runtime import (
    StaleCache,
    cache_folder,
    discard,
    entry_lock,
    installed,
    onnx_session,
    read_cached,
    requested_runtime,
    write_cached,
)
from transcamp.preprocess import PoseNormalizer
from transcamp.runs import Run

EXPORT_VERSION = 1  # part of the cache key: bump when export.ExportedNetwork's inputs or outputs change
RUN_FILES = ("checkpoint.pt", "config.yaml", "normalizer.json")
ONNX_DTYPES = {"tensor(float)": np.float32, "tensor(int64)": np.int64, "tensor(bool)": np.bool_}
KEY_PROP = "transcamp_key"  # the ONNX metadata entry naming the run key an export was made for


def networks_dir() -> Path:
    """Folder of the cached network exports (shared by every run)."""
    return cache_root({}) / "networks"


def network_path(run_dir: str | Path) -> Path:
    """Where the ONNX export of the run in ``run_dir`` is cached (keyed by the run's files)."""
    h = hashlib.sha1(f"transcamp-network-v{EXPORT_VERSION}".encode())
    for name in RUN_FILES:
        with open(Path(run_dir) / name, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return networks_dir() / f"{h.hexdigest()[:20]}.onnx"


def bank_path(path: Path) -> Path:
    """The anchor bank written beside the export ``path`` (features ``[M,C]`` of the training frames)."""
    return path.with_name(f"{path.stem}.bank.npy")


def sidecar_path(path: Path) -> Path:
    """The sidecar of the export ``path``: its key and the sha256 of the export and its bank."""
    return path.with_suffix(".json")


def export_files(path: Path) -> list[Path]:
    """Every file of the cached export ``path`` (what is deleted when it fails its check)."""
    return [path, bank_path(path), sidecar_path(path)]


def write_network(path: Path, onnx_bytes: bytes, bank: np.ndarray | None = None) -> Path:
    """Cache the network export ``onnx_bytes`` (checked against PyTorch) at ``path`` for the key
    ``path.stem``, which is written into its metadata (``KEY_PROP``), with the anchor ``bank`` of a
    network that matches its anchors, and then the sidecar with their digests (last)."""
    import onnx  # (only where an export is written: torch is loaded then)

    proto = onnx.load_model_from_string(onnx_bytes)
    entry = proto.metadata_props.add()
    entry.key, entry.value = KEY_PROP, path.stem
    files = {path: proto.SerializeToString()}
    if bank is not None:
        buf = io.BytesIO()
        np.save(buf, np.asarray(bank, np.float32), allow_pickle=False)
        files = {bank_path(path): buf.getvalue(), **files}
    write_cached(sidecar_path(path), path.stem, files)
    return path


def read_run_config(run_dir: str | Path) -> dict | None:
    """A run's ``config.yaml`` (None when it cannot be read: the full loader then says why)."""
    try:
        cfg = yaml.safe_load((Path(run_dir) / "config.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    return cfg if isinstance(cfg, dict) else None


def prediction_device(device: str = "auto") -> str:
    """``--device`` as the engine choice needs it: ``cpu`` where it surely is the CPU (told
    without torch), else the device torch resolves it to."""
    return "cpu" if surely_cpu(device) else str(resolve_device(device))


def why_not(cfg: dict, device: str = "auto", refine: bool = False, correction: dict | None = None) -> str | None:
    """Why a run with config ``cfg`` cannot predict from its ONNX export here; None when it can."""
    model, backbone = cfg.get("model"), cfg.get("backbone")
    if not isinstance(model, dict) or not isinstance(backbone, dict) or "variant" not in model:
        return "its config.yaml is not a run config"
    variant = model["variant"]
    if not surely_cpu(device):
        return f"--device {device}: the network runs in PyTorch off the CPU"
    if variant == "retrieval":
        return "the retrieval baseline has no network"
    if fine_tunes(cfg):
        return "the run fine-tuned its backbone"
    if refine:
        return "--refine"
    if correction and any(v is not None for v in correction.values()):
        return "--correction-scale / --correction-threshold"
    if str(backbone.get("weights")) == "random":
        return "a backbone with random weights is not exported"
    if requested_runtime(backbone.get("runtime")) not in ("auto", "onnxruntime"):
        return f"the backbone runtime is {requested_runtime(backbone.get('runtime'))}"
    if not installed("onnxruntime"):
        return "onnxruntime is not installed"
    return None


class ExportedLocalizer:
    """The run's exported network in ONNX Runtime: the engine (``predict.Engine``) of a run that
    predicts without torch.

    Answers ``q [B,N,4]``, ``t [B,N,3]`` in world units (the export holds the normaliser) and
    ``attention [B,N,N]``. For a network that matches its anchors it also answers what
    ``anchors.query_anchors`` asks of a model: ``anchor_geometry``, ``anchor_feat`` (the bank),
    ``anchors_per_node()`` and ``nearest_anchors()`` in numpy (``takes_arrays``: the attribute
    ``query_anchors`` reads to tell it from a PyTorch model).
    """

    name = "onnxruntime"
    needs_images = False
    takes_arrays = True

    def __init__(self, path: str | Path, threads: int = 1):
        """The export cached at ``path``, once it passes its check (else :class:`StaleCache`)."""
        self.path = Path(path)
        files = read_cached(sidecar_path(self.path), self.path.stem)
        if self.path.name not in files:
            raise StaleCache(f"{sidecar_path(self.path)}: does not list {self.path.name}")
        self._session = onnx_session(files[self.path.name], threads)
        props = self._session.get_modelmeta().custom_metadata_map
        if props.get(KEY_PROP) != self.path.stem:
            raise StaleCache(f"{self.path}: exported for run key {props.get(KEY_PROP)!r}, not {self.path.stem!r}")
        meta = props.get("transcamp")
        if meta is None:
            raise TransCampError(f"{self.path}: not a transcamp network export (no 'transcamp' metadata)")
        self.meta = json.loads(meta)
        self.inputs = [i.name for i in self._session.get_inputs()]
        self._dtypes = {i.name: ONNX_DTYPES.get(i.type, np.float32) for i in self._session.get_inputs()}
        self.anchor_geometry = "anchor_index" in self.inputs
        self.anchor_feat = None
        if self.anchor_geometry:
            bank = bank_path(self.path).name
            if bank not in files:
                raise StaleCache(f"{sidecar_path(self.path)}: does not list the anchor bank {bank}")
            self.anchor_feat = np.load(io.BytesIO(files[bank]), allow_pickle=False)
            if self.anchor_feat.shape[0] != self.meta["anchors"]["bank"]:
                raise TransCampError(f"{bank_path(self.path)}: {self.anchor_feat.shape[0]} anchors, the export "
                                     f"has {self.meta['anchors']['bank']}")

    def anchors_per_node(self) -> int:
        return int(self.meta["anchors"]["per_node"])

    def nearest_anchors(self, x: np.ndarray, k: int = 1) -> np.ndarray:
        """``TransCamP.nearest_anchors`` in numpy: ``[M,C] -> [M,k]`` bank indices by cosine, best first."""
        def unit(a):
            return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)

        sim = unit(np.asarray(x, np.float32)) @ unit(self.anchor_feat).T
        return np.argsort(-sim, axis=-1, kind="stable")[..., :min(k, self.anchor_feat.shape[0])]

    @property
    def anchor_model(self) -> ExportedLocalizer:
        return self

    def predict(self, batch: WindowBatch) -> NodeOutputs:
        arrays = batch.arrays()
        feed = {}
        for name in self.inputs:
            if name not in arrays:
                raise TransCampError(f"{self.path}: the batch has no {name!r} input")
            x = arrays[name]
            kc = int(self.meta.get("corr_per_edge", 0))
            if name in ("corr", "corr_mask") and x.shape[3] < kc:  # graphs of isolated nodes carry 1 slot
                x = np.concatenate([x, np.zeros(x.shape[:3] + (kc - x.shape[3],) + x.shape[4:], x.dtype)], 3)
            feed[name] = np.ascontiguousarray(x, dtype=self._dtypes[name])
        try:
            q, t, attention = self._session.run(["q", "t", "attention"], feed)
        except Exception as exc:  # noqa: BLE001 - ONNX Runtime's errors, as one message naming the export
            raise TransCampError(f"{self.path}: ONNX Runtime cannot run the exported network on this batch "
                                 f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                                 "TRANSCAMP_RUNTIME=torch runs it in PyTorch") from exc
        return NodeOutputs(q, t, True, attention)


def load_exported_run(run_dir: Path, device: str = "auto", refine: bool = False,
                      correction: dict | None = None) -> Run | None:
    """:func:`read_exported_run` where :func:`why_not` has no reason against it, else None."""
    cfg = read_run_config(run_dir)
    if cfg is None or why_not(cfg, device, refine, correction) is not None:
        return None
    return read_exported_run(run_dir, cfg)


def read_exported_run(run_dir: Path, cfg: dict) -> Run | None:
    """The run in ``run_dir`` (a ``runs.Run``, config ``cfg``) whose model is its cached export, or
    None: no export cached yet, one that fails its check (deleted, with a warning), a cache folder
    of another user (the caller then loads the run in PyTorch and exports it)."""
    try:
        path = network_path(run_dir)
        normalizer = PoseNormalizer.from_dict(json.loads((Path(run_dir) / "normalizer.json").read_text()))
    except (OSError, ValueError, TransCampError):
        return None
    if not path.is_file():
        return None
    try:
        cache_folder(path.parent)
    except TransCampError:
        return None  # (another user's folder: never read; the export in the PyTorch path says why)
    with entry_lock(sidecar_path(path)):
        try:
            model = ExportedLocalizer(path, int((cfg.get("train") or {}).get("threads") or 1))
        except Exception as exc:  # noqa: BLE001 - a cached export that fails its check or does not load is made again
            discard(export_files(path), exc)
            return None
    meta = model.meta
    return Run(Path(run_dir), model, cfg, [normalizer], meta["variant"], int(meta["step"]), int(meta["feature_dim"]))
