"""Run configuration: YAML files, presets, ``--set`` overrides and validation; the traits the
stages ask of the variants.

A config is plain data (nested dicts of numbers, strings, booleans and lists): the defaults of
``config_keys`` (every key's default and check),
updated by the preset the file names (``preset: orbit``, ``transcamp/configs/presets/*.yaml``), by a
YAML file (a path or a packaged name, ``transcamp/configs/*.yaml``), then by ``--set section.key=value``
overrides, then validated. Every other module reads its settings from the resolved config; none keeps
defaults of its own (``ModelConfig`` takes the model section's from ``config_keys``).
"""

from __future__ import annotations

import copy
import os
import re
from pathlib import Path
from typing import Any

import yaml

from transcamp.config_keys import (
    BACKBONE_RUNTIMES,
    BOOLEAN_KEYS,
    CONFIDENCE_CHECKS,
    DEFAULTS,
    FEATURE_METHODS,
    FREEZE_MODES,
    OPTIMIZERS,
    SINGLE_IMAGE_VARIANTS,
    TWO_VIEW_ESTIMATORS,
    check_model_value,
)
from transcamp.errors import TransCampError, one_line

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
PRESET_DIR = CONFIG_DIR / "presets"  # named settings that configs and capture specs name (``preset: orbit``)

# --------------------------------------------------------------------------- variant traits


def needs_graph(variant: str) -> bool:
    """Whether a variant reads view graphs (every network but PoseNet; not retrieval)."""
    return variant not in SINGLE_IMAGE_VARIANTS


def uses_anchors(anchor: str, variant: str) -> bool:
    """Whether a network starts its poses from anchors: ``model.anchor`` set and a variant that
    reads view graphs (PoseNet regresses each image alone, so a config's anchors do not apply)."""
    return anchor != "none" and needs_graph(variant)


def window_size(cfg: dict) -> int:
    """Frames per window at test time: ``graph.window``, 1 for single-image variants."""
    return 1 if not needs_graph(cfg["model"]["variant"]) else int(cfg["graph"]["window"])


def check_correction(scale: float, threshold: float, scale_key: str, threshold_key: str,
                     regressed: bool = False) -> None:
    """The ranges of ``correction_scale`` and ``correction_threshold``, the error naming the key
    they came from (a config's, or ``eval``/``localize``'s option); ``regressed``: the model
    regresses its centre (``anchor_translation: regressed``), so a threshold has nothing to act on."""
    check_model_value("correction_scale", scale, scale_key)
    check_model_value("correction_threshold", threshold, threshold_key)
    if regressed and threshold > 0.0:
        raise TransCampError(f"{threshold_key} needs model.anchor_translation: start (it thresholds the size of the "
                             "start's shift; a model that regresses its centre has no start)")


class RunSettings:
    """What a trained run's config says about prediction, for any object with the run's
    ``config`` and ``variant`` (``runs.Run``, and ``exported.ExportedRun`` without torch)."""

    config: dict
    variant: str

    @property
    def window_size(self) -> int:
        return window_size(self.config)

    @property
    def skip(self) -> int:
        """The query windows' skip: ``localize.skip``, else the training windows' ``graph.skip``."""
        query = (self.config.get("localize") or {}).get("skip")
        if query is None:
            return int(self.config["graph"]["skip"])
        if isinstance(query, bool) or not isinstance(query, int) or query < 1:
            raise TransCampError(f"the run's config.yaml: localize.skip must be an integer >= 1, got {query!r}")
        return query

    @property
    def unordered(self) -> bool:
        return bool(self.config["graph"].get("unordered", False))

    @property
    def uses_graph(self) -> bool:
        return needs_graph(self.variant)


def trains_backbone(backbone_cfg: dict) -> bool:
    """Whether a backbone section fine-tunes (``freeze`` partial or none)."""
    return backbone_cfg.get("freeze", "all") != "all"


def fine_tunes(cfg: dict) -> bool:
    """Whether the run trains (part of) its backbone: images go through the model, not cached features."""
    return trains_backbone(cfg["backbone"]) and cfg["model"]["variant"] != "retrieval"


