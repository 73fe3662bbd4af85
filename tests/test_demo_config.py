"""The demo's sizes and its plan: every table it prints gets the evaluations it needs."""

import math

import pytest

from eval import conditions, demo, headroom, report
from eval.demo_config import ABLATION_ROWS, SIZES, get_config
from eval.report import Evaluation, StageSummary
from scenes.observation import ObservationConfig
from train import configs
from train.configs import config_path


def test_sizes_name_existing_configs_and_full_has_three_seeds():
    for size in SIZES:
        config = get_config(size)
        for model in config.models:
            assert config_path(model.config).is_file(), model.config
        assert {s.name for s in config.splits} == {"train", "val", "test", "navhard"}
        assert config.split("navhard").two_stage and not config.split("test").two_stage
    demo_size = get_config("demo")
    for name in ("full", "paper"):
        full = get_config(name)
        assert len(full.seeds) >= 3
        # Every Table 5 configuration is trained in the full and paper settings.
        assert {m for _, _, m in ABLATION_ROWS} <= set(full.models)
    # `full` trains the demo's planner size for longer on its own, powered splits: more
    # of every evaluation split, generated before the same scene filters.
    full = get_config("full")
    assert full.train_size == demo_size.train_size and demo_size.train_steps is None
    assert full.train_steps == 3000
    assert full.data != demo_size.data
    for plan in demo_size.splits:
        bigger = full.split(plan.name)
        assert bigger.tokens > plan.tokens and bigger.filter == plan.filter
        assert plan.filter == ("stationary" if plan.name == "train" else "navsim")
    assert set(demo_size.models) < set(full.models) and demo_size.seeds[0] in full.seeds
    assert "blind" in {m.config for m in demo_size.models}
    assert get_config("paper").data != demo_size.data
    with pytest.raises(ValueError, match="unknown demo size"):
        get_config("huge")
    with pytest.raises(ValueError, match="no split"):
        get_config("demo").split("nope")


def test_select_keeps_the_references_and_refuses_what_the_size_lacks():
    full = get_config("full")
    table1 = full.select(models=["blind", "oracle"], seeds=[0, 1], steps=3000)
    assert [m.config for m in table1.models] == ["baseline", "prioreye", "blind", "oracle"]
    assert (table1.seeds, table1.train_steps, table1.splits) == ((0, 1), 3000, full.splits)
    # The plan asks only for the chosen models, and still every table's reference.
    labels = {label for label, _, _ in demo.evaluation_plan(table1)}
    assert labels == {m.label for m in table1.models}
    assert full.select() == full
    with pytest.raises(ValueError, match="size 'demo' has no model 'oracle'; choose from"):
        get_config("demo").select(models=["oracle"])
    with pytest.raises(ValueError, match="distinct non-negative"):
        full.select(seeds=[1, 1])
    with pytest.raises(ValueError, match="positive"):
        full.select(steps=0)
    assert demo.main(["--seeds", "x"]) == 2 and demo.main(["--models", "nope"]) == 2
    # Another raster reaches every split's generation config.
    speed = ObservationConfig(vehicle_speed=True)
    assert full.select(observation=speed).observation == speed
    assert full.observation == ObservationConfig()
    assert demo.main(["--range", "-1"]) == 2 and demo.main(["--range", "nan"]) == 2
    # Without ablations there is no Table 5 (rather than an empty one).
    records = [
        _record(label, split, condition.name, seed, 0.5)
        for label, split, chosen in demo.evaluation_plan(table1)
        for seed in table1.seeds
        for condition in chosen
    ]
    names = {t.name for t in demo.make_tables(table1, records)}
    assert "table1_test" in names and not any(n.startswith("table5") for n in names)


def test_configs_carry_their_table_labels():
    labels = [configs.label(name) for name in configs.names()]
    assert len(set(labels)) == len(labels) and "common" not in configs.names()
    assert (configs.label("baseline"), configs.label("prioreye")) == ("LTF", "LTF + PriorEye")
    for size in SIZES:
        for model in get_config(size).models:
            assert model.label == configs.label(model.config)
    with pytest.raises(ValueError, match="no experiment config 'nope'; use one of"):
        configs.label("nope")


def _record(label, split, condition, seed, value):
    stage = StageSummary("S1", 10, {m: value for m in report.METRIC_NAMES}, value)
    stages = (
        (stage, StageSummary("S2", 20, dict(stage.metrics), value))
        if split == "navhard"
        else (stage,)
    )
    with_priors = label != "LTF"
    return Evaluation(
        planner=label,
        split=split,
        condition=condition,
        seed=seed,
        epdms=value,
        stages=stages,
        attention_persistent=0.3 if with_priors else None,
        attention_context=0.7 if with_priors else None,
        units=tuple(str(i) for i in range(10)),
        unit_scores=(value,) * 10,
    )


