"""`transcamp train`: train any variant from a YAML config, resumable, single process or DDP.

Pipeline: load dataset(s) -> PoseNormalizer fitted on the training split -> frozen-backbone
embeddings (cached) -> view-graph cache for the train and test splits -> random training windows
-> model -> GraphLoss -> optimizer (SGD by default, learning rate annealed geometrically from
``optim.lr_start`` to ``optim.lr_end`` over ``train.steps``, as in the paper). With
``backbone.freeze`` partial or none the windows carry images instead of cached features and the
backbone trains with the rest (:func:`fine_tunes`).

A run directory holds ``config.yaml`` (resolved), ``normalizer.json``, ``checkpoint.pt`` (atomic;
everything needed to continue exactly: weights, optimizer, scheduler, step, RNG states, window
sampler), ``metrics.jsonl`` / ``metrics.csv`` and TensorBoard events when tensorboard is installed.
Under ``torchrun`` (RANK/WORLD_SIZE set) the model is wrapped in DistributedDataParallel, windows
are sharded by rank and only rank 0 writes files.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import random
import re
import signal
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from transcamp.errors import TransCampError

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

# Every key a config may set. ``model`` is free-form (passed to model.build_model) except
# ``variant``; ``data`` may also be a list of such sections to train on several datasets at once.
DEFAULTS: dict[str, Any] = {
    "data": {
        "format": "7scenes",
        "root": None,
        "scene": None,
        "split_every": None,
    },
    "cache": {"dir": None},
    "backbone": {
        "name": "efficientnet_lite0",
        "weights": "imagenet",
        "short_side": 256,
        "batch_size": 16,
        "augment_copies": 0,
        "freeze": "all",
        "lr_scale": 1.0,
        "train_bn": False,
    },
    "graph": {
        "window": 8,
        "skip": 1,
        "unordered": False,
        "pairs": "temporal",
        "neighbours": None,
        "retrieval_pairs": 0,
        "features": "sift",
        "max_keypoints": 1024,
        "long_side": 640,
        "ratio": 0.8,
        "min_inliers": 15,
        "ransac": "magsac",
        "threshold": 1.0,
        "use_intrinsics": True,
        "two_view": False,
        "corr_per_edge": 32,
    },
    "model": {"variant": "transcamp"},
    "loss": {
        "alpha": 1.0,
        "alpha_t": 1.0,
        "beta": 1.0,
        "beta_t": 1.0,
        "rho": "huber",
        "rot_distance": "geodesic",
        "edge_supervision": "consistency",
        "huber_delta": 1.0,
    },
    "optim": {
        "name": "sgd",
        "lr_start": 1.0e-3,
        "lr_end": 1.0e-5,
        "momentum": 0.9,
        "nesterov": False,
        "weight_decay": 0.0,
        "grad_clip": None,
    },
    "train": {
        "steps": 2000,
        "batch": 8,
        "windows_per_epoch": None,
        "eval_every": 500,
        "checkpoint_every": 500,
        "log_every": 10,
        "seed": 0,
        "amp": False,
        "amp_dtype": "bfloat16",
        "device": "auto",
        "threads": None,
    },
}

DATA_KEYS = set(DEFAULTS["data"])
VARIANTS = ("transcamp", "no-mpnn", "graph", "temporal", "posenet", "retrieval")
OPTIMIZERS = ("sgd", "adam", "adamw")


# --------------------------------------------------------------------------- configuration


def _merge(base: dict, update: dict, where: str, free_form: bool = False) -> dict:
    """Deep-merge ``update`` into a copy of ``base``; unknown keys are errors naming ``where``."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if key not in base and not free_form:
            known = ", ".join(sorted(base))
            raise TransCampError(f"{where}: unknown config key {key!r} (known: {known})")
        if isinstance(base.get(key), dict) and key != "data":
            if not isinstance(value, dict):
                raise TransCampError(f"{where}: {key!r} must be a mapping, got {value!r}")
            out[key] = _merge(base[key], value, f"{where}: {key}", free_form=free_form or key == "model")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _merge_data(value: Any, where: str) -> dict | list[dict]:
    """``data`` as one section or a list of sections, each completed with the defaults."""
    items = value if isinstance(value, list) else [value]
    if not items:
        raise TransCampError(f"{where}: data: the list of datasets is empty")
    out = []
    for i, item in enumerate(items):
        label = f"{where}: data" + (f"[{i}]" if isinstance(value, list) else "")
        if not isinstance(item, dict):
            raise TransCampError(f"{label} must be a mapping (format, root, scene, split_every)")
        out.append(_merge(DEFAULTS["data"], item, label))
    return out if isinstance(value, list) else out[0]


_SCI = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")


def _numbers(node: Any) -> Any:
    """YAML 1.1 reads ``1e-3`` as a string: turn such strings into floats (all sections but data)."""
    if isinstance(node, dict):
        return {k: (v if k == "data" else _numbers(v)) for k, v in node.items()}
    if isinstance(node, list):
        return [_numbers(v) for v in node]
    if isinstance(node, str) and _SCI.match(node.strip()):
        return float(node)
    return node


