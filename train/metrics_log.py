"""Training metrics to stdout, `metrics.csv`, `metrics.jsonl` and TensorBoard event files."""

from __future__ import annotations

import csv
import json
import math
import pathlib
from collections.abc import Mapping

import numpy as np

from train.workdir import METRICS_CSV, METRICS_JSONL


class MetricLog:
    """Appends one row per `write(step, metrics)` to the run's CSV and JSONL logs and to
    TensorBoard (`<workdir>/tensorboard`); a resumed run appends to the same files.

    The CSV's columns are the union of the keys written so far: a row with a new key (the
    first validation row, `val/*`) rewrites the file with that column added, earlier rows
    leaving it empty. So `metrics.csv` holds the training loss and the validation metrics
    over steps (the learning curve, `eval.curves`).
    """

    def __init__(self, workdir: str | pathlib.Path, *, tensorboard: bool = True) -> None:
        self.directory = pathlib.Path(workdir)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.directory / METRICS_CSV
        self.jsonl_path = self.directory / METRICS_JSONL
        self._columns: list[str] | None = None
        if self.csv_path.is_file() and self.csv_path.stat().st_size:
            with open(self.csv_path, newline="") as handle:
                self._columns = next(csv.reader(handle))
        self._writer = None
        if tensorboard:
            # Asked for only: tensorboardX is ~16 s of import (-X importtime, load ~7).
            from tensorboardX import SummaryWriter

            self._writer = SummaryWriter(str(self.directory / "tensorboard"))

    def drop_after(self, step: int) -> None:
        """Forget CSV / JSONL rows later than `step`: a run resumed from the checkpoint of
        `step` logs those steps again, and each step should appear once."""
        if self.jsonl_path.is_file():
            kept = [row for row in read_jsonl(self.jsonl_path) if row["step"] <= step]
            self.jsonl_path.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in kept))
        if self.csv_path.is_file() and self._columns is not None:
            with open(self.csv_path, newline="") as handle:
                rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= step]
            with open(self.csv_path, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=self._columns)
                writer.writeheader()
                writer.writerows(rows)

    def write(self, step: int, metrics: Mapping[str, float]) -> dict[str, float]:
        """Log scalar `metrics` at `step`; returns the row written."""
        row = {"step": int(step), **{k: float(np.asarray(v)) for k, v in metrics.items()}}
        with open(self.jsonl_path, "a") as handle:
            handle.write(json.dumps(row, sort_keys=True) + "\n")
        new_file = self._columns is None
        if new_file:
            self._columns = list(row)
        elif set(row) - set(self._columns):
            self._add_columns([k for k in row if k not in self._columns])
        with open(self.csv_path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self._columns, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writer.writerow(row)
        if self._writer is not None:
            for name, value in row.items():
                if name != "step" and math.isfinite(value):
                    self._writer.add_scalar(name, value, global_step=int(step))
            self._writer.flush()
        return row

    def _add_columns(self, names: list[str]) -> None:
        """Rewrite the CSV with `names` appended to its columns (empty in earlier rows)."""
        with open(self.csv_path, newline="") as handle:
            rows = list(csv.DictReader(handle))
        self._columns = [*self._columns, *names]
        with open(self.csv_path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self._columns)
            writer.writeheader()
            writer.writerows(rows)

    def close(self) -> None:
        """Flush and close the TensorBoard writer."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_jsonl(path: str | pathlib.Path) -> list[dict[str, float]]:
    """The rows of a `metrics.jsonl` log."""
    with open(path) as handle:
        return [json.loads(line) for line in handle if line.strip()]


def format_row(row: Mapping[str, float]) -> str:
    """One stdout line: `step 120 | loss 0.4312 | ade 1.204 ...`."""
    parts = [f"step {int(row['step'])}"]
    parts += [f"{k} {v:.4g}" for k, v in row.items() if k != "step"]
    return " | ".join(parts)
