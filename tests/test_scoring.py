"""EPDMS sub-metrics on small scenes where each value is known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from eval.scoring import ObjectKind, RedLights, score_token
from eval.scoring import synthetic as syn
from eval.scoring.config import ScoringConfig
from eval.scoring.geometry import ego_coords
from eval.scoring.inputs import Scene
from eval.scoring.metrics import EgoAreas, ego_areas, farther_than, lane_keeping, prepare_map
from eval.scoring.score import epdms, pdm_closed_plan
from eval.scoring.simulation import State

LANE = syn.LANE_WIDTH
CONFIG = ScoringConfig()


def braking_plan(speed: float, decel: float) -> np.ndarray:
    """Straight plan at ``speed`` braking at ``decel`` [m/s^2] from t = 0 to a stop."""
    t = 0.5 * np.arange(1, 9)
    stop = speed / decel
    x = np.where(t < stop, speed * t - 0.5 * decel * t**2, speed**2 / (2 * decel))
    return np.stack([x, np.zeros(8), np.zeros(8)], axis=-1)


def with_ego(scene: Scene, speed: float, y: float) -> Scene:
    return Scene(
        token=scene.token,
        map=scene.map,
        route=scene.route,
        objects=scene.objects,
        red_lights=scene.red_lights,
        ego=syn.constant_speed_history(speed, y=y),
        human_poses=scene.human_poses,
        human_filter=scene.human_filter,
    )


def test_straight_drive_is_clean() -> None:
    row = score_token(syn.scene(speed=10.0), syn.constant_speed_plan(10.0))
    assert row.valid, row.error
    for name in ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc"):
        assert getattr(row.agent, name) == 1.0, name
    assert math.isnan(row.agent.ec)  # no previous plan: EC dropped
    # 40 m along the centerline (box centre moves like the rear axle on a straight road).
    assert row.progress == pytest.approx(40.0, abs=0.05)
    # EP against PDM-Closed (which drives at the 15 m/s limit, faster than 10 m/s).
    assert 0.0 < row.agent.ep < 1.0
    expected = (5 * row.agent.ep + 5 + 2 + 2) / 14
    assert row.score == pytest.approx(expected)


def test_leaving_the_road_fails_dac() -> None:
    plan = syn.constant_speed_plan(10.0)
    plan[:, 1] = -np.linspace(0.5, 8.0, 8)  # drifts 8 m to the right, off the 7 m road
    row = score_token(syn.scene(speed=10.0), plan)
    assert row.agent.dac == 0.0
    assert row.filtered.dac == 0.0  # the human stayed on the road
    assert row.score == 0.0


def test_rear_ending_a_stopped_car_fails_nc() -> None:
    car = {"id": "stopped", "x": 25.0, "y": -0.5 * LANE}
    scene = syn.scene(
        speed=10.0, objects=syn.moving_objects([car]), human_poses=braking_plan(10.0, 3.2)
    )
    row = score_token(scene, syn.constant_speed_plan(10.0))
    assert row.agent.nc == 0.0
    assert row.human.nc == 1.0  # the human stopped in time
    assert row.score == 0.0


def test_being_rear_ended_is_not_at_fault() -> None:
    # Ego at 3 m/s, a car 12 m behind at 12 m/s runs into it.
    car = {"id": "tailgater", "x": -12.0 + 1.461, "y": -0.5 * LANE, "vx": 12.0}
    scene = syn.scene(
        speed=3.0, objects=syn.moving_objects([car]), human_poses=syn.constant_speed_plan(3.0)
    )
    row = score_token(scene, syn.constant_speed_plan(3.0))
    assert row.agent.nc == 1.0


def test_hitting_a_static_object_scores_half() -> None:
    cone = {
        "id": "cone",
        "x": 20.0,
        "y": -0.5 * LANE,
        "length": 0.5,
        "width": 0.5,
        "kind": ObjectKind.STATIC,
    }
    scene = syn.scene(
        speed=10.0, objects=syn.moving_objects([cone]), human_poses=braking_plan(10.0, 4.0)
    )
    row = score_token(scene, syn.constant_speed_plan(10.0))
    assert row.agent.nc == 0.5


@pytest.mark.parametrize(
    ("ego_y", "object_y", "expected"),
    [
        (0.0, 1.9, 0.0),  # ego straddles both lanes: lateral contact is its fault
        (-0.5 * LANE, 0.2, 1.0),  # ego inside its lane, the other car intrudes: not at fault
    ],
)
def test_lateral_contact_depends_on_straddling(
    ego_y: float, object_y: float, expected: float
) -> None:
    # The side car closes in at 0.4 m/s from 0.4 m farther out: no contact at t = 0 (an
    # object touching the ego then is removed from every frame), overlap from t = 1 s.
    side = {"id": "side", "x": 1.461, "y": object_y + 0.4, "vx": 10.0, "vy": -0.4}
    base = syn.scene(speed=10.0, objects=syn.moving_objects([side]), human_filter=False)
    scene = with_ego(base, 10.0, ego_y)
    row = score_token(scene, syn.constant_speed_plan(10.0))
    assert row.agent.nc == expected


def test_crossing_a_red_light_fails_tlc() -> None:
    junction = (30.0, 50.0)
    areas, _ = syn.straight_road(junction=junction)
    polygon = areas.lanes[list(areas.lane_ids).index(":junction_fwd")]
    lights = RedLights(
        times=np.arange(9) * 0.5,
        lane_ids=(":junction_fwd",),
        polygons=np.array([polygon], dtype=object),
        red=np.ones((1, 9), dtype=bool),
    )
    scene = syn.scene(
        speed=10.0, lights=lights, junction=junction, human_poses=braking_plan(10.0, 3.0)
    )
    through = score_token(scene, syn.constant_speed_plan(10.0))
    assert through.agent.tlc == 0.0
    assert through.score == 0.0
    stopping = score_token(scene, braking_plan(10.0, 3.0))  # stops at x = 16.7 m
    assert stopping.agent.tlc == 1.0
    # The same light turning green at 2.0 s while the ego is still before it: compliant.
    green = RedLights(
        times=lights.times,
        lane_ids=lights.lane_ids,
        polygons=lights.polygons,
        red=np.arange(9)[None] < 4,
    )
    late = Scene(**{**scene.__dict__, "red_lights": green})
    assert score_token(late, syn.constant_speed_plan(10.0)).agent.tlc == 1.0


@pytest.mark.parametrize(("distance", "expected"), [(7.0, 0.0), (3.0, 0.5), (1.5, 1.0)])
def test_driving_against_traffic(distance: float, expected: float) -> None:
    # The largest 1 s window holds 11 displacements (1.1 s of motion): speed = d / 1.1.
    speed = distance / 1.1
    base = syn.scene(speed=speed, human_filter=False)
    scene = with_ego(base, speed, 0.5 * LANE)  # in the opposite lane, driving +x
    row = score_token(scene, syn.constant_speed_plan(speed))
    assert row.agent.ddc == expected


def test_lane_keeping_offset_and_junction() -> None:
    offset = Scene(
        **{
            **syn.scene(speed=8.0, human_filter=False).__dict__,
            "ego": syn.constant_speed_history(8.0, y=-0.5 * LANE + 0.8),
        }
    )
    assert score_token(offset, syn.constant_speed_plan(8.0)).agent.lk == 0.0
    # The same 0.8 m offset with the whole drive inside a junction: skipped, LK 1.
    junction = Scene(
        **{
            **syn.scene(speed=8.0, junction=(-10.0, 60.0), human_filter=False).__dict__,
            "ego": syn.constant_speed_history(8.0, y=-0.5 * LANE + 0.8),
        }
    )
    assert score_token(junction, syn.constant_speed_plan(8.0)).agent.lk == 1.0


def _centre_track(offsets: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Ego coords (1, T, 5, 2) of a 1 m box whose centre is at (x, -w/2 + offset)."""
    centre = np.stack([x, -0.5 * LANE + offsets], axis=-1)
    corners = centre[:, None, :] + np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    return np.concatenate([corners, centre[:, None, :]], axis=1)[None]


