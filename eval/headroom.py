"""Where a planner's EPDMS goes: its plans rescored with the path or the pace replaced.

A learned plan can be wrong in two independent ways: where it goes (the path, mostly a
lateral error) and how fast it goes along it (the pace, a longitudinal error). Each plan
is rescored in four variants, so a table shows which of the two costs the points:

- `planned`: the plan as it is.
- `on route`: the plan's own pace (its arc length at each pose) laid onto the logged
  route's lane centerline (`eval.adapter.route`, the scorer's route) from the ego's
  projection onto it: the lateral error is gone, the speed profile is the planner's.
- `human pace`: the plan's own path travelled at the logged driver's pace (the human
  log's arc length at each pose; past the path's end, straight on along its last
  direction): the longitudinal error is gone, the path is the planner's.
- `on route, human pace`: both, a reference the planner's path and pace no longer enter.

Headings come from the path (interpolated between vertex tangents), never from the plan.
The gap `on route - planned` is what lateral precision would be worth: a privileged
bound on what any map knowledge (priors included) can add through the path alone; the
gap `human pace - planned` the same for speed. Differences are paired over tokens and
seeds with 95% bootstrap intervals (`eval.paired`), as every table of the report.

`python -m eval.headroom --split DIR --evaluations DIR --planner LABEL ...` reads the
plans the evaluation cache saved (`eval.cache`) and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import sys
from collections.abc import Mapping, Sequence

import numpy as np

from eval import report, runner
from eval.adapter import route
from eval.cache import EvaluationCache
from roads.geometry import (
    interpolate_polyline,
    polyline_arc_length,
    project_on_polyline,
    to_frame,
    wrap_angle,
)

VARIANTS = ("planned", "on route", "human pace", "on route, human pace")
# Condition names of the variants' records (`report.Evaluation.condition`).
CONDITION_PREFIX = "headroom/"
# A path shorter than this (a plan that stays put) has no direction of its own.
_MIN_PATH_M = 1e-3
# Straight extension past a polyline's end (m): longer than any 4 s plan travels.
_EXTENSION_M = 1000.0


def condition_name(variant: str) -> str:
    """The record condition of a variant (`planned` is the nominal evaluation)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown headroom variant {variant!r}; use one of {VARIANTS}")
    return "nominal" if variant == "planned" else CONDITION_PREFIX + variant


def pace(poses: np.ndarray) -> np.ndarray:
    """Arc length travelled at each pose from the ego (origin): float [..., P] of poses
    [..., P, >=2] in the ego frame."""
    xy = np.asarray(poses, np.float64)[..., :2]
    start = np.zeros((*xy.shape[:-2], 1, 2))
    steps = np.diff(np.concatenate([start, xy], axis=-2), axis=-2)
    return np.cumsum(np.linalg.norm(steps, axis=-1), axis=-1)


def _clean(line: np.ndarray) -> np.ndarray:
    """The polyline without repeated vertices (zero-length segments have no direction)."""
    line = np.asarray(line, np.float64)
    keep = np.r_[True, np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-9]
    return line[keep]


