"""Evaluation runner: a trained planner over a split, scored with EPDMS, per condition.

    from eval import runner
    from train.predict import load_planner
    split = runner.ScoredSplit.open("data/splits/navhard")       # scenes built once
    planner = load_planner("runs/prioreye")                      # orbax checkpoint
    evaluation = runner.evaluate(planner, split, bank_dir="data/banks/berlin",
                                 condition=conditions.Condition(sensor="frost"))

Every token of the split is planned (jitted, fixed batch size, so one compile), including
the 0.5 s predecessors that EC and the two-stage aggregation need; every token is scored
with the previous token's plan for EC; the split is aggregated one-stage (navtest-like) or
two-stage (navhard-like) as its manifest says. The module's aux (attention mass on the
persistent tokens P and on the valid context C) is averaged over the scored tokens.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from cluster import IN_PROCESS, WorkerOptions, map_tasks
from eval import metric_cache as caches
from eval.cache import EvaluationCache, entry_key, scores_of
from eval.conditions import NOMINAL, Condition
from eval.report import HUMAN_LOG, PDM_CLOSED, Evaluation, StageSummary
from eval.scoring import (
    PreparedToken,
    Scene,
    ScoringConfig,
    TokenScore,
    TwoStageGroup,
    metric_means,
    one_stage,
    score_tokens,
    two_stage,
    two_stage_entry,
)
from eval.scoring.pdm_closed import trajectory_to_plan
from roads.navsim import FUTURE_POSES
from scenes.split import open_split
from train import workdir as train_workdir
from train.config import load_json

# Fixed evaluation batch: every batch (the last one padded) has this size, so the jitted
# planner compiles once per split.
DEFAULT_BATCH_SIZE = 32


@dataclasses.dataclass(frozen=True, eq=False)
class ScoredSplit:
    """An open split with its scorer inputs, built once and shared by every planner.

    split: `scenes.split.Split`. name: a short name for tables (the directory name).
    scenes: the scorer's Scene of each token (index order; empty when the references come
      from a metric cache). prepared: the scorer's planner-independent part of each token
      (PDM-Closed reference and human log, simulated once and shared by every planner), a
      tuple or the open `metric_cache` itself; None where the scene cannot be scored (its
      rows then come back invalid with the reason).
    two_stage: the manifest's flag. scored: indices of the tokens whose scores are
    reported (one-stage: all; two-stage: stage-1 and stage-2 tokens that are not only
    predecessors). failures: token index -> why its scene could not be built (its Scene is
    None and every planner's row for it comes back invalid, counted as a failed token).
    metric_cache: the `eval.metric_cache.MetricCache` the references were read from, or
    None (prepared in memory). reference_source: one line saying which, and where.
    """

    split: Any
    name: str
    scenes: tuple[Scene | None, ...]
    prepared: Sequence[PreparedToken | None]
    two_stage: bool
    scored: np.ndarray
    failures: dict[int, str] = dataclasses.field(default_factory=dict)
    metric_cache: caches.MetricCache | None = None
    reference_source: str = ""

    @staticmethod
    def open(
        directory: str | os.PathLike,
        *,
        name: str | None = None,
        progress: bool = False,
        workers: WorkerOptions = IN_PROCESS,
        verify: bool = True,
        metric_cache: str | os.PathLike | None = None,
        build_metric_cache: bool = False,
    ) -> ScoredSplit:
        """Open the split in `directory` (sha256-verified unless `verify=False`) and its
        scorer inputs.

        The references come from the split's metric cache (`eval.metric_cache`) in
        `metric_cache` (default: `<split>.metric_cache` beside it) when it is there and
        current; `build_metric_cache` builds (or rebuilds) it there first. Without one
        every token is prepared here (PDM-Closed once per token; `workers` spreads it over
        Ray workers in tiles of `SCORING_TILE` tokens, with the same result). Either way
        the rows are the same, field by field. A token whose scene cannot be built (a
        non-finite pose, no route) is recorded in `failures` and the others go on.

        ValueError naming the directory if it is not a finished split, and naming the
        cache if an explicitly given `metric_cache` is missing, damaged or stale (without
        `build_metric_cache`).
        """
        directory = pathlib.Path(directory)
        if not directory.is_dir():
            raise ValueError(
                f"split {str(directory)!r} does not exist; generate it with "
                "`python -m scenes generate ...`"
            )
        split = open_split(directory, verify="full" if verify else "size")
        arrays = split.arrays
        two = bool(split.manifest.get("two_stage", False))
        if two:
            scored = np.flatnonzero(~np.asarray(arrays["is_prev"], dtype=bool))
        else:
            scored = np.arange(len(split))
        cache, source = caches.find_metric_cache(
            directory,
            metric_cache,
            build=build_metric_cache,
            workers=workers,
            verify=verify,
            progress=progress,
        )
        if cache is not None:
            return ScoredSplit(
                split=split,
                name=name or directory.name,
                scenes=(),
                prepared=cache,
                two_stage=two,
                scored=scored,
                failures=cache.failures,
                metric_cache=cache,
                reference_source=source,
            )
        tiles = _tiles(len(split))
        parts: list[Any] = [None] * len(tiles)
        if workers.uses_ray:  # each worker opens the split and its road map once
            function: Any = _prepare_tile
            tasks: list[Any] = [(str(directory.absolute()), tile, verify) for tile in tiles]
        else:  # here: the split just opened, its road map read once
            function, tasks = functools.partial(_prepare, split, split.roadmap()), tiles
        for number, part in map_tasks(
            function, tasks, options=workers, desc=f"prepare {directory.name}", progress=progress
        ):
            parts[number] = part
        scenes = [scene for part in parts for scene in part[0]]
        prepared = [ready for part in parts for ready in part[1]]
        failures = {index: why for part in parts for index, why in part[2].items()}
        return ScoredSplit(
            split=split,
            name=name or directory.name,
            scenes=tuple(scenes),
            prepared=tuple(prepared),
            two_stage=two,
            scored=scored,
            failures=failures,
            reference_source=source,
        )

    def __len__(self) -> int:
        return len(self.split)

    @property
    def prev_index(self) -> np.ndarray:
        """int64 [T]: index of each token's 0.5 s predecessor, -1 if none."""
        return np.asarray(self.split.arrays["prev_index"], dtype=np.int64)


@dataclasses.dataclass(frozen=True)
class Plans:
    """A planner's output on every token of a split.

    poses: float32 [T, 8, 3] (x, y m, heading rad, ego frame at t = 0, 0.5 ... 4 s).
    aux: name -> float32 [T] per-token values of the memory module (empty for planners
    without priors).
    """

    poses: np.ndarray
    aux: dict[str, np.ndarray]


def plan_split(
    planner: Any,
    split: ScoredSplit,
    *,
    bank_dir: str | os.PathLike | None = None,
    condition: Condition = NOMINAL,
    batch_size: int = DEFAULT_BATCH_SIZE,
    seed: int = 0,
    retriever: Any = None,
    progress: bool = False,
) -> Plans:
    """Run `planner` over every token of `split` under `condition`.

    Batches have a fixed size (the last is padded by repeating its final token and the
    padding dropped), so the jitted planner compiles once. The sensor overlay of batch k
    is drawn from seed + k (one dirty lens per batch); prior corruptions use the same
    seeds. `retriever` may be passed to reuse one across conditions; otherwise it is
    built from `bank_dir` as the planner was trained.
    """
    # JAX (flax.struct in train.pipeline): ~11 s of import (python -X importtime, load ~7)
    # that scoring a split's references or a cache does not need.
    from train.pipeline import build_batch

    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    if planner.use_priors and retriever is None:
        if bank_dir is None:
            raise ValueError(
                f"planner {planner.config.name!r} uses priors: pass the memory bank (--bank DIR)"
            )
        retriever = planner.retriever(split.split, bank_dir)
    if condition.prior is not None and not planner.use_priors:
        raise ValueError(
            f"prior corruption {condition.prior!r} needs a planner with priors; "
            f"{planner.config.name!r} has none"
        )
    total = len(split)
    poses = np.zeros((total, FUTURE_POSES, 3), dtype=np.float32)
    aux: dict[str, np.ndarray] = {}
    # A token without a scene (e.g. a NaN pose) is not planned: a plannable token stands in
    # for it in the batch and its plan is NaN (its row is a failed token anyway).
    unplannable = np.zeros(total, dtype=bool)
    unplannable[list(split.failures)] = True
    stand_in = int(np.argmin(unplannable))
    starts = range(0, total, batch_size) if not unplannable.all() else range(0)
    for k, start in enumerate(
        tqdm(
            starts,
            desc=f"plan {planner.config.name}",
            unit="batch",
            disable=not progress,
            leave=False,
        )
    ):
        indices = np.arange(start, min(start + batch_size, total), dtype=np.int64)
        count = len(indices)
        padded = np.concatenate([indices, np.full(batch_size - count, indices[-1])])
        padded = np.where(unplannable[padded], stand_in, padded)
        batch = build_batch(
            split.split,
            padded,
            retriever if planner.use_priors else None,
            prior_corruption=condition.prior,
            sensor_corruption=condition.sensor,
            seed=seed + k,
            route_points=planner.config.planner.route_points,
            observation=planner.config.planner.observation,
        )
        out, extra = planner.plan(batch)
        poses[indices] = out[:count]
        for key, value in extra.items():
            aux.setdefault(key, np.zeros(total, dtype=np.float32))[indices] = (
                np.asarray(value, np.float32).reshape(batch_size, -1).mean(axis=1)[:count]
            )
    poses[unplannable] = np.nan
    for value in aux.values():
        value[unplannable] = np.nan
    return Plans(poses=poses, aux=aux)


def score_plans(
    split: ScoredSplit,
    poses: np.ndarray,
    *,
    progress: bool = False,
    workers: WorkerOptions = IN_PROCESS,
) -> list[TokenScore]:
    """Score every token's plan, with its predecessor's plan for EC (none: EC dropped).

    poses: float [T, 8, 3]. Returns one row per token, in index order; a token that cannot
    be scored comes back invalid without stopping the others. `workers`: score tiles of
    `SCORING_TILE` tokens on Ray workers (the same rows).
    """
    poses = np.asarray(poses)
    if poses.shape != (len(split), FUTURE_POSES, 3):
        raise ValueError(
            f"plans have shape {poses.shape}, expected ({len(split)}, {FUTURE_POSES}, 3) for "
            f"split {split.name!r}"
        )
    previous: list[np.ndarray | None] = []
    for index in split.prev_index:
        earlier = poses[index] if index >= 0 else None
        if earlier is not None and not np.all(np.isfinite(earlier)):
            earlier = None  # no usable earlier plan (a reference that failed): EC dropped
        previous.append(earlier)
    # Tokens without a scene (`ScoredSplit.failures`) come back invalid with the reason.
    cache = split.metric_cache
    if cache is not None:
        built = np.flatnonzero(cache.status != caches.NO_SCENE)
    else:
        built = np.array(
            [i for i, scene in enumerate(split.scenes) if scene is not None], dtype=np.int64
        )
    tiles = [built[start : start + SCORING_TILE] for start in range(0, len(built), SCORING_TILE)]
    if cache is not None and not workers.uses_ray:
        scored = cache.score(
            built, [poses[i] for i in built], [previous[i] for i in built], progress=progress
        )
    elif cache is not None:  # workers read the cache from disk: only plans travel
        where = str(cache.directory.absolute())
        tasks: list[Any] = [
            (where, tile, [poses[i] for i in tile], [previous[i] for i in tile]) for tile in tiles
        ]
        scored = _mapped(caches.score_tile, tasks, workers, progress)
    elif not workers.uses_ray:
        scored = score_tokens(
            [split.scenes[i] for i in built],
            [poses[i] for i in built],
            previous_plans=[previous[i] for i in built],
            prepared=[split.prepared[i] for i in built],
            progress=progress,
        )
    else:
        tasks = [
            (
                [split.scenes[i] for i in tile],
                [poses[i] for i in tile],
                [previous[i] for i in tile],
                [split.prepared[i] for i in tile],
            )
            for tile in tiles
        ]
        scored = _mapped(_score_tile, tasks, workers, progress)
    rows = [
        TokenScore(token=str(i), valid=False, error=split.failures.get(i, "no scene"))
        for i in range(len(split))
    ]
    for i, row in zip(built, scored, strict=True):
        rows[int(i)] = row
    return rows


def _mapped(
    function: Any, tasks: list[Any], workers: WorkerOptions, progress: bool
) -> list[TokenScore]:
    """The rows of every tile, in tile order."""
    parts: list[Any] = [None] * len(tasks)
    for number, part in map_tasks(
        function, tasks, options=workers, desc="EPDMS", progress=progress
    ):
        parts[number] = part
    return [row for part in parts for row in part]


# Tokens per worker task: large enough that Ray's per-task cost (ms) and the transport of
# scenes are small against the scoring itself (tens of ms per token).
SCORING_TILE = caches.TILE


def _tiles(count: int) -> list[np.ndarray]:
    return [
        np.arange(start, min(start + SCORING_TILE, count))
        for start in range(0, count, SCORING_TILE)
    ]


def _prepare_tile(
    task: tuple[str, np.ndarray, bool],
) -> tuple[list[Scene | None], list[Any], dict[int, str]]:
    """Worker task: the scorer's Scene and PreparedToken (None where the scene cannot be
    scored: its row later comes back invalid with the reason) of tokens `indices`, and
    why each scene that could not be built failed (index -> reason; its Scene is None)."""
    directory, indices, verify = task
    split, roadmap = caches.opened_split(directory, verify)
    return _prepare(split, roadmap, indices)


def _prepare(
    split: Any, roadmap: Any, indices: np.ndarray
) -> tuple[list[Scene | None], list[Any], dict[int, str]]:
    """The Scenes, PreparedTokens and scene failures of tokens `indices` (`_prepare_tile`)."""
    return caches.prepare_tokens(split, roadmap, indices)[:3]


def _score_tile(task: tuple[list, list, list, list]) -> list[TokenScore]:
    """Worker task: `score_tokens` of one tile (scenes, plans, previous plans, prepared)."""
    scenes, plans, previous, prepared = task
    return score_tokens(scenes, plans, previous_plans=previous, prepared=prepared, progress=False)


def two_stage_groups(split: ScoredSplit, rows: Sequence[TokenScore]) -> list[TwoStageGroup]:
    """The scorer's two-stage groups from a two-stage split's layout and per-token rows.

    Each stage-1 token (not a predecessor) is grouped with its predecessor, its stage-2
    tokens (group == its index, not predecessors) and those tokens' predecessors; starts
    are the stage-2 tokens' rear-axle positions at their t = 0 (map frame).
    """
    arrays = split.split.arrays
    stage = np.asarray(arrays["stage"])
    group = np.asarray(arrays["group"])
    is_prev = np.asarray(arrays["is_prev"], dtype=bool)
    ego_pose = np.asarray(arrays["ego_pose"])
    prev = split.prev_index
    groups = []
    for original in np.flatnonzero((stage == 1) & ~is_prev):
        now = np.flatnonzero((stage == 2) & (group == original) & ~is_prev)
        earlier = np.array([prev[j] for j in now if prev[j] >= 0], dtype=np.int64)
        groups.append(
            TwoStageGroup(
                original=rows[original],
                previous=rows[prev[original]] if prev[original] >= 0 else None,
                stage2_now=tuple(rows[j] for j in now),
                starts_now=ego_pose[now, :2].astype(np.float64),
                stage2_previous=tuple(rows[j] for j in earlier),
                starts_previous=ego_pose[earlier, :2].astype(np.float64).reshape(-1, 2),
                previous_pairs=tuple(i for i, j in enumerate(now) if prev[j] >= 0),
            )
        )
    return groups


def unit_scores(
    split: ScoredSplit, rows: Sequence[TokenScore], *, failed_tokens: str = "zero"
) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """The split's scored units and their scores, whose mean is its EPDMS: one-stage,
    every scored token; two-stage, the entry of every stage-1 token (`two_stage_groups`),
    named by that token. A failed unit scores 0 (failed_tokens="zero") or NaN, not scored
    ("drop"). Paired comparisons resample these."""
    if split.two_stage:
        groups = two_stage_groups(split, rows)
        return (
            tuple(g.original.token for g in groups),
            tuple(float(two_stage_entry(g, failed=failed_tokens)) for g in groups),
        )
    chosen = [rows[i] for i in split.scored]
    missing = 0.0 if failed_tokens == "zero" else math.nan
    return (
        tuple(r.token for r in chosen),
        tuple(float(r.score) if r.valid else missing for r in chosen),
    )


def summarise(
    split: ScoredSplit,
    rows: Sequence[TokenScore],
    *,
    planner: str,
    condition: Condition = NOMINAL,
    seed: int = 0,
    aux: dict[str, np.ndarray] | None = None,
    failed_tokens: str = "zero",
) -> Evaluation:
    """One `Evaluation` record from per-token rows: stage means (the scorer's
    `metric_means`), the split's EPDMS (one-stage mean or two-stage aggregate), the
    per-unit scores (`unit_scores`) and the attention masses averaged over the scored
    tokens. failed_tokens: "zero" (a failed token scores 0) or "drop" (left out, NAVSIM's
    drop-and-count)."""
    stage = np.asarray(split.split.arrays["stage"])
    failed = failed_tokens
    if split.two_stage:
        parts = [
            ("S1", [rows[i] for i in split.scored if stage[i] == 1]),
            ("S2", [rows[i] for i in split.scored if stage[i] == 2]),
        ]
        value = two_stage(two_stage_groups(split, rows), failed=failed)
    else:
        parts = [("S1", [rows[i] for i in split.scored])]
        value = one_stage([rows[i] for i in split.scored], failed=failed)
    stages = []
    for name, part in parts:
        means = metric_means(part, failed=failed)
        tokens = int(means.pop("tokens"))
        score = means.pop("epdms")
        stages.append(StageSummary(name, tokens, means, score))
    invalid = sum(1 for i in split.scored if not rows[i].valid)
    units, scores = unit_scores(split, rows, failed_tokens=failed)

    def mean_aux(key: str) -> float | None:
        if not aux or key not in aux:
            return None
        values = aux[key][split.scored]
        values = values[np.isfinite(values)]  # tokens that were not planned: NaN
        return float(np.mean(values)) if len(values) else None

    return Evaluation(
        planner=planner,
        split=split.name,
        condition=condition.name,
        seed=seed,
        epdms=float(value),
        stages=tuple(stages),
        invalid_tokens=invalid,
        attention_persistent=mean_aux("attention_persistent"),
        attention_context=mean_aux("attention_context"),
        units=units,
        unit_scores=scores,
        failed_tokens=failed_tokens,
    )


def evaluate(
    planner: Any,
    split: ScoredSplit,
    *,
    label: str | None = None,
    bank_dir: str | os.PathLike | None = None,
    condition: Condition = NOMINAL,
    batch_size: int = DEFAULT_BATCH_SIZE,
    seed: int = 0,
    retriever: Any = None,
    progress: bool = False,
    workers: WorkerOptions = IN_PROCESS,
    failed_tokens: str = "zero",
) -> tuple[Evaluation, list[TokenScore], Plans]:
    """Plan, score and summarise one planner on one split under one condition.

    label: the planner's row in tables (default: its config name). seed: the training
    seed recorded in the result (corruptions are drawn from the fixed evaluation seed 0).
    workers: where the scoring runs (`score_plans`). Returns (summary, per-token rows, plans).
    """
    plans = plan_split(
        planner,
        split,
        bank_dir=bank_dir,
        condition=condition,
        batch_size=batch_size,
        retriever=retriever,
        progress=progress,
    )
    rows = score_plans(split, plans.poses, progress=progress, workers=workers)
    summary = summarise(
        split,
        rows,
        planner=label or planner.config.name,
        condition=condition,
        seed=seed,
        aux=plans.aux,
        failed_tokens=failed_tokens,
    )
    return summary, rows, plans


def reference_plans(split: ScoredSplit, which: str, *, progress: bool = False) -> np.ndarray:
    """Plans of a reference row: PDM-Closed (`report.PDM_CLOSED`, its selected proposal)
    or the human log (`report.HUMAN_LOG`, the token's logged future). float64 [T, 8, 3].

    A token PDM-Closed cannot plan gets NaN poses, which the scorer reports as an invalid
    row.
    """
    cache = split.metric_cache
    if which == HUMAN_LOG and cache is not None:
        return np.array(cache.arrays["human_poses"], dtype=np.float64)  # NaN without a scene
    if which == HUMAN_LOG:
        missing = np.full((FUTURE_POSES, 3), np.nan)
        return np.stack([missing if s is None else s.human_poses for s in split.scenes])
    if which != PDM_CLOSED:
        raise ValueError(f"unknown reference {which!r}; use {PDM_CLOSED!r} or {HUMAN_LOG!r}")
    config = ScoringConfig()
    out = np.full((len(split), FUTURE_POSES, 3), np.nan)
    if cache is not None:  # straight from the arrays, without building the tokens
        start, trajectory = cache.arrays["start"], cache.arrays["reference_trajectory"]
        for index in np.flatnonzero(cache.status == caches.PREPARED):
            out[index] = trajectory_to_plan(
                np.array(start[index]), np.array(trajectory[index]), config
            )
        return out
    for index, ready in enumerate(split.prepared):
        if ready is not None:
            # The reference the token was prepared with: PDM-Closed's selected proposal.
            out[index] = trajectory_to_plan(ready.start, ready.reference_trajectory, config)
    return out


def evaluate_reference(
    split: ScoredSplit,
    which: str,
    *,
    progress: bool = False,
    workers: WorkerOptions = IN_PROCESS,
    failed_tokens: str = "zero",
) -> tuple[Evaluation, list[TokenScore]]:
    """Score a reference row (PDM-Closed or the human log) on `split`, nominal only
    (neither sees the corrupted sensor or priors)."""
    poses = reference_plans(split, which, progress=progress)
    # NaN plans (PDM-Closed failed on a token) come back from the scorer as invalid rows.
    rows = score_plans(split, poses, progress=progress, workers=workers)
    return summarise(split, rows, planner=which, failed_tokens=failed_tokens), rows


def best_and_worst(
    candidates: np.ndarray, scores: np.ndarray, count: int = 2
) -> tuple[list[int], list[int]]:
    """Token indices of the `count` highest and lowest scores among `candidates` (int
    [k], e.g. `ScoredSplit.scored`; NaN scores = not scored, skipped), best first / worst
    first. scores: float [T]."""
    scores = np.asarray(scores, dtype=np.float64)
    valid = [int(i) for i in np.asarray(candidates) if np.isfinite(scores[i])]
    ordered = sorted(valid, key=lambda i: (scores[i], i))
    return ordered[::-1][:count], ordered[:count]


@dataclasses.dataclass(frozen=True)
class PlannerRun:
    """A trained planner to evaluate: its table label, training workdir and seed."""

    label: str
    workdir: pathlib.Path
    seed: int = 0


@dataclasses.dataclass
class Results:
    """Everything one `evaluate_all` call produced.

    evaluations: one record per (planner, seed, split, condition), plus reference rows.
    rows: per-token scorer rows under the same key (label, seed, split, condition name);
      evaluations read from a cache have none.
    plans: nominal plans float32 [T, 8, 3] keyed by (label, seed, split), for figures.
    scores: nominal per-token EPDMS float64 [T] (NaN where invalid) under the same key.
    """

    evaluations: list[Evaluation] = dataclasses.field(default_factory=list)
    rows: dict[tuple[str, int, str, str], list[TokenScore]] = dataclasses.field(
        default_factory=dict
    )
    plans: dict[tuple[str, int, str], np.ndarray] = dataclasses.field(default_factory=dict)
    scores: dict[tuple[str, int, str], np.ndarray] = dataclasses.field(default_factory=dict)


def evaluate_all(
    runs: Sequence[PlannerRun],
    splits: Sequence[ScoredSplit],
    *,
    conditions: Sequence[Condition] = (NOMINAL,),
    bank_dir: str | os.PathLike | None = None,
    references: bool = True,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
    workers: WorkerOptions = IN_PROCESS,
    failed_tokens: str = "zero",
    verify: bool = True,
    cache: EvaluationCache | None = None,
) -> Results:
    """Evaluate every planner on every split under every condition that applies to it
    (prior corruptions only to planners with priors), plus the PDM-Closed and human-log
    reference rows (nominal) when `references`.

    One planner is restored at a time (only when something is not in `cache`); its
    retriever is built once per split. Planning runs here (one jitted program); scoring on
    `workers`. With `cache`, a record computed from the same split and checkpoint is read
    back instead of evaluated, and every new one is stored.
    """
    from train.predict import load_planner  # JAX and the planners: only to run them

    results = Results()

    def reuse(label: str, seed: int, split: ScoredSplit, condition: str, key: str) -> bool:
        record = cache.get(label, seed, split.name, condition, key) if cache else None
        stored = cache.plans_and_scores(label, seed, split.name, key) if record else None
        if record is None or (condition == NOMINAL.name and stored is None):
            return False
        results.evaluations.append(record)
        if condition == NOMINAL.name:
            results.plans[(label, seed, split.name)], results.scores[(label, seed, split.name)] = (
                stored
            )
        return True

    def keep(
        summary: Evaluation, rows: list[TokenScore], plans: np.ndarray | None, key: str | None
    ) -> None:
        results.evaluations.append(summary)
        results.rows[(summary.planner, summary.seed, summary.split, summary.condition)] = rows
        if plans is not None:
            # float32 as the cache keeps them, so a record read back equals a fresh one.
            results.plans[(summary.planner, summary.seed, summary.split)] = np.asarray(
                plans, np.float32
            )
            results.scores[(summary.planner, summary.seed, summary.split)] = scores_of(rows)
        if cache is not None:
            cache.put(summary, key, rows, plans)

    for run in runs:
        workdir = train_workdir.require_trained(run.workdir)
        use_priors = load_json(train_workdir.config_path(workdir)).planner.use_priors
        if use_priors and bank_dir is None:
            raise ValueError(f"{run.label!r} uses priors: pass the memory bank (--bank)")
        planner = None
        for split in splits:
            key = entry_key(split.split.directory, workdir) if cache else None
            retriever = None
            for condition in conditions:
                if condition.prior is not None and not use_priors:
                    continue
                if reuse(run.label, run.seed, split, condition.name, key):
                    continue
                if planner is None:
                    planner = load_planner(workdir)
                if use_priors and retriever is None:
                    retriever = planner.retriever(split.split, bank_dir, verify=verify)
                summary, rows, plans = evaluate(
                    planner,
                    split,
                    label=run.label,
                    condition=condition,
                    batch_size=batch_size,
                    seed=run.seed,
                    retriever=retriever,
                    progress=progress,
                    workers=workers,
                    failed_tokens=failed_tokens,
                )
                keep(summary, rows, plans.poses if condition == NOMINAL else None, key)
    if references:
        for split in splits:
            key = entry_key(split.split.directory) if cache else None
            for which in (PDM_CLOSED, HUMAN_LOG):
                if reuse(which, 0, split, NOMINAL.name, key):
                    continue
                summary, rows = evaluate_reference(
                    split, which, progress=progress, workers=workers, failed_tokens=failed_tokens
                )
                keep(summary, rows, reference_plans(split, which) if cache else None, key)
    return results
