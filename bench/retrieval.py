"""Benchmark: memory bank build, storage, open time, and retrieval latency / throughput.

Runs on the full Berlin network shipped with SUMO (random 768-d embeddings: the encoder is
not what is timed) and on netgenerate grids of about 1e4, 1e5 and 1e6 bank nodes.
Prints tables and one summary line; asserts nothing about time (BENCHMARKS.md).

    python bench/retrieval.py            # everything (a few minutes on 2 cores)
    python bench/retrieval.py --quick    # Berlin only, fewer repeats
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from memory_bank import MemoryBank, Retriever  # noqa: E402
from roads import LaneGraph, berlin_network, netgenerate  # noqa: E402

# BENCHMARKS.md targets.
TARGET_MEDIAN_MS = 0.1
TARGET_P99_MS = 0.3
TARGET_PROXIMITY_MS = 0.2  # per query, batched
TARGET_QPS = 20_000
TARGET_FLAT = 1.5
TARGET_OPEN_MS = 100.0
TARGET_INT8_RATIO = 1 / 3.9
TARGET_COSINE = 0.999
# Paper, supplementary: CPU-side retrieval adds 3.7 ms per sample.
PAPER_MS = 3.7
# grid.number for ~1e4, 1e5, 1e6 nodes with 200 m blocks (about 174 nodes per junction).
GRID_SIZES = {"1e4": 8, "1e5": 24, "1e6": 76}


def cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def numpy_call_us() -> float:
    """Median cost (us) of one small numpy call in this process: the unit a query pays ~N of."""
    a, b = np.random.default_rng(0).random((2, 100))
    times = []
    for _ in range(2000):
        start = time.perf_counter()
        np.add(a, b)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e6


def random_encoder(dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda images: rng.standard_normal((len(images), dim)).astype(np.float32)


def blank_renderer(poses: np.ndarray) -> np.ndarray:
    return np.zeros((len(poses), 1, 1, 3), np.uint8)


def sample_poses(graph: LaneGraph, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses near lanes (as an ego on the road), 1.5 m and 0.3 rad noise, random commands."""
    rng = np.random.default_rng(seed)
    vertex = rng.integers(0, len(graph.vertices), count)
    xy = graph.vertices[vertex] + rng.normal(0.0, 1.5, (count, 2))
    yaw = graph.vertex_heading[vertex] + rng.normal(0.0, 0.3, count)
    return np.column_stack([xy, yaw]), rng.integers(0, 4, count)


def single_latency(
    retriever: Retriever, poses, commands, repeats: int, *, batch_of_one: bool = False
) -> tuple[float, float, float, float]:
    """(median, p99) ms of ``retrieve`` over ``repeats`` poses after a warm-up, wall clock and
    this thread's CPU time (the latter leaves out time the scheduler gave to others).
    ``batch_of_one``: ``retrieve_batch`` on one pose instead (what a Retriever with only its
    batch path would cost a single query)."""

    def query(i: int) -> None:
        if batch_of_one:
            retriever.retrieve_batch(poses[i : i + 1], commands[i : i + 1])
        else:
            retriever.retrieve(*poses[i], int(commands[i]))

    for i in range(min(200, len(poses))):
        query(i)
    wall, cpu = [], []
    for i in range(repeats):
        start, start_cpu = time.perf_counter(), time.thread_time()
        query(i % len(poses))
        cpu.append(time.thread_time() - start_cpu)
        wall.append(time.perf_counter() - start)
    return (
        float(np.median(wall) * 1e3),
        float(np.percentile(wall, 99) * 1e3),
        float(np.median(cpu) * 1e3),
        float(np.percentile(cpu, 99) * 1e3),
    )


def batch_rate(
    retriever: Retriever,
    poses,
    commands,
    batch: int,
    repeats: int,
    reuse: bool = True,
    workers: int = 1,
) -> float:
    """Median queries per second of ``retrieve_batch`` on batches of ``batch`` poses, filling
    one reused output buffer (``reuse``) or fresh arrays each call, on ``workers`` threads."""
    buffer = retriever.retrieve_batch(poses[:batch], commands[:batch])
    rates = []
    for r in range(repeats):
        begin = (r * batch) % max(1, len(poses) - batch)
        part = slice(begin, begin + batch)
        start = time.perf_counter()
        retriever.retrieve_batch(
            poses[part], commands[part], out=buffer if reuse else None, workers=workers
        )
        rates.append(batch / (time.perf_counter() - start))
    return float(np.median(rates))


