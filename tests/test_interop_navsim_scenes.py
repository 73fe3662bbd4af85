"""NAVSIM two-stage synthetic scenes: files written here in navsim's layout (Scene.save_to_disk's
dict, nuPlan classes under their nuPlan names), read without navsim into a two-stage split."""

import enum
import pickle
import sys
import types

import numpy as np
import pytest
import shapely

from eval.runner import ScoredSplit, score_plans, two_stage_groups
from interop.__main__ import main
from interop.navsim_logs import import_navsim
from interop.navsim_scenes import NuplanRecord, load_synthetic_scene, read_two_stage_mapping
from interop.navsim_scores import read_table
from interop.nuplan_map import read_roadmap, write_gpkg
from roads import netgenerate
from roads.geometry import to_frame, wrap_angle, yaw_quaternion
from roads.roadmap import RoadMap

FRAMES = 21  # 10 s at 2 Hz: an original scene at frame 4, its stage-2 scenes at frame 12
LATERAL, DYAW, DSPEED = 0.5, 0.1, 0.1


# -- stand-ins for the nuPlan classes, pickled under nuPlan's module paths -----------------


class TrafficLightStatusType(enum.IntEnum):
    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


class TrackedObjectType(enum.IntEnum):
    VEHICLE = 0
    TRAFFIC_CONE = 3


class StateSE2:
    __slots__ = ("x", "y", "heading")

    def __init__(self, x, y, heading):
        self.x, self.y, self.heading = x, y, heading


class StateVector2D:
    __slots__ = ("_x", "_y", "_array")

    def __init__(self, x, y):
        self._x, self._y, self._array = x, y, np.array([x, y])


class OrientedBox:
    def __init__(self, center, length, width, height):
        self._center, self._length, self._width, self._height = center, length, width, height
        # nuPlan caches the box polygon here once used (functools.cached_property).
        self.geometry = shapely.Point(center.x, center.y).buffer(1.0)


class SceneObjectMetadata:
    def __init__(self, timestamp_us, token, track_id, track_token):
        self.timestamp_us, self.token, self.track_id = timestamp_us, token, track_id
        self.track_token, self.category_name = track_token, None


class Agent:
    def __init__(self, kind, box, velocity, metadata):
        self._metadata, self.instance_token, self._tracked_object_type = metadata, None, kind
        self._box, self._velocity, self._angular_velocity = box, velocity, None
        self._initial_time_stamp, self._predictions, self._past_trajectory = None, None, None


class StaticObject:
    def __init__(self, kind, box, metadata):
        self._metadata, self.instance_token, self._tracked_object_type = metadata, None, kind
        self._box = box


class TrackedObjects:
    def __init__(self, objects):
        self.tracked_objects = objects


class DetectionsTracks:
    def __init__(self, tracked_objects):
        self.tracked_objects = tracked_objects


class TrafficLightStatusData:
    def __init__(self, status, lane_connector_id, timestamp):
        self.status, self.lane_connector_id, self.timestamp = status, lane_connector_id, timestamp


class TrafficLightStatuses:
    def __init__(self, traffic_lights):
        self.traffic_lights = traffic_lights


MODULES = {
    "nuplan.common.maps.maps_datatypes": (
        TrafficLightStatusType,
        TrafficLightStatusData,
        TrafficLightStatuses,
    ),
    "nuplan.common.actor_state.tracked_objects_types": (TrackedObjectType,),
    "nuplan.common.actor_state.state_representation": (StateSE2, StateVector2D),
    "nuplan.common.actor_state.oriented_box": (OrientedBox,),
    "nuplan.common.actor_state.scene_object": (SceneObjectMetadata,),
    "nuplan.common.actor_state.agent": (Agent,),
    "nuplan.common.actor_state.static_object": (StaticObject,),
    "nuplan.common.actor_state.tracked_objects": (TrackedObjects,),
    "nuplan.planning.simulation.observation.observation_type": (DetectionsTracks,),
}


