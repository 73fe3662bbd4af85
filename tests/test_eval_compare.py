"""eval.compare: paired differences between the same planners of two reports."""

from __future__ import annotations

import pytest

from eval import compare
from eval.report import Evaluation, StageSummary
from eval.report_files import write_report

UNITS = ("u1", "u2", "u3", "u4")


def _record(planner: str, scores, *, seed: int = 0, units=UNITS, split: str = "test"):
    mean = sum(scores) / len(scores)
    return Evaluation(
        planner=planner,
        split=split,
        condition="nominal",
        seed=seed,
        epdms=mean,
        stages=(StageSummary("S1", len(scores), {"nc": 1.0}, mean),),
        units=tuple(units),
        unit_scores=tuple(scores),
    )


A = [_record("LTF", [0.5, 0.6, 0.7, 0.8]), _record("Blind", [0.5, 0.5, 0.5, 0.5])]
B = [_record("LTF", [0.6, 0.6, 0.9, 0.8]), _record("Oracle", [0.9, 0.9, 0.9, 0.9])]


def test_the_shared_planners_are_compared_unit_by_unit():
    (table,) = compare.compare(A, B, names=("3000", "6000"))
    assert [row[0] for row in table.rows] == ["LTF: 6000 - 3000"]
    points = table.rows[0][1].interval
    # Per-unit differences 0.1, 0, 0.2, 0: their mean, and a bootstrap interval within them.
    assert points.estimate == pytest.approx(0.075, abs=1e-12)
    assert 0.0 <= points.low <= 0.075 <= points.high <= 0.2
    relative = table.rows[0][2].interval
    assert relative.estimate == pytest.approx(100 * 0.075 / 0.65, abs=1e-9)
    assert table.rows[0][4] == "4"  # units


def test_seeds_filter_and_bad_input_are_refused():
    a = A + [_record("LTF", [0.0, 0.0, 0.0, 0.0], seed=1)]
    (kept,) = compare.compare(a, B, seeds=[0])
    assert kept.rows[0][1].interval.estimate == pytest.approx(0.075, abs=1e-12)
    (both,) = compare.compare(a, B)  # seed 1 of A is in A's mean: (0.65 + 0) / 2
    assert both.rows[0][1].interval.estimate == pytest.approx(0.725 - 0.325, abs=1e-12)
    with pytest.raises(ValueError, match="share no planner"):
        compare.compare(A, B, seeds=[3])
    with pytest.raises(ValueError, match="other units"):
        compare.compare(A, [_record("LTF", [0.1, 0.2, 0.3, 0.4], units=("x", "u2", "u3", "u4"))])
    with pytest.raises(ValueError, match="different names"):
        compare.compare(A, B, names=("same", "same"))


def test_command_line(tmp_path, capsys):
    write_report(tmp_path / "a", [], A, charts=False)
    write_report(tmp_path / "b", [], B, charts=False)
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b"), "--names", "x", "y"]) == 0
    out = capsys.readouterr().out
    assert "LTF: y - x" in out and "+7.5 [" in out and "Oracle" not in out
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "missing")]) == 2
    assert "no evaluations at" in capsys.readouterr().err
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b"), "--seeds", "x"]) == 2
    assert "--seeds takes" in capsys.readouterr().err