def find_config(spec: str | Path) -> Path:
    """A config file: a path, or the name of a packaged config (``synth`` / ``synth.yaml``)."""
    path = Path(spec)
    if path.is_file():
        return path
    name = path.name if path.suffix in (".yaml", ".yml") else f"{path.name}.yaml"
    packaged = CONFIG_DIR / name
    if packaged.is_file() and (len(path.parts) == 1):
        return packaged
    avail = ", ".join(sorted(p.name for p in CONFIG_DIR.glob("*.yaml")))
    raise TransCampError(f"--config: no such file {spec!r} (packaged configs: {avail})")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise TransCampError(f"{path}: invalid YAML: {exc}") from exc
    except OSError as exc:
        raise TransCampError(f"{path}: cannot read: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise TransCampError(f"{path}: a config must be a mapping of sections")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b=c`` -> (["a", "b"], value parsed as YAML: numbers, booleans, null, lists)."""
    if "=" not in text:
        raise TransCampError(f"--set {text!r}: expected KEY=VALUE, e.g. --set train.steps=100")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".")]
    if not key.strip() or any(not p for p in parts):
        raise TransCampError(f"--set {text!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise TransCampError(f"--set {text!r}: cannot parse value: {exc}") from exc
    if isinstance(value, str) and (value.lower() in ("nan", "inf", "-inf") or _SCI.match(value.strip())):
        value = float(value)
    return parts, value


def apply_override(cfg: dict, text: str) -> dict:
    """Set one ``a.b=c`` override in ``cfg`` (checked against the known keys)."""
    parts, value = parse_override(text)
    cfg = copy.deepcopy(cfg)
    node: Any = cfg
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        path = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise TransCampError(f"--set {text}: {path}: index out of range (data has {len(node)} entries)")
            key: Any = int(part)
        else:
            key = part
            free = depth >= 1 and parts[0] == "model"
            if key not in node and not free:
                known = ", ".join(sorted(str(k) for k in node))
                raise TransCampError(f"--set {text}: unknown config key {path!r} (known here: {known})")
        if last:
            node[key] = value
        else:
            if not isinstance(node[key], (dict, list)):
                raise TransCampError(f"--set {text}: {path!r} is a value, not a section")
            node = node[key]
    return cfg


def load_config(spec: str | Path | dict | None = None, overrides: list[str] = ()) -> dict:
    """Defaults <- YAML file (path or packaged name) <- ``--set`` overrides, then validated."""
    cfg = copy.deepcopy(DEFAULTS)
    where = "config"
    if isinstance(spec, dict):
        user = spec
    elif spec is not None:
        path = find_config(spec)
        where = str(path)
        user = _read_yaml(path)
    else:
        user = {}
    data = user.get("data")
    cfg = _merge(cfg, {k: v for k, v in user.items() if k != "data"}, where)
    if data is not None:
        cfg["data"] = _merge_data(data, where)
    for text in overrides:
        cfg = apply_override(cfg, text)
    if isinstance(cfg["data"], list):
        cfg["data"] = _merge_data(cfg["data"], where)
    cfg = _numbers(cfg)
    validate_config(cfg, where)
    return cfg


def validate_config(cfg: dict, where: str = "config") -> None:
    """Types and ranges of the keys that training relies on."""

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            raise TransCampError(f"{where}: {key}: {msg}")

    def number(key: str, value, positive: bool = False, integer: bool = False) -> None:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if integer:
            ok = ok and float(value).is_integer()
        need(ok and (not positive or value > 0), key,
             f"expected a {'positive ' if positive else ''}{'integer' if integer else 'number'}, got {value!r}")

    for i, d in enumerate(cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]):
        need(isinstance(d.get("format"), str), f"data[{i}].format", "a dataset format is required")
        need(d.get("root") is not None, f"data[{i}].root",
             "the dataset root is required (set it in the config or with --set data.root=PATH)")
    variant = cfg["model"].get("variant")
    need(variant in VARIANTS, "model.variant", f"unknown variant {variant!r} (one of {', '.join(VARIANTS)})")
    need(cfg["optim"]["name"] in OPTIMIZERS, "optim.name",
         f"unknown optimizer {cfg['optim']['name']!r} (one of {', '.join(OPTIMIZERS)})")
    for key in ("lr_start", "lr_end"):
        number(f"optim.{key}", cfg["optim"][key], positive=True)
    for key in ("steps", "batch", "eval_every", "checkpoint_every", "log_every"):
        number(f"train.{key}", cfg["train"][key], positive=True, integer=True)
    number("train.seed", cfg["train"]["seed"], integer=True)
    for key in ("window", "skip"):
        number(f"graph.{key}", cfg["graph"][key], positive=True, integer=True)
    number("backbone.augment_copies", cfg["backbone"]["augment_copies"], integer=True)
    from transcamp.model.backbones import FREEZE_MODES

    need(cfg["backbone"]["freeze"] in FREEZE_MODES, "backbone.freeze",
         f"unknown freeze mode {cfg['backbone']['freeze']!r} (one of {', '.join(FREEZE_MODES)})")
    number("backbone.lr_scale", cfg["backbone"]["lr_scale"], positive=True)
    need(isinstance(cfg["backbone"]["train_bn"], bool), "backbone.train_bn", "expected true or false")
    need(cfg["backbone"]["augment_copies"] >= 0, "backbone.augment_copies", "must be >= 0")
    need(cfg["train"]["device"] in ("auto", "cpu", "cuda") or str(cfg["train"]["device"]).startswith("cuda:"),
         "train.device", f"expected auto, cpu or cuda, got {cfg['train']['device']!r}")
    need(cfg["train"]["amp_dtype"] in ("bfloat16", "float16"), "train.amp_dtype", "bfloat16 or float16")
    for key in ("alpha", "alpha_t", "beta", "beta_t"):
        number(f"loss.{key}", cfg["loss"][key])


