"""`transcamp map CAPTURE --out RUN`: from a capture to a localizer in one command.

1. The capture is read as `transcamp info` reads it, its format detected from its files
   (:func:`detect_format`) unless ``--format`` names it, with its split (official, or every k-th
   frame with ``--split-every``).
2. A validation split is held out of the training frames, never the test frames: every k-th
   training frame (k of the split, else the reader's), or the last training sequence where whole
   sequences are test (``data.holdout_every`` / ``holdout_sequences``, as ``bench accuracy --validation``).
3. What needs training is chosen among presets (``transcamp/configs/presets``: anchors, triangulation,
   a regressed centre, the two-view threshold): each candidate trains at a reduced budget on the rest of
   the training frames (``RUN/candidates/PRESET``, a run folder each) and predicts the validation frames
   at each correction scale (:data:`SCALES`); what needs no training is chosen on those predictions:
   the correction scale, then the refinement's threshold (:data:`REFINE_TRIALS`) and whether to refine,
   then the thresholds of the per-frame confidence (:func:`calibrate_confidence`).
   Windows are spaced by the split (:func:`window_sets`): training windows take every s-th frame, s chosen
   so that they step through the capture as windows of consecutive test frames do (``windows.matching_skip``:
   k - 1 under an every-k-th split), and query windows take consecutive frames (``localize.skip`` 1); the
   candidates the same on the validation split.
   The rule: the smallest sum of the two validation medians, each relative to the smallest among the
   rows compared (:func:`relative_scores`).
4. The chosen preset trains at the full budget on all training frames, in ``RUN`` itself (a run folder
   that ``localize``, ``eval`` and ``export`` take as it is, its config holding the chosen correction
   and refinement settings), and the refinement's map of the training views is built.
5. ``RUN/choice.json`` holds the candidates, their validation figures and the choice; a few lines say
   the same on stdout.

The budget is stated and bounded: with ``--steps S`` (one full training; default the base config's
``train.steps``) and ``--budget B`` (at most :data:`MAX_BUDGET`), the N candidates take
``floor(S (B - 1) / N)`` steps each, so all training is at most B full trainings. Interrupted, the same
command resumes: a finished candidate is reused, a cut one resumes from its checkpoint, and so does the
final run; ``RUN/map.json`` holds the request, and a rerun with other settings is refused.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import math
import shlex
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from transcamp.bench.records import bench_run, config_differences
from transcamp.bench.report import choice_text, every_nth
from transcamp.cliargs import RefineRequest
from transcamp.confidence import THRESHOLDS, calibrate, nearest_distance, rule_of
from transcamp.config import cache_root, load_config, preset_names, uses_anchors
from transcamp.datasets import FORMATS, load_section
from transcamp.errors import TransCampError
from transcamp.evaluate import evaluate_run
from transcamp.io import OutputKind, check_output, files_of, foreign_entries, write_atomic_json
from transcamp.metrics import DEFAULT_THRESHOLDS
from transcamp.refine.runs import config_map
from transcamp.refine.settings import RefineSettings
from transcamp.runs import load_checkpoint
from transcamp.training.loop import RUN_FOLDER, train
from transcamp.windows import matching_skip

# the candidates' share: a regressed centre is judged too early below half a full training each (kitti_seq1's
# validation: 4.3 m after 150 steps, 1.5 m after 300, 0.7 m after 600, 0.6 m after 1200; docs/mapping.md, "Limits")
DEFAULT_BUDGET = 3.0
MAX_BUDGET = 3.0
SCALES = (0.0, 0.5, 1.0)  # correction scales an anchored candidate is predicted at (0: the start alone)
# refinement settings tried on the chosen candidate's validation predictions: the default and the PnP
# threshold halved and doubled (the threshold follows the keypoints' and intrinsics' precision)
REFINE_TRIALS = ({}, {"threshold": 2.0}, {"threshold": 8.0})
PRESETS_BY_FRAMES = ("orbit", "walk", "drive", "photos")   # validation frames held out of the videos
PRESETS_BY_SEQUENCES = ("room", "orbit", "drive", "photos")  # validation by whole sequences (walks)
DEFAULT_HOLDOUT = 4  # every k-th training frame held out when neither the split nor the reader gives k
MAP_FOLDER = OutputKind("a `transcamp map` run", folder=True,
                        names=("map.json", "choice.json", "candidates", "tensorboard", *RUN_FOLDER.names),
                        accepts=lambda folder: (folder / "map.json").is_file())  # (evals and bench records beside)

# a file or folder that only one format's layout has, relative to the capture folder (transcamp/datasets)
_LAYOUTS = (
    ("nerf", ("transforms.json", "transforms_train.json")),
    ("llff", ("poses_bounds.npy",)),   # (LLFF leaves its COLMAP model beside it: llff wins over colmap)
    ("kitti", ("poses.txt", "sequences")),
    ("7scenes", ("TrainSplit.txt",)),
    ("cambridge", ("dataset_train.txt",)),
    ("scannet", ("pose",)),
    ("robotcar", ("stereo.timestamps", "*/stereo.timestamps")),
    ("colmap", ("sparse/0/cameras.bin", "sparse/0/cameras.txt", "sparse/cameras.bin", "sparse/cameras.txt",
                "cameras.bin", "cameras.txt")),
)


def detect_format(root: str | Path, scene: str | None = None) -> str:
    """The dataset format of the capture at ``root`` (``ROOT/SCENE`` with a scene), from the files only
    one format's layout has; an error naming what was looked for when none or several fit."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise TransCampError(f"--root {root}: no such folder")
    folder = root / scene if scene and (root / scene).is_dir() else root
    found = [fmt for fmt, marks in _LAYOUTS if any(next(folder.glob(m), None) is not None for m in marks)]
    if "llff" in found:
        found = [f for f in found if f != "colmap"]
    if len(found) == 1:
        return found[0]
    if not found:
        looked = "; ".join(f"{fmt}: {' or '.join(marks)}" for fmt, marks in _LAYOUTS)
        raise TransCampError(f"--root {folder}: no dataset layout found ({looked}); pass --format "
                             f"({', '.join(FORMATS)})")
    raise TransCampError(f"--root {folder}: the layouts of {', '.join(found)} fit; pass --format to choose")


