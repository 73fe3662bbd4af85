"""Paired differences between the same planners of two reports (two step counts, two
generator versions, two settings of one knob), by unit, with 95% intervals.

    python -m eval.compare runs/full5-3000/report runs/full5-6000/report \
        --names "3000 steps" "6000 steps" [--split test] [--seeds 0] [--conditions nominal]

Each report is the `evaluations.json` of a report folder (`eval.report_files`). Every
planner, split and condition that both reports hold is compared as B - A, paired by unit
(the two reports must have scored the same units: the same split, filtered alike) and
bootstrapped over units and over each side's training seeds (`eval.paired`; the two
sides are independent trainings). `--seeds` keeps only those seeds on both sides.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
from collections.abc import Sequence

from eval import report
from eval.report import Contrast, Evaluation, Table
from eval.report_files import read_evaluations


def _evaluations(path: str | pathlib.Path) -> list[Evaluation]:
    path = pathlib.Path(path)
    return read_evaluations(path / "evaluations.json" if path.is_dir() else path)


def compare(
    a: Sequence[Evaluation],
    b: Sequence[Evaluation],
    *,
    names: tuple[str, str] = ("A", "B"),
    splits: Sequence[str] | None = None,
    conditions: Sequence[str] = ("nominal",),
    seeds: Sequence[int] | None = None,
) -> list[Table]:
    """One paired table per split: `<planner>: <B> - <A>` for each planner (and
    condition) both sides evaluated, in A's order. ValueError when nothing is shared or a
    shared record was scored on other units."""
    if names[0] == names[1]:
        raise ValueError(f"the two sides need different names, got {names[0]!r} twice")

    def kept(records: Sequence[Evaluation], name: str) -> list[Evaluation]:
        return [
            dataclasses.replace(r, planner=f"{r.planner} ({name})")
            for r in records
            if (seeds is None or r.seed in seeds)
            and r.condition in conditions
            and (splits is None or r.split in splits)
        ]

    left, right = kept(a, names[0]), kept(b, names[1])
    shared = []
    for r in left:
        key = (r.planner.removesuffix(f" ({names[0]})"), r.split, r.condition)
        if key not in shared:
            shared.append(key)
    on_right = {(r.planner.removesuffix(f" ({names[1]})"), r.split, r.condition) for r in right}
    shared = [k for k in shared if k in on_right]
    if not shared:
        raise ValueError(
            "the two reports share no planner, split and condition"
            + (f" with seeds {list(seeds)}" if seeds is not None else "")
        )
    units = {}
    for r in left + right:
        if r.units:
            known = units.setdefault((r.split, r.condition), r.units)
            if known != r.units:
                raise ValueError(
                    f"{r.planner} on {r.split} ({r.condition}) was scored on other units "
                    "than the other report: compare reports of the same split"
                )
    tables = []
    for split in dict.fromkeys(k[1] for k in shared):
        contrasts = [
            Contrast.pair(
                f"{planner}: {names[1]} - {names[0]}"
                + ("" if condition == "nominal" else f" ({condition})"),
                split,
                (f"{planner} ({names[1]})", condition),
                (f"{planner} ({names[0]})", condition),
            )
            for planner, s, condition in shared
            if s == split
        ]
        tables.append(
            report.paired_table(
                left + right,
                contrasts,
                name=f"compare_{split}",
                title=f"{names[1]} against {names[0]} on {split}, paired by unit",
            )
        )
    return tables


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.compare",
        description="Paired differences (B - A, 95%% intervals) between the planners of two "
        "reports: the same planners trained or evaluated two ways.",
    )
    p.add_argument("a", help="report folder (or its evaluations.json): side A")
    p.add_argument("b", help="report folder (or its evaluations.json): side B")
    p.add_argument("--names", nargs=2, default=("A", "B"), metavar=("A", "B"))
    p.add_argument("--split", action="append", help="only this split (repeatable)")
    p.add_argument(
        "--conditions",
        default="nominal",
        help="comma-separated conditions to compare (default nominal)",
    )
    p.add_argument("--seeds", help="comma-separated training seeds to keep on both sides")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        seeds = None
        if args.seeds is not None:
            if not all(s.strip().isdigit() for s in args.seeds.split(",")):
                raise ValueError(f"--seeds takes comma-separated seeds (0,1,2), got {args.seeds!r}")
            seeds = [int(s) for s in args.seeds.split(",")]
        tables = compare(
            _evaluations(args.a),
            _evaluations(args.b),
            names=tuple(args.names),
            splits=args.split,
            conditions=tuple(c for c in args.conditions.split(",") if c),
            seeds=seeds,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print("\n\n".join(report.to_text(t) for t in tables))
    return 0


if __name__ == "__main__":
    sys.exit(main())
