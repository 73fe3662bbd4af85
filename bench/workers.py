"""Throughput at 1 and N workers: scoring a split (PDM-Closed preparation + scoring of a
plan per token) and building a memory bank (render + encode), same inputs, same run; or,
with --splits, the wall time of generating a demo-like set of four splits (train, val,
test, navhard: one SUMO simulation each, one task each).

    python bench/workers.py [--workers 2] [--tokens 192] [--grid 4]
    python bench/workers.py --splits [--workers 2] [--grid 4]

Workers are processes of a local Ray cluster (`cluster.map_tasks`); 1 worker is the
in-process path. The data is a `netgenerate` grid with SUMO traffic, built in a temporary
folder. Ray's start-up (seconds, once per process) is timed separately and left out of the
rates. The rows (and the split files) must come out identical: the script checks and says so.
"""

from __future__ import annotations

import argparse
import hashlib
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
from scenes.generate import SplitConfig, generate_split, generate_splits  # noqa: E402
from scenes.street_view import build_bank  # noqa: E402


def _noop(task: int) -> int:
    return task


# The demo's four splits (`eval.demo_config`) at about a tenth of their windows.
SPLIT_SET = (
    SplitConfig(split="train", seed=0, tokens=400, window_s=(20.0, 140.0)),
    SplitConfig(split="val", seed=3, tokens=120, window_s=(20.0, 60.0)),
    SplitConfig(split="test", seed=1, tokens=160, window_s=(60.0, 120.0)),
    SplitConfig(
        split="navhard",
        seed=2,
        tokens=12,
        window_s=(40.0, 100.0),
        two_stage=True,
        stage2_per_group=3,
    ),
)


def _digests(directory: pathlib.Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.iterdir())
        if p.is_file()
    }


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _tree_cpu() -> float:
    """CPU seconds (user + system) of this process and its living descendants: the local
    Ray cluster's daemons and workers are started below it."""
    import psutil  # installed with Ray

    total = 0.0
    me = psutil.Process()
    for process in [me, *me.children(recursive=True)]:
        try:
            times = process.cpu_times()
            total += times.user + times.system
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return total


def splits_main(args: argparse.Namespace, many: WorkerOptions) -> None:
    """Wall and CPU time of the split set at 1 worker (in process, each split timed) and
    N (CPU: this process and the local Ray cluster below it)."""
    with tempfile.TemporaryDirectory() as tmp:
        net = netgenerate(tmp, "grid", grid_number=args.grid, grid_length=100)
        begin = time.perf_counter()
        list(map_tasks(_noop, [0, 1], options=many, progress=False))
        startup = time.perf_counter() - begin
        each = {}
        cpu, begin = _tree_cpu(), time.perf_counter()
        for config in SPLIT_SET:
            start = time.perf_counter()
            generate_split(net, config, f"{tmp}/one/{config.split}", progress=False)
            each[config.split] = time.perf_counter() - start
        one, one_cpu = time.perf_counter() - begin, _tree_cpu() - cpu
        print(f"load average after 1 worker: {_load()}")
        jobs = [(config, f"{tmp}/many/{config.split}") for config in SPLIT_SET]
        cpu, begin = _tree_cpu(), time.perf_counter()
        generate_splits(net, jobs, workers=many, progress=False)
        parallel, parallel_cpu = time.perf_counter() - begin, _tree_cpu() - cpu
        same = all(
            _digests(pathlib.Path(f"{tmp}/one/{c.split}"))
            == _digests(pathlib.Path(f"{tmp}/many/{c.split}"))
            for c in SPLIT_SET
        )
    sizes = ", ".join(
        f"{c.split} {c.tokens}{' entries' if c.two_stage else ''} in {c.window_s[0]:.0f}-"
        f"{c.window_s[1]:.0f} s ({each[c.split]:.1f} s)"
        for c in SPLIT_SET
    )
    print(f"splits on a {args.grid}x{args.grid} grid: {sizes}; Ray start-up {startup:.1f} s")
    print(f"{'workers':>8} {'wall s':>8} {'CPU s':>8}")
    print(f"{1:>8} {one:8.1f} {one_cpu:8.1f}")
    print(f"{args.workers:>8} {parallel:8.1f} {parallel_cpu:8.1f}")
    print(f"load average after: {_load()}")
    print(
        f"summary: {args.workers} workers vs 1: {one / parallel:.2f}x faster "
        f"(the longest split alone: {max(each.values()):.1f} s); files identical: {same}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tokens", type=int, default=192)
    p.add_argument("--grid", type=int, default=4, help="netgenerate grid junctions per side")
    p.add_argument("--splits", action="store_true", help="time split generation instead")
    args = p.parse_args()
    many = WorkerOptions(workers=args.workers)
    print(
        f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"load average before: {_load()}"
    )
    if args.splits:
        splits_main(args, many)
        return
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