def data_sections(cfg: dict) -> list[dict]:
    """The ``data`` section as a list (a config may train on several datasets at once)."""
    return cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]


def cache_root(cfg: dict) -> Path:
    """Where the caches go: ``cache.dir``, else ``$TRANSCAMP_CACHE``, else ``~/.cache/transcamp`` (shared by runs)."""
    if cfg.get("cache", {}).get("dir"):
        return Path(cfg["cache"]["dir"]).expanduser()
    if os.environ.get("TRANSCAMP_CACHE"):
        return Path(os.environ["TRANSCAMP_CACHE"]).expanduser()
    return Path.home() / ".cache" / "transcamp"


# --------------------------------------------------------------------------- loading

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
            raise TransCampError(f"{label} must be a mapping (format, root, scene, split_every, holdout_every)")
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
        raise TransCampError(f"{path}: invalid YAML: {one_line(exc)}") from None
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
        raise TransCampError(f"--set {text!r}: cannot parse value: {one_line(exc)}") from None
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
            if isinstance(node.get(key) if isinstance(node, dict) else None, dict) and not isinstance(value, dict) \
                    and not (parts[0] == "data" and depth == 0):
                raise TransCampError(f"--set {text}: {path!r} is a section; set one of its keys "
                                     f"({path}.KEY=VALUE)")
            node[key] = value
        else:
            if not isinstance(node[key], (dict, list)):
                raise TransCampError(f"--set {text}: {path!r} is a value, not a section")
            node = node[key]
    return cfg


def preset_names() -> list[str]:
    """The packaged presets (``transcamp/configs/presets/*.yaml``)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def load_preset(name: Any, where: str = "preset") -> dict:
    """A preset's settings: sections as in a config, without ``data`` (a preset fits any capture)."""
    path = PRESET_DIR / f"{name}.yaml"
    if not isinstance(name, str) or not name or "/" in name or not path.is_file():
        raise TransCampError(f"{where}: unknown preset {name!r} (one of {', '.join(preset_names())})")
    values = _read_yaml(path)
    for key in ("data", "preset"):
        if key in values:
            raise TransCampError(f"{path}: a preset holds settings for any capture, not {key!r}")
    return values


def load_config(spec: str | Path | dict | None = None, overrides: list[str] = (), preset: str | None = None) -> dict:
    """Defaults <- preset <- YAML file (path or packaged name) <- ``--set`` overrides, then validated.

    The preset is the file's ``preset: NAME``, replaced by ``preset`` (a capture spec's) and by
    ``--set preset=NAME``; its settings lie under the file's own, so a file refines its preset.
    """
    cfg = copy.deepcopy(DEFAULTS)
    where = "config"
    if isinstance(spec, dict):
        user = dict(spec)
    elif spec is not None:
        path = find_config(spec)
        where = str(path)
        user = _read_yaml(path)
    else:
        user = {}
    name, name_where = user.pop("preset", None), f"{where}: preset"
    if preset is not None:
        name, name_where = preset, "preset"
    sets = []
    for text in overrides:
        if text.split("=", 1)[0].strip() == "preset":
            name, name_where = parse_override(text)[1], f"--set {text}"
        else:
            sets.append(text)
    if name is not None:
        cfg = _merge(cfg, load_preset(name, name_where), f"preset {name}")
    data = user.get("data")
    cfg = _merge(cfg, {k: v for k, v in user.items() if k != "data"}, where)
    if data is not None:
        cfg["data"] = _merge_data(data, where)
    origins = {}
    for text in sets:
        cfg = apply_override(cfg, text)
        origins[text.split("=", 1)[0].strip()] = f"--set {text}"
    if isinstance(cfg["data"], list):
        cfg["data"] = _merge_data(cfg["data"], where)
    cfg = _numbers(cfg)
    validate_config(cfg, where, origins)
    return cfg