@pytest.mark.parametrize(("steps_off", "expected"), [(19, 1.0), (20, 0.0)])
def test_lane_keeping_needs_twenty_consecutive_steps(steps_off: int, expected: float) -> None:
    scene = syn.scene(junction=(200.0, 220.0))
    context = prepare_map(scene)
    offsets = np.where(np.arange(41) < steps_off, 0.8, 0.0)
    coords = _centre_track(offsets, np.linspace(0.0, 40.0, 41))
    states = np.zeros((1, 41, 11))
    states[..., :2] = coords[:, :, 4]
    areas = ego_areas(states, coords, context)
    assert lane_keeping(coords, context, areas, CONFIG)[0] == expected


def test_lane_keeping_junction_steps_do_not_reset_the_count() -> None:
    # 12 steps off, 5 steps inside a junction (still off), 8 more off: 20 counted, LK 0.
    scene = syn.scene(junction=(12.0, 17.0))
    context = prepare_map(scene)
    x = np.arange(41, dtype=float) + 0.5  # centres at 0.5, 1.5, ...; 12.5 .. 16.5 in junction
    offsets = np.where(np.arange(41) < 25, 0.8, 0.0)
    coords = _centre_track(offsets, x)
    states = np.zeros((1, 41, 11))
    states[..., :2] = coords[:, :, 4]
    areas = ego_areas(states, coords, context)
    assert areas.centre_in_intersection[0].sum() == 5
    assert lane_keeping(coords, context, areas, CONFIG)[0] == 0.0
    # With only 7 more off-steps after the junction (19 counted) it passes.
    offsets = np.where(np.arange(41) < 24, 0.8, 0.0)
    coords = _centre_track(offsets, x)
    assert lane_keeping(coords, context, areas, CONFIG)[0] == 1.0


