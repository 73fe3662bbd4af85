"""Training speed on this machine: `python -m train.benchmark [--size demo] [--steps 10]
[--variant planner.encoder=conv]`.

Builds a small real dataset in a temporary folder (netgenerate grid, SUMO traffic, bank
with 768-d embeddings), then times, for the baseline and +PriorEye at the chosen size:
compile time of the train step, median step time after compilation, samples per second,
and the CPU time of building one batch (memmap reads + numpy retrieval). The timed steps
of the configs alternate, one step each per round, so that load on a shared machine falls
on all of them alike; the summary line gives the module's training overhead (median of
the per-round CPU-time ratios, against its target) and whether the input pipeline keeps
up with the step.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import statistics
import tempfile
import time

import jax
import numpy as np

from roads import netgenerate
from scenes.generate import SplitConfig, generate_split
from scenes.split import open_split
from scenes.street_view import build_bank
from train import parallel
from train.config import load_file, override
from train.experiment import build_experiment
from train.pipeline import build_batch, make_retriever, step_indices
from train.planners.vocabulary_scores import METRICS, VocabularyTargets
from train.trainer import resolve, with_vocabulary

# Target for the +PriorEye step's CPU time over the baseline's, demo size.
TARGET_OVERHEAD = 1.1


def _matmul_gflops(size: int = 1024, repeats: int = 5) -> float:
    a = jax.numpy.ones((size, size), jax.numpy.float32)
    matmul = jax.jit(lambda x: x @ x)
    matmul(a).block_until_ready()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        matmul(a).block_until_ready()
        times.append(time.perf_counter() - start)
    return 2 * size**3 / statistics.median(times) / 1e9


def _data(root: pathlib.Path, tokens: int) -> tuple[pathlib.Path, pathlib.Path]:

    net = netgenerate(root, "grid", grid_number=4, grid_length=100)
    split = SplitConfig(split="bench", seed=0, tokens=tokens, window_s=(10.0, 60.0))
    generate_split(net, split, root / "split", progress=False)
    build_bank(net, root / "bank", size=32, progress=False)
    return root / "split", root / "bank"


def _synthetic_vocabulary(built, tokens: int):
    """The scoring planner's state with a random vocabulary and random EPDMS targets of its
    size: a step's time does not depend on their values, and the benchmark split is too
    small for a k-means vocabulary of the demo's 256 entries (whose real targets would
    take V x T scorings)."""

    config = built.config
    rng = np.random.default_rng(0)
    shape = (config.vocabulary.size, config.planner.num_poses, 3)
    vocabulary = (rng.normal(size=shape) * [10.0, 3.0, 0.3]).astype(np.float32)
    scores = rng.uniform(size=(tokens, shape[0], len(METRICS))).astype(np.float32)
    targets = VocabularyTargets(scores=scores, valid=np.ones(tokens, bool), folder=None)
    return with_vocabulary(built, vocabulary), targets


def _prepare_config(
    path: str,
    size: str,
    steps: int,
    split_dir,
    bank_dir,
    fast_compile: bool,
    overrides: list[str] = (),
) -> dict:
    """Build, compile and warm up one config's train step; time building its batches."""

    config = load_file(f"{path}:{size}")
    config = dataclasses.replace(config, fast_compile=fast_compile)
    for assignment in overrides:
        config = override(config, assignment)
    split = open_split(split_dir)
    retriever = None
    if config.planner.use_priors:
        retriever = make_retriever(config.data, split, bank_dir)
    config = resolve(config, split, retriever)
    built = build_experiment(config)
    tokens = len(split.arrays["ego_pose"])
    size_b = config.data.batch_size
    targets = None
    if config.planner.family == "gtrs":
        state, targets = _synthetic_vocabulary(built, tokens)
    else:
        state = built.initial_state()

    def batch(step: int):
        indices = step_indices(tokens, size_b, seed=0, step=step)
        return build_batch(split, indices, retriever, vocabulary_targets=targets)

    build_times = []
    for step in range(steps):
        start = time.process_time()
        batch(step)
        build_times.append(time.process_time() - start)
    first = parallel.shard_batch(batch(0), built.mesh)
    start = time.perf_counter()
    compiled = built.train_step.lower(state, first).compile()
    compile_s = time.perf_counter() - start
    state, metrics = compiled(state, first)
    jax.block_until_ready(metrics)
    return {
        "compiled": compiled,
        "state": state,
        "batches": [parallel.shard_batch(batch(step), built.mesh) for step in range(1, steps + 1)],
        "batch": size_b,
        "compile_s": compile_s,
        "batch_build_ms": 1e3 * statistics.median(build_times),
        "params": sum(x.size for x in jax.tree.leaves(state.params)),
        "step_times": [],
        "cpu_times": [],
    }