def validate_config(cfg: dict, where: str = "config", origins: dict[str, str] | None = None) -> None:
    """Types and ranges of the keys that training relies on.

    ``origins`` maps a dotted key to the ``--set`` that gave its value, so that an error names the
    override rather than the file.
    """
    origins = origins or {}

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            source = origins.get(key.replace("data[0]", "data"), origins.get(key, where))
            raise TransCampError(f"{source}: {key}: {msg}")

    def number(key: str, value, positive: bool = False, integer: bool = False) -> None:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if integer:
            ok = ok and float(value).is_integer()
        need(ok and (not positive or value > 0), key,
             f"expected a {'positive ' if positive else ''}{'integer' if integer else 'number'}, got {value!r}")

    for i, d in enumerate(cfg["data"] if isinstance(cfg["data"], list) else [cfg["data"]]):
        need(isinstance(d.get("format"), str), f"data[{i}].format", "a dataset format is required")
        for key in ("split_every", "holdout_every"):
            if d.get(key) is not None:
                need(isinstance(d[key], int) and not isinstance(d[key], bool) and d[key] >= 2, f"data[{i}].{key}",
                     f"expected an integer >= 2, got {d[key]!r}")
        for key in ("test_sequences", "holdout_sequences"):
            if d.get(key) is not None:
                need(isinstance(d[key], list) and all(isinstance(n, str) for n in d[key]), f"data[{i}].{key}",
                     f"expected a list of sequence names, got {d[key]!r}")
        need(d.get("root") is not None, f"data[{i}].root",
             "the dataset root is required (set it in the config or with --set data.root=PATH)")
    for key, value in cfg["model"].items():
        try:
            check_model_value(key, value)
        except TransCampError as exc:
            raise TransCampError(f"{origins.get(f'model.{key}', where)}: {exc}") from None
    need(cfg["optim"]["name"] in OPTIMIZERS, "optim.name",
         f"unknown optimizer {cfg['optim']['name']!r} (one of {', '.join(OPTIMIZERS)})")
    for key in ("lr_start", "lr_end", "ray_lr_scale"):
        number(f"optim.{key}", cfg["optim"][key], positive=True)
    for key in ("steps", "batch", "eval_every", "checkpoint_every", "log_every"):
        number(f"train.{key}", cfg["train"][key], positive=True, integer=True)
    number("train.seed", cfg["train"]["seed"], integer=True)
    number("train.reverse_windows", cfg["train"]["reverse_windows"])
    need(0 <= cfg["train"]["reverse_windows"] <= 1, "train.reverse_windows", "must be a probability in [0, 1]")
    if cfg["train"]["ema"] is not None:
        number("train.ema", cfg["train"]["ema"])
        need(0 < cfg["train"]["ema"] < 1, "train.ema", f"the EMA decay must be in (0, 1), got {cfg['train']['ema']!r}")
    for key in ("window", "skip"):
        number(f"graph.{key}", cfg["graph"][key], positive=True, integer=True)
    if cfg["localize"]["skip"] is not None:
        number("localize.skip", cfg["localize"]["skip"], positive=True, integer=True)
    number("train.anchor_topk", cfg["train"]["anchor_topk"], positive=True, integer=True)
    number("train.anchor_exclude", cfg["train"]["anchor_exclude"], integer=True)
    need(cfg["train"]["anchor_exclude"] >= 0, "train.anchor_exclude", "must be >= 0")
    number("backbone.augment_copies", cfg["backbone"]["augment_copies"], integer=True)
    need(cfg["backbone"]["freeze"] in FREEZE_MODES, "backbone.freeze",
         f"unknown freeze mode {cfg['backbone']['freeze']!r} (one of {', '.join(FREEZE_MODES)})")
    number("backbone.lr_scale", cfg["backbone"]["lr_scale"], positive=True)
    need(cfg["backbone"]["augment_copies"] >= 0, "backbone.augment_copies", "must be >= 0")
    number("backbone.augment_crop", cfg["backbone"]["augment_crop"])
    need(0 <= cfg["backbone"]["augment_crop"] < 0.5, "backbone.augment_crop", "must be in [0, 0.5)")
    need(cfg["train"]["device"] in ("auto", "cpu", "cuda") or str(cfg["train"]["device"]).startswith("cuda:"),
         "train.device", f"expected auto, cpu or cuda, got {cfg['train']['device']!r}")
    need(cfg["train"]["amp_dtype"] in ("bfloat16", "float16"), "train.amp_dtype", "bfloat16 or float16")
    for key in ("alpha", "alpha_t", "beta", "beta_t"):
        number(f"loss.{key}", cfg["loss"][key])
    for section, key in BOOLEAN_KEYS:
        value = cfg[section][key]
        need(isinstance(value, bool), f"{section}.{key}", f"expected true or false, got {value!r}")
    for key in ("max_keypoints", "min_inliers", "corr_per_edge"):
        number(f"graph.{key}", cfg["graph"][key], positive=True, integer=True)
    for key in ("long_side", "n_ref", "neighbours"):
        if cfg["graph"][key] is not None:
            number(f"graph.{key}", cfg["graph"][key], positive=key != "neighbours", integer=True)
    for key in ("ratio", "threshold"):
        number(f"graph.{key}", cfg["graph"][key], positive=True)
    for section, key in (("train", "threads"), ("backbone", "threads"), ("graph", "workers")):
        if cfg[section][key] is not None:
            number(f"{section}.{key}", cfg[section][key], positive=True, integer=True)
    if cfg["train"]["loader_workers"] is not None:
        number("train.loader_workers", cfg["train"]["loader_workers"], integer=True)
        need(cfg["train"]["loader_workers"] >= 0, "train.loader_workers", "must be >= 0")
    need(cfg["graph"]["features"] in FEATURE_METHODS, "graph.features",
         f"unknown feature method {cfg['graph']['features']!r} (one of {', '.join(FEATURE_METHODS)})")
    need(cfg["graph"]["ransac"] in TWO_VIEW_ESTIMATORS, "graph.ransac",
         f"unknown two-view estimator {cfg['graph']['ransac']!r} (one of {', '.join(TWO_VIEW_ESTIMATORS)})")
    need(cfg["backbone"]["runtime"] in BACKBONE_RUNTIMES, "backbone.runtime",
         f"unknown runtime {cfg['backbone']['runtime']!r} (one of {', '.join(BACKBONE_RUNTIMES)})")
    ref = cfg["refine"]
    for key in ("map_neighbours", "min_track", "views", "min_inliers", "window_min_inliers", "window_iterations",
                "ransac_iterations", "reselect"):
        number(f"refine.{key}", ref[key], positive=key not in ("window_iterations", "reselect"), integer=True)
    for key in ("map_view_angle", "map_max_error", "view_angle", "threshold", "max_shift_extent", "max_rotation_deg",
                "window_max_change"):
        number(f"refine.{key}", ref[key], positive=True)
    for key in ("min_parallax_deg", "min_inlier_ratio", "seed"):
        number(f"refine.{key}", ref[key])
    need(ref["reselect"] >= 0, "refine.reselect", f"expected an integer >= 0, got {ref['reselect']!r}")
    need(ref["min_track"] >= 2, "refine.min_track", "a map point needs at least 2 observations")
    need(0 <= ref["min_inlier_ratio"] <= 1, "refine.min_inlier_ratio", "must be in [0, 1]")
    if ref["max_shift"] is not None:
        number("refine.max_shift", ref["max_shift"], positive=True)
    for key in ("window", "verify", "neighbour_views", "retrieval_fallback"):
        need(isinstance(ref[key], bool), f"refine.{key}", f"expected true or false, got {ref[key]!r}")
    need(ref["window_adjust"] in ("rescued", "all", "none"), "refine.window_adjust",
         f"expected rescued, all or none, got {ref['window_adjust']!r}")
    for key, value in cfg["confidence"].items():
        need(key in CONFIDENCE_CHECKS, f"confidence.{key}", f"unknown key (known: {', '.join(CONFIDENCE_CHECKS)})")
        test, valid = CONFIDENCE_CHECKS[key]
        need(test(value), f"confidence.{key}", f"expected {valid}, got {value!r}")

