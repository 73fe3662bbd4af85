"""The scoring planner's EPDMS targets: every vocabulary entry scored on every training token.

GTRS learns, for each entry of its vocabulary, the sub-scores the PDM scorer gives it on
the token (NC, DAC, DDC, TLC, EP, TTC, LK, ...). Ours come from our own scorer
(`eval.scoring`): each entry is scored as a plan of the token against the token's
PDM-Closed reference and human log, prepared once per token. EC needs the plan of 0.5 s
earlier and is left out (no entry has one). The targets are the unfiltered agent
sub-scores (`TokenScore.agent`): what the entry does, before the human filter of the
evaluation.

That is V x T scorings, computed once per (split, vocabulary, scorer) and cached on disk
as `manifest.json` + `scores.npy` [T, V, M] float32 + `valid.npy` [T] bool (sha256 in
the manifest), in a folder named by that key; a computation stopped half-way resumes from
its finished chunks. `score_vocabulary` is the one call into the scorer.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import shutil
from typing import Any

import numpy as np
from tqdm import tqdm

from folders import MANIFEST, manifest_sha256, read_array_folder, write_array_folder, writer_lock
from train.planners.vocabulary import vocabulary_digest

FORMAT = "prioreye-vocabulary-targets"
FORMAT_VERSION = 1
# The sub-scores learned per entry, in the order of the last axis of the targets
# (`eval.scoring.METRIC_NAMES` without EC).
METRICS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")
# Tokens per resumable chunk of the computation.
CHUNK_TOKENS = 16


@dataclasses.dataclass(frozen=True, eq=False)
class VocabularyTargets:
    """Cached targets of one split and vocabulary.

    scores: float32 [T, V, M] (memory-mapped), sub-score `METRICS[m]` of entry v on token t.
    valid: bool [T], False where the token could not be scored (its scores are 0 and the
      planner's score losses skip it). folder: where they are stored.
    """

    scores: np.ndarray
    valid: np.ndarray
    folder: pathlib.Path


def score_vocabulary(scene: Any, prepared: Any, vocabulary: np.ndarray) -> np.ndarray:
    """Sub-scores float32 [V, M] (`METRICS`) of every entry of `vocabulary` [V, 8, 3] (ego
    frame) as a plan on one token (`eval.scoring.Scene` and its `prepare_token`); NaN rows
    where the scorer could not score an entry. The single place that scores many plans of
    one token, through the scorer's batched path (one simulation loop for all entries)."""
    # The scorer only where targets are computed: eval.scoring (scipy) adds ~18-30 s to the
    # import of train.planners.gtrs, and so of train (python -X importtime, load ~7).
    from eval.scoring import score_tokens

    count = len(vocabulary)
    rows = score_tokens(
        [scene] * count,
        [np.asarray(plan, np.float64) for plan in vocabulary],
        prepared=[prepared] * count,
        batch_size=count,
        progress=False,
    )
    out = np.full((count, len(METRICS)), np.nan, dtype=np.float32)
    for index, row in enumerate(rows):
        if row.valid:
            out[index] = [getattr(row.agent, name) for name in METRICS]
    return out


def score_tokens_of(
    split: Any, roadmap: Any, indices: np.ndarray, vocabulary: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(scores float32 [n, V, M], valid bool [n]) of tokens `indices` of an open split: a
    token whose scene or reference cannot be built, or with an entry the scorer rejects, is
    invalid (scores 0)."""
    from eval import adapter  # the scorer and its adapter: see score_vocabulary
    from eval.scoring import prepare_token

    scores = np.zeros((len(indices), len(vocabulary), len(METRICS)), dtype=np.float32)
    valid = np.zeros(len(indices), dtype=bool)
    for row, index in enumerate(indices):
        try:
            scene = adapter.scene(roadmap, split.token(int(index)))
            prepared = prepare_token(scene)
        except ValueError:
            continue
        values = score_vocabulary(scene, prepared, vocabulary)
        if np.all(np.isfinite(values)):
            scores[row], valid[row] = values, True
    return scores, valid


def cache_key(split_dir: str | os.PathLike, vocabulary: np.ndarray) -> str:
    """What the targets depend on: the split's manifest (every file's sha256), the
    vocabulary's values, the scorer's constants and this format's version."""
    from eval.scoring import ScoringConfig  # the scorer: see score_vocabulary

    digest = hashlib.sha256(str(manifest_sha256(split_dir)).encode())
    digest.update(vocabulary_digest(vocabulary).encode())
    digest.update(repr(ScoringConfig()).encode())
    digest.update(f"{FORMAT}:{FORMAT_VERSION}:{METRICS}".encode())
    return digest.hexdigest()[:16]


def load_or_compute(
    split_dir: str | os.PathLike,
    split: Any,
    vocabulary: np.ndarray,
    cache_root: str | os.PathLike,
    *,
    progress: bool = True,
    verify: bool = True,
    chunk_tokens: int = CHUNK_TOKENS,
) -> VocabularyTargets:
    """The targets of `split` (opened from `split_dir`) and `vocabulary` [V, 8, 3]: read
    from `cache_root/vocabulary_targets_<key>` when there, else computed (a progress bar
    over the tokens), written there and returned. Another process computing the same
    folder holds its lock: FolderBusyError naming it. chunk_tokens: tokens per resumable
    chunk (`partial_folder`)."""
    vocabulary = np.asarray(vocabulary, np.float32)
    folder = pathlib.Path(cache_root) / f"vocabulary_targets_{cache_key(split_dir, vocabulary)}"
    if not (folder / MANIFEST).is_file():
        with writer_lock(folder):
            _compute_into(folder, split, vocabulary, progress, split_dir, chunk_tokens)
    manifest, arrays = read_array_folder(
        folder,
        kind=FORMAT,
        version=FORMAT_VERSION,
        verify="full" if verify else "size",
        what="vocabulary target cache",
        remedy="delete the folder to recompute it",
        required=("scores", "valid"),
    )
    tokens = len(split.arrays["ego_pose"])
    expected = (tokens, len(vocabulary), len(METRICS))
    if tuple(arrays["scores"].shape) != expected:
        raise ValueError(
            f"{folder} holds targets {tuple(arrays['scores'].shape)}, expected "
            f"{expected}; delete it to recompute"
        )
    return VocabularyTargets(
        scores=arrays["scores"], valid=np.asarray(arrays["valid"], bool), folder=folder
    )


def partial_folder(folder: pathlib.Path, chunk_tokens: int) -> pathlib.Path:
    """Where the finished chunks of `folder`'s computation wait: `chunk_<k>.npz` holds
    `scores` and `valid` of tokens k * chunk_tokens onwards (written under a temporary name
    and renamed, so a chunk file that exists is complete)."""
    return folder.with_name(f".{folder.name}.partial-{chunk_tokens}")


def _compute_into(
    folder: pathlib.Path,
    split: Any,
    vocabulary: np.ndarray,
    progress: bool,
    split_dir: str | os.PathLike,
    chunk_tokens: int,
) -> None:
    """Score every token in chunks (`partial_folder`, so a killed computation resumes),
    then write the folder."""
    tokens = len(split.arrays["ego_pose"])
    partial = partial_folder(folder, chunk_tokens)
    partial.mkdir(parents=True, exist_ok=True)
    starts = range(0, tokens, chunk_tokens)
    roadmap = None
    with tqdm(
        total=tokens,
        desc=f"score {len(vocabulary)} entries per token",
        unit="token",
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        for number, start in enumerate(starts):
            chunk = partial / f"chunk_{number:06d}.npz"
            indices = np.arange(start, min(start + chunk_tokens, tokens))
            if not chunk.is_file():
                roadmap = split.roadmap() if roadmap is None else roadmap
                scores, valid = score_tokens_of(split, roadmap, indices, vocabulary)
                temporary = chunk.with_name(f"{chunk.stem}.tmp.npz")
                np.savez(temporary, scores=scores, valid=valid)
                os.replace(temporary, chunk)
            bar.update(len(indices))
    parts = []
    for number in range(len(starts)):
        with np.load(partial / f"chunk_{number:06d}.npz", allow_pickle=False) as data:
            parts.append((data["scores"], data["valid"]))
    scores = np.concatenate([p[0] for p in parts])
    valid = np.concatenate([p[1] for p in parts])
    write_array_folder(
        folder,
        {"scores": scores, "valid": valid},
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "metrics": list(METRICS),
            "split_manifest_sha256": manifest_sha256(split_dir),
            "vocabulary_sha256": vocabulary_digest(vocabulary),
            "tokens": tokens,
            "valid_tokens": int(valid.sum()),
        },
    )
    shutil.rmtree(partial)
