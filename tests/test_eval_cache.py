"""The evaluation cache: entries are folders in the one folder format, read back only under
their own key, whole or not at all; entries of the earlier flat layout are converted."""

from __future__ import annotations

import json
import math
import os

import numpy as np

from eval.cache import EvaluationCache
from eval.report import Evaluation, StageSummary
from eval.scoring.results import TokenScore
from scenes.split import split_key


def _record(epdms: float, condition: str = "nominal") -> Evaluation:
    return Evaluation(
        planner="LTF",
        split="test",
        condition=condition,
        seed=0,
        epdms=epdms,
        stages=(StageSummary("S1", 2, {"nc": 1.0}, epdms),),
        units=("a", "b"),
        unit_scores=(epdms, epdms),
    )


ROWS = [TokenScore("a", True, score=0.25), TokenScore("b", False)]
PLANS = (np.arange(2 * 8 * 3).reshape(2, 8, 3) / 7.0).astype(np.float32)


def _as_json(record: Evaluation | None) -> str:
    return json.dumps(None if record is None else record.to_json(), sort_keys=True)


def test_an_entry_is_read_back_only_under_its_key(tmp_path):
    cache = EvaluationCache(tmp_path / "evaluations")
    assert cache.get("LTF", 0, "test", "nominal", "k1") is None
    cache.put(_record(0.5), "k1", ROWS, PLANS)
    assert _as_json(cache.get("LTF", 0, "test", "nominal", "k1")) == _as_json(_record(0.5))
    assert cache.get("LTF", 0, "test", "nominal", "k2") is None
    plans, scores = cache.plans_and_scores("LTF", 0, "test", "k1")
    np.testing.assert_array_equal(plans, PLANS.astype(np.float32))
    assert plans.dtype == np.float32
    np.testing.assert_array_equal(scores, [0.25, math.nan])
    assert cache.plans_and_scores("LTF", 0, "test", "k2") is None
    # A corrupted condition's record carries no plans.
    cache.put(_record(0.4, "sensor/fog"), "k1", ROWS)
    assert cache.get("LTF", 0, "test", "sensor/fog", "k1").epdms == 0.4
    assert cache.plans_and_scores("LTF", 0, "test", "k1", condition="sensor/fog") is None
    # Replaced under a new key: the old record is gone, the new one is read.
    cache.put(_record(0.75), "k2", ROWS, PLANS + 1)
    assert cache.get("LTF", 0, "test", "nominal", "k1") is None
    assert cache.get("LTF", 0, "test", "nominal", "k2").epdms == 0.75
    np.testing.assert_array_equal(
        cache.plans_and_scores("LTF", 0, "test", "k2")[0], (PLANS + 1).astype(np.float32)
    )
    # Nothing but the entry folders and no leftover staging or lock files.
    assert sorted(p.name for p in (tmp_path / "evaluations").iterdir()) == [
        "LTF__0__test__nominal",
        "LTF__0__test__sensor_fog",
    ]


def test_a_damaged_entry_is_a_miss_and_is_rewritten(tmp_path):
    cache = EvaluationCache(tmp_path)
    cache.put(_record(0.5), "k", ROWS, PLANS)
    plans = tmp_path / "LTF__0__test__nominal" / "plans.npy"
    with open(plans, "r+b") as handle:
        handle.truncate(plans.stat().st_size - 8)
    assert cache.get("LTF", 0, "test", "nominal", "k") is None
    assert cache.plans_and_scores("LTF", 0, "test", "k") is None
    cache.put(_record(0.5), "k", ROWS, PLANS)
    assert cache.get("LTF", 0, "test", "nominal", "k").epdms == 0.5


def _flat_entry(folder, key: str, record: Evaluation, *, record_first: bool) -> None:
    """An entry as the earlier layout wrote it: key, plans, scores, then the record (or, for
    a write cut short after an older record, the record before the key)."""
    base = folder / "LTF__0__test__nominal"
    folder.mkdir(parents=True, exist_ok=True)
    np.save(f"{base}.plans.npy", PLANS.astype(np.float32))
    np.save(f"{base}.scores.npy", np.array([0.25, math.nan]))
    stamp, json_path = folder / f"{base.name}.key", folder / f"{base.name}.json"
    stamp.write_text(key)
    json_path.write_text(json.dumps(record.to_json()))
    early, late = (json_path, stamp) if record_first else (stamp, json_path)
    os.utime(early, ns=(1_000_000_000, 1_000_000_000))
    os.utime(late, ns=(2_000_000_000, 2_000_000_000))


def test_flat_entries_are_converted_unless_cut_short(tmp_path):
    _flat_entry(tmp_path / "good", "k", _record(0.5), record_first=False)
    cache = EvaluationCache(tmp_path / "good")
    assert _as_json(cache.get("LTF", 0, "test", "nominal", "k")) == _as_json(_record(0.5))
    assert sorted(p.name for p in (tmp_path / "good").iterdir()) == ["LTF__0__test__nominal"]
    np.testing.assert_array_equal(cache.plans_and_scores("LTF", 0, "test", "k")[0], PLANS)
    # A new key written over an old record, cut short before the record: the old record
    # must not be read under the new key.
    _flat_entry(tmp_path / "cut", "new", _record(0.5), record_first=True)
    cache = EvaluationCache(tmp_path / "cut")
    assert cache.get("LTF", 0, "test", "nominal", "new") is None
    assert list((tmp_path / "cut").iterdir()) == []


def test_saved_plans_by_seed_follow_the_split(tmp_path):
    cache = EvaluationCache(tmp_path)
    split_dir = tmp_path / "split"
    split_dir.mkdir()
    (split_dir / "manifest.json").write_text('{"format": "x"}')
    current = split_key(split_dir)
    for seed, key in ((0, f"{current}/run0"), (1, "0123456789abcdef/run1"), (2, f"{current}/r2")):
        record = Evaluation(**{**_record(0.5).__dict__, "seed": seed})
        cache.put(record, key, ROWS, PLANS + seed)
    found = cache.saved_plans("LTF", split_dir, "test")
    assert sorted(found) == [0, 2]
    np.testing.assert_array_equal(found[2], (PLANS + 2).astype(np.float32))
