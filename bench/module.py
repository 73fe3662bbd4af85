"""Benchmark of the memory augmentation module (BENCHMARKS.md, "module" rows).

Prints, for Q=65 (batch 1, 16, 64) and Q=1025 (batch 1), N=20, default Config: compile
time, median and p90 latency of the jitted eval-mode apply, achieved GFLOP/s and its
fraction of a float32 2048^3 matmul measured in the same process, and the same
computation in PyTorch (an independent torch implementation of the module, eval mode,
no grad) as a ratio. Run: `.venv/bin/python bench/module.py [--rounds 15 --calls 8] [--threads 1]`.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=15, help="interleaved rounds per case")
    parser.add_argument("--calls", type=int, default=8, help="module calls per round")
    parser.add_argument(
        "--threads", type=int, default=0,
        help="1: single-threaded XLA and torch (steadier on a loaded machine); 0: defaults",
    )  # fmt: skip
    return parser.parse_args()


ARGS = parse_args()
if ARGS.threads == 1:  # must be set before XLA starts
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )

import flax  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import prioreye_jax as pe  # noqa: E402
from prioreye_jax.convert import to_torch_state_dict  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_convert_reference import TorchMemoryModule  # noqa: E402

CASES = [(65, 1), (65, 16), (65, 64), (1025, 1)]  # (Q, batch); LTF Q=65, GTRS-Dense Q=1025
SLOTS = 20  # N, MODULE.md default
TARGET_MS = {(65, 1): 0.8, (65, 64): 25.0, (1025, 1): 3.0}  # BENCHMARKS.md
TARGET_TORCH_RATIO = {(65, 1): 2.0, (65, 64): 1.6, (1025, 1): 1.5}  # BENCHMARKS.md
COMPILE_TARGET_S = 5.0  # BENCHMARKS.md
TARGET_MATMUL_FRACTION = 0.75  # BENCHMARKS.md, Q=65 batch 64


def module_flops(config: pe.Config, queries: int, slots: int) -> float:
    """Multiply-adds x 2 of one sample (matmuls only), as BENCHMARKS.md counts them."""
    d, dm, t = config.dim, config.prior_dim, config.num_persistent + slots
    phi = 2 * slots * dm * d + 2 * slots * 3 * d * d
    attention = 2 * queries * d * d + 2 * t * d * 2 * d + 2 * 2 * queries * t * d
    attention += 2 * queries * d * d
    gate = 2 * queries * config.gate_inputs * config.gate_hidden
    gate += 2 * queries * config.gate_hidden * d
    return float(phi + attention + gate)


def time_call(call, *args) -> float:
    """Wall time in milliseconds of one `call(*args)` (which must block until done)."""
    start = time.perf_counter()
    call(*args)
    return (time.perf_counter() - start) * 1e3


def run_ours(compiled, params, state, inputs) -> None:
    compiled(params, state, *inputs)[0].block_until_ready()


def run_torch(module, inputs) -> None:
    with torch.inference_mode():
        module(*inputs)


def run_matmul(matmul, a, b) -> None:
    matmul(a, b).block_until_ready()


MATMUL_SIZE = 2048


def matmul_setup():
    """A jitted float32 2048^3 matmul: the machine's practical ceiling."""
    key_a, key_b = jax.random.split(jax.random.key(0))
    a = jax.random.normal(key_a, (MATMUL_SIZE, MATMUL_SIZE), np.float32)
    b = jax.random.normal(key_b, (MATMUL_SIZE, MATMUL_SIZE), np.float32)
    matmul = jax.jit(lambda x, y: x @ y)
    run_matmul(matmul, a, b)
    return matmul, a, b


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def p90(values: list[float]) -> float:
    return float(np.percentile(values, 90))


