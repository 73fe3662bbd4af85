"""NAVSIM logs: our split -> NAVSIM log pickles -> our split, and a log made by hand."""

import pathlib
import pickle

import numpy as np
import pytest

from eval.report import HUMAN_LOG
from eval.runner import ScoredSplit, evaluate_reference, score_plans
from interop.__main__ import main
from interop.navsim_logs import EXTRA_KEY, export_navsim, import_navsim, load_logs
from interop.navsim_scores import read_table
from interop.nuplan_map import GpkgLayoutError, nuplan_ids, read_roadmap
from roads import netgenerate
from roads.geometry import from_frame
from scenes.generate import SplitConfig, generate_split
from scenes.split import open_split

CONFIG = SplitConfig(
    split="mini", seed=11, tokens=6, window_s=(5.0, 25.0), insert_rate_per_s=0.5, run_frames=3
)
# Keys NAVSIM's Scene.from_scene_dict_list and AgentInput read from every frame.
NAVSIM_KEYS = {
    "token",
    "timestamp",
    "log_name",
    "scene_token",
    "map_location",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "driving_command",
    "anns",
    "traffic_lights",
    "roadblock_ids",
    "cams",
    "lidar_path",
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("navsim")
    net = netgenerate(folder, "grid", seed=0, grid_number=3, grid_length=150.0, tls_set="B1")
    split_dir = generate_split(net, CONFIG, folder / "mini", progress=False)
    info = export_navsim(
        split_dir, folder / "dataset", map_name="grid-city", crs="EPSG:32633", progress=False
    )
    back = import_navsim(
        folder / "dataset" / "navsim_logs" / "mini",
        folder / "dataset" / "maps",
        folder / "back",
        trusted=True,
        progress=False,
    )
    return folder, open_split(split_dir), back, info


def test_two_stage_split_round_trips(exported, tmp_path):
    folder, _, _, _ = exported
    config = SplitConfig(
        split="hard",
        seed=12,
        tokens=2,
        two_stage=True,
        stage2_per_group=2,
        window_s=(5.0, 30.0),
        insert_rate_per_s=0.5,
    )
    split = generate_split(
        next(folder.glob("*.net.xml")), config, tmp_path / "hard", progress=False
    )
    info = export_navsim(
        split, tmp_path / "ds", map_name="grid-city", crs="EPSG:32633", progress=False
    )
    assert info["tokens"] == 12 and info["scored"] == 2  # stage-1 tokens in the filter
    back = import_navsim(
        tmp_path / "ds" / "navsim_logs" / "hard",
        tmp_path / "ds" / "maps",
        tmp_path / "back",
        trusted=True,
        progress=False,
    )
    original = open_split(split)
    _assert_same_split(back, original)
    assert back.manifest["two_stage"] and back.entries() == original.entries()
    human_a, _ = evaluate_reference(ScoredSplit.open(split), HUMAN_LOG)
    human_b, _ = evaluate_reference(ScoredSplit.open(back.directory), HUMAN_LOG)
    assert not np.isnan(human_a.epdms) and human_a.epdms == pytest.approx(human_b.epdms, abs=1e-12)


def _logs(folder):
    return load_logs(folder / "dataset" / "navsim_logs" / "mini", trusted=True)


def test_logs_are_navsim_frames(exported):
    folder, split, _, info = exported
    logs = _logs(folder)
    assert len(logs) == len(split) == info["tokens"]
    roadmap = split.roadmap()
    ids = nuplan_ids(roadmap)
    fid_lane = {}
    for lane, fid in ids.lane_fid.items():
        fid_lane.setdefault(str(fid), []).append(lane)
    for index in range(len(split)):
        token = split.token(index)
        frames = logs[f"mini-{index:06d}"]
        assert len(frames) == len(token.agent_times) == 12
        assert all(NAVSIM_KEYS <= set(frame) for frame in frames)
        now = frames[3]
        assert all(frame["scene_token"] == now["token"] for frame in frames)
        assert np.array_equal(now["driving_command"], np.eye(4)[token.command])
        # Rear-axle pose: translation and the quaternion's yaw (w, x, y, z).
        np.testing.assert_allclose(
            now["ego2global_translation"][:2], token.ego_pose[:2] - roadmap.net_offset
        )
        w, _, _, z = now["ego2global_rotation"]
        assert abs(np.arctan2(2 * w * z, 1 - 2 * z * z) - token.ego_pose[2]) < 1e-9
        np.testing.assert_allclose(now["ego_dynamic_state"], token.ego_status[:4], atol=1e-6)
        # Boxes are in the ego frame of their frame: back in the map they are the token's.
        for f, frame in enumerate(frames):
            valid = np.flatnonzero(token.agent_valid[f])
            gt = frame["anns"]["gt_boxes"]
            assert gt.shape == (len(valid), 7)
            state = token.ego_states[np.argmin(np.abs(token.ego_times - token.agent_times[f]))]
            for row, slot in enumerate(valid):
                back = from_frame(gt[row, [0, 1, 6]], state[:3])
                np.testing.assert_allclose(back[:2], token.agent_boxes[f, slot, :2], atol=1e-3)
                assert frame["anns"]["track_tokens"][row] == f"{token.agent_ids[slot]:016x}"
            # A connector is listed red exactly when one of its links is 'r'.
            red = {fid for fid, is_red in frame["traffic_lights"] if is_red}
            expected = {
                str(ids.lane_fid[int(roadmap.light_connector[k])])
                for k in np.flatnonzero(token.light_states[f] == ord("r"))
                if roadmap.light_connector[k] >= 0
            }
            assert red == expected
        assert now["roadblock_ids"] == ids.route(token.route_roadblocks)
    text = (folder / "dataset" / "scene_filter" / "mini.yaml").read_text()
    assert "num_history_frames: 4\nnum_future_frames: 8\nframe_interval: 12" in text
    assert text.count("  - '") == 2 * len(split)  # every log and every scored token


def _assert_same_split(back, split):
    assert len(back) == len(split)
    assert set(back.arrays) == set(split.arrays)
    for name, array in split.arrays.items():
        mine, theirs = np.asarray(back.arrays[name]), np.asarray(array)
        assert mine.shape == theirs.shape and mine.dtype == theirs.dtype, name
        if name == "agent_boxes":  # a yaw of -pi may come back as +pi: the same heading
            turn = np.angle(np.exp(1j * (mine[..., 2].astype(np.float64) - theirs[..., 2])))
            np.testing.assert_allclose(turn, 0.0, atol=1e-6)
            mine, theirs = mine[..., [0, 1, 3, 4]], theirs[..., [0, 1, 3, 4]]
        if mine.dtype.kind == "f":
            np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(mine, theirs, err_msg=name)


def test_round_trip_gives_identical_tokens(exported):
    _, split, back, _ = exported
    _assert_same_split(back, split)
    np.testing.assert_array_equal(back.ego_times, split.ego_times)
    assert (
        back.manifest["network"]["lane_graph_fingerprint"]
        == split.manifest["network"]["lane_graph_fingerprint"]
    )
    assert back.roadmap().light_links == split.roadmap().light_links


def test_round_trip_gives_identical_epdms(exported):
    _, split, back, _ = exported
    original = ScoredSplit.open(split.directory)
    imported = ScoredSplit.open(back.directory)
    speed = np.asarray(split.arrays["ego_status"])[:, 0]
    constant_velocity = np.zeros((len(split), 8, 3))
    constant_velocity[:, :, 0] = speed[:, None] * 0.5 * np.arange(1, 9)
    for plans in (np.asarray(split.arrays["future"], np.float64), constant_velocity):
        rows_a = score_plans(original, plans)
        rows_b = score_plans(imported, plans)
        assert [r.valid for r in rows_a] == [r.valid for r in rows_b]
        assert any(r.valid for r in rows_a)
        for a, b in zip(rows_a, rows_b, strict=True):
            assert a.score == pytest.approx(b.score, abs=1e-9, nan_ok=True)
            assert a.filtered.as_dict() == pytest.approx(
                b.filtered.as_dict(), abs=1e-9, nan_ok=True
            )


def test_navsim_fields_alone_give_the_same_scenes(exported, tmp_path):
    """Logs without our extra key (as NAVSIM's own): the fields NAVSIM holds come back."""
    folder, split, _, _ = exported
    plain = tmp_path / "navsim_logs" / "mini"
    plain.mkdir(parents=True)
    for name, frames in _logs(folder).items():
        for frame in frames:
            frame.pop(EXTRA_KEY, None)
        (plain / f"{name}.pkl").write_bytes(pickle.dumps(frames))
    back = import_navsim(
        plain,
        folder / "dataset" / "maps",
        tmp_path / "back",
        trusted=True,
        frame_interval=12,
        progress=False,
    )
    assert back.manifest["network"]["reader"].endswith("read_nuplan_roadmap")
    roadmap = back.roadmap()
    assert all(lane.isdigit() for lane in roadmap.graph.lane_ids)
    ids = nuplan_ids(split.roadmap())
    for index in range(len(split)):
        a, b = split.token(index), back.token(index)
        np.testing.assert_allclose(b.ego_pose, a.ego_pose, atol=1e-9)
        np.testing.assert_allclose(b.future, a.future, atol=1e-5)
        np.testing.assert_array_equal(b.ego_status, a.ego_status)
        assert b.command == a.command and b.stage == 1
        # Ego states at 0.1 s: exact on the 2 Hz frames, interpolated between.
        on_frames = np.isin(np.round(a.ego_times, 6), np.round(a.agent_times, 6))
        np.testing.assert_allclose(
            b.ego_states[on_frames, :7], a.ego_states[on_frames, :7], atol=1e-5
        )
        # The same boxes (slots in another order: nearest first).
        for f in range(len(a.agent_times)):
            mine = np.sort(b.agent_boxes[f][b.agent_valid[f]][:, :2], axis=0)
            theirs = np.sort(a.agent_boxes[f][a.agent_valid[f]][:, :2], axis=0)
            np.testing.assert_allclose(mine, theirs, atol=1e-3)
        assert roadmap.roadblock_ids[b.route_roadblocks].tolist() == ids.route(a.route_roadblocks)
        red = {
            roadmap.light_links[k].connector for k in np.flatnonzero(b.light_states[3] == ord("r"))
        }
        assert red == {
            str(ids.lane_fid[int(split.roadmap().light_connector[k])])
            for k in np.flatnonzero(a.light_states[3] == ord("r"))
            if split.roadmap().light_connector[k] >= 0
        }


def _hand_log(roadmap, map_name):
    """14 frames at 2 Hz: the ego at 4 m/s along a straight lane that ends at a light, one car
    10 m ahead, the light's connector red."""
    graph = roadmap.graph
    link = next(
        k for k in roadmap.light_links if graph.lane_length[graph.lane_index[k.incoming]] > 60
    )
    lane, connector = graph.lane_index[link.incoming], link.connector
    line = graph.centerline(lane)
    yaw = float(graph.vertex_heading[graph.vertex_offsets[lane]])
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    frames = []
    for f in range(14):
        xy = line[0] + direction * 4.0 * 0.5 * f
        frames.append(
            {
                "token": f"{f:016x}",
                "timestamp": 1_000_000 * f // 2,
                "log_name": "hand",
                "scene_token": "s",
                "map_location": map_name,
                "ego2global_translation": np.array([*(xy - roadmap.net_offset), 0.0]),
                "ego2global_rotation": np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]),
                "ego_dynamic_state": np.array([4.0, 0.0, 0.0, 0.0]),
                "driving_command": np.array([0, 1, 0, 0]),
                "anns": {
                    "gt_boxes": np.array([[10.0, 0.0, 0.0, 4.5, 2.0, 1.6, 0.0]]),
                    "gt_names": ["vehicle"],
                    "gt_velocity_3d": np.array([[4.0, 0.0, 0.0]]),
                    "instance_tokens": [f"i{f}"],
                    "track_tokens": ["car"],
                },
                "traffic_lights": [(connector, True)],
                "roadblock_ids": [str(roadmap.roadblock_ids[roadmap.lane_roadblock[lane]])],
                "cams": {},
                "lidar_path": "",
            }
        )
    return frames, lane, line[0], direction, yaw, connector


