"""Poses files: ``name tx ty tz qw qx qy qz`` per line (camera-to-world, w-first), ``#`` comments.

A poses file that ``localize`` or ``eval`` wrote carries each pose's confidence as a trailing comment,
``... qz  # inliers=I matches=M ratio=R path=P ok=0|1`` (:class:`Confidence`): the 8 columns stay
readable by any reader that skips ``#`` comments, and :func:`read_poses` reads it back.

Also reads the pose-only CSV tables of ``shared/data/poses_only`` (``read_pose_csv``), and any
whitespace table of one pose per line whose columns are named (:func:`read_columns`, which the
peer formats of :mod:`transcamp.formats` use). :class:`TableBuilder` turns the values of every
reader into a camera-to-world table, whatever the file's convention. Every problem in a file
raises :class:`~transcamp.errors.TransCampError` naming the file and the line, so that a user can
fix it; quaternions a little off unit length (rounded files) are normalised and reported instead,
because rejecting them would refuse real-world data.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from transcamp.errors import TransCampError
from transcamp.io import OutputKind, write_atomic_text
from transcamp.poses import quat_canonical, quat_inverse, quat_normalize, quat_to_matrix

UNIT_TOLERANCE = 1e-3
"""Quaternions whose norm differs from 1 by more than this are reported as normalised."""

ZERO_NORM = 1e-8
"""Quaternions with a smaller norm are rejected: they define no rotation."""

POSE_FIELDS = "name tx ty tz qw qx qy qz"
BOM = "\ufeff"
POSES_FILE = OutputKind("a poses file", marker=f"# {POSE_FIELDS}")
"""What ``localize`` and ``convert`` may replace (``io.check_output``): a file :func:`write_poses` wrote."""

# How a file stores a pose; TableBuilder converts each to camera-to-world.
CAMERA_TO_WORLD = "camera-to-world"
WORLD_TO_CAMERA = "world-to-camera"  # q and t of x_cam = R x_world + t (COLMAP, hloc, ACE, kapture)
CENTRE_AND_WORLD_TO_CAMERA = "camera centre, world-to-camera rotation"  # VisualSFM / Cambridge
CONVENTIONS = (CAMERA_TO_WORLD, WORLD_TO_CAMERA, CENTRE_AND_WORLD_TO_CAMERA)
_T_COLUMNS = ("tx", "ty", "tz")
_Q_COLUMNS = ("qw", "qx", "qy", "qz")
CSV_COLUMNS = ("scene", "split", "seq", "img_path", "t1", "t2", "t3", "q1", "q2", "q3", "q4")
_MAX_LISTED = 10
CONFIDENCE_KEYS = ("inliers", "matches", "ratio", "path", "ok")
CONFIDENCE_HEADER = ("after each pose: inliers=I matches=M ratio=R path=P ok=0|1 (its confidence; '-': none; "
                     "ok=0: not to be trusted)")


@dataclass
class Confidence:
    """Per-frame confidence of poses (``confidence.assess`` computes it, ``confidence.passes`` its flag).

    ``inliers [M]``: the refinement's PnP inliers where it posed the frame, else the frame's verified
    matches with the other frames of its window; ``matches [M]``: its 2D-3D matches (-1: not refined);
    ``ratio [M]``: inliers / matches (nan: not refined); ``paths``: the refinement path (``network``:
    no refinement); ``ok [M]``: the pose is trusted.
    """

    inliers: np.ndarray
    matches: np.ndarray
    ratio: np.ndarray
    paths: list[str]
    ok: np.ndarray

    def __len__(self) -> int:
        return len(self.paths)

    def select(self, rows) -> "Confidence":
        rows = np.arange(len(self))[np.asarray(rows)] if len(self) else np.zeros(0, dtype=int)
        return Confidence(self.inliers[rows], self.matches[rows], self.ratio[rows], [self.paths[i] for i in rows],
                          self.ok[rows])

    def fields(self, i: int) -> dict:
        """Row ``i`` as plain values (``matches`` None, ``ratio`` None where not refined)."""
        m, r = int(self.matches[i]), float(self.ratio[i])
        return {"inliers": int(self.inliers[i]), "matches": None if m < 0 else m,
                "ratio": None if math.isnan(r) else r, "path": self.paths[i], "ok": bool(self.ok[i])}

    def comment(self, i: int) -> str:
        """Row ``i`` as the trailing comment of a poses file (without the ``#``)."""
        f = self.fields(i)
        ratio = "-" if f["ratio"] is None else f"{f['ratio']:.4g}"
        return (f"inliers={f['inliers']} matches={'-' if f['matches'] is None else f['matches']} ratio={ratio} "
                f"path={f['path']} ok={int(f['ok'])}")

    @classmethod
    def of_fields(cls, rows: list[dict]) -> "Confidence":
        """From :meth:`fields` rows."""
        return cls(np.array([r["inliers"] for r in rows], np.int64),
                   np.array([-1 if r["matches"] is None else r["matches"] for r in rows], np.int64),
                   np.array([np.nan if r["ratio"] is None else r["ratio"] for r in rows], np.float64),
                   [r["path"] for r in rows], np.array([r["ok"] for r in rows], bool))


def parse_confidence(text: str, where: str) -> dict | None:
    """A trailing comment's confidence (:meth:`Confidence.fields`), None where it holds none; ``where``
    (``FILE:LINE``) names a malformed one."""
    found = dict(tok.split("=", 1) for tok in text.split() if "=" in tok)
    if not set(CONFIDENCE_KEYS) <= set(found):
        return None
    try:
        inliers, ok = int(found["inliers"]), int(found["ok"])
        matches = None if found["matches"] == "-" else int(found["matches"])
        ratio = None if found["ratio"] == "-" else float(found["ratio"])
        ratio = inliers / matches if matches else ratio  # (exact: the file rounds it)
    except ValueError:
        raise TransCampError(f"{where}: malformed confidence {text.strip()!r}: expected integers inliers and matches, "
                             "a number ratio ('-' for none) and ok=0 or 1") from None
    if ok not in (0, 1) or inliers < 0:
        raise TransCampError(f"{where}: malformed confidence {text.strip()!r}: ok must be 0 or 1, inliers >= 0")
    return {"inliers": inliers, "matches": matches, "ratio": ratio, "path": found["path"], "ok": bool(ok)}


@dataclass
class PoseTable:
    """Poses of named frames, in file order.

    ``q [M,4]`` is unit, w-first with ``w >= 0``; ``t [M,3]``. ``lines`` holds the 1-based source
    line of each row (for messages), ``normalized_lines`` the lines whose quaternion was not unit,
    ``extra`` any further per-row columns (the CSV's scene, split, seq), ``confidence`` each pose's
    (:class:`Confidence`) where the file carries it.
    """

    names: list[str]
    q: np.ndarray
    t: np.ndarray
    source: str = ""
    lines: list[int] = field(default_factory=list)
    normalized_lines: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    extra: dict[str, list[str]] = field(default_factory=dict)
    confidence: Confidence | None = None

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_normalized(self) -> int:
        return len(self.normalized_lines)

    def index(self) -> dict[str, int]:
        """Row of each name."""
        return {n: i for i, n in enumerate(self.names)}

    def select(self, rows) -> "PoseTable":
        """The table restricted to ``rows`` (indices or a boolean mask), warnings kept."""
        rows = np.arange(len(self))[np.asarray(rows)] if len(self) else np.zeros(0, dtype=int)
        return PoseTable(
            names=[self.names[i] for i in rows],
            q=self.q[rows],
            t=self.t[rows],
            source=self.source,
            lines=[self.lines[i] for i in rows] if self.lines else [],
            normalized_lines=list(self.normalized_lines),
            warnings=list(self.warnings),
            extra={k: [v[i] for i in rows] for k, v in self.extra.items()},
            confidence=None if self.confidence is None else self.confidence.select(rows),
        )


class TableBuilder:
    """Validates rows one by one and assembles a camera-to-world PoseTable; shared by all readers.

    ``convention`` (one of :data:`CONVENTIONS`) says how the added values are stored; validation
    (finite values, non-zero quaternions, unit norm report, unique names) sees them as written.
    A name given twice is an error, unless ``repeat_key`` is given: then rows whose
    ``repeat_key(name)`` was seen before are left out, keeping the first, with a warning naming both
    lines (TUM: a repeated timestamp). ``repeat_key`` raises ``ValueError`` for a name it refuses.
    """

    def __init__(self, path: Path, convention: str = CAMERA_TO_WORLD,
                 repeat_key: Callable[[str], object] | None = None):
        if convention not in CONVENTIONS:
            raise ValueError(f"unknown pose convention {convention!r}")
        self.path = path
        self.convention = convention
        self.repeat_key = repeat_key
        self.names: list[str] = []
        self.values: list[list[float]] = []
        self.lines: list[int] = []
        self.first_line: dict[str, int] = {}
        self.first_row: dict[object, int] = {}
        self.repeats: list[tuple[int, int, bool]] = []  # (line, first line, same values)
        self.normalized: list[tuple[int, float]] = []

    def error(self, line: int, message: str) -> TransCampError:
        return TransCampError(f"{self.path}:{line}: {message}")

    def add(self, line: int, name: str, fields: list[str], labels: list[str]) -> None:
        """Add a row from 3 translation + 4 quaternion (w-first) text fields."""
        values = []
        for text, label in zip(fields, labels):
            try:
                v = float(text)
            except ValueError:
                raise self.error(line, f"{label} is not a number: {text!r}") from None
            if not math.isfinite(v):
                raise self.error(line, f"{label} is not finite: {text!r}")
            values.append(v)
        self.add_values(line, name, values[:3], values[3:])

    def add_values(self, line: int, name: str, t, q) -> None:
        """Add a row from numbers: translation ``t`` (3) and w-first quaternion ``q`` (4).

        ``line`` is the source line for messages (0 where a pose has none: one file per frame).
        """
        values = [float(v) for v in (*t, *q)]
        if not all(math.isfinite(v) for v in values):
            raise self.error(line, f"pose is not finite ({' '.join(map(repr, values))})")
        norm = math.sqrt(sum(v * v for v in values[3:]))
        if norm < ZERO_NORM:
            raise self.error(line, f"quaternion has zero norm ({' '.join(f'{v:g}' for v in values[3:])})")
        if self.repeat_key is not None:
            try:
                key = self.repeat_key(name)
            except ValueError as exc:
                raise self.error(line, str(exc)) from None
            if key in self.first_row:
                row = self.first_row[key]
                self.repeats.append((line, self.lines[row], self.values[row] == values))
                return
            self.first_row[key] = len(self.names)
        elif name in self.first_line:
            raise self.error(line, f"duplicate name {name!r} (first on line {self.first_line[name]})")
        if abs(norm - 1.0) > UNIT_TOLERANCE:
            self.normalized.append((line, norm))
        self.first_line[name] = line
        self.names.append(name)
        self.values.append(values)
        self.lines.append(line)

    def build(self, extra: dict[str, list[str]] | None = None) -> PoseTable:
        if not self.names:
            raise TransCampError(f"{self.path}: no poses in file")
        arr = np.asarray(self.values, dtype=np.float64)
        q, t = quat_normalize(arr[:, 3:]), arr[:, :3].copy()
        if self.convention == WORLD_TO_CAMERA:  # centre = -R^T t
            t = -np.einsum("nji,nj->ni", quat_to_matrix(q), t)
        if self.convention != CAMERA_TO_WORLD:
            q = quat_inverse(q)
        q = quat_canonical(q)
        warnings = []
        if self.normalized:
            listed = ", ".join(f"{ln} (|q|={n:.4g})" for ln, n in self.normalized[:_MAX_LISTED])
            unlisted = len(self.normalized) - _MAX_LISTED
            more = f" and {unlisted} more" if unlisted > 0 else ""
            warnings.append(f"{self.path}: normalised {len(self.normalized)} non-unit quaternion(s) "
                            f"on line(s) {listed}{more}")
        if self.repeats:
            listed = ", ".join(f"{ln} repeats {first} ({'the same pose' if same else 'another pose'})"
                               for ln, first, same in self.repeats[:_MAX_LISTED])
            unlisted = len(self.repeats) - _MAX_LISTED
            more = f" and {unlisted} more" if unlisted > 0 else ""
            warnings.append(f"{self.path}: kept the first row of {len(self.repeats)} repeated frame(s), line "
                            f"{listed}{more}")
        return PoseTable(names=self.names, q=q, t=t, source=str(self.path),
                         lines=self.lines, normalized_lines=[ln for ln, _ in self.normalized],
                         warnings=warnings, extra=extra or {})


def read_text(path) -> tuple[Path, str]:
    """``(path, text)`` of a UTF-8 text file, a leading byte-order mark removed.

    Editors on Windows write the mark; kept, it would become part of the first frame's name.
    """
    path = Path(path)
    if not path.exists():
        raise TransCampError(f"{path}: no such file")
    if not path.is_file():
        raise TransCampError(f"{path}: not a file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise TransCampError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    return path, text.removeprefix(BOM)


def read_columns(path, fields: str, convention: str = CAMERA_TO_WORLD,
                 repeat_key: Callable[[str], object] | None = None,
                 comments: dict[int, str] | None = None) -> PoseTable:
    """Read a whitespace table of one pose per line whose columns ``fields`` names.

    The first column is the frame name; ``tx ty tz`` and ``qw qx qy qz`` may stand in any order
    (``"timestamp tx ty tz qx qy qz qw"`` reads a w-last file); other named columns must be
    present and are ignored. Blank lines and ``#`` comments (whole line, or from a ``#`` token
    to the end) are skipped; ``comments``, where given, receives each pose line's trailing comment by line.
    ``repeat_key``: see :class:`TableBuilder`.
    """
    columns = fields.split()
    t_cols = [columns.index(c) for c in _T_COLUMNS]
    q_cols = [columns.index(c) for c in _Q_COLUMNS]
    path, text = read_text(path)
    builder = TableBuilder(path, convention, repeat_key)
    labels = list(_T_COLUMNS + _Q_COLUMNS)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        for k, tok in enumerate(tokens):
            if tok.startswith("#"):
                if k and comments is not None:
                    comments[lineno] = " ".join(tokens[k:])[1:]
                tokens = tokens[:k]
                break
        if not tokens:
            continue
        if len(tokens) != len(columns):
            raise builder.error(lineno, f"expected {len(columns)} fields `{fields}`, got {len(tokens)}")
        builder.add(lineno, tokens[0], [tokens[i] for i in t_cols + q_cols], labels)
    return builder.build()


def read_poses(path) -> PoseTable:
    """Read a poses file ``name tx ty tz qw qx qy qz`` (camera-to-world, w-first).

    Blank lines and ``#`` comments (whole line, or from a ``#`` token to the end) are ignored; a
    trailing confidence comment (module doc) on every pose line gives the table its ``confidence``
    (on some lines only: an error naming the first line without one).
    """
    comments: dict[int, str] = {}
    table = read_columns(path, POSE_FIELDS, comments=comments)
    found = {ln: parse_confidence(comments[ln], f"{table.source}:{ln}") for ln in table.lines if ln in comments}
    found = {ln: f for ln, f in found.items() if f is not None}
    if found:
        missing = [ln for ln in table.lines if ln not in found]
        if missing:
            raise TransCampError(f"{table.source}:{missing[0]}: no confidence comment, while line {min(found)} has one "
                                 "(give every pose its '# inliers=... ok=...' or none)")
        table.confidence = Confidence.of_fields([found[ln] for ln in table.lines])
    return table


def _format_float(v: float) -> str:
    return repr(float(v))


def write_poses(path, names, q, t, comment: str | None = None, confidence: Confidence | None = None) -> Path:
    """Write a poses file atomically; quaternions are stored unit with ``w >= 0``.

    ``comment`` (may span lines) is written first as ``#`` lines; ``confidence`` (one per pose) after
    each pose as a trailing comment (module doc). Values use Python's shortest round-trip float
    representation, so reading the file back gives the same numbers.
    """
    path = Path(path)
    names = [str(n) for n in names]
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4) if len(names) else np.zeros((0, 4))
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3) if len(names) else np.zeros((0, 3))
    if len(q) != len(names) or len(t) != len(names):
        raise TransCampError(f"{path}: {len(names)} names but {len(q)} quaternions and {len(t)} translations")
    if confidence is not None and len(confidence) != len(names):
        raise TransCampError(f"{path}: {len(names)} names but {len(confidence)} confidences")
    for n in names:
        if not n or any(c.isspace() for c in n) or n.startswith("#"):
            raise TransCampError(f"{path}: frame name {n!r} cannot be written (empty, whitespace or '#')")
    if not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise TransCampError(f"{path}: refusing to write non-finite poses")
    if len(q) and (np.linalg.norm(q, axis=1) < ZERO_NORM).any():
        raise TransCampError(f"{path}: refusing to write a zero-norm quaternion")
    q = quat_canonical(quat_normalize(q)) if len(q) else q
    out = []
    if comment:
        out += [f"# {ln}".rstrip() for ln in comment.splitlines()]
    out.append(f"# {POSE_FIELDS}  (camera-to-world, quaternion w-first)")
    if confidence is not None:
        out.append(f"# {CONFIDENCE_HEADER}")
    for i, (n, qi, ti) in enumerate(zip(names, q, t)):
        line = " ".join([n] + [_format_float(v) for v in (*ti, *qi)])
        out.append(line if confidence is None else f"{line}  # {confidence.comment(i)}")
    return write_atomic_text(path, "\n".join(out) + "\n")


