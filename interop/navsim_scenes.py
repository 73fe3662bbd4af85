"""NAVSIM two-stage ``synthetic_scenes``: read without navsim or nuplan-devkit, as log frames.

A synthetic scene file is what navsim's ``Scene.save_to_disk`` pickles
(``navsim/common/dataclasses.py``; ``SceneLoader`` reads them with ``Scene.load_from_disk``):
a dict, not a ``Scene`` object::

    scene_metadata   asdict(SceneMetadata): log_name, scene_token, map_name, initial_token
                     (the scene's token, 17 hex digits for synthetic scenes),
                     num_history_frames, num_future_frames, corresponding_original_scene
                     (token of the original log's frame at the same time),
                     corresponding_original_initial_token (that original scene's t = 0 token)
    frames           per frame: token, timestamp (us), roadblock_ids, traffic_lights
                     [(lane connector id, is red)], annotations (asdict(Annotations): boxes
                     [N, 7] ego frame, names, velocity_3d, instance_tokens, track_tokens),
                     ego_status (asdict(EgoStatus): ego_pose x, y, heading in the global frame
                     when in_global_frame, ego_velocity, ego_acceleration, driving_command),
                     lidar_path, camera_dict
    extended_traffic_light_data   None or one nuPlan ``TrafficLightStatuses`` per frame after
                     the last one (``NavSimScenario.get_traffic_light_status_at_iteration``)
    extended_detections_tracks    None or one nuPlan ``DetectionsTracks`` per frame after the
                     last one (global boxes; agents' velocities global)

Besides builtins and numpy arrays, the only classes in such a file are those nuPlan objects
(and a box's cached shapely polygon). :func:`load_synthetic_scene` unpickles with a
restricted unpickler: numpy's array and scalar reconstruction (object arrays from raw bytes
refused), ``pathlib`` paths (as text), shapely geometries from WKB and the nuPlan classes
listed in ``NUPLAN_CLASSES``, each mapped to a :class:`NuplanRecord` (its class name and
attributes; no nuPlan code is imported or run); any other class is refused with one line
naming it. It still needs ``trusted=True`` (CLI ``--trusted``), as NAVSIM logs
do: a restricted unpickler narrows what a file can do, it is not a sandbox.

Which synthetic scene follows which original scene is NAVSIM's split config
(``train_test_split/<split>.yaml``, ``reactive_all_mapping``: ``[original token, its 0.5 s
predecessor, [[stage-2 token, the stage-2 token 0.5 s before it], ...]]``), as
``run_pdm_score`` reads it; :func:`read_two_stage_mapping` reads that list.
"""

from __future__ import annotations

import builtins
import collections
import io
import os
import pathlib
import pickle
from collections.abc import Sequence

import numpy as np
import shapely
import yaml
from numpy._core import multiarray
from numpy._core.numeric import _frombuffer as frombuffer

from roads.geometry import to_frame, yaw_quaternion

# nuPlan classes a synthetic scene's extended data holds (module -> class names).
NUPLAN_CLASSES = {
    "nuplan.common.maps.maps_datatypes": (
        "TrafficLightStatuses",
        "TrafficLightStatusData",
        "TrafficLightStatusType",
    ),
    "nuplan.planning.simulation.observation.observation_type": ("DetectionsTracks",),
    "nuplan.common.actor_state.tracked_objects": ("TrackedObjects",),
    "nuplan.common.actor_state.agent": ("Agent",),
    "nuplan.common.actor_state.static_object": ("StaticObject",),
    "nuplan.common.actor_state.scene_object": ("SceneObject", "SceneObjectMetadata"),
    "nuplan.common.actor_state.oriented_box": ("OrientedBox",),
    "nuplan.common.actor_state.state_representation": (
        "StateSE2",
        "StateVector2D",
        "Point2D",
        "TimePoint",
    ),
    "nuplan.common.actor_state.tracked_objects_types": ("TrackedObjectType",),
    "nuplan.common.actor_state.waypoint": ("Waypoint",),
    "nuplan.planning.simulation.trajectory.predicted_trajectory": ("PredictedTrajectory",),
}
# nuplan.common.actor_state.tracked_objects_types.TrackedObjectType values -> NAVSIM names.
OBJECT_NAMES = (
    "vehicle",
    "pedestrian",
    "bicycle",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
    "ego",
)
# nuplan.common.maps.maps_datatypes.TrafficLightStatusType.RED
LIGHT_RED = 2
# Synthetic scene tokens have 17 hex digits (navsim's metric caching tells them apart so).
SYNTHETIC_TOKEN_LENGTH = 17