def test_reads_a_log_made_by_hand(exported, tmp_path):
    folder, _, _, _ = exported
    maps = folder / "dataset" / "maps"
    roadmap = read_roadmap(maps, "grid-city", ids="nuplan")
    frames, lane, start, direction, yaw, connector = _hand_log(roadmap, "grid-city")
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "hand.pkl").write_bytes(pickle.dumps(frames))
    split = import_navsim(logs, maps, tmp_path / "split", trusted=True, progress=False)
    assert len(split) == 3  # windows of 12 frames every frame in 14 frames
    assert split.arrays["prev_index"].tolist() == [-1, 0, 1]
    for index in range(3):
        token = split.token(index)
        np.testing.assert_allclose(token.ego_pose[:2], start + direction * 2.0 * (index + 3))
        assert abs(token.ego_pose[2] - yaw) < 1e-9
        np.testing.assert_allclose(token.future[:, 0], 2.0 * np.arange(1, 9), atol=1e-5)
        np.testing.assert_allclose(token.future[:, 1:], 0.0, atol=1e-5)
        # 0.1 s ego states interpolated from the 2 Hz frames: 0.4 m a step.
        np.testing.assert_allclose(
            np.diff(token.ego_states[:, 0] * direction[0] + token.ego_states[:, 1] * direction[1]),
            0.4,
            atol=1e-6,
        )
        np.testing.assert_array_equal(token.ego_status, [4, 0, 0, 0, 0, 1, 0, 0])
        assert token.agent_valid[:, 0].all() and not token.agent_valid[:, 1:].any()
        np.testing.assert_allclose(
            token.agent_boxes[3, 0, :2], token.ego_pose[:2] + direction * 10.0, atol=1e-4
        )
        np.testing.assert_allclose(token.agent_velocity[3, 0], direction * 4.0, atol=1e-5)
        link = [
            k for k, item in enumerate(split.roadmap().light_links) if item.connector == connector
        ]
        assert token.light_states[:, link].tolist() == [[ord("r")]] * 12
        assert token.route_roadblocks.tolist() == [int(split.roadmap().lane_roadblock[lane])]
        assert lane in token.route_lanes.tolist()