def selection_ms(retriever: Retriever, poses, commands, batch: int, repeats: int) -> float:
    """Median ms per query of choosing the node of every slot for a batch (the strategy's own
    work: the embedding gather and ego-frame positions left out)."""
    select = (
        retriever._intention_nodes
        if retriever.strategy == "intention"
        else lambda p, c: retriever._nearest_nodes(p)
    )
    select(poses[:batch], commands[:batch])
    times = []
    for r in range(repeats):
        begin = (r * batch) % max(1, len(poses) - batch)
        start = time.process_time()
        select(poses[begin : begin + batch], commands[begin : begin + batch])
        times.append((time.process_time() - start) / batch)
    return float(np.median(times) * 1e3)


def gather_ceiling(bank: MemoryBank, batch: int, slots: int, repeats: int = 5) -> float:
    """Queries per second if a query cost only gathering its N embedding rows into a warm
    float32 buffer: the memory ceiling of the batched call in this process."""
    rng = np.random.default_rng(0)
    out = np.empty((batch, slots, bank.dim), np.float32)
    rates = []
    for _ in range(repeats):
        nodes = rng.integers(0, bank.num_nodes, (batch, slots))
        start = time.perf_counter()
        bank.embedding(nodes, out=out)
        rates.append(batch / (time.perf_counter() - start))
    return float(np.median(rates))


