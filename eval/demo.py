"""The whole PriorEye experiment on the embedded Berlin network, end to end.

    python -m eval.demo                 # the `demo` size: <= 20 minutes on 2 CPU cores
    python -m eval.demo --size full     # every Table 5 configuration, 3 seeds (LTF family ~2.6 h)
    python -m eval.demo --size paper    # the same at the paper's planner scale (GPU)
    python -m eval.demo --workers 2     # bank, splits, metric caches, scoring on 2 Ray workers

Stages, each cached so a rerun resumes where the last one stopped:
  1. the Berlin memory bank (street views every 5 m, frozen random-feature encoder);
  2. splits: train, val, test (one-stage, navtest-like), navhard (two-stage), and the
     metric cache of each scored split (PDM-Closed and the human log per token, on disk);
  3. training: every configuration of the size, every seed (orbax checkpoints, resumable);
  4. evaluation: EPDMS under nominal, sensor and prior corruptions (records cached);
  5. the report: Tables 1, 3, 4, 5, each with its comparisons as paired differences with
     95% confidence intervals, and the paper's claims beside ours, as text, CSV, JSON and
     PNG, BEV figures of the best and worst navhard scenes, learning curves (train loss,
     val EPDMS over steps: `report/curves/`), printed and written under
     `runs/<size>/report/` (stage wall times of every run appended to `timings.jsonl`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
import warnings
from collections.abc import Sequence

import numpy as np

from cluster import IN_PROCESS, WorkerOptions, add_worker_flags, options_from
from eval import conditions, curves, headroom, plots, report, report_files, runner
from eval.cache import REFERENCE, EvaluationCache, entry_key
from eval.demo_config import (
    BASELINE,
    BLIND,
    C_ONLY,
    GTRS,
    GTRS_PRIOREYE,
    ORACLE,
    PRIOREYE,
    SIZES,
    DemoConfig,
    get_config,
)
from eval.filters import filter_split
from eval.metric_cache import build_metric_cache
from eval.report import HUMAN_LOG, PDM_CLOSED, Evaluation
from folders import MANIFEST
from memory_bank.bank import is_bank_folder
from roads.networks import resolve_network
from scenes.generate import SplitConfig, generate_splits
from scenes.split import open_split, split_key
from scenes.street_view import build_bank as build_street_view_bank
from train import workdir as train_workdir
from train.config import load_file, override
from train.configs import config_path

SENSOR = tuple(conditions.Condition(sensor=k) for k in conditions.SENSOR_CORRUPTIONS)
PRIOR = tuple(conditions.Condition(prior=k) for k in conditions.PRIOR_CORRUPTIONS)


def say(message: str) -> None:
    """A stage line on stdout (flushed, so it interleaves with progress bars)."""
    print(f"[demo] {message}", flush=True)


def build_bank(
    config: DemoConfig,
    data_dir: pathlib.Path,
    *,
    quiet: bool,
    workers: WorkerOptions = IN_PROCESS,
) -> pathlib.Path:
    """Stage 1: the memory bank of the demo's network (skipped when already built);
    `workers` renders and encodes its batches on Ray workers (the same bytes)."""
    bank = data_dir / "bank"
    if is_bank_folder(bank):
        say(f"bank: cached in {bank}")
        return bank
    build_street_view_bank(config.network, bank, progress=not quiet, workers=workers)
    return bank


# The splits the experiment scores (the others are only trained on).
SCORED_SPLITS = ("val", "test", "navhard")


def build_splits(
    config: DemoConfig,
    data_dir: pathlib.Path,
    *,
    quiet: bool,
    workers: WorkerOptions = IN_PROCESS,
) -> dict[str, pathlib.Path]:
    """Stage 2: every split of the size (generation skips a split already made with the
    same settings and resumes a partial one), then its scene filter: the generated tokens
    go to `splits/generated/<name>`, the filtered split the experiment uses to
    `splits/<name>` (cached by the source's manifest and the filter). `workers`: the
    splits are generated as tasks on Ray workers (each split one SUMO simulation: one
    task; the same bytes as here) and their metric caches prepared in tiles."""
    splits_dir = data_dir / "splits"
    generated = {
        plan.name: splits_dir / plan.name
        if plan.filter is None
        else splits_dir / "generated" / plan.name
        for plan in config.splits
    }
    jobs = [
        (
            SplitConfig(
                split=plan.name,
                seed=plan.seed,
                tokens=plan.tokens,
                two_stage=plan.two_stage,
                window_s=plan.window_s,
                insert_rate_per_s=plan.insert_rate_per_s,
                stage2_per_group=plan.stage2_per_group,
                observation=config.observation,
            ),
            generated[plan.name],
        )
        for plan in config.splits
    ]
    manifests = {name: target / MANIFEST for name, target in generated.items()}
    before = {n: m.stat().st_mtime_ns if m.is_file() else None for n, m in manifests.items()}
    generate_splits(config.network, jobs, workers=workers, progress=not quiet)
    out = {}
    for plan in config.splits:
        target = generated[plan.name]
        cached = before[plan.name] is not None
        cached = cached and manifests[plan.name].stat().st_mtime_ns == before[plan.name]
        say(f"split {plan.name}: {'cached' if cached else 'generated'} in {target}")
        if plan.filter is not None:
            filtered = splits_dir / plan.name
            filter_split(target, filtered, filter=plan.filter, progress=not quiet)
            note = open_split(filtered).manifest["filter"]
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(note["reason_counts"].items()))
            say(
                f"split {plan.name}: filter {plan.filter!r} kept {note['kept_count']} of "
                f"{note['judged']} ({reasons or 'none dropped'}) in {filtered}"
            )
            target = filtered
        out[plan.name] = target
        if plan.name in SCORED_SPLITS:
            # PDM-Closed and the human log once per token, read by every training run's
            # val EPDMS and by the evaluation (`eval.metric_cache`; kept while current).
            cache = build_metric_cache(target, progress=not quiet, workers=workers)
            say(f"split {plan.name}: metric cache in {cache}")
    return out


def run_dir(runs_dir: pathlib.Path, config_name: str, seed: int) -> pathlib.Path:
    """Workdir of one trained configuration and seed."""
    return runs_dir / f"{config_name}_seed{seed}"


def train_models(
    config: DemoConfig,
    splits: dict[str, pathlib.Path],
    bank: pathlib.Path,
    runs_dir: pathlib.Path,
    *,
    quiet: bool,
) -> dict[tuple[str, int], pathlib.Path]:
    """Stage 3: train every model and seed (a finished run is skipped, a partial one
    resumes from its latest checkpoint). The scoring planners share one cache of their
    vocabulary's EPDMS targets, `runs_dir/vocabulary_targets`."""
    # JAX and the planners: train.trainer adds ~14 s to this module's import (python -X
    # importtime, load ~6), which the cached stages, `--help` and the report do not need.
    from train.trainer import train_and_evaluate

    out = {}
    for model in config.models:
        for seed in config.seeds:
            workdir = run_dir(runs_dir, model.config, seed)
            train_config = load_file(f"{config_path(model.config)}:{config.train_size}")
            train_config = override(train_config, f"seed={seed}")
            if config.train_steps is not None:
                train_config = override(train_config, f"optim.total_steps={config.train_steps}")
            steps = train_config.optim.total_steps
            out[(model.label, seed)] = workdir
            if steps in train_workdir.saved_steps(workdir):
                say(f"train {model.label} seed {seed}: cached ({steps} steps) in {workdir}")
                continue
            say(f"train {model.label} seed {seed}: {steps} steps -> {workdir}")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # orbax's read-only / async notices
                train_and_evaluate(
                    train_config,
                    workdir,
                    split_dir=splits["train"],
                    bank_dir=bank if train_config.planner.use_priors else None,
                    val_split_dir=splits.get("val"),
                    progress=not quiet,
                    target_cache_dir=runs_dir / "vocabulary_targets",
                )
    return out


def evaluation_plan(config: DemoConfig) -> list[tuple[str, str, tuple[conditions.Condition, ...]]]:
    """(model label, split, conditions) of every evaluation the tables need: Table 1 on
    test and navhard, Table 4 (sensor) and Table 3 (prior) on navhard, Table 5 on val."""
    labels = [m.label for m in config.models]
    plan = []
    for label in (
        BASELINE.label,
        PRIOREYE.label,
        BLIND.label,
        ORACLE.label,
        GTRS.label,
        GTRS_PRIOREYE.label,
    ):
        plan.append((label, "test", (conditions.NOMINAL,)))
    # Table 1's headroom rows and its second planner family.
    for label in (BLIND.label, ORACLE.label, GTRS.label, GTRS_PRIOREYE.label):
        plan.append((label, "navhard", (conditions.NOMINAL,)))
    plan.append((BASELINE.label, "navhard", (conditions.NOMINAL, *SENSOR)))
    plan.append((PRIOREYE.label, "navhard", (conditions.NOMINAL, *SENSOR, *PRIOR)))
    if C_ONLY.label in labels:
        plan.append((C_ONLY.label, "navhard", (conditions.NOMINAL, *PRIOR)))
    for label in labels:
        plan.append((label, "val", (conditions.NOMINAL,)))
    return [p for p in plan if p[0] in labels]


def evaluate_models(
    config: DemoConfig,
    splits: dict[str, pathlib.Path],
    bank: pathlib.Path,
    workdirs: dict[tuple[str, int], pathlib.Path],
    cache: pathlib.Path,
    *,
    quiet: bool,
    workers: WorkerOptions = IN_PROCESS,
) -> list[Evaluation]:
    """Stage 4: every evaluation of `evaluation_plan` for every seed, plus the PDM-Closed
    and human-log rows on test and navhard. Each record (and, for nominal runs, the plans
    and per-token scores) is cached under `cache` with the keys of its split and model; a
    rerun only computes what is missing or was made from another split or checkpoint.
    `workers`: the scoring (and a split's references without a metric cache) runs in
    tiles on Ray workers, with the same rows (`runner.score_plans`); planning stays here."""
    from train.predict import load_planner  # JAX: ~11 s of import (as train.trainer above)

    split_keys = {name: split_key(path) for name, path in splits.items()}
    model_keys = {run: train_workdir.run_key(path) for run, path in workdirs.items()}
    store = EvaluationCache(cache)
    opened: dict[str, runner.ScoredSplit] = {}

    def scored(name: str) -> runner.ScoredSplit:
        if name not in opened:
            opened[name] = runner.ScoredSplit.open(
                splits[name], name=name, progress=not quiet, workers=workers
            )
            say(f"split {name}: references from {opened[name].reference_source}")
        return opened[name]

    def key(label: str, seed: int, split: str) -> str:
        return f"{split_keys[split]}/{model_keys.get((label, seed), REFERENCE)}"

    def save(record: Evaluation, rows, plans: np.ndarray | None) -> None:
        store.put(record, key(record.planner, record.seed, record.split), rows, plans)

    def cached(label: str, seed: int, split: str, condition: str) -> Evaluation | None:
        return store.get(label, seed, split, condition, key(label, seed, split))

    records: list[Evaluation] = []
    for label, split_name, chosen in evaluation_plan(config):
        for seed in config.seeds:
            missing = [c for c in chosen if cached(label, seed, split_name, c.name) is None]
            records += [
                r
                for c in chosen
                if c not in missing
                for r in [cached(label, seed, split_name, c.name)]
                if r is not None
            ]
            if not missing:
                continue
            split = scored(split_name)
            planner = load_planner(workdirs[(label, seed)])
            retriever = planner.retriever(split.split, bank) if planner.use_priors else None
            for condition in missing:
                say(f"evaluate {label} seed {seed} on {split_name}, {condition.name}")
                record, rows, plans = runner.evaluate(
                    planner,
                    split,
                    label=label,
                    condition=condition,
                    seed=seed,
                    batch_size=config.eval_batch_size,
                    retriever=retriever,
                    progress=not quiet,
                    workers=workers,
                )
                save(record, rows, plans.poses if condition == conditions.NOMINAL else None)
                records.append(record)
    for split_name in ("test", "navhard"):
        for which in (PDM_CLOSED, HUMAN_LOG):
            record = cached(which, 0, split_name, conditions.NOMINAL.name)
            if record is None:
                say(f"evaluate {which} on {split_name}")
                record, rows = runner.evaluate_reference(scored(split_name), which)
                save(record, rows, runner.reference_plans(scored(split_name), which))
            records.append(record)
    return records


# Table 1's LTF-family rows whose plans the headroom analysis rescores (`eval.headroom`).
HEADROOM_MODELS = (BASELINE, PRIOREYE, BLIND, ORACLE)
HEADROOM_SPLIT = "test"


def headroom_records(
    config: DemoConfig,
    splits: dict[str, pathlib.Path],
    workdirs: dict[tuple[str, int], pathlib.Path],
    cache: pathlib.Path,
    *,
    quiet: bool,
) -> list[Evaluation]:
    """Stage 5: the nominal test plans of Table 1's LTF-family models rescored with the
    path on the logged route and at the human's pace (`eval.headroom`), cached beside the
    evaluations with the same keys."""
    store = EvaluationCache(cache)
    split_dir = splits[HEADROOM_SPLIT]
    chosen = headroom.VARIANTS[1:]
    names = [headroom.condition_name(v) for v in chosen]
    records: list[Evaluation] = []
    opened = lines = None
    for model in HEADROOM_MODELS:
        if model not in config.models:
            continue
        for seed in config.seeds:
            key = entry_key(split_dir, workdirs[(model.label, seed)])
            found = [store.get(model.label, seed, HEADROOM_SPLIT, n, key) for n in names]
            if all(r is not None for r in found):
                records += found
                continue
            saved = store.plans_and_scores(model.label, seed, HEADROOM_SPLIT, key)
            if saved is None:
                continue
            if opened is None:
                opened = runner.ScoredSplit.open(split_dir, name=HEADROOM_SPLIT)
                lines = headroom.centerlines(opened)
            say(f"headroom {model.label} seed {seed} on {HEADROOM_SPLIT}")
            for record in headroom.evaluate(
                opened, {(model.label, seed): saved[0]}, lines=lines, which=chosen
            ):
                store.put(record, key, [])
                records.append(record)
    return records


def distance_table(
    config: DemoConfig, splits: dict[str, pathlib.Path], records: Sequence[Evaluation]
) -> report.Table:
    """Table 1's paired differences on test within bins of the logged driver's 4 s
    distance against the raster's range (`eval.headroom.by_distance`)."""
    blind = BLIND.label if BLIND in config.models else None
    split = runner.ScoredSplit.open(splits[HEADROOM_SPLIT], name=HEADROOM_SPLIT)
    contrasts = report.table1_contrasts(
        records, split=HEADROOM_SPLIT, baseline=BASELINE.label, blind=blind
    )
    return headroom.by_distance(records, split, contrasts)


def make_tables(config: DemoConfig, records: Sequence[Evaluation]) -> list[report.Table]:
    """The paper's tables from the records: Table 1 on test and navhard, Table 3 and 4 on
    navhard, Table 5 on val (the rows whose models this size trains), each followed by
    its comparisons as paired differences with 95% intervals, and the claims table."""
    base, full = BASELINE.label, PRIOREYE.label
    blind = next((m.label for m in config.models if m.config == "blind"), None)
    context_only = C_ONLY.label if C_ONLY in config.models else None

    def paired(contrasts: list[report.Contrast], name: str, title: str) -> list[report.Table]:
        if not contrasts:
            return []
        return [report.paired_table(records, contrasts, name=name, title=title)]

    tables = []
    for split in ("test", "navhard"):
        tables += [
            report.table1(records, split=split),
            *paired(
                report.table1_contrasts(
                    records,
                    split=split,
                    baseline=base,
                    blind=blind,
                    families=((GTRS_PRIOREYE.label, GTRS.label),),
                ),
                f"table1_{split}_paired",
                f"Table 1, paired differences on {split}",
            ),
        ]
    if context_only is not None:
        tables += [
            report.table3(
                records, split="navhard", baseline=base, context_only=context_only, full=full
            ),
            *paired(
                report.table3_contrasts(
                    split="navhard", baseline=base, context_only=context_only, full=full
                ),
                "table3_navhard_paired",
                "Table 3, paired differences on navhard",
            ),
        ]
    planners = {"Baseline": base, "Ours": full}
    tables += [
        report.table4(records, split="navhard", planners=planners),
        *paired(
            report.table4_contrasts(split="navhard", planners=planners),
            "table4_navhard_paired",
            "Table 4, paired differences on navhard",
        ),
    ]
    rows = [(d, c, m.label) for d, c, m in config.ablation_rows]
    if rows:  # a size without ablations (e.g. `--models blind,oracle`) has no Table 5
        tables.append(report.table5(records, split="val", baseline=base, groups=rows))
    tables += paired(
        report.table5_contrasts(split="val", baseline=base, reference=full, groups=rows),
        "table5_val_paired",
        "Table 5, paired differences on val",
    )
    labels = [m.label for m in HEADROOM_MODELS if m in config.models]
    if any(r.condition.startswith(headroom.CONDITION_PREFIX) for r in records):
        tables += headroom.tables(records, HEADROOM_SPLIT, labels)
    claims = report.paper_claims(
        baseline=base,
        full=full,
        context_only=context_only,
        ablations=rows,
        test="test",
        navhard="navhard",
        val="val",
    )
    tables.append(report.claims_table(records, claims))
    return tables


def scene_figures(
    config: DemoConfig,
    splits: dict[str, pathlib.Path],
    workdirs: dict[tuple[str, int], pathlib.Path],
    cache: pathlib.Path,
    out: pathlib.Path,
    count: int = 2,
) -> list[pathlib.Path]:
    """BEV figures of the best and worst navhard stage-1 scenes of LTF + PriorEye (first
    seed), with the baseline's, PriorEye's and the human plans."""
    seed, name = config.seeds[0], "navhard"
    store = EvaluationCache(cache)
    ours, base = (
        store.plans_and_scores(
            model.label, seed, name, entry_key(splits[name], workdirs[(model.label, seed)])
        )
        for model in (PRIOREYE, BASELINE)
    )
    if ours is None or base is None:
        return []
    (our_plans, scores), (base_plans, _) = ours, base
    split = open_split(splits[name])
    stage1 = (np.asarray(split.arrays["stage"]) == 1) & ~np.asarray(split.arrays["is_prev"])
    return plots.best_worst_figures(
        split,
        scores,
        {BASELINE.label: base_plans, PRIOREYE.label: our_plans},
        out / "plots",
        name=name,
        candidates=np.flatnonzero(stage1),
        count=count,
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval.demo",
        description="Bank, splits, training, EPDMS evaluation and report of the whole "
        "experiment on the Berlin network or another (every stage cached; rerun "
        "to resume).",
    )
    p.add_argument(
        "--size",
        default="demo",
        choices=SIZES,
        help="demo (default, <= 20 min), full (every Table 5 configuration, the "
        "blind and oracle planners, 3 seeds, 3000 steps, powered splits, ~3 h for the "
        "LTF family) or paper (the paper's scale, for a GPU)",
    )
    p.add_argument(
        "--network",
        default=None,
        help="road network instead of Berlin: a SUMO .net.xml (or .net.xml.gz); "
        "data and runs then default to data/<size>-<name>, runs/<size>-<name>",
    )
    p.add_argument("--data", default=None, help="bank and splits (default data/<size>)")
    p.add_argument("--runs", default=None, help="checkpoints and report (default runs/<size>)")
    p.add_argument(
        "--models",
        default=None,
        help="comma-separated configurations of the size to train and score (e.g. "
        "blind,oracle for Table 1's references; baseline and prioreye are always in)",
    )
    p.add_argument("--seeds", default=None, help="comma-separated training seeds (e.g. 0,1,2)")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="training steps of every model instead of the size's (use another --runs)",
    )
    p.add_argument(
        "--range",
        type=float,
        default=None,
        help="the onboard raster's range in metres instead of 32 (new splits: use another --data)",
    )
    p.add_argument(
        "--vehicle-speed",
        action="store_true",
        help="draw each vehicle in a colour that says its speed (new splits: use another --data)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_worker_flags(p)  # the bank, the splits (one task each), metric caches and scoring
    return p


def _integers(flag: str, text: str) -> list[int]:
    """`"0,1,2"` -> [0, 1, 2]; ValueError naming `flag` otherwise."""
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated integers, got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    config = get_config(args.size)
    try:
        config = config.select(
            models=None if args.models is None else [m for m in args.models.split(",") if m],
            seeds=None if args.seeds is None else _integers("--seeds", args.seeds),
            steps=args.steps,
            observation=None
            if args.range is None and not args.vehicle_speed
            else dataclasses.replace(
                config.observation,
                range_m=config.observation.range_m if args.range is None else args.range,
                vehicle_speed=args.vehicle_speed,
            ),
        )
        workers = options_from(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    suffix = ""
    if args.network is not None:
        try:
            name = resolve_network(args.network)[1]
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        config = dataclasses.replace(config, network=args.network)
        suffix = "-" + name.split(".")[0]  # bs.net.xml -> data/demo-bs
    data_dir = pathlib.Path(args.data or f"data/{config.data}{suffix}")
    runs_dir = pathlib.Path(args.runs or f"runs/{config.size}{suffix}")
    start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, begin: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - begin, 1)
        say(f"{name}: {timings[name]:.0f} s")
        return now

    t = time.perf_counter()
    bank = build_bank(config, data_dir, quiet=args.quiet, workers=workers)
    t = lap("bank", t)
    splits = build_splits(config, data_dir, quiet=args.quiet, workers=workers)
    t = lap("splits", t)
    workdirs = train_models(config, splits, bank, runs_dir, quiet=args.quiet)
    t = lap("training", t)
    records = evaluate_models(
        config, splits, bank, workdirs, runs_dir / "evaluations", quiet=args.quiet, workers=workers
    )
    records += headroom_records(
        config, splits, workdirs, runs_dir / "evaluations", quiet=args.quiet
    )
    t = lap("evaluation", t)
    tables = make_tables(config, records)
    tables.append(distance_table(config, splits, records))
    out = runs_dir / "report"
    path = report_files.write_report(out, tables, records)
    figures = scene_figures(config, splits, workdirs, runs_dir / "evaluations", out)
    curves.write_curves(
        {f"{label} s{seed}": w for (label, seed), w in workdirs.items()}, out / "curves"
    )
    lap("report", t)
    timings["total"] = round(time.perf_counter() - start, 1)
    # One line per run: a rerun that finds stages cached records its own (short) times.
    with (out / "timings.jsonl").open("a") as log:
        log.write(json.dumps(timings) + "\n")
    print()
    print(path.read_text())
    say(f"report: {out} ({len(tables)} tables, {len(figures)} scene figures)")
    say(f"total wall time {timings['total'] / 60:.1f} min (stages: {timings})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
