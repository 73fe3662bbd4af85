"""Evaluation runner and CLI on a real netgenerate grid: SUMO traffic, a memory bank, a
tiny PriorEye planner trained for a few steps and restored from its orbax checkpoint.

The runner's numbers are checked against the scorer called directly and against
aggregations written out in the test."""

import dataclasses
import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from eval import adapter, conditions, report, runner
from eval.scoring import score_token
from roads.networks import netgenerate
from train.predict import load_planner

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from scenes.__main__ import main as scenes_main
    from train.config import load_file, override
    from train.trainer import train_and_evaluate

    root = tmp_path_factory.mktemp("eval_world")
    net = netgenerate(
        root, "grid", grid_number=3, grid_length=100, default_lanenumber=2, tls_guess=True
    )
    common = ["--network", str(net), "--rate", "0.5", "--quiet"]
    assert (
        scenes_main(["build-bank", "--out", str(root / "bank"), "--network", str(net), "--quiet"])
        == 0
    )
    assert (
        scenes_main(
            [
                "generate",
                "--split",
                "test",
                "--tokens",
                "12",
                "--window",
                "10",
                "30",
                "--out",
                str(root / "test"),
                *common,
            ]
        )
        == 0
    )
    assert (
        scenes_main(
            [
                "generate",
                "--split",
                "hard",
                "--seed",
                "2",
                "--two-stage",
                "--stage2-per-group",
                "2",
                "--tokens",
                "2",
                "--window",
                "10",
                "25",
                "--out",
                str(root / "hard"),
                *common,
            ]
        )
        == 0
    )
    config = override(load_file(str(REPO / "train/configs/tiny.py")), "optim.total_steps=3")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_and_evaluate(
            config, root / "run", split_dir=root / "test", bank_dir=root / "bank", progress=False
        )
    planner = load_planner(root / "run")
    return {
        "root": root,
        "planner": planner,
        "test": runner.ScoredSplit.open(root / "test"),
        "hard": runner.ScoredSplit.open(root / "hard"),
    }


@pytest.fixture(scope="module")
def nominal(world):
    out = {}
    for name in ("test", "hard"):
        out[name] = runner.evaluate(
            world["planner"], world[name], bank_dir=world["root"] / "bank", batch_size=8
        )
    return out


def _direct_rows(split, poses):
    """The scorer called directly on scenes built here, with the predecessor's plan."""
    rows = []
    for index in range(len(split)):
        token = split.split.token(index)
        scene = adapter.scene(split.split.roadmap(), token)
        previous = poses[token.prev_index] if token.prev_index >= 0 else None
        rows.append(score_token(scene, poses[index], previous_poses=previous))
    return rows


def test_one_stage_numbers_match_the_scorer(world, nominal):
    split = world["test"]
    evaluation, rows, plans = nominal["test"]
    direct = _direct_rows(split, plans.poses)
    assert all(r.valid for r in direct)
    for mine, theirs in zip(rows, direct, strict=True):
        assert mine.score == pytest.approx(theirs.score, abs=1e-12)
        assert mine.filtered == theirs.filtered
    assert evaluation.epdms == pytest.approx(np.mean([r.score for r in direct]), abs=1e-12)
    stage = evaluation.stages[0]
    assert stage.stage == "S1" and stage.tokens == len(split)
    for name in report.METRIC_NAMES:
        values = [getattr(r.filtered, name) for r in direct]
        values = [v for v in values if not math.isnan(v)]
        assert stage.metrics[name] == pytest.approx(np.mean(values), abs=1e-12)
    # The table prints those numbers in percent.
    table = report.table1([evaluation], split=split.name)
    assert table.rows[0][-1].mean == pytest.approx(evaluation.epdms)
    assert f"{100 * evaluation.epdms:.1f}" in report.to_text(table)
    # EC needs the plan 0.5 s earlier: NaN exactly on the first token of each run.
    prev = split.prev_index
    for index, row in enumerate(rows):
        assert math.isnan(row.filtered.ec) == (prev[index] < 0)


