"""The headroom variants: hand-computed poses, then real scoring on a tiny SUMO split."""

import dataclasses
import math

import numpy as np
import pytest

from eval import headroom, report, runner
from eval.cache import EvaluationCache, entry_key
from roads.geometry import polyline_arc_length, project_on_polyline
from roads.networks import netgenerate


def test_pace_is_the_arc_length_from_the_ego():
    poses = np.array([[3.0, 4.0, 0.0], [3.0, 4.0, 0.0], [6.0, 8.0, 0.0]])
    np.testing.assert_allclose(headroom.pace(poses), [5.0, 5.0, 10.0])
    np.testing.assert_allclose(headroom.pace(np.stack([poses, poses])), [[5, 5, 10]] * 2)


def test_place_interpolates_positions_and_vertex_tangents_and_goes_on_straight():
    # An L: 10 m east, then 10 m north (a repeated vertex is ignored).
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    out = headroom.place(line, np.array([-1.0, 5.0, 10.0, 15.0, 25.0]))
    q = math.pi / 8  # vertex tangents: 0 at the start, pi/4 at the corner, pi/2 after
    expected = [
        [0, 0, 0],  # before the start: held
        [5, 0, q],
        [10, 0, 2 * q],
        [10, 5, 3 * q],
        [10, 15, 4 * q],  # past the end: straight on north
    ]
    np.testing.assert_allclose(out, expected, atol=1e-12)
    with pytest.raises(ValueError, match="two distinct points"):
        headroom.place(np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([0.0]))


def test_on_route_keeps_the_pace_and_removes_the_lateral_error():
    plan = np.array([[3.0, 4.0, 0.3], [6.0, 8.0, 0.3]])  # 5 m and 10 m travelled
    line = np.array([[-5.0, 1.0], [100.0, 1.0]])  # a lane 1 m to the left, heading east
    np.testing.assert_allclose(
        headroom.on_route(plan, line), [[5.0, 1.0, 0.0], [10.0, 1.0, 0.0]], atol=1e-12
    )
    np.testing.assert_array_equal(headroom.on_route(plan, None), plan)


def test_at_pace_travels_the_plans_own_path():
    plan = np.array([[0.0, 2.0, 1.0], [0.0, 4.0, 1.2]])  # north, 2 m per pose
    np.testing.assert_allclose(
        headroom.at_pace(plan, np.array([1.0, 6.0])),
        [[0.0, 1.0, math.pi / 2], [0.0, 6.0, math.pi / 2]],
        atol=1e-12,
    )
    # A plan that stays put goes along its last heading.
    still = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, -math.pi / 2]])
    np.testing.assert_allclose(
        headroom.at_pace(still, np.array([2.0, 3.0])),
        [[0.0, -2.0, -math.pi / 2], [0.0, -3.0, -math.pi / 2]],
        atol=1e-12,
    )


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    from scenes.__main__ import main as scenes_main

    root = tmp_path_factory.mktemp("headroom")
    net = netgenerate(
        root, "grid", grid_number=3, grid_length=100, default_lanenumber=2, tls_guess=True
    )
    args = ["generate", "--split", "test", "--tokens", "10", "--window", "10", "30"]
    common = ["--out", str(root / "test"), "--network", str(net), "--rate", "0.5", "--quiet"]
    assert scenes_main([*args, *common]) == 0
    return runner.ScoredSplit.open(root / "test")


def test_variants_of_the_human_log_and_of_any_planner(split):
    human = runner.reference_plans(split, report.HUMAN_LOG)
    lines = headroom.centerlines(split)
    assert all(line is not None for line in lines)
    mine = headroom.variants(human, human, lines)
    # The human's own path at its own pace is the human log (headings from the path).
    np.testing.assert_allclose(mine["human pace"][..., :2], human[..., :2], atol=1e-6)
    np.testing.assert_array_equal(mine["planned"], human)
    # With both replaced, nothing of the planner is left: any moving plan gives the
    # same poses as the human log's.
    rng = np.random.default_rng(0)
    other = human.copy()
    other[..., :2] += rng.normal(0.0, 1.0, other[..., :2].shape)
    theirs = headroom.variants(other, human, lines)
    np.testing.assert_allclose(
        theirs["on route, human pace"], mine["on route, human pace"], atol=1e-6
    )
    # On the route, the pace stays the plan's: each pose lies on the centerline at the
    # plan's own arc length past the ego's projection.
    checked = 0
    for t, line in enumerate(lines):
        start = project_on_polyline(line, np.zeros(2))
        for k, s in enumerate(headroom.pace(other[t])):
            if start + s < polyline_arc_length(line)[-1] - 1.0:
                at = project_on_polyline(line, theirs["on route"][t, k, :2])
                assert at - start == pytest.approx(s, abs=1e-6)
                checked += 1
    assert checked > len(lines)


