"""Report tables: numbers checked against values computed by hand."""

import csv
import io
import json
import math

import pytest

from eval import conditions, report
from eval.report import Evaluation, StageSummary


def _evaluation(planner, condition, seed, epdms, *, stages=1, att=None, split="test"):
    metrics = {m: 0.5 + 0.01 * i + 0.1 * seed for i, m in enumerate(report.METRIC_NAMES)}
    stage_rows = tuple(
        StageSummary(f"S{k + 1}", 10 + k, {m: v - 0.2 * k for m, v in metrics.items()}, epdms)
        for k in range(stages)
    )
    return Evaluation(
        planner=planner,
        split=split,
        condition=condition,
        seed=seed,
        epdms=epdms,
        stages=stage_rows,
        attention_persistent=None if att is None else att,
        attention_context=None if att is None else 1.0 - att,
    )


def test_stat_mean_and_sample_std():
    s = report.stat([0.80, 0.84, 0.88])
    assert s.mean == pytest.approx(0.84)
    # sample std of (0.80, 0.84, 0.88): sqrt((0.0016 + 0 + 0.0016) / 2) = 0.04
    assert s.std == pytest.approx(0.04)
    assert s.n == 3
    assert s.text() == "84.0±4.0"
    assert report.stat([0.5]).text() == "50.0"
    assert report.stat([]).text() == "--"


def test_relative_change_matches_paper_example():
    # Paper Table 4: baseline 44.9 nominal, 40.0 under fingerprints -> -10.9 %.
    value = report.relative_change(report.stat([0.400]), report.stat([0.449]))
    assert value.relative == pytest.approx(100 * (0.400 - 0.449) / 0.449)
    assert value.text() == "40.0 (-10.9%)"


def test_table1_two_stage_rows_and_seed_means():
    evals = [
        _evaluation("LTF", "nominal", 0, 0.20, stages=2),
        _evaluation("LTF", "nominal", 1, 0.30, stages=2),
        _evaluation(report.PDM_CLOSED, "nominal", 0, 0.60, stages=2),
        _evaluation("LTF + PriorEye", "nominal", 0, 0.40, stages=2),
    ]
    table = report.table1(evals, split="test")
    labels = [row[0] for row in table.rows]
    # Two rows per planner, learned planners first, reference rows last.
    assert labels == ["LTF", "", "LTF + PriorEye", "", report.PDM_CLOSED, ""]
    first = table.rows[0]
    assert first[1] == "S1"
    nc = first[2]
    # NC of seed 0 is 0.5, of seed 1 0.6 -> mean 0.55, std sqrt(0.005)
    assert nc.mean == pytest.approx(0.55)
    assert nc.std == pytest.approx(math.sqrt(0.005))
    assert first[-1].mean == pytest.approx(0.25)
    # Stage-2 row: metrics 0.2 lower, no EPDMS cell.
    assert table.rows[1][2].mean == pytest.approx(0.35)
    assert table.rows[1][-1] == ""
    text = report.to_text(table)
    assert "55.0±7.1" in text and "25.0±7.1" in text


def test_table3_prior_corruption():
    evals = [
        _evaluation("base", "nominal", 0, 0.449),
        _evaluation("conly", "nominal", 0, 0.479),
        _evaluation("conly", "prior/visual", 0, 0.385),
        _evaluation("full", "nominal", 0, 0.486, att=0.29),
        _evaluation("full", "prior/visual", 0, 0.453, att=0.97),
    ]
    table = report.table3(evals, split="test", baseline="base", context_only="conly", full="full")
    assert [row[0] for row in table.rows] == ["Nominal", "Visual", "Spatial", "Both"]
    nominal, visual, spatial = table.rows[0], table.rows[1], table.rows[2]
    assert nominal[1].mean == pytest.approx(0.29) and nominal[2].mean == pytest.approx(0.71)
    assert nominal[3].mean == pytest.approx(0.449)
    assert visual[3] == "--"
    assert visual[4].relative == pytest.approx(100 * (0.385 - 0.479) / 0.479)  # -19.6 %
    assert visual[5].relative == pytest.approx(100 * (0.453 - 0.486) / 0.486)  # -6.8 %
    assert visual[1].text() == "0.97"
    assert spatial[5].text() == "--"  # not evaluated