class NuplanRecord:
    """A nuPlan object read from a pickle: ``nuplan_class`` and the attributes it was pickled
    with (``__dict__`` and slots, their private names kept, e.g. ``_box``); ``args`` holds
    what it was called with (an enum member: its value). Nothing of nuPlan runs."""

    nuplan_class = ""

    def __init__(self, *args):
        self.args = args

    def __setstate__(self, state) -> None:
        parts = state if isinstance(state, tuple) else (state,)
        for part in parts:
            if isinstance(part, dict):
                self.__dict__.update(part)

    def get(self, *names: str, default=None):
        """The first of ``names`` this record has (public or private spelling)."""
        for name in names:
            if name in self.__dict__:
                return self.__dict__[name]
        return default

    def __repr__(self) -> str:
        return f"NuplanRecord({self.nuplan_class})"


_RECORDS: dict[str, type] = {}


def _record_class(module: str, name: str) -> type:
    full = f"{module}.{name}"
    if full not in _RECORDS:
        _RECORDS[full] = type(name, (NuplanRecord,), {"nuplan_class": full})
    return _RECORDS[full]


def _frombuffer(buffer, dtype, shape, order):
    """numpy's protocol-5 array reconstruction, refusing object dtypes (pointers from bytes)."""
    if np.dtype(dtype).hasobject:
        raise pickle.UnpicklingError("an object array stored as raw bytes is refused")
    return frombuffer(buffer, dtype, shape, order)


def _from_wkb(data, *args, **kwargs):
    """A shapely geometry from WKB bytes (data only, nothing else is passed on)."""
    return shapely.from_wkb(data)


def _latin1(text: str, encoding: str = "latin1") -> bytes:
    """Protocol 2's spelling of bytes: ``_codecs.encode(text, "latin1")``, that codec only."""
    if encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"bytes encoded as {encoding!r} are refused")
    return text.encode("latin1")


def _path(*parts) -> str:
    return str(pathlib.PurePosixPath(*parts))


def _allowed_globals() -> dict[tuple[str, str], object]:
    allowed: dict[tuple[str, str], object] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("collections", "OrderedDict"): collections.OrderedDict,
    }
    # Containers and bytes older pickle protocols build by name (4+ have opcodes for them).
    allowed[("_codecs", "encode")] = _latin1
    for name in ("set", "frozenset", "complex", "bytearray"):
        allowed[("builtins", name)] = getattr(builtins, name)
    for package in ("numpy.core", "numpy._core"):
        allowed[(f"{package}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{package}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{package}.numeric", "_frombuffer")] = _frombuffer
    # Box polygons a cached ``OrientedBox.geometry`` keeps (shapely 2 pickles WKB bytes).
    allowed[("shapely.io", "from_wkb")] = _from_wkb
    for module in ("pathlib", "pathlib._local"):
        for name in ("Path", "PosixPath", "PurePosixPath", "WindowsPath", "PureWindowsPath"):
            allowed[(module, name)] = _path
    return allowed