def test_two_stage_aggregate_by_hand(world, nominal):
    split = world["hard"]
    evaluation, rows, _ = nominal["hard"]
    arrays = split.split.arrays
    stage, group, is_prev = arrays["stage"], arrays["group"], arrays["is_prev"]
    prev, pose = split.prev_index, arrays["ego_pose"]

    def weighted(anchor, members):
        d2 = np.array(
            [np.sum((pose[j, :2] - np.array(rows[anchor].final_pose[:2])) ** 2) for j in members]
        )
        w = np.exp(-d2 / (2 * 0.1))
        w = w / w.sum() if w.sum() > 1e-12 else np.full(len(members), 1 / len(members))
        return float(np.sum(w * np.array([rows[j].score for j in members])))

    entries = []
    for original in np.flatnonzero((stage == 1) & ~is_prev):
        now = np.flatnonzero((stage == 2) & (group == original) & ~is_prev)
        earlier = [int(prev[j]) for j in now]
        first = rows[original].score * weighted(original, now)
        second = rows[prev[original]].score * weighted(prev[original], earlier)
        entries.append(0.5 * (first + second))
    assert len(entries) == 2
    assert evaluation.epdms == pytest.approx(np.mean(entries), abs=1e-12)
    names = [s.stage for s in evaluation.stages]
    assert names == ["S1", "S2"]
    assert evaluation.stages[0].tokens == 2 and evaluation.stages[1].tokens == 4
    s2 = [rows[j].score for j in np.flatnonzero((stage == 2) & ~is_prev)]
    assert evaluation.stages[1].score == pytest.approx(np.mean(s2), abs=1e-12)


def test_unit_scores_are_the_tokens_or_entries_whose_mean_is_the_epdms(world, nominal):
    # One-stage: every token, named by its index, its score as the scorer gave it.
    evaluation, rows, _ = nominal["test"]
    assert evaluation.units == tuple(str(i) for i in range(len(world["test"])))
    assert evaluation.unit_scores == pytest.approx([r.score for r in rows], abs=0)
    # Two-stage: one entry per stage-1 token (2 here), named by that token; their mean is
    # the two-stage EPDMS checked by hand above.
    evaluation, rows, _ = nominal["hard"]
    arrays = world["hard"].split.arrays
    stage1 = np.flatnonzero((arrays["stage"] == 1) & ~arrays["is_prev"])
    assert evaluation.units == tuple(str(i) for i in stage1)
    assert np.mean(evaluation.unit_scores) == pytest.approx(evaluation.epdms, abs=1e-12)
    # A plan that differs on one entry's stage-1 token changes that entry alone.
    split = world["hard"]
    worse = [
        dataclasses.replace(r, score=0.0) if r.token == evaluation.units[0] else r for r in rows
    ]
    units, scores = runner.unit_scores(split, worse)
    assert scores[0] == 0.0 and scores[1] == pytest.approx(evaluation.unit_scores[1])


def test_batching_and_determinism(world, nominal):
    split = world["test"]
    _, _, plans = nominal["test"]
    # A batch size that does not divide the split (padded last batch) gives the same plans.
    again = runner.plan_split(
        world["planner"], split, bank_dir=world["root"] / "bank", batch_size=5
    )
    np.testing.assert_allclose(again.poses, plans.poses, atol=1e-5)
    # Attention: masses on P and on valid context are fractions summing to one.
    p, c = plans.aux["attention_persistent"], plans.aux["attention_context"]
    assert np.all((p >= 0) & (p <= 1))
    np.testing.assert_allclose(p + c, 1.0, atol=1e-5)
    evaluation = nominal["test"][0]
    assert evaluation.attention_persistent == pytest.approx(float(np.mean(p)), abs=1e-6)


def test_corruptions_change_the_plans(world, nominal):
    split = world["test"]
    _, _, plans = nominal["test"]
    bank = world["root"] / "bank"
    mud = runner.plan_split(
        world["planner"],
        split,
        bank_dir=bank,
        batch_size=8,
        condition=conditions.Condition(sensor="mud_heavy"),
    )
    assert np.abs(mud.poses - plans.poses).max() > 1e-4
    spatial = runner.plan_split(
        world["planner"],
        split,
        bank_dir=bank,
        batch_size=8,
        condition=conditions.Condition(prior="spatial"),
    )
    # 500 m away: the 100 m distance mask drops every context slot, so all attention goes
    # to the persistent memory (RETRIEVAL.md, prior corruptions).
    np.testing.assert_allclose(spatial.aux["attention_persistent"], 1.0, atol=1e-5)
    assert np.abs(spatial.poses - plans.poses).max() > 1e-5


def test_reference_rows(world):
    split = world["test"]
    human, rows = runner.evaluate_reference(split, report.HUMAN_LOG)
    direct = _direct_rows(split, np.stack([split.split.token(i).future for i in range(len(split))]))
    assert human.planner == report.HUMAN_LOG
    assert human.epdms == pytest.approx(np.mean([r.score for r in direct]), abs=1e-12)


