"""EPDMS scorer throughput: tokens scored per second per core, with the share per stage.

Full score per token: PDM-Closed reference (15 proposals scored over 4 s), LQR + bicycle
simulation of the agent, the human log and the agent's previous plan, the nine sub-metrics and the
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

from eval.scoring import (  # noqa: E402
    RedLights,
    Scene,
    prepare_token,
    score_token,
    score_tokens,
)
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
        specs.append(
            {
                "id": f"obj{number}",
                "x": x if abs(x) > 12.0 else x + 25.0,  # nobody overlaps the ego at t = 0
                "y": (-0.5 if forward else 0.5) * syn.LANE_WIDTH + rng.normal(0.0, 0.2),
                "heading": 0.0 if forward else np.pi,
                "vx": speed if forward else -speed,
                "kind": kind,
            }
        )
    polygon = areas.lanes[list(areas.lane_ids).index(":junction_fwd")]
    lights = RedLights(
        times=np.arange(9) * 0.5,
        lane_ids=(":junction_fwd",),
        polygons=np.array([polygon], dtype=object),
        red=(np.arange(9) < rng.integers(0, 9))[None],
    )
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
    plan = np.stack(
        [speed * t + 0.5 * accel * t**2, lateral * np.clip(t / 2, 0, 1), np.zeros(8)], -1
    )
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
    load_before = os.getloadavg()
    rng = np.random.default_rng(0)
    tokens = [build_scene(i, rng) for i in range(args.tokens)]
    scene0 = tokens[0][0]
    polygons = len(scene0.map.lanes) + len(scene0.map.roadblocks) + len(scene0.map.intersections)

    for scene, plan, previous in tokens[:3]:  # warm-up (caches, imports)
        score_token(scene, plan, previous_poses=previous)
    scenes = [t[0] for t in tokens]
    plans = [t[1] for t in tokens]
    previous_plans = [t[2] for t in tokens]

    def one_by_one(timings: dict[str, float]) -> list:
        return [score_token(s, p, previous_poses=q, timings=timings) for s, p, q in tokens]

    def batched(timings: dict[str, float]) -> list:
        return score_tokens(
            scenes,
            plans,
            previous_plans=previous_plans,
            batch_size=32,
            progress=False,
            timings=timings,
        )

    prepared = [prepare_token(scene) for scene in scenes]

    def warm(timings: dict[str, float]) -> list:
        return score_tokens(
            scenes,
            plans,
            previous_plans=previous_plans,
            prepared=prepared,
            batch_size=32,
            progress=False,
            timings=timings,
        )

    modes = {
        "full, token by token": one_by_one,
        "full, batched x32": batched,
        "cached reference": warm,
    }
    rates: dict[str, list[float]] = {name: [] for name in modes}
    wall_rates: dict[str, list[float]] = {name: [] for name in modes}
    stage_totals: dict[str, dict[str, float]] = {name: {} for name in modes}
    for _ in range(args.repeats):
        for name, run in modes.items():
            timings: dict[str, float] = {}
            start, start_cpu = time.perf_counter(), time.process_time()
            rows = run(timings)
            cpu = time.process_time() - start_cpu
            wall = time.perf_counter() - start
            bad = [row.error for row in rows if not row.valid]
            if bad:
                raise SystemExit(f"benchmark token failed: {bad[0]}")
            rates[name].append(len(tokens) / cpu)
            wall_rates[name].append(len(tokens) / wall)
            totals = stage_totals[name]
            for stage, value in timings.items():  # CPU seconds per stage
                totals[stage] = totals.get(stage, 0.0) + value
    gflops = matmul_gflops()

    print(f"EPDMS scorer, {len(tokens)} tokens x {args.repeats} runs per mode, 1 thread")
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"shapely {shapely.__version__}, cpu {platform.processor() or platform.machine()}, "
        f"load avg before / after {load_before[0]:.1f} / {os.getloadavg()[0]:.1f}, "
        f"fp32 matmul 512^3 {gflops:.0f} GFLOP/s"
    )
    print(
        f"scene: {scene0.objects.num_objects} objects, {polygons} map polygons, "
        f"1 red-light polygon, 15 PDM-Closed proposals + 3 simulated plans"
    )
    columns = ["full, token by token", "full, batched x32"]
    totals = {name: sum(stage_totals[name].values()) for name in columns}
    print(f"{'stage':<14}{'token by token ms':>18}{'share':>7}{'batched x32 ms':>16}{'share':>7}")

    def rows(name: str) -> list[str]:  # every prefix a metric is timed under
        return [name, f"reference_{name}", f"human_reference_{name}"]

    def scored(name: str) -> list[str]:  # agent row + (PDM-Closed choice, human) rows
        return [name, f"human_reference_{name}"]

    groups = {
        "prepare": ["prepare"],
        "simulation": ["simulation"],
        "ref:proposals": ["reference_proposals"],
        "map areas": rows("map_areas"),
        "DAC+DDC": rows("dac_ddc"),
        "EP progress": rows("ep"),
        "LK": rows("lk"),
        "ref:NC": ["reference_nc"],
        "ref:TLC": ["reference_tlc"],
        "ref:TTC": ["reference_ttc"],
        "ref:HC": ["reference_hc"],
        "NC": scored("nc"),
        "TLC": scored("tlc"),
        "TTC": scored("ttc"),
        "HC": scored("hc"),
        "EC": ["ec"],
    }
    per_token = len(tokens) * args.repeats
    for label, names in groups.items():
        cells = []
        for name in columns:
            value = sum(stage_totals[name].get(n, 0.0) for n in names)
            cells.append(
                f"{1e3 * value / per_token:>{18 if not cells else 16}.2f}"
                f"{100 * value / totals[name]:>6.1f}%"
            )
        print(f"{label:<14}{''.join(cells)}")
    print(
        "(CPU ms per token in each stage of the full score. ref:proposals = building"
        " PDM-Closed's 15 proposals; the map-only metrics (map areas, DAC, DDC, EP progress,"
        " LK) of the 15 proposals, the human log and the agent are computed in one call;"
        " ref:NC/TLC/TTC/HC score the proposals against PDM-Closed's forecast, the other"
        " rows the agent, PDM-Closed's choice and the human log against the log;"
        " simulation runs all plans of a token (token by token) or of 32 tokens (batched)"
        " in one loop)"
    )
    print(f"{'mode':<24}{'tokens/s/core':>14}{'ms/token':>10}{'wall tok/s':>12}{'vs target':>11}")
    for name in modes:
        rate = float(np.median(rates[name]))
        print(
            f"{name:<24}{rate:>14.1f}{1e3 / rate:>10.1f}{np.median(wall_rates[name]):>12.1f}"
            f"{rate / TARGET_TOKENS_PER_SECOND:>10.2f}x"
        )
    full = float(np.median(rates["full, token by token"]))
    fast = float(np.median(rates["full, batched x32"]))
    cached = float(np.median(rates["cached reference"]))

    def verdict(rate: float) -> str:
        return "met" if rate >= TARGET_TOKENS_PER_SECOND else "missed"

    print(
        f"summary: full score {full:.1f} tokens/s per core token by token ({verdict(full)}),"
        f" {fast:.1f} batched ({verdict(fast)}, {fast / full:.2f}x), {cached:.1f} with the"
        f" reference cached ({cached / full:.2f}x); target >= {TARGET_TOKENS_PER_SECOND:.0f}"
        f" tokens/s per core for the full score (CPU time, median of {args.repeats})"
    )


if __name__ == "__main__":
    main()