class _SceneUnpickler(pickle.Unpickler):
    """Builtins, numpy arrays, paths and ``NUPLAN_CLASSES`` (as records); nothing else."""

    def __init__(self, handle, source: str):
        super().__init__(handle)
        self._source = source
        self._allowed = _allowed_globals()

    def find_class(self, module: str, name: str):
        module = "builtins" if module == "__builtin__" else module  # protocol 2's spelling
        if (module, name) in self._allowed:
            return self._allowed[(module, name)]
        if name in NUPLAN_CLASSES.get(module, ()):
            return _record_class(module, name)
        raise pickle.UnpicklingError(
            f"{self._source} holds a {module}.{name}; a NAVSIM synthetic scene holds only "
            "numpy arrays and nuPlan traffic-light and detection objects"
        )


def load_synthetic_scene(path: str | os.PathLike, *, trusted: bool = False) -> dict:
    """One synthetic scene file as the dict ``Scene.save_to_disk`` wrote (see the module
    docstring), nuPlan objects as :class:`NuplanRecord`.

    ValueError (one line) when not trusted, for a class outside the allowed ones, or a file
    that is not a synthetic scene dict.
    """
    path = pathlib.Path(path)
    if not trusted:
        raise ValueError(
            f"refusing to unpickle {path}: pickle files can run code; pass trusted=True "
            "(--trusted) only for synthetic scenes from a source you trust"
        )
    try:
        with open(path, "rb") as handle:
            scene = _SceneUnpickler(io.BufferedReader(handle), str(path)).load()
    except pickle.UnpicklingError as error:
        raise ValueError(str(error)) from None
    except (EOFError, AttributeError, TypeError, IndexError) as error:
        raise ValueError(f"{path} is not a NAVSIM synthetic scene ({error})") from None
    if not (
        isinstance(scene, dict)
        and isinstance(scene.get("scene_metadata"), dict)
        and isinstance(scene.get("frames"), list)
        and scene["frames"]
    ):
        raise ValueError(
            f"{path} is not a NAVSIM synthetic scene (a dict with scene_metadata "
            "and frames, as navsim's Scene.save_to_disk writes)"
        )
    return scene


def trusted_pickle_files(
    folder: str | os.PathLike, *, trusted: bool, what: str, expected: str
) -> list[pathlib.Path]:
    """The ``*.pkl`` files of `folder` (sorted), once the caller says they are `trusted`.
    ValueError (one line) when not trusted (unpickling runs code stored in the files), and
    for a missing folder (`expected` says what it should hold) or one without `.pkl` files;
    `what` names the files ("logs", "synthetic scenes")."""
    folder = pathlib.Path(folder)
    if not trusted:
        raise ValueError(
            f"refusing to unpickle the {what} in {folder}: pickle files can run arbitrary "
            "code; pass trusted=True (--trusted) only for files from a source you trust"
        )
    if not folder.is_dir():
        raise ValueError(f"{what} folder {folder} does not exist (expected {expected})")
    files = sorted(folder.glob("*.pkl"))
    if not files:
        raise ValueError(f"{folder} holds no .pkl {what}; pass a folder of {expected}")
    return files


def load_synthetic_scenes(folder: str | os.PathLike, *, trusted: bool = False) -> dict[str, dict]:
    """Every ``*.pkl`` synthetic scene of a folder (``synthetic_scene_pickles``), by its
    ``initial_token``. ValueError for a missing or empty folder (and as
    :func:`load_synthetic_scene`)."""
    files = trusted_pickle_files(
        folder,
        trusted=trusted,
        what="synthetic scenes",
        expected="synthetic_scene_pickles/ holding <token>.pkl files",
    )
    scenes = {}
    for file in files:
        scene = load_synthetic_scene(file, trusted=True)
        scenes[str(scene["scene_metadata"]["initial_token"])] = scene
    return scenes