# --------------------------------------------------------------------------- data and caches

GRAPH_SETTING_KEYS = ("features", "max_keypoints", "long_side", "ratio", "min_inliers", "ransac", "threshold",
                      "use_intrinsics", "two_view", "corr_per_edge")


def resolve_cache_dir(cfg: dict, run_dir: str | Path | None = None) -> Path:
    """``cache.dir``, else ``$TRANSCAMP_CACHE``, else ``~/.cache/transcamp`` (shared by runs)."""
    if cfg.get("cache", {}).get("dir"):
        return Path(cfg["cache"]["dir"]).expanduser()
    if os.environ.get("TRANSCAMP_CACHE"):
        return Path(os.environ["TRANSCAMP_CACHE"]).expanduser()
    return Path.home() / ".cache" / "transcamp"


def frames_cache_dir(cache_root: str | Path, frames) -> Path:
    """The cache folder of the dataset ``frames`` come from (names are only unique per dataset)."""
    import hashlib

    roots = set()
    for f in frames:
        image = str(Path(f.image).resolve())
        roots.add(image[: -len(f.name)] if image.endswith(f.name) else str(Path(image).parent))
    first = sorted(roots)[0].rstrip("/\\")
    digest = hashlib.sha1("\n".join(sorted(roots)).encode()).hexdigest()[:10]
    return Path(cache_root) / f"{Path(first).name or 'data'}-{digest}"


def graph_settings(graph_cfg: dict):
    from transcamp.prepare import GraphSettings

    return GraphSettings(**{k: graph_cfg[k] for k in GRAPH_SETTING_KEYS})


def neighbour_count(graph_cfg: dict) -> int:
    """Temporal pairs matched per frame: ``graph.neighbours`` or enough for a whole window."""
    if graph_cfg.get("neighbours") is not None:
        return int(graph_cfg["neighbours"])
    return (int(graph_cfg["window"]) - 1) * int(graph_cfg["skip"])


def prepare_graph_cache(frames, cache_root: str | Path, graph_cfg: dict, progress: bool = True):
    """Features and matches of ``frames`` (one split) in the dataset's cache folder -> GraphCache."""
    from transcamp.prepare import prepare_frames

    folder = frames_cache_dir(cache_root, frames) / "graph"
    return prepare_frames(frames, folder, graph_settings(graph_cfg), pairs=graph_cfg["pairs"],
                          k=neighbour_count(graph_cfg), r=int(graph_cfg["retrieval_pairs"]), progress=progress)


def embed(frames, cache_root: str | Path, backbone_cfg: dict, device, copies: int = 0, seed: int = 0,
          progress: bool = True):
    """Cached frozen-backbone features of ``frames`` (``[1+copies,M,C]``)."""
    import torch

    from transcamp.embeddings import compute_embeddings

    feats = compute_embeddings(frames, frames_cache_dir(cache_root, frames), backbone_cfg["name"],
                               backbone_cfg["weights"], backbone_cfg["short_side"], copies=copies, seed=seed,
                               batch_size=int(backbone_cfg["batch_size"]), device=device, progress=progress)
    return feats if copies else feats.unsqueeze(0) if isinstance(feats, torch.Tensor) else feats


def _trains_backbone(backbone_cfg: dict) -> bool:
    return backbone_cfg.get("freeze", "all") != "all"


def fine_tunes(cfg: dict) -> bool:
    """Whether the run trains (part of) its backbone: images go through the model, not cached features."""
    return _trains_backbone(cfg["backbone"]) and cfg["model"]["variant"] != "retrieval"


def image_source(cfg: dict):
    """The image loader of a fine-tuned backbone (``preprocess.FrameImages``), None when frozen."""
    if not fine_tunes(cfg):
        return None
    from transcamp.preprocess import FrameImages

    bb = cfg["backbone"]
    return FrameImages(bb["name"], int(bb["short_side"]), seed=int(cfg["train"]["seed"]))


@dataclass
class Part:
    """One dataset (scene) of a run: frames, normaliser, cached features and view graphs.

    With a fine-tuned backbone ``images`` loads the frames' images (shared by all parts, so
    that a batch has one image size) and ``train_feats`` holds only the plain features (for
    unordered windows and retrieval); ``copies`` is the number of versions of each frame
    (1 + augmented copies) either way.
    """

    label: str
    units: str
    train: list
    test: list
    normalizer: Any
    train_feats: Any            # [1+copies, M, C]
    test_feats: Any = None      # [M_test, C]
    graph: Any = None           # GraphCache of train and test frames (None: no graph needed)
    neighbours: Any = None      # neighbour windows of the training frames (unordered sets)
    copies: int = 1             # versions of each training frame: plain + augmented copies
    images: Any = None          # FrameImages when the backbone trains (fine-tuning)


