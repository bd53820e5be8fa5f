"""A run folder: its config, checkpoint and normaliser, written by training and read by everything else.

A run directory holds ``config.yaml`` (the resolved config), ``normalizer.json``, ``checkpoint.pt``
and the training logs. Checkpoints hold only tensors and plain data (dicts, lists, strings,
numbers), and are always read with ``torch.load(weights_only=True)``: a checkpoint shared between
people cannot run code when it is loaded. A checkpoint written by transcamp 0.1's first format
(numpy objects inside) is refused with a message that says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import yaml

from transcamp.config import RunSettings, cache_root, check_correction, data_sections
from transcamp.data import embed, image_source
from transcamp.datasets import load_section
from transcamp.errors import TransCampError, one_line
from transcamp.graph.prepare import prepare_graph_cache
from transcamp.io import write_atomic_text, write_atomic_torch
from transcamp.lazy_torch import torch
from transcamp.model.weights import read_torch_file
from transcamp.preprocess import PoseNormalizer

CHECKPOINT_FORMAT = 2
RUN_FILES = ("config.yaml", "normalizer.json", "checkpoint.pt")
# keys every checkpoint has, and what they hold
CHECKPOINT_KEYS = {"format": int, "variant": str, "model_config": dict, "feature_dim": int, "step": int,
                   "config": dict}


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write a checkpoint atomically (never a half-written file); ``state`` holds tensors and plain data."""
    write_atomic_torch(path, {"format": CHECKPOINT_FORMAT, **state})


def read_weights_file(path: str | Path, option: str = "checkpoint") -> dict:
    """A dict saved with ``torch.save``, read safely (``model.weights.read_torch_file``);
    ``option`` names the command-line argument the path came from, for the messages."""
    ckpt = read_torch_file(path, option, "checkpoint", f"checkpoints of transcamp before checkpoint format "
                           f"{CHECKPOINT_FORMAT} are like this: retrain the run, or re-save it from a trusted copy")
    if not isinstance(ckpt, dict):
        raise TransCampError(f"{option} {path}: not a transcamp checkpoint (a {type(ckpt).__name__}, not a dict)")
    return ckpt


def load_checkpoint(path: str | Path, option: str = "checkpoint") -> dict:
    """Read a transcamp checkpoint safely (:func:`read_weights_file`) and check its structure."""
    ckpt = read_weights_file(path, option)
    for key, kind in CHECKPOINT_KEYS.items():
        if not isinstance(ckpt.get(key), kind):
            raise TransCampError(f"{option} {path}: not a transcamp checkpoint ({key!r} is missing or not a "
                                 f"{kind.__name__})")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise TransCampError(f"{option} {path}: checkpoint format {ckpt['format']}, this transcamp reads format "
                             f"{CHECKPOINT_FORMAT}; retrain the run")
    if ckpt["variant"] != "retrieval" and not isinstance(ckpt.get("model"), dict):
        raise TransCampError(f"{option} {path}: the checkpoint has no model weights ('model')")
    if ckpt["variant"] == "retrieval" and not isinstance(ckpt.get("retrieval"), dict):
        raise TransCampError(f"{option} {path}: a retrieval checkpoint without its index ('retrieval')")
    return ckpt


def checkpoint_step(run_dir: str | Path) -> int:
    """Optimisation steps done by the run in ``run_dir`` (0 when it has no checkpoint yet)."""
    path = Path(run_dir) / "checkpoint.pt"
    return int(load_checkpoint(path)["step"]) if path.is_file() else 0


def write_run_files(run_dir: Path, cfg: dict, normalizer: PoseNormalizer) -> None:
    """``config.yaml`` and ``normalizer.json`` of a run (atomic)."""
    write_atomic_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
    write_atomic_text(run_dir / "normalizer.json", json.dumps(normalizer.to_dict(), indent=2) + "\n")


def run_folder(path: str | Path, option: str = "--run") -> Path:
    """The run directory ``path`` names: the folder itself, or the folder of the ``checkpoint.pt``
    it names (its other files unchecked: :func:`find_run_dir` checks). Any other file is refused:
    a run is read from its folder's ``checkpoint.pt``, so naming ``RUN/other.pt`` would silently
    load another checkpoint than the one named."""
    path = Path(path)
    if path.is_file() or (path.suffix == ".pt" and not path.is_dir()):
        if path.name != "checkpoint.pt":
            raise TransCampError(f"{option} {path}: a run is read from its folder's checkpoint.pt; name the run "
                                 f"folder or its checkpoint.pt (to use {path.name}, copy the run folder and put it "
                                 "there as checkpoint.pt)")
        return path.parent
    return path


def find_run_dir(path: str | Path, option: str = "--run") -> Path:
    """A run directory, or the folder of a ``checkpoint.pt`` inside one, with all its files."""
    path = run_folder(path, option)
    if not path.is_dir():
        raise TransCampError(f"{option} {path}: no such run directory or checkpoint file")
    for name in RUN_FILES:
        if not (path / name).is_file():
            raise TransCampError(f"{option} {path}: {name} is missing (is this a `transcamp train` run?)")
    return path