def test_table4_mean_degradation():
    evals = [_evaluation("b", "nominal", 0, 0.5)]
    values = {"fingerprints": 0.45, "handprints": 0.40, "frost": 0.35, "mud_mild": 0.5,
              "mud_heavy": 0.25}
    evals += [_evaluation("b", f"sensor/{k}", 0, v) for k, v in values.items()]
    table = report.table4(evals, split="test", planners={"Baseline": "b"})
    row = table.rows[0]
    assert row[0] == "Baseline" and row[1].mean == pytest.approx(0.5)
    rels = [c.relative for c in row[2:7]]
    assert rels == pytest.approx([-10.0, -20.0, -30.0, 0.0, -50.0])
    assert row[7] == "-22.0%"


def test_table5_groups_and_caption():
    evals = [
        _evaluation(name, "nominal", 0, value, split="val")
        for name, value in (("base", 0.817), ("ponly", 0.822), ("full", 0.844))
    ]
    groups = [("Memory components", "P only", "ponly"), ("Memory components", "P+C", "full")]
    table = report.table5(evals, split="val", baseline="base", groups=groups)
    assert "81.7" in table.title
    assert table.rows[0][0] == "Memory components" and table.rows[1][0] == ""
    assert table.rows[1][2].mean == pytest.approx(0.844)


def test_csv_and_json_round_numbers():
    evals = [_evaluation("b", "nominal", 0, 0.5), _evaluation("b", "nominal", 1, 0.7)]
    table = report.table1(evals, split="test")
    rows = list(csv.DictReader(io.StringIO(report.to_csv(table))))
    epdms = [r for r in rows if r["column"] == "EPDMS"]
    assert len(epdms) == 1 and float(epdms[0]["mean"]) == pytest.approx(0.6)
    assert float(epdms[0]["n"]) == 2
    doc = json.loads(report.dumps([table]))
    assert doc[0]["rows"][0][-1]["mean"] == pytest.approx(0.6)


def test_evaluation_json_round_trip():
    e = _evaluation("full", "prior/both", 2, 0.4, stages=2, att=0.9)
    assert Evaluation.from_json(json.loads(json.dumps(e.to_json()))) == e


def test_conditions_parse_and_errors():
    for cond in conditions.all_conditions():
        assert conditions.parse(cond.name) == cond
    assert len(conditions.all_conditions()) == 1 + 5 + 3
    with pytest.raises(ValueError, match="unknown sensor corruption"):
        conditions.Condition(sensor="rain")
    with pytest.raises(ValueError, match="one corruption at a time"):
        conditions.Condition(sensor="frost", prior="visual")
    with pytest.raises(ValueError, match="unknown condition"):
        conditions.parse("fog")


def test_bar_chart_series_and_png(tmp_path):
    import matplotlib.image

    from eval import plots

    evals = [_evaluation("b", "nominal", 0, 0.5, stages=2), _evaluation("b", "nominal", 1, 0.7,
             stages=2)]
    table = report.table1(evals, split="test")
    groups, series, means, stds = plots.bar_series(table)
    assert groups == [*(m.upper() for m in report.METRIC_NAMES), "EPDMS"]
    assert series == ["b S1", "b S2"]
    assert means[0, -1] == pytest.approx(60.0)
    assert math.isnan(means[1, -1])  # EPDMS only on the first stage row
    assert means[1, 0] == pytest.approx(100 * (0.55 - 0.2))
    assert stds[0, -1] == pytest.approx(100 * math.sqrt(0.02))
    path = plots.bar_chart(table, tmp_path / "t1.png")
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100


def test_bar_series_labels_skip_trailing_text():
    from eval import plots

    evals = [_evaluation("b", "nominal", 0, 0.5), _evaluation("b", "sensor/frost", 0, 0.4)]
    table = report.table4(evals, split="test", planners={"Baseline": "b"})
    groups, series, means, _ = plots.bar_series(table)
    assert series == ["Baseline"]  # not "Baseline -20.0%" from the mean-degradation column
    assert groups[:3] == ["Nominal", "Fingerprints", "Handprints"]
    assert means[0, 0] == pytest.approx(50.0) and math.isnan(means[0, 1])
