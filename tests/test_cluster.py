"""Workers: tasks on a local Ray cluster give what they give in this process, a killed
worker's task is run again, and a bank or a set of splits built on 2 workers equals the
one built here."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from cluster import IN_PROCESS, WorkerOptions, map_tasks
from eval import runner
from eval.report import HUMAN_LOG, PDM_CLOSED
from memory_bank.bank import MemoryBank
from roads import netgenerate
from scenes.__main__ import main as scenes_main
from scenes.generate import SplitConfig, generate_split
from scenes.street_view import build_bank

TWO = WorkerOptions(workers=2)
FIELDS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


@pytest.fixture(scope="module")
def ray_cluster():
    """One local 2-CPU Ray cluster for the module (the first parallel map_tasks starts it,
    which takes seconds); shut down at the end. Ray is the [ray] extra; [test] installs it."""
    yield
    import ray

    ray.shutdown()


def test_in_process_runs_in_order():
    def _square(x):
        return x * x

    assert list(map_tasks(_square, [3, 1, 2], options=IN_PROCESS, progress=False)) == [
        (0, 9),
        (1, 1),
        (2, 4),
    ]


def test_bad_worker_options_are_one_line():
    with pytest.raises(ValueError, match=r"--workers must be an integer >= 1, got 0"):
        WorkerOptions(workers=0)
    with pytest.raises(ValueError, match="--ray-address must be HOST:PORT or auto"):
        WorkerOptions(address=" ")


def test_ray_results_equal_in_process(ray_cluster):
    def _square(x):  # defined here: Ray ships it by value (test modules are not importable)
        return x * x

    tasks = list(range(12))
    here = dict(map_tasks(_square, tasks, options=IN_PROCESS, progress=False))
    there = dict(map_tasks(_square, tasks, options=TWO, progress=False))
    assert there == here == {i: i * i for i in tasks}


def test_killed_worker_task_is_retried(ray_cluster, tmp_path):
    marker_dir = str(tmp_path)

    def die_once(task):
        # The first attempt of task 2 kills its worker process (as an OOM kill would).
        marker = os.path.join(marker_dir, f"attempt_{task}")
        if task == 2 and not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(1)
        return task + 100

    results = dict(map_tasks(die_once, list(range(5)), options=TWO, progress=False))
    assert results == {i: i + 100 for i in range(5)}
    assert os.path.exists(os.path.join(marker_dir, "attempt_2"))


def test_a_task_error_is_the_task_s_own_exception(ray_cluster):
    def _check(x):
        if x == 3:
            raise ValueError(f"task {x} is bad: pick another")
        return x

    for options in (IN_PROCESS, TWO):
        with pytest.raises(ValueError) as raised:
            dict(map_tasks(_check, list(range(6)), options=options, progress=False))
        assert type(raised.value) is ValueError, type(raised.value)
        assert str(raised.value) == "task 3 is bad: pick another"


def _digests(directory):
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.iterdir())
        if p.is_file()
    }


def test_bank_on_two_workers_is_byte_identical(ray_cluster, tmp_path):
    net = netgenerate(tmp_path, "grid", grid_number=3, grid_length=100)
    here = build_bank(net, tmp_path / "here", size=32, dim=16, batch_size=16, progress=False)
    build_bank(net, tmp_path / "there", size=32, dim=16, batch_size=16, progress=False, workers=TWO)
    assert len(here.node_xy) > 3 * 16  # several batches, so the workers share them
    assert _digests(tmp_path / "here") == _digests(tmp_path / "there")
    np.testing.assert_array_equal(MemoryBank.load(tmp_path / "there").embeddings, here.embeddings)


def test_splits_on_two_workers_are_byte_identical(ray_cluster, tmp_path):
    """`python -m scenes generate` of three splits (one two-stage) on 2 local workers
    writes the files that one `generate_split` call per split writes here."""
    net = netgenerate(tmp_path, "grid", grid_number=3, grid_length=100)
    plans = [("a", 1, 6, (10.0, 30.0)), ("b", 2, 8, (15.0, 35.0)), ("c", 3, 6, (10.0, 40.0))]
    for name, seed, tokens, window in plans:
        config = SplitConfig(
            split=name, seed=seed, tokens=tokens, window_s=window, insert_rate_per_s=1.0
        )
        generate_split(net, config, tmp_path / "here" / name, progress=False)
    hard = SplitConfig(
        split="h", seed=4, tokens=2, two_stage=True, stage2_per_group=2, window_s=(10.0, 25.0)
    )
    generate_split(net, hard, tmp_path / "here" / "h", progress=False)
    common = ["generate", "--network", str(net), "--quiet", "--workers", "2"]
    one_stage = [
        *common,
        *("--rate", "1.0", "--split", "a", "b", "c", "--seed", "1", "2", "3"),
        *("--tokens", "6", "8", "6", "--window", "10", "30", "--window", "15", "35"),
        *("--window", "10", "40", "--out", *(str(tmp_path / "there" / n) for n in "abc")),
    ]
    assert scenes_main(one_stage) == 0
    two_stage = [
        *common,
        *("--two-stage", "--stage2-per-group", "2", "--split", "h", "--seed", "4"),
        *("--tokens", "2", "--window", "10", "25", "--out", str(tmp_path / "there" / "h")),
    ]
    assert scenes_main(two_stage) == 0
    for name in ("a", "b", "c", "h"):
        here = _digests(tmp_path / "here" / name)
        assert len(here) == 24  # manifest, network and 22 arrays
        assert _digests(tmp_path / "there" / name) == here, name
    # The splits differ from one another (seeds and windows), so no task wrote another's.
    assert len({_digests(tmp_path / "here" / n)["ego_pose.npy"] for n in "abch"}) == 4


def _row_values(rows):
    """(labels, numbers) of scorer rows; numbers compare NaN == NaN (EC without a plan)."""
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


def test_scoring_on_two_workers_gives_the_same_rows(ray_cluster, tmp_path):
    """Preparation (PDM-Closed per token) and scoring in tiles on 2 workers give the rows
    of the in-process run, field by field."""
    net = netgenerate(tmp_path, "grid", grid_number=3, grid_length=100)
    count = runner.SCORING_TILE + 6  # two tiles, the second a short one
    config = SplitConfig(
        split="test",
        seed=1,
        tokens=count,
        window_s=(10.0, 60.0),
        insert_rate_per_s=1.0,
        max_agents=8,
    )
    generate_split(net, config, tmp_path / "split", progress=False)
    here = runner.ScoredSplit.open(tmp_path / "split")
    there = runner.ScoredSplit.open(tmp_path / "split", workers=TWO)
    assert len(here) == len(there) == count
    for which in (PDM_CLOSED, HUMAN_LOG):
        plans = runner.reference_plans(here, which)
        np.testing.assert_array_equal(runner.reference_plans(there, which), plans)
        rows_here = runner.score_plans(here, plans)
        rows_there = runner.score_plans(there, plans, workers=TWO)
        labels, numbers = _row_values(rows_here)
        labels_there, numbers_there = _row_values(rows_there)
        assert labels_there == labels
        np.testing.assert_array_equal(numbers_there, numbers)
        assert sum(r.valid for r in rows_here) > count // 2