@dataclass
class Run(RunSettings):
    """A trained run read back from its directory (its windows and graph use: ``config.RunSettings``).

    ``model`` is a localizer in eval mode (a network, or the ``RetrievalLocalizer``; its poses:
    ``localizer.Localizer(run).predict``); ``config``
    the resolved training config; ``normalizers`` the ``PoseNormalizer`` of each dataset of the
    run (``normalizer`` the first's); ``step`` the optimisation steps done; ``feature_dim`` the
    embedding size.
    """

    run_dir: Path
    model: Any
    config: dict
    normalizers: list
    variant: str
    step: int
    feature_dim: int

    @property
    def normalizer(self) -> PoseNormalizer:
        return self.normalizers[0]

    def set_correction(self, scale: float | None = None, threshold: float | None = None) -> dict:
        """Predict with another share of an anchored model's learned correction
        (``model.correction_scale`` / ``correction_threshold``, docs/model.md, *Anchors*): both only
        change prediction, so a trained run takes them without training again. Returns the
        settings in force (also written into ``config``, which outputs record)."""
        if scale is None and threshold is None:
            return {}
        if not getattr(self.model, "anchored", False):
            raise TransCampError(f"--correction-scale / --correction-threshold: run {self.run_dir} ({self.variant}) "
                                 "has no anchors (model.anchor: none, or a variant without a graph): it has no "
                                 "start to shrink its correction towards")
        scale = self.model.correction_scale if scale is None else float(scale)
        threshold = self.model.correction_threshold if threshold is None else float(threshold)
        check_correction(scale, threshold, "--correction-scale", "--correction-threshold",
                         regressed=self.model.regressed_translation)
        self.model.correction_scale, self.model.correction_threshold = scale, threshold
        self.config["model"].update(correction_scale=scale, correction_threshold=threshold)
        return {"correction_scale": scale, "correction_threshold": threshold}

    def cache_dir(self, override: str | Path | None = None) -> Path:
        return Path(override) if override is not None else cache_root(self.config)

    def embeddings(self, frames: Sequence, device: str | torch.device = "cpu", cache_dir=None,
                   progress: bool = True) -> torch.Tensor:
        """``[M,C]`` backbone features of ``frames`` with this run's backbone, from the same
        per-dataset cache folder as training (frame names are only unique within a dataset)."""
        return embed(frames, self.cache_dir(cache_dir), self.config["backbone"], device, progress=progress)[0]

    def image_source(self):
        """The image loader its model needs (``FrameImages``) when the run fine-tuned its backbone, else None."""
        return image_source(self.config)

    def graph_cache(self, frames: Sequence, cache_dir=None, progress: bool = True, pairs=None):
        """The view-graph cache of ``frames`` with this run's graph settings (None when unused)."""
        if not self.uses_graph:
            return None
        return prepare_graph_cache(frames, self.cache_dir(cache_dir), self.config["graph"], progress=progress,
                                   pairs=pairs)

    def training_frames(self, data_index: int = 0) -> list:
        """The training split of the run's dataset ``data[data_index]`` (read from disk)."""
        sections = data_sections(self.config)
        if not 0 <= data_index < len(sections):
            raise TransCampError(f"--data {data_index}: the run has {len(sections)} dataset(s)")
        return load_section(sections[data_index]).split("train")


def load_run(run_dir: str | Path, device: str | torch.device = "cpu", option: str = "--run") -> Run:
    """Read ``config.yaml``, ``normalizer.json`` and ``checkpoint.pt`` of a training run.

    Applies the run's ``train.threads`` (CPU threads of PyTorch) to this process as well.
    ``option`` names the argument the folder came from, for the messages.
    """
    run_dir = find_run_dir(run_dir, option)
    try:
        config = yaml.safe_load((run_dir / "config.yaml").read_text())
        normalizer = PoseNormalizer.from_dict(json.loads((run_dir / "normalizer.json").read_text()))
    except (OSError, ValueError, yaml.YAMLError, TransCampError) as exc:
        raise TransCampError(f"{option} {run_dir}: cannot read the run: {type(exc).__name__}: "
                             f"{one_line(exc)}") from None
    if not isinstance(config, dict) or not isinstance(config.get("graph"), dict):
        raise TransCampError(f"{option} {run_dir}: config.yaml is not a transcamp run config")
    ckpt = load_checkpoint(run_dir / "checkpoint.pt", option)
    normalizers = [PoseNormalizer.from_dict(d) for d in ckpt.get("normalizers") or []] or [normalizer]
    threads = (config.get("train") or {}).get("threads")
    if threads:
        torch.set_num_threads(int(threads))  # the run's CPU thread count also serves eval and localize
    from transcamp.model.build import model_from_checkpoint  # (torch: runs.py itself loads without it)

    try:
        model = model_from_checkpoint(ckpt, device)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise TransCampError(f"{option} {run_dir}: the checkpoint does not fit its model "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    return Run(run_dir, model, config, normalizers, ckpt["variant"], int(ckpt["step"]), int(ckpt["feature_dim"]))
