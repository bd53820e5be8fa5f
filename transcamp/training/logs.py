"""Training logs: ``metrics.jsonl`` (one JSON object per row), mirrored to ``metrics.csv``, and
TensorBoard events when tensorboard is installed.

Each row is appended in one write that ends with its newline, so a row cut short (a kill, a full
disk) is the file's last line without one: a resume drops it with a warning. A damaged row before
it is an error naming the file and line (the run's history cannot be trusted past it).
"""

from __future__ import annotations

import csv
import io
import json
import re
import sys
from pathlib import Path

from transcamp.errors import TransCampError
from transcamp.io import write_atomic_text
from transcamp.metrics import json_safe

CSV_COLUMNS = ("step", "epoch", "lr", "loss", "rel_rot", "rel_trans", "abs_rot", "abs_trans",
               *(f"{split}_{stat}" for split in ("val", "test") for stat in (
                   "median_translation_error", "median_rotation_error_deg", "mean_translation_error",
                   "mean_rotation_error_deg")), "seconds")


def read_rows(path: Path) -> list[dict]:
    """The rows of a ``metrics.jsonl``; a last row cut short is dropped with a warning on stderr, any
    other row that is not a JSON object is a :class:`TransCampError` naming its line."""
    lines = path.read_bytes().decode("utf-8", "replace").split("\n")
    tail = lines.pop()  # what follows the last newline: nothing, unless the last row was cut short
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not isinstance(row, dict):
            raise TransCampError(f"{path}, line {number}: not a metrics row (a damaged file?): {line[:60]!r}; "
                                 "delete that line (or the rows from it on), then resume")
        rows.append(row)
    if tail.strip():
        print(f"transcamp train: warning: {path}: dropped its last row, cut short (the run was stopped while writing "
              f"it): {tail[:60]!r}", file=sys.stderr)
    return rows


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
            self.rows = [r for r in read_rows(self.jsonl) if r.get("step", 0) <= resume_step]
            write_atomic_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.rows))
        else:
            write_atomic_text(self.jsonl, "")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step)
        except Exception:
            self.tb = None

    def add(self, row: dict) -> None:
        if not self.enabled:
            return

        row = json_safe(row)
        self.rows.append(row)
        try:
            with open(self.jsonl, "ab") as f:  # (one write of the whole row: a cut row has no newline)
                f.write((json.dumps(row) + "\n").encode("utf-8"))
        except OSError as exc:
            exc.filename = exc.filename or str(self.jsonl)
            raise
        if self.tb is not None:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(re.sub(r"^(val|test)_", r"\1/", key), value, row["step"])

    def flush(self) -> None:
        if not self.enabled:
            return
        buffer = io.StringIO(newline="")
        writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: row.get(k, "") for k in CSV_COLUMNS})
        write_atomic_text(self.csv, buffer.getvalue())
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        self.flush()
        if self.tb is not None:
            self.tb.close()