def _set(key: str, value) -> str:
    """A ``--set`` text whose value YAML reads back as it is (JSON is YAML)."""
    return f"{key}={json.dumps(value)}"


# --------------------------------------------------------------------------- the request and its plan


@dataclass(frozen=True)
class MapRequest:
    """What `transcamp map` is asked (``bench accuracy``'s ``auto`` row asks the same): the capture's
    data section, the base config the presets refine, further ``--set`` overrides, the budget, the
    candidate presets (default: by the validation split) and the validation rule (default: from the split).
    ``test_skip``: validation windows take every S-th validation frame (default: the run's query skip, 1
    unless ``sets`` give ``graph.skip``)."""

    data: dict
    base: str = "fox"
    sets: tuple[str, ...] = ()
    steps: int | None = None
    budget: float = DEFAULT_BUDGET
    presets: tuple[str, ...] = ()
    holdout_every: int | None = None
    test_skip: int | None = None

    def data_sets(self) -> list[str]:
        return [_set(f"data.{k}", v) for k, v in self.data.items()]

    def localizer(self, run_dir: Path, device: str, progress: bool) -> tuple[dict, bool, float, dict]:
        """``bench_run``'s hook: map into ``run_dir`` -> (the final run's config, whether to refine, seconds
        of all training, the choice)."""
        choice = make_localizer(self, run_dir, device, progress)
        return choice["config"], bool(choice["choice"]["refine"]), choice["seconds"]["training"], choice["choice"]

    def chosen(self, run_dir: Path) -> tuple[dict, bool] | None:
        """The final config and refine choice ``run_dir`` holds for this request, else None."""
        try:
            choice = json.loads((run_dir / "choice.json").read_text())
        except (OSError, ValueError):
            return None
        if choice.get("request") != _plain(asdict(self)):
            return None
        return choice["config"], bool(choice["choice"]["refine"])