def test_harsh_stop_fails_history_comfort() -> None:
    scene = syn.scene(speed=15.0, human_filter=False)
    harsh = score_token(scene, braking_plan(15.0, 9.0))
    assert harsh.agent.hc == 0.0
    gentle = score_token(scene, braking_plan(15.0, 1.0))
    assert gentle.agent.hc == 1.0


def test_inconsistent_consecutive_plans_fail_extended_comfort() -> None:
    scene = syn.scene(speed=10.0, human_filter=False)
    steady = syn.constant_speed_plan(10.0)
    same = score_token(scene, steady, previous_poses=steady)
    assert same.agent.ec == 1.0
    assert same.score == pytest.approx(epdms(same.filtered))
    changed = score_token(scene, braking_plan(10.0, 4.0), previous_poses=steady)
    assert changed.agent.ec == 0.0
    # EC counts with weight 2 of 16 once a previous plan is given.
    metrics = changed.filtered
    weighted = (5 * metrics.ep + 5 * metrics.ttc + 2 * metrics.lk + 2 * metrics.hc + 0) / 16
    assert changed.score == pytest.approx(
        metrics.nc * metrics.dac * metrics.ddc * metrics.tlc * weighted
    )


def test_stationary_ego_gets_full_progress_under_five_metres() -> None:
    # A stopped car 3 m ahead of the ego's bumper keeps PDM-Closed under 5 m too.
    car = {"id": "queue", "x": 4.049 + 3.0 + 2.25, "y": -0.5 * LANE}
    scene = syn.scene(speed=0.0, objects=syn.moving_objects([car]), human_poses=np.zeros((8, 3)))
    row = score_token(scene, np.zeros((8, 3)))
    assert row.valid, row.error
    assert row.progress == pytest.approx(0.0, abs=1e-6)
    assert row.agent.nc == 1.0
    assert row.agent.ep == 1.0


def test_human_filter_turns_a_zero_into_one() -> None:
    car = {"id": "stopped", "x": 25.0, "y": -0.5 * LANE}
    scene = syn.scene(
        speed=10.0, objects=syn.moving_objects([car]), human_poses=syn.constant_speed_plan(10.0)
    )  # the log hits it too
    row = score_token(scene, syn.constant_speed_plan(10.0))
    assert row.agent.nc == 0.0 and row.human.nc == 0.0
    assert row.filtered.nc == 1.0
    assert row.score == pytest.approx(epdms(row.filtered)) and row.score > 0.0
    unfiltered = score_token(
        Scene(**{**scene.__dict__, "human_filter": False}), syn.constant_speed_plan(10.0)
    )
    assert unfiltered.filtered.nc == 0.0 and unfiltered.score == 0.0


def test_time_to_collision_with_a_slower_car_ahead() -> None:
    # A car 3 m ahead of the bumper at 6.5 m/s: the ego at 10 m/s projected 0.9 s ahead
    # overlaps it (3.15 m closing), while braking at 3.5 m/s^2 it never touches it.
    car = {"id": "lead", "x": 1.461 + 2.588 + 3.0 + 2.25, "y": -0.5 * LANE, "vx": 6.5}
    scene = syn.scene(speed=10.0, objects=syn.moving_objects([car]), human_filter=False)
    row = score_token(scene, braking_plan(10.0, 3.5))
    assert row.agent.nc == 1.0
    assert row.agent.ttc == 0.0
    far = {**car, "x": 60.0, "vx": 10.0}
    clear = Scene(**{**scene.__dict__, "objects": syn.moving_objects([far])})
    assert score_token(clear, syn.constant_speed_plan(10.0)).agent.ttc == 1.0