def dump_as_nuplan(obj, path, monkeypatch):
    """pickle.dump with the stand-ins living at nuPlan's module paths (only while dumping)."""
    with monkeypatch.context() as patch:
        for module, classes in MODULES.items():
            parts = module.split(".")
            for k in range(1, len(parts)):
                patch.setitem(
                    sys.modules, ".".join(parts[:k]), types.ModuleType(".".join(parts[:k]))
                )
            fake = types.ModuleType(module)
            for cls in classes:
                patch.setattr(cls, "__module__", module)
                setattr(fake, cls.__name__, cls)
            patch.setitem(sys.modules, module, fake)
        with open(path, "wb") as handle:
            pickle.dump(obj, handle, protocol=pickle.HIGHEST_PROTOCOL)
    assert "nuplan" not in sys.modules


# -- a NAVSIM world: a log at 4 m/s along a lane, and synthetic scenes 4 s later ---------


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic")
    net = netgenerate(folder, "grid", grid_number=3, grid_length=150.0, tls_set="B1")
    write_gpkg(RoadMap.from_sumo(net), folder / "maps", "grid-city", crs="EPSG:32633")
    roadmap = read_roadmap(folder / "maps", "grid-city", ids="nuplan")
    graph = roadmap.graph
    link = next(
        k for k in roadmap.light_links if graph.lane_length[graph.lane_index[k.incoming]] > 60
    )
    lane = graph.lane_index[link.incoming]
    start = graph.centerline(lane)[0] - roadmap.net_offset  # nuPlan global = map - offset
    yaw = float(graph.vertex_heading[graph.vertex_offsets[lane]])
    ahead = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-np.sin(yaw), np.cos(yaw)])
    route = [str(roadmap.roadblock_ids[roadmap.lane_roadblock[lane]])]
    frames = []
    for f in range(FRAMES):
        xy = start + ahead * 2.0 * f
        frames.append(
            {
                "token": f"{f:016x}",
                "timestamp": 500_000 * f,
                "log_name": "log",
                "scene_token": "s",
                "map_location": "grid-city",
                "ego2global_translation": np.array([*xy, 0.0]),
                "ego2global_rotation": np.array(yaw_quaternion(yaw)),
                "ego_dynamic_state": np.array([4.0, 0.0, 0.0, 0.0]),
                "driving_command": np.array([0, 1, 0, 0]),
                "anns": {
                    "gt_boxes": np.array([[10.0, 0.0, 0.0, 4.5, 2.0, 1.6, 0.0]]),
                    "gt_names": ["vehicle"],
                    "gt_velocity_3d": np.array([[4.0, 0.0, 0.0]]),
                    "instance_tokens": [f"i{f}"],
                    "track_tokens": ["car"],
                },
                "traffic_lights": [(link.connector, True)],
                "roadblock_ids": route,
                "cams": {},
                "lidar_path": "",
            }
        )
    logs = folder / "navsim_logs" / "hard"
    logs.mkdir(parents=True)
    (logs / "log.pkl").write_bytes(pickle.dumps(frames))

    def synthetic(token, made_from):
        """A stage-2 scene started at log frame `made_from`, moved LATERAL m left, turned
        DYAW and DSPEED faster; its history is the log shifted so; future from extensions."""
        history = []
        for k, f in enumerate(range(made_from - 3, made_from + 1)):
            xy = start + ahead * 2.0 * f + left * LATERAL
            history.append(
                {
                    "token": f"{token}-{k}",
                    "timestamp": 500_000 * f,
                    "roadblock_ids": route,
                    "traffic_lights": [(link.connector, False)],
                    "annotations": {
                        "boxes": np.array([[10.0, 0.0, 0.0, 4.5, 2.0, 1.6, 0.0]]),
                        "names": ["vehicle"],
                        "velocity_3d": np.array([[4.0, 0.0, 0.0]]),
                        "instance_tokens": [f"{token}i{k}"],
                        "track_tokens": ["car"],
                    },
                    "ego_status": {
                        "ego_pose": np.array([*xy, yaw + DYAW]),
                        "ego_velocity": np.array([4.0 * (1 + DSPEED), 0.0], np.float32),
                        "ego_acceleration": np.zeros(2, np.float32),
                        "driving_command": np.array([0, 1, 0, 0]),
                        "in_global_frame": True,
                    },
                    "lidar_path": None,
                    "camera_dict": {},
                }
            )
        history[-1]["token"] = token
        zero = start + ahead * 2.0 * made_from + left * LATERAL
        detections, lights = [], []
        for k in range(1, 9):
            car = zero + ahead * (10.0 + 2.0 * k)
            metadata = SceneObjectMetadata(0, f"{token}c{k}", None, "car")
            agent = Agent(
                TrackedObjectType.VEHICLE,
                OrientedBox(StateSE2(*car, yaw), 4.5, 2.0, 1.6),
                StateVector2D(*(4.0 * ahead)),
                metadata,
            )
            cone = StaticObject(
                TrackedObjectType.TRAFFIC_CONE,
                OrientedBox(StateSE2(*(zero + left * 3.0), 0.0), 0.5, 0.5, 1.0),
                SceneObjectMetadata(0, f"{token}k{k}", None, "cone"),
            )
            detections.append(DetectionsTracks(TrackedObjects([agent, cone])))
            status = TrafficLightStatusType.RED if k <= 4 else TrafficLightStatusType.GREEN
            lights.append(
                TrafficLightStatuses([TrafficLightStatusData(status, int(link.connector), 0)])
            )
        return {
            "scene_metadata": {
                "log_name": "log",
                "scene_token": token,
                "map_name": "grid-city",
                "initial_token": token,
                "num_history_frames": 4,
                "num_future_frames": 8,
                "corresponding_original_scene": f"{made_from:016x}",
                "corresponding_original_initial_token": f"{made_from - 8:016x}",
            },
            "frames": history,
            "extended_traffic_light_data": lights,
            "extended_detections_tracks": detections,
        }

    scenes = folder / "synthetic_scene_pickles"
    scenes.mkdir()
    monkeypatch = pytest.MonkeyPatch()
    # Stage-2 tokens have 17 hex digits; the pair: from the original (frame 12) and from
    # its predecessor (frame 11).
    for token, made_from in (("a" * 17, 12), ("b" * 17, 11)):
        dump_as_nuplan(synthetic(token, made_from), scenes / f"{token}.pkl", monkeypatch)
    mapping = folder / "hard.yaml"
    mapping.write_text(
        "defaults:\n- scene_filter: hard\nreactive_all_mapping:\n"
        f"- - '{4:016x}'\n  - '{3:016x}'\n  - - - '{'a' * 17}'\n"
        f"      - '{'b' * 17}'\n"
    )
    split = import_navsim(
        logs,
        folder / "maps",
        folder / "split",
        trusted=True,
        synthetic_scenes=scenes,
        two_stage_mapping=mapping,
        progress=False,
    )
    return {
        "folder": folder,
        "split": split,
        "roadmap": roadmap,
        "link": link,
        "start": start,
        "yaw": yaw,
        "ahead": ahead,
        "left": left,
        "scenes": scenes,
        "mapping": mapping,
        "logs": logs,
    }