def test_errors_name_the_problem(exported, tmp_path):
    folder, split, _, _ = exported
    logs = folder / "dataset" / "navsim_logs" / "mini"
    with pytest.raises(ValueError, match="refusing to unpickle"):
        import_navsim(logs, folder / "dataset" / "maps", tmp_path / "x")
    with pytest.raises(ValueError, match="does not exist"):
        load_logs(tmp_path / "nowhere", trusted=True)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "x.pkl").write_bytes(pickle.dumps({"not": "a log"}))
    with pytest.raises(ValueError, match="is not a NAVSIM log"):
        load_logs(tmp_path / "bad", trusted=True)
    other = tmp_path / "other"
    other.mkdir()
    frames = _logs(folder)["mini-000000"]
    for frame in frames:
        frame["map_location"] = "us-ma-boston"
    (other / "a.pkl").write_bytes(pickle.dumps(frames))
    with pytest.raises(GpkgLayoutError, match="on map 'us-ma-boston' but it is not in the maps"):
        import_navsim(other, folder / "dataset" / "maps", tmp_path / "y", trusted=True)
    with pytest.raises(FileExistsError):
        export_navsim(
            split.directory,
            folder / "dataset",
            map_name="grid-city",
            crs="EPSG:32633",
            progress=False,
        )