def read_pose_csv(path) -> PoseTable:
    """Read a pose-only CSV ``scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4`` (``q1`` is w).

    Names are ``img_path``; ``extra`` holds ``scene``, ``split`` and ``seq``. The values keep the
    convention of their source, unconverted: for 7Scenes camera-to-world (from ``pose.txt``);
    for Cambridge Landmarks as in ``dataset_*.txt`` (VisualSFM): ``t`` the camera centre and
    ``q`` the **world-to-camera** rotation - use :func:`cambridge_to_camera_to_world`. The only
    changes are those that keep the rotation: unit norm (reported) and the sign ``w >= 0``.
    """
    path, text = read_text(path)
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None:
        raise TransCampError(f"{path}: empty file")
    header = [h.strip() for h in header]
    if tuple(header) != CSV_COLUMNS:
        raise TransCampError(f"{path}:1: expected header {','.join(CSV_COLUMNS)}, got {','.join(header)}")
    builder = TableBuilder(path)
    extra: dict[str, list[str]] = {"scene": [], "split": [], "seq": []}
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(CSV_COLUMNS):
            raise builder.error(lineno, f"expected {len(CSV_COLUMNS)} comma-separated fields, got {len(row)}")
        row = [c.strip() for c in row]
        if not row[3]:
            raise builder.error(lineno, "empty img_path")
        builder.add(lineno, row[3], row[4:], list(CSV_COLUMNS[4:]))
        for k, v in zip(("scene", "split", "seq"), row[:3]):
            extra[k].append(v)
    return builder.build(extra)


def cambridge_to_camera_to_world(table: PoseTable) -> PoseTable:
    """Cambridge / VisualSFM values (camera centre, world-to-camera q) -> camera-to-world.

    The centre is already the camera-to-world translation; only the rotation is inverted.
    """
    out = table.select(np.arange(len(table)))
    out.q = quat_canonical(quat_inverse(table.q))
    return out
