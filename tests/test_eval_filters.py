"""eval.filters: NAVSIM-style scene filters on tiny real splits (netgenerate + SUMO)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from eval import adapter
from eval.filters import (
    CONSTANT_VELOCITY_SOLVES,
    HUMAN_FAILS,
    STATIONARY,
    constant_velocity_plans,
    filter_split,
    main,
)
from eval.scoring import epdms, pdms, score_tokens
from folders import sha256_file
from roads import netgenerate
from scenes.generate import SplitConfig, generate_split
from scenes.split import open_split
from scenes.subset import write_subset

# The split of tests/test_scenes_dataset.py: 40 tokens in runs of 8 on a 3 x 3 grid.
CONFIG = SplitConfig(split="mini", seed=11, tokens=40, window_s=(5.0, 45.0), insert_rate_per_s=0.5)


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    return netgenerate(
        tmp_path_factory.mktemp("net"),
        "grid",
        seed=0,
        grid_number=3,
        grid_length=150.0,
        tls_set="B1",
    )


@pytest.fixture(scope="module")
def source(network, tmp_path_factory):
    return generate_split(network, CONFIG, tmp_path_factory.mktemp("src") / "mini", progress=False)


def _speeds(split) -> np.ndarray:
    """[T, H'] logged ego speed (m/s) over t = 0 ... 4 s."""
    rows = (split.ego_times >= -1e-9) & (split.ego_times <= 4.0 + 1e-9)
    states = np.asarray(split.arrays["ego_states"][:, rows])
    return np.hypot(states[..., 3], states[..., 4])


@pytest.fixture(scope="module")
def edited(source, tmp_path_factory):
    """A copy of the source where, by construction:
    - STOP: a moving token made stationary (its logged speeds over the horizon set to 0);
    - OFFROAD: a token whose logged human future is moved 40 m sideways (off the grid);
    - STILL_PLAN: a moving token whose status speed is set to 0, so its constant-velocity
      plan stands still while PDM-Closed drives on (EP 0 caps PDMS at 7/12 < 0.8).
    The arrays keep their sizes, so the copy opens like any split."""
    directory = tmp_path_factory.mktemp("edited") / "mini"
    shutil.copytree(source, directory)
    split = open_split(directory)
    speed = _speeds(split)
    moving = np.flatnonzero(speed.min(axis=1) > 2.0)
    assert len(moving) >= 3
    stop, offroad, still_plan = (int(i) for i in moving[:3])
    rows = np.flatnonzero((split.ego_times >= -1e-9) & (split.ego_times <= 4.0 + 1e-9))
    states = np.load(directory / "ego_states.npy", mmap_mode="r+")
    states[stop][rows, 3:5] = 0.0
    future_rows = split.ego_times > 0
    states[offroad][future_rows, 1] += 40.0
    states.flush()
    future = np.load(directory / "future.npy", mmap_mode="r+")
    future[offroad][:, 1] += 40.0
    future.flush()
    status = np.load(directory / "ego_status.npy", mmap_mode="r+")
    status[still_plan][:2] = 0.0
    status.flush()
    del states, future, status
    # The edits are deliberate: record the edited files' checksums, so the copy verifies
    # as a split written this way (open_split checks sha256 by default).
    manifest = json.loads((directory / "manifest.json").read_text())
    for name in ("ego_states.npy", "future.npy", "ego_status.npy"):
        manifest["files"][name]["sha256"] = sha256_file(directory / name)
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return directory, stop, offroad, still_plan


def test_constant_velocity_plans_by_hand():
    status = np.zeros((2, 8), dtype=np.float32)
    status[0, :2] = (3.0, 4.0)  # 5 m/s
    plans = constant_velocity_plans(status)
    assert plans.shape == (2, 8, 3)
    np.testing.assert_allclose(plans[0, :, 0], 5.0 * 0.5 * np.arange(1, 9))
    assert not plans[0, :, 1:].any() and not plans[1].any()


def test_filter_verdicts_match_the_construction(edited, tmp_path):
    directory, stop, offroad, still_plan = edited
    out = filter_split(directory, tmp_path / "filtered", progress=False)
    note = json.loads((out / "manifest.json").read_text())["filter"]
    assert note["name"] == "navsim" and note["judged"] == 40
    assert (note["constant_velocity_max"], note["human_min"]) == (0.8, 0.8)
    assert note["metric"] == "pdms"
    reasons = {index: r for index, r in note["dropped"]}
    split = open_split(directory)
    # Stationary: exactly the tokens whose logged speed stays below 0.5 m/s; not scored.
    still = set(np.flatnonzero(_speeds(split).max(axis=1) < 0.5).tolist())
    assert stop in still
    assert {i for i, r in reasons.items() if STATIONARY in r} == still
    assert all(reasons[i] == [STATIONARY] and str(i) not in note["scores"] for i in still)
    # The human log 40 m off the road fails (PDMS 0: DAC 0).
    assert HUMAN_FAILS in reasons[offroad] and note["scores"][str(offroad)][1] == 0.0
    # A plan that stands still while the road is free does not solve the token.
    assert note["scores"][str(still_plan)][0] < 0.8
    assert CONSTANT_VELOCITY_SOLVES not in reasons.get(still_plan, [])
    # Where the human drove straight at constant speed, the constant-velocity plan is
    # the human's own trajectory: it solves the token whenever the human does.
    plans = constant_velocity_plans(np.asarray(split.arrays["ego_status"]))
    future = np.asarray(split.arrays["future"])
    same = np.flatnonzero(np.abs(future - plans).max(axis=(1, 2)) < 0.05)
    same = [int(i) for i in same if int(i) not in still]
    assert same, "the split has no straight constant-speed token to check"
    for i in same:
        human = note["scores"][str(i)][1]
        assert (CONSTANT_VELOCITY_SOLVES in reasons.get(i, [])) == (note["scores"][str(i)][0] > 0.8)
        if human > 0.8:
            assert CONSTANT_VELOCITY_SOLVES in reasons[i]
    # Kept + dropped = every token, and counts add up.
    assert sorted(note["kept"] + list(reasons)) == list(range(40))
    assert note["kept_count"] == len(note["kept"]) and note["dropped_count"] == len(reasons)
    counted = sum(note["reason_counts"].values())
    assert counted == sum(len(r) for r in reasons.values())


def test_navsim_reads_pdms_and_navsim_epdms_reads_epdms(edited, tmp_path):
    # Both filters' scores of each token, from one scoring pass of the constant-velocity
    # plans: NAVSIM's filter reads PDMS of the plan's and the human's own sub-metrics,
    # the EPDMS variant the token's EPDMS (after the human filter) and the human's.
    directory = edited[0]
    notes = {
        name: json.loads(
            (
                filter_split(directory, tmp_path / name, filter=name, progress=False)
                / "manifest.json"
            ).read_text()
        )["filter"]
        for name in ("navsim", "navsim_epdms")
    }
    split = open_split(directory)
    indices = [int(i) for i in notes["navsim"]["scores"]]
    assert indices and [int(i) for i in notes["navsim_epdms"]["scores"]] == indices
    plans = constant_velocity_plans(np.asarray(split.arrays["ego_status"]))
    prev = np.asarray(split.arrays["prev_index"])
    roadmap = split.roadmap()
    rows = score_tokens(
        [adapter.scene(roadmap, split.token(i)) for i in indices],
        [plans[i] for i in indices],
        previous_plans=[plans[prev[i]] if prev[i] >= 0 else None for i in indices],
        progress=False,
    )
    for i, row in zip(indices, rows, strict=True):
        assert notes["navsim"]["scores"][str(i)] == pytest.approx(
            [pdms(row.agent), pdms(row.human)], abs=1e-6
        )
        assert notes["navsim_epdms"]["scores"][str(i)] == pytest.approx(
            [row.score, epdms(row.human)], abs=1e-6
        )
    assert notes["navsim_epdms"]["metric"] == "epdms"


def test_filtered_split_opens_and_holds_the_kept_tokens(edited, tmp_path):
    directory = edited[0]
    out = filter_split(directory, tmp_path / "filtered", progress=False)
    source, filtered = open_split(directory), open_split(out, verify="full")
    kept = json.loads((out / "manifest.json").read_text())["filter"]["kept"]
    assert len(filtered) == len(kept) == filtered.manifest["counts"]["tokens"]
    assert filtered.manifest["source_index"] == kept
    for new, old in enumerate(kept):
        a, b = filtered.token(new), source.token(old)
        for name in (
            "ego_pose",
            "ego_status",
            "future",
            "ego_states",
            "agent_boxes",
            "route_lanes",
            "route_roadblocks",
            "light_states",
        ):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        # The predecessor is renumbered, or gone when it was dropped.
        expected = kept.index(b.prev_index) if b.prev_index in kept else -1
        assert a.prev_index == expected
    assert filtered.roadmap().graph.fingerprint == source.roadmap().graph.fingerprint
    commands = np.bincount(np.asarray(filtered.arrays["command"]), minlength=4)
    names = ("left", "forward", "right", "unknown")
    assert [filtered.manifest["counts"]["commands"][n] for n in names] == commands.tolist()
    # The same filter on the same source: the finished split is reused as it is.
    marker = (out / "manifest.json").stat().st_mtime_ns
    filter_split(directory, out, progress=False)
    assert (out / "manifest.json").stat().st_mtime_ns == marker


def test_two_stage_entries_stay_whole(network, tmp_path):
    config = SplitConfig(
        split="hard",
        seed=12,
        tokens=3,
        two_stage=True,
        stage2_per_group=2,
        window_s=(5.0, 30.0),
        insert_rate_per_s=0.5,
    )
    source = open_split(generate_split(network, config, tmp_path / "hard", progress=False))
    entries = source.entries()
    first = entries[0]
    members = sorted([first.original, first.previous, *first.stage2, *first.stage2_previous])
    out = open_split(write_subset(source, members, tmp_path / "one"))
    (entry,) = out.entries()
    assert len(out) == 6 and len(entry.stage2) == 2
    np.testing.assert_array_equal(
        out.token(entry.original).ego_pose, source.token(first.original).ego_pose
    )
    assert out.token(entry.stage2[0]).group == entry.original
    with pytest.raises(ValueError, match="entry"):
        write_subset(source, members[1:], tmp_path / "cut")
    # The stationary filter on a two-stage split keeps or drops entries whole.
    filtered = open_split(
        filter_split(source.directory, tmp_path / "f", filter="stationary", progress=False)
    )
    assert len(filtered) == 6 * len(filtered.entries())


def test_bad_inputs_are_one_line(source, tmp_path, capsys):
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    assert main([str(source), "--out", str(source)]) == 2
    assert "source split" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown filter"):
        filter_split(source, tmp_path / "y", filter="easy")
    assert not (tmp_path / "y").exists()