def test_cli_help_and_missing_checkpoint(tmp_path):
    script = str(REPO / "eval" / "epdms.py")
    shown = subprocess.run(
        [sys.executable, script, "--help"], capture_output=True, text=True, check=False
    )
    assert shown.returncode == 0 and "--checkpoint" in shown.stdout and "--split" in shown.stdout
    missing = tmp_path / "no_such_run"
    failed = subprocess.run(
        [sys.executable, script, "--checkpoint", str(missing), "--split", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert failed.returncode == 2
    assert "no checkpoint at" in failed.stderr and str(missing) in failed.stderr
    assert "Traceback" not in failed.stderr


def test_cli_end_to_end_matches_the_library(world, nominal, tmp_path):
    from eval.epdms import main

    out = tmp_path / "report"
    code = main(
        [
            "--checkpoint",
            str(world["root"] / "run"),
            "--label",
            "ours",
            "--split",
            str(world["root"] / "test"),
            "--bank",
            str(world["root"] / "bank"),
            "--conditions",
            "nominal,sensor/frost",
            "--no-references",
            "--batch-size",
            "8",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    records = json.loads((out / "evaluations.json").read_text())
    by_condition = {r["condition"]: r for r in records}
    assert set(by_condition) == {"nominal", "sensor/frost"}
    assert by_condition["nominal"]["epdms"] == pytest.approx(nominal["test"][0].epdms, abs=1e-12)
    text = (out / "tables.txt").read_text()
    assert "Table 1" in text and "Table 4" in text and "Frost" in text
    # Its comparisons, paired by token: frost against nominal of the same model.
    assert "Table 4, paired differences on test" in text and "ours: Frost - nominal" in text
    assert by_condition["nominal"]["units"] == [str(i) for i in range(len(world["test"]))]
    paired_csv = (out / "csv" / "table4_test_paired.csv").read_text()
    assert "ci_low" in paired_csv and "ours: Frost - nominal" in paired_csv
    assert (out / "plots" / "table1_test.png").stat().st_size > 1000
    assert (out / "csv" / "table4_test.csv").read_text().count("\n") >= 3
    for kind in ("best1", "worst1"):
        assert (out / "plots" / f"bev_test_{kind}.png").stat().st_size > 1000


def test_cli_reads_a_metric_cache_and_reports_the_same(world, tmp_path, capsys):
    from eval.epdms import main

    hard = str(world["root"] / "hard")
    common = [
        "--checkpoint",
        str(world["root"] / "run"),
        "--label",
        "ours",
        "--split",
        hard,
        "--bank",
        str(world["root"] / "bank"),
        "--batch-size",
        "8",
    ]
    assert main([*common, "--out", str(tmp_path / "plain")]) == 0
    assert "hard: references from prepared in memory (no metric cache at" in (
        capsys.readouterr().err
    )
    cache = tmp_path / "hard_cache"
    assert (
        main(
            [
                *common,
                "--metric-cache",
                str(cache),
                "--build-metric-cache",
                "--out",
                str(tmp_path / "cached"),
            ]
        )
        == 0
    )
    assert f"hard: references from metric cache {cache}" in capsys.readouterr().err
    for name in ("evaluations.json", "tables.txt"):
        assert (tmp_path / "cached" / name).read_text() == (tmp_path / "plain" / name).read_text()
    assert (
        main(
            [
                *common,
                "--metric-cache",
                str(cache),
                "--metric-cache",
                str(cache),
                "--out",
                str(tmp_path / "two"),
            ]
        )
        == 2
    )
    assert "2 --metric-cache for 1 --split" in capsys.readouterr().err


def test_evaluation_cache_is_read_back_and_follows_the_split(world, nominal, tmp_path):
    import shutil

    from eval.cache import EvaluationCache, entry_key

    run = runner.PlannerRun(label="ours", workdir=world["root"] / "run")
    cache = EvaluationCache(tmp_path / "evaluations")
    first = runner.evaluate_all(
        [run],
        [world["test"]],
        bank_dir=world["root"] / "bank",
        batch_size=8,
        progress=False,
        cache=cache,
    )
    assert first.evaluations[0].epdms == pytest.approx(nominal["test"][0].epdms, abs=1e-12)
    key = entry_key(world["root"] / "test", world["root"] / "run")

    def text(records):
        return [json.dumps(r.to_json(), sort_keys=True) for r in records]

    assert text([cache.get("ours", 0, "test", "nominal", key)]) == text(first.evaluations[:1])
    # The second call reads every record back (no rows: nothing was scored again), with the
    # same plans and per-token scores as the first.
    again = runner.evaluate_all(
        [run],
        [world["test"]],
        bank_dir=world["root"] / "bank",
        batch_size=8,
        progress=False,
        cache=cache,
    )
    assert text(again.evaluations) == text(first.evaluations) and again.rows == {}
    for name in (("ours", 0, "test"), (report.PDM_CLOSED, 0, "test")):
        np.testing.assert_array_equal(again.plans[name], first.plans[name])
        np.testing.assert_array_equal(again.scores[name], first.scores[name])
    np.testing.assert_array_equal(again.plans[("ours", 0, "test")], nominal["test"][2].poses)
    # Another split's manifest is another key: the record is not reused.
    copy = tmp_path / "test"
    shutil.copytree(world["root"] / "test", copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["generator_version"] = -1
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert entry_key(copy, world["root"] / "run") != key
    assert cache.get("ours", 0, "test", "nominal", entry_key(copy, world["root"] / "run")) is None


def test_planner_with_priors_needs_the_bank(world):
    run = runner.PlannerRun(label="ours", workdir=world["root"] / "run")
    with pytest.raises(ValueError, match="pass the memory bank"):
        runner.evaluate_all([run], [world["test"]], bank_dir=None, references=False, progress=False)
    with pytest.raises(ValueError, match="pass the memory bank"):
        runner.plan_split(world["planner"], world["test"], bank_dir=None)


def test_demo_cache_keys_follow_the_split_and_the_checkpoint(world, tmp_path):
    import shutil

    from scenes.split import split_key
    from train.workdir import run_key as model_key

    root = world["root"]
    assert split_key(root / "test") == split_key(root / "test") != split_key(root / "hard")
    # A regenerated split has another manifest (generator version, checksums): new key.
    copy = tmp_path / "test"
    shutil.copytree(root / "test", copy)
    assert split_key(copy) == split_key(root / "test")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["generator_version"] = 0
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert split_key(copy) != split_key(root / "test")
    # A copy keeps its key; a checkpoint written again (a retrained model) gets a new one.
    run = tmp_path / "run"
    shutil.copytree(root / "run", run, copy_function=shutil.copy2)
    before = model_key(run)
    assert before == model_key(root / "run")
    latest = max(
        (p for p in (run / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name)
    )
    written = next(p for p in sorted(latest.rglob("*")) if p.is_file())
    stat = written.stat()
    os.utime(written, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    rewritten = model_key(run)
    assert rewritten != before
    # Another config (its config.json) is another model.
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "seed": config["seed"] + 1}))
    assert model_key(run) not in (before, rewritten)


# ------------------------------------------------------------- no silent wrong result


def test_failed_tokens_count_zero_unless_dropped(world, nominal):
    from eval.scoring import TokenScore

    split = world["test"]
    _, rows, _ = nominal["test"]
    scores = np.array([r.score for r in rows])
    worst = int(np.argmin(scores))
    # The planner's worst token replaced by a NaN plan's row: it must not gain by failing.
    failed = list(rows)
    failed[worst] = TokenScore(token=str(worst), valid=False, error="plan is not finite")
    zero = runner.summarise(split, failed, planner="p")
    assert zero.epdms == pytest.approx((scores.sum() - scores[worst]) / len(rows), abs=1e-12)
    assert zero.epdms <= np.mean(scores) and zero.invalid_tokens == 1
    assert zero.stages[0].tokens == len(rows) and zero.failed_tokens == "zero"
    drop = runner.summarise(split, failed, planner="p", failed_tokens="drop")
    assert drop.epdms == pytest.approx(np.delete(scores, worst).mean(), abs=1e-12)
    assert drop.stages[0].tokens == len(rows) - 1
    table = report.table1([zero], split="test")
    assert any("1 token evaluations failed and scored 0" in note for note in table.notes)
    from eval.cli import failed_summary

    assert failed_summary([zero], "zero").strip() == "1 token evaluations failed and scored 0"
    table = report.table1([drop], split="test")
    assert any("left out" in note and "NAVSIM" in note for note in table.notes)
    # Two-stage: the entry of a failed original token is 0 (left out with "drop").
    from eval.scoring import two_stage, two_stage_entry

    hard = world["hard"]
    _, hard_rows, _ = nominal["hard"]
    arrays = hard.split.arrays
    first = int(
        np.flatnonzero(
            (np.asarray(arrays["stage"]) == 1) & ~np.asarray(arrays["is_prev"], dtype=bool)
        )[0]
    )
    broken = list(hard_rows)
    broken[first] = TokenScore(token=str(first), valid=False, error="plan is not finite")
    groups = runner.two_stage_groups(hard, broken)
    assert groups[0].original is broken[first] and two_stage_entry(groups[0]) == 0.0
    others = [two_stage_entry(g) for g in groups[1:]]
    assert runner.summarise(hard, broken, planner="p").epdms == pytest.approx(
        sum(others) / len(groups), abs=1e-12
    )
    assert runner.summarise(hard, broken, planner="p", failed_tokens="drop").epdms == (
        pytest.approx(two_stage(groups, failed="drop"), abs=1e-12)
    )


def _consistent_copy(source, target, edit):
    """A copy of a split whose ego_pose.npy is edited and re-recorded in the manifest (a
    split that passes verification but holds a bad value)."""
    import shutil

    from folders import sha256_file

    shutil.copytree(source, target)
    poses = np.load(target / "ego_pose.npy", mmap_mode="r+")
    edit(poses)
    poses.flush()
    del poses
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["files"]["ego_pose.npy"]["sha256"] = sha256_file(target / "ego_pose.npy")
    (target / "manifest.json").write_text(json.dumps(manifest))
    return target


def test_a_nan_pose_token_is_a_failed_token_and_the_run_goes_on(world, tmp_path):
    def poison(poses):
        poses[3] = np.nan

    copy = _consistent_copy(world["root"] / "test", tmp_path / "test", poison)
    split = runner.ScoredSplit.open(copy)
    evaluation, rows, _ = runner.evaluate(
        world["planner"], split, bank_dir=world["root"] / "bank", batch_size=8
    )
    assert not rows[3].valid and "not finite" in rows[3].error
    assert sum(not r.valid for r in rows) == evaluation.invalid_tokens == 1
    valid = [r.score for r in rows if r.valid]
    assert evaluation.epdms == pytest.approx(sum(valid) / len(rows), abs=1e-12)
    human, _ = runner.evaluate_reference(split, report.HUMAN_LOG)
    assert human.invalid_tokens == 1


def test_each_checkpoint_is_its_own_row(world, tmp_path, capsys):
    import shutil

    from eval.epdms import main

    root = world["root"]
    twin = tmp_path / "twin"
    shutil.copytree(root / "run", twin)  # same config, same seed
    out = tmp_path / "report"
    common = [
        "--split",
        str(root / "test"),
        "--bank",
        str(root / "bank"),
        "--no-references",
        "--batch-size",
        "8",
        "--quiet",
    ]
    assert (
        main(
            [
                "--checkpoint",
                str(root / "run"),
                "--checkpoint",
                str(twin),
                *common,
                "--out",
                str(out),
                "--failed-tokens",
                "drop",
            ]
        )
        == 0
    )
    assert "NAVSIM" in (out / "tables.txt").read_text()  # drop-and-count says so
    records = json.loads((out / "evaluations.json").read_text())
    labels = [r["planner"] for r in records]
    assert (
        len(labels) == 2
        and len(set(labels)) == 2
        and all(r["planner"].startswith("tiny") for r in records)
    ), labels
    assert len(list((out / "tokens").glob("*.csv"))) == 2
    # evaluations.json is written last: a report cut short is never read back as complete.
    written = [p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()]
    assert (out / "evaluations.json").stat().st_mtime_ns == max(written)
    capsys.readouterr()
    # Two explicit labels that are the same: one line, before any work.
    assert (
        main(
            [
                "--checkpoint",
                str(root / "run"),
                "--checkpoint",
                str(twin),
                "--label",
                "a",
                "--label",
                "a",
                *common,
                "--out",
                str(tmp_path / "r2"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--label 'a'" in err
    assert not (tmp_path / "r2").exists()
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(root / "run"), *common, "--batch-size", "0"])
    assert "argument --batch-size: must be an integer >= 1" in capsys.readouterr().err


def test_eval_refuses_tampered_splits_and_a_busy_report(world, tmp_path, capsys):
    from eval.epdms import main
    from tests.test_scenes_dataset import _hold_lock

    root = world["root"]
    copy = _consistent_copy(root / "test", tmp_path / "test", lambda poses: None)
    states = np.load(copy / "ego_states.npy", mmap_mode="r+")
    states[..., 0] += 4.0
    states.flush()
    del states
    common = [
        "--checkpoint",
        str(root / "run"),
        "--bank",
        str(root / "bank"),
        "--no-references",
        "--batch-size",
        "8",
        "--quiet",
    ]
    assert main([*common, "--split", str(copy), "--out", str(tmp_path / "r")]) == 2
    assert "ego_states.npy does not match its sha256" in capsys.readouterr().err
    out = tmp_path / "busy"
    holder = _hold_lock(out)
    try:
        assert main([*common, "--split", str(root / "test"), "--out", str(out)]) == 2
        assert f"being written by process {holder.pid}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert not out.exists()