def test_records_tables_and_command_line(split, tmp_path, capsys):
    human = runner.reference_plans(split, report.HUMAN_LOG)
    shifted = human.copy()
    shifted[..., 1] += np.linspace(0.0, 3.0, human.shape[1])  # drifts 3 m to the left
    records = headroom.evaluate(split, {("Drift", 0): shifted})
    by_variant = {r.condition: r for r in records}
    assert set(by_variant) == {headroom.condition_name(v) for v in headroom.VARIANTS}
    planned = by_variant["nominal"]
    direct = runner.summarise(split, runner.score_plans(split, shifted), planner="Drift")
    assert planned.epdms == direct.epdms and planned.unit_scores == direct.unit_scores
    # Putting the drifting plan back on the route can only help its drivable-area score.
    on_route = by_variant[headroom.condition_name("on route")]
    assert on_route.stages[0].metrics["dac"] >= planned.stages[0].metrics["dac"]
    table, differences = headroom.tables(records, split.name, ["Drift"])
    assert [row[1] for row in table.rows] == list(headroom.VARIANTS)
    assert len(differences.rows) == 3
    first = differences.rows[0]
    assert first[0] == "Drift: on route - planned"
    estimate = first[1].interval.estimate
    assert estimate == pytest.approx(on_route.epdms - planned.epdms, abs=1e-12)

    # The command line reads the plans an evaluation cache saved for this split.
    store = EvaluationCache(tmp_path / "evaluations")
    rows = runner.score_plans(split, shifted)
    store.put(planned, entry_key(split.split.directory), rows, shifted)
    assert list(store.saved_plans("Drift", split.split.directory, split.name)) == [0]
    argv = ["--split", str(split.split.directory), "--evaluations", str(store.directory)]
    assert headroom.main([*argv, "--planner", "Drift", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Drift: on route - planned" in out and "Headroom on test" in out
    assert headroom.main([*argv, "--planner", "Nobody", "--quiet"]) == 2
    assert "no saved plans of 'Nobody'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown headroom variant"):
        headroom.condition_name("sideways")


def test_distance_bins_split_the_tokens_and_pair_within_them(split):
    human = runner.reference_plans(split, report.HUMAN_LOG)
    shifted = human.copy()
    shifted[..., 1] += np.linspace(0.0, 3.0, human.shape[1])
    records = [
        runner.summarise(split, runner.score_plans(split, plans), planner=label)
        for label, plans in (("Human", human), ("Drift", shifted))
    ]
    contrast = report.Contrast.pair(
        "Drift - Human", "test", ("Drift", "nominal"), ("Human", "nominal")
    )
    table = headroom.by_distance(records, split, [contrast])
    edges = headroom.distance_edges(split)
    assert edges[2] == split.split.manifest["config"]["observation"]["range_m"]
    reach = np.linalg.norm(human[split.scored, -1, :2], axis=-1)
    drift, base = (np.array(r.unit_scores) for r in records[::-1])
    units = 0
    for row in table.rows:
        assert row[0].startswith("Drift - Human, ")
        where = row[0].split(", ")[1]
        low = float(where.split("-")[0].split(" ")[-1])
        k = edges.index(low)
        inside = (reach >= edges[k]) & (reach < edges[k + 1])
        assert int(row[4]) == inside.sum()
        expected = np.mean(drift[inside]) - np.mean(base[inside])
        assert row[1].interval.estimate == pytest.approx(expected, abs=1e-12)
        units += int(row[4])
    assert units == len(split.scored)
    short = [dataclasses.replace(records[0], units=records[0].units[:-1])]
    with pytest.raises(ValueError, match="units; the split scores"):
        headroom.by_distance(short, split, [contrast])
