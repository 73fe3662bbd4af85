"""NAVSIM logs, both ways: our splits -> ``navsim_logs/<split>/*.pkl`` + a scene filter, and
NAVSIM logs (+ a nuPlan maps root) -> our split directories.

A NAVSIM log is a pickled list of frame dicts at 2 Hz (``navsim/common/dataloader.py``,
``dataclasses.py``): ``token``, ``timestamp`` (us), ``log_name``, ``scene_token``,
``map_location``, ``ego2global_translation`` (x, y, z; nuPlan global = the map's projected
CRS), ``ego2global_rotation`` (quaternion w, x, y, z), ``ego_dynamic_state`` (vx, vy, ax,
ay, ego frame), ``driving_command`` (one-hot left, forward, right, unknown), ``anns``
(``gt_boxes`` [N, 7] x, y, z, length, width, height, heading in the ego rear-axle frame;
``gt_names``; ``gt_velocity_3d`` [N, 3] ego frame; ``instance_tokens``; ``track_tokens``),
``traffic_lights`` (lane connector id, is red), ``roadblock_ids`` (the route), ``cams``,
``lidar_path``. A scene is ``num_history_frames + num_future_frames`` consecutive frames;
its token is that of the last history frame.

Writing: one log per token, its frames the token's 2 Hz frames (-1.5 ... horizon). What
NAVSIM's frames cannot hold rides along in the t = 0 frame under ``"prioreye"`` (NAVSIM
ignores unknown keys): the ego states at 0.1 s, SUMO light states other than red,
the route's lanes, the two-stage layout (stage, group, predecessor, perturbation). With it
a split comes back identical; without it (logs from NAVSIM itself) the same fields are
derived from the frames: ego states interpolated from 2 Hz, lights red or green (on the
connectors the map marks as signalised: ``traffic_light_stop_line_fids``), the route lanes
of the route roadblocks, every scene a stage-1 token.

Reading runs ``pickle.load``: pickle can run code, so it needs ``trusted=True`` (CLI
``--trusted``), as the authors' bank importer does. Observations are rendered from the
annotations and the map: a privileged bird's-eye raster, not a camera. Two-stage NAVSIM
``synthetic_scenes`` (with the split config's ``reactive_all_mapping``) are read by
``interop.navsim_scenes`` without navsim; our own two-stage splits round-trip through the
``prioreye`` key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import pickle
import shutil
from collections.abc import Iterable, Sequence

import numpy as np
from tqdm import tqdm

from folders import MANIFEST, write_manifest
from interop.navsim_scenes import (
    load_synthetic_scenes,
    read_two_stage_mapping,
    synthetic_frames,
    trusted_pickle_files,
)
from interop.nuplan_map import (
    MAP_VERSION,
    NUPLAN_LOCATIONS,
    GpkgLayoutError,
    locate_map,
    nuplan_ids,
    read_roadmap,
    write_gpkg,
)
from roads.geometry import from_frame, quaternion_yaw, to_frame, wrap_angle, yaw_quaternion
from roads.navsim import FRAME_INTERVAL_S, FUTURE_POSES, HISTORY_FRAMES
from roads.roadmap import RoadMap
from scenes.observation import ObservationConfig, pixel_grid, render_token
from scenes.split import (
    FORMAT,
    FORMAT_VERSION,
    RAGGED_ARRAYS,
    TOKEN_ARRAYS,
    Split,
    array_fields,
    command_counts,
    open_split,
    token_row,
)
from scenes.tokens import Token
from scenes.world import world_raster

EXTRA_KEY = "prioreye"
# Readers of a split's GeoPackage map (scenes.split.Split.roadmap calls them): our own
# logs name SUMO lanes ("source" ids), NAVSIM's name nuPlan ids.
MAP_READERS = {
    "source": "interop.nuplan_map:read_source_roadmap",
    "nuplan": "interop.nuplan_map:read_nuplan_roadmap",
}
MAP_FILE = "map.gpkg"
CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
# Box height (m) written for vehicles: NAVSIM boxes are 3-D, ours are 2-D.
VEHICLE_HEIGHT_M = 1.8
SUMO_RED = ord("r")
SUMO_GREEN = ord("G")
# 0.1 s: the ego-state step of our splits (SUMO's step in scenes.traffic).
EGO_STEP_S = 0.1


def navsim_tokens(split: Split) -> list[str]:
    """The NAVSIM token of every token of a split: the one its logs had (imported splits),
    else the one :func:`export_navsim` gives it."""
    if "navsim_tokens" in split.manifest:
        return list(split.manifest["navsim_tokens"])
    name = split.manifest["split"]
    return [frame_token(name, index, HISTORY_FRAMES - 1) for index in range(len(split))]


def frame_token(*parts: object) -> str:
    """A NAVSIM-style token (16 hex digits) derived from ``parts``: same parts, same token."""
    return hashlib.sha256(":".join(str(p) for p in parts).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------- write


def export_navsim(
    split_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    map_name: str,
    crs: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    all_nuplan_locations: bool = False,
) -> dict:
    """Write a split as a NAVSIM dataset in ``out_dir``::

        maps/nuplan-maps-v1.0.json, maps/<map_name>/1.0/map.gpkg   (write_gpkg)
        navsim_logs/<split>/<split>-<index>.pkl                     one log per token
        scene_filter/<split>.yaml                                   NAVSIM SceneFilter

    all_nuplan_locations: also list the map under the other nuPlan location names (NAVSIM's
      own tools accept only those; see ``write_gpkg(aliases=...)``).
    Returns a summary dict (counts and paths). FileExistsError if the logs exist and not
    ``overwrite``.
    """
    split = open_split(split_dir)
    roadmap = split.roadmap()
    out = pathlib.Path(out_dir)
    name = split.manifest["split"]
    logs = out / "navsim_logs" / name
    if logs.exists() and not overwrite:
        raise FileExistsError(f"{logs} exists; pass overwrite=True (--overwrite) to replace it")
    map_path = write_gpkg(
        roadmap,
        out / "maps",
        map_name,
        crs=crs,
        overwrite=overwrite,
        progress=progress,
        aliases=NUPLAN_LOCATIONS if all_nuplan_locations else (),
    )
    if logs.exists():
        shutil.rmtree(logs)
    logs.mkdir(parents=True)
    ids = nuplan_ids(roadmap)
    offset = np.asarray(roadmap.net_offset, np.float64)
    tokens = navsim_tokens(split)
    log_names = []
    for index in tqdm(range(len(split)), desc=f"export {name}", unit="token", disable=not progress):
        token = split.token(index)
        frames = token_frames(
            token,
            roadmap,
            ids,
            offset,
            split_name=name,
            map_name=map_name,
            tokens=tokens,
            config=split.manifest.get("config"),
        )
        log_name = frames[0]["log_name"]
        with open(logs / f"{log_name}.pkl", "wb") as handle:
            pickle.dump(frames, handle, protocol=pickle.HIGHEST_PROTOCOL)
        log_names.append(log_name)
    scored = [
        tokens[i]
        for i in range(len(split))
        if not split.arrays["is_prev"][i] and split.arrays["stage"][i] == 1
    ]
    future_frames = len(split.agent_times) - HISTORY_FRAMES
    filter_path = out / "scene_filter" / f"{name}.yaml"
    filter_path.parent.mkdir(parents=True, exist_ok=True)
    filter_path.write_text(scene_filter_yaml(log_names, scored, future_frames))
    return {
        "tokens": len(split),
        "scored": len(scored),
        "logs": str(logs),
        "map": str(map_path),
        "scene_filter": str(filter_path),
    }


def scene_filter_yaml(log_names: Sequence[str], tokens: Sequence[str], future_frames: int) -> str:
    """A NAVSIM ``SceneFilter`` config (as ``train_test_split/scene_filter/*.yaml``): one scene
    per log (``frame_interval`` = the scene length), the given tokens."""
    lines = [
        "_target_: navsim.common.dataclasses.SceneFilter",
        "_convert_: 'all'",
        "",
        f"num_history_frames: {HISTORY_FRAMES}",
        f"num_future_frames: {future_frames}",
        f"frame_interval: {HISTORY_FRAMES + future_frames}",
        "has_route: true",
        "",
        "max_scenes: null",
        "log_names:",
        *[f"  - '{n}'" for n in log_names],
        "tokens:",
        *[f"  - '{t}'" for t in tokens],
        "",
    ]
    return "\n".join(lines)


def token_frames(
    token: Token,
    roadmap: RoadMap,
    ids,
    offset: np.ndarray,
    *,
    split_name: str,
    map_name: str,
    tokens: Sequence[str],
    config: dict | None = None,
) -> list[dict]:
    """The NAVSIM frames (list of dicts) of one token: its 2 Hz frames, -1.5 s ... horizon.

    ``tokens``: the t = 0 frame token of every token of the split (for the predecessor and
    group links); ``ids``: ``nuplan_ids(roadmap)``; ``offset``: the map's ``net_offset``.
    """
    log_name = f"{split_name}-{token.index:06d}"
    scene_token = tokens[token.index]
    command = np.zeros(4, np.int64)
    command[int(token.command)] = 1
    connector_fid = np.array(
        [ids.lane_fid.get(int(c), -1) if c >= 0 else -1 for c in roadmap.light_connector], np.int64
    )
    roadblocks = ids.route(token.route_roadblocks)
    frames = []
    for f, t in enumerate(token.agent_times):
        row = int(np.argmin(np.abs(token.ego_times - t)))
        state = token.ego_states[row]
        pose = state[:3]
        valid = np.flatnonzero(token.agent_valid[f])
        boxes = token.agent_boxes[f, valid].astype(np.float64)
        local = to_frame(boxes[:, :3], pose) if len(valid) else np.zeros((0, 3))
        velocity = token.agent_velocity[f, valid].astype(np.float64)
        c, s = np.cos(-pose[2]), np.sin(-pose[2])
        local_velocity = (
            np.stack(
                [
                    c * velocity[:, 0] - s * velocity[:, 1],
                    s * velocity[:, 0] + c * velocity[:, 1],
                    np.zeros(len(valid)),
                ],
                axis=-1,
            )
            if len(valid)
            else np.zeros((0, 3))
        )
        gt_boxes = np.zeros((len(valid), 7))
        if len(valid):
            gt_boxes[:, [0, 1]] = local[:, :2]
            gt_boxes[:, 3] = boxes[:, 3]
            gt_boxes[:, 4] = boxes[:, 4]
            gt_boxes[:, 5] = VEHICLE_HEIGHT_M
            gt_boxes[:, 6] = local[:, 2]
        tracks = [f"{int(token.agent_ids[a]):016x}" for a in valid]
        lights: dict[str, bool] = {}
        for k, state_char in enumerate(token.light_states[f]):
            if state_char and connector_fid[k] >= 0:
                key = str(connector_fid[k])
                lights[key] = lights.get(key, False) or int(state_char) == SUMO_RED
        frame_id = (
            scene_token if f == HISTORY_FRAMES - 1 else frame_token(split_name, token.index, f)
        )
        frames.append(
            {
                "token": frame_id,
                "timestamp": int(round((token.time_s + float(t)) * 1e6)),
                "log_name": log_name,
                "log_token": frame_token(split_name, token.index, "log"),
                "scene_token": scene_token,
                "map_location": map_name,
                "vehicle_name": "prioreye-sumo",
                "ego2global_translation": np.array([pose[0] - offset[0], pose[1] - offset[1], 0.0]),
                "ego2global_rotation": np.array(yaw_quaternion(float(pose[2]))),
                "ego_dynamic_state": np.array(state[3:7], np.float64),
                "driving_command": command.copy(),
                "anns": {
                    "gt_boxes": gt_boxes,
                    "gt_names": ["vehicle"] * len(valid),
                    "gt_velocity_3d": local_velocity,
                    "instance_tokens": [frame_token(frame_id, tr) for tr in tracks],
                    "track_tokens": tracks,
                },
                "traffic_lights": sorted(lights.items()),
                "roadblock_ids": list(roadblocks),
                "cams": {
                    cam: {
                        "data_path": "",
                        "sensor2lidar_rotation": np.eye(3),
                        "sensor2lidar_translation": np.zeros(3),
                        "cam_intrinsic": np.eye(3),
                        "distortion": np.zeros(5),
                    }
                    for cam in CAMERAS
                },
                "lidar_path": "",
            }
        )
    global_states = token.ego_states.copy()
    global_states[:, :2] -= offset
    frames[HISTORY_FRAMES - 1][EXTRA_KEY] = {
        "index": int(token.index),
        "ego_times": token.ego_times.tolist(),
        "ego_states": global_states,
        "light_states": np.asarray(token.light_states, np.uint8),
        "agent_ids": np.asarray(token.agent_ids, np.int64),
        "route_lanes": [str(roadmap.graph.lane_ids[lane]) for lane in token.route_lanes],
        "route_roadblocks": [str(roadmap.roadblock_ids[b]) for b in token.route_roadblocks],
        "prev_token": tokens[token.prev_index] if token.prev_index >= 0 else None,
        "stage": int(token.stage),
        "group_token": tokens[token.group] if token.group >= 0 else None,
        "is_prev": bool(token.is_prev),
        "perturbation": np.asarray(token.perturbation, np.float32),
        "time_s": float(token.time_s),
        "ego_id": int(token.ego_id),
        "split_config": config,
    }
    return frames


# ----------------------------------------------------------------------------------- read


def load_logs(logs_dir: str | os.PathLike, *, trusted: bool = False) -> dict[str, list[dict]]:
    """Every ``*.pkl`` log of a NAVSIM ``navsim_logs/<split>`` folder, by log name.

    trusted must be True: unpickling runs code stored in the file. ValueError (one line) for
    a missing folder, no logs, or a file that is not a list of frame dicts.
    """
    files = trusted_pickle_files(
        logs_dir,
        trusted=trusted,
        what="NAVSIM logs",
        expected="navsim_logs/<split>/ holding <log>.pkl files",
    )
    logs = {}
    for file in files:
        with open(file, "rb") as handle:
            frames = pickle.load(handle)  # noqa: S301 - guarded by trusted=True above
        if (
            not isinstance(frames, list)
            or not frames
            or not all(isinstance(f, dict) and "ego2global_translation" in f for f in frames)
        ):
            raise ValueError(
                f"{file} is not a NAVSIM log (a list of frame dicts with "
                "ego2global_translation, anns, ...)"
            )
        logs[file.stem] = frames
    return logs


def _ego_states_from_frames(
    frames: Sequence[dict], offset: np.ndarray, ego_times: np.ndarray, frame_times: np.ndarray
) -> np.ndarray:
    """float64 [H, 8] ego states at ``ego_times`` interpolated from 2 Hz frames."""
    xy = np.array([np.asarray(f["ego2global_translation"], np.float64)[:2] for f in frames])
    xy = xy + offset
    yaw = np.unwrap([quaternion_yaw(f["ego2global_rotation"]) for f in frames])
    dynamic = np.array([np.asarray(f["ego_dynamic_state"], np.float64)[:4] for f in frames])
    yaw_rate = np.gradient(yaw, frame_times) if len(frames) > 1 else np.zeros(len(frames))
    columns = [
        np.interp(ego_times, frame_times, xy[:, 0]),
        np.interp(ego_times, frame_times, xy[:, 1]),
        wrap_angle(np.interp(ego_times, frame_times, yaw)),
    ]
    columns += [np.interp(ego_times, frame_times, dynamic[:, k]) for k in range(4)]
    columns.append(np.interp(ego_times, frame_times, yaw_rate))
    return np.stack(columns, axis=-1)


def scene_token_from_frames(
    frames: Sequence[dict],
    roadmap: RoadMap,
    *,
    index: int,
    max_agents: int,
    block_of: dict[str, int],
    lane_of: dict[str, int],
) -> Token:
    """Our ``Token`` from one NAVSIM scene (its frames, the token at ``HISTORY_FRAMES - 1``).

    block_of: roadblock id -> roadblock index; lane_of: lane id -> lane index.
    """
    offset = np.asarray(roadmap.net_offset, np.float64)
    now = HISTORY_FRAMES - 1
    extra = frames[now].get(EXTRA_KEY)
    frame_times = FRAME_INTERVAL_S * (np.arange(len(frames)) - now)
    agent_times = np.round(frame_times, 6)
    if extra is not None:
        ego_times = np.asarray(extra["ego_times"], np.float64)
        ego_states = np.asarray(extra["ego_states"], np.float64).copy()
        ego_states[:, :2] += offset
    else:
        count = int(round((agent_times[-1] - agent_times[0]) / EGO_STEP_S)) + 1
        ego_times = np.round(agent_times[0] + EGO_STEP_S * np.arange(count), 6)
        ego_states = _ego_states_from_frames(frames, offset, ego_times, frame_times)

    def frame_pose(frame: dict) -> np.ndarray:
        xy = np.asarray(frame["ego2global_translation"], np.float64)[:2] + offset
        return np.array([xy[0], xy[1], quaternion_yaw(frame["ego2global_rotation"])])

    poses = np.array([frame_pose(f) for f in frames])
    pose = poses[now]
    one_hot = np.asarray(frames[now]["driving_command"]).reshape(-1)
    command = int(np.argmax(one_hot)) if one_hot.size == 4 and one_hot.any() else 3
    dynamic = np.asarray(frames[now]["ego_dynamic_state"], np.float64)[:4]
    status = np.concatenate([dynamic.astype(np.float32), np.eye(4, dtype=np.float32)[command]])
    future = to_frame(poses[now + 1 : now + 1 + FUTURE_POSES], pose).astype(np.float32)
    if len(future) != FUTURE_POSES:
        raise ValueError(
            f"scene {frames[now]['token']} has {len(future)} future frames, needs {FUTURE_POSES}"
        )

    # Agents: slots in the recorded order, else by distance to the ego at its nearest frame.
    if extra is not None:
        slots = [f"{int(a):016x}" for a in extra["agent_ids"] if a >= 0]
        agent_ids = np.asarray(extra["agent_ids"], np.int64)
    else:
        nearest: dict[str, float] = {}
        for frame in frames:
            anns = frame["anns"]
            for box, track in zip(
                np.asarray(anns["gt_boxes"]).reshape(-1, 7), anns["track_tokens"], strict=True
            ):
                distance = float(np.hypot(box[0], box[1]))
                nearest[track] = min(nearest.get(track, np.inf), distance)
        slots = sorted(nearest, key=lambda t: nearest[t])[:max_agents]
        agent_ids = np.full(max_agents, -1, np.int64)
        agent_ids[: len(slots)] = np.arange(len(slots))
    slot_of = {track: k for k, track in enumerate(slots)}
    count = len(agent_ids)
    boxes = np.zeros((len(frames), count, 5), np.float32)
    velocity = np.zeros((len(frames), count, 2), np.float32)
    valid = np.zeros((len(frames), count), bool)
    for f, frame in enumerate(frames):
        anns = frame["anns"]
        gt = np.asarray(anns["gt_boxes"], np.float64).reshape(-1, 7)
        vel = np.asarray(anns["gt_velocity_3d"], np.float64).reshape(-1, 3)
        for row, track in enumerate(anns["track_tokens"]):
            k = slot_of.get(track)
            if k is None:
                continue
            centre = from_frame(np.array([gt[row, 0], gt[row, 1], gt[row, 6]]), poses[f])
            c, s = np.cos(poses[f, 2]), np.sin(poses[f, 2])
            boxes[f, k] = [centre[0], centre[1], wrap_angle(centre[2]), gt[row, 3], gt[row, 4]]
            velocity[f, k] = [c * vel[row, 0] - s * vel[row, 1], s * vel[row, 0] + c * vel[row, 1]]
            valid[f, k] = True

    if extra is not None:
        light_states = np.asarray(extra["light_states"], np.uint8)
        route_lanes = np.array([lane_of[lane] for lane in extra["route_lanes"]], np.int64)
        route_blocks = np.array(
            [roadmap.roadblock_index[b] for b in extra["route_roadblocks"]], np.int64
        )
    else:
        light_states = np.zeros((len(frames), len(roadmap.light_links)), np.uint8)
        link_of = {str(link.connector): k for k, link in enumerate(roadmap.light_links)}
        for f, frame in enumerate(frames):
            for connector, red in frame.get("traffic_lights", []):
                k = link_of.get(str(connector))
                if k is not None:
                    light_states[f, k] = SUMO_RED if red else SUMO_GREEN
        route_blocks = np.array(
            [block_of[str(b)] for b in frames[now]["roadblock_ids"] if str(b) in block_of], np.int64
        )
        order = {int(b): k for k, b in enumerate(route_blocks)}
        lanes = [
            lane
            for lane in range(roadmap.graph.num_lanes)
            if int(roadmap.lane_roadblock[lane]) in order
        ]
        route_lanes = np.array(
            sorted(lanes, key=lambda lane: order[int(roadmap.lane_roadblock[lane])]), np.int64
        )
    return Token(
        index=index,
        ego_pose=pose if extra is None else ego_states[int(np.argmin(np.abs(ego_times)))][:3],
        ego_status=status,
        command=command,
        future=future,
        ego_times=ego_times,
        ego_states=ego_states,
        agent_times=agent_times,
        agent_ids=agent_ids,
        agent_boxes=boxes,
        agent_velocity=velocity,
        agent_valid=valid,
        light_states=light_states,
        route_lanes=route_lanes,
        route_roadblocks=route_blocks,
        stage=int(extra["stage"]) if extra is not None else 1,
        is_prev=bool(extra["is_prev"]) if extra is not None else False,
        perturbation=np.asarray(extra["perturbation"], np.float32)
        if extra is not None
        else np.zeros(3, np.float32),
        time_s=float(extra["time_s"])
        if extra is not None
        else float(frames[now]["timestamp"]) / 1e6,
        ego_id=int(extra["ego_id"]) if extra is not None else -1,
    )


def _scenes(
    logs: dict[str, list[dict]], future_frames: int, frame_interval: int
) -> Iterable[tuple[str, list[dict]]]:
    """(log name, frames) of every scene: windows of HISTORY_FRAMES + future_frames frames."""
    length = HISTORY_FRAMES + future_frames
    for name, frames in logs.items():
        if EXTRA_KEY in frames[min(HISTORY_FRAMES - 1, len(frames) - 1)]:
            yield name, frames  # one of ours: one token per log, all its frames
            continue
        for start in range(0, len(frames) - length + 1, frame_interval):
            yield name, frames[start : start + length]


def import_navsim(
    logs_dir: str | os.PathLike,
    map_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    trusted: bool = False,
    split_name: str | None = None,
    map_version: str = MAP_VERSION,
    future_frames: int = FUTURE_POSES,
    frame_interval: int = 1,
    max_agents: int = 32,
    observation: ObservationConfig | None = None,
    synthetic_scenes: str | os.PathLike | None = None,
    two_stage_mapping: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Split:
    """Read NAVSIM logs and their map into one of our split directories and open it.

    logs_dir: ``navsim_logs/<split>``; map_root: the nuPlan maps root (``NUPLAN_MAPS_ROOT``)
    holding every log's ``map_location``. Scenes are ``4 + future_frames`` frames every
    ``frame_interval`` frames (NAVSIM's SceneFilter); logs we wrote give back one token each.
    The split's map is a copy of the GeoPackage, read by ``interop.nuplan_map``.
    synthetic_scenes, two_stage_mapping: a two-stage split (navhard): the
      ``synthetic_scene_pickles`` folder and the split config whose ``reactive_all_mapping``
      says which synthetic scene follows which original scene (``interop.navsim_scenes``).
      The split holds the mapping's entries only, in our two-stage layout: the original
      token, its predecessor (``is_prev``), and per pair the stage-2 token (``group`` = the
      original) with its predecessor; a stage-2 token's future and ego states after t = 0
      are the original log's continuation from the frame it was made from, as in our own
      two-stage splits (NaN where the logs do not hold it).
    ValueError (one line) before any work for untrusted logs, a log without a map, logs of
    several maps, synthetic scenes without a mapping, or a mapping naming a synthetic scene
    the folder lacks.
    """
    out = pathlib.Path(out_dir)
    if (out / MANIFEST).exists() and not overwrite:
        raise FileExistsError(f"{out} holds a split; pass overwrite=True (--overwrite)")
    if (synthetic_scenes is None) != (two_stage_mapping is None):
        raise ValueError(
            "a two-stage import needs both the synthetic scenes folder and the "
            "split config with reactive_all_mapping (--synthetic-scenes, "
            "--two-stage-mapping)"
        )
    mapping = read_two_stage_mapping(two_stage_mapping) if two_stage_mapping else None
    logs = load_logs(logs_dir, trusted=trusted)
    maps = {str(frames[0].get("map_location", "")) for frames in logs.values()}
    if len(maps) != 1:
        raise ValueError(
            f"{logs_dir}: logs of several maps {sorted(maps)}; import one map's logs at a time"
        )
    map_name = maps.pop()
    try:
        map_path = locate_map(map_root, map_name, map_version)
    except GpkgLayoutError as error:
        raise GpkgLayoutError(
            f"the logs in {logs_dir} are on map {map_name!r} but it is not "
            f"in the maps root: {error}"
        ) from None
    extra = next(
        (
            f[HISTORY_FRAMES - 1].get(EXTRA_KEY)
            for f in logs.values()
            if len(f) >= HISTORY_FRAMES and EXTRA_KEY in f[HISTORY_FRAMES - 1]
        ),
        None,
    )
    ours = [len(f) >= HISTORY_FRAMES and EXTRA_KEY in f[HISTORY_FRAMES - 1] for f in logs.values()]
    if any(ours) and not all(ours):
        raise ValueError(
            f"{logs_dir} mixes logs written by prioreye-jax with others; import them separately"
        )
    if any(ours) and mapping is not None:
        raise ValueError(
            f"{logs_dir} holds logs written by prioreye-jax, whose two-stage "
            "layout rides in the logs; import them without synthetic scenes"
        )
    synthetic = load_synthetic_scenes(synthetic_scenes, trusted=True) if mapping else {}
    for token, scene in synthetic.items():
        if str(scene["scene_metadata"].get("map_name")) != map_name:
            raise ValueError(
                f"synthetic scene {token} is on map "
                f"{scene['scene_metadata'].get('map_name')!r}, the logs on "
                f"{map_name!r}"
            )
    ids = "source" if all(ours) else "nuplan"
    roadmap = read_roadmap(map_path, ids=ids)
    source_config = (extra or {}).get("split_config") or {}
    if observation is None:
        observation = (
            ObservationConfig(**source_config["observation"])
            if "observation" in source_config
            else ObservationConfig()
        )
    name = split_name or source_config.get("split") or pathlib.Path(logs_dir).name

    lane_of = roadmap.graph.lane_index
    block_of = {str(b): i for i, b in enumerate(roadmap.roadblock_ids)}
    scenes = list(_scenes(logs, future_frames, frame_interval))
    if not scenes:
        raise ValueError(
            f"{logs_dir}: no log is long enough for a scene of "
            f"{HISTORY_FRAMES + future_frames} frames"
        )
    if mapping is not None:
        rows, names = _two_stage_rows(
            mapping,
            scenes,
            synthetic,
            logs,
            roadmap,
            future_frames=future_frames,
            max_agents=max_agents,
            block_of=block_of,
            lane_of=lane_of,
        )
        return _write_split(
            out,
            rows,
            roadmap,
            map_path,
            name,
            observation,
            source_config,
            MAP_READERS[ids],
            names,
            overwrite=overwrite,
            progress=progress,
        )
    tokens = [
        scene_token_from_frames(
            frames, roadmap, index=i, max_agents=max_agents, block_of=block_of, lane_of=lane_of
        )
        for i, (_, frames) in enumerate(scenes)
    ]
    # Order and links: our logs record them; NAVSIM scenes follow log order, and a scene's
    # predecessor is the previous window of its log 0.5 s earlier.
    scene_tokens = [frames[HISTORY_FRAMES - 1]["token"] for _, frames in scenes]
    extras = [frames[HISTORY_FRAMES - 1].get(EXTRA_KEY) for _, frames in scenes]
    if all(e is not None for e in extras):
        order = np.argsort([e["index"] for e in extras], kind="stable")
    else:
        order = np.arange(len(scenes))
    position = {scene_tokens[old]: new for new, old in enumerate(order)}
    rows = []
    for new, old in enumerate(order):
        token, e = tokens[old], extras[old]
        if e is not None:
            prev = position.get(e["prev_token"], -1) if e["prev_token"] else -1
            group = position.get(e["group_token"], -1) if e["group_token"] else -1
        else:
            earlier = new - 1
            same_log = earlier >= 0 and scenes[order[earlier]][0] == scenes[old][0]
            step = frame_interval * FRAME_INTERVAL_S
            prev = earlier if same_log and abs(step - FRAME_INTERVAL_S) < 1e-9 else -1
            group = -1
        rows.append((token, prev, group))
    return _write_split(
        out,
        rows,
        roadmap,
        map_path,
        name,
        observation,
        source_config,
        MAP_READERS[ids],
        [scene_tokens[old] for old in order],
        overwrite=overwrite,
        progress=progress,
    )


def _two_stage_rows(
    mapping,
    scenes,
    synthetic: dict[str, dict],
    logs: dict[str, list[dict]],
    roadmap: RoadMap,
    *,
    future_frames: int,
    max_agents: int,
    block_of: dict[str, int],
    lane_of: dict[str, int],
):
    """(token, prev, group) rows and NAVSIM tokens of a two-stage import (import_navsim)."""
    windows = {frames[HISTORY_FRAMES - 1]["token"]: frames for _, frames in scenes}
    where = {
        str(frame["token"]): (log, k)
        for log, frames in logs.items()
        for k, frame in enumerate(frames)
    }
    missing = sorted(
        {t for _, _, pairs in mapping for pair in pairs for t in pair} - set(synthetic)
    )
    if missing:
        raise ValueError(
            f"the two-stage mapping names {len(missing)} synthetic scenes that the "
            f"synthetic scene folder lacks, e.g. {missing[0]}"
        )
    rows: list[tuple[Token, int, int]] = []
    names: list[str] = []

    def add(token: Token, navsim: str, prev: int, group: int) -> int:
        rows.append((dataclasses.replace(token, index=len(rows)), prev, group))
        names.append(navsim)
        return len(rows) - 1

    def original(token: str, is_prev: bool, prev: int) -> int:
        built = scene_token_from_frames(
            windows[token],
            roadmap,
            index=len(rows),
            max_agents=max_agents,
            block_of=block_of,
            lane_of=lane_of,
        )
        return add(dataclasses.replace(built, is_prev=is_prev), token, prev, -1)

    def stage_two(token: str, is_prev: bool, prev: int, group: int) -> int:
        scene = synthetic[token]
        frames = synthetic_frames(
            scene,
            history_frames=HISTORY_FRAMES,
            future_frames=future_frames,
            source=f"synthetic scene {token}",
        )
        built = scene_token_from_frames(
            frames,
            roadmap,
            index=len(rows),
            max_agents=max_agents,
            block_of=block_of,
            lane_of=lane_of,
        )
        source = where.get(str(scene["scene_metadata"].get("corresponding_original_scene")))
        continuation = None
        if source is not None:
            log, k = source
            continuation = logs[log][k : k + future_frames + 1]
            if len(continuation) < FUTURE_POSES + 1:
                continuation = None
        return add(_continued(built, continuation, roadmap, is_prev), token, prev, group)

    for orig, previous, pairs in mapping:
        if orig not in windows:
            continue  # an entry of another part of the dataset
        before = original(previous, True, -1) if previous in windows else -1
        entry = original(orig, False, before)
        for now, earlier in pairs:
            stage_two(now, False, stage_two(earlier, True, -1, entry), entry)
    if not rows:
        raise ValueError(
            "none of the two-stage mapping's original tokens is a scene of these "
            "logs; pass the logs of the same split"
        )
    return rows, names


def _continued(
    token: Token, frames: Sequence[dict] | None, roadmap: RoadMap, is_prev: bool
) -> Token:
    """A synthetic scene's token with the original log's continuation after t = 0 (``frames``:
    the original frame at the same time and the ones after it; None: NaN) and the start's
    offset from the logged pose (lateral m, heading rad, relative speed)."""
    after = token.ego_times > 1e-9
    states = np.asarray(token.ego_states, np.float64).copy()
    if frames is None:
        states[after] = np.nan
        future = np.full_like(token.future, np.nan)
        perturbation = np.full(3, np.nan, np.float32)
    else:
        offset = np.asarray(roadmap.net_offset, np.float64)
        times = FRAME_INTERVAL_S * np.arange(len(frames))
        states[after] = _ego_states_from_frames(frames, offset, token.ego_times[after], times)
        poses = np.array(
            [
                [
                    *(np.asarray(f["ego2global_translation"], np.float64)[:2] + offset),
                    quaternion_yaw(f["ego2global_rotation"]),
                ]
                for f in frames
            ]
        )
        future = to_frame(poses[1 : 1 + FUTURE_POSES], token.ego_pose).astype(np.float32)
        local = to_frame(np.asarray(token.ego_pose, np.float64)[None], poses[0])[0]
        logged_speed = float(np.asarray(frames[0]["ego_dynamic_state"], np.float64)[0])
        speed = float(token.ego_status[0])
        perturbation = np.array(
            [
                local[1],
                wrap_angle(local[2]),
                speed / logged_speed - 1.0 if abs(logged_speed) > 1e-6 else 0.0,
            ],
            np.float32,
        )
    return dataclasses.replace(
        token, ego_states=states, future=future, stage=2, is_prev=is_prev, perturbation=perturbation
    )


def _write_split(
    out: pathlib.Path,
    rows,
    roadmap: RoadMap,
    map_path: pathlib.Path,
    name: str,
    observation: ObservationConfig,
    source_config: dict,
    reader: str,
    navsim_tokens: Sequence[str],
    *,
    overwrite: bool,
    progress: bool,
) -> Split:
    """Write tokens as a split directory (the layout of ``scenes.split``)."""
    if overwrite and (out / MANIFEST).exists():
        shutil.rmtree(out)  # only a split is replaced, never another folder
    out.mkdir(parents=True, exist_ok=True)
    world = world_raster(roadmap, observation.world_resolution_m)
    grid = pixel_grid(observation)
    arrays: dict[str, list] = {key: [] for key in TOKEN_ARRAYS}
    ragged: dict[str, list] = {"route_lanes": [], "route_roadblocks": []}
    for token, prev, group in tqdm(rows, desc=f"import {name}", unit="token", disable=not progress):
        now = int(np.flatnonzero(np.abs(token.agent_times) < 1e-9)[0])
        row = token_row(
            token,
            render_token(world, token, now, observation, grid),
            prev=prev,
            stage=token.stage,
            group=group,
            is_prev=token.is_prev,
        )
        for key in arrays:
            arrays[key].append(row[key])
        for key in ragged:
            ragged[key].append(row[key])
    shapes = {tuple(np.shape(a)) for a in arrays["ego_states"]}
    if len(shapes) != 1:
        raise ValueError(
            f"scenes of different lengths {sorted(shapes)}; import logs whose "
            "scenes have the same number of frames"
        )
    for key, dtype in TOKEN_ARRAYS.items():
        np.save(out / f"{key}.npy", np.stack(arrays[key]).astype(dtype), allow_pickle=False)
    for key, offsets_name in RAGGED_ARRAYS.items():
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in ragged[key]])]).astype(np.int64)
        np.save(out / f"{offsets_name}.npy", offsets, allow_pickle=False)
        np.save(
            out / f"{key}.npy", np.concatenate(ragged[key]).astype(np.int64), allow_pickle=False
        )
    shutil.copyfile(map_path, out / MAP_FILE)
    stage = np.array([t.stage for t, _, _ in rows])
    is_prev = np.array([t.is_prev for t, _, _ in rows])
    command = np.array([t.command for t, _, _ in rows])
    two_stage = bool((stage == 2).any())
    first = rows[0][0]
    scored = int(np.sum(~is_prev & (stage == 1)))
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "split": name,
        "seed": source_config.get("seed"),
        "two_stage": two_stage,
        "source": "navsim logs (interop.navsim_logs)",
        "network": {
            "name": map_path.parent.parent.name,
            "file": MAP_FILE,
            "reader": reader,
            "lane_graph_fingerprint": roadmap.graph.fingerprint,
        },
        "counts": {
            "tokens": len(rows),
            "scored": scored,
            "stage1": int(np.sum(stage == 1)),
            "stage2": int(np.sum(stage == 2)),
            "groups": scored if two_stage else 0,
            "commands": command_counts(command),
        },
        "sizes": {
            "observation": [observation.size, observation.size, 3],
            "observation_pixel_m": observation.pixel_m,
            "agents": int(len(first.agent_ids)),
            "agent_times_s": first.agent_times.tolist(),
            "ego_state_times_s": first.ego_times.tolist(),
            "light_links": len(roadmap.light_links),
        },
        "fields": array_fields(),
        "config": source_config or None,
        # The NAVSIM token of each of our tokens (score tables name rows by them).
        "navsim_tokens": list(navsim_tokens),
    }
    write_manifest(out, manifest, [*sorted(p.name for p in out.glob("*.npy")), MAP_FILE])
    return open_split(out)


__all__ = [
    "EXTRA_KEY",
    "export_navsim",
    "frame_token",
    "import_navsim",
    "load_logs",
    "navsim_tokens",
    "scene_filter_yaml",
    "scene_token_from_frames",
    "token_frames",
]