def place(line: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses at arc lengths `s` [P] along polyline `line` [M >= 2, 2]: float [P, 3]
    (x, y, heading). Before 0 the start is held; past the end the last segment goes on
    straight. Headings are interpolated in arc length between vertex tangents (the mean
    direction of a vertex's two segments), so a corner turns smoothly."""
    line = _clean(line)
    if len(line) < 2:
        raise ValueError("a polyline needs two distinct points to place poses on")
    end = line[-1] - line[-2]
    end = end / np.linalg.norm(end)
    line = np.vstack([line, line[-1] + _EXTENSION_M * end])
    along = polyline_arc_length(line)
    direction = np.unwrap(np.arctan2(*np.diff(line, axis=0).T[::-1]))
    vertex = np.r_[direction[0], 0.5 * (direction[:-1] + direction[1:]), direction[-1]]
    s = np.clip(np.asarray(s, np.float64), 0.0, along[-1])
    xy = interpolate_polyline(line, s)
    return np.concatenate([xy, wrap_angle(np.interp(s, along, vertex))[..., None]], axis=-1)


def on_route(
    plan: np.ndarray, centerline: np.ndarray | None, progress: np.ndarray | None = None
) -> np.ndarray:
    """Arc lengths `progress` [P] (default: the plan's own pace) on the route centerline
    (ego frame, [M, 2]) from the ego's projection onto it; the plan unchanged where there
    is no centerline."""
    if centerline is None:
        return np.asarray(plan, np.float64)
    line = _clean(centerline)
    start = project_on_polyline(line, np.zeros(2))
    return place(line, start + (pace(plan) if progress is None else progress))


def at_pace(plan: np.ndarray, progress: np.ndarray) -> np.ndarray:
    """The plan's own path (from the ego through its poses) travelled to arc lengths
    `progress` [P]; a plan that does not move goes along its last heading."""
    plan = np.asarray(plan, np.float64)
    path = np.vstack([np.zeros(2), plan[:, :2]])
    if polyline_arc_length(path)[-1] < _MIN_PATH_M:
        heading = plan[-1, 2]
        path = np.array([[0.0, 0.0], [np.cos(heading), np.sin(heading)]])
    return place(path, progress)


def centerlines(split: runner.ScoredSplit) -> list[np.ndarray | None]:
    """The route centerline of every token in its ego frame (None where it has none)."""
    roadmap = split.split.roadmap()
    out: list[np.ndarray | None] = []
    for index in range(len(split)):
        token = split.split.token(index)
        try:
            line = route(roadmap, token).centerline
        except ValueError:
            out.append(None)
            continue
        out.append(to_frame(np.asarray(line, np.float64), np.asarray(token.ego_pose)))
    return out


def variants(
    plans: np.ndarray, human: np.ndarray, lines: Sequence[np.ndarray | None]
) -> dict[str, np.ndarray]:
    """The four variants of plans [T, P, 3] (module docstring), each [T, P, 3]; `human`
    [T, P, 3] is the logged future. Non-finite plans stay as they are (scored invalid)."""
    plans = np.asarray(plans, np.float64)
    human_pace = pace(human)
    out = {v: plans.copy() for v in VARIANTS}
    for t, plan in enumerate(plans):
        if not np.all(np.isfinite(plan)):
            continue
        out["on route"][t] = on_route(plan, lines[t])
        if np.all(np.isfinite(human_pace[t])):
            out["human pace"][t] = at_pace(plan, human_pace[t])
            out["on route, human pace"][t] = on_route(plan, lines[t], human_pace[t])
    return out


def evaluate(
    split: runner.ScoredSplit,
    plans: Mapping[tuple[str, int], np.ndarray],
    *,
    lines: Sequence[np.ndarray | None] | None = None,
    which: Sequence[str] = VARIANTS,
    progress: bool = False,
) -> list[report.Evaluation]:
    """One record per (planner label, seed) and variant in `which`: `plans` maps (label,
    seed) to that model's plans [T, P, 3] on `split` (one-stage or two-stage); `lines`:
    `centerlines(split)` when already computed."""
    for variant in which:
        condition_name(variant)  # refuses an unknown variant before any work
    lines = centerlines(split) if lines is None else lines
    human = runner.reference_plans(split, report.HUMAN_LOG)
    records = []
    for (label, seed), poses in plans.items():
        for variant, moved in variants(poses, human, lines).items():
            if variant not in which:
                continue
            rows = runner.score_plans(split, moved, progress=progress)
            record = runner.summarise(split, rows, planner=label, seed=seed)
            records.append(dataclasses.replace(record, condition=condition_name(variant)))
    return records


def contrasts(split: str, labels: Sequence[str]) -> list[report.Contrast]:
    """Each variant minus `planned`, per planner."""
    return [
        report.Contrast.pair(
            f"{label}: {variant} - planned",
            split,
            (label, condition_name(variant)),
            (label, condition_name("planned")),
        )
        for label in labels
        for variant in VARIANTS[1:]
    ]


def table(records: Sequence[report.Evaluation], split: str, labels: Sequence[str]) -> report.Table:
    """Variant means (EPDMS, DAC, NC, EP over seeds) per planner, then the paired gaps."""
    header = ("Method", "Variant", "DAC", "NC", "EP", "EPDMS")
    rows = []
    for label in labels:
        for variant in VARIANTS:
            chosen = report.select(
                records, planner=label, split=split, condition=condition_name(variant)
            )
            if not chosen:
                continue
            cells = [
                report.stat([e.stages[0].metrics[m] for e in chosen]) for m in ("dac", "nc", "ep")
            ]
            rows.append((label, variant, *cells, report.stat([e.epdms for e in chosen])))
    return report.Table(
        name=f"headroom_{split}",
        title=f"Headroom on {split}: plans rescored with the path on the route or the human pace",
        header=header,
        rows=tuple(rows),
        notes=(
            "on route: the plan's own pace along the logged route's centerline (no lateral "
            "error); human pace: the plan's own path at the logged driver's pace (no "
            "longitudinal error); headings from the path",
            "first stage's sub-metrics; mean±std over training seeds",
        ),
        left=2,
    )


def tables(
    records: Sequence[report.Evaluation], split: str, labels: Sequence[str]
) -> list[report.Table]:
    """The variant table and its paired differences (each variant - planned)."""
    return [
        table(records, split, labels),
        report.paired_table(
            records,
            contrasts(split, labels),
            name=f"headroom_{split}_paired",
            title=f"Headroom on {split}, paired differences (variant - planned)",
        ),
    ]


def distance_edges(split: runner.ScoredSplit) -> tuple[float, ...]:
    """Bin edges (m) of the logged 4 s distance: 0, half the onboard raster's forward
    range, the range, 1.5 times it, and beyond (the split's `observation.range_m`)."""
    reach = float(split.split.manifest["config"]["observation"]["range_m"])
    return (0.0, 0.5 * reach, reach, 1.5 * reach, math.inf)


def by_distance(
    records: Sequence[report.Evaluation],
    split: runner.ScoredSplit,
    contrasts: Sequence[report.Contrast],
) -> report.Table:
    """`contrasts` (nominal, on a one-stage split) within bins of how far the logged
    driver gets in 4 s (`distance_edges`): whether a planner's edge is where its
    observation reaches or beyond. Each row is a paired difference over that bin's tokens."""
    if split.two_stage:
        raise ValueError("the distance breakdown is for one-stage splits (units are tokens)")
    human = runner.reference_plans(split, report.HUMAN_LOG)
    # A one-stage record's units are the split's scored tokens, in order
    # (`runner.unit_scores`).
    reach = np.linalg.norm(human[split.scored, -1, :2], axis=-1)
    mine = [r for r in records if r.split == split.name]
    for record in mine:
        if len(record.units) != len(reach):
            raise ValueError(
                f"record {record.planner!r} seed {record.seed} on {split.name!r} has "
                f"{len(record.units)} units; the split scores {len(reach)} tokens"
            )
    edges = distance_edges(split)
    rows = []
    notes: tuple[str, ...] = ()
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (reach >= low) & (reach < high)
        if not inside.any():
            continue
        kept = [_restricted(r, inside) for r in mine]
        part = report.paired_table(kept, contrasts, name="", title="")
        where = f"{low:.0f}-{high:.0f} m" if math.isfinite(high) else f">= {low:.0f} m"
        rows += [(f"{row[0]}, {where}", *row[1:]) for row in part.rows]
        notes = part.notes[:2]
    return report.Table(
        name=f"distance_{split.name}_paired",
        title=f"Paired differences on {split.name} by the logged driver's 4 s distance "
        f"(the raster reaches {edges[2]:.0f} m ahead)",
        header=("Comparison", "Difference", "Relative", "Verdict", "Units", "Seeds"),
        rows=tuple(rows),
        notes=notes,
    )


def _restricted(record: report.Evaluation, keep: np.ndarray) -> report.Evaluation:
    """The record with only the per-unit scores where `keep` (bool, per unit) is set."""
    return dataclasses.replace(
        record,
        units=tuple(u for u, k in zip(record.units, keep, strict=True) if k),
        unit_scores=tuple(v for v, k in zip(record.unit_scores, keep, strict=True) if k),
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.headroom",
        description="Rescore saved plans with the path on the logged route or at the "
        "human's pace: which of path and pace costs a planner its EPDMS.",
    )
    p.add_argument("--split", required=True, help="the evaluated split's directory")
    p.add_argument(
        "--evaluations", required=True, help="the evaluation cache holding the plans (eval.cache)"
    )
    p.add_argument(
        "--planner",
        action="append",
        required=True,
        help="planner label as in the tables (repeat for several), e.g. 'LTF'",
    )
    p.add_argument(
        "--by-distance",
        action="store_true",
        help="also each planner minus the first within bins of the logged 4 s distance "
        "(one-stage splits)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        split = runner.ScoredSplit.open(args.split, progress=not args.quiet)
        store = EvaluationCache(pathlib.Path(args.evaluations))
        plans = {}
        for label in args.planner:
            found = store.saved_plans(label, args.split, split.name)
            if not found:
                raise ValueError(
                    f"no saved plans of {label!r} on split {split.name!r} in {args.evaluations}"
                )
            for seed, poses in found.items():
                plans[(label, seed)] = poses
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.by_distance and split.two_stage:
        print("error: --by-distance needs a one-stage split", file=sys.stderr)
        return 2
    records = evaluate(split, plans, progress=not args.quiet)
    out = tables(records, split.name, args.planner)
    if args.by_distance:
        first, *others = args.planner
        nominal = condition_name("planned")
        pairs = [
            report.Contrast.pair(f"{p} - {first}", split.name, (p, nominal), (first, nominal))
            for p in others
        ]
        out.append(by_distance(records, split, pairs))
    for t in out:
        print(report.to_text(t))
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
