"""Evaluation records cached on disk, shared by `eval.demo` and `eval/epdms.py --cache`.

One entry per (planner label, seed, split name, condition name), each a folder in the
project's one folder format (`folders.write_array_folder`: written beside its target and
renamed into place, so an entry is either whole or absent):

    <name>/manifest.json   format, version, `key` (what it was computed from:
                           `<split key>/<run key>`, the split's `scenes.split.split_key`
                           and the run's `train.workdir.run_key`, or `reference` for
                           PDM-Closed and the human log), `record` (the `report.Evaluation`)
                           and every file's bytes, sha256, shape and dtype
    <name>/plans.npy       float32 [T, 8, 3] nominal plans (nominal entries only)
    <name>/scores.npy      float64 [T] per-token EPDMS, NaN where invalid (nominal only)

An entry is used only while its key matches: a regenerated split or a retrained
checkpoint is evaluated again, and so is an entry that fails its checks (it is rewritten).
Entries of the earlier flat layout (`<name>.json`, `.key`, `.plans.npy`, `.scores.npy`)
are converted on first read when their record was written after their key (a write that
was cut short is not), and their flat files removed.
"""

from __future__ import annotations

import glob
import json
import os
import pathlib
from collections.abc import Sequence

import numpy as np

from eval.report import Evaluation, safe_name
from eval.scoring import TokenScore
from folders import read_array_folder, write_array_folder
from scenes.split import split_key
from train.workdir import run_key

REFERENCE = "reference"


def entry_key(split_dir: str | os.PathLike, workdir: str | os.PathLike | None = None) -> str:
    """`<split key>/<run key>` of an evaluation of the run in `workdir` (None: a reference
    row, PDM-Closed or the human log) on the split in `split_dir`."""
    return f"{split_key(split_dir)}/{REFERENCE if workdir is None else run_key(workdir)}"


def scores_of(rows: Sequence[TokenScore]) -> np.ndarray:
    """Per-token EPDMS float64 [T] of scorer rows, NaN where a row is invalid."""
    return np.array([r.score if r.valid else np.nan for r in rows], dtype=np.float64)


FORMAT = "prioreye-evaluation"
FORMAT_VERSION = 1
# The earlier flat layout's files of one entry, by suffix.
FLAT_FILES = ("key", "json", "plans.npy", "scores.npy")


class EvaluationCache:
    """The folder of cached evaluation records (created on the first `put`)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = pathlib.Path(directory)

    def _folder(self, label: str, seed: int, split: str, condition: str) -> pathlib.Path:
        name = "__".join(safe_name(str(p)) for p in (label, seed, split, condition))
        return self.directory / name

    def _read(self, folder: pathlib.Path) -> tuple[dict, dict[str, np.ndarray]] | None:
        """(manifest, arrays) of an entry, None when there is none or it fails its checks."""
        if not folder.is_dir():
            _convert_flat(folder)
        try:
            return read_array_folder(folder, kind=FORMAT, version=FORMAT_VERSION)
        except ValueError:  # absent, cut short or damaged: evaluated (and written) again
            return None

    def get(self, label: str, seed: int, split: str, condition: str, key: str) -> Evaluation | None:
        """The cached record when there is one computed from `key`, else None."""
        found = self._read(self._folder(label, seed, split, condition))
        if found is None or found[0].get("key") != key:
            return None
        record = Evaluation.from_json(found[0]["record"])
        return record if record.units else None  # written before per-unit scores were kept

    def put(
        self,
        record: Evaluation,
        key: str,
        rows: Sequence[TokenScore],
        plans: np.ndarray | None = None,
    ) -> None:
        """Store `record` under `key`; with `plans` (nominal runs) also the plans and the
        per-token scores of `rows`. The entry replaces an earlier one atomically."""
        folder = self._folder(record.planner, record.seed, record.split, record.condition)
        arrays = {}
        if plans is not None:
            arrays = {"plans": np.asarray(plans, np.float32), "scores": scores_of(rows)}
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "key": key,
            "record": record.to_json(),
        }
        write_array_folder(folder, arrays, manifest)

    def plans_and_scores(
        self, label: str, seed: int, split: str, key: str, condition: str = "nominal"
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(plans float32 [T, 8, 3], scores float64 [T]) of a cached nominal entry computed
        from `key`, or None."""
        found = self._read(self._folder(label, seed, split, condition))
        if found is None or found[0].get("key") != key:
            return None
        arrays = found[1]
        if "plans" not in arrays or "scores" not in arrays:
            return None
        return np.asarray(arrays["plans"]), np.asarray(arrays["scores"])

    def saved_plans(
        self, label: str, split_dir: str | os.PathLike, split: str
    ) -> dict[int, np.ndarray]:
        """Nominal plans float32 [T, 8, 3] of planner `label` by training seed, from every
        entry on split `split` computed from the split in `split_dir` as it is now (its
        key's split part); entries of another version of the split are left out."""
        current = split_key(split_dir) + "/"
        prefix, suffix = f"{safe_name(label)}__", f"__{safe_name(split)}__nominal"
        names = {
            path.name.removesuffix(".key") if path.suffix == ".key" else path.name
            for path in self.directory.glob(f"{glob.escape(prefix)}*{glob.escape(suffix)}*")
        }
        out = {}
        for name in sorted(names):
            seed_text = name[len(prefix) : -len(suffix)] if name.endswith(suffix) else ""
            if not seed_text.isdigit():
                continue
            found = self._read(self.directory / name)
            if found is None or not str(found[0].get("key", "")).startswith(current):
                continue
            if "plans" in found[1]:
                out[int(seed_text)] = np.asarray(found[1]["plans"])
        return out


def _convert_flat(folder: pathlib.Path) -> None:
    """An entry of the earlier flat layout beside `folder` rewritten as a folder entry, when
    its record was written after its key; its flat files removed either way."""
    flat = {kind: folder.with_name(f"{folder.name}.{kind}") for kind in FLAT_FILES}
    stamp, record = flat["key"], flat["json"]
    if not stamp.is_file():
        return
    try:
        if record.is_file() and record.stat().st_mtime_ns >= stamp.stat().st_mtime_ns:
            arrays = {}
            if flat["plans.npy"].is_file() and flat["scores.npy"].is_file():
                arrays = {
                    "plans": np.load(flat["plans.npy"], allow_pickle=False),
                    "scores": np.load(flat["scores.npy"], allow_pickle=False),
                }
            manifest = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "key": stamp.read_text(),
                "record": json.loads(record.read_text()),
            }
            write_array_folder(folder, arrays, manifest)
    except (OSError, ValueError):
        pass  # unreadable: left to be evaluated again
    for path in flat.values():
        path.unlink(missing_ok=True)
