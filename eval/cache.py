"""Evaluation records cached on disk, shared by `eval.demo` and `eval/epdms.py --cache`.

One entry per (planner label, seed, split name, condition name), in one folder:

    <name>.json         the `report.Evaluation` record
    <name>.key          what it was computed from: `<split key>/<run key>` (the split's
                        `scenes.dataset.split_key`, the run's `train.workdir.run_key`, or
                        `reference` for PDM-Closed and the human log)
    <name>.plans.npy    float32 [T, 8, 3] nominal plans (nominal entries only)
    <name>.scores.npy   float64 [T] per-token EPDMS, NaN where invalid (nominal entries only)

An entry is used only while its key matches: a regenerated split or a retrained
checkpoint is evaluated again.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Sequence

import numpy as np

from eval.report import Evaluation, safe_name
from eval.scoring import TokenScore
from scenes.dataset import split_key
from train.workdir import run_key

REFERENCE = "reference"


def entry_key(split_dir: str | os.PathLike, workdir: str | os.PathLike | None = None) -> str:
    """`<split key>/<run key>` of an evaluation of the run in `workdir` (None: a reference
    row, PDM-Closed or the human log) on the split in `split_dir`."""
    return f"{split_key(split_dir)}/{REFERENCE if workdir is None else run_key(workdir)}"


def scores_of(rows: Sequence[TokenScore]) -> np.ndarray:
    """Per-token EPDMS float64 [T] of scorer rows, NaN where a row is invalid."""
    return np.array([r.score if r.valid else np.nan for r in rows], dtype=np.float64)


class EvaluationCache:
    """The folder of cached evaluation records (created on the first `put`)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = pathlib.Path(directory)

    def _base(self, label: str, seed: int, split: str, condition: str) -> pathlib.Path:
        name = "__".join(safe_name(str(p)) for p in (label, seed, split, condition))
        return self.directory / name

    def get(self, label: str, seed: int, split: str, condition: str, key: str) -> Evaluation | None:
        """The cached record when there is one computed from `key`, else None."""
        base = self._base(label, seed, split, condition)
        path, stamp = base.with_name(base.name + ".json"), base.with_name(base.name + ".key")
        if not (path.is_file() and stamp.is_file()) or stamp.read_text() != key:
            return None
        record = Evaluation.from_json(json.loads(path.read_text()))
        return record if record.units else None  # written before per-unit scores were kept

    def put(
        self,
        record: Evaluation,
        key: str,
        rows: Sequence[TokenScore],
        plans: np.ndarray | None = None,
    ) -> None:
        """Store `record` under `key`; with `plans` (nominal runs) also the plans and the
        per-token scores of `rows`. The record is written last, so an entry cut short is
        never read back."""
        self.directory.mkdir(parents=True, exist_ok=True)
        base = self._base(record.planner, record.seed, record.split, record.condition)
        base.with_name(base.name + ".key").write_text(key)
        if plans is not None:
            np.save(
                base.with_name(base.name + ".plans.npy"),
                np.asarray(plans, np.float32),
                allow_pickle=False,
            )
            np.save(base.with_name(base.name + ".scores.npy"), scores_of(rows), allow_pickle=False)
        base.with_name(base.name + ".json").write_text(json.dumps(record.to_json(), indent=1))

    def plans_and_scores(
        self, label: str, seed: int, split: str, condition: str = "nominal"
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(plans float32 [T, 8, 3], scores float64 [T]) of a cached nominal entry, or None."""
        base = self._base(label, seed, split, condition)
        files = [base.with_name(f"{base.name}.{kind}.npy") for kind in ("plans", "scores")]
        if not all(f.is_file() for f in files):
            return None
        plans, scores = (np.load(f, allow_pickle=False) for f in files)
        return plans, scores

    def saved_plans(
        self, label: str, split_dir: str | os.PathLike, split: str
    ) -> dict[int, np.ndarray]:
        """Nominal plans float32 [T, 8, 3] of planner `label` by training seed, from every
        entry on split `split` computed from the split in `split_dir` as it is now (its
        key's split part); entries of another version of the split are left out."""
        current = split_key(split_dir) + "/"
        out = {}
        pattern = f"{safe_name(label)}__*__{safe_name(split)}__nominal.key"
        for stamp in sorted(self.directory.glob(pattern)):
            seed_text = stamp.name[len(safe_name(label)) + 2 :].split("__")[0]
            if not seed_text.isdigit() or not stamp.read_text().startswith(current):
                continue
            found = self.plans_and_scores(label, int(seed_text), split)
            if found is not None:
                out[int(seed_text)] = found[0]
        return out
