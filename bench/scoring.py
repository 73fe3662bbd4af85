"""EPDMS scorer throughput: tokens scored per second per core, with the share per stage.

Full score per token: PDM-Closed reference (15 proposals, 5 s), LQR + bicycle simulation
of the agent, the human log and the agent's previous plan, the nine sub-metrics and the
human filter. Scenes are built by construction at realistic sizes (~50 objects, ~100 map
polygons, a signalised junction). Run: ``python bench/scoring.py [--tokens 60]``.
"""

from __future__ import annotations

import os

# One core: the target is per core, and the machine is shared.
for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import shapely  # noqa: E402

from eval.scoring import RedLights, Scene, score_token  # noqa: E402
from eval.scoring import synthetic as syn  # noqa: E402
from eval.scoring.inputs import ObjectKind  # noqa: E402

TARGET_TOKENS_PER_SECOND = 100.0  # the project's benchmark target, per core


def build_scene(index: int, rng: np.random.Generator) -> tuple[Scene, np.ndarray, np.ndarray]:
    """One token: ~100 map polygons, 50 objects, a red light; a plan and a previous plan."""
    junction = (70.0, 90.0)
    areas, route = syn.straight_road(junction=junction, segments=12)
    specs = []
    for number in range(50):
        forward = number % 2 == 0
        x = rng.uniform(-50.0, 250.0)
        speed = rng.uniform(0.0, 14.0)
        kind = ObjectKind.STATIC if number % 10 == 9 else ObjectKind.VEHICLE
        if kind == ObjectKind.STATIC:
            speed = 0.0
        specs.append({
            "id": f"obj{number}",
            "x": x if abs(x) > 12.0 else x + 25.0,  # nobody overlaps the ego at t = 0
            "y": (-0.5 if forward else 0.5) * syn.LANE_WIDTH + rng.normal(0.0, 0.2),
            "heading": 0.0 if forward else np.pi,
            "vx": speed if forward else -speed,
            "kind": kind,
        })
    polygon = areas.lanes[list(areas.lane_ids).index(":junction_fwd")]
    lights = RedLights(times=np.arange(9) * 0.5, lane_ids=(":junction_fwd",),
                       polygons=np.array([polygon], dtype=object),
                       red=(np.arange(9) < rng.integers(0, 9))[None])
    speed = rng.uniform(6.0, 13.0)
    scene = Scene(
        token=f"bench{index}",
        map=areas,
        route=route,
        objects=syn.moving_objects(specs),
        red_lights=lights,
        ego=syn.constant_speed_history(speed),
        human_poses=syn.constant_speed_plan(speed),
    )
    t = 0.5 * np.arange(1, 9)
    accel = rng.uniform(-2.0, 1.0)
    lateral = rng.uniform(-0.8, 0.8)
    plan = np.stack([speed * t + 0.5 * accel * t**2, lateral * np.clip(t / 2, 0, 1),
                     np.zeros(8)], -1)
    previous = syn.constant_speed_plan(speed)
    return scene, plan, previous


def matmul_gflops(size: int = 512, repeats: int = 5) -> float:
    """Achieved float32 matmul GFLOP/s in this process (a load indicator for the table)."""
    a = np.ones((size, size), np.float32)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    tokens = [build_scene(i, rng) for i in range(args.tokens)]
    scene0 = tokens[0][0]
    polygons = len(scene0.map.lanes) + len(scene0.map.roadblocks) + len(scene0.map.intersections)

    for scene, plan, previous in tokens[:3]:  # warm-up (caches, imports)
        score_token(scene, plan, previous_poses=previous)

    rates, wall_rates, stage_totals = [], [], {}
    for _ in range(args.repeats):
        timings: dict[str, float] = {}
        start, start_cpu = time.perf_counter(), time.process_time()
        for scene, plan, previous in tokens:
            row = score_token(scene, plan, previous_poses=previous, timings=timings)
            if not row.valid:
                raise SystemExit(f"benchmark token failed: {row.error}")
        cpu = time.process_time() - start_cpu
        wall = time.perf_counter() - start
        rates.append(len(tokens) / cpu)
        wall_rates.append(len(tokens) / wall)
        for name, value in timings.items():  # CPU seconds per stage
            stage_totals[name] = stage_totals.get(name, 0.0) + value
    gflops = matmul_gflops()

    print(f"EPDMS scorer, {len(tokens)} tokens x {args.repeats} runs, 1 thread")
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"shapely {shapely.__version__}, cpu {platform.processor() or platform.machine()}, "
          f"load avg {os.getloadavg()[0]:.1f}, fp32 matmul 512^3 {gflops:.0f} GFLOP/s")
    print(f"scene: {scene0.objects.num_objects} objects, {polygons} map polygons, "
          f"1 red-light polygon, 15 PDM-Closed proposals + 3 simulated plans")
    total = sum(stage_totals.values())
    print(f"{'stage':<14}{'cpu ms/token':>13}{'share':>8}")
    metrics = ["map_areas", "nc", "dac_ddc", "tlc", "ep", "ttc", "lk", "hc"]
    groups = {
        "prepare": ["prepare"],
        "simulation": ["simulation"],
        "ref:proposals": ["reference_proposals"],
        "ref:scoring": [f"reference_{m}" for m in metrics],
        "map areas": ["map_areas"],
        "NC": ["nc"],
        "DAC+DDC": ["dac_ddc"],
        "TLC": ["tlc"],
        "EP": ["ep"],
        "TTC": ["ttc"],
        "LK": ["lk"],
        "HC": ["hc"],
        "EC": ["ec"],
    }
    per_token = len(tokens) * args.repeats
    for label, names in groups.items():
        value = sum(stage_totals.get(n, 0.0) for n in names)
        print(f"{label:<14}{1e3 * value / per_token:>13.2f}{100 * value / total:>7.1f}%")
    print("(ref:* = PDM-Closed: building its 15 proposals, and scoring them; the metric rows"
          " below score agent + PDM-Closed's choice + human together; simulation covers all"
          " 18 plans in one batch)")
    median = float(np.median(rates))
    print(f"wall clock: {np.median(wall_rates):.1f} tokens/s (shared machine, see load)")
    print(f"summary: {median:.1f} tokens/s per core (CPU time, median of {args.repeats}), "
          f"{1e3 / median:.1f} ms/token, {median / TARGET_TOKENS_PER_SECOND:.2f}x the "
          f"{TARGET_TOKENS_PER_SECOND:.0f} tokens/s target")


if __name__ == "__main__":
    main()
