"""Scoring a new planner with and without the metric cache: tokens per CPU-second.

    python bench/metric_cache.py [--tokens 128] [--grid 4] [--workers 2] [--candidates 256]

On a `netgenerate` grid split with SUMO traffic (built in a temporary folder), a planner
neither reference is (constant velocity drifting left) is scored:

  no cache            open the split, prepare every token (PDM-Closed, human log), score
  in memory           score only, the references prepared earlier in this process
  metric cache        open the split and its metric cache, score (what a new process pays)
  ... on N workers    the same tiles on a local Ray cluster; workers read the cache by
                      token index, without it the prepared tokens travel with each task

and, for a trajectory vocabulary, `score_candidates` on one cached token. Rates are tokens
per CPU-second of every process that worked (this one, and Ray's workers and daemons,
read with psutil), so a loaded machine slows them less than wall time; the load average
is printed. Ray's first call (each worker importing the scorer and opening the cache) is
a row of its own. Rows with and without the cache are compared field by field.
"""

from __future__ import annotations

import os

# One thread per process: the rates are per core, and the machine is shared.
for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(variable, "1")

import argparse  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

# Run as a script, Python puts bench/ first on sys.path, where bench/scenes.py would shadow
# the scenes package; use the repository root instead.
_ROOT = pathlib.Path(__file__).resolve().parents[1]
if sys.path and pathlib.Path(sys.path[0]).resolve() == _ROOT / "bench":
    sys.path[0] = str(_ROOT)

import numpy as np  # noqa: E402

from cluster import WorkerOptions, map_tasks  # noqa: E402
from eval import metric_cache, runner  # noqa: E402
from eval.filters import constant_velocity_plans  # noqa: E402
from eval.scoring import score_candidates  # noqa: E402
from roads import netgenerate  # noqa: E402
from scenes.generate import SplitConfig, generate_split  # noqa: E402

TARGET_TOKENS_PER_SECOND = 100.0  # the project's scorer target, per core (BENCHMARKS.md)


def _noop(task: int) -> int:
    return task


# Ray's processes: its workers ("ray::..."), the raylet and the GCS server.
_RAY_DAEMONS = ("raylet", "gcs_server")


def _ray_cpu() -> float:
    """CPU seconds of this machine's Ray processes so far (workers and daemons)."""
    import psutil  # installed with Ray

    total = 0.0
    for process in psutil.process_iter(["name", "cmdline"]):
        try:
            name = process.info["name"] or ""
            line = " ".join(process.info["cmdline"] or [])
            if name.startswith("ray::") or name in _RAY_DAEMONS or "default_worker.py" in line:
                times = process.cpu_times()
                total += times.user + times.system
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return total


def _measure(function, *, ray: bool = False) -> tuple[object, float, float]:
    """(result, CPU seconds of this process and the Ray workers, wall seconds)."""
    cpu, wall = time.process_time(), time.perf_counter()
    workers = _ray_cpu() if ray else 0.0
    result = function()
    workers = (_ray_cpu() - workers) if ray else 0.0
    return result, time.process_time() - cpu + workers, time.perf_counter() - wall


