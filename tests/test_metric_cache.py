"""The metric cache on a real netgenerate split: rows read from it equal the rows prepared
in memory field by field (one-stage and two-stage, in process and on workers); a cache
loads back what was saved; damaged or stale caches are refused in one line."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import shapely

from cluster import WorkerOptions
from eval import metric_cache, runner
from eval.filters import constant_velocity_plans
from eval.report import HUMAN_LOG, PDM_CLOSED
from eval.scoring import ScoringConfig, prepare_token, score_candidates, score_token
from roads import netgenerate
from scenes.generate import SplitConfig, generate_split

FIELDS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


@pytest.fixture(scope="module")
def splits(tmp_path_factory):
    root = tmp_path_factory.mktemp("metric_cache")
    net = netgenerate(
        root, "grid", grid_number=3, grid_length=100, default_lanenumber=2, tls_guess=True
    )
    generate_split(
        net,
        SplitConfig(
            split="test",
            seed=1,
            tokens=10,
            window_s=(10.0, 40.0),
            insert_rate_per_s=1.0,
            max_agents=8,
        ),
        root / "one",
        progress=False,
    )
    generate_split(
        net,
        SplitConfig(
            split="hard",
            seed=2,
            tokens=2,
            two_stage=True,
            stage2_per_group=2,
            window_s=(10.0, 30.0),
            insert_rate_per_s=1.0,
            max_agents=8,
        ),
        root / "two",
        progress=False,
    )
    return root


def _values(rows):
    """(labels, numbers) of scorer rows; NaN compares equal to NaN (EC without a plan)."""
    labels = [(r.token, r.valid, r.error) for r in rows]
    numbers = np.array(
        [
            [
                r.score,
                r.progress,
                *r.final_pose,
                *[
                    float(getattr(m, f))
                    for m in (r.agent, r.reference, r.human, r.filtered)
                    for f in FIELDS
                ],
            ]
            for r in rows
        ]
    )
    return labels, numbers


def _assert_same_rows(first, second):
    labels, numbers = _values(first)
    assert _values(second)[0] == labels
    np.testing.assert_array_equal(_values(second)[1], numbers)


def _close_rows(first, second):
    """Equal labels, numbers within 1e-12: a batch of plans simulates with other float
    rounding than one plan alone (as `score_tokens` against `score_token`)."""
    labels, numbers = _values(first)
    assert _values(second)[0] == labels
    np.testing.assert_allclose(_values(second)[1], numbers, rtol=0, atol=1e-12)


def _new_planner(split: runner.ScoredSplit) -> np.ndarray:
    """A planner neither reference is: constant velocity with a drift to the left."""
    plans = constant_velocity_plans(np.asarray(split.split.arrays["ego_status"], np.float64))
    plans[:, :, 1] += np.linspace(0.1, 1.2, 8)
    return plans


@pytest.mark.parametrize("name", ["one", "two"])
def test_rows_from_the_cache_equal_rows_prepared_in_memory(splits, name):
    directory = splits / name
    cache_dir = splits / f"{name}_cache"
    metric_cache.build_metric_cache(directory, cache_dir, progress=False)
    here = runner.ScoredSplit.open(directory)  # no cache at the default location
    cached = runner.ScoredSplit.open(directory, metric_cache=cache_dir)
    assert here.metric_cache is None and "no metric cache" in here.reference_source
    assert cached.metric_cache is not None and str(cache_dir) in cached.reference_source
    assert cached.failures == here.failures and len(cached) == len(here)
    for which in (PDM_CLOSED, HUMAN_LOG):
        np.testing.assert_array_equal(
            runner.reference_plans(cached, which), runner.reference_plans(here, which)
        )
    for plans in (runner.reference_plans(here, PDM_CLOSED), _new_planner(here)):
        rows = runner.score_plans(here, plans)
        assert sum(r.valid for r in rows) >= len(rows) // 2
        from_cache = runner.score_plans(cached, plans)
        _assert_same_rows(rows, from_cache)
        assert (
            runner.summarise(cached, from_cache, planner="p").epdms
            == runner.summarise(here, rows, planner="p").epdms
        )


def test_saved_tokens_load_back_equal(splits):
    directory = splits / "one"
    cache_dir = metric_cache.build_metric_cache(directory, splits / "one_cache", progress=False)
    cache = metric_cache.open_metric_cache(cache_dir, directory)
    split, roadmap = metric_cache.opened_split(directory)
    scenes, prepared, failures, _ = metric_cache.prepare_tokens(
        split, roadmap, np.arange(len(split))
    )
    assert cache.failures == failures
    checked = 0
    for index, (scene, ready) in enumerate(zip(scenes, prepared, strict=True)):
        loaded = cache.prepared(index)
        if ready is None:
            assert loaded is None
            continue
        checked += 1
        assert (loaded.token, loaded.human_filter, loaded.reference_best) == (
            ready.token,
            ready.human_filter,
            ready.reference_best,
        )
        for field in (
            "human_poses",
            "red",
            "start",
            "previous_start",
            "history",
            "reference_trajectory",
            "reference_scores",
            "reference_states",
        ):
            np.testing.assert_array_equal(getattr(loaded, field), getattr(ready, field))
        for field in ("nc", "dac", "ddc", "tlc", "progress", "ttc", "lk", "hc"):
            np.testing.assert_array_equal(getattr(loaded.rows, field), getattr(ready.rows, field))
        for field in (
            "pose",
            "size",
            "velocity",
            "valid",
            "is_agent",
            "is_static",
            "first_speed",
            "corners",
        ):
            np.testing.assert_array_equal(
                getattr(loaded.tracks, field), getattr(ready.tracks, field)
            )
        assert loaded.tracks.ids == tuple(str(i) for i in ready.tracks.ids)
        context, original = loaded.context, ready.context
        for field in (
            "bounds",
            "is_lane",
            "is_drivable",
            "is_intersection",
            "on_route",
            "light_bounds",
        ):
            np.testing.assert_array_equal(getattr(context, field), getattr(original, field))
        for field in ("polygons", "light_polygons"):
            assert list(shapely.to_wkb(getattr(context, field))) == list(
                shapely.to_wkb(getattr(original, field))
            )
        assert context.centerline.equals_exact(original.centerline, 0.0)
        assert scene.token == loaded.token
    assert checked >= 5


def test_many_candidates_of_one_token_equal_scoring_each_alone(splits):
    directory = splits / "one"
    cache = metric_cache.open_metric_cache(
        metric_cache.build_metric_cache(directory, splits / "one_cache", progress=False), directory
    )
    split, roadmap = metric_cache.opened_split(directory)
    index = next(
        i
        for i in range(len(cache))
        if cache.prepared(i) is not None and cache.prepared(i).previous_start is not None
    )
    scene = metric_cache.prepare_tokens(split, roadmap, [index])[0][0]
    base = constant_velocity_plans(
        np.asarray(split.arrays["ego_status"][index : index + 1], np.float64)
    )[0]
    rng = np.random.default_rng(0)
    plans = base[None] + rng.normal(0.0, [1.0, 0.8, 0.05], (7, 8, 3)).cumsum(axis=1)
    previous = base[None] + rng.normal(0.0, [0.5, 0.3, 0.02], (7, 8, 3)).cumsum(axis=1)
    ready = cache.prepared(index)
    for earlier in (previous, None):
        many = score_candidates(ready, plans, previous_plans=earlier, batch_size=3)
        alone = [
            score_token(scene, plans[k], previous_poses=None if earlier is None else earlier[k])
            for k in range(len(plans))
        ]
        _close_rows(alone, many)
        assert len({r.score for r in many}) > 1  # the candidates score differently
    with pytest.raises(ValueError, match=r"plans\[2\] contains NaN"):
        score_candidates(ready, np.where(np.arange(7)[:, None, None] == 2, np.nan, plans))


def test_damaged_cache_files_are_one_line_errors(splits, tmp_path):
    directory = splits / "one"
    cache_dir = metric_cache.build_metric_cache(directory, tmp_path / "cache", progress=False)
    target = cache_dir / "reference_states.npy"
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ValueError, match=r"reference_states.npy has \d+ bytes.*truncated") as e:
        metric_cache.open_metric_cache(cache_dir, directory)
    assert "\n" not in str(e.value) and "python -m eval.metric_cache build" in str(e.value)
    corrupt = bytearray(data)
    corrupt[len(data) // 2] ^= 0xFF  # same size, one byte changed
    target.write_bytes(bytes(corrupt))
    later = target.stat().st_mtime_ns + 10**9  # an edit a second later (coarse clocks)
    os.utime(target, ns=(later, later))
    with pytest.raises(ValueError, match=r"reference_states.npy does not match its sha256"):
        metric_cache.open_metric_cache(cache_dir, directory)
    with pytest.raises(ValueError, match="reference_states.npy does not match its sha256"):
        runner.ScoredSplit.open(directory, metric_cache=cache_dir)
    # Building again replaces the damaged cache; then it opens.
    metric_cache.build_metric_cache(directory, cache_dir, progress=False)
    assert metric_cache.open_metric_cache(cache_dir, directory).prepared(0) is not None
    (cache_dir / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match="manifest.json is not valid JSON"):
        metric_cache.open_metric_cache(cache_dir, directory)
    metric_cache.build_metric_cache(directory, cache_dir, progress=False)  # repaired
    assert metric_cache.open_metric_cache(cache_dir, directory).prepared(0) is not None
    # A build never replaces what is not a metric cache.
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="is a folder of other files"):
        metric_cache.build_metric_cache(directory, tmp_path / "notes", progress=False)
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"


def test_a_cache_of_another_config_or_split_is_not_served(splits, tmp_path, capsys):
    directory = splits / "one"
    default = metric_cache.default_location(tmp_path / "split")
    # A copy of the split beside which the default cache lives.
    shutil.copytree(directory, tmp_path / "split")
    built = metric_cache.build_metric_cache(tmp_path / "split", progress=False)
    assert built == default
    other = ScoringConfig(ep_reference_cut_5s=True)
    with pytest.raises(ValueError, match=r"built for another ScoringConfig; rebuild it"):
        metric_cache.open_metric_cache(default, tmp_path / "split", config=other)
    with pytest.raises(ValueError, match=r"built for another split"):
        metric_cache.open_metric_cache(default, splits / "two")
    # The default location is read when current ...
    assert runner.ScoredSplit.open(tmp_path / "split").metric_cache is not None
    # ... and a stale one is not served: the references are prepared in memory.
    manifest = json.loads((default / "manifest.json").read_text())
    manifest["key"]["scoring_config_sha256"] = "0" * 64
    (default / "manifest.json").write_text(json.dumps(manifest))
    stale = runner.ScoredSplit.open(tmp_path / "split")
    assert stale.metric_cache is None and "another ScoringConfig" in stale.reference_source
    with pytest.raises(ValueError, match="another ScoringConfig"):
        runner.ScoredSplit.open(tmp_path / "split", metric_cache=default)
    # Asked to build, it is rebuilt for the current config; a current one is kept as is.
    rebuilt = runner.ScoredSplit.open(tmp_path / "split", build_metric_cache=True)
    assert rebuilt.metric_cache is not None
    stamp = (default / "manifest.json").stat().st_mtime_ns
    assert metric_cache.main(["build", "--split", str(tmp_path / "split"), "--quiet"]) == 0
    assert (default / "manifest.json").stat().st_mtime_ns == stamp
    assert "10 tokens" in capsys.readouterr().out
    # The other config gets a cache of its own.
    metric_cache.build_metric_cache(
        tmp_path / "split", tmp_path / "other", config=other, progress=False
    )
    cut = metric_cache.open_metric_cache(tmp_path / "other", tmp_path / "split", config=other)
    scene = metric_cache.prepare_tokens(*metric_cache.opened_split(tmp_path / "split"), [0])[0][0]
    np.testing.assert_array_equal(
        cut.prepared(0).reference_states, prepare_token(scene, other).reference_states
    )


def test_workers_read_the_cache_from_disk(splits):
    pytest.importorskip("ray")
    import ray

    directory = splits / "two"
    cache_dir = metric_cache.build_metric_cache(directory, splits / "two_cache", progress=False)
    two = WorkerOptions(workers=2)
    try:
        rebuilt = metric_cache.build_metric_cache(
            directory, splits / "two_cache_ray", workers=two, force=True, progress=False
        )
        for name in json.loads((cache_dir / "manifest.json").read_text())["files"]:
            assert (rebuilt / name).read_bytes() == (cache_dir / name).read_bytes(), name
        cached = runner.ScoredSplit.open(directory, metric_cache=cache_dir)
        plans = _new_planner(cached)
        _assert_same_rows(
            runner.score_plans(cached, plans), runner.score_plans(cached, plans, workers=two)
        )
    finally:
        ray.shutdown()


def test_filter_verdicts_read_from_the_cache_equal_those_prepared_here(splits):
    from eval.filters import SceneFilter, judge
    from scenes.split import open_split

    directory = splits / "one"
    cache = metric_cache.open_metric_cache(
        metric_cache.build_metric_cache(directory, splits / "one_cache", progress=False), directory
    )
    split = open_split(directory)
    scoring = SceneFilter(
        name="scores", description="both scored rules", constant_velocity_max=0.8, human_min=0.8
    )
    decided, reasons, scores = judge(split, scoring)
    assert len(scores) == len(split)  # every token scored
    cached = judge(split, scoring, metric_cache=cache)
    np.testing.assert_array_equal(cached[0], decided)
    assert cached[1:] == (reasons, scores)