def data_sections(cfg: dict) -> list[dict]:
    return cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]


def load_parts(cfg: dict, cache_root: Path, device, progress: bool = True, need_graph: bool = True) -> list[Part]:
    """Every dataset of ``cfg['data']``: frames, normaliser, embeddings and graph caches."""
    from transcamp.datasets import load_dataset
    from transcamp.preprocess import PoseNormalizer

    parts = []
    bb = cfg["backbone"]
    images = image_source(cfg)
    copies = int(bb["augment_copies"])
    for d in data_sections(cfg):
        ds = load_dataset(d["format"], d["root"], scene=d["scene"], split_every=d["split_every"])
        label = f"{d['format']}:{Path(str(d['root'])).name}" + (f"/{d['scene']}" if d["scene"] else "")
        train = ds.split("train")
        try:
            test = ds.split("test")
        except TransCampError:
            test = []
        normalizer = PoseNormalizer.fit(train)
        train_feats = embed(train, cache_root, bb, device, 0 if images else copies, int(cfg["train"]["seed"]),
                            progress)
        test_feats = embed(test, cache_root, bb, device, progress=progress)[0] if test else None
        graph = None
        if need_graph:
            graph = prepare_graph_cache(train, cache_root, cfg["graph"], progress)
            if test:
                prepare_graph_cache(test, cache_root, cfg["graph"], progress)
        parts.append(Part(label, ds.units, train, test, normalizer, train_feats, test_feats, graph,
                          copies=1 + copies, images=images))
    return parts


# --------------------------------------------------------------------------- windows


class WindowSampler:
    """Epochs of random training windows over all parts, a pure function of (seed, epoch).

    Each epoch draws ``windows_per_epoch`` windows per part (default: one per ``window`` training
    frames), shuffles them, trims them to a multiple of ``batch * world`` and gives rank ``r``
    every ``world``-th. With augmented features each node also draws which copy it uses. The
    state is just ``(epoch, position)``, so a resumed run sees exactly the same windows.
    """

    def __init__(self, parts: list[Part], size: int, skip: int, batch: int, seed: int,
                 windows_per_epoch: int | None = None, rank: int = 0, world: int = 1, unordered: bool = False):
        self.parts, self.size, self.skip, self.batch = parts, int(size), int(skip), int(batch)
        self.seed, self.per_epoch, self.rank, self.world = int(seed), windows_per_epoch, rank, world
        self.unordered = bool(unordered)
        self.epoch, self.pos = 0, 0
        self._items: list | None = None

    def _build(self, epoch: int) -> list:
        from transcamp.windows import neighbour_windows, train_windows

        rng = np.random.default_rng([self.seed, epoch])
        items = []
        for p, part in enumerate(self.parts):
            num = int(self.per_epoch or max(1, math.ceil(len(part.train) / self.size)))
            if self.unordered:
                if part.neighbours is None:
                    part.neighbours = neighbour_windows(part.train_feats[0].numpy(), self.size)
                chosen = [part.neighbours[i] for i in rng.integers(0, len(part.neighbours), size=num)]
            else:
                chosen = train_windows(part.train, self.size, skip=self.skip, num=num, rng=rng)
            items.extend((p, [int(i) for i in w]) for w in chosen)
        order = rng.permutation(len(items))
        items = [items[i] for i in order]
        chunk = self.batch * self.world
        while len(items) < chunk:
            items = items + items
        items = items[: len(items) - len(items) % chunk]
        out = []
        for p, w in items[self.rank::self.world]:
            copies = self.parts[p].copies
            sel = rng.integers(0, copies, size=len(w)).tolist() if copies > 1 else [0] * len(w)
            out.append((p, w, sel))
        return out

    def next_batch(self) -> list[tuple[int, list[int], list[int]]]:
        """``batch`` items ``(part, window frame indices, feature copy per node)``."""
        if self._items is None:
            self._items = self._build(self.epoch)
        if self.pos + self.batch > len(self._items):
            self.epoch, self.pos = self.epoch + 1, 0
            self._items = self._build(self.epoch)
        out = self._items[self.pos:self.pos + self.batch]
        self.pos += self.batch
        return out

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "pos": self.pos, "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.pos, self.seed = int(state["epoch"]), int(state["pos"]), int(state["seed"])
        self._items = None


def batch_from_items(parts: list[Part], items) -> tuple[dict, list[list[str]]]:
    """The training batch of sampler items and, per window, its frame names.

    Nodes carry cached features, or images when the backbone is fine-tuned."""
    import torch

    from transcamp.inference import assemble_batch, window_graph

    frames, graphs, feats, norms = [], [], [], []
    for p, w, sel in items:
        part = parts[p]
        win = [part.train[i] for i in w]
        frames.append(win)
        graphs.append(window_graph(part.graph, [f.name for f in win]))
        if part.images is not None:
            feats.append(part.images(win, sel))
        else:
            feats.append(part.train_feats[torch.as_tensor(sel), torch.as_tensor(w)])
        norms.append(part.normalizer)
    return assemble_batch(frames, graphs, feats, norms), [[f.name for f in win] for win in frames]