def test_bad_inputs_give_clear_errors_and_invalid_rows() -> None:
    scene = syn.scene(speed=10.0)
    truncated = score_token(scene, syn.constant_speed_plan(10.0)[:5])
    assert not truncated.valid and "expected (8, 3)" in truncated.error
    assert math.isnan(truncated.score)
    plan = syn.constant_speed_plan(10.0)
    plan[3, 0] = np.nan
    broken = score_token(scene, plan)
    assert not broken.valid and "NaN" in broken.error
    bad_objects = Scene(
        **{
            **scene.__dict__,
            "objects": syn.moving_objects([{"id": "a", "x": 5.0, "y": 0.0}], times=(0.0, 1.0, 2.0)),
        }
    )
    row = score_token(bad_objects, np.zeros((8, 3)))
    assert not row.valid and "cover 0 ... 4.0" in row.error
    bad_map = Scene(
        **{
            **scene.__dict__,
            "map": syn.straight_road()[0].__class__(
                lanes=np.array([shapely.Point(0, 0)], dtype=object),
                lane_ids=("a",),
                lane_is_connector=np.zeros(1, bool),
                roadblocks=scene.map.roadblocks,
                intersections=scene.map.intersections,
            ),
        }
    )
    row = score_token(bad_map, syn.constant_speed_plan(10.0))
    assert not row.valid and "map.lanes[0]" in row.error


def test_pdm_closed_plan_stops_behind_a_stopped_car_and_drives_on_an_empty_road() -> None:
    empty = pdm_closed_plan(syn.scene(speed=10.0))
    assert empty.shape == (8, 3)
    assert np.all(np.diff(empty[:, 0]) > 0)
    assert np.abs(empty[:, 1]).max() < 1.0 + 1e-6  # centerline or +-1 m offset
    car = {"id": "stopped", "x": 30.0, "y": -0.5 * LANE}
    scene = syn.scene(speed=10.0, objects=syn.moving_objects([car]))
    plan = pdm_closed_plan(scene)
    # Its front bumper stays behind the car's rear (30 - 2.25 m), and it scores NC 1.
    assert plan[:, 0].max() + 4.049 < 30.0 - 2.25
    row = score_token(scene, plan)
    assert row.agent.nc == 1.0 and row.reference.nc == 1.0


def test_initial_state_reads_the_history() -> None:
    from eval.scoring.simulation import initial_state

    history = syn.constant_speed_history(10.0)
    state = initial_state(history, -0.5)
    assert state[State.X] == pytest.approx(-5.0)
    assert state[State.VX] == pytest.approx(10.0)


def test_driving_against_traffic_inside_a_junction_is_not_counted() -> None:
    speed = 7.0 / 1.1
    base = syn.scene(speed=speed, junction=(-10.0, 60.0), human_filter=False)
    scene = with_ego(base, speed, 0.5 * LANE)
    plan = syn.constant_speed_plan(speed)
    assert score_token(scene, plan).agent.ddc == 1.0
    counting = ScoringConfig(driving_direction_skip_intersections=False)
    assert score_token(scene, plan, config=counting).agent.ddc == 0.0


def test_lane_keeping_equals_a_step_by_step_count_on_random_patterns() -> None:
    scene = syn.scene()
    context = prepare_map(scene)
    rng = np.random.default_rng(5)
    rows, steps = 64, 41
    # Runs of off-centre steps and of junction steps of random lengths.
    off = np.repeat(rng.random((rows, 6)) < 0.6, 7, axis=1)[:, :steps] ^ (
        rng.random((rows, steps)) < 0.05
    )
    junction = np.repeat(rng.random((rows, 14)) < 0.3, 3, axis=1)[:, :steps]
    x = np.linspace(0.0, 40.0, steps)
    coords = np.concatenate([_centre_track(np.where(o, 0.8, 0.0), x) for o in off])
    flags = np.zeros((rows, steps), dtype=bool)
    areas = EgoAreas(
        multiple_lanes=flags,
        non_drivable=flags,
        oncoming=flags,
        centre_in_intersection=junction,
        rear_axle_in_intersection=flags,
    )
    expected = np.ones(rows)
    for row in range(rows):  # the rule as written: junction steps neither count nor reset
        run = 0
        for step in range(steps):
            if junction[row, step]:
                continue
            run = run + 1 if off[row, step] else 0
            if run >= 20:
                expected[row] = 0.0
    np.testing.assert_array_equal(lane_keeping(coords, context, areas, CONFIG), expected)
    assert 0 < expected.sum() < rows  # both outcomes occur


