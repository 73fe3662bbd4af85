"""Benchmark of the scenes pipeline on the shipped Berlin network (CPU).

Measures, each stage separately: SUMO simulation (libsumo), token extraction, onboard
rendering (with and without occluding vehicles), street-view rendering and encoding
(with the encoder's achieved GFLOP/s as a share of a float32 matmul in the same run), and
the end-to-end split generation. Prints a table and one summary line; asserts nothing.

Run: python bench/scenes.py [--tokens 300] [--views 1024]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

# This script is named like the package it measures: import the package, not this file.
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _timed(fn, repeats: int = 1):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


def _encoder_flops(size: int) -> float:
    """Multiply-adds x 2 of the random conv encoder on one size x size image."""
    from scenes.encoder import _LAYERS, EMBEDDING_DIM

    flops, channels, side = 0.0, 3, size
    for out, kernel, stride in _LAYERS:
        side = -(-side // stride)
        flops += 2.0 * side * side * kernel * kernel * channels * out
        channels = out
    return flops + 2.0 * 4 * channels * EMBEDDING_DIM


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, default=300)
    parser.add_argument("--views", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    args = parser.parse_args()

    import jax
    import libsumo  # noqa: F401
    import shapely

    from roads import LaneGraph, berlin_network
    from roads.roadmap import RoadMap
    from scenes.encoder import make_encoder
    from scenes.generate import SplitConfig, generate_split
    from scenes.observation import ObservationConfig, pixel_grid, render_observation
    from scenes.street_view import make_renderer
    from scenes.tokens import (
        TokenConfig,
        driven_lanes,
        ego_state_series,
        make_token,
        token_window_valid,
    )
    from scenes.traffic import TrafficConfig, simulate
    from scenes.world import world_raster

    network = berlin_network()
    rows: list[tuple[str, str, str]] = []
    load_s, roadmap = _timed(lambda: RoadMap.from_sumo(network))
    raster_s, world = _timed(lambda: world_raster(roadmap))
    rows.append(
        ("road map (lanes, polygons)", f"{load_s:.2f} s", f"{roadmap.graph.num_lanes} lanes")
    )
    rows.append(("world raster 0.25 m", f"{raster_s:.2f} s", f"{world.classes.shape}"))

    traffic = TrafficConfig(duration_s=args.duration, insert_rate_per_s=1.5, seed=0)
    sim_s, log = _timed(lambda: simulate(network, traffic))
    steps = len(log.times)
    vehicle_steps = int(log.valid.sum())
    rows.append(
        (
            "simulation (libsumo, 0.1 s)",
            f"{steps / sim_s:.0f} steps/s",
            f"{vehicle_steps / sim_s:.0f} vehicle-steps/s, {len(log.vehicle_ids)} vehicles",
        )
    )

    config = TokenConfig()
    candidates = [
        (v, float(t))
        for v in range(len(log.vehicle_ids))
        for t in np.arange(20.0, args.duration - 5.0, 0.5)
        if token_window_valid(log, v, float(t), config)
    ]
    rng = np.random.default_rng(0)
    pick = [candidates[i] for i in rng.permutation(len(candidates))[: args.tokens]]
    cache = {v: (ego_state_series(log, v), driven_lanes(log, roadmap, v)) for v, _ in pick}
    extract_s, tokens = _timed(
        lambda: [
            make_token(log, roadmap, v, t, config, states=cache[v][0], lanes=cache[v][1])
            for v, t in pick
        ]
    )
    token_rate = len(tokens) / extract_s
    # Simulation cost per token: a token is 2 Hz of one vehicle, so one logged vehicle-second
    # yields two candidate tokens.
    sim_tokens_per_s = (vehicle_steps * log.step_s * 2) / sim_s
    rows.append(("token extraction", f"{token_rate:.0f} tokens/s", f"{len(tokens)} tokens"))
    rows.append(
        (
            "simulation, as tokens",
            f"{sim_tokens_per_s:.0f} tokens/s",
            "candidate 2 Hz frames simulated per second",
        )
    )

    obs = ObservationConfig()
    grid = pixel_grid(obs)
    now = 3

    def render_all(with_agents: bool):
        out = []
        for token in tokens:
            valid = token.agent_valid[now] if with_agents else np.zeros_like(token.agent_valid[now])
            out.append(
                render_observation(
                    world,
                    token.ego_pose,
                    token.agent_boxes[now][valid],
                    token.light_states[now],
                    obs,
                    grid,
                )
            )
        return out

    render_s, _ = _timed(lambda: render_all(True))
    bare_s, _ = _timed(lambda: render_all(False))
    rows.append(
        (
            "onboard raster 64x64 (occlusion)",
            f"{len(tokens) / render_s:.0f} images/s",
            f"{render_s / bare_s:.2f}x the time without vehicles",
        )
    )

    graph = LaneGraph.from_sumo(network)
    render = make_renderer(graph, network)
    poses = np.concatenate([graph.vertices, graph.vertex_heading[:, None]], axis=1)
    poses = poses[rng.permutation(len(poses))[: args.views]]
    view_s, views = _timed(lambda: render(poses), repeats=3)
    rows.append(("street view 64x64 render", f"{len(poses) / view_s:.0f} images/s", ""))
    encode = make_encoder()
    encode(views[:8])  # compile
    encode_s, _ = _timed(lambda: encode(views), repeats=3)
    padded = -(-len(views) // 256) * 256
    gflops = _encoder_flops(64) * padded / encode_s / 1e9
    a = jax.random.normal(jax.random.key(0), (2048, 2048), dtype=np.float32)
    matmul = jax.jit(lambda x: x @ x)
    matmul(a).block_until_ready()
    mm_s, _ = _timed(lambda: matmul(a).block_until_ready(), repeats=5)
    ceiling = 2 * 2048**3 / mm_s / 1e9
    rows.append(
        (
            "street view encode (768-d)",
            f"{len(views) / encode_s:.0f} images/s",
            f"{gflops:.1f} GFLOP/s = {gflops / ceiling:.0%} of matmul {ceiling:.0f} GFLOP/s",
        )
    )

    with tempfile.TemporaryDirectory() as folder:
        split = SplitConfig(split="bench", seed=0, tokens=args.tokens, window_s=(20.0, 60.0))
        gen_s, _ = _timed(
            lambda: generate_split(network, split, os.path.join(folder, "s"), progress=False)
        )
    rows.append(
        (
            "generate_split end to end",
            f"{args.tokens / gen_s:.0f} tokens/s",
            f"{gen_s:.1f} s for {args.tokens} tokens (incl. map, simulation, checksums)",
        )
    )

    width = max(len(r[0]) for r in rows)
    print(
        f"scenes benchmark on Berlin ({roadmap.graph.num_lanes} lanes), CPU: {_cpu()}, "
        f"{os.cpu_count()} cores; numpy {np.__version__}, jax {jax.__version__}, "
        f"shapely {shapely.__version__}; machine shared with other jobs (noisy)"
    )
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>18}  {note}")
    per_token_ms = 1000 * (1 / token_rate + 1 / (len(tokens) / render_s))
    bank_min = (
        graph.lane_length.sum()
        / 5.0
        * (1 / (len(poses) / view_s) + 1 / (len(views) / encode_s))
        / 60
    )
    print(
        f"summary: {args.tokens / gen_s:.0f} tokens/s end to end ({per_token_ms:.1f} ms per token "
        f"for extraction + raster), street views {len(views) / encode_s:.0f}/s encoded; "
        f"Berlin bank (~{graph.lane_length.sum() / 5:.0f} nodes) ~{bank_min:.1f} min"
    )


if __name__ == "__main__":
    main()