def test_the_pickle_holds_nuplan_class_paths_and_reads_without_them(world):
    data = (world["scenes"] / f"{'a' * 17}.pkl").read_bytes()
    assert b"nuplan.common.actor_state.agent" in data and b"TrafficLightStatusType" in data
    scene = load_synthetic_scene(world["scenes"] / f"{'a' * 17}.pkl", trusted=True)
    assert "nuplan" not in sys.modules
    tracks = scene["extended_detections_tracks"][0].get("tracked_objects")
    agent = tracks.get("tracked_objects")[0]
    assert isinstance(agent, NuplanRecord)
    assert agent.nuplan_class == "nuplan.common.actor_state.agent.Agent"
    assert agent.get("_box").get("_length") == 4.5
    assert agent.get("_box").get("geometry").geom_type == "Polygon"  # shapely from WKB
    assert agent.get("_tracked_object_type").args == (0,)
    light = scene["extended_traffic_light_data"][0].get("traffic_lights")[0]
    assert light.get("status").args == (2,)
    assert read_two_stage_mapping(world["mapping"]) == [
        (f"{4:016x}", f"{3:016x}", [("a" * 17, "b" * 17)])
    ]


def test_two_stage_layout_links_stage_two_to_stage_one(world):
    split = world["split"]
    arrays = split.arrays
    # prev (stage 1), original, stage-2 predecessor, stage-2 token
    assert split.manifest["navsim_tokens"] == [f"{3:016x}", f"{4:016x}", "b" * 17, "a" * 17]
    assert arrays["stage"].tolist() == [1, 1, 2, 2]
    assert arrays["is_prev"].tolist() == [True, False, True, False]
    assert arrays["prev_index"].tolist() == [-1, 0, -1, 2]
    assert arrays["group"].tolist() == [-1, -1, 1, 1]
    assert split.manifest["two_stage"] and split.manifest["counts"]["scored"] == 1
    scored = ScoredSplit.open(split.directory)
    speed = np.asarray(arrays["ego_status"])[:, 0]
    plans = np.zeros((len(split), 8, 3))
    plans[:, :, 0] = speed[:, None] * 0.5 * np.arange(1, 9)
    rows = score_plans(scored, plans)
    assert all(r.valid for r in rows)
    (group,) = two_stage_groups(scored, rows)
    assert group.original is rows[1] and group.previous is rows[0]
    assert group.stage2_now == (rows[3],) and group.stage2_previous == (rows[2],)