def _plain(obj):
    return json.loads(json.dumps(obj, default=str))


@dataclass
class Plan:
    """A request resolved on its capture: the validation rule, the candidates and the budget."""

    request: MapRequest
    full_steps: int
    candidate_steps: int
    presets: list[str]
    validation: list[str]
    validation_note: str
    frames: dict = field(default_factory=dict)
    device: str = "auto"
    windows: dict = field(default_factory=dict)

    def config(self, preset: str, sets: list[str] = ()) -> dict:
        """The base config with ``preset``, the request's overrides, then ``sets``."""
        return load_config(self.request.base, [*self.request.data_sets(), f"train.device={self.device}",
                                               *self.request.sets, *sets], preset=preset)

    def candidate_config(self, preset: str) -> dict:
        return self.config(preset, [*self.validation, *self.windows.get("validation_sets", ()),
                                    f"train.steps={self.candidate_steps}"])

    def budget(self) -> dict:
        n, s, c = len(self.presets), self.full_steps, self.candidate_steps
        return {"full_steps": s, "candidate_steps": c, "candidates": n, "total_steps": s + n * c,
                "full_trainings": round((s + n * c) / s, 3), "limit": self.request.budget,
                "note": f"{n} presets x {c} steps on the validation split's training frames + {s} steps of the "
                        f"chosen one on all training frames"}


def plan(request: MapRequest, device: str = "auto") -> Plan:
    """Resolve ``request`` on its capture (reads its frames, sequences and split; trains nothing)."""
    for text in request.sets:
        if text.split("=", 1)[0].strip() in ("train.steps", "train.device", "preset") or text.startswith("data."):
            raise TransCampError(f"--set {text}: transcamp map sets this itself (use --steps, --presets, or the "
                                 "data flags)")
    if not 1.0 < request.budget <= MAX_BUDGET:
        raise TransCampError(f"--budget {request.budget:g}: must be above 1 (one full training) and at most "
                             f"{MAX_BUDGET:g} full trainings")
    unknown = [p for p in request.presets if p not in preset_names()]
    if unknown:
        raise TransCampError(f"--presets: unknown preset {unknown[0]!r} (one of {', '.join(preset_names())})")
    base = load_config(request.base, [*request.data_sets(), *request.sets])
    steps = int(request.steps if request.steps is not None else base["train"]["steps"])
    if steps < 1:
        raise TransCampError(f"--steps must be positive, got {steps}")
    ds = load_section(base["data"])
    train_frames, test_frames = ds.split("train"), [f for f in ds.frames if f.split == "test"]
    sequences = sorted({f.sequence for f in train_frames})
    by_sequences = request.holdout_every is None and request.data.get("split_every") is None and len(sequences) > 1
    if by_sequences:
        validation = [_set("data.holdout_sequences", [sequences[-1]])]
        note = f"training sequence {sequences[-1]} held out"
    else:
        k = request.holdout_every or request.data.get("split_every") or _reader_every(base["data"]["format"])
        validation, note = [f"data.holdout_every={k}"], f"{every_nth(k, 'training frame')} held out"
    held = load_section(load_config(request.base, [*request.data_sets(), *request.sets, *validation])["data"])
    val_train, val_frames = held.split("train"), held.split("test")
    if len(val_frames) < 2 or len(val_train) < 2:
        raise TransCampError(f"{ds.root}: the validation split ({note}) leaves {len(val_train)} training and "
                             f"{len(val_frames)} validation frames; transcamp map needs at least 2 of each")
    presets = list(request.presets or (PRESETS_BY_SEQUENCES if by_sequences else PRESETS_BY_FRAMES))
    per = math.floor(steps * (request.budget - 1.0) / len(presets))
    if per < 1:
        raise TransCampError(f"--steps {steps} at --budget {request.budget:g} leaves no step for each of "
                             f"{len(presets)} presets: give at least {math.ceil(len(presets) / (request.budget - 1))} "
                             "steps, a larger --budget or fewer --presets")
    frames = {"format": ds.format, "root": str(ds.root), "units": ds.units, "train": len(train_frames),
              "test": len(test_frames), "validation_train": len(val_train), "validation": len(val_frames),
              "intrinsics": all(f.K is not None for f in train_frames)}
    windows = window_sets(request, (val_train, val_frames), (train_frames, test_frames))
    return Plan(request, steps, per, presets, validation, note, frames, device, windows)


