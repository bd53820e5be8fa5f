"""Pose files of other relocalizers and datasets, read as their projects write them.

Every reader returns a :class:`~transcamp.posefile.PoseTable` in the project's convention
(camera-to-world, w-first unit quaternion with ``w >= 0``, ``t`` the camera centre), so that
``transcamp score`` and ``transcamp convert`` compare and rewrite peer outputs without a
hand-written converter. :data:`FORMATS` names each format with its layout, its convention and
the source it was checked against; :func:`candidates` / :func:`detect` tell a format from the
file itself where only one fits (or, where no layout fits every line, where the file's name or
field count shows only one, so that its line error is reported), and :func:`read_table` reads
with a named or detected format. Errors name the format, the file and the line; a file that fails
(or reads but looks like another format) says which format it looks like. Peer files follow their
peers' rules: a repeated TUM timestamp keeps its first row (evo), a repeated kapture
(timestamp, device) is an error, a 7-Scenes scene carries its split.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from transcamp.datasets import cambridge, colmap, common, kitti, sevenscenes
from transcamp.errors import TransCampError
from transcamp.posefile import (
    CAMERA_TO_WORLD,
    POSE_FIELDS,
    WORLD_TO_CAMERA,
    PoseTable,
    TableBuilder,
    read_columns,
    read_poses,
    read_text,
)
from transcamp.poses import quat_multiply, quat_to_matrix

AUTO = "auto"
HLOC_FIELDS = "name qw qx qy qz tx ty tz"
ACE_FIELDS = "name qw qx qy qz tx ty tz rot_err_deg tr_err_m inlier_count"
DSACSTAR_FIELDS = "name qw qx qy qz tx ty tz rot_err_deg tr_err_m"
TUM_FIELDS = "timestamp tx ty tz qx qy qz qw"
COLMAP_FIELDS = "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
KAPTURE_TRAJECTORY_FIELDS = "timestamp, device_id, qw, qx, qy, qz, tx, ty, tz"
KAPTURE_RECORD_FIELDS = "timestamp, device_id, image_path"
KAPTURE_RIG_FIELDS = "rig_device_id, sensor_device_id, qw, qx, qy, qz, tx, ty, tz"
CAMBRIDGE_TITLE = "Visual Landmark Dataset V1"

_UNIT = 1e-2  # detection only: |q| within 1 % of 1 (rounded files stay in, other columns drop out)
_PROBE_BYTES = 1 << 18
_PROBE_ROWS = 50
NO, FITS, DECISIVE = 0, 1, 2  # how well a file matches a format; a header line is decisive


# --------------------------------------------------------------------------- what a file looks like


@dataclass
class _Probe:
    """The start of a file (or a folder) as the sniffers see it."""

    path: Path
    kind: str  # "dir", "binary", "text" or "missing"
    head: list[str]  # first three lines, stripped
    comments: list[str]  # '#' lines, '#' removed, commas as spaces, lower case, space-normalised
    rows: list[list[str]]  # whitespace tokens of the first data lines (comments cut)
    lines: list[str]  # the same data lines as text


def _probe(path: Path) -> _Probe:
    probe = _Probe(path, "missing", [], [], [], [])
    if path.is_dir():
        probe.kind = "dir"
        return probe
    if not path.is_file():
        return probe
    with open(path, "rb") as fh:
        data = fh.read(_PROBE_BYTES)
    if b"\0" in data:
        probe.kind = "binary"
        return probe
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(data) - 4:  # not just a character cut at the end of the probe
            probe.kind = "binary"
            return probe
        text = data[: exc.start].decode("utf-8")
    lines = text.removeprefix("\ufeff").splitlines()
    if len(data) == _PROBE_BYTES:
        lines = lines[:-1]  # the last line may be cut
    probe.kind = "text"
    probe.head = [ln.strip() for ln in lines[:3]]
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#"):
            probe.comments.append(" ".join(stripped.lstrip("#").replace(",", " ").split()).lower())
            continue
        tokens = stripped.split()
        for k, tok in enumerate(tokens):
            if tok.startswith("#"):
                tokens = tokens[:k]
                break
        if tokens:
            probe.rows.append(tokens)
            probe.lines.append(stripped)
        if len(probe.rows) >= _PROBE_ROWS:
            break
    return probe


def _has_header(probe: _Probe, fields: str) -> bool:
    wanted = " ".join(fields.replace(",", " ").split()).lower()
    return any(c.startswith(wanted) for c in probe.comments)


def _number(token: str) -> float | None:
    try:
        v = float(token)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _unit(tokens: list[str]) -> bool:
    values = [_number(t) for t in tokens]
    return None not in values and abs(math.sqrt(sum(v * v for v in values)) - 1.0) < _UNIT


def _rows_fit(probe: _Probe, count: int, q_at: int, numeric_name: bool | None, integer_last: bool = False) -> bool:
    """Every probed row has ``count`` fields, numbers after the name, a unit quaternion at ``q_at``;
    ``numeric_name``: the first field must (True) or must not (False) be a number, None: either."""
    if probe.kind != "text" or not probe.rows:
        return False
    for row in probe.rows:
        if len(row) != count or (numeric_name is not None and (_number(row[0]) is not None) != numeric_name):
            return False
        if any(_number(t) is None for t in row[1:]) or not _unit(row[q_at:q_at + 4]):
            return False
        if integer_last and not float(row[-1]).is_integer():
            return False
    return True


def _table_sniffer(fields: str, q_at: int, numeric_name: bool | None = None, integer_last: bool = False,
                   header: bool = False) -> Callable[[_Probe], int]:
    """Sniffer of a one-pose-per-line table; ``header``: a comment naming the columns is decisive."""
    count = len(fields.split())

    def sniff(probe: _Probe) -> int:
        if header and _has_header(probe, fields):
            return DECISIVE
        return FITS if _rows_fit(probe, count, q_at, numeric_name, integer_last) else NO

    return sniff


def _sniff_kitti(probe: _Probe) -> int:
    if probe.kind != "text" or not probe.rows:
        return NO
    for row in probe.rows:
        values = [_number(t) for t in row]
        if len(row) != 12 or None in values:
            return NO
        if abs(np.linalg.det(np.array(values).reshape(3, 4)[:, :3]) - 1.0) > 0.05:
            return NO
    return FITS


def _sniff_colmap(probe: _Probe) -> int:
    if probe.kind == "dir":
        try:
            colmap.find_model(probe.path)
        except TransCampError:
            return NO
        return FITS
    if probe.kind == "binary":
        name = probe.path.name
        return DECISIVE if name == "images.bin" else FITS if name.endswith(".bin") and "images" in name else NO
    if _has_header(probe, COLMAP_FIELDS):
        return DECISIVE
    if probe.kind == "text" and probe.rows:
        first = probe.rows[0]
        if len(first) >= 10 and first[0].isdigit() and first[8].isdigit() and _unit(first[1:5]) \
                and all(_number(t) is not None for t in first[1:8]):
            return FITS
    return NO


def _sniff_kapture(probe: _Probe) -> int:
    if probe.kind == "dir":
        sensors = probe.path / "sensors" if (probe.path / "sensors").is_dir() else probe.path
        return FITS if (sensors / "trajectories.txt").is_file() else NO
    if _has_header(probe, KAPTURE_TRAJECTORY_FIELDS):
        return DECISIVE
    if probe.kind == "text" and probe.lines and all(len(ln.split(",")) == 9 for ln in probe.lines):
        return FITS
    return NO


def _sniff_7scenes(probe: _Probe) -> int:
    if probe.kind != "dir":
        return NO
    if (probe.path / "poses").is_dir() or next(probe.path.rglob("*.pose.txt"), None) is not None:
        return FITS
    return NO


def _sniff_cambridge(probe: _Probe) -> int:
    head = probe.head + ["", ""]
    if head[0] == CAMBRIDGE_TITLE or head[1].startswith("ImageFile, Camera Position"):
        return DECISIVE
    return NO


_sniff_tum_table = _table_sniffer(TUM_FIELDS, 4, numeric_name=True, header=True)


def _sniff_tum(probe: _Probe) -> int:
    """TUM's header comment decides, and so does a ``.tum`` extension on lines that fit (headerless TUM
    lines also fit the poses layout, a timestamp for a name)."""
    score = _sniff_tum_table(probe)
    return DECISIVE if score == FITS and probe.path.suffix.lower() == ".tum" else score


# --------------------------------------------------------------------------- a file's shape


def _shape(count: int = 0, separator: str | None = None, numeric_name: bool = False,
           names: tuple[str, ...] = ()) -> Callable[[_Probe], tuple[int, str]]:
    """How a file that fits no layout line by line still shows its format: by its file name or
    extension (``names``: ``images.txt``, ``.tum``; decisive), else by the field count that most
    data lines share (``count``; with a number first where ``numeric_name``). Returns ``(NO |
    FITS | DECISIVE, what showed it)``; the one format shown reports its own line error."""

    def shape(probe: _Probe) -> tuple[int, str]:
        if probe.kind != "text":
            return NO, ""
        if probe.path.name in names or probe.path.suffix.lower() in names:
            return DECISIVE, f"its name {probe.path.name}"
        rows = [[f.strip() for f in ln.split(separator)] for ln in probe.lines] if separator else probe.rows
        tally = Counter(len(r) for r in rows).most_common(2)
        if not count or not tally or tally[0][0] != count or (len(tally) == 2 and tally[1][1] == tally[0][1]):
            return NO, ""
        if numeric_name and 2 * sum(_number(r[0]) is not None for r in rows if len(r) == count) <= tally[0][1]:
            return NO, ""
        return FITS, f"its {count} {'comma-separated ' if separator else ''}fields per line"

    return shape


# --------------------------------------------------------------------------- readers


def _read_kitti(path: Path) -> PoseTable:
    """KITTI odometry ``poses.txt``: frames are named by their index, ``000000``, ``000001``, ..."""
    path, _ = read_text(path)
    builder = TableBuilder(path, CAMERA_TO_WORLD)
    for i, (q, t) in enumerate(kitti.read_poses(path)):
        builder.add_values(0, f"{i:06d}", t, q)
    return builder.build()


def _read_cambridge(path: Path) -> PoseTable:
    path = Path(path)
    if not path.is_file():
        raise TransCampError(f"{path}: not a file (cambridge reads a dataset_train.txt or dataset_test.txt)")
    builder = TableBuilder(path, CAMERA_TO_WORLD)
    for name, q, t, line in cambridge.read_list(path):
        builder.add_values(line, name, t, q)
    return builder.build()


def _read_colmap(path: Path) -> PoseTable:
    """``images.txt``, ``images.bin`` or a model folder; frames keep COLMAP's image ``NAME``."""
    path = Path(path)
    if path.is_dir():
        folder, ext = colmap.find_model(path)
        path = folder / f"images{ext}"
    images = colmap.read_images_binary(path) if path.suffix == ".bin" else colmap.read_images_text(path)
    builder = TableBuilder(path, WORLD_TO_CAMERA)
    for image in images.values():
        builder.add_values(image.line or 0, image.name, image.tvec, image.qvec)
    return builder.build()