# --------------------------------------------------------------------------- model, loss, optimiser

_BACKBONE_MODEL_KEYS = ("backbone", "backbone_weights", "freeze", "train_bn", "feature_dim")


def model_config(cfg: dict) -> dict:
    """The ``model`` section minus ``variant`` (the kwargs of ``model.build_model``)."""
    mc = {k: v for k, v in cfg["model"].items() if k != "variant"}
    clash = [k for k in _BACKBONE_MODEL_KEYS if k in mc]
    if clash:
        raise TransCampError(f"config: model.{clash[0]}: the backbone is set in the backbone section "
                             "(backbone.name, backbone.weights, backbone.freeze)")
    return mc


def build_network(variant: str, mc: dict, feature_dim: int, backbone: dict | None = None,
                  load_weights: bool = True):
    """A TransCamP variant: on precomputed features of size ``feature_dim`` when the backbone is
    frozen, with its own backbone (``backbone.freeze`` partial or none) when it is fine-tuned.

    ``load_weights=False`` does not read the backbone's pretrained weights (a checkpoint has them).
    """
    from transcamp.model import build_model

    if backbone is not None and _trains_backbone(backbone):
        kwargs = dict(backbone=backbone["name"], backbone_weights=str(backbone["weights"]),
                      freeze=backbone["freeze"], train_bn=bool(backbone.get("train_bn", False)),
                      load_backbone_weights=load_weights)
    else:
        kwargs = dict(backbone="none", feature_dim=int(feature_dim))
    try:
        return build_model(variant, **mc, **kwargs)
    except TransCampError as exc:
        raise TransCampError(f"config: model section: {exc}") from exc
    except TypeError as exc:
        raise TransCampError(f"config: model section: {exc}") from exc


def build_loss(loss_cfg: dict):
    from transcamp.loss import GraphLoss

    try:
        return GraphLoss(**loss_cfg)
    except (ValueError, TypeError) as exc:
        raise TransCampError(f"config: loss section: {exc}") from exc


def param_groups(model, backbone_lr_scale: float = 1.0) -> list[dict]:
    """Trainable parameters; a fine-tuned backbone's in their own group at ``lr * backbone_lr_scale``."""
    head, body = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (body if name.startswith("backbone.") else head).append(p)
    groups = [{"params": head, "lr_scale": 1.0}]
    if body:
        groups.append({"params": body, "lr_scale": float(backbone_lr_scale)})
    return groups


def build_optimizer(groups: list[dict], optim_cfg: dict):
    """The optimiser of :func:`param_groups`, each group at ``lr_start * lr_scale``."""
    import torch

    name, lr, wd = optim_cfg["name"], float(optim_cfg["lr_start"]), float(optim_cfg["weight_decay"])
    params = [dict(g, lr=lr * float(g["lr_scale"])) for g in groups]
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=float(optim_cfg["momentum"]),
                               nesterov=bool(optim_cfg["nesterov"]), weight_decay=wd)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=wd)
    return torch.optim.AdamW(params, lr=lr, weight_decay=wd)


def geometric_lr_factor(step: int, steps: int, lr_start: float, lr_end: float) -> float:
    """``lr(step) / lr_start``: geometric from ``lr_start`` (step 0) to ``lr_end`` (last step)."""
    if steps <= 1:
        return 1.0
    return (lr_end / lr_start) ** (min(step, steps - 1) / (steps - 1))


def build_scheduler(optimizer, cfg: dict):
    import functools

    import torch

    factor = functools.partial(geometric_lr_factor, steps=int(cfg["train"]["steps"]),
                               lr_start=float(cfg["optim"]["lr_start"]), lr_end=float(cfg["optim"]["lr_end"]))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# --------------------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()