def window_sets(request: MapRequest, validation: tuple, final: tuple) -> dict:
    """The windows' spacing of the candidates (on the validation split) and of the final run (on the capture's
    split): training windows every s-th training frame with s from ``windows.matching_skip``, so that they step
    through the capture as windows of consecutive test frames do, and query windows of consecutive frames
    (``localize.skip`` 1). ``graph.skip`` or ``localize.skip`` in the request's sets are kept as given."""
    given = {text.split("=", 1)[0].strip() for text in request.sets}
    if "graph.skip" in given:
        return {"note": "graph.skip as given by --set", "validation_sets": [], "final_sets": []}
    query = [] if "localize.skip" in given else ["localize.skip=1"]
    skips = {name: matching_skip(*frames) for name, frames in (("validation", validation), ("final", final))}
    return {"validation_skip": skips["validation"], "final_skip": skips["final"],
            "note": f"training windows take {every_nth(skips['final'], 'training frame')} (the candidates' "
                    f"{every_nth(skips['validation'], 'frame')} of theirs), as far apart as consecutive test frames; "
                    "query windows take consecutive frames",
            "validation_sets": [f"graph.skip={skips['validation']}", *query],
            "final_sets": [f"graph.skip={skips['final']}", *query]}


def _reader_every(fmt: str) -> int:
    return int(getattr(importlib.import_module(FORMATS[fmt]), "DEFAULT_SPLIT_EVERY", None) or DEFAULT_HOLDOUT)


# --------------------------------------------------------------------------- validation


def relative_scores(rows: list[dict]) -> list[float]:
    """Each row's median translation and median rotation, each divided by the smallest of the rows, added:
    the lower the better (2 for a row that is best in both; inf for a row without finite figures, which
    sets no reference)."""
    pairs = [(float(r["median_translation_error"]), float(r["median_rotation_error_deg"])) for r in rows]
    finite = [(t, r) for t, r in pairs if math.isfinite(t) and math.isfinite(r)]
    if not finite:
        return [math.inf] * len(rows)
    t0, r0 = (max(min(v), 1e-12) for v in zip(*finite))
    return [t / t0 + r / r0 if (t, r) in finite else math.inf for t, r in pairs]


def _row(summary: dict, **label) -> dict:
    keys = ("median_translation_error", "median_rotation_error_deg", "mean_translation_error",
            "mean_rotation_error_deg")
    row = {**label, **{k: summary[k] for k in keys}}
    if "refine" in summary:
        row["refined_share"] = summary["refine"]["refined_share"]
    return row


class _Evaluations:
    """A candidate's validation predictions, kept in ``CANDIDATE/validation.json`` for the training they
    scored (``stamp``), so that a rerun predicts nothing again."""

    def __init__(self, run_dir: Path, stamp: str, skip: int | None, device: str, progress: bool):
        self.path, self.stamp = run_dir / "validation.json", stamp
        self.skip, self.device, self.progress = skip, device, progress
        try:
            stored = json.loads(self.path.read_text())
        except (OSError, ValueError):
            stored = {}
        self.rows = stored.get("rows", {}) if stored.get("stamp") == stamp else {}

    def row(self, tag: str, scale: float | None, refine: dict | None = None) -> dict:
        if tag not in self.rows:
            ev = evaluate_run(self.path.parent, "test", out_dir=self.path.parent / f"eval-{tag}", device=self.device,
                              graph_plot=False, progress=self.progress, skip=self.skip,
                              refine=None if refine is None else RefineRequest(dict(refine)),
                              correction=None if scale is None else {"scale": scale})
            self.rows[tag] = _row(ev.summary, correction_scale=scale, refine=refine)
            write_atomic_json(self.path, {"stamp": self.stamp, "rows": self.rows})
        return self.rows[tag]