def test_stage_two_token_values(world):
    split, roadmap, link = world["split"], world["roadmap"], world["link"]
    start, yaw, ahead, left = world["start"], world["yaw"], world["ahead"], world["left"]
    offset = np.asarray(roadmap.net_offset)
    token = split.token(3)
    zero = start + ahead * 24.0 + left * LATERAL + offset  # frame 12, moved left, map frame
    np.testing.assert_allclose(token.ego_pose, [*zero, wrap_angle(yaw + DYAW)], atol=1e-9)
    np.testing.assert_allclose(token.ego_status, [4.4, 0, 0, 0, 0, 1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(token.perturbation, [LATERAL, DYAW, DSPEED], atol=1e-5)
    # The future: the original log from frame 12 on, in the moved start's frame.
    logged = np.array([[*(start + ahead * 2.0 * (12 + k) + offset), yaw] for k in range(1, 9)])
    np.testing.assert_allclose(token.future, to_frame(logged, token.ego_pose), atol=1e-4)
    after = token.ego_times > 1e-9
    along = (token.ego_states[after, :2] - (start + offset + ahead * 24.0)) @ ahead
    np.testing.assert_allclose(along, 4.0 * token.ego_times[after], atol=1e-6)
    np.testing.assert_allclose(token.ego_states[after, 3], 4.0)
    # History frames: the car 10 m ahead of each moved pose; later frames: the extended
    # detections (global boxes) and the cone, which only they hold.
    slots = {int(np.flatnonzero(token.agent_valid[f])[0]) for f in range(4)}
    (car,) = slots
    for f in range(4):
        pose = zero - ahead * 2.0 * (3 - f)
        heading = np.array([np.cos(yaw + DYAW), np.sin(yaw + DYAW)])
        np.testing.assert_allclose(token.agent_boxes[f, car, :2], pose + heading * 10.0, atol=1e-4)
        assert token.agent_valid[f].sum() == 1
    for k in range(1, 9):
        np.testing.assert_allclose(
            token.agent_boxes[3 + k, car, :2], zero + ahead * (10.0 + 2.0 * k), atol=1e-4
        )
        np.testing.assert_allclose(token.agent_velocity[3 + k, car], 4.0 * ahead, atol=1e-5)
        assert token.agent_valid[3 + k].sum() == 2
    cone = int(np.flatnonzero(token.agent_valid[4] & ~token.agent_valid[3])[0])
    np.testing.assert_allclose(
        token.agent_boxes[4:, cone, :2], np.broadcast_to(zero + left * 3.0, (8, 2)), atol=1e-4
    )
    np.testing.assert_allclose(token.agent_boxes[4, cone, 3:], [0.5, 0.5])
    # Lights: green in the history frames, red 0.5-2 s, green after (extended data).
    k = [
        i for i, item in enumerate(split.roadmap().light_links) if item.connector == link.connector
    ]
    assert token.light_states[:, k[0]].tolist() == [ord("G")] * 4 + [ord("r")] * 4 + [ord("G")] * 4
    # The stage-1 original is the log's window at frame 4 (not moved).
    original = split.token(1)
    np.testing.assert_allclose(original.ego_pose[:2], start + offset + ahead * 8.0, atol=1e-9)
    np.testing.assert_array_equal(original.perturbation, 0.0)


def test_navsim_scores_write_the_two_stage_table(world, tmp_path, capsys):
    split = world["split"]
    assert (
        main(
            [
                "navsim-scores",
                "--split",
                str(split.directory),
                "--reference",
                "human",
                "--out",
                str(tmp_path / "t.csv"),
                "--quiet",
            ]
        )
        == 0
    )
    assert "Final extended pdm score of valid results:" in capsys.readouterr().out
    rows = read_table(tmp_path / "t.csv")
    # Scored rows: the original (stage one) and the stage-2 token, then the three summaries.
    assert [r["token"] for r in rows] == [
        f"{4:016x}",
        "a" * 17,
        "extended_pdm_score_stage_one",
        "extended_pdm_score_stage_two",
        "extended_pdm_score_combined",
    ]
    assert np.isnan(rows[0]["ego_progress_stage_two"])
    assert not np.isnan(rows[1]["ego_progress_stage_two"])


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_plain_values_of_every_pickle_protocol(tmp_path, protocol):
    scene = {
        "scene_metadata": {"initial_token": "t"},
        "frames": [
            {
                "set": {1, 2},
                "frozen": frozenset([3]),
                "bytes": b"\x00\xff",
                "path": None,
                "array": np.arange(6, dtype=np.float32).reshape(2, 3),
                "objects": np.array(["x", None], dtype=object),
                "scalar": np.float64(2.5),
                "strided": np.arange(5)[::2],
            }
        ],
    }
    (tmp_path / "s.pkl").write_bytes(pickle.dumps(scene, protocol=protocol))
    (frame,) = load_synthetic_scene(tmp_path / "s.pkl", trusted=True)["frames"]
    assert frame["set"] == {1, 2} and frame["frozen"] == frozenset([3])
    assert frame["bytes"] == b"\x00\xff" and frame["scalar"] == 2.5
    np.testing.assert_array_equal(frame["array"], np.arange(6).reshape(2, 3))
    assert frame["array"].dtype == np.float32 and frame["objects"].tolist() == ["x", None]
    assert frame["strided"].tolist() == [0, 2, 4]


def test_bad_files_and_flags_are_one_line(world, tmp_path, capsys, monkeypatch):
    path = world["scenes"] / f"{'a' * 17}.pkl"
    with pytest.raises(ValueError, match="refusing to unpickle"):
        load_synthetic_scene(path)

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("true",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"scene_metadata": {}, "frames": [Evil()]}))
    with pytest.raises(ValueError, match=r"holds a (posix|os)\.system"):
        load_synthetic_scene(tmp_path / "evil.pkl", trusted=True)

    class Pointers:  # an object array from raw bytes: addresses read from the file
        def __reduce__(self):
            from numpy._core.numeric import _frombuffer

            return (_frombuffer, (b"\x01" * 8, np.dtype(object), (1,), "C"))

    (tmp_path / "pointers.pkl").write_bytes(pickle.dumps({"frames": [Pointers()]}))
    with pytest.raises(ValueError, match="object array stored as raw bytes is refused"):
        load_synthetic_scene(tmp_path / "pointers.pkl", trusted=True)
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match="is not a NAVSIM synthetic scene"):
        load_synthetic_scene(tmp_path / "list.pkl", trusted=True)
    common = [
        "import-navsim",
        "--logs",
        str(world["logs"]),
        "--map-root",
        str(world["folder"] / "maps"),
        "--trusted",
        "--quiet",
    ]
    assert (
        main([*common, "--out", str(tmp_path / "s"), "--synthetic-scenes", str(world["scenes"])])
        == 2
    )
    assert "needs both the synthetic scenes folder" in capsys.readouterr().err
    (tmp_path / "m.yaml").write_text(
        f"reactive_all_mapping:\n- - '{4:016x}'\n  - '{3:016x}'\n  - - - 'c'\n      - 'd'\n"
    )
    assert (
        main(
            [
                *common,
                "--out",
                str(tmp_path / "s"),
                "--synthetic-scenes",
                str(world["scenes"]),
                "--two-stage-mapping",
                str(tmp_path / "m.yaml"),
            ]
        )
        == 2
    )
    assert (
        "names 2 synthetic scenes that the synthetic scene folder lacks" in capsys.readouterr().err
    )
    (tmp_path / "n.yaml").write_text("data_split: test\n")
    assert (
        main(
            [
                *common,
                "--out",
                str(tmp_path / "s"),
                "--synthetic-scenes",
                str(world["scenes"]),
                "--two-stage-mapping",
                str(tmp_path / "n.yaml"),
            ]
        )
        == 2
    )
    assert "has no reactive_all_mapping" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