def init_distributed(device_kind: str) -> Dist:
    """Join the process group when launched by torchrun (RANK / WORLD_SIZE in the environment)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if not dist.is_initialized():
        backend = "nccl" if device_kind == "cuda" else "gloo"
        try:
            dist.init_process_group(backend=backend, rank=rank, world_size=world)
        except Exception as exc:
            raise TransCampError(f"DDP: cannot initialise the {backend} process group (rank {rank}/{world}): "
                                 f"{exc}") from exc
    return Dist(rank, world, local)


def resolve_device(requested: str, dist_info: Dist):
    import torch

    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TransCampError(f"--device {requested}: CUDA is not available on this machine")
        if requested == "cuda":
            return torch.device("cuda", dist_info.local_rank if dist_info.enabled else torch.cuda.current_device())
    return torch.device(requested)


# --------------------------------------------------------------------------- checkpoints and logs


def rng_state() -> dict:
    import torch

    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path: Path, state: dict) -> None:
    """``torch.save`` to a temporary file, then ``os.replace`` (never a half-written checkpoint)."""
    import torch

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict:
    import torch

    if not Path(path).is_file():
        raise TransCampError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise TransCampError(f"checkpoint {path}: cannot read it ({type(exc).__name__}: {exc})") from exc


def _write_atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


CSV_COLUMNS = ("step", "epoch", "lr", "loss", "rel_rot", "rel_trans", "abs_rot", "abs_trans",
               "val_median_translation_error", "val_median_rotation_error_deg",
               "val_mean_translation_error", "val_mean_rotation_error_deg", "seconds")


class MetricsLog:
    """``metrics.jsonl`` (one JSON object per row) mirrored to ``metrics.csv``, plus TensorBoard."""

    def __init__(self, run_dir: Path, enabled: bool, resume_step: int | None = None):
        self.enabled = enabled
        self.jsonl, self.csv = run_dir / "metrics.jsonl", run_dir / "metrics.csv"
        self.rows: list[dict] = []
        self.tb = None
        if not enabled:
            return
        if resume_step is not None and self.jsonl.exists():
            for line in self.jsonl.read_text().splitlines():
                if line.strip():
                    row = json.loads(line)
                    if row.get("step", 0) <= resume_step:
                        self.rows.append(row)
            _write_atomic_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.rows))
        else:
            self.jsonl.write_text("")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step)
        except Exception:
            self.tb = None

    def add(self, row: dict) -> None:
        if not self.enabled:
            return
        from transcamp.metrics import json_safe

        row = json_safe(row)
        self.rows.append(row)
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(key.replace("val_", "val/"), value, row["step"])

    def flush(self) -> None:
        if not self.enabled:
            return
        with open(self.csv.with_name(".metrics.csv.tmp"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: row.get(k, "") for k in CSV_COLUMNS})
        os.replace(self.csv.with_name(".metrics.csv.tmp"), self.csv)
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        self.flush()
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------- validation


def evaluate_parts(model, parts: list[Part], cfg: dict, device) -> dict:
    """Median / mean errors on the test split of every part (world units)."""
    from transcamp.inference import predict_frames
    from transcamp.metrics import pose_errors

    out: dict[str, float] = {}
    te_all, re_all = [], []
    for part in parts:
        if not part.test:
            continue
        q, t, _ = predict_frames(model, part.test, part.graph, part.test_feats, part.normalizer,
                                 window_size=int(cfg["graph"]["window"]), skip=int(cfg["graph"]["skip"]),
                                 device=device, batch_windows=int(cfg["train"]["batch"]),
                                 unordered=bool(cfg["graph"]["unordered"]), images=part.images)
        te, re = pose_errors(q, t, np.stack([f.q for f in part.test]), np.stack([f.t for f in part.test]))
        te_all.append(te)
        re_all.append(re)
        if len(parts) > 1:
            out[f"val_{part.label}_median_translation_error"] = float(np.median(te))
            out[f"val_{part.label}_median_rotation_error_deg"] = float(np.median(re))
    if not te_all:
        return out
    te, re = np.concatenate(te_all), np.concatenate(re_all)
    out.update(val_median_translation_error=float(np.median(te)), val_median_rotation_error_deg=float(np.median(re)),
               val_mean_translation_error=float(te.mean()), val_mean_rotation_error_deg=float(re.mean()))
    return out


# --------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, the steps done and the last validation."""

    run_dir: Path
    step: int
    metrics: dict = field(default_factory=dict)
    model: Any = None
    seconds: float = 0.0
    stopped_early: bool = False