def _same(first, second) -> bool:
    """Rows equal field by field (NaN equal to NaN)."""

    def values(rows):
        labels = [(r.token, r.valid, r.error) for r in rows]
        numbers = np.array(
            [
                [
                    r.score,
                    r.progress,
                    *r.final_pose,
                    *[
                        v
                        for g in ("agent", "reference", "human", "filtered")
                        for v in getattr(r, g).as_dict().values()
                    ],
                ]
                for r in rows
            ]
        )
        return labels, numbers

    (a, x), (b, y) = values(first), values(second)
    return a == b and np.array_equal(x, y, equal_nan=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tokens", type=int, default=128)
    p.add_argument("--grid", type=int, default=4, help="netgenerate grid junctions per side")
    p.add_argument("--workers", type=int, default=2, help="0: skip the Ray rows")
    p.add_argument("--candidates", type=int, default=256, help="plans for score_candidates")
    args = p.parse_args()
    print(
        f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"1 thread per process; load average before: "
        f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    table: list[tuple[str, float, float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        net = netgenerate(
            tmp,
            "grid",
            grid_number=args.grid,
            grid_length=100,
            default_lanenumber=2,
            tls_guess=True,
        )
        config = SplitConfig(
            split="test",
            seed=1,
            tokens=args.tokens,
            window_s=(10.0, 120.0),
            insert_rate_per_s=1.0,
            max_agents=16,
        )
        split_dir = pathlib.Path(tmp) / "split"
        generate_split(net, config, split_dir, progress=False)
        cache_dir = pathlib.Path(tmp) / "cache"

        def row(name: str, cpu: float, wall: float, count: int) -> None:
            table.append((name, count / cpu, count / wall, cpu))

        built, cpu, wall = _measure(
            lambda: metric_cache.build_metric_cache(split_dir, cache_dir, progress=False)
        )
        size = sum(f.stat().st_size for f in cache_dir.iterdir())
        row("build the metric cache", cpu, wall, args.tokens)

        def fresh() -> tuple:
            split = runner.ScoredSplit.open(split_dir)  # no cache at the default location
            plans = constant_velocity_plans(
                np.asarray(split.split.arrays["ego_status"], np.float64)
            )
            plans[:, :, 1] += np.linspace(0.1, 1.2, 8)
            return split, plans, runner.score_plans(split, plans)

        (here, plans, rows_here), cpu, wall = _measure(fresh)
        row("no cache: prepare + score", cpu, wall, args.tokens)
        again, cpu, wall = _measure(lambda: runner.score_plans(here, plans))
        row("in memory: score (prepared here)", cpu, wall, args.tokens)

        def cached() -> tuple:
            split = runner.ScoredSplit.open(split_dir, metric_cache=cache_dir)
            return split, runner.score_plans(split, plans)

        (from_disk, rows_cache), cpu, wall = _measure(cached)
        row("metric cache: open + score", cpu, wall, args.tokens)
        same = _same(rows_cache, rows_here) and _same(again, rows_here)

        if args.workers > 1:
            many = WorkerOptions(workers=args.workers)
            begin = time.perf_counter()
            list(map_tasks(_noop, list(range(2 * args.workers)), options=many, progress=False))
            startup = time.perf_counter() - begin
            # First call: every worker imports the scorer and opens the cache (polygons
            # read once per process); then the steady state.
            first, cpu, wall = _measure(
                lambda: runner.score_plans(from_disk, plans, workers=many), ray=True
            )
            row(f"metric cache, {args.workers} workers: first call", cpu, wall, args.tokens)
            rows_ray, cpu, wall = _measure(
                lambda: runner.score_plans(from_disk, plans, workers=many), ray=True
            )
            row(f"metric cache, {args.workers} workers: score", cpu, wall, args.tokens)
            same = same and _same(rows_ray, rows_here) and _same(first, rows_here)
            shipped, cpu, wall = _measure(
                lambda: runner.score_plans(here, plans, workers=many), ray=True
            )
            row(f"in memory, {args.workers} workers: score", cpu, wall, args.tokens)
            same = same and _same(shipped, rows_here)
            import ray

            ray.shutdown()

        index = next(i for i in range(len(from_disk)) if from_disk.prepared[i] is not None)
        ready = from_disk.prepared[index]
        rng = np.random.default_rng(0)
        vocabulary = plans[index][None] + rng.normal(
            0.0, [1.0, 0.6, 0.04], (args.candidates, 8, 3)
        ).cumsum(axis=1)
        _, cpu, wall = _measure(lambda: score_candidates(ready, vocabulary))
        candidate_rate = (args.candidates / cpu, args.candidates / wall)

    width = max(len(name) for name, *_ in table)
    print(
        f"{args.tokens} tokens on a {args.grid}x{args.grid} grid (max 16 agents); cache "
        f"{size / 1e6:.1f} MB ({size / args.tokens / 1e3:.0f} kB per token)"
        + (f"; Ray start-up {startup:.1f} s (excluded)" if args.workers > 1 else "")
    )
    print(f"| {'mode':<{width}} | tokens/CPU-s | tokens/wall-s | CPU s |")
    print(f"|{'-' * (width + 2)}|---|---|---|")
    for name, per_cpu, per_wall, cpu in table:
        print(f"| {name:<{width}} | {per_cpu:12.1f} | {per_wall:13.1f} | {cpu:5.2f} |")
    print(
        f"score_candidates, {args.candidates} plans of one cached token: "
        f"{candidate_rate[0]:.0f} plans/CPU-s ({candidate_rate[1]:.0f} per wall-s)"
    )
    rates = {name: per_cpu for name, per_cpu, *_ in table}
    with_cache = rates["metric cache: open + score"]
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    without = rates["no cache: prepare + score"]
    verdict = "met" if with_cache >= TARGET_TOKENS_PER_SECOND else "missed"
    print(
        f"summary: a new planner on a cached split {with_cache:.0f} tokens/CPU-s vs "
        f"{without:.0f} without the cache ({with_cache / without:.1f}x; target "
        f"{TARGET_TOKENS_PER_SECOND:.0f}: {verdict}); rows identical: {same}"
    )


if __name__ == "__main__":
    main()