def _tag(scale: float | None) -> str:
    """The name of a validation prediction at a correction scale (None: a model without anchors)."""
    return "plain" if scale is None else f"s{scale:g}"


def _anchored(cfg: dict) -> bool:
    return uses_anchors(cfg["model"]["anchor"], cfg["model"]["variant"])


def validate_candidate(plan_: Plan, preset: str, run_dir: Path, device: str, progress: bool) -> dict:
    """Train (or resume, or reuse) one candidate on the validation split and predict its validation
    frames at each correction scale -> its entry of ``choice.json``."""
    cfg = plan_.candidate_config(preset)
    record, _ = bench_run(cfg, run_dir, DEFAULT_THRESHOLDS, device, False, progress, plan_.request.test_skip)
    evals = _Evaluations(run_dir, f"{record['step']}:{record['train_seconds']!r}", plan_.request.test_skip, device,
                         progress)
    own = float(cfg["model"]["correction_scale"]) if _anchored(cfg) else None
    evals.rows.setdefault(_tag(own), _row(record["summary"], correction_scale=own, refine=None))
    rows = [dict(evals.row(_tag(s), s)) for s in (SCALES if _anchored(cfg) else (None,))]
    return {"preset": preset, "run": str(run_dir), "steps": record["step"], "train_seconds": record["train_seconds"],
            "anchored": _anchored(cfg), "rows": rows, "evaluations": evals}


def choose(candidates: list[dict]) -> tuple[dict, dict]:
    """The (candidate, row) of the smallest relative score over every candidate's rows (the first on a tie)."""
    pairs = [(c, row) for c in candidates for row in c["rows"]]
    scores = relative_scores([row for _, row in pairs])
    for (_, row), score in zip(pairs, scores):
        row["score"] = round(score, 4)
    return pairs[min(range(len(pairs)), key=scores.__getitem__)]


def choose_refine(candidate: dict, row: dict, plan_: Plan) -> dict:
    """Refine the chosen candidate's validation predictions with each of :data:`REFINE_TRIALS`; refine
    when a trial's relative score beats the network's poses alone."""
    if not plan_.frames["intrinsics"]:
        return {"possible": False, "note": "the training frames have no intrinsics: no refinement", "rows": [],
                "chosen": None}
    evals: _Evaluations = candidate["evaluations"]
    scale = row["correction_scale"]
    rows = [dict(evals.row(f"{_tag(scale)}-refine{i}", scale, trial)) for i, trial in enumerate(REFINE_TRIALS)]
    scores = relative_scores([row, *rows])
    for r, s in zip(rows, scores[1:]):
        r["score"] = round(s, 4)
    best = min(range(len(scores)), key=scores.__getitem__)
    chosen = None if best == 0 else rows[best - 1]
    note = "refined poses beat the network's alone" if chosen else "refinement did not beat the network's poses"
    return {"possible": True, "rows": rows, "chosen": chosen, "network_score": round(scores[0], 4), "note": note}