def _kapture_rows(path: Path, fields: str) -> list[tuple[int, list[str]]]:
    """``(line, fields)`` of a kapture CSV file: ``,``-separated, ``#`` lines and blank lines skipped."""
    path, text = read_text(path)
    count = len(fields.split(","))
    rows = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        row = [f.strip() for f in raw.split(",")]
        if len(row) != count:
            raise TransCampError(f"{path}:{lineno}: expected {count} comma-separated fields `{fields}`, "
                                 f"got {len(row)}")
        rows.append((lineno, row))
    return rows


def _kapture_key(timestamp: str, device: str) -> tuple[int | str, str]:
    return (int(timestamp) if timestamp.isdigit() else timestamp), device


def _kapture_unique(path: Path, fields: str, key: str) -> dict[tuple[int | str, str], tuple[int, list[str]]]:
    """Rows of a kapture ``trajectories.txt`` / ``rigs.txt`` by their first two fields (``key`` names
    them); a second row for one key is an error naming both lines, as a repeated name is elsewhere."""
    rows: dict[tuple[int | str, str], tuple[int, list[str]]] = {}
    for line, row in _kapture_rows(path, fields):
        k = _kapture_key(*row[:2])
        if k in rows:
            raise TransCampError(f"{path}:{line}: a second pose for ({key}) = ({row[0]}, {row[1]}), first on line "
                                 f"{rows[k][0]}; keep one")
        rows[k] = (line, row)
    return rows


