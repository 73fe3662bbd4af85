"""Throughput at 1 and N workers: scoring a split (PDM-Closed preparation + scoring of a
plan per token) and building a memory bank (render + encode), same inputs, same run.

    python bench/workers.py [--workers 2] [--tokens 192] [--grid 4]

Workers are processes of a local Ray cluster (`cluster.map_tasks`); 1 worker is the
in-process path. The data is a `netgenerate` grid with SUMO traffic, built in a temporary
folder. Ray's start-up (seconds, once per process) is timed separately and left out of the
rates. The rows must come out identical: the script checks and says so.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import tempfile
import time

# Run as a script, Python puts bench/ first on sys.path, where bench/scenes.py would shadow
# the scenes package; use the repository root instead.
_ROOT = pathlib.Path(__file__).resolve().parents[1]
if sys.path and pathlib.Path(sys.path[0]).resolve() == _ROOT / "bench":
    sys.path[0] = str(_ROOT)

import numpy as np  # noqa: E402

from cluster import IN_PROCESS, WorkerOptions, map_tasks  # noqa: E402
from eval import runner  # noqa: E402
from eval.report import PDM_CLOSED  # noqa: E402
from roads import netgenerate  # noqa: E402
from scenes.generate import SplitConfig, generate_split  # noqa: E402
from scenes.street_view import build_bank  # noqa: E402


def _noop(task: int) -> int:
    return task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tokens", type=int, default=192)
    p.add_argument("--grid", type=int, default=4, help="netgenerate grid junctions per side")
    args = p.parse_args()
    many = WorkerOptions(workers=args.workers)
    print(
        f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        net = netgenerate(tmp, "grid", grid_number=args.grid, grid_length=100)
        config = SplitConfig(
            split="test",
            seed=1,
            tokens=args.tokens,
            window_s=(10.0, 120.0),
            insert_rate_per_s=1.0,
            max_agents=16,
        )
        generate_split(net, config, f"{tmp}/split", progress=False)
        begin = time.perf_counter()
        list(map_tasks(_noop, [0, 1], options=many, progress=False))
        startup = time.perf_counter() - begin

        rows: dict[str, list[float]] = {}
        results = {}
        for name, options in (("1", IN_PROCESS), (str(args.workers), many)):
            begin = time.perf_counter()
            split = runner.ScoredSplit.open(f"{tmp}/split", workers=options)
            prepare = time.perf_counter() - begin
            plans = runner.reference_plans(split, PDM_CLOSED)
            begin = time.perf_counter()
            scored = runner.score_plans(split, plans, workers=options)
            score = time.perf_counter() - begin
            results[name] = [(r.token, r.valid, r.score) for r in scored]
            begin = time.perf_counter()
            bank = build_bank(
                net,
                f"{tmp}/bank_{name}",
                size=64,
                dim=256,
                batch_size=64,
                progress=False,
                workers=options,
            )
            bank_s = time.perf_counter() - begin
            nodes = len(bank.node_xy)
            rows[name] = [len(split) / prepare, len(split) / score, nodes / bank_s]
        same = str(results["1"]) == str(results[str(args.workers)])
    print(
        f"{args.tokens} tokens on a {args.grid}x{args.grid} grid, {nodes} bank nodes; "
        f"Ray start-up {startup:.1f} s (excluded)"
    )
    print(f"{'workers':>8} {'prepare tok/s':>14} {'score tok/s':>12} {'bank nodes/s':>13}")
    for name, (a, b, c) in rows.items():
        print(f"{name:>8} {a:14.1f} {b:12.1f} {c:13.1f}")
    ratio = np.array(rows[str(args.workers)]) / np.array(rows["1"])
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(
        f"summary: {args.workers} workers vs 1: prepare {ratio[0]:.2f}x, score {ratio[1]:.2f}x, "
        f"bank {ratio[2]:.2f}x; rows identical: {same}"
    )


if __name__ == "__main__":
    main()