@pytest.mark.parametrize("size", SIZES)
def test_plan_feeds_every_table(size):
    config = get_config(size)
    records = []
    for label, split, chosen in demo.evaluation_plan(config):
        for seed in config.seeds:
            for k, condition in enumerate(chosen):
                records.append(_record(label, split, condition.name, seed, 0.5 + 0.01 * k))
    for split in ("test", "navhard"):
        for which in (report.PDM_CLOSED, report.HUMAN_LOG):
            records.append(_record(which, split, "nominal", 0, 0.9))
    # The headroom analysis's variants of Table 1's LTF-family rows on test.
    headroom_labels = [m.label for m in demo.HEADROOM_MODELS if m in config.models]
    for label in headroom_labels:
        for seed in config.seeds:
            for k, variant in enumerate(headroom.VARIANTS[1:]):
                name = headroom.condition_name(variant)
                records.append(_record(label, "test", name, seed, 0.6 + 0.1 * k))
    tables = {t.name: t for t in demo.make_tables(config, records)}
    rows = tables.pop("headroom_test").rows
    assert [(r[0], r[1]) for r in rows] == [
        (label, v) for label in headroom_labels for v in headroom.VARIANTS
    ]
    gaps = tables.pop("headroom_test_paired").rows
    assert [r[1].interval.estimate for r in gaps[:3]] == pytest.approx([0.1, 0.2, 0.3])
    assert set(tables) == {
        "table1_test",
        "table1_navhard",
        "table3_navhard",
        "table4_navhard",
        "table5_val",
        "table1_test_paired",
        "table1_navhard_paired",
        "table3_navhard_paired",
        "table4_navhard_paired",
        "table5_val_paired",
        "claims",
    }
    # Every comparison and every claim of the paper has its evaluations (no "--").
    for name, table in tables.items():
        if name.endswith("_paired") or name == "claims":
            column = 3 if name == "claims" else 1
            assert all(not math.isnan(row[column].interval.estimate) for row in table.rows), name
    sources = {row[0] for row in tables["claims"].rows}
    assert sources == {"Table 1", "Table 2", "Table 3", "Table 4", "Table 5"}
    # Table 4: every sensor column has a number for both rows.
    for row in tables["table4_navhard"].rows:
        cells = row[1 : 1 + 1 + len(conditions.SENSOR_CORRUPTIONS)]
        assert all(isinstance(c, report.Stat) and c.n == len(config.seeds) for c in cells)
    # Table 3: C only and P + C under every prior corruption, attention of the full model.
    for row in tables["table3_navhard"].rows:
        assert row[1].n == len(config.seeds) and row[4].n > 0 and row[5].n > 0
    # Table 5: one number per configured row, the baseline in the caption.
    assert all(row[2].n == len(config.seeds) for row in tables["table5_val"].rows)
    assert len(tables["table5_val"].rows) == len(config.ablation_rows)
    # Only groups with a trained ablation appear: demo trains P only and C only.
    groups = {row[0] for row in config.ablation_rows}
    assert groups == (
        {"Memory components"}
        if size == "demo"
        else {"Retrieval strategy", "Memory components", "Contextual memory", "Memory gate"}
    )
    assert "--" not in tables["table5_val"].title
    # Table 1 on navhard: stage 1 and stage 2 rows for the planners and the references.
    labels = [row[0] for row in tables["table1_navhard"].rows if row[0]]
    assert labels[-2:] == [report.PDM_CLOSED, report.HUMAN_LOG]
    assert "LTF" in labels and "LTF + PriorEye" in labels
    # The second planner family: in `full` and `paper` only, with its own paired difference.
    gtrs = {"GTRS-Dense", "GTRS-Dense + PriorEye"}
    paired = [row[0] for row in tables["table1_navhard_paired"].rows]
    if size == "demo":
        assert not gtrs & set(labels)
        assert not any("GTRS" in label for label in paired)
    else:
        assert gtrs <= set(labels)
        assert "GTRS-Dense + PriorEye - GTRS-Dense" in paired


def test_demo_network_flag_checks_the_network_first(tmp_path, capsys):
    """A network that does not exist is one line and exit 2, before any work."""
    missing = tmp_path / "nowhere.net.xml"
    assert demo.main(["--network", str(missing), "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err
    assert not (tmp_path / "d").exists()
