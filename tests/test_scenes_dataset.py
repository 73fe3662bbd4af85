"""scenes: splits on disk (layout, determinism, resume, errors), Token round trip, CLI, plot."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from roads import netgenerate
from roads.roadmap import RoadMap
from scenes.__main__ import main
from scenes.generate import GENERATOR_VERSION, SplitConfig, generate_split, generate_splits
from scenes.observation import VEHICLE_COLOUR, pixel_grid, render_observation
from scenes.split import open_split
from scenes.tokens import TokenConfig, box_on_road, make_token, perturbed_pose
from scenes.traffic import simulate
from scenes.world import world_raster

ONE_STAGE = SplitConfig(
    split="mini", seed=11, tokens=40, window_s=(5.0, 45.0), insert_rate_per_s=0.5
)
TWO_STAGE = SplitConfig(
    split="hard",
    seed=12,
    tokens=3,
    two_stage=True,
    stage2_per_group=2,
    window_s=(5.0, 30.0),
    insert_rate_per_s=0.5,
)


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
def one_stage(network, tmp_path_factory):
    return generate_split(
        network, ONE_STAGE, tmp_path_factory.mktemp("s1") / "mini", progress=False
    )


@pytest.fixture(scope="module")
def two_stage(network, tmp_path_factory):
    return generate_split(
        network, TWO_STAGE, tmp_path_factory.mktemp("s2") / "hard", progress=False
    )


def _files(directory: pathlib.Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def test_layout_shapes_and_manifest(one_stage):
    split = open_split(one_stage, verify="full")
    a, m = split.arrays, split.manifest
    assert len(split) == 40 and m["counts"]["tokens"] == 40 and m["split"] == "mini"
    assert m["seed"] == 11 and m["network"]["file"] == "network.net.xml"
    expected = {
        "observation": ((40, 64, 64, 3), np.uint8),
        "ego_pose": ((40, 3), np.float64),
        "ego_status": ((40, 8), np.float32),
        "command": ((40,), np.int8),
        "future": ((40, 8, 3), np.float32),
        "prev_index": ((40,), np.int64),
        "ego_states": ((40, 56, 8), np.float64),  # -1.5 .. 4.0 s at 0.1 s
        "agent_boxes": ((40, 12, 32, 5), np.float32),  # -1.5 .. 4.0 s at 2 Hz
        "agent_valid": ((40, 12, 32), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        assert a[name].shape == shape and a[name].dtype == dtype, name
        assert isinstance(a[name], np.memmap)
    np.testing.assert_array_equal(a["command"], np.argmax(a["ego_status"][:, 4:], axis=1))
    assert len(a["route_lane_offsets"]) == 41 and a["route_lane_offsets"][-1] == len(
        a["route_lanes"]
    )
    assert m["sizes"]["agent_times_s"] == [-1.5 + 0.5 * k for k in range(12)]
    for name, entry in m["files"].items():
        assert (one_stage / name).stat().st_size == entry["bytes"]
    # Tokens 0.5 s apart of the same ego are linked.
    prev = a["prev_index"]
    linked = np.flatnonzero(prev >= 0)
    assert len(linked) >= 30
    np.testing.assert_allclose(a["time_s"][linked] - a["time_s"][prev[linked]], 0.5)
    np.testing.assert_array_equal(a["ego_id"][linked], a["ego_id"][prev[linked]])
    assert not a["is_prev"].any() and (a["stage"] == 1).all() and (a["group"] == -1).all()
    with pytest.raises(ValueError, match="one-stage"):
        split.entries()


def test_tokens_equal_a_fresh_cut_from_the_log(one_stage, network):
    """save == load: tokens read back equal tokens cut from a new simulation of the log."""
    split = open_split(one_stage)
    roadmap = RoadMap.from_sumo(network)
    log = simulate(network, ONE_STAGE.traffic_config)
    world = world_raster(roadmap)
    grid = pixel_grid(ONE_STAGE.observation)
    for i in (0, 17, 39):
        stored = split.token(i)
        fresh = make_token(log, roadmap, stored.ego_id, stored.time_s, TokenConfig(), index=i)
        for field in (
            "ego_pose",
            "ego_status",
            "future",
            "ego_states",
            "agent_ids",
            "agent_boxes",
            "agent_velocity",
            "agent_valid",
            "light_states",
            "route_lanes",
            "route_roadblocks",
        ):
            np.testing.assert_array_equal(getattr(stored, field), getattr(fresh, field), field)
        assert stored.command == fresh.command
        now = 3  # agent frame of t = 0
        valid = fresh.agent_valid[now]
        image = render_observation(
            world,
            fresh.ego_pose,
            fresh.agent_boxes[now][valid],
            fresh.light_states[now],
            ONE_STAGE.observation,
            grid,
        )
        np.testing.assert_array_equal(split.arrays["observation"][i], image)
    assert split.roadmap() is split.roadmap()
    assert split.roadmap().graph.fingerprint == roadmap.graph.fingerprint


def test_same_seed_byte_identical(one_stage, network, tmp_path):
    again = generate_split(network, ONE_STAGE, tmp_path / "again", progress=False, chunk_size=7)
    assert _files(again) == _files(one_stage)
    other = generate_split(
        network,
        SplitConfig(**{**ONE_STAGE.__dict__, "seed": 13}),
        tmp_path / "other",
        progress=False,
    )
    assert _files(other)["ego_pose.npy"] != _files(one_stage)["ego_pose.npy"]


def test_a_split_from_an_older_generator_is_made_again(network, one_stage, tmp_path):
    # Same config, same network, but cut by generator 4 (Krauss drivers, before EIDM): a
    # rerun replaces it with what this generator makes, even under another digest (an
    # old config may lack newer fields); the current version is reused as is.
    stale = tmp_path / "stale"
    shutil.copytree(one_stage, stale)
    manifest = json.loads((stale / "manifest.json").read_text())
    assert manifest["generator_version"] == GENERATOR_VERSION == 5
    manifest["generator_version"] = 4
    manifest["config_digest"] = "made-by-generator-4"
    (stale / "manifest.json").write_text(json.dumps(manifest))
    (stale / "ego_pose.npy").write_bytes(b"stale")
    generate_split(network, ONE_STAGE, stale, progress=False)
    assert _files(stale) == _files(one_stage)
    marker = (stale / "manifest.json").stat().st_mtime_ns
    generate_split(network, ONE_STAGE, stale, progress=False)
    assert (stale / "manifest.json").stat().st_mtime_ns == marker
    # A current split made with another config is not replaced silently.
    with pytest.raises(ValueError, match="another config"):
        generate_split(
            network, SplitConfig(**{**ONE_STAGE.__dict__, "tokens": 39}), stale, progress=False
        )


def test_two_stage_groups(two_stage):
    split = open_split(two_stage)
    a = split.arrays
    # Per entry: predecessor, stage-1 token, then 2 x (stage-2 predecessor, stage-2 token).
    assert len(split) == 3 * (2 + 2 * 2)
    assert split.manifest["counts"]["groups"] == 3 and split.manifest["counts"]["scored"] == 3
    assert a["agent_boxes"].shape[1] == 20  # -1.5 .. 8 s at 2 Hz
    entries = np.flatnonzero((a["stage"] == 1) & ~a["is_prev"])
    listed = split.entries()
    assert [e.original for e in listed] == entries.tolist()
    for e in listed:
        assert a["prev_index"][e.original] == e.previous and a["is_prev"][e.previous]
        assert len(e.stage2) == 2 and all(a["group"][k] == e.original for k in e.stage2)
        assert [a["prev_index"][k] for k in e.stage2] == list(e.stage2_previous)
    for entry in entries:
        token = split.token(int(entry))
        prev = split.token(token.prev_index)
        assert prev.is_prev and prev.time_s == pytest.approx(token.time_s - 0.5)
        members = np.flatnonzero((a["group"] == entry) & ~a["is_prev"])
        assert len(members) == 2
        for member in members:
            s2 = split.token(int(member))
            assert s2.stage == 2 and s2.time_s == pytest.approx(token.time_s + 4.0)
            s2_prev = split.token(s2.prev_index)
            assert s2_prev.is_prev and s2_prev.group == entry
            np.testing.assert_array_equal(s2_prev.perturbation, s2.perturbation)
            # The perturbed start: the logged pose at t0 + 4 s moved sideways and turned.
            k = int(np.argmin(np.abs(token.ego_times - 4.0)))
            logged = token.ego_states[k, :3]
            lateral, heading, _ = s2.perturbation.astype(np.float64)
            side = np.array([-np.sin(logged[2]), np.cos(logged[2])])
            np.testing.assert_allclose(s2.ego_pose[:2], logged[:2] + lateral * side, atol=1e-6)
            assert np.cos(s2.ego_pose[2] - logged[2] - heading) == pytest.approx(1.0)


def test_resume_after_kill(network, one_stage, tmp_path):
    out = tmp_path / "killed"
    command = [
        sys.executable,
        "-m",
        "scenes",
        "generate",
        "--network",
        str(network),
        "--split",
        "mini",
        "--seed",
        "11",
        "--tokens",
        "40",
        "--window",
        "5",
        "45",
        "--rate",
        "0.5",
        "--out",
        str(out),
        "--chunk-size",
        "2",
        "--quiet",
    ]
    root = pathlib.Path(__file__).resolve().parents[1]
    process = subprocess.Popen(command, cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    deadline = time.monotonic() + 120
    while not list(out.glob(".partial/*/chunk_00000.npz")):
        assert process.poll() is None, "generation ended before it could be interrupted"
        assert time.monotonic() < deadline
        time.sleep(0.005)
    process.kill()
    process.wait()
    assert not (out / "manifest.json").exists()
    with pytest.raises(ValueError, match="did not finish"):
        open_split(out)
    done = sorted(p.name for p in out.glob(".partial/*/chunk_*.npz"))
    assert 1 <= len(done) < 20  # interrupted part-way: some of the 20 chunks are finished
    assert main(command[3:]) == 0  # resume in-process, reusing the finished chunks
    assert _files(out) == _files(one_stage)  # identical to the uninterrupted run
    assert not (out / ".partial").exists()


def test_bad_inputs_leave_nothing_complete(network, one_stage, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        generate_split(tmp_path / "nope.net.xml", ONE_STAGE, tmp_path / "a", progress=False)
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><broken")
    with pytest.raises(ValueError, match="not a SUMO network"):
        generate_split(bad, ONE_STAGE, tmp_path / "b", progress=False)
    empty = SplitConfig(
        split="empty", seed=1, tokens=5, window_s=(5.0, 20.0), insert_rate_per_s=0.0
    )
    with pytest.raises(ValueError, match="zero tokens"):
        generate_split(network, empty, tmp_path / "c", progress=False)
    too_many = SplitConfig(**{**ONE_STAGE.__dict__, "tokens": 100_000})
    with pytest.raises(ValueError, match="only"):
        generate_split(network, too_many, tmp_path / "d", progress=False)
    for name in "abcd":
        assert not (tmp_path / name / "manifest.json").exists()
    with pytest.raises(ValueError, match="tokens >= 1"):
        SplitConfig(tokens=0)
    # Asking again for the same split returns it untouched; another config or network is
    # not silently replaced.
    before = _files(one_stage)
    assert generate_split(network, ONE_STAGE, one_stage, progress=False) == one_stage
    assert _files(one_stage) == before
    other_net = netgenerate(tmp_path / "net2", "grid", seed=0, grid_number=3, grid_length=160.0)
    with pytest.raises(ValueError, match="another config"):
        generate_split(other_net, ONE_STAGE, one_stage, progress=False)
    with pytest.raises(ValueError, match="another config"):
        generate_split(
            network, SplitConfig(**{**ONE_STAGE.__dict__, "seed": 99}), one_stage, progress=False
        )
    # A truncated file is reported by name.
    copy = tmp_path / "copy"
    copy.mkdir()
    for name, data in _files(one_stage).items():
        (copy / name).write_bytes(data)
    (copy / "future.npy").write_bytes(_files(one_stage)["future.npy"][:-16])
    with pytest.raises(ValueError, match="future.npy"):
        open_split(copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = 99
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="version"):
        open_split(copy)


def test_cli_errors_and_info(network, one_stage, capsys):
    assert (
        main(
            [
                "generate",
                "--network",
                "missing.net.xml",
                "--split",
                "x",
                "--tokens",
                "3",
                "--out",
                "unused",
            ]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    assert main(["info", str(one_stage)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["counts"]["tokens"] == 40 and "files" not in printed
    # The statistics, recomputed here from the arrays.
    split = open_split(one_stage)
    status = np.asarray(split.arrays["ego_status"])
    stopped = np.hypot(status[:, 0], status[:, 1]) < 0.5
    cells = {tuple(c) for c in np.floor(np.asarray(split.arrays["ego_pose"])[:, :2] / 10.0)}
    stats = printed["statistics"]
    assert stats["scored_tokens"] == 40
    assert stats["stopped_ego_share"] == pytest.approx(stopped.mean(), abs=1e-4)
    assert stats["distinct_cells"] == len(cells)
    commands = np.asarray(split.arrays["command"])
    assert stats["command_share"]["right"] == pytest.approx(np.mean(commands == 2), abs=1e-4)
    assert sum(stats["command_share"].values()) == pytest.approx(1.0, abs=1e-3)
    assert stats["traffic_stopped_share"] == printed["traffic_run"]["stopped_share"]


def test_bev_plot(one_stage):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scenes.plot import bev

    split = open_split(one_stage)
    token = split.token(5)

    class Priors:
        positions = np.array([[5.0, 0.0], [10.0, 0.0], [0.0, 0.0]])
        mask = np.array([True, True, False])

    figure, ax = plt.subplots()
    bev(ax, split.roadmap(), token, priors=Priors(), plans={"a": token.future, "b": token.future})
    agents = int(token.agent_valid[3].sum())
    # Two plans, the human log; patches: map polygons, agents and the ego.
    assert len(ax.lines) == 3
    assert len(ax.patches) >= agents + 1
    assert ax.collections[0].get_offsets().shape == (2, 2)  # only the valid priors
    plt.close(figure)


def test_a_two_stage_split_of_generator_4_is_made_again(network, two_stage, tmp_path):
    stale = tmp_path / "stale2"
    shutil.copytree(two_stage, stale)
    manifest = json.loads((stale / "manifest.json").read_text())
    manifest["generator_version"] = 4  # its drivers were SUMO's Krauss
    (stale / "manifest.json").write_text(json.dumps(manifest))
    (stale / "perturbation.npy").write_bytes(b"stale")
    generate_split(network, TWO_STAGE, stale, progress=False)
    assert _files(stale) == _files(two_stage)


def test_box_on_road_by_hand(network):
    roadmap = RoadMap.from_sumo(network)
    lane = int(np.argmax(roadmap.graph.lane_length))
    xy = roadmap.graph.centerline(lane)
    mid = len(xy) // 2
    yaw = float(np.arctan2(*(xy[mid + 1] - xy[mid - 1])[::-1]))
    pose = np.array([*xy[mid], yaw])
    assert box_on_road(roadmap, pose)
    assert not box_on_road(roadmap, perturbed_pose(pose, 40.0, 0.0))  # a block away
    np.testing.assert_allclose(
        perturbed_pose(np.array([1.0, 2.0, np.pi / 2]), 3.0, 0.1), [-2.0, 2.0, np.pi / 2 + 0.1]
    )


def test_stage2_starts_are_on_the_road(network, tmp_path):
    import shapely

    # +-3 m lateral draws: on this grid's two-lane streets many would leave the road.
    wide = SplitConfig(
        **{**TWO_STAGE.__dict__, "lateral_m": 3.0, "tokens": 4, "stage2_per_group": 3}
    )
    split = open_split(generate_split(network, wide, tmp_path / "wide", progress=False))
    roadmap = split.roadmap()
    drivable = shapely.union_all(
        np.concatenate([roadmap.roadblock_polygons, roadmap.intersection_polygons])
    )
    a = split.arrays
    stage2 = np.flatnonzero(a["stage"] == 2)
    assert len(stage2) == 4 * 3 * 2
    binding = 0
    for k in stage2:
        pose, (lateral, dyaw, _) = a["ego_pose"][k], a["perturbation"][k]
        assert abs(lateral) <= 3.0
        # Independent check: the box's corners and centre lie in the union of the polygons.
        from roads.geometry import PACIFICA, box_corners, rear_axle_to_center

        centre = rear_axle_to_center(pose[:2], pose[2])
        points = np.vstack(
            [box_corners(centre, pose[2], PACIFICA.length, PACIFICA.width), centre[None]]
        )
        assert shapely.contains_xy(drivable, points[:, 0], points[:, 1]).all(), k
        # The logged pose it was moved from: 3 m to one side or the other leaves the road
        # somewhere in this split, so the redrawing did bind.
        logged = perturbed_pose(perturbed_pose(pose, 0.0, -dyaw), -lateral, 0.0)
        binding += not all(
            box_on_road(roadmap, perturbed_pose(logged, side, 0.0)) for side in (-3.0, 3.0)
        )
    assert binding > 0


# ------------------------------------------------------------- no silent wrong result


SMALL = SplitConfig(split="small", seed=3, tokens=6, window_s=(5.0, 30.0), insert_rate_per_s=0.5)


def test_resume_never_mixes_two_networks(network, tmp_path, capsys):
    other = netgenerate(tmp_path / "net2", "grid", seed=0, grid_number=3, grid_length=160.0)
    out = tmp_path / "mixed"
    out.mkdir()
    # A folder where a file must go stops the run after its chunks are written, as a kill
    # before the assembly would.
    (out / "ego_pose.npy").mkdir()
    with pytest.raises(OSError):
        generate_split(network, SMALL, out, progress=False, chunk_size=2)
    assert len(list(out.glob(".partial/*/chunk_*.npz"))) == 3
    (out / "ego_pose.npy").rmdir()
    capsys.readouterr()
    generate_split(other, SMALL, out, progress=False, chunk_size=2)  # the same command on B
    assert "discarded" in capsys.readouterr().err
    fresh = generate_split(other, SMALL, tmp_path / "fresh", progress=False, chunk_size=2)
    assert _files(out) == _files(fresh)
    assert not (out / ".partial").exists()


def _hold_lock(folder):
    """Another process holding the write lock of `folder` until it is killed."""
    code = (
        "import sys, time; from folders import writer_lock\n"
        "with writer_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    process = subprocess.Popen(
        [sys.executable, "-c", code, str(folder)],
        cwd=root,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_writer_is_refused_and_a_stale_lock_taken_over(network, tmp_path, capsys):
    out = tmp_path / "busy"
    holder = _hold_lock(out)
    try:
        with pytest.raises(ValueError, match=f"being written by process {holder.pid}"):
            generate_split(network, SMALL, out, progress=False)
        assert (
            main(
                [
                    "generate",
                    "--network",
                    str(network),
                    "--split",
                    "small",
                    "--seed",
                    "3",
                    "--tokens",
                    "6",
                    "--out",
                    str(out),
                    "--quiet",
                ]
            )
            == 2
        )
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "being written" in err
    finally:
        holder.kill()
        holder.wait()
    assert not (out / "manifest.json").exists()
    # Its process is gone: the lock is stale and the next writer goes ahead.
    assert open_split(generate_split(network, SMALL, out, progress=False)).manifest["split"]
    assert not (tmp_path / ".busy.lock").exists()


def test_tampered_split_is_detected_on_the_default_path(one_stage, network, tmp_path):
    from folders import remember_sha256, verify_sha256

    copy = tmp_path / "tampered"
    shutil.copytree(one_stage, copy)
    open_split(copy)  # verified once
    states = np.load(copy / "ego_states.npy", mmap_mode="r+")
    stat = (copy / "ego_states.npy").stat()
    states[:, :, 0] += 4.0  # every ego state moved by 4 m, same size, in place
    states.flush()
    del states
    os.utime(copy / "ego_states.npy", ns=(stat.st_atime_ns, stat.st_mtime_ns))  # same mtime
    with pytest.raises(ValueError, match="ego_states.npy does not match its sha256"):
        open_split(copy)
    assert len(open_split(copy, verify="size")) == 40  # --no-verify: sizes only
    # A rerun of the same command repairs the split instead of printing success over it.
    generate_split(network, ONE_STAGE, copy, progress=False)
    assert _files(copy) == _files(one_stage)
    # The verdict is remembered: an unchanged file is not hashed again.
    future = copy / "future.npy"
    remember_sha256(future, "0" * 64)
    assert verify_sha256(future, "0" * 64)  # the cached verdict, not a hash of the bytes
    future.write_bytes(future.read_bytes())  # rewritten: its ctime changed
    assert not verify_sha256(future, "0" * 64)


def test_a_gzipped_network_is_a_network(network, tmp_path):
    import gzip

    packed = tmp_path / "grid.net.xml.gz"
    packed.write_bytes(gzip.compress(network.read_bytes()))
    fingerprint = RoadMap.from_sumo(network).graph.fingerprint
    assert RoadMap.from_sumo(packed).graph.fingerprint == fingerprint
    tiny = SplitConfig(**{**SMALL.__dict__, "tokens": 2})
    plain = open_split(generate_split(network, tiny, tmp_path / "plain", progress=False))
    zipped = open_split(generate_split(packed, tiny, tmp_path / "zipped", progress=False))
    np.testing.assert_array_equal(zipped.arrays["ego_states"], plain.arrays["ego_states"])
    assert (tmp_path / "zipped" / "network.net.xml").read_bytes() == network.read_bytes()


def test_generate_flags_are_checked(network, tmp_path, capsys):
    base = [
        "generate",
        "--network",
        str(network),
        "--split",
        "x",
        "--tokens",
        "3",
        "--out",
        str(tmp_path / "x"),
    ]
    for flag, value in (
        ("--range", "inf"),
        ("--rate", "nan"),
        ("--size", "0"),
        ("--max-agents", "-1"),
        ("--chunk-size", "0"),
    ):
        with pytest.raises(SystemExit) as stopped:
            main([*base, flag, value])
        assert stopped.value.code == 2
        err = capsys.readouterr().err
        assert f"argument {flag}: must be" in err and value in err, err
    with pytest.raises(SystemExit):
        main([*base, "--window", "5", "inf"])
    assert "argument --window: must be a finite number" in capsys.readouterr().err
    for field, value in (
        ("insert_rate_per_s", float("nan")),
        ("lateral_m", float("inf")),
        ("agent_radius_m", -1.0),
        ("window_s", (5.0, float("inf"))),
    ):
        with pytest.raises(ValueError, match=field):
            SplitConfig(**{field: value})
    assert not (tmp_path / "x").exists()


def test_generate_writes_only_into_a_split_folder(network, tmp_path):
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"not ours")
    for overwrite in (False, True):
        with pytest.raises(ValueError, match="not a split"):
            generate_split(network, SMALL, user, progress=False, overwrite=overwrite)
    assert sorted(p.name for p in user.iterdir()) == ["holiday.jpg"]
    plain = tmp_path / "notes.txt"
    plain.write_text("mine")
    with pytest.raises(ValueError, match="is a file or a symlink"):
        generate_split(network, SMALL, plain, progress=False)
    assert plain.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "photos"]


def test_several_splits_are_checked_before_the_first_simulation(network, tmp_path, capsys):
    base = ["generate", "--network", str(network), "--split", "a", "b", "--tokens", "3"]
    for extra, message in (
        (["--out", str(tmp_path / "a")], "2 --split name(s) and 1 --out folder(s)"),
        (["--seed", "1", "2", "3", "--out", "x", "y"], "--seed: 3 values for 2 splits"),
        (["--window", "5", "9", "--window", "5", "9", "--window", "5", "9"], "--window: 3 values"),
        (["--workers", "0"], "--workers must be an integer >= 1, got 0"),
    ):
        if "--out" not in extra:
            extra = [*extra, "--out", str(tmp_path / "a"), str(tmp_path / "b")]
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    # Two splits into one folder, or one into a folder of other files: nothing simulated.
    user = tmp_path / "photos"
    user.mkdir()
    (user / "holiday.jpg").write_bytes(b"not ours")
    a, b = SMALL, SplitConfig(**{**SMALL.__dict__, "split": "b"})
    with pytest.raises(ValueError, match="splits 'small' and 'b' are both to be written to"):
        generate_splits(network, [(a, tmp_path / "same"), (b, tmp_path / "same")], progress=False)
    with pytest.raises(ValueError, match="not a split"):
        generate_splits(network, [(a, tmp_path / "ok"), (b, user)], progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "same").exists()
    assert not (tmp_path / "ok").exists()


def test_vehicle_speed_splits_draw_each_token_with_its_agents_speeds(one_stage, network, tmp_path):
    """The option changes only the observation (and the config), rendered from each token's
    own agent boxes and velocities; the default config's JSON has no such key, so splits
    made before the option keep their digests."""
    assert "vehicle_speed" not in ONE_STAGE.to_json()["observation"]
    config = dataclasses.replace(
        ONE_STAGE,
        observation=dataclasses.replace(ONE_STAGE.observation, vehicle_speed=True),
    )
    assert config.digest() != ONE_STAGE.digest()
    fast = open_split(generate_split(network, config, tmp_path / "speed", progress=False))
    plain = open_split(one_stage)
    for name in ("ego_pose", "agent_boxes", "agent_velocity", "future"):
        np.testing.assert_array_equal(fast.arrays[name], plain.arrays[name])
    assert fast.manifest["config"]["observation"]["vehicle_speed"] is True
    world, grid, now = world_raster(RoadMap.from_sumo(network)), pixel_grid(config.observation), 3
    vehicle = np.asarray(VEHICLE_COLOUR)
    redder = 0
    for i in range(len(fast)):
        token = fast.token(i)
        valid = token.agent_valid[now]
        image = render_observation(
            world,
            token.ego_pose,
            token.agent_boxes[now][valid],
            token.light_states[now],
            config.observation,
            grid,
            token.agent_velocity[now][valid],
        )
        np.testing.assert_array_equal(fast.arrays["observation"][i], image)
        # Where the plain raster has a vehicle, this one has the same green and blue.
        was = (plain.arrays["observation"][i] == vehicle).all(axis=-1)
        np.testing.assert_array_equal(
            image[was][:, 1:], np.broadcast_to(vehicle[1:], (was.sum(), 2))
        )
        redder += int((image[was][:, 0] > vehicle[0]).any())
    assert redder > 5  # moving vehicles in view on several tokens