def main() -> None:
    args = ARGS
    if args.threads == 1:
        torch.set_num_threads(1)

    config = pe.Config()
    params, state = pe.init(jax.random.key(0), config)
    torch_module = TorchMemoryModule()
    torch_module.load_state_dict(
        {k: torch.from_numpy(v) for k, v in to_torch_state_dict(params, state).items()}
    )
    torch_module.eval()
    apply = jax.jit(pe.apply)

    print(
        f"CPU: {cpu_name()}, {os.cpu_count()} cores; jax {jax.__version__} "
        f"({jax.devices()[0].platform}), flax {flax.__version__}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), numpy {np.__version__}; XLA "
        f"{'single-threaded' if args.threads == 1 else 'default threads'}"
    )
    print(f"config: D={config.dim} Dm={config.prior_dim} K={config.num_persistent} "
          f"heads={config.num_heads} N={SLOTS}, float32, eval mode")  # fmt: skip
    matmul = matmul_setup()
    matmul_flop = 2 * MATMUL_SIZE**3
    print(
        f"{args.rounds} rounds per case; each round times {args.calls} module calls, "
        f"{max(1, args.calls // 4)} torch calls and one 2048^3 matmul back to back, so that "
        "ratios compare runs under the same machine load"
    )
    print()
    header = (
        f"{'Q':>5} {'batch':>5} {'compile s':>9} {'median ms':>9} {'p90 ms':>8} "
        f"{'GFLOP/s':>8} {'of matmul':>9} {'torch ms':>9} {'vs torch':>8} {'target':>16}"
    )
    print(header)
    print("-" * len(header))
    rng = np.random.default_rng(0)
    verdicts, ceilings = [], []
    for queries, batch in CASES:
        S = rng.normal(size=(batch, queries, config.dim)).astype(np.float32)
        V = rng.normal(size=(batch, SLOTS, config.prior_dim)).astype(np.float32)
        X = rng.uniform(-50, 50, size=(batch, SLOTS, 2)).astype(np.float32)
        mask = np.ones((batch, SLOTS), bool)
        mask[:, -3:] = False  # a few padded slots, as the retriever returns them
        V[:, -3:] = 0.0
        inputs = [jax.device_put(a) for a in (S, V, X, mask)]
        torch_inputs = [torch.from_numpy(a) for a in (S, V, X, mask)]

        start = time.perf_counter()
        compiled = apply.lower(params, state, *inputs).compile()
        compile_s = time.perf_counter() - start
        for _ in range(3):  # warm-up
            run_ours(compiled, params, state, inputs)
            run_torch(torch_module, torch_inputs)
        ours, theirs, ratios, fractions, round_ceilings = [], [], [], [], []
        flop = module_flops(config, queries, SLOTS) * batch
        for _ in range(args.rounds):
            round_ours = [
                time_call(run_ours, compiled, params, state, inputs) for _ in range(args.calls)
            ]
            round_theirs = [
                time_call(run_torch, torch_module, torch_inputs)
                for _ in range(max(1, args.calls // 4))
            ]
            matmul_ms = time_call(run_matmul, *matmul)
            ours += round_ours
            theirs += round_theirs
            ratios.append(statistics.median(round_theirs) / statistics.median(round_ours))
            ceiling_round = matmul_flop / matmul_ms * 1e-6  # GFLOP/s
            round_ceilings.append(ceiling_round)
            fractions.append(flop / statistics.median(round_ours) * 1e-6 / ceiling_round)
        ceilings += round_ceilings
        median, torch_median = statistics.median(ours), statistics.median(theirs)
        ratio = statistics.median(ratios)
        gflops = flop / median * 1e-6
        target = TARGET_MS.get((queries, batch))
        met = ""
        if target is not None:
            met = f"<={target:g}ms {'met' if median <= target else 'MISSED'}"
            verdicts.append(median <= target)
            verdicts.append(ratio >= TARGET_TORCH_RATIO[(queries, batch)])
        if (queries, batch) == (65, 64):
            verdicts.append(statistics.median(fractions) >= TARGET_MATMUL_FRACTION)
        verdicts.append(compile_s <= COMPILE_TARGET_S)
        print(
            f"{queries:>5} {batch:>5} {compile_s:>9.2f} {median:>9.3f} {p90(ours):>8.3f} "
            f"{gflops:>8.1f} {statistics.median(fractions):>9.0%} {torch_median:>9.3f} "
            f"{ratio:>7.2f}x {met:>16}"
        )
    ceiling = statistics.median(ceilings)
    print()
    print(
        f"float32 2048^3 matmul (jax, measured between rounds): median {ceiling:.1f} GFLOP/s, "
        f"range {min(ceilings):.1f} - {max(ceilings):.1f}"
    )
    print(
        "ratio targets: batch 1 >= 2x torch, batch 64 >= 1.6x torch and >= 75% of matmul, "
        "Q=1025 >= 1.5x torch; 'of matmul' and 'vs torch' are medians of per-round ratios"
    )
    print(
        f"summary: {sum(verdicts)}/{len(verdicts)} targets met (latency, ratio vs torch, "
        f"fraction of matmul, compile <= {COMPILE_TARGET_S:g} s); matmul ceiling "
        f"{ceiling:.0f} GFLOP/s; timings on a shared machine, compare ratios"
    )


if __name__ == "__main__":
    main()