@pytest.mark.parametrize("offset", [(0.0, 0.0), (391_000.0, 5_820_000.0)])
def test_farther_than_equals_shapely_distances(offset: tuple[float, float]) -> None:
    # A winding centerline with a repeated vertex (a zero-length segment), and points
    # near it, far from it and exactly at the limit of a straight stretch.
    rng = np.random.default_rng(3)
    x = np.linspace(0.0, 120.0, 61)
    vertices = np.stack([x, 6.0 * np.sin(x / 15.0)], axis=-1)
    vertices = np.insert(vertices, 10, vertices[10], axis=0) + offset
    line = shapely.LineString(vertices)
    limit = 0.5
    scattered = vertices[rng.integers(0, len(vertices), 3000)] + rng.normal(0.0, 1.0, (3000, 2))
    straight = np.array([[0.0, limit], [0.0, -limit], [1.0, 2.0], [300.0, 0.0]]) + offset
    flat = shapely.LineString(np.array([[-5.0, 0.0], [5.0, 0.0]]) + offset)
    for centerline, points in ((line, scattered), (flat, straight)):
        expected = shapely.distance(centerline, shapely.points(points)) > limit
        np.testing.assert_array_equal(farther_than(centerline, points, limit), expected)
        grid = points[: 2 * (len(points) // 2)].reshape(-1, 2, 2)  # any leading shape
        np.testing.assert_array_equal(
            farther_than(centerline, grid, limit), expected[: grid.size // 2].reshape(-1, 2)
        )
    assert 0 < expected.sum() < len(expected)
    # Points all far away from the line: every one is beyond the limit.
    assert farther_than(line, np.array([[0.0, 500.0], [9.0, -400.0]]) + offset, limit).all()


def test_map_areas_equal_point_by_point_shapely_tests() -> None:
    scene = syn.scene(junction=(20.0, 35.0))
    context = prepare_map(scene)
    rng = np.random.default_rng(11)
    states = np.zeros((6, 41, 11))
    states[..., 0] = rng.uniform(-5.0, 60.0, (6, 41))
    states[..., 1] = rng.uniform(-2.5 * LANE, 2.5 * LANE, (6, 41))
    states[..., 2] = rng.normal(0.0, 0.6, (6, 41)) + np.where(rng.random((6, 1)) < 0.3, np.pi, 0)
    coords = ego_coords(states, CONFIG.vehicle)
    areas = ego_areas(states, coords, context)
    lanes = list(scene.map.lanes)
    drivable = [*scene.map.roadblocks, *scene.map.intersections, *scene.map.carparks]
    route = [
        p for p, i in zip(lanes, scene.map.lane_ids, strict=True) if i in set(scene.route.lane_ids)
    ]
    for b in range(6):
        for t in range(41):
            corners = [shapely.Point(c) for c in coords[b, t, :4]]
            centre, rear = shapely.Point(coords[b, t, 4]), shapely.Point(states[b, t, :2])
            touched = [lane for lane in lanes if any(lane.contains(c) for c in corners)]
            holds = any(all(lane.contains(c) for c in corners) for lane in lanes)
            assert areas.multiple_lanes[b, t] == (len(touched) > 1 and not holds)
            assert areas.non_drivable[b, t] == (
                not all(any(p.contains(c) for p in drivable) for c in corners)
            )
            assert areas.oncoming[b, t] == (not any(p.contains(centre) for p in route))
            assert areas.centre_in_intersection[b, t] == any(
                p.contains(centre) for p in scene.map.intersections
            )
            assert areas.rear_axle_in_intersection[b, t] == any(
                p.contains(rear) for p in scene.map.intersections
            )
    assert areas.non_drivable.any() and (~areas.non_drivable).any()
    assert areas.multiple_lanes.any() and areas.rear_axle_in_intersection.any()