def calibrate_confidence(candidate: dict, row: dict, refine: dict, plan_: Plan) -> dict:
    """The confidence thresholds chosen (``confidence.calibrate``) on the validation frames of the chosen
    candidate's predictions at the chosen scale, the network's (for ``min_window_matches``) and, where
    refinement was chosen, the refined ones, at the level of the config's ``confidence`` section
    (translation null: the median nearest distance between validation-training frames)."""
    cfg = plan_.candidate_config(candidate["preset"])
    rule = rule_of(cfg)
    scale = row["correction_scale"]
    own = float(cfg["model"]["correction_scale"]) if _anchored(cfg) else None
    tags = ["test" if scale == own else _tag(scale)]
    if refine.get("chosen"):
        tags.append(f"{_tag(scale)}-refine{REFINE_TRIALS.index(refine['chosen']['refine'])}")
    files = [Path(candidate["run"]) / f"eval-{tag}" / "per_frame.csv" for tag in tags]
    rows = []
    for path in files:
        with open(path, newline="", encoding="utf-8") as fh:
            rows += list(csv.DictReader(fh))
    if not rows or any("ok" not in r for r in rows):
        return {**{k: rule[k] for k in THRESHOLDS}, "validation": [str(f) for f in files],
                "note": "no confidence columns in the validation predictions: the config's thresholds kept"}
    rows = [{**r, "ratio": float(r["inlier_ratio"]) if r["inlier_ratio"] else math.nan} for r in rows]
    level = rule["translation"]
    if level is None:
        level = nearest_distance([f.t for f in load_section(cfg["data"]).split("train")])
    return {**calibrate(rows, rule, level, rule["rotation_deg"]), "validation": [str(f) for f in files],
            "rule": f"thresholds passing the most validation frames with {rule['precision']:g} of them within "
                    "the level (confidence.calibrate)"}


# --------------------------------------------------------------------------- the whole command


def _check_folder(out: Path, request: MapRequest, force: bool) -> None:
    """``--out``: new, empty or a map of this request (``map.json``); with ``force`` any folder, whose map
    files are removed first. Then ``map.json`` records the request."""
    check_output(out, "--out", MAP_FOLDER, files_of(request.data.get("root")), force)
    marker, wanted = out / "map.json", _plain(asdict(request))
    if force:
        for name in MAP_FOLDER.names:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            else:
                target.unlink(missing_ok=True)
    elif marker.is_file():
        stored = json.loads(marker.read_text())
        diff = [k for k in sorted(set(stored) | set(wanted)) if stored.get(k) != wanted.get(k)]
        if diff:
            raise TransCampError(f"--out {out} holds a map of other settings ({', '.join(diff)}): choose another "
                                 "--out, or pass --force to start it again")
    elif out.is_dir() and foreign_entries(out):
        raise TransCampError(f"--out {out} holds a run but no map.json: choose a new folder, or pass --force")
    write_atomic_json(marker, wanted)


def _train_final(cfg: dict, out: Path, progress: bool) -> float:
    """The chosen preset at the full budget on all training frames, in ``out`` (resumed when cut short)."""
    start = time.perf_counter()
    checkpoint = out / "checkpoint.pt"
    if checkpoint.is_file():
        diff = config_differences(load_config(out / "config.yaml"), cfg, prediction=True)
        if diff:
            raise TransCampError(f"--out {out} holds a final run of another choice ({'; '.join(diff[:3])}): pass "
                                 "--force to start again, or choose another --out")
        if int(load_checkpoint(checkpoint, "--out")["step"]) < int(cfg["train"]["steps"]):
            train(cfg, out, resume=True, progress=progress)
    else:
        train(cfg, out, progress=progress, force=True)  # (the folder holds map.json and candidates/)
    return time.perf_counter() - start