def _kapture_pose(path: Path, line: int, row: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """World-to-device ``(q, t)`` of a trajectories/rigs row (``qw..tz`` in its last 7 fields)."""
    if "" in row[2:]:
        raise TransCampError(f"{path}:{line}: pose without rotation or translation (empty fields)")
    values = common.parse_floats(row[2:], path, line, 7)
    return values[:4], values[4:]


def _read_kapture(path: Path) -> PoseTable:
    """A kapture folder (or its ``sensors/`` folder, or ``trajectories.txt``): images are named by
    their ``records_camera.txt`` path; a rig's pose is composed with the camera's ``rigs.txt`` pose."""
    path = Path(path)
    if path.is_dir():
        sensors = path / "sensors" if (path / "sensors").is_dir() else path
        traj_path = sensors / "trajectories.txt"
    else:
        sensors, traj_path = path.parent, path
    records_path, rigs_path = sensors / "records_camera.txt", sensors / "rigs.txt"
    for needed in (traj_path, records_path):
        if not needed.is_file():
            raise TransCampError(f"{needed}: missing (kapture needs trajectories.txt and records_camera.txt)")
    trajectory = _kapture_unique(traj_path, KAPTURE_TRAJECTORY_FIELDS, "timestamp, device")
    rigs: dict[str, list[tuple[str, int, list[str]]]] = {}
    if rigs_path.is_file():
        for line, row in _kapture_unique(rigs_path, KAPTURE_RIG_FIELDS, "rig, sensor").values():
            rigs.setdefault(row[1], []).append((row[0], line, row))
    builder = TableBuilder(traj_path, WORLD_TO_CAMERA)
    seen: dict[str, int] = {}
    unposed: list[str] = []
    for rec_line, (timestamp, device, name) in _kapture_rows(records_path, KAPTURE_RECORD_FIELDS):
        if name in seen:
            raise TransCampError(f"{records_path}:{rec_line}: duplicate image {name!r} (first on line {seen[name]})")
        seen[name] = rec_line
        key = _kapture_key(timestamp, device)
        if key in trajectory:
            line, row = trajectory[key]
            q, t = _kapture_pose(traj_path, line, row)
            builder.add_values(line, name, t, q)
            continue
        rig = next(((rig, r_line, r_row) for rig, r_line, r_row in rigs.get(device, [])
                    if _kapture_key(timestamp, rig) in trajectory), None)
        if rig is None:
            unposed.append(name)
            continue
        rig_id, r_line, r_row = rig
        q_rs, t_rs = _kapture_pose(rigs_path, r_line, r_row)  # rig -> camera
        line, row = trajectory[_kapture_key(timestamp, rig_id)]
        q_wr, t_wr = _kapture_pose(traj_path, line, row)  # world -> rig
        builder.add_values(line, name, quat_to_matrix(q_rs) @ t_wr + t_rs, quat_multiply(q_rs, q_wr))
    table = builder.build()
    if unposed:
        shown = ", ".join(unposed[:3]) + (", ..." if len(unposed) > 3 else "")
        table.warnings.append(f"{records_path}: {len(unposed)} image(s) have no pose in {traj_path.name} ({shown})")
    return table


def _seven_scenes_name(pose_file: Path, base: Path) -> str:
    """The image name of a pose file: 7-Scenes ``X.pose.txt`` -> ``X.color.png`` (``.color.jpg``
    where only that is beside it); a DSAC*/ACE ``poses/X.txt`` -> the ``rgb/X.*`` file, else ``X.png``."""
    rel = pose_file.relative_to(base).as_posix()
    if rel.endswith(".pose.txt"):
        stem = pose_file.name[: -len(".pose.txt")]
        image = common.first_existing([pose_file.with_name(f"{stem}.color{ext}") for ext in (".png", ".jpg")])
        return rel[: -len(pose_file.name)] + image.name
    stem = rel[: -len(".txt")]
    rgb = sorted((base.parent / "rgb").glob(f"{pose_file.stem}.*")) if base.name == "poses" else []
    return rgb[0].name if rgb else f"{stem}.png"


def _read_7scenes(path: Path) -> PoseTable:
    """A folder of 4x4 camera-to-world pose files: a 7-Scenes scene (``seq-XX/frame-*.pose.txt``,
    names ``seq-XX/frame-XXXXXX.color.png`` as the dataset reader gives) or a DSAC*/ACE split
    folder (``poses/``, names as in their pose logs). Non-finite poses are dropped and reported.
    A scene's sequences follow the dataset reader's rules (a sequence folder without frames, or an
    image without its pose file, is an error); with ``TrainSplit.txt``/``TestSplit.txt`` each row's
    split is in ``extra["split"]`` (``train``, ``test``, or empty for a sequence in neither), which
    ``transcamp score`` uses to score the test split."""
    folder = Path(path)
    if not folder.is_dir():
        raise TransCampError(f"{folder}: not a folder (7scenes reads a folder of frame-XXXXXX.pose.txt files)")
    sequences = sorted(p.name for p in folder.glob("seq-*") if p.is_dir())
    has_splits = bool(sequences) and any((folder / f).exists() for f in sevenscenes.SPLIT_FILES.values())
    if sequences:
        split_of = sevenscenes.read_splits(folder, set(sequences), "TrainSplit.txt and TestSplit.txt go together") \
            if has_splits else {}
        files = [(pose_file, f"{seq}/{image.name}", split_of.get(seq, "")) for seq in sequences
                 for _, pose_file, image in sevenscenes.sequence_frames(folder / seq)]
    else:
        base = folder / "poses" if (folder / "poses").is_dir() else folder
        found = sorted(base.rglob("*.pose.txt"))
        if not found and base.name == "poses":
            found = sorted(base.glob("*.txt"))
        files = [(pose_file, _seven_scenes_name(pose_file, base), "") for pose_file in found]
    if not files:
        raise TransCampError(f"{folder}: no *.pose.txt files")
    builder = TableBuilder(folder, CAMERA_TO_WORLD)
    dropped, splits = [], []
    for pose_file, name, split in files:
        try:
            q, t = common.c2w_to_qt(common.read_matrix(pose_file, 4, 4), pose_file)
        except common.NonFinitePose:
            dropped.append(name)
            continue
        builder.add_values(0, name, t, q)
        splits.append(split)
    table = builder.build({"split": splits} if has_splits else None)
    if dropped:
        shown = ", ".join(dropped[:3]) + (", ..." if len(dropped) > 3 else "")
        table.warnings.append(f"{folder}: dropped {len(dropped)} frame(s) with non-finite poses ({shown})")
    return table


def _tum_timestamp(name: str) -> float:
    value = _number(name)
    if value is None:
        raise ValueError(f"timestamp is not a finite number: {name!r}")
    return value


def _read_tum(path: Path) -> PoseTable:
    """TUM RGB-D ``timestamp tx ty tz qx qy qz qw``, frames named by the timestamp as written. A timestamp
    given twice keeps its first row, with a warning naming both lines: the official fr2/desk ground
    truth repeats one, and evo reads such files and associates the first of equal timestamps."""
    return read_columns(path, TUM_FIELDS, repeat_key=_tum_timestamp)


def timestamps(table: PoseTable) -> np.ndarray:
    """The timestamps (seconds) of a table read as ``tum``."""
    return np.array([float(n) for n in table.names], dtype=np.float64)


# --------------------------------------------------------------------------- the registry


@dataclass(frozen=True)
class Format:
    """A pose file format: how it looks, how it stores a pose, where that was checked, how to read it."""

    name: str
    layout: str
    convention: str
    source: str
    read: Callable[[Path], PoseTable]
    sniff: Callable[[_Probe], int]
    shape: Callable[[_Probe], tuple[int, str]] = _shape()


FORMATS: dict[str, Format] = {f.name: f for f in (
    Format("poses", f"`{POSE_FIELDS}` per line, `#` comments", "camera-to-world, w-first",
           "this project (transcamp/posefile.py)",
           read_poses, _table_sniffer(POSE_FIELDS, 4, header=True), _shape(8)),
    Format("hloc", f"`{HLOC_FIELDS}` per line", "world-to-camera (COLMAP cam_from_world), w-first",
           "cvg/Hierarchical-Localization hloc/localize_sfm.py (results writer), hloc/pipelines/Cambridge/utils.py"
           " (evaluate: centre -R^T t)",
           lambda p: read_columns(p, HLOC_FIELDS, WORLD_TO_CAMERA), _table_sniffer(HLOC_FIELDS, 1), _shape(8)),
    Format("ace", f"`{ACE_FIELDS}` per line", "world-to-camera (inverse of the estimate), w-first",
           "nianticlabs/ace test_ace.py (pose_log)",
           lambda p: read_columns(p, ACE_FIELDS, WORLD_TO_CAMERA), _table_sniffer(ACE_FIELDS, 1, integer_last=True),
           _shape(11)),
    Format("dsacstar", f"`{DSACSTAR_FIELDS}` per line (`%f`)", "world-to-camera (inverse of the estimate), w-first",
           "vislearn/dsacstar test.py (pose_log)",
           lambda p: read_columns(p, DSACSTAR_FIELDS, WORLD_TO_CAMERA), _table_sniffer(DSACSTAR_FIELDS, 1),
           _shape(10)),
    Format("colmap", "`images.txt` (`IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` + points line), `images.bin`"
           " or a model folder", "world-to-camera, w-first (centre -R^T t)",
           "colmap/colmap doc/format.rst (images.txt)",
           _read_colmap, _sniff_colmap, _shape(names=("images.txt",))),
    Format("kapture", f"`sensors/trajectories.txt` (`{KAPTURE_TRAJECTORY_FIELDS}`) + `records_camera.txt`"
           " (+ `rigs.txt`)", "world-to-device, w-first (as COLMAP)",
           "naver/kapture kapture_format.adoc, kapture/io/csv.py (trajectories_to_file),"
           " kapture/core/Trajectories.py (rigs_remove)",
           _read_kapture, _sniff_kapture, _shape(9, ",", names=("trajectories.txt",))),
    Format("7scenes", "folder of `frame-XXXXXX.pose.txt` 4x4 matrices (or a DSAC*/ACE `poses/` folder)",
           "camera-to-world",
           "7-Scenes dataset; vislearn/dsacstar README.md (Data Structure), datasets/setup_7scenes.py",
           _read_7scenes, _sniff_7scenes),
    Format("cambridge", "`dataset_*.txt`: 3 header lines, then `path X Y Z W P Q R`",
           "camera centre + world-to-camera rotation, w-first (VisualSFM)",
           "Cambridge Landmarks; vislearn/dsacstar datasets/setup_cambridge.py (t = -R c)",
           _read_cambridge, _sniff_cambridge, _shape(names=("dataset_train.txt", "dataset_test.txt"))),
    Format("kitti", "12 numbers per line: a row-major 3x4 matrix; frames named `000000`, `000001`, ...",
           "camera-to-world (left camera to first frame)",
           "KITTI odometry devkit readme; MichaelGrupp/evo evo/tools/file_interface.py (read_kitti_poses_file)",
           _read_kitti, _sniff_kitti, _shape(12)),
    Format("tum", f"`{TUM_FIELDS}` per line, `#` comments; frames named by the timestamp as written",
           "camera-to-world, w-last", "TUM RGB-D file formats; MichaelGrupp/evo evo/tools/file_interface.py"
           " (read_tum_trajectory_file)",
           _read_tum, _sniff_tum, _shape(8, numeric_name=True, names=(".tum",))),
)}
FORMAT_CHOICES = [AUTO, *FORMATS]


def candidates(path) -> list[str]:
    """Formats that fit the file or folder: those with a matching header line if any, else all that fit."""
    return _candidates(_probe(Path(path)))


def _candidates(probe: _Probe) -> list[str]:
    scores = {name: fmt.sniff(probe) for name, fmt in FORMATS.items()}
    best = max(scores.values())
    return [name for name, score in scores.items() if score == best and best > NO]


def _layouts(names: list[str]) -> str:
    return "; ".join(f"{n}: {FORMATS[n].layout}" for n in names)


def detect(path, option: str = "--format") -> str:
    """The one format that fits ``path``; an error naming the choices when none or several do.

    Where no format fits every line but the file's name or field count shows exactly one (see
    :func:`_shape`), that format is returned, so that reading it reports the precise line error.
    """
    return _detect(Path(path), option)[0]


def _detect(path: Path, option: str) -> tuple[str, str]:
    """``(format, how it was told)``, for :func:`detect` and the messages of :func:`read_table`."""
    probe = _probe(path)
    found = _candidates(probe)
    if len(found) == 1:
        return found[0], "detected"
    if found:
        raise TransCampError(f"{path}: the format is ambiguous, it could be {' or '.join(found)} "
                             f"({_layouts(found)}); pass {option} {found[0]} (or another)")
    shapes = {name: fmt.shape(probe) for name, fmt in FORMATS.items()}
    best = max(level for level, _ in shapes.values())
    shown = [name for name, (level, _) in shapes.items() if level == best > NO]
    if len(shown) == 1:
        return shown[0], f"detected by {shapes[shown[0]][1]}"
    what = f" (its first data line has {len(probe.rows[0])} fields)" if probe.rows else ""
    raise TransCampError(f"{path}: cannot tell the pose format{what}; pass {option} (one of {', '.join(FORMATS)})")


def _looks_like(path: Path, fmt: str, option: str) -> str:
    others = [c for c in candidates(path) if c != fmt]
    if not others:
        return ""
    return f"; it looks like {' or '.join(others)} ({_layouts(others)}): pass {option} {others[0]}"


def read_table(path, fmt: str = AUTO, option: str = "--format") -> tuple[PoseTable, str]:
    """Read ``path`` in format ``fmt`` (``auto``: :func:`detect`) as a camera-to-world table.

    Returns the table and the format read. ``option`` is the command-line option that chooses the
    format, named in messages. A file read in a format it does not look like gets a warning.
    """
    path = Path(path)
    if not path.exists():
        raise TransCampError(f"{path}: no such file or folder")
    detected = fmt == AUTO
    how = ""
    if detected:
        fmt, how = _detect(path, option)
    if fmt not in FORMATS:
        raise TransCampError(f"unknown {option} {fmt!r}: choose from {', '.join(FORMAT_CHOICES)}")
    try:
        table = FORMATS[fmt].read(path)
    except TransCampError as exc:
        hint = "" if detected else _looks_like(path, fmt, option)
        raise TransCampError(f"{fmt} ({how}): {exc}{hint}" if how else f"{fmt}: {exc}{hint}") from None
    if how.startswith("detected by"):
        table.warnings.append(f"{path}: read as {fmt}, {how} (its lines do not all fit any layout); "
                              f"pass {option} {fmt} to confirm")
    elif not detected and fmt not in candidates(path):
        hint = _looks_like(path, fmt, option)
        if hint:
            table.warnings.append(f"{path}: read as {fmt}{hint}")
    return table, fmt