class _StopFlag:
    """SIGINT sets ``requested``; training checkpoints at the end of the step, then stops."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.requested:
                    raise KeyboardInterrupt
                self.requested = True

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _prepare_run_dir(run_dir: Path, resume: bool, main: bool) -> None:
    ckpt = run_dir / "checkpoint.pt"
    if resume and not ckpt.is_file():
        raise TransCampError(f"--resume: {ckpt} does not exist (nothing to resume)")
    if not resume and ckpt.exists():
        raise TransCampError(f"--out {run_dir} already holds a run (checkpoint.pt): pass --resume to continue "
                             "it or choose another --out")
    if main:
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise TransCampError(f"--out {run_dir}: cannot create the run folder ({exc})") from exc


def train(cfg: dict, run_dir: str | Path, resume: bool = False, init_from: str | Path | None = None,
          max_steps: int | None = None, progress: bool = True) -> TrainResult:
    """Train (or resume) the run ``run_dir`` with the resolved config ``cfg``."""
    import torch

    run_dir = Path(run_dir)
    if cfg["train"]["threads"]:
        torch.set_num_threads(int(cfg["train"]["threads"]))
    dist_info = init_distributed("cuda" if str(cfg["train"]["device"]).startswith("cuda") or (
        cfg["train"]["device"] == "auto" and torch.cuda.is_available()) else "cpu")
    device = resolve_device(str(cfg["train"]["device"]), dist_info)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    _prepare_run_dir(run_dir, resume, dist_info.main)
    ckpt = load_checkpoint(run_dir / "checkpoint.pt") if resume else None
    variant = cfg["model"]["variant"]
    seed = int(cfg["train"]["seed"])
    mc = model_config(cfg)
    cache_root = resolve_cache_dir(cfg, run_dir)
    show = progress and dist_info.main

    # caches: rank 0 computes, the others read them afterwards
    need_graph = variant not in ("posenet", "retrieval")
    if dist_info.main:
        parts = load_parts(cfg, cache_root, device, show, need_graph)
    dist_info.barrier()
    if not dist_info.main:
        parts = load_parts(cfg, cache_root, device, False, need_graph)
    feature_dim = int(parts[0].train_feats.shape[-1])

    if dist_info.main:
        _write_atomic_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        _write_atomic_text(run_dir / "normalizer.json", json.dumps(parts[0].normalizer.to_dict(), indent=2) + "\n")

    if variant == "retrieval":
        return _store_retrieval(cfg, parts, run_dir, device, dist_info)

    seed_everything(seed)
    model = build_network(variant, mc, feature_dim, cfg["backbone"]).to(device)
    if init_from is not None and ckpt is None:
        _init_weights(model, Path(init_from), variant)
    loss_fn = build_loss(cfg["loss"])
    optimizer = build_optimizer(param_groups(model, float(cfg["backbone"]["lr_scale"])), cfg["optim"])
    scheduler = build_scheduler(optimizer, cfg)
    amp = bool(cfg["train"]["amp"])
    amp_dtype = torch.bfloat16 if cfg["train"]["amp_dtype"] == "bfloat16" else torch.float16
    if amp and device.type != "cuda" and amp_dtype != torch.bfloat16:
        raise TransCampError("train.amp on the CPU needs train.amp_dtype=bfloat16 (float16 autocast is CUDA only)")
    scaler = torch.amp.GradScaler("cuda", enabled=amp and device.type == "cuda" and amp_dtype == torch.float16)
    sampler = WindowSampler(parts, cfg["graph"]["window"], cfg["graph"]["skip"], cfg["train"]["batch"], seed,
                            cfg["train"]["windows_per_epoch"], dist_info.rank, dist_info.world,
                            unordered=bool(cfg["graph"]["unordered"]))
    step = 0
    if ckpt is not None:
        if ckpt.get("variant") != variant:
            raise TransCampError(f"--resume: the checkpoint is a {ckpt.get('variant')} run, the config says {variant}")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        sampler.load_state_dict(ckpt["sampler"])
        set_rng_state(ckpt["rng"])
        step = int(ckpt["step"])

    net = model
    if dist_info.enabled:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                      find_unused_parameters=True)

    steps = int(cfg["train"]["steps"])
    stop_at = min(steps, int(max_steps)) if max_steps is not None else steps
    log = MetricsLog(run_dir, dist_info.main, resume_step=step if ckpt is not None else None)

    def checkpoint() -> None:
        if not dist_info.main:
            return
        save_checkpoint(run_dir / "checkpoint.pt", {
            "format": 1, "variant": variant, "model": model.state_dict(), "model_config": mc,
            "feature_dim": feature_dim, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None, "step": step,
            "sampler": sampler.state_dict(), "rng": rng_state(), "config": cfg,
            "normalizers": [p.normalizer.to_dict() for p in parts], "labels": [p.label for p in parts]})
        log.flush()

    last_eval: dict = {}
    start = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=stop_at, initial=step, desc=f"train {variant}", unit="step", disable=not show)
    model.train()
    stopped = False
    with _StopFlag() as stop:
        while step < stop_at:
            items = sampler.next_batch()
            batch, names = batch_from_items(parts, items)
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            ctx = torch.autocast(device.type, dtype=amp_dtype) if amp else nullcontext()
            with ctx:
                out = net(batch)
                total, terms = loss_fn(out, batch)
            _check_finite(total, terms, step + 1, names, dist_info, device)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(total).backward()
            if cfg["optim"]["grad_clip"]:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(cfg["optim"]["grad_clip"]))
            lr = optimizer.param_groups[0]["lr"]
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            step += 1
            bar.update()
            if step % int(cfg["train"]["log_every"]) == 0 or step == stop_at:
                row = {"step": step, "epoch": sampler.epoch, "lr": lr, "loss": float(total.detach()),
                       **{k: float(v.detach()) for k, v in terms.items()},
                       "seconds": time.perf_counter() - start}
                log.add(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}", lr=f"{lr:.2e}")
            if dist_info.main and (step % int(cfg["train"]["eval_every"]) == 0 or step == steps):
                last_eval = evaluate_parts(model, parts, cfg, device)
                if last_eval:
                    log.add({"step": step, **last_eval})
                model.train()
            if step % int(cfg["train"]["checkpoint_every"]) == 0:
                checkpoint()
            if stop.requested:
                stopped = True
                break
    bar.close()
    checkpoint()
    log.close()
    seconds = time.perf_counter() - start
    if stopped:
        if dist_info.main:
            print(f"transcamp train: interrupted at step {step}; resume with --resume --out {run_dir}")
        raise KeyboardInterrupt
    return TrainResult(run_dir, step, last_eval, model, seconds, stopped_early=step < steps)


def _check_finite(total, terms: dict, step: int, names: list[list[str]], dist_info: Dist, device) -> None:
    """Stop with a TransCampError naming the step and the windows when the loss is NaN/inf."""
    import torch

    from transcamp.loss import nonfinite_terms

    bad = nonfinite_terms(total, terms)
    flag = torch.tensor([1.0 if bad else 0.0], device=device)
    if dist_info.enabled:
        import torch.distributed as dist

        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    if flag.item() == 0:
        return
    if not bad:
        raise TransCampError(f"non-finite loss at step {step} on another rank: training stopped")
    values = ", ".join(f"{k}={float(terms[k].detach()) if k in terms else float(total.detach())}" for k in bad)
    windows = "; ".join("[" + ", ".join(w) + "]" for w in names)
    raise TransCampError(f"non-finite loss at step {step} ({values}); the batch's windows: {windows}. "
                         "The last checkpoint is intact; lower optim.lr_start or check these frames' poses.")


def _init_weights(model, path: Path, variant: str) -> None:
    """``--init-from``: copy matching weights (not optimiser state) from another run's checkpoint."""
    if path.is_dir():
        path = path / "checkpoint.pt"
    ckpt = load_checkpoint(path)
    state = ckpt.get("model") if isinstance(ckpt, dict) and "model" in ckpt else ckpt
    if not isinstance(state, dict):
        raise TransCampError(f"--init-from {path}: no model weights in this file")
    own = model.state_dict()
    mismatched = [k for k, v in state.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if mismatched:
        raise TransCampError(f"--init-from {path}: weights do not fit this model (e.g. {mismatched[0]} "
                             f"{tuple(state[mismatched[0]].shape)} vs {tuple(own[mismatched[0]].shape)}); "
                             "use the same model section and backbone")
    result = model.load_state_dict(state, strict=False)
    if not set(own) - set(result.missing_keys):
        raise TransCampError(f"--init-from {path}: no weight of the checkpoint matches a {variant} model")


def _store_retrieval(cfg: dict, parts: list[Part], run_dir: Path, device, dist_info: Dist) -> TrainResult:
    """The retrieval baseline: store training descriptors and world-unit poses, then validate."""
    import torch

    from transcamp.inference import build_retrieval

    state = {
        "descriptors": torch.cat([p.train_feats[0] for p in parts]),
        "q": torch.as_tensor(np.concatenate([np.stack([f.q for f in p.train]) for p in parts]), dtype=torch.float32),
        "t": torch.as_tensor(np.concatenate([np.stack([f.t for f in p.train]) for p in parts]), dtype=torch.float32),
    }
    model = build_retrieval(state)
    metrics = evaluate_parts(model, parts, cfg, device)
    if dist_info.main:
        save_checkpoint(run_dir / "checkpoint.pt", {
            "format": 1, "variant": "retrieval", "retrieval": state, "model_config": {},
            "feature_dim": int(state["descriptors"].shape[1]), "step": 0, "config": cfg,
            "normalizers": [p.normalizer.to_dict() for p in parts], "labels": [p.label for p in parts]})
        log = MetricsLog(run_dir, True)
        if metrics:
            log.add({"step": 0, **metrics})
        log.close()
    return TrainResult(run_dir, 0, metrics, model)


# --------------------------------------------------------------------------- command line


def configure_parser(parser) -> None:
    parser.add_argument("--config", help="YAML config: a path or a packaged name (synth, 7scenes, cambridge, "
                                         "robotcar, fox, kitti); optional with --resume")
    parser.add_argument("--out", help="run folder (default: runs/<config name>-<variant>)")
    parser.add_argument("--variant", choices=VARIANTS, help="model variant (sets model.variant)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set train.steps=500 (repeatable)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--init-from", metavar="CKPT", help="start from these weights (a checkpoint.pt or run "
                                                            "folder), e.g. a pretrained run; optimiser restarts")
    parser.add_argument("--seed", type=int, help="random seed (sets train.seed)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (sets train.device)")
    parser.add_argument("--max-steps", type=int, metavar="N",
                        help="stop after step N (checkpointed; the schedule still spans train.steps)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def resolve_args(args) -> tuple[dict, Path]:
    """The resolved config and run folder of the command-line arguments."""
    overrides = list(args.overrides)
    if args.variant:
        overrides.append(f"model.variant={args.variant}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    if args.device:
        overrides.append(f"train.device={args.device}")
    if args.resume:
        if not args.out:
            raise TransCampError("--resume needs --out RUN_DIR (the run to continue)")
        saved = Path(args.out) / "config.yaml"
        if not saved.is_file():
            raise TransCampError(f"--resume: {saved} does not exist (nothing to resume)")
        if args.config:
            print("transcamp train: --resume uses the run's own config.yaml; --config is ignored")
        return load_config(saved, overrides), Path(args.out)
    if not args.config:
        raise TransCampError("--config is required (a YAML path or one of: "
                             + ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))) + ")")
    cfg = load_config(args.config, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{Path(args.config).stem}-{cfg['model']['variant']}"
    return cfg, out


def run(args) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise TransCampError(f"--max-steps must be positive, got {args.max_steps}")
    cfg, out = resolve_args(args)
    result = train(cfg, out, resume=args.resume, init_from=args.init_from, max_steps=args.max_steps,
                   progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:
        summary = {"run": str(result.run_dir), "step": result.step, "seconds": round(result.seconds, 2),
                   **result.metrics}
        print(json.dumps(summary))
    return 0
