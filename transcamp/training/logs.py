"""Training logs: ``metrics.jsonl`` (one JSON object per row), mirrored to ``metrics.csv``, and
TensorBoard events when tensorboard is installed."""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

from transcamp.io import write_atomic_text
from transcamp.metrics import json_safe

CSV_COLUMNS = ("step", "epoch", "lr", "loss", "rel_rot", "rel_trans", "abs_rot", "abs_trans",
               *(f"{split}_{stat}" for split in ("val", "test") for stat in (
                   "median_translation_error", "median_rotation_error_deg", "mean_translation_error",
                   "mean_rotation_error_deg")), "seconds")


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
            write_atomic_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.rows))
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

        row = json_safe(row)
        self.rows.append(row)
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(re.sub(r"^(val|test)_", r"\1/", key), value, row["step"])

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