def make_localizer(request: MapRequest, out: str | Path, device: str = "auto", progress: bool = True,
                   force: bool = False, command: str | None = None) -> dict:
    """Everything `transcamp map` does (module doc) -> the ``choice.json`` it wrote (``config``: the
    final run's resolved config)."""
    out = Path(out)
    started = time.perf_counter()
    plan_ = plan(request, device)
    _check_folder(out, request, force)
    candidates = [validate_candidate(plan_, p, out / "candidates" / p, device, progress) for p in plan_.presets]
    best, row = choose(candidates)
    refine = choose_refine(best, row, plan_)
    sets = [f"train.steps={plan_.full_steps}", *plan_.windows["final_sets"]]
    if row["correction_scale"] is not None:
        sets.append(_set("model.correction_scale", row["correction_scale"]))
    chosen_refine = (refine["chosen"] or {}).get("refine") or {}
    sets += [_set(f"refine.{k}", v) for k, v in chosen_refine.items()]
    sets += ["localize.refine=true"] if refine["chosen"] else []
    confidence = calibrate_confidence(best, row, refine, plan_)
    sets += [_set(f"confidence.{k}", confidence[k]) for k in THRESHOLDS]
    cfg = plan_.config(best["preset"], sets)
    final_seconds = _train_final(cfg, out, progress)
    if plan_.frames["intrinsics"]:
        config_map(cfg["graph"], load_section(cfg["data"]).split("train"), RefineSettings.from_config(cfg["refine"]),
                   cache_root(cfg), progress)
    for c in candidates:
        c.pop("evaluations")
    localize = f"transcamp localize --checkpoint {shlex.quote(str(out))} --images DIR --out poses.txt" + (
        " --refine" if refine["chosen"] else "")
    choice = {
        "command": command,
        "request": _plain(asdict(request)),
        "capture": plan_.frames,
        "validation": {"rule": plan_.validation_note, "sets": plan_.validation,
                       "train_frames": plan_.frames["validation_train"], "frames": plan_.frames["validation"]},
        "windows": {k: v for k, v in plan_.windows.items() if not k.endswith("_sets")},
        "budget": plan_.budget(),
        "rule": "smallest sum of the validation medians (translation, rotation), each over the smallest of the "
                "rows compared; refine when a refinement setting scores below the network's poses alone",
        "candidates": candidates,
        "refine": refine,
        "confidence": confidence,
        "choice": {"preset": best["preset"], "correction_scale": row["correction_scale"],
                   "refine": refine["chosen"] is not None, "refine_settings": chosen_refine},
        "run": {"folder": str(out), "steps": plan_.full_steps, "train_frames": plan_.frames["train"]},
        "localize": localize,
        "seconds": {"training": sum(c["train_seconds"] for c in candidates) + final_seconds, "final": final_seconds,
                    "total": time.perf_counter() - started},
        "config": cfg,
    }
    write_atomic_json(out / "choice.json", _plain(choice))
    return choice


def format_choice(choice: dict) -> str:
    """The few lines `transcamp map` prints: the budget, each candidate's validation figures, the choice."""
    unit = "su" if choice["capture"]["units"] == "scene units" else choice["capture"]["units"]
    b, c = choice["budget"], choice["choice"]

    def figures(row: dict) -> str:
        label = "" if row["correction_scale"] is None else f"s={row['correction_scale']:g} "
        return f"{label}{row['median_translation_error']:.3g} {unit} / {row['median_rotation_error_deg']:.3g} deg"

    lines = [f"transcamp map: {choice['capture']['format']} {choice['capture']['root']}: "
             f"{choice['capture']['train']} training frames; validation: {choice['validation']['rule']} "
             f"({choice['validation']['train_frames']} / {choice['validation']['frames']}), test frames unused",
             f"budget: {b['note']} = {b['total_steps']} steps, {b['full_trainings']:g} full trainings (at most "
             f"{b['limit']:g})", f"windows: {choice['windows']['note']}"]
    for cand in choice["candidates"]:
        lines.append(f"  {cand['preset']:<7} " + ", ".join(figures(r) for r in cand["rows"]))
    if choice["refine"]["rows"]:
        lines.append("  refine  " + ", ".join(f"{' '.join(f'{k} {v}' for k, v in r['refine'].items()) or 'default'}: "
                                              f"{figures(r)}" for r in choice["refine"]["rows"]))
    lines += [f"chosen: {choice_text(c)} ({choice['refine']['note']}); trained "
              f"{choice['run']['steps']} steps on all {choice['run']['train_frames']} training frames in "
              f"{choice['run']['folder']} ({choice['seconds']['total']:.0f} s in all)",
              f"localize: {choice['localize']}"]
    return "\n".join(lines)