def _time_interleaved(prepared: dict[tuple[str, str], dict], steps: int) -> None:
    """Time `steps` train steps of every prepared config in turn (one step each per round),
    so that load on a shared machine falls on all of them alike."""
    for step in range(steps):
        for run in prepared.values():
            start, cpu_start = time.perf_counter(), time.process_time()
            run["state"], metrics = run["compiled"](run["state"], run["batches"][step])
            jax.block_until_ready(metrics)
            run["step_times"].append(time.perf_counter() - start)
            run["cpu_times"].append(time.process_time() - cpu_start)
    for run in prepared.values():
        step_s = statistics.median(run["step_times"])
        run["step_ms"] = 1e3 * step_s
        run["p90_ms"] = 1e3 * float(np.percentile(run["step_times"], 90))
        run["cpu_ms"] = 1e3 * statistics.median(run["cpu_times"])
        run["samples_per_s"] = run["batch"] / step_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", default="demo", choices=("tiny", "demo", "paper"))
    parser.add_argument("--steps", type=int, default=10, help="timed steps per config")
    parser.add_argument("--tokens", type=int, default=128, help="tokens of the bench split")
    parser.add_argument(
        "--fast-compile",
        action="store_true",
        help="compile at XLA backend optimisation level 0 (TrainConfig)",
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="KEY=VALUE[,...]",
        help="also time both configs with these overrides, on the same data "
        "in the same run, e.g. --variant planner.encoder=conv (repeatable)",
    )
    args = parser.parse_args()
    root = pathlib.Path(__file__).resolve().parents[1]
    variants = [("", [])] + [(v, v.split(",")) for v in args.variant]
    with tempfile.TemporaryDirectory() as folder:
        split_dir, bank_dir = _data(pathlib.Path(folder), args.tokens)
        gflops = _matmul_gflops()
        rows = {
            (name, label): _prepare_config(
                str(root / f"train/configs/{name}.py"),
                args.size,
                args.steps,
                split_dir,
                bank_dir,
                args.fast_compile,
                overrides,
            )
            for label, overrides in variants
            for name in ("baseline", "prioreye")
        }
        _time_interleaved(rows, args.steps)
    print(
        f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__}, devices {jax.device_count()}, "
        f"matmul 1024^3 {gflops:.0f} GFLOP/s (same run), "
        f"load average {os.getloadavg()[0]:.1f} at the end"
    )
    print(
        f"{'config':<10} {'variant':<24} {'batch':>5} {'params':>9} {'compile s':>9} "
        f"{'step ms':>8} {'p90 ms':>7} {'CPU ms':>7} {'samples/s':>9} {'batch build ms':>14}"
    )
    for (name, label), row in rows.items():
        print(
            f"{name:<10} {label or 'config':<24} {row['batch']:>5} {row['params']:>9,} "
            f"{row['compile_s']:>9.1f} {row['step_ms']:>8.1f} {row['p90_ms']:>7.1f} "
            f"{row['cpu_ms']:>7.1f} {row['samples_per_s']:>9.1f} "
            f"{row['batch_build_ms']:>14.1f}"
        )
    print(
        "step ms: median wall time of a step; CPU ms: its median process CPU time (all "
        "threads), less sensitive to other load on the machine"
    )
    for label, _ in variants[1:]:
        ratio = rows[("baseline", label)]["cpu_ms"] / rows[("baseline", "")]["cpu_ms"]
        print(f"variant {label}: baseline step CPU time {ratio:.2f}x the config's")
    base, prior = rows[("baseline", "")], rows[("prioreye", "")]
    overhead = prior["step_ms"] / base["step_ms"]
    # Steps alternate between the configs, so each pair of neighbours saw the same load.
    cpu_overhead = statistics.median(
        p / b for p, b in zip(prior["cpu_times"], base["cpu_times"], strict=True)
    )
    feed = prior["batch_build_ms"] / prior["step_ms"]
    verdict = "met" if cpu_overhead <= TARGET_OVERHEAD else "MISSED"
    print(
        f"summary: size {args.size}, fast_compile={args.fast_compile}: +PriorEye "
        f"step {cpu_overhead:.2f}x the baseline's in CPU time (target <= {TARGET_OVERHEAD:g}x: "
        f"{verdict}), {overhead:.2f}x in wall time; a batch (with retrieval) takes {feed:.2f}x a "
        f"step ({'keeps up with one prefetch thread' if feed < 1 else 'is the bottleneck'})"
    )


if __name__ == "__main__":
    main()