def test_cli_both_directions_and_navsim_scores(exported, tmp_path, capsys):
    folder, split, back, _ = exported
    assert (
        main(
            [
                "export-navsim",
                "--split",
                str(split.directory),
                "--out",
                str(tmp_path / "ds"),
                "--map-name",
                "grid-city",
                "--crs",
                "EPSG:32633",
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "import-navsim",
                "--logs",
                str(tmp_path / "ds" / "navsim_logs" / "mini"),
                "--map-root",
                str(tmp_path / "ds" / "maps"),
                "--out",
                str(tmp_path / "s"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "refusing to unpickle" in capsys.readouterr().err
    assert (
        main(
            [
                "import-navsim",
                "--logs",
                str(tmp_path / "ds" / "navsim_logs" / "mini"),
                "--map-root",
                str(tmp_path / "ds" / "maps"),
                "--out",
                str(tmp_path / "s"),
                "--trusted",
                "--quiet",
            ]
        )
        == 0
    )
    np.testing.assert_array_equal(
        open_split(tmp_path / "s").arrays["observation"], split.arrays["observation"]
    )
    capsys.readouterr()
    for name, directory in (("a", split.directory), ("b", back.directory)):
        assert (
            main(
                [
                    "navsim-scores",
                    "--split",
                    str(directory),
                    "--out",
                    str(tmp_path / f"{name}.csv"),
                    "--quiet",
                ]
            )
            == 0
        )
    printed = capsys.readouterr().out
    assert printed.count(f"Number of successful scenarios: {len(split)}.") == 2
    first, second = read_table(tmp_path / "a.csv"), read_table(tmp_path / "b.csv")
    # Rows are named by the NAVSIM tokens of the exported logs, the same on both sides.
    frames = _logs(folder)
    assert [r["token"] for r in first[:-1]] == [
        frames[f"mini-{i:06d}"][3]["token"] for i in range(len(split))
    ]
    assert [r["token"] for r in first] == [r["token"] for r in second]
    for a, b in zip(first, second, strict=True):
        assert a["score"] == pytest.approx(b["score"], abs=1e-9, nan_ok=True)
    assert first[-1]["token"] == "average_all_frames"


def test_navsim_scores_of_a_trained_planner(exported, tmp_path, capsys):
    """--checkpoint: a tiny planner trained here, planned and scored as eval/epdms.py does;
    the same rows on the split and on its NAVSIM round trip."""
    import warnings

    from eval.runner import plan_split
    from train.config import load_file, override
    from train.predict import load_planner
    from train.trainer import train_and_evaluate

    _, split, back, _ = exported
    tiny = pathlib.Path(__file__).resolve().parents[1] / "train" / "configs" / "tiny.py"
    config = override(load_file(str(tiny)), "optim.total_steps=3")
    config = override(config, "planner.use_priors=false")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        train_and_evaluate(config, tmp_path / "run", split_dir=split.directory, progress=False)
    for name, directory in (("a", split.directory), ("b", back.directory)):
        assert (
            main(
                [
                    "navsim-scores",
                    "--split",
                    str(directory),
                    "--checkpoint",
                    str(tmp_path / "run"),
                    "--batch-size",
                    "4",
                    "--out",
                    str(tmp_path / f"{name}.csv"),
                    "--quiet",
                ]
            )
            == 0
        )
    printed = capsys.readouterr().out
    assert "Final average score of valid results:" in printed
    first, second = read_table(tmp_path / "a.csv"), read_table(tmp_path / "b.csv")
    # The rows of the scorer called on the planner's plans directly.
    scored = ScoredSplit.open(split.directory)
    poses = plan_split(load_planner(tmp_path / "run"), scored, batch_size=4).poses
    assert np.all(np.isfinite(poses))
    direct = score_plans(scored, poses)
    assert len(first) == len(direct) + 1 and first[-1]["token"] == "average_all_frames"
    for row, mine, theirs in zip(direct, first, second, strict=False):
        assert mine["valid"] == row.valid == theirs["valid"]
        assert mine["score"] == pytest.approx(row.score, abs=1e-9, nan_ok=True)
        assert mine["ego_progress"] == pytest.approx(row.filtered.ep, abs=1e-9, nan_ok=True)
        assert theirs["score"] == pytest.approx(mine["score"], abs=1e-6, nan_ok=True)
    # The planner's plans differ from the human log's: these are not the reference rows.
    human = read_table(_human_csv(split, tmp_path))
    assert any(
        abs(a["score"] - b["score"]) > 1e-6
        for a, b in zip(first, human, strict=True)
        if not (np.isnan(a["score"]) or np.isnan(b["score"]))
    )
    # Wrong uses: one line each, before any work.
    assert (
        main(
            [
                "navsim-scores",
                "--split",
                str(split.directory),
                "--checkpoint",
                str(tmp_path / "nowhere"),
                "--out",
                str(tmp_path / "x.csv"),
            ]
        )
        == 2
    )
    assert "not a training workdir" in capsys.readouterr().err
    assert (
        main(
            [
                "navsim-scores",
                "--split",
                str(split.directory),
                "--bank",
                str(tmp_path),
                "--out",
                str(tmp_path / "x.csv"),
            ]
        )
        == 2
    )
    assert "--bank is for a planner with priors" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def _human_csv(split, folder):
    path = folder / "human.csv"
    assert (
        main(["navsim-scores", "--split", str(split.directory), "--out", str(path), "--quiet"]) == 0
    )
    return path