# --------------------------------------------------------------------------- command line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", nargs="?", type=Path, help="the capture's folder (or --root)")
    parser.add_argument("--out", required=True, type=Path, help="the run folder to write (a localizer)")
    parser.add_argument("--root", type=Path, default=None, help="the capture's folder, as for `transcamp prepare`")
    parser.add_argument("--format", default=None, choices=list(FORMATS),
                        help="dataset format (default: detected from the capture's files)")
    parser.add_argument("--scene", default=None, help="scene inside the root, where the format has scenes")
    parser.add_argument("--split-every", type=int, default=None, metavar="K",
                        help="every K-th frame is test (formats without an official split: the reader's default)")
    parser.add_argument("--config", default=None,
                        help="the base config the presets refine (default: kitti for KITTI drives, else fox)")
    parser.add_argument("--presets", default=None,
                        help=f"comma-separated candidate presets, of {', '.join(preset_names())} (default: "
                             f"{','.join(PRESETS_BY_FRAMES)}; {','.join(PRESETS_BY_SEQUENCES)} where whole sequences "
                             "are test)")
    parser.add_argument("--steps", type=int, default=None,
                        help="steps of one full training (default: the base config's train.steps)")
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET,
                        help=f"all training in full trainings, above 1 and at most {MAX_BUDGET:g} (default "
                             f"{DEFAULT_BUDGET:g}: each of the four default candidates trains half a full training)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for every candidate and the final run (repeatable)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache root (default: $TRANSCAMP_CACHE or ~/.cache/transcamp)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda[:N] (default auto)")
    parser.add_argument("--force", action="store_true", help="start again in an --out of other settings or files")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def request_from_args(args: argparse.Namespace) -> MapRequest:
    """The request of the command line: the capture's data section, base config and budget."""
    if args.capture is not None and args.root is not None and args.capture.resolve() != args.root.resolve():
        raise TransCampError(f"CAPTURE {args.capture} and --root {args.root}: give the capture's folder once")
    root = args.capture if args.capture is not None else args.root
    if root is None:
        raise TransCampError("the capture's folder is required: transcamp map CAPTURE --out RUN (or --root CAPTURE)")
    root = root.expanduser().resolve()
    fmt = args.format or detect_format(root, args.scene)
    data = {"format": fmt, "root": str(root), "scene": args.scene, "split_every": args.split_every}
    sets = ([_set("cache.dir", str(args.cache.expanduser().resolve()))] if args.cache is not None else [])
    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip()) if args.presets is not None else ()
    if args.presets is not None and not presets:
        raise TransCampError("--presets: no preset given")
    return MapRequest(data=data, base=args.config or ("kitti" if fmt == "kitti" else "fox"),
                      sets=(*sets, *args.overrides), steps=args.steps, budget=float(args.budget), presets=presets)


def command_line(request: MapRequest, out: Path) -> str:
    """The command that makes this map again (every choice explicit)."""
    d = request.data
    parts = ["transcamp", "map", d["root"], "--out", str(out), "--format", d["format"], "--config", request.base,
             "--budget", f"{request.budget:g}"]
    parts += ["--scene", d["scene"]] if d.get("scene") else []
    parts += ["--split-every", str(d["split_every"])] if d.get("split_every") else []
    parts += ["--steps", str(request.steps)] if request.steps is not None else []
    parts += ["--presets", ",".join(request.presets)] if request.presets else []
    for text in request.sets:
        parts += ["--set", text]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    request = request_from_args(args)
    choice = make_localizer(request, args.out, args.device, not args.quiet, args.force,
                            command_line(request, args.out))
    print(format_choice(choice))
    return 0
