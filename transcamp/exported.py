"""A run's graph network from its cached ONNX export, in ONNX Runtime: prediction without torch.

``import torch`` costs 2-4 CPU-seconds on a small machine, a fifth of a ``transcamp localize`` of
51 KITTI frames. On the CPU, localize therefore predicts through here where it can
(:func:`load_exported_run`): the backbone runs from its own export (``model.runtime``), the view
graph and the batches are numpy (``batch.assemble_arrays``), and the graph network runs from the
run's export (``export.ExportedNetwork``: the translation normaliser folded in), so the command
never imports torch.

The export is cached as ``CACHE/networks/<key>.onnx`` (``CACHE`` = ``$TRANSCAMP_CACHE`` or
``~/.cache/transcamp``), where ``key`` hashes the run's ``checkpoint.pt``, ``config.yaml`` and
``normalizer.json``: a retrained or edited run gets a new export. The first localize of a run
writes it (``export.cache_network``, checked against PyTorch to ``export.ATOL``) and already
predicts through it, so every localize of a run gives the same poses; later ones skip torch.

Localize runs the network in PyTorch instead (:func:`why_not`) on a GPU, for a fine-tuned
backbone, for a network with anchors, for the retrieval baseline, with ``--refine`` or a
``--correction-*`` option, when the backbone runtime is not ONNX Runtime, or when onnxruntime is
not installed. ``TRANSCAMP_RUNTIME=torch`` keeps everything in PyTorch.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from transcamp.config import RunSettings, cache_root, fine_tunes, uses_anchors
from transcamp.errors import TransCampError
from transcamp.hardware import surely_cpu
from transcamp.model.runtime import installed, onnx_session, requested_runtime

EXPORT_VERSION = 1
RUN_FILES = ("checkpoint.pt", "config.yaml", "normalizer.json")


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


def read_run_config(run_dir: str | Path) -> dict | None:
    """A run's ``config.yaml`` (None when it cannot be read: the full loader then says why)."""
    try:
        cfg = yaml.safe_load((Path(run_dir) / "config.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    return cfg if isinstance(cfg, dict) else None


def why_not(cfg: dict, device: str = "auto", refine: bool = False, correction: dict | None = None) -> str | None:
    """Why a run with config ``cfg`` cannot predict from its ONNX export here; None when it can."""
    try:
        variant, backbone = cfg["model"]["variant"], cfg["backbone"]
        anchor = cfg["model"].get("anchor", "none")
    except (KeyError, TypeError):
        return "its config.yaml is not a run config"
    if not surely_cpu(device):
        return f"--device {device}: the network runs in PyTorch off the CPU"
    if variant == "retrieval":
        return "the retrieval baseline has no network"
    if fine_tunes(cfg):
        return "the run fine-tuned its backbone"
    if uses_anchors(anchor, variant):
        return "the network starts from anchors"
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
    """The run's exported network as a localizer of ``predict.predict_frames`` (numpy in and out).

    Returns ``q [B,N,4]``, ``t_world [B,N,3]`` (world units: the export holds the normaliser) and
    ``attention [B,N,N]``.
    """

    takes_arrays = True
    training = False

    def __init__(self, path: str | Path, threads: int = 1):
        self.path = Path(path)
        self._session = onnx_session(self.path, threads)
        meta = self._session.get_modelmeta().custom_metadata_map.get("transcamp")
        if meta is None:
            raise TransCampError(f"{self.path}: not a transcamp network export (no 'transcamp' metadata)")
        self.meta = json.loads(meta)
        self.inputs = [i.name for i in self._session.get_inputs()]

    def eval(self) -> ExportedLocalizer:
        return self

    def train(self, mode: bool = True) -> ExportedLocalizer:
        return self

    def __call__(self, batch: dict) -> dict:
        feed = {}
        for name in self.inputs:
            if name not in batch:
                raise TransCampError(f"{self.path}: the batch has no {name!r} input")
            feed[name] = np.ascontiguousarray(batch[name])
        q, t, attention = self._session.run(["q", "t", "attention"], feed)
        return {"q": q, "t_world": t, "attention": attention}


@dataclass
class ExportedRun(RunSettings):
    """What ``transcamp localize`` reads of a run when it predicts from the export (``runs.Run``'s
    interface there: no normaliser, images or anchors needed)."""

    run_dir: Path
    config: dict
    variant: str
    step: int
    model: ExportedLocalizer
    normalizer = None

    def set_correction(self, scale=None, threshold=None) -> dict:
        return {}  # (runs with anchors, the only ones that take a correction, predict in PyTorch)

    def image_source(self):
        return None

    def anchors(self, *args, **kwargs):
        return None


def load_exported_run(run_dir: Path, device: str = "auto", refine: bool = False,
                      correction: dict | None = None) -> ExportedRun | None:
    """The run in ``run_dir`` predicting from its cached export, or None: no export cached yet, or
    one of :func:`why_not`'s reasons (the caller then loads the run in PyTorch)."""
    cfg = read_run_config(run_dir)
    if cfg is None or why_not(cfg, device, refine, correction) is not None:
        return None
    try:
        path = network_path(run_dir)
    except OSError:
        return None
    if not path.is_file():
        return None
    try:
        model = ExportedLocalizer(path, int((cfg.get("train") or {}).get("threads") or 1))
    except Exception:  # noqa: BLE001 - an unreadable cached export is written again by the PyTorch path
        return None
    return ExportedRun(Path(run_dir), cfg, model.meta["variant"], int(model.meta["step"]), model)
