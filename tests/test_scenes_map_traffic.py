"""scenes: road map polygons, coordinate conversions, libsumo traffic, tokens (real SUMO)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from memory_bank import netgenerate
from scenes.geometry import (
    PACIFICA,
    from_frame,
    front_bumper_to_rear_axle,
    rear_axle_to_center,
    sumo_angle_from_yaw,
    to_frame,
    wrap_angle,
    yaw_from_sumo_angle,
)
from scenes.roadmap import RoadMap
from scenes.tokens import (
    FORWARD,
    LEFT,
    RIGHT,
    TokenConfig,
    ego_state_series,
    make_token,
    token_window_valid,
)
from scenes.traffic import TrafficConfig, Trip, simulate

# Grid junction names: letter = column (x = 200 m * index), digit = row (y = 200 m * index).
LENGTH = 200.0


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """3 x 3 grid, 200 m streets, one lane per direction, a traffic light at C1 only (the
    turns at B1 are unsignalised, so the test cars do not queue)."""
    return netgenerate(
        tmp_path_factory.mktemp("grid"),
        "grid",
        seed=0,
        grid_number=3,
        grid_length=LENGTH,
        tls_set="C1",
    )


@pytest.fixture(scope="module")
def roadmap(grid):
    return RoadMap.from_sumo(grid)


@pytest.fixture(scope="module")
def turns(grid):
    """Three cars from the west edge A1B1 through junction B1: straight, left, right."""
    trips = [
        Trip(0.0, ("A1B1", "B1C1")),  # straight east
        Trip(6.0, ("A1B1", "B1B2")),  # left (north)
        Trip(12.0, ("A1B1", "B1B0")),  # right (south)
    ]
    return simulate(grid, TrafficConfig(duration_s=45.0, seed=3), trips)


@pytest.fixture(scope="module")
def traffic(grid):
    return simulate(grid, TrafficConfig(duration_s=40.0, insert_rate_per_s=0.6, seed=5))


# ------------------------------------------------------------------------------ geometry


def test_sumo_angle_conversion_by_hand():
    # SUMO: 0 deg = north, 90 = east, clockwise. Ours: 0 = east, counter-clockwise.
    np.testing.assert_allclose(
        yaw_from_sumo_angle([90.0, 0.0, 180.0, 270.0]),
        [0.0, np.pi / 2, -np.pi / 2, -np.pi],
        atol=1e-12,
    )
    yaw = np.random.default_rng(0).uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(
        wrap_angle(yaw_from_sumo_angle(sumo_angle_from_yaw(yaw)) - yaw), 0.0, atol=1e-9
    )


def test_frames_round_trip_and_hand_values():
    origin = np.array([10.0, 5.0, np.pi / 2])  # facing north
    # A point 3 m north of the origin is 3 m straight ahead; 2 m east is 2 m to the right.
    np.testing.assert_allclose(to_frame(np.array([10.0, 8.0]), origin), [3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(to_frame(np.array([12.0, 5.0]), origin), [0.0, -2.0], atol=1e-12)
    poses = np.random.default_rng(1).normal(size=(20, 3)) * [50, 50, 2]
    back = from_frame(to_frame(poses, origin), origin)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - poses[:, 2]), 0.0, atol=1e-9)
    # Front bumper -> rear axle -> centre along the heading (EPDMS.md numbers).
    rear = front_bumper_to_rear_axle(np.array([100.0, 0.0]), np.array(0.0))
    np.testing.assert_allclose(rear, [100.0 - 4.049, 0.0])
    np.testing.assert_allclose(rear_axle_to_center(rear, np.array(0.0)), [100.0 - 4.049 + 1.461, 0])


# ------------------------------------------------------------------------------ road map


def test_lane_polygons_contain_their_centerlines(roadmap):
    graph = roadmap.graph
    for lane in range(graph.num_lanes):
        line = graph.centerline(lane)
        if len(line) < 2:
            continue
        mids = (line[1:] + line[:-1]) / 2  # segment midpoints: strictly inside (flat caps)
        assert shapely.contains_xy(roadmap.lane_polygons[lane], mids[:, 0], mids[:, 1]).all()
        if graph.is_connector[lane]:
            continue  # curved: a sideways point may fall into another segment's buffer
        # Width: a point at 0.9 half-widths to the side is inside, at 1.1 outside.
        a, b = line[0], line[1]
        normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        half = graph.width[lane] / 2
        mid = (a + b) / 2
        assert roadmap.lane_polygons[lane].contains(shapely.Point(mid + 0.9 * half * normal))
        assert not roadmap.lane_polygons[lane].contains(shapely.Point(mid + 1.1 * half * normal))


def test_roadmap_parts(roadmap):
    # 3x3 grid: 9 junctions; 24 edges with one lane each; junction C1 has a light.
    assert len(roadmap.intersection_ids) == 9
    assert int((~roadmap.roadblock_is_connector).sum()) == 24
    assert "C1" in {link.tl for link in roadmap.light_links}
    # Every light link governs a connector of the junction it belongs to.
    for link, lane in zip(roadmap.light_links, roadmap.light_connector, strict=True):
        assert lane >= 0 and roadmap.graph.is_connector[lane]
        assert str(roadmap.graph.lane_ids[lane]) == link.connector
    # Roadblock polygon = union of its lane polygons.
    block = roadmap.roadblock_index["A1B1"]
    lane = roadmap.lane_index["A1B1_0"]
    assert roadmap.roadblock_polygons[block].equals(roadmap.lane_polygons[lane])
    # Vectorised point queries: the middle of A1B1 (y = 200 - 1.6) is on that lane only.
    point, found = roadmap.lanes_at(np.array([[100.0, LENGTH - 1.6], [100.0, 100.0]]))
    assert point.tolist() == [0] and found.tolist() == [lane]
    np.testing.assert_array_equal(
        roadmap.is_drivable(np.array([[100.0, LENGTH - 1.6], [100.0, 100.0]])), [True, False]
    )


def test_route_lanes_and_roadblocks(roadmap):
    lanes, blocks = roadmap.route_from_edges(["A1B1", "B1B2"])
    names = [str(roadmap.roadblock_ids[b]) for b in blocks]
    assert names[0] == "A1B1" and names[-1] == "B1B2"
    # Between them the junction-internal edges of the left turn (two at a signalised
    # junction: SUMO splits a left turn at its waiting position).
    assert 1 <= len(names) - 2 <= 2 and all(n.startswith(":B1_") for n in names[1:-1])
    for a, b in zip(lanes[:-1], lanes[1:], strict=True):
        assert b in roadmap.graph.successors_of(a)  # one connected lane sequence
    assert [str(roadmap.graph.lane_ids[j]) for j in lanes][0] == "A1B1_0"
    with pytest.raises(ValueError, match="leaves the network"):
        roadmap.route_from_edges(["A1B1", "C1C2"])
    with pytest.raises(ValueError, match="not in"):
        roadmap.route_from_edges(["A1B1", "nowhere"])


def test_bad_network_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        RoadMap.from_sumo(tmp_path / "missing.net.xml")
    garbage = tmp_path / "garbage.net.xml"
    garbage.write_text("this is not xml <")
    with pytest.raises(ValueError, match="not a SUMO network"):
        RoadMap.from_sumo(garbage)
    other = tmp_path / "other.xml"
    other.write_text("<routes><vehicle id='a'/></routes>")
    with pytest.raises(ValueError, match="not a SUMO network"):
        RoadMap.from_sumo(other)
    with pytest.raises(ValueError, match="does not exist"):
        simulate(tmp_path / "missing.net.xml", TrafficConfig(duration_s=1.0))
    with pytest.raises(ValueError, match="could not load"):
        simulate(garbage, TrafficConfig(duration_s=1.0))


# ------------------------------------------------------------------------------- traffic


def test_car_driving_east_has_heading_zero(turns):
    import libsumo  # noqa: F401  (the log came from libsumo; check its conversion)

    vehicle = 0  # the straight trip, on A1B1 (y = 200 - 1.6 m, driving +x)
    on_west = turns.valid[:, vehicle] & (turns.pose[:, vehicle, 0] < 150.0)
    on_west &= turns.speed[:, vehicle] > 1.0
    assert on_west.sum() > 20
    np.testing.assert_allclose(turns.pose[on_west, vehicle, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(turns.pose[on_west, vehicle, 1], LENGTH - 1.6, atol=1e-6)
    # Rear axle is 4.049 m behind the front bumper SUMO reports, and moves at SUMO's speed.
    steps = np.flatnonzero(on_west)
    dx = np.diff(turns.pose[steps[:2], vehicle, 0])[0]
    np.testing.assert_allclose(dx, turns.speed[steps[1], vehicle] * 0.1, rtol=1e-6)


def test_routes_that_leave_the_network_are_rejected(grid):
    with pytest.raises(ValueError, match="leaves the network"):
        simulate(grid, TrafficConfig(duration_s=1.0), [Trip(0.0, ("A1B1", "C0C1"))])
    with pytest.raises(ValueError, match="not in the network"):
        simulate(grid, TrafficConfig(duration_s=1.0), [Trip(0.0, ("A1B1", "Z9"))])


def test_same_seed_same_traffic(grid, traffic):
    again = simulate(grid, TrafficConfig(duration_s=40.0, insert_rate_per_s=0.6, seed=5))
    np.testing.assert_array_equal(again.valid, traffic.valid)
    np.testing.assert_array_equal(np.nan_to_num(again.pose), np.nan_to_num(traffic.pose))
    np.testing.assert_array_equal(again.light_state, traffic.light_state)


# -------------------------------------------------------------------------------- tokens


def _token_before_junction(log, roadmap, vehicle, junction_x=LENGTH, ahead=(8.0, 16.0)):
    """The first token whose ego is between `ahead` metres before the junction centre."""
    config = TokenConfig()
    for t0 in np.arange(2.0, 40.0, 0.5):
        if not token_window_valid(log, vehicle, float(t0), config):
            continue
        k = log.step_index(round(float(t0), 6))
        gap = junction_x - log.pose[k, vehicle, 0]
        if ahead[0] <= gap <= ahead[1] and abs(log.pose[k, vehicle, 2]) < 1e-3:
            return make_token(log, roadmap, vehicle, float(t0), config)
    raise AssertionError("no token before the junction")


def test_command_follows_the_route(turns, roadmap):
    # Built to go straight, left and right at B1 (x = 200): 20 m ahead decides.
    commands = [_token_before_junction(turns, roadmap, v).command for v in range(3)]
    assert commands == [FORWARD, LEFT, RIGHT]
    one_hot = _token_before_junction(turns, roadmap, 1).ego_status[4:]
    np.testing.assert_array_equal(one_hot, [1, 0, 0, 0])


def test_future_in_ego_frame_and_agents_match_log(traffic, roadmap):
    config = TokenConfig()
    checked = 0
    for vehicle in range(len(traffic.vehicle_ids)):
        for t0 in (10.0, 15.0, 20.0):
            if not token_window_valid(traffic, vehicle, t0, config):
                continue
            token = make_token(traffic, roadmap, vehicle, t0, config)
            k0 = traffic.step_index(t0)
            # Future: logged rear-axle poses at 0.5..4 s, expressed in the t = 0 frame.
            for i in range(8):
                logged = traffic.pose[k0 + 5 * (i + 1), vehicle]
                np.testing.assert_allclose(
                    from_frame(token.future[i].astype(np.float64), token.ego_pose)[:2],
                    logged[:2],
                    atol=1e-3,
                )
            # The ego frame starts at the origin facing +x.
            np.testing.assert_allclose(to_frame(token.ego_pose, token.ego_pose), 0.0, atol=1e-12)
            assert token.future[0, 0] == pytest.approx(
                0.5 * traffic.speed[k0, vehicle], abs=0.5 + 0.3 * abs(traffic.accel[k0, vehicle])
            )
            # Agents: box centre = logged rear axle + 1.461 m along the heading.
            for slot in np.flatnonzero(token.agent_ids >= 0):
                other = int(token.agent_ids[slot])
                assert other != vehicle
                for f, t in enumerate(token.agent_times):
                    k = traffic.step_index(round(t0 + t, 6))
                    assert token.agent_valid[f, slot] == traffic.valid[k, other]
                    if traffic.valid[k, other]:
                        pose = traffic.pose[k, other]
                        centre = rear_axle_to_center(pose[:2], pose[2])
                        np.testing.assert_allclose(
                            token.agent_boxes[f, slot, :2], centre, atol=1e-3
                        )
                        np.testing.assert_allclose(
                            token.agent_boxes[f, slot, 3:],
                            [PACIFICA.length, PACIFICA.width],
                            atol=1e-5,
                        )
                        speed = np.linalg.norm(token.agent_velocity[f, slot])
                        assert speed == pytest.approx(traffic.speed[k, other], abs=1e-4)
            # Light states equal the log's, reordered to the road map's links.
            index = {(tl, i, via): n for n, (tl, i, _, via, _) in enumerate(traffic.light_links)}
            for f, t in enumerate(token.agent_times):
                k = traffic.step_index(round(t0 + t, 6))
                for n, link in enumerate(roadmap.light_links):
                    expected = traffic.light_state[k, index[(link.tl, link.index, link.connector)]]
                    assert token.light_states[f, n] == expected
            checked += 1
    assert checked >= 5


def test_perturbed_start(turns, roadmap):
    config = TokenConfig()
    base = make_token(turns, roadmap, 0, 10.0, config)
    moved = make_token(turns, roadmap, 0, 10.0, config, perturbation=(1.0, 0.1, 0.2))
    yaw = base.ego_pose[2]
    np.testing.assert_allclose(
        moved.ego_pose[:2], base.ego_pose[:2] + [-np.sin(yaw), np.cos(yaw)], atol=1e-9
    )
    assert moved.ego_pose[2] == pytest.approx(wrap_angle(yaw + 0.1))
    assert moved.ego_status[0] == pytest.approx(1.2 * base.ego_status[0], rel=1e-5)
    # History ends at the perturbed start; agents are untouched.
    np.testing.assert_allclose(moved.history_states()[-1, :3], moved.ego_pose, atol=1e-9)
    np.testing.assert_array_equal(moved.agent_boxes, base.agent_boxes)
    with pytest.raises(ValueError, match="not logged"):
        make_token(turns, roadmap, 0, 44.0, config)


def test_vehicle_box_matches_the_scorer():
    # scenes may not import eval (package rules): the Pacifica box lives in both, kept equal.
    from eval.scoring.config import VehicleConfig

    scorer = VehicleConfig()
    for name in ("width", "front_length", "rear_length", "rear_axle_to_center", "wheel_base"):
        assert getattr(PACIFICA, name) == getattr(scorer, name), name


def test_perturbed_start_keeps_the_command(turns, roadmap):
    base = _token_before_junction(turns, roadmap, 1)  # left turn ahead
    for heading in (-0.3, 0.3):
        moved = make_token(
            turns, roadmap, 1, base.time_s, TokenConfig(), perturbation=(0.0, heading, 0.0)
        )
        assert moved.command == base.command == LEFT


def test_path_heading_by_hand():
    from scenes.traffic import path_heading

    # An L-shaped path: 20 m east, then 20 m north, 1 m per step.
    east = np.stack([np.arange(0.0, 20.0), np.zeros(20)], axis=1)
    north = np.stack([np.full(21, 20.0), np.arange(0.0, 21.0)], axis=1)
    path = np.concatenate([east, north])[:, None, :]
    valid = np.ones(path.shape[:2], dtype=bool)
    yaw = path_heading(path, valid, np.full(valid.shape, 9.0), window_m=4.0)[:, 0]
    np.testing.assert_allclose(yaw[:18], 0.0, atol=1e-12)  # >= 2 m before the corner
    np.testing.assert_allclose(yaw[23:], np.pi / 2, atol=1e-12)  # >= 2 m after it
    assert yaw[20] == pytest.approx(np.pi / 4)  # at the corner: the chord's direction
    assert np.all(np.diff(yaw) >= -1e-12)  # turns monotonically, over 4 m instead of at once
    # A car that has not moved keeps the fallback angle.
    still = np.zeros((5, 1, 2))
    np.testing.assert_array_equal(
        path_heading(still, np.ones((5, 1), bool), np.ones((5, 1)), 4.0), 1.0
    )


def test_turn_speed_limit_on_a_circle():
    from scenes.traffic import turn_speed_limit

    angle = np.linspace(0.0, np.pi / 2, 40)
    for radius in (4.0, 10.0, 40.0):
        arc = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        expected = min(np.sqrt(3.0 * radius), 0.7 * radius)
        assert turn_speed_limit(arc, 3.0, 0.7) == pytest.approx(expected, rel=0.02)
    assert turn_speed_limit(np.array([[0.0, 0.0], [50.0, 0.0]]), 3.0, 0.7) == float("inf")


def test_the_expert_turns_within_comfort_bounds(turns, roadmap):
    # EPDMS HC bounds: yaw rate 0.95 rad/s, lateral acceleration 4.89 m/s^2.
    for vehicle in range(3):
        states = ego_state_series(turns, vehicle)[turns.valid[:, vehicle]]
        assert np.abs(states[:, 7]).max() < 0.95
        assert np.abs(states[:, 6]).max() < 4.89
    # The turning cars did turn: their heading changed by about 90 degrees.
    for vehicle, sign in ((1, 1.0), (2, -1.0)):
        yaw = turns.pose[turns.valid[:, vehicle], vehicle, 2]
        assert sign * wrap_angle(yaw[-1] - yaw[0]) == pytest.approx(np.pi / 2, abs=0.1)


def test_future_of_a_straight_drive_runs_along_plus_x(turns, roadmap):
    config = TokenConfig()
    token = make_token(turns, roadmap, 0, 5.0, config)  # straight car, still on A1B1
    assert token.ego_pose[1] == pytest.approx(LENGTH - 1.6) and token.ego_pose[2] == 0.0
    np.testing.assert_allclose(token.future[:, 1:], 0.0, atol=1e-4)  # no lateral, no yaw
    assert np.all(np.diff(np.concatenate([[0.0], token.future[:, 0]])) > 0.5)  # ahead, in order
    k = turns.step_index(5.0)
    np.testing.assert_allclose(
        token.future[:, 0], turns.pose[k + 5 : k + 41 : 5, 0, 0] - turns.pose[k, 0, 0], atol=1e-4
    )