def timed(function, *args, **kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start


def open_ms(folder: pathlib.Path, verify: str, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        _, seconds = timed(MemoryBank.load, folder, verify=verify)
        times.append(seconds)
    return float(np.median(times) * 1e3)


def table(title: str, header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(c)) for c in column) for column in zip(header, *rows, strict=True)]
    print(f"\n{title}")
    print("  ".join(f"{h:<{w}}" for h, w in zip(header, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(row, widths, strict=True)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="Berlin only, fewer repeats")
    parser.add_argument("--batch", type=int, default=1024, help="poses per batched call")
    args = parser.parse_args()
    repeats = 1000 if args.quick else 4000
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_retrieval_"))
    try:
        return run(args, repeats, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run(args, repeats: int, work: pathlib.Path) -> int:
    calibration = numpy_call_us()
    print(
        f"CPU: {cpu_model()}; {os.cpu_count()} cores; load average "
        f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}; Python {platform.python_version()}, "
        f"numpy {np.__version__}; one small numpy call here: {calibration:.2f} us"
    )

    # -------------------------------------------------------------------- Berlin, 768-d
    graph, parse_s = timed(LaneGraph.from_sumo, berlin_network())
    bank, build_s = timed(
        MemoryBank.build,
        graph,
        random_encoder(768),
        blank_renderer,
        batch_size=4096,
        progress=False,
    )
    rows = []
    reference = bank.embedding(np.arange(bank.num_nodes)).astype(np.float64)
    sizes = {}
    embedding_sizes = {}
    cosines = {}
    opened = {}
    for dtype in ("float32", "float16", "int8"):
        folder = work / f"berlin_{dtype}"
        _, save_s = timed(bank.with_dtype(dtype).save, folder)
        sizes[dtype] = sum(f.stat().st_size for f in folder.iterdir())
        embedding_sizes[dtype] = sum(
            (folder / name).stat().st_size
            for name in ("embeddings.npy", "embedding_scale.npy")
            if (folder / name).exists()
        )
        loaded = MemoryBank.load(folder)
        values = loaded.embedding(np.arange(loaded.num_nodes)).astype(np.float64)
        cosine = np.einsum("ij,ij->i", values, reference) / (
            np.linalg.norm(values, axis=1) * np.linalg.norm(reference, axis=1)
        )
        opened[dtype] = loaded
        cosines[dtype] = float(cosine.min())
        rows.append(
            [
                dtype,
                f"{sizes[dtype] / 1e6:.1f}",
                f"{embedding_sizes[dtype] / embedding_sizes['float32']:.3f}",
                f"{cosine.min():.5f}",
                f"{save_s * 1e3:.0f}",
                f"{open_ms(folder, 'size'):.2f}",
                f"{open_ms(folder, 'full', 3):.1f}",
            ]
        )
    print(
        f"\nBerlin ({graph.source}): {graph.num_lanes} lanes ({int(graph.is_connector.sum())} "
        f"connectors), {graph.lane_length.sum() / 1e3:.1f} km, {len(graph.vertices)} vertices; "
        f"parse {parse_s:.2f} s; bank {bank.num_nodes} nodes x 768, build without encoder "
        f"{build_s:.2f} s"
    )
    table(
        "Bank storage (Berlin, 768-d)",
        [
            "dtype",
            "disk MB",
            "embeddings vs f32",
            "min cosine",
            "save ms",
            "open ms (size)",
            "open ms (sha256)",
        ],
        rows,
    )

    poses, commands = sample_poses(graph, 20_000, seed=0)
    latency_rows = []
    results = {}
    for dtype in ("float32", "int8"):
        ceiling = gather_ceiling(opened[dtype], args.batch, 20)
        for strategy in ("intention", "proximity"):
            retriever, init_s = timed(Retriever, graph, opened[dtype], strategy=strategy)
            count = repeats if strategy == "intention" else repeats // 4
            median, p99, cpu_median, cpu_p99 = single_latency(retriever, poses, commands, count)
            one = single_latency(retriever, poses, commands, count // 4, batch_of_one=True)[2]
            tries = 5 if strategy == "intention" else 2
            rate = batch_rate(retriever, poses, commands, args.batch, tries)
            fresh = batch_rate(retriever, poses, commands, args.batch, tries, reuse=False)
            threads = batch_rate(retriever, poses, commands, args.batch, tries, workers=2)
            filled = retriever.retrieve_batch(poses[:2000], commands[:2000]).mask.mean()
            select = selection_ms(retriever, poses, commands, args.batch, tries)
            results[(dtype, strategy)] = (median, p99, rate, cpu_median, cpu_p99, select)
            latency_rows.append(
                [
                    strategy,
                    dtype,
                    f"{init_s:.2f}",
                    f"{median:.3f}",
                    f"{p99:.3f}",
                    f"{cpu_median:.3f}",
                    f"{cpu_p99:.3f}",
                    f"{one:.3f}",
                    f"{median * 1e3 / calibration:.0f}",
                    f"{rate:,.0f}",
                    f"{fresh:,.0f}",
                    f"{threads:,.0f}",
                    f"{rate / ceiling:.2f}",
                    f"{select:.4f}",
                    f"{PAPER_MS / median:.0f}x",
                    f"{filled:.2f}",
                ]
            )
    table(
        f"Retrieval on Berlin (N=20; batches of {args.batch}; 'ceiling' = q/s of the "
        "embedding gather alone)",
        [
            "strategy",
            "bank",
            "init s",
            "median ms",
            "p99 ms",
            "cpu median ms",
            "cpu p99 ms",
            "batch of 1 cpu ms",
            "median / numpy call",
            "batched q/s",
            "q/s fresh out",
            "q/s 2 threads",
            "of ceiling",
            "select cpu ms/q",
            "vs paper 3.7 ms",
            "slots filled",
        ],
        latency_rows,
    )

    median, p99, rate, _, _, _ = results[("float32", "intention")]
    checks = {
        "median <= 0.1 ms": median <= TARGET_MEDIAN_MS,
        "p99 <= 0.3 ms": p99 <= TARGET_P99_MS,
        "batched >= 20k q/s": rate >= TARGET_QPS,
        "proximity batched <= 0.2 ms/query": 1e3 / results[("float32", "proximity")][2]
        <= TARGET_PROXIMITY_MS,
        "proximity selection <= 0.2 ms/query": results[("float32", "proximity")][5]
        <= TARGET_PROXIMITY_MS,
        "int8 <= 1/3.9 of f32": embedding_sizes["int8"] / embedding_sizes["float32"]
        <= TARGET_INT8_RATIO,
        "int8 cosine >= 0.999": cosines["int8"] >= TARGET_COSINE,
    }

    # ------------------------------------------------------------- synthetic grids, 64-d
    if not args.quick:
        built = {}
        info = {}
        for label, number in GRID_SIZES.items():
            path, gen_s = timed(
                netgenerate,
                work,
                "grid",
                grid_number=number,
                grid_length=200.0,
                name=f"grid_{number}",
            )
            big, parse_s = timed(LaneGraph.from_sumo, path)
            path.unlink()
            big_bank, build_s = timed(
                MemoryBank.build,
                big,
                random_encoder(64),
                blank_renderer,
                batch_size=65536,
                progress=False,
            )
            folder = work / f"grid_{label}"
            big_bank.save(folder)
            del big_bank
            fast = open_ms(folder, "size")
            loaded = MemoryBank.load(folder, verify="size")
            retriever, init_s = timed(Retriever, big, loaded)
            grid_poses, grid_commands = sample_poses(big, 20_000, seed=1)
            built[label] = (retriever, grid_poses, grid_commands)
            info[label] = [
                label,
                f"{loaded.num_nodes:,}",
                f"{big.num_lanes:,}",
                f"{gen_s + parse_s:.1f}",
                f"{build_s:.1f}",
                f"{init_s:.1f}",
                f"{fast:.2f}",
            ]
        # Sizes take turns in short rounds, so a change in machine load hits all of them.
        latencies = {label: [] for label in built}
        rates = {label: [] for label in built}
        for retriever, grid_poses, grid_commands in built.values():
            single_latency(retriever, grid_poses, grid_commands, 1)  # warm-up
        for round_index in range(20):
            for label, (retriever, grid_poses, grid_commands) in built.items():
                begin = round_index * (repeats // 20)
                for i in range(begin, begin + repeats // 20):
                    pose, command = grid_poses[i % len(grid_poses)], int(grid_commands[i % 20_000])
                    start = time.perf_counter()
                    retriever.retrieve(*pose, command)
                    latencies[label].append(time.perf_counter() - start)
            if round_index % 4 == 0:
                for label, (retriever, grid_poses, grid_commands) in built.items():
                    rates[label].append(
                        batch_rate(retriever, grid_poses, grid_commands, args.batch, 1)
                    )
        grid_rows = []
        medians = {}
        for label in built:
            times = np.array(latencies[label])
            medians[label] = float(np.median(times) * 1e3)
            grid_rows.append(
                info[label]
                + [
                    f"{medians[label]:.3f}",
                    f"{np.percentile(times, 99) * 1e3:.3f}",
                    f"{np.median(rates[label]):,.0f}",
                ]
            )
        table(
            "Synthetic netgenerate grids (200 m blocks, 64-d float32 banks; sizes timed in "
            "alternating rounds)",
            [
                "size",
                "nodes",
                "lanes",
                "net s",
                "bank s",
                "init s",
                "open ms (size)",
                "median ms",
                "p99 ms",
                "batched q/s",
            ],
            grid_rows,
        )
        spread = max(medians.values()) / min(medians.values())
        print(
            f"latency spread 1e4 -> 1e6 nodes: {spread:.2f}x "
            f"(1e6 / 1e4: {medians['1e6'] / medians['1e4']:.2f})"
        )
        checks["flat within 1.5x"] = spread <= TARGET_FLAT
        checks["open 1e6 <= 100 ms"] = float(info["1e6"][6]) <= TARGET_OPEN_MS
        del built

    print("\ntargets: " + "; ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in checks.items()))
    median, p99, rate, cpu_median, cpu_p99, _ = results[("float32", "intention")]
    proximity = results[("float32", "proximity")]
    print(
        f"summary: Berlin intention retrieval median {median:.3f} ms, p99 {p99:.3f} ms "
        f"(CPU time {cpu_median:.3f} / {cpu_p99:.3f} ms; {PAPER_MS / median:.0f}x under the "
        f"paper's 3.7 ms), batched {rate:,.0f} q/s; proximity one query {proximity[0]:.3f} ms, "
        f"batched {1e3 / proximity[2]:.3f} ms/query (node selection {proximity[5]:.4f} ms "
        f"CPU); "
        f"{sum(checks.values())}/{len(checks)} targets met (machine load "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
