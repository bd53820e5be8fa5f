"""Benchmark captures as data: a small YAML spec per capture (``transcamp/bench/captures/*.yaml``
holds the packaged ones; ``bench accuracy --capture PATH`` takes any).

A spec names::

    name: fox                     # how tables, --set fox:KEY=V and output folders call it
    format: nerf                  # a dataset format of `transcamp info`
    root: fox                     # under --data (default data/, else ../shared/data), or an absolute path
    scene: null                   # for formats with scenes
    split: {every: 4}             # or: official | {test_sequences: [seq-03, ...]}
    config: fox                   # base training config (packaged name or path)
    preset: orbit                 # the settings preset (transcamp/configs/presets), replacing the config's
    overrides: []                 # --set KEY=VALUE for this capture, over the preset
    recall: {translation: 0.25, rotation_deg: 5.0, note: "..."}   # the table's own recall level
    units_per_metre: null         # scene units: scale of the field's metric levels (default below)
    validation: {every: 4}        # the holdout of training frames of --validation

Besides the spec's own level, every table reports the levels ACE, DSAC* and hloc report
(:data:`FIELD_LEVELS`, metres). For a capture in scene units they are scaled by
``units_per_metre``; when the spec does not give it, the capture is treated as if its training
cameras spread as far as a typical 7-Scenes scene's: ``units_per_metre = spread / REFERENCE_SPREAD_M``
(spread = RMS distance of the training camera centres to their mean).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from transcamp.config import load_config, load_preset
from transcamp.errors import TransCampError, one_line
from transcamp.metrics import Threshold

SPEC_DIR = Path(__file__).resolve().parent / "captures"
SPEC_KEYS = {"name", "format", "root", "scene", "split", "config", "preset", "overrides", "recall", "units_per_metre",
             "validation"}
REQUIRED = ("name", "format", "root", "split", "config", "recall")
# (metres, degrees): the recall levels of ACE, DSAC* and hloc on 7-Scenes and Cambridge
FIELD_LEVELS = ((0.02, 2.0), (0.05, 5.0), (0.10, 10.0), (0.25, 2.0))
# median over the 7 scenes of 7-Scenes of the RMS spread of the training camera centres, in metres
# (../shared/data/poses_only/7scenes/*_train.csv; docs/usage.md gives the command)
REFERENCE_SPREAD_M = 0.814


@dataclass(frozen=True)
class CaptureSpec:
    """One benchmark capture, read from its YAML spec (:func:`load_spec`)."""

    name: str
    format: str
    root: str
    split: str | int | tuple[str, ...]          # "official", every-k, or the test sequences
    config: str
    recall: Threshold
    recall_note: str
    scene: str | None = None
    preset: str | None = None
    overrides: tuple[str, ...] = ()
    units_per_metre: float | None = None
    validation_every: int | None = None
    path: Path | None = field(default=None, compare=False)

    def data_section(self, data: Path) -> dict:
        """The data section of this capture under ``data`` (format, root, scene, split)."""
        root = Path(self.root) if Path(self.root).is_absolute() else Path(data) / self.root
        section = {"format": self.format, "root": str(root), "scene": self.scene,
                   "split_every": self.split if isinstance(self.split, int) else None}
        if isinstance(self.split, tuple):
            section["test_sequences"] = list(self.split)
        return section

    def data_sets(self, data: Path) -> list[str]:
        """``--set`` overrides of the data section for this capture under ``data``."""
        def text(value) -> str:
            return "null" if value is None else f"[{', '.join(value)}]" if isinstance(value, list) else str(value)

        return [f"data.{key}={text(value)}" for key, value in self.data_section(data).items()]

    def resolve(self, data: Path, sets: list[str] = (), under: list[str] = ()) -> dict:
        """The capture's config under ``data``: its base config and preset, ``under`` (settings its
        overrides win over), its overrides, then ``sets``."""
        return load_config(self.config, [*self.data_sets(data), *under, *self.overrides, *sets], preset=self.preset)

    def protocol(self) -> str:
        if isinstance(self.split, int):
            return f"every {self.split}th frame is test"
        if isinstance(self.split, tuple):
            return f"sequences {', '.join(self.split)} are test"
        return "official split"

    def metric_levels(self, units: str, spread: float) -> tuple[list[Threshold], float, str]:
        """The field's levels in this capture's units, the scale used and how it was chosen."""
        if units == "m":
            return [Threshold(t, r) for t, r in FIELD_LEVELS], 1.0, "metres"
        scale, how = self.units_per_metre, "stated in the capture spec"
        if scale is None:
            scale = spread / REFERENCE_SPREAD_M
            how = (f"training cameras spread {spread:.3g} su, a typical 7-Scenes scene {REFERENCE_SPREAD_M} m: "
                   f"1 m taken as {scale:.3g} su")
        return [Threshold(t * scale, r) for t, r in FIELD_LEVELS], float(scale), how


def find_spec(text: str) -> Path:
    """A spec file: a path, or the name of a packaged spec (``fox`` / ``fox.yaml``)."""
    path = Path(text)
    if path.is_file():
        return path
    packaged = SPEC_DIR / (path.name if path.suffix in (".yaml", ".yml") else f"{path.name}.yaml")
    if len(path.parts) == 1 and packaged.is_file():
        return packaged
    raise TransCampError(f"--capture {text!r}: no such spec file (packaged: {', '.join(packaged_names())})")


def packaged_names() -> list[str]:
    return sorted(p.stem for p in SPEC_DIR.glob("*.yaml"))


def _every(value, key: str, where: str) -> int:
    k = value.get("every") if isinstance(value, dict) else None
    if not isinstance(k, int) or isinstance(k, bool) or k < 2 or set(value) != {"every"}:
        raise TransCampError(f"{where}: {key}: expected {{every: K}} with an integer K >= 2, got {value!r}")
    return k


def load_spec(text: str | Path) -> CaptureSpec:
    """Read and check a capture spec; errors name the file and the key."""
    path = find_spec(str(text))
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise TransCampError(f"{path}: cannot read the capture spec ({one_line(exc)})") from None
    if not isinstance(raw, dict):
        raise TransCampError(f"{path}: a capture spec is a mapping of keys ({', '.join(sorted(SPEC_KEYS))})")
    unknown = sorted(set(raw) - SPEC_KEYS)
    if unknown:
        raise TransCampError(f"{path}: unknown key {unknown[0]!r} (known: {', '.join(sorted(SPEC_KEYS))})")
    for key in REQUIRED:
        if raw.get(key) is None:
            raise TransCampError(f"{path}: {key}: required")
    for key in ("name", "format", "root", "config"):
        if not isinstance(raw[key], str) or not raw[key].strip():
            raise TransCampError(f"{path}: {key}: expected a string, got {raw[key]!r}")
    if not all(c.isalnum() or c in "_-" for c in raw["name"]):
        raise TransCampError(f"{path}: name: letters, digits, _ and - only, got {raw['name']!r}")
    split = raw["split"]
    if split == "official":
        rule: str | int | tuple[str, ...] = "official"
    elif isinstance(split, dict) and set(split) == {"test_sequences"}:
        seqs = split["test_sequences"]
        if not isinstance(seqs, list) or not seqs or not all(isinstance(s, str) for s in seqs):
            raise TransCampError(f"{path}: split: test_sequences: expected a list of sequence names")
        rule = tuple(seqs)
    else:
        rule = _every(split, "split", str(path))
    recall = raw["recall"]
    if not isinstance(recall, dict) or set(recall) - {"translation", "rotation_deg", "note"}:
        raise TransCampError(f"{path}: recall: expected {{translation: T, rotation_deg: R, note: TEXT}}")
    try:
        threshold = Threshold(float(recall["translation"]), float(recall["rotation_deg"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise TransCampError(f"{path}: recall: translation and rotation_deg must be numbers ({exc})") from None
    overrides = raw.get("overrides") or []
    if not isinstance(overrides, list) or not all(isinstance(o, str) and "=" in o for o in overrides):
        raise TransCampError(f"{path}: overrides: expected a list of KEY=VALUE strings")
    if raw.get("preset") is not None:
        load_preset(raw["preset"], f"{path}: preset")
    scale = raw.get("units_per_metre")
    if scale is not None and (not isinstance(scale, (int, float)) or isinstance(scale, bool) or not scale > 0):
        raise TransCampError(f"{path}: units_per_metre: expected a positive number, got {scale!r}")
    validation = raw.get("validation")
    return CaptureSpec(
        name=raw["name"], format=raw["format"], root=raw["root"], split=rule, config=raw["config"],
        recall=threshold, recall_note=str(recall.get("note", "")), scene=raw.get("scene"),
        preset=raw.get("preset"), overrides=tuple(overrides), units_per_metre=None if scale is None else float(scale),
        validation_every=None if validation is None else _every(validation, "validation", str(path)), path=path)


def training_spread(t: np.ndarray) -> float:
    """RMS distance of camera centres ``[M,3]`` to their mean."""
    t = np.asarray(t, dtype=np.float64)
    return float(np.sqrt(((t - t.mean(0)) ** 2).sum(1).mean()))
