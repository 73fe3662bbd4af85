"""scenes.traffic: light programs that never cycle are replaced, demand is capped, the
share of stopped vehicles is logged (real SUMO on tiny netgenerate grids)."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from roads import netgenerate
from scenes.generate import SplitConfig, draw_order, generate_split, sampling_summary, select_tokens
from scenes.split import open_split
from scenes.traffic import (
    CYCLE_PROGRAM_ID,
    TrafficConfig,
    Trip,
    cycle_phases,
    program_fault,
    simulate,
)

# netconvert's own two-phase program for grid junction B1 (link order: approaches from
# B2 (south-bound), C1 (west-bound), B0 (north-bound), A1 (east-bound); per approach
# right, straight, left, U-turn).
B1_CYCLE = [
    (20.0, "GGggrrrrGGggrrrr"),
    (3.0, "yyyyrrrryyyyrrrr"),
    (20.0, "rrrrGGggrrrrGGgg"),
    (3.0, "rrrryyyyrrrryyyy"),
]


@pytest.fixture(scope="module")
def stuck_light(tmp_path_factory):
    """3 x 3 grid, 200 m streets, a light at B1 whose program holds the north-south green
    for 1000 s: the east-bound approach from A1 is red for the whole run."""
    path = netgenerate(
        tmp_path_factory.mktemp("stuck"),
        "grid",
        seed=0,
        grid_number=3,
        grid_length=200.0,
        tls_set="B1",
    )
    text = path.read_text()
    logic = re.search(r'<tlLogic id="B1".*?</tlLogic>', text, re.S).group(0)
    stuck = (
        '<tlLogic id="B1" type="static" programID="0" offset="0">\n'
        '        <phase duration="1000" state="GGggrrrrGGggrrrr"/>\n'
        '        <phase duration="3"  state="yyyyrrrryyyyrrrr"/>\n'
        '        <phase duration="1000" state="rrrrGGggrrrrGGgg"/>\n'
        "    </tlLogic>"
    )
    path.write_text(text.replace(logic, stuck))
    return path


EAST = [Trip(0.0, ("A1B1", "B1C1"))]


def test_cycle_phases_by_hand():
    # A T junction: east- and west-bound approaches share a phase (left turns yield), the
    # north-bound stem is alone (its left turn protected).
    links = [
        ("west_in", 0.0, "s"),
        ("west_in", 0.0, "l"),
        ("east_in", np.pi - 0.1, "s"),
        ("east_in", np.pi - 0.1, "r"),
        ("stem", np.pi / 2, "l"),
        ("stem", np.pi / 2, "r"),
    ]
    assert cycle_phases(links, 30.0, 4.0) == [
        (30.0, "GgGGrr"),
        (4.0, "yyyyrr"),
        (30.0, "rrrrGG"),
        (4.0, "rrrryy"),
    ]
    # Headings 60 degrees off opposite are not paired; no yellow when yellow_s is 0.
    assert cycle_phases([("a", 0.0, "l"), ("b", 2 * np.pi / 3, "s")], 10.0, 0.0) == [
        (10.0, "Gr"),
        (10.0, "rG"),
    ]
    with pytest.raises(ValueError, match="at least one link"):
        cycle_phases([], 10.0, 3.0)


def test_program_fault_by_hand():
    good = [(42.0, "GGrr"), (3.0, "yyrr"), (42.0, "rrGg"), (3.0, "rryy")]
    assert program_fault(good, [0, 1, 2, 3], 120.0) is None
    assert program_fault([(1000.0, "GGrr"), (4.0, "yyrr")], [0], 120.0) == (
        "phase of 1000 s > 120 s"
    )
    # Links 2 and 3 are red in every phase; link 3 carries no cars, so only 2 counts.
    stuck = [(30.0, "GGrr"), (3.0, "yyrr")]
    assert program_fault(stuck, [0, 1, 2], 120.0) == "links [2] never green"
    # Off (o) and stop-then-go (s) let cars through.
    assert program_fault([(30.0, "GGor"), (3.0, "yyrs")], [0, 1, 2, 3], 120.0) is None


def test_a_1000_s_phase_is_replaced_by_a_cycle_that_greens_every_link(stuck_light):
    log = simulate(stuck_light, TrafficConfig(duration_s=80.0, seed=1), EAST)
    assert len(log.replaced_lights) == 1
    entry = log.replaced_lights[0]
    assert entry["tl"] == "B1" and entry["program"] == "0"
    assert entry["reason"] == "phase of 1000 s > 120 s"
    assert [tuple(p) for p in entry["phases"]] == B1_CYCLE
    # Every link of B1 shows green ('G' or 'g') at some logged step, in cycle order.
    b1 = [i for i, link in enumerate(log.light_links) if link[0] == "B1"]
    states = log.light_state[:, b1]
    green = np.isin(states, [ord("G"), ord("g")])
    assert green.any(axis=0).all()
    at_10s = "".join(chr(c) for c in states[log.step_index(10.0)])
    at_30s = "".join(chr(c) for c in states[log.step_index(30.0)])
    assert (at_10s, at_30s) == (B1_CYCLE[0][1], B1_CYCLE[2][1])
    # The east-bound car crosses B1 (x = 200 m) and leaves at the end of its route.
    car = log.valid[:, 0]
    assert np.nanmax(log.pose[car, 0, 0]) > 300.0 and not car[-1]


def test_without_the_fix_the_car_waits_and_the_stopped_share_shows_it(stuck_light):
    config = TrafficConfig(duration_s=80.0, seed=1, light_max_phase_s=None)
    log = simulate(stuck_light, config, EAST)
    assert log.replaced_lights == ()
    car = log.valid[:, 0]
    assert car[-1] and np.nanmax(log.pose[car, 0, 0]) < 200.0  # before B1, still there
    # Running and stopped counts per step, recomputed from the logged speeds.
    assert np.array_equal(log.running, log.valid.sum(axis=1))
    stopped = (log.valid & (np.nan_to_num(log.speed) < 0.5)).sum(axis=1)
    assert np.array_equal(log.stopped, stopped)
    assert log.stopped[-1] == log.running[-1] == 1
    summary = log.traffic_summary(every_s=20.0)
    assert summary["stopped_share"] == pytest.approx(stopped.sum() / car.sum(), abs=1e-4)
    assert summary["over_time"]["fields"] == ["time_s", "running", "waiting", "stopped_share"]
    assert [row[0] for row in summary["over_time"]["rows"]] == [20.0, 40.0, 60.0, 80.0]
    assert summary["over_time"]["rows"][-1][1:] == [1, 0, 1.0]


def _lane_km_by_hand(path) -> float:
    """Km of normal lanes open to cars, read from the network XML."""
    total = 0.0
    for edge in ET.parse(path).getroot().iter("edge"):
        if edge.get("function") == "internal":
            continue
        for lane in edge.iter("lane"):
            allowed, disallowed = lane.get("allow"), lane.get("disallow", "")
            if (allowed is None or "passenger" in allowed.split()) and (
                "passenger" not in disallowed.split()
            ):
                total += float(lane.get("length"))
    return total / 1000.0


def test_demand_cap_holds_trips_back(stuck_light):
    busy = dict(duration_s=60.0, insert_rate_per_s=3.0, seed=2, light_max_phase_s=None)
    capped = simulate(stuck_light, TrafficConfig(**busy, vehicles_per_lane_km=2.0))
    km = _lane_km_by_hand(stuck_light)
    assert capped.lane_km == pytest.approx(km, rel=1e-6)
    assert capped.vehicle_cap == round(2.0 * km)
    assert capped.running.max() <= capped.vehicle_cap
    assert capped.waiting[-1] > 0  # trips are queued behind the cap
    free = simulate(stuck_light, TrafficConfig(**busy, vehicles_per_lane_km=None))
    assert free.vehicle_cap is None and free.running.max() > capped.vehicle_cap
    with pytest.raises(ValueError, match="vehicles_per_lane_km"):
        TrafficConfig(vehicles_per_lane_km=0.0)
    with pytest.raises(ValueError, match="impatience_s"):
        TrafficConfig(impatience_s=0.0)


def test_split_manifest_logs_the_traffic(stuck_light, tmp_path):
    config = SplitConfig(split="stuck", seed=4, tokens=12, window_s=(5.0, 30.0))
    split = open_split(generate_split(stuck_light, config, tmp_path / "s", progress=False))
    run = split.manifest["traffic_run"]
    assert [light["tl"] for light in run["replaced_lights"]] == ["B1"]
    assert [tuple(p) for p in run["replaced_lights"][0]["phases"]] == B1_CYCLE
    log = simulate(stuck_light, config.traffic_config)
    assert run["stopped_share"] == pytest.approx(log.stopped.sum() / log.running.sum(), abs=1e-4)
    assert run["vehicle_cap"] == log.vehicle_cap and run["teleports"] == log.teleports
    assert len(run["over_time"]["rows"]) == int(config.traffic_config.duration_s // 10)
    assert CYCLE_PROGRAM_ID == "prioreye_cycle"


def test_draw_order_by_weight():
    # Equal weights: the permutation uniform sampling always drew (generator 4's order).
    for weights in (np.ones(7), np.full(7, 0.25), np.zeros(7)):
        order = draw_order(weights, np.random.default_rng(5))
        assert order.tolist() == np.random.default_rng(5).permutation(7).tolist()
    # Zero weights come last; the first draw picks weight 3 over weight 1 three times in 4.
    firsts = []
    for seed in range(4000):
        order = draw_order(np.array([0.0, 1.0, 0.0, 3.0]), np.random.default_rng(seed))
        assert sorted(order[:2].tolist()) == [1, 3] and sorted(order[2:].tolist()) == [0, 2]
        firsts.append(order[0])
    assert np.mean(np.array(firsts) == 3) == pytest.approx(0.75, abs=0.02)


def test_moving_sampling_skips_a_car_waiting_at_red(stuck_light):
    # Car 0 waits at B1's red from ~16 s on; car 1 drives north on the free east column.
    trips = [*EAST, Trip(0.0, ("C0C1", "C1C2"))]
    log = simulate(
        stuck_light, TrafficConfig(duration_s=70.0, seed=1, light_max_phase_s=None), trips
    )
    # Every candidate t = 0 by hand: on the 2 Hz grid of the window, logged 1.5 s before
    # and 4 s after; the share whose car is below 0.5 m/s.
    candidates = []
    for vehicle in range(2):
        for t0 in np.arange(2.0, 60.0 + 1e-9, 0.5):
            steps = np.arange(round((t0 - 1.5) / 0.1), round((t0 + 4.0) / 0.1) + 1) - 1
            if steps[0] >= 0 and steps[-1] < len(log.times) and log.valid[steps, vehicle].all():
                candidates.append(log.speed[round(t0 / 0.1) - 1, vehicle] < 0.5)
    drawn = {}
    for sampling in ("uniform", "moving"):
        config = SplitConfig(
            split="x", seed=3, tokens=16, window_s=(2.0, 60.0), ego_sampling=sampling
        )
        summary = sampling_summary(log, config)
        assert summary["candidate_tokens"] == len(candidates) > 100
        assert summary["candidate_stopped_share"] == pytest.approx(np.mean(candidates), abs=1e-4)
        specs = select_tokens(log, config)
        drawn[sampling] = [log.speed[log.step_index(s.t0), s.vehicle] < 0.5 for s in specs]
    # Over half the candidates wait at the red light: uniform draws half its tokens there,
    # moving none (car 1's two runs of 8 moving frames fill the split).
    assert np.mean(candidates) > 0.5 and np.mean(drawn["uniform"]) == 0.5
    assert len(drawn["moving"]) == 16 and not any(drawn["moving"])
    with pytest.raises(ValueError, match="ego_sampling"):
        SplitConfig(ego_sampling="moving-only")
