"""The metric cache: every token's planner-independent scoring inputs, computed once per
split and stored on disk (NAVSIM's metric cache, in our folder format).

    python -m eval.metric_cache build --split data/splits/navhard [--workers N]

What a token's EPDMS needs that does not depend on the planner is simulated and scored once
(`eval.scoring.prepare_token`) and written here: PDM-Closed's selected trajectory, its
proposals' scores and its sub-metrics, the human log's sub-metrics, and what scoring an
agent's plan reads: the map polygons near the ego (a split-wide table, each stored once),
the route centerline, the objects on the 0.1 s scoring grid, the red-light states, the
start states and the logged history. Scoring a planner on a cached split then costs only
the planner's part, and workers read the tokens they score from disk by index.

Layout of a cache folder (T tokens; N per-token map polygons, O objects, P lights, M
centerline points, H history states, all concatenated over tokens with offsets [T + 1]):

  manifest.json                 format, version, key (the split's manifest sha256, the
                                ScoringConfig and its sha256, REFERENCE_VERSION), counts,
                                sha256 / shape / dtype / bytes of every file; written last
  polygon_wkb.npy, polygon_offsets.npy     uint8 / int64: the polygon table as WKB
  token.npy, status.npy, error.npy         names, 0 prepared / 1 no scene / 2 not
                                           prepared, and why (empty when prepared)
  human_filter.npy, human_poses.npy        bool [T], float64 [T, 8, 3]
  start.npy, previous_start.npy, has_previous.npy   float64 [T, 11] (NaN when absent)
  history.npy, history_offsets.npy         float64 [H, 11]
  reference_trajectory.npy, reference_scores.npy, reference_best.npy
                                           float64 [T, S, 3], float64 [T, 15], int64 [T]
  reference_states.npy, rows.npy           float64 [T, 41, 11], float64 [T, 2, 8]
                                           ([reference, human] x RowMetrics fields)
  map_polygon.npy, map_flags.npy, map_offsets.npy   int64 [N] into the table, uint8 [N]
                                           (1 lane, 2 drivable, 4 intersection, 8 route)
  centerline.npy, centerline_offsets.npy   float64 [M, 2]
  light_polygon.npy, red.npy, light_offsets.npy     int64 [P], bool [P, 41]
  track_*.npy, track_offsets.npy           ids, pose, size, velocity, valid, is_agent,
                                           is_static, first_speed of the objects

A cache is valid for one split (its manifest's bytes) and one ScoringConfig; opening it for
another is a one-line error, and building over it replaces it. One process writes a cache
at a time (`writer_lock`); the folder appears complete or not at all (written beside it,
then renamed into place).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import shapely
from tqdm import tqdm

from cluster import IN_PROCESS, WorkerOptions, add_worker_flags, map_tasks, options_from
from eval import adapter
from eval.scoring import (
    MapContext,
    PreparedToken,
    ScoringConfig,
    TokenScore,
    prepare_token,
    score_tokens,
)
from eval.scoring.geometry import Tracks
from eval.scoring.inputs import validate_poses
from eval.scoring.metrics import RowMetrics
from folders import (
    MANIFEST,
    check_verify,
    read_array_folder,
    read_manifest,
    write_array_folder,
    writer_lock,
)
from roads.navsim import FUTURE_POSES
from scenes.split import open_split

FORMAT = "prioreye-metric-cache"
FORMAT_VERSION = 1
# Raise whenever the scorer's preparation (PDM-Closed, the human log, the adapter that
# builds scenes from splits) computes something else for the same split and config, so an
# older cache is rebuilt instead of served.
REFERENCE_VERSION = 1
# Tokens per worker task: large enough that Ray's per-task cost (ms) is small against the
# preparation (tens of ms per token).
TILE = 64

DEFAULT_CONFIG = ScoringConfig()
PREPARED, NO_SCENE, NOT_PREPARED = 0, 1, 2
_LANE, _DRIVABLE, _INTERSECTION, _ROUTE = 1, 2, 4, 8
_ROW_FIELDS = tuple(field.name for field in dataclasses.fields(RowMetrics))
_TRACK_FIELDS = ("ids", "pose", "size", "velocity", "valid", "is_agent", "is_static", "first_speed")


# ------------------------------------------------------------------------------ keys


def default_location(split_dir: str | os.PathLike) -> pathlib.Path:
    """Where a split's metric cache lives unless told otherwise: `<split>.metric_cache`
    beside the split folder (the split's own folder stays as it was generated)."""
    split_dir = pathlib.Path(split_dir).absolute()
    return split_dir.with_name(f"{split_dir.name}.metric_cache")


def config_json(config: ScoringConfig) -> dict:
    """The ScoringConfig as JSON (every constant and flag)."""
    return json.loads(json.dumps(dataclasses.asdict(config), sort_keys=True))


def cache_key(split_dir: str | os.PathLike, config: ScoringConfig) -> dict:
    """What a cache is valid for: the split's manifest (its bytes name every file's
    sha256), the scoring constants and `REFERENCE_VERSION`."""
    manifest = pathlib.Path(split_dir) / MANIFEST
    if not manifest.is_file():
        raise ValueError(
            f"{split_dir} has no {MANIFEST}: not a split (generate it with "
            "`python -m scenes generate ...`)"
        )
    text = json.dumps(config_json(config), sort_keys=True)
    return {
        "split_manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest(),
        "scoring_config_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "reference_version": REFERENCE_VERSION,
    }


# ---------------------------------------------------------------------- preparation


@functools.lru_cache(maxsize=4)
def _opened(directory: str, mtime_ns: int, verify: bool = True) -> tuple[Any, Any]:
    """(split, roadmap) of a split directory, once per worker process (keyed by the
    manifest's mtime, so a regenerated split is read again)."""
    split = open_split(directory, verify="full" if verify else "size")
    return split, split.roadmap()


def opened_split(directory: str | os.PathLike, verify: bool = True) -> tuple[Any, Any]:
    """(split, roadmap), opened once per process for an unchanged split."""
    directory = str(pathlib.Path(directory).absolute())
    mtime = (pathlib.Path(directory) / MANIFEST).stat().st_mtime_ns
    return _opened(directory, mtime, verify)


def prepare_tokens(
    split: Any, roadmap: Any, indices: np.ndarray, config: ScoringConfig = DEFAULT_CONFIG
) -> tuple[list[Any], list[PreparedToken | None], dict[int, str], dict[int, str]]:
    """The scorer's Scene and PreparedToken of tokens `indices` of an open split.

    Returns (scenes, prepared, failures, not_prepared): failures maps a token index to why
    its scene could not be built (its Scene and PreparedToken are None); not_prepared to
    why `prepare_token` refused a built scene (ValueError; its PreparedToken is None and
    its rows come back invalid with the reason).
    """

    scenes, prepared, failures, not_prepared = [], [], {}, {}
    for index in indices:
        try:
            scene = adapter.scene(roadmap, split.token(int(index)))
        except ValueError as error:
            failures[int(index)] = str(error)
            scenes.append(None)
            prepared.append(None)
            continue
        scenes.append(scene)
        try:
            prepared.append(prepare_token(scene, config))
        except ValueError as error:
            not_prepared[int(index)] = str(error)
            prepared.append(None)
    return scenes, prepared, failures, not_prepared


# ----------------------------------------------------------------------------- pack


@dataclasses.dataclass
class _Record:
    """One token's arrays, and its polygons as WKB (deduplicated by the writer)."""

    arrays: dict[str, Any]
    polygons: list[bytes]  # map polygons, then light polygons


def _pack(name: str, status: int, error: str, scene: Any, ready: PreparedToken | None) -> _Record:
    nan_state = np.full(11, np.nan)
    human = (
        np.asarray(scene.human_poses, np.float64)
        if scene is not None
        else np.full((FUTURE_POSES, 3), np.nan)
    )
    arrays: dict[str, Any] = {
        "token": name,
        "status": status,
        "error": error,
        "human_filter": bool(scene.human_filter) if scene is not None else False,
        "human_poses": human,
    }
    if ready is None:
        return _Record(arrays, [])
    context, tracks = ready.context, ready.tracks
    flags = (
        context.is_lane * _LANE
        + context.is_drivable * _DRIVABLE
        + context.is_intersection * _INTERSECTION
        + context.on_route * _ROUTE
    )
    arrays.update(
        {
            "start": ready.start,
            "previous_start": nan_state if ready.previous_start is None else ready.previous_start,
            "has_previous": ready.previous_start is not None,
            "history": np.zeros((0, 11)) if ready.history is None else ready.history,
            "reference_trajectory": ready.reference_trajectory,
            "reference_scores": ready.reference_scores,
            "reference_best": ready.reference_best,
            "reference_states": ready.reference_states,
            "rows": np.stack([getattr(ready.rows, f) for f in _ROW_FIELDS], axis=-1),
            "map_flags": flags.astype(np.uint8),
            "centerline": np.asarray(context.centerline.coords, dtype=np.float64),
            "red": np.asarray(ready.red, dtype=bool),
            **{f"track_{f}": getattr(tracks, f) for f in _TRACK_FIELDS},
        }
    )
    polygons = [*context.polygons, *context.light_polygons]
    arrays["map_count"] = len(context.polygons)
    return _Record(
        arrays, list(shapely.to_wkb(np.asarray(polygons, dtype=object))) if polygons else []
    )


def _pack_tile(task: tuple[str, np.ndarray, bool, ScoringConfig]) -> list[_Record]:
    """Worker task: the records of tokens `indices` of the split in `directory`."""
    directory, indices, verify, config = task
    split, roadmap = opened_split(directory, verify)
    return _pack_indices(split, roadmap, indices, config)


def _pack_indices(
    split: Any, roadmap: Any, indices: np.ndarray, config: ScoringConfig
) -> list[_Record]:
    scenes, prepared, failures, not_prepared = prepare_tokens(split, roadmap, indices, config)
    records = []
    for index, scene, ready in zip(indices, scenes, prepared, strict=True):
        index = int(index)
        if scene is None:
            records.append(_pack(str(index), NO_SCENE, failures[index], None, None))
        elif ready is None:
            records.append(_pack(scene.token, NOT_PREPARED, not_prepared[index], scene, None))
        else:
            records.append(_pack(ready.token, PREPARED, "", scene, ready))
    return records


def _assemble(records: Sequence[_Record], config: ScoringConfig) -> dict[str, np.ndarray]:
    """The cache's arrays from the records of every token, in token order."""
    count = len(records)
    table: dict[bytes, int] = {}
    out: dict[str, Any] = {
        name: []
        for name in (
            "token",
            "status",
            "error",
            "human_filter",
            "human_poses",
            "start",
            "previous_start",
            "has_previous",
            "reference_trajectory",
            "reference_scores",
            "reference_best",
            "reference_states",
            "rows",
        )
    }
    ragged: dict[str, list] = {
        name: []
        for name in (
            "history",
            "map_polygon",
            "map_flags",
            "centerline",
            "light_polygon",
            "red",
            *[f"track_{f}" for f in _TRACK_FIELDS],
        )
    }
    sizes: dict[str, list[int]] = {
        name: [] for name in ("history", "map", "centerline", "light", "track")
    }
    steps = config.num_steps
    trajectory_steps = int(round(config.pdm_horizon / config.dt)) + 1
    proposals = len(config.pdm_lateral_offsets) * len(config.pdm_speed_fractions)
    blank = {
        "start": np.full(11, np.nan),
        "previous_start": np.full(11, np.nan),
        "has_previous": False,
        "reference_trajectory": np.full((trajectory_steps, 3), np.nan),
        "reference_scores": np.full(proposals, np.nan),
        "reference_best": -1,
        "reference_states": np.full((steps, 11), np.nan),
        "rows": np.full((2, len(_ROW_FIELDS)), np.nan),
    }
    for record in records:
        arrays = record.arrays
        for name in out:
            out[name].append(arrays.get(name, blank.get(name)))
        if arrays["status"] != PREPARED:
            for name in sizes:
                sizes[name].append(0)
            continue
        indices = []
        for wkb in record.polygons:
            indices.append(table.setdefault(wkb, len(table)))
        map_count = arrays["map_count"]
        ragged["map_polygon"].append(np.asarray(indices[:map_count], dtype=np.int64))
        ragged["light_polygon"].append(np.asarray(indices[map_count:], dtype=np.int64))
        for name in ragged:
            if name not in ("map_polygon", "light_polygon"):
                ragged[name].append(np.asarray(arrays[name]))
        sizes["history"].append(len(arrays["history"]))
        sizes["map"].append(map_count)
        sizes["centerline"].append(len(arrays["centerline"]))
        sizes["light"].append(len(indices) - map_count)
        sizes["track"].append(len(arrays["track_ids"]))
    result = {name: np.asarray(values) for name, values in out.items()}
    result["token"] = np.asarray([str(v) for v in out["token"]], dtype=str)
    result["error"] = np.asarray([str(v) for v in out["error"]], dtype=str)
    result["status"] = result["status"].astype(np.int8)
    result["reference_best"] = result["reference_best"].astype(np.int64)
    result["has_previous"] = result["has_previous"].astype(bool)
    result["human_filter"] = result["human_filter"].astype(bool)
    empty = {
        "history": np.zeros((0, 11)),
        "map_polygon": np.zeros(0, np.int64),
        "map_flags": np.zeros(0, np.uint8),
        "centerline": np.zeros((0, 2)),
        "light_polygon": np.zeros(0, np.int64),
        "red": np.zeros((0, steps), bool),
        "track_ids": np.zeros(0, dtype=str),
        "track_pose": np.zeros((0, steps, 3)),
        "track_size": np.zeros((0, 2)),
        "track_velocity": np.zeros((0, steps, 2)),
        "track_valid": np.zeros((0, steps), bool),
        "track_is_agent": np.zeros(0, bool),
        "track_is_static": np.zeros(0, bool),
        "track_first_speed": np.zeros(0),
    }
    for name, parts in ragged.items():
        parts = [p for p in parts if len(p)]
        if name == "track_ids":
            result[name] = np.asarray([str(i) for p in parts for i in p], dtype=str)
        else:
            result[name] = np.concatenate(parts).astype(empty[name].dtype) if parts else empty[name]
    for name, values in sizes.items():
        result[f"{name}_offsets"] = np.concatenate([[0], np.cumsum(values)]).astype(np.int64)
    wkbs = list(table)
    result["polygon_offsets"] = np.concatenate([[0], np.cumsum([len(w) for w in wkbs])]).astype(
        np.int64
    )
    result["polygon_wkb"] = np.frombuffer(b"".join(wkbs), dtype=np.uint8).copy()
    assert len(result["token"]) == count
    return result


# ---------------------------------------------------------------------------- write


def build_metric_cache(
    split_dir: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    config: ScoringConfig = DEFAULT_CONFIG,
    workers: WorkerOptions = IN_PROCESS,
    verify: bool = True,
    force: bool = False,
    progress: bool = True,
) -> pathlib.Path:
    """Prepare every token of the split in `split_dir` and write its metric cache to `out`
    (default: `default_location(split_dir)`); returns the cache's folder.

    A valid cache already there (same split bytes, same config) is kept unless `force`;
    a stale one is replaced. `workers` prepares tiles of `TILE` tokens on Ray workers
    (the same bytes). ValueError before any work for a split that is not a finished split,
    FolderBusyError when another process writes the same cache.
    """
    split_dir = pathlib.Path(split_dir)
    out = pathlib.Path(out) if out is not None else default_location(split_dir)
    key = cache_key(split_dir, config)
    if out.resolve() == split_dir.resolve():
        raise ValueError(f"metric cache {out} is the split folder itself; write it elsewhere")
    _check_target(out)
    with writer_lock(out):
        if not force and _current(out, key):
            try:  # every file as the manifest says, too
                open_metric_cache(
                    out, split_dir, config=config, verify="full" if verify else "size"
                )
                return out
            except ValueError:
                pass  # damaged: built again
        split = open_split(split_dir, verify="full" if verify else "size")
        count = len(split)
        tiles = [np.arange(start, min(start + TILE, count)) for start in range(0, count, TILE)]
        if workers.uses_ray:  # each worker opens the split and its road map once
            function: Any = _pack_tile
            tasks: list[Any] = [(str(split_dir.absolute()), tile, verify, config) for tile in tiles]
        else:
            roadmap = split.roadmap()
            function = functools.partial(_pack_indices, split, roadmap, config=config)
            tasks = tiles
        parts: list[Any] = [None] * len(tiles)
        for number, part in map_tasks(
            function,
            tasks,
            options=workers,
            desc=f"metric cache {split_dir.name}",
            progress=progress,
        ):
            parts[number] = part
        arrays = _assemble([record for part in parts for record in part], config)
        _write(out, arrays, key, config, split_dir)
    return out


def _check_target(out: pathlib.Path) -> None:
    """ValueError unless `out` is absent, an empty folder or a metric cache (a build
    replaces it, so it must not be anything else)."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"metric cache {out} is a file or a symlink; pass a folder path")
    if out.is_dir() and any(out.iterdir()):
        # A cache, or a damaged one: its manifest and .npy files only.
        ours = (out / MANIFEST).is_file() and all(
            p.name == MANIFEST or (p.suffix == ".npy" and p.is_file()) for p in out.iterdir()
        )
        if not ours:
            raise ValueError(
                f"metric cache {out} is a folder of other files (no metric cache manifest); "
                "pass a new or empty folder"
            )


def _current(out: pathlib.Path, key: dict) -> bool:
    """Whether `out` holds a finished cache of this key (manifest only)."""
    try:
        manifest = read_manifest(out, kind=FORMAT, version=FORMAT_VERSION)
    except (OSError, ValueError):
        return False
    return manifest.get("key") == key


def _write(
    out: pathlib.Path,
    arrays: dict[str, np.ndarray],
    key: dict,
    config: ScoringConfig,
    split_dir: pathlib.Path,
) -> None:
    """Write the arrays and the manifest into a folder beside `out`, then swap it in."""
    status = arrays["status"]
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "key": key,
        "split": {"directory": split_dir.name},
        "scoring_config": config_json(config),
        "counts": {
            "tokens": int(len(status)),
            "prepared": int(np.sum(status == PREPARED)),
            "no_scene": int(np.sum(status == NO_SCENE)),
            "not_prepared": int(np.sum(status == NOT_PREPARED)),
            "polygons": int(len(arrays["polygon_offsets"]) - 1),
        },
    }
    # The cache's manifest names its files with their suffix ("token.npy").
    write_array_folder(out, {f"{name}.npy": array for name, array in arrays.items()}, manifest)


# ----------------------------------------------------------------------------- read


@dataclasses.dataclass(frozen=True, eq=False)
class MetricCache:
    """An open metric cache: a sequence of `PreparedToken | None` in token order (None
    where the token has no scene or could not be prepared; `failures` says why).

    arrays: name (file stem) -> read-only memmap. The polygon table is read and prepared
    (shapely) once, on the first token read.
    """

    directory: pathlib.Path
    manifest: dict
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.manifest["counts"]["tokens"])

    def __getitem__(self, index: int) -> PreparedToken | None:
        return self.prepared(index)

    def __iter__(self) -> Iterator[PreparedToken | None]:
        return (self.prepared(i) for i in range(len(self)))

    @functools.cached_property
    def status(self) -> np.ndarray:
        """int8 [T]: PREPARED (0), NO_SCENE (1) or NOT_PREPARED (2)."""
        return np.asarray(self.arrays["status"])

    @functools.cached_property
    def failures(self) -> dict[int, str]:
        """Token index -> why its scene could not be built (`ScoredSplit.failures`)."""
        error = self.arrays["error"]
        return {int(i): str(error[i]) for i in np.flatnonzero(self.status == NO_SCENE)}

    @functools.cached_property
    def not_prepared(self) -> dict[int, str]:
        """Token index -> why a built scene could not be prepared (its rows are invalid)."""
        error = self.arrays["error"]
        return {int(i): str(error[i]) for i in np.flatnonzero(self.status == NOT_PREPARED)}

    @functools.cached_property
    def _polygons(self) -> tuple[np.ndarray, np.ndarray]:
        offsets = np.asarray(self.arrays["polygon_offsets"])
        blob = np.asarray(self.arrays["polygon_wkb"]).tobytes()
        wkbs = [blob[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]
        polygons = (
            shapely.from_wkb(np.asarray(wkbs, dtype=object))
            if wkbs
            else (np.empty(0, dtype=object))
        )
        polygons = np.asarray(polygons, dtype=object)
        shapely.prepare(polygons)
        return polygons, shapely.bounds(polygons).reshape(-1, 4)

    def _span(self, name: str, index: int) -> slice:
        offsets = self.arrays[f"{name}_offsets"]
        return slice(int(offsets[index]), int(offsets[index + 1]))

    def prepared(self, index: int) -> PreparedToken | None:
        """The token's PreparedToken, equal to `prepare_token` of its scene (None unless
        its status is PREPARED). IndexError outside 0 .. T - 1."""
        if not 0 <= index < len(self):
            raise IndexError(f"token {index} out of range for a metric cache of {len(self)}")
        if self.status[index] != PREPARED:
            return None
        a = self.arrays
        polygons, bounds = self._polygons
        where = self._span("map", index)
        chosen = np.asarray(a["map_polygon"][where])
        flags = np.asarray(a["map_flags"][where])
        lights = np.asarray(a["light_polygon"][self._span("light", index)])
        context = MapContext(
            polygons=polygons[chosen],
            bounds=bounds[chosen],
            is_lane=(flags & _LANE) > 0,
            is_drivable=(flags & _DRIVABLE) > 0,
            is_intersection=(flags & _INTERSECTION) > 0,
            on_route=(flags & _ROUTE) > 0,
            centerline=shapely.LineString(
                np.array(a["centerline"][self._span("centerline", index)])
            ),
            light_polygons=polygons[lights],
            light_bounds=bounds[lights],
        )
        objects = self._span("track", index)
        tracks = Tracks(
            ids=tuple(str(i) for i in a["track_ids"][objects]),
            **{f: np.array(a[f"track_{f}"][objects]) for f in _TRACK_FIELDS if f != "ids"},
        )
        history = np.array(a["history"][self._span("history", index)])
        rows = np.array(a["rows"][index])
        return PreparedToken(
            token=str(a["token"][index]),
            human_filter=bool(a["human_filter"][index]),
            human_poses=np.array(a["human_poses"][index]),
            context=context,
            tracks=tracks,
            red=np.array(a["red"][self._span("light", index)]),
            start=np.array(a["start"][index]),
            previous_start=(
                np.array(a["previous_start"][index]) if a["has_previous"][index] else None
            ),
            history=history if len(history) else None,
            reference_trajectory=np.array(a["reference_trajectory"][index]),
            reference_scores=np.array(a["reference_scores"][index]),
            reference_best=int(a["reference_best"][index]),
            reference_states=np.array(a["reference_states"][index]),
            rows=RowMetrics(**{f: rows[:, k] for k, f in enumerate(_ROW_FIELDS)}),
        )

    def score(
        self,
        indices: Sequence[int],
        plans: Sequence[np.ndarray],
        previous_plans: Sequence[np.ndarray | None],
        *,
        config: ScoringConfig = DEFAULT_CONFIG,
        batch_size: int = 32,
        progress: bool = False,
    ) -> list[TokenScore]:
        """Rows of tokens `indices` (none NO_SCENE) for their plans, equal to
        `score_tokens` on their scenes with the same `batch_size`: prepared tokens are
        scored against the cache (each chunk of `batch_size` tokens simulated together,
        as there), a token that could not be prepared comes back invalid (a malformed
        plan's reason first)."""
        indices = [int(i) for i in indices]
        if any(self.status[i] == NO_SCENE for i in indices):
            raise ValueError("tokens without a scene have no rows to score; leave them out")
        rows: list[TokenScore] = []
        chunks = range(0, len(indices), batch_size)
        for begin in tqdm(
            chunks, desc="EPDMS", disable=not progress or len(chunks) <= 1, leave=False
        ):
            block = range(begin, min(begin + batch_size, len(indices)))
            ready = [k for k in block if self.status[indices[k]] == PREPARED]
            scored = iter(
                score_tokens(
                    [None] * len(ready),
                    [plans[k] for k in ready],
                    previous_plans=[previous_plans[k] for k in ready],
                    prepared=[self.prepared(indices[k]) for k in ready],
                    config=config,
                    batch_size=max(len(ready), 1),
                    progress=False,
                )
                if ready
                else []
            )
            for k in block:
                if self.status[indices[k]] == PREPARED:
                    rows.append(next(scored))
                else:
                    rows.append(
                        _not_prepared_row(
                            str(self.arrays["token"][indices[k]]),
                            plans[k],
                            previous_plans[k],
                            self.not_prepared[indices[k]],
                            config,
                        )
                    )
        return rows


def _not_prepared_row(
    token: str, poses: Any, previous: Any, error: str, config: ScoringConfig
) -> TokenScore:
    """The invalid row `score_tokens` gives a token whose scene fails preparation: a
    malformed plan is named first, as it is checked first."""
    try:
        validate_poses("poses", poses, config.num_plan_poses)
        if previous is not None:
            validate_poses("previous_poses", previous, config.num_plan_poses)
    except ValueError as plan_error:
        error = str(plan_error)
    return TokenScore(token=token, valid=False, error=error)


def _read(directory: pathlib.Path, verify: str) -> MetricCache:
    """Open a cache folder: format, version, files present, sizes (and sha256 with
    verify="full"), shapes and dtypes."""
    manifest, arrays = read_array_folder(
        directory,
        kind=FORMAT,
        version=FORMAT_VERSION,
        verify=verify,
        what="metric cache",
        remedy="rebuild it with `python -m eval.metric_cache build --split SPLIT`",
    )
    return MetricCache(directory=directory, manifest=manifest, arrays=arrays)


def open_metric_cache(
    directory: str | os.PathLike,
    split_dir: str | os.PathLike,
    *,
    config: ScoringConfig = DEFAULT_CONFIG,
    verify: str = "full",
) -> MetricCache:
    """Open the metric cache in `directory` for the split in `split_dir` and `config`.

    verify: "full" (sizes and sha256 of every file; the verdict is cached by file stat, so
    only a first open reads every byte), "size" or "none". ValueError in one line naming
    the folder for a missing, unfinished, truncated or altered cache, and for one built for
    another split (its manifest's bytes) or another ScoringConfig: it is refused, never
    served.
    """
    check_verify(verify)
    directory = pathlib.Path(directory)
    cache = _read(directory, verify)
    key = cache_key(split_dir, config)
    stored = cache.manifest.get("key", {})
    rebuild = f"rebuild it with `python -m eval.metric_cache build --split {split_dir}`"
    for field, what in (
        (
            "reference_version",
            "an older scorer (reference version "
            f"{stored.get('reference_version')}, this code {REFERENCE_VERSION})",
        ),
        ("split_manifest_sha256", "another split (its manifest differs)"),
        ("scoring_config_sha256", "another ScoringConfig"),
    ):
        if stored.get(field) != key[field]:
            raise ValueError(f"metric cache {directory} was built for {what}; {rebuild}")
    return cache


def find_metric_cache(
    split_dir: str | os.PathLike,
    location: str | os.PathLike | None = None,
    *,
    build: bool = False,
    config: ScoringConfig = DEFAULT_CONFIG,
    workers: WorkerOptions = IN_PROCESS,
    verify: bool = True,
    progress: bool = False,
) -> tuple[MetricCache | None, str]:
    """The metric cache a scorer of the split in `split_dir` reads, and one line saying
    which (or why none).

    location: the cache folder (None: `default_location(split_dir)`). build: build it
    there first (rebuilt when stale, kept when current). Without `build`, a current cache
    there is opened; a missing, damaged or stale one gives (None, why), the caller then
    prepares in memory, unless `location` was given: then ValueError (one line).
    """
    given = location is not None
    place = pathlib.Path(location) if given else default_location(split_dir)
    check = "full" if verify else "size"
    if build:
        build_metric_cache(
            split_dir, place, config=config, workers=workers, verify=verify, progress=progress
        )
    try:
        cache = open_metric_cache(place, split_dir, config=config, verify=check)
    except ValueError as error:
        if given or build:
            raise
        if not place.exists():
            return None, f"prepared in memory (no metric cache at {place})"
        return None, f"prepared in memory (not reading {error})"
    return cache, f"metric cache {place}"


@functools.lru_cache(maxsize=4)
def _worker_cache(directory: str, mtime_ns: int) -> MetricCache:
    return _read(pathlib.Path(directory), "size")


def worker_cache(directory: str | os.PathLike) -> MetricCache:
    """The cache in `directory`, opened once per (worker) process for an unchanged
    manifest; sizes checked only (the driver verified the cache and its key)."""
    path = pathlib.Path(directory).absolute()
    return _worker_cache(str(path), (path / MANIFEST).stat().st_mtime_ns)


def score_tile(task: tuple[str, np.ndarray, list, list]) -> list[TokenScore]:
    """Worker task: the rows of tokens `indices` for their plans, read from the cache in
    `directory` (only the indices and plans travel to the worker)."""
    directory, indices, plans, previous = task
    return worker_cache(directory).score(indices, plans, previous)


# ------------------------------------------------------------------------------ CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m eval.metric_cache",
        description="Build a split's metric cache: PDM-Closed's reference, the human log and "
        "the map and objects each token's scoring reads, computed once.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser("build", help="prepare every token and write the cache")
    build.add_argument("--split", required=True, help="split directory")
    build.add_argument(
        "--out", default=None, help="cache folder (default: <split>.metric_cache beside the split)"
    )
    build.add_argument("--force", action="store_true", help="rebuild a cache that is current")
    build.add_argument(
        "--no-verify", action="store_true", help="skip the sha256 check of the split (sizes only)"
    )
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    add_worker_flags(build)
    args = parser.parse_args(argv)
    try:
        start = time.perf_counter()
        out = build_metric_cache(
            args.split,
            args.out,
            workers=options_from(args),
            verify=not args.no_verify,
            force=args.force,
            progress=not args.quiet,
        )
        cache = open_metric_cache(out, args.split)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    counts = cache.manifest["counts"]
    size = sum(entry["bytes"] for entry in cache.manifest["files"].values())
    print(
        f"metric cache {out}: {counts['tokens']} tokens ({counts['prepared']} prepared, "
        f"{counts['no_scene']} without a scene, {counts['not_prepared']} not prepared), "
        f"{counts['polygons']} polygons, {size / 1e6:.1f} MB, "
        f"{time.perf_counter() - start:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "FORMAT_VERSION",
    "REFERENCE_VERSION",
    "MetricCache",
    "build_metric_cache",
    "cache_key",
    "default_location",
    "find_metric_cache",
    "open_metric_cache",
    "opened_split",
    "prepare_tokens",
    "score_tile",
    "worker_cache",
]