def read_two_stage_mapping(path: str | os.PathLike) -> list[tuple[str, str, list[tuple[str, str]]]]:
    """``reactive_all_mapping`` of a NAVSIM ``train_test_split`` yaml: (original token, its
    0.5 s predecessor, [(stage-2 token, stage-2 token 0.5 s before it), ...]) per entry.
    ValueError (one line) for a file without it."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(
            f"two-stage mapping {path} does not exist (a NAVSIM "
            "train_test_split/<split>.yaml with reactive_all_mapping)"
        )
    content = yaml.safe_load(path.read_text())
    raw = content.get("reactive_all_mapping") if isinstance(content, dict) else None
    try:
        entries = [
            (str(orig), str(prev), [(str(a), str(b)) for a, b in pairs])
            for orig, prev, pairs in raw
        ]
    except (TypeError, ValueError):
        entries = []
    if not entries:
        raise ValueError(
            f"{path} has no reactive_all_mapping list ([original, previous, "
            "[[stage-2, stage-2 previous], ...]] entries) as NAVSIM's two-stage "
            "split configs do"
        )
    return entries


def _track(record: NuplanRecord) -> tuple[np.ndarray, str, str, str, np.ndarray]:
    """(global box x, y, heading, length, width, height; name; track token; instance token;
    global velocity) of a nuPlan Agent or StaticObject record."""
    box = record.get("_box", "box")
    centre = box.get("_center", "center")
    metadata = record.get("_metadata", "metadata")
    kind = record.get("_tracked_object_type", "tracked_object_type")
    value = kind.args[0] if isinstance(kind, NuplanRecord) and kind.args else 6
    value = value[0] if isinstance(value, tuple) else value
    velocity = record.get("_velocity", "velocity")
    vxy = (
        np.zeros(2)
        if velocity is None
        else np.array([float(velocity.get("_x", "x")), float(velocity.get("_y", "y"))])
    )
    values = np.array(
        [
            float(centre.get("x", "_x")),
            float(centre.get("y", "_y")),
            float(centre.get("heading", "_heading")),
            float(box.get("_length")),
            float(box.get("_width")),
            float(box.get("_height", default=0.0)),
        ]
    )
    name = OBJECT_NAMES[int(value)] if 0 <= int(value) < len(OBJECT_NAMES) else "generic_object"
    return (
        values,
        name,
        str(metadata.get("track_token") or metadata.get("token")),
        str(metadata.get("token")),
        vxy,
    )


def _frame_of_tracks(detections: NuplanRecord, pose: np.ndarray) -> dict:
    """NAVSIM ``anns`` (ego frame of ``pose``) of one nuPlan DetectionsTracks record."""
    holder = detections.get("tracked_objects")
    objects = holder.get("tracked_objects") if isinstance(holder, NuplanRecord) else holder
    rows = [_track(o) for o in (objects or [])]
    boxes = np.zeros((len(rows), 7))
    velocity = np.zeros((len(rows), 3))
    if rows:
        values = np.array([r[0] for r in rows])
        local = to_frame(values[:, [0, 1, 2]], pose)
        boxes[:, [0, 1, 6]] = local
        boxes[:, 3:6] = values[:, 3:6]
        c, s = np.cos(-pose[2]), np.sin(-pose[2])
        vxy = np.array([r[4] for r in rows])
        velocity[:, 0] = c * vxy[:, 0] - s * vxy[:, 1]
        velocity[:, 1] = s * vxy[:, 0] + c * vxy[:, 1]
    return {
        "gt_boxes": boxes,
        "gt_names": [r[1] for r in rows],
        "gt_velocity_3d": velocity,
        "track_tokens": [r[2] for r in rows],
        "instance_tokens": [r[3] for r in rows],
    }


def _lights(statuses: NuplanRecord) -> list[tuple[str, bool]]:
    """(lane connector id, is red) of one nuPlan TrafficLightStatuses record."""
    out = []
    for light in statuses.get("traffic_lights") or []:
        status = light.get("status")
        value = status.args[0] if isinstance(status, NuplanRecord) and status.args else status
        out.append((str(light.get("lane_connector_id")), int(value) == LIGHT_RED))
    return out


def synthetic_frames(
    scene: dict, *, history_frames: int, future_frames: int, source: str = "synthetic scene"
) -> list[dict]:
    """The scene as ``history_frames + future_frames`` NAVSIM log frames (the dicts of
    ``navsim_logs``): its own frames, then frames built from its extended detections and
    light states. The ego of those later frames is the scene's t = 0 pose (a synthetic
    scene has no ego future; the boxes are expressed in that frame). ValueError (one line)
    for a scene with other history lengths, poses not in the global frame, or too few
    future frames."""
    meta = scene["scene_metadata"]
    if int(meta.get("num_history_frames", history_frames)) != history_frames:
        raise ValueError(
            f"{source} has {meta.get('num_history_frames')} history frames; "
            f"scenes here have {history_frames}"
        )
    frames = []
    for frame in scene["frames"]:
        status = frame["ego_status"]
        if not status.get("in_global_frame", True):
            raise ValueError(
                f"{source}: frame {frame['token']} has its ego pose in the local "
                "frame; synthetic scenes store global poses (in_global_frame)"
            )
        pose = np.asarray(status["ego_pose"], np.float64)
        annotations = frame.get("annotations") or {}
        frames.append(
            {
                "token": str(frame["token"]),
                "timestamp": int(frame["timestamp"]),
                "log_name": str(meta["log_name"]),
                "scene_token": str(meta["scene_token"]),
                "map_location": str(meta["map_name"]),
                "ego2global_translation": np.array([pose[0], pose[1], 0.0]),
                "ego2global_rotation": np.array(yaw_quaternion(float(pose[2]))),
                "ego_dynamic_state": np.concatenate(
                    [
                        np.asarray(status["ego_velocity"], np.float64)[:2],
                        np.asarray(status["ego_acceleration"], np.float64)[:2],
                    ]
                ),
                "driving_command": np.asarray(status["driving_command"]),
                "anns": {
                    "gt_boxes": np.asarray(
                        annotations.get("boxes", np.zeros((0, 7))), np.float64
                    ).reshape(-1, 7),
                    "gt_names": list(annotations.get("names", [])),
                    "gt_velocity_3d": np.asarray(
                        annotations.get("velocity_3d", np.zeros((0, 3))), np.float64
                    ).reshape(-1, 3),
                    "instance_tokens": list(annotations.get("instance_tokens", [])),
                    "track_tokens": list(annotations.get("track_tokens", [])),
                },
                "traffic_lights": [(str(c), bool(r)) for c, r in frame.get("traffic_lights", [])],
                "roadblock_ids": [str(b) for b in frame.get("roadblock_ids", [])],
            }
        )
    length = history_frames + future_frames
    if len(frames) < history_frames:
        raise ValueError(f"{source} has {len(frames)} frames, fewer than {history_frames}")
    now = frames[history_frames - 1]
    pose = np.asarray(scene["frames"][history_frames - 1]["ego_status"]["ego_pose"], np.float64)
    detections: Sequence = scene.get("extended_detections_tracks") or []
    lights: Sequence = scene.get("extended_traffic_light_data") or []
    for k in range(length - len(frames)):
        if k >= len(detections):
            raise ValueError(
                f"{source} has {len(frames)} frames and {len(detections)} extended "
                f"detection frames; a scene needs {length}"
            )
        frames.append(
            {
                **{
                    key: now[key]
                    for key in (
                        "log_name",
                        "scene_token",
                        "map_location",
                        "ego2global_translation",
                        "ego2global_rotation",
                        "ego_dynamic_state",
                        "driving_command",
                        "roadblock_ids",
                    )
                },
                "token": f"{meta['initial_token']}+{k + 1}",
                "timestamp": int(now["timestamp"]) + 500_000 * (len(frames) - history_frames + 1),
                "anns": _frame_of_tracks(detections[k], pose),
                "traffic_lights": _lights(lights[k]) if k < len(lights) else [],
            }
        )
    return frames[:length]


__all__ = [
    "NUPLAN_CLASSES",
    "NuplanRecord",
    "load_synthetic_scene",
    "load_synthetic_scenes",
    "read_two_stage_mapping",
    "synthetic_frames",
]
