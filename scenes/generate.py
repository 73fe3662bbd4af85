"""Generating a split: simulate SUMO traffic on a network, draw the tokens from its log
with the split's seed, render their observations, write the folder (`scenes.split` holds
the layout and the reader). Seeded and resumable: the same network and `SplitConfig` give
byte-identical files, whatever the chunk size or the number of workers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import sys
from collections.abc import Sequence

import numpy as np
from tqdm import tqdm

from cluster import IN_PROCESS, WorkerOptions, map_tasks
from folders import MANIFEST, write_manifest, writer_lock
from memory_bank.numbers import check_number
from roads.navsim import FRAME_INTERVAL_S, FUTURE_POSES
from roads.networks import BERLIN, network_bytes, resolve_network
from roads.roadmap import RoadMap
from scenes.observation import ObservationConfig, pixel_grid, render_token
from scenes.split import (
    ARRAY_FILES,
    FORMAT,
    FORMAT_VERSION,
    NETWORK_FILE,
    RAGGED_ARRAYS,
    TOKEN_ARRAYS,
    array_fields,
    command_counts,
    open_split,
    token_row,
)
from scenes.tokens import (
    TokenConfig,
    box_on_road,
    driven_lanes,
    ego_state_series,
    make_token,
    perturbed_pose,
    token_window_valid,
)
from scenes.traffic import STOPPED_SPEED_MPS, TrafficConfig, TrafficLog, simulate
from scenes.world import world_raster

# Raised whenever the same config and network give other tokens, so that a split cut by an
# older generator is cut again instead of being reused: 2 made the logged rear axle the
# tractrix of the front bumper (and random trips take no U-turns); 3 keeps stage-2 starts on
# the road; 4 lets traffic flow (light programs that never cycle are replaced, demand is
# capped per lane-km, SUMO teleports vehicles stuck for 300 s); 5 drives the cars with
# SUMO's EIDM in ballistic steps and smooths the front bumper's path (`scenes.traffic`:
# the human log kept inside NAVSIM's comfort bounds), and draws egos where they drive
# (`SplitConfig.ego_sampling`). _SAME_BYTES_SINCE: the oldest generator whose splits of
# each kind (one-stage, two-stage) are byte-identical to this one's.
GENERATOR_VERSION = 5
_SAME_BYTES_SINCE = {False: 5, True: 5}
_CHUNK = 128


# How pieces of log are drawn into a split (SplitConfig.ego_sampling).
EGO_SAMPLING = ("moving", "uniform")


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """What one split holds.

    tokens: one-stage: number of tokens; two-stage: number of entries (stage-1 tokens).
    window_s: (start, end) simulation times allowed for t = 0 of stage-1 tokens; the first
      seconds are warm-up while the network fills. The simulation runs to end + horizon.
    run_frames: one-stage tokens come in runs of this many consecutive 2 Hz frames.
    stage2_per_group, lateral_m, heading_rad, speed_rel: two-stage perturbations, drawn
      uniformly in +-range (NAVSIM navhard perturbs the ego start likewise).
    vehicles_per_lane_km: demand cap of the traffic (`TrafficConfig`; None = no cap).
    ego_sampling: how pieces of log (one-stage runs, two-stage entries) are drawn.
      "uniform": every piece alike. "moving": a piece is drawn with probability
      proportional to the share of its 2 Hz frames, from its first token's t = 0 to its
      last token's t = 4 s, at which the ego moves (>= 0.5 m/s), without replacement;
      pieces whose ego never moves come last, only if the others do not fill the split
      (`sampling_weights`). NAVSIM's logs come from a car that drives; a SUMO car waits
      at every red light. The manifest's `sampling` holds the stopped share of all
      candidate tokens, i.e. what "uniform" would give.
    """

    split: str = "train"
    seed: int = 0
    tokens: int = 100
    two_stage: bool = False
    window_s: tuple[float, float] = (20.0, 140.0)
    insert_rate_per_s: float = 1.5
    vehicles_per_lane_km: float | None = TrafficConfig.vehicles_per_lane_km
    ego_sampling: str = "moving"
    run_frames: int = 8
    stage2_per_group: int = 4
    lateral_m: float = 1.0
    heading_rad: float = 0.15
    speed_rel: float = 0.2
    max_agents: int = 32
    agent_radius_m: float = 60.0
    observation: ObservationConfig = dataclasses.field(default_factory=ObservationConfig)

    def __post_init__(self) -> None:
        if not self.split or any(c in self.split for c in "/\\"):
            raise ValueError(f"split name {self.split!r} must be a plain non-empty name")
        if not isinstance(self.tokens, int) or self.tokens < 1:
            raise ValueError(f"a split needs tokens >= 1, got {self.tokens}")
        check_number("seed", self.seed, low=0, integer=True)
        start, end = self.window_s
        check_number("window_s start", start, low=1.5)
        check_number("window_s end", end)
        if not start < end:
            raise ValueError(f"window_s={self.window_s} must satisfy 1.5 <= start < end (s)")
        for name in ("run_frames", "stage2_per_group", "max_agents"):
            check_number(name, getattr(self, name), low=1, integer=True)
        check_number("insert_rate_per_s", self.insert_rate_per_s, low=0)
        if self.ego_sampling not in EGO_SAMPLING:
            raise ValueError(
                f"ego_sampling={self.ego_sampling!r} must be one of {list(EGO_SAMPLING)}"
            )
        for name in ("lateral_m", "heading_rad", "speed_rel", "agent_radius_m"):
            check_number(name, getattr(self, name), low=0)

    @property
    def token_config(self) -> TokenConfig:
        """Two-stage tokens keep 8 s of future (their stage-2 scenes start at 4 s)."""
        return TokenConfig(
            horizon_s=8.0 if self.two_stage else 4.0,
            agent_radius_m=self.agent_radius_m,
            max_agents=self.max_agents,
        )

    @property
    def traffic_config(self) -> TrafficConfig:
        extra = 4.0 + self.token_config.horizon_s if self.two_stage else self.token_config.horizon_s
        return TrafficConfig(
            duration_s=self.window_s[1] + extra + 1.0,
            insert_rate_per_s=self.insert_rate_per_s,
            vehicles_per_lane_km=self.vehicles_per_lane_km,
            seed=self.seed,
        )

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["window_s"] = list(self.window_s)
        out["observation"] = self.observation.to_json()
        return out

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class _Spec:
    vehicle: int
    t0: float
    prev: int  # index of the 0.5 s predecessor within the split, -1 if none
    stage: int
    group: int
    is_prev: bool
    perturbation: tuple[float, float, float]


def _frames(log: TrafficLog, config: SplitConfig, horizon_s: float) -> dict[int, np.ndarray]:
    """Per vehicle, the t0 (on the 2 Hz grid inside the window) with a full token window."""
    token = dataclasses.replace(config.token_config, horizon_s=horizon_s)
    grid = np.round(np.arange(config.window_s[0], config.window_s[1] + 1e-9, FRAME_INTERVAL_S), 6)
    out = {}
    for vehicle in range(len(log.vehicle_ids)):
        ok = [t for t in grid if token_window_valid(log, vehicle, float(t), token)]
        if ok:
            out[vehicle] = np.asarray(ok)
    return out


# Draws per stage-2 start before it falls back to the logged pose (speed change only).
_STAGE2_DRAWS = 50


def _stage2_perturbation(
    logged: list[np.ndarray],
    roadmap: RoadMap | None,
    config: SplitConfig,
    rng: np.random.Generator,
) -> tuple[float, float, float]:
    """(lateral m, heading rad, relative speed) of one stage-2 start, uniform in +-range,
    redrawn until the ego box at each `logged` pose (t0 + 3.5 s and t0 + 4 s) moved by it
    is on the drivable area: a start already off the road fails DAC whatever the planner
    does (a third of the draws did on Berlin). Without a roadmap every draw is kept."""
    for _ in range(_STAGE2_DRAWS):
        p = (
            float(rng.uniform(-config.lateral_m, config.lateral_m)),
            float(rng.uniform(-config.heading_rad, config.heading_rad)),
            float(rng.uniform(-config.speed_rel, config.speed_rel)),
        )
        if roadmap is None or all(
            box_on_road(roadmap, perturbed_pose(pose, p[0], p[1])) for pose in logged
        ):
            return p
    return (0.0, 0.0, p[2])


def moving_share(log: TrafficLog, vehicle: int, start_s: float, end_s: float) -> float:
    """Share of the 2 Hz frames from `start_s` to `end_s` (s, on the log's steps) at which
    the vehicle moves (speed >= STOPPED_SPEED_MPS)."""
    times = np.round(np.arange(start_s, end_s + 1e-9, FRAME_INTERVAL_S), 6)
    steps = [log.step_index(float(t)) for t in times]
    return float(np.mean(log.speed[steps, vehicle] >= STOPPED_SPEED_MPS))


def sampling_weights(
    log: TrafficLog, pieces: list[tuple[int, float, float]], sampling: str
) -> np.ndarray:
    """float64 [P] draw weight of each piece (vehicle, first t0, last t0) of log:
    1 each ("uniform"), or its ego's `moving_share` from the first t0 to 4 s after the
    last ("moving")."""
    if sampling == "uniform":
        return np.ones(len(pieces))
    horizon = FRAME_INTERVAL_S * FUTURE_POSES
    return np.array([moving_share(log, v, first, last + horizon) for v, first, last in pieces])


def draw_order(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """int64 [P] a random order of pieces: those of positive weight drawn one after the
    other with probability proportional to their weight (without replacement), then
    those of zero weight, shuffled. All weights equal -> `rng.permutation`."""
    weights = np.asarray(weights, dtype=np.float64)
    if len(weights) == 0 or np.all(weights == weights[0]):
        return rng.permutation(len(weights))
    positive = np.flatnonzero(weights > 0)
    zero = np.flatnonzero(weights <= 0)
    first = rng.choice(
        positive, size=len(positive), replace=False, p=weights[positive] / weights[positive].sum()
    )
    return np.concatenate([first, rng.permutation(zero)]).astype(np.int64)


def _pieces(log: TrafficLog, config: SplitConfig) -> list[tuple[int, np.ndarray]]:
    """Pieces of log a split is drawn from: one-stage runs of `run_frames` consecutive
    t0 of one vehicle; two-stage t0 that have a predecessor and a 4 s + 8 s future."""
    pieces = []
    if not config.two_stage:
        for vehicle, times in _frames(log, config, 4.0).items():
            breaks = np.flatnonzero(np.diff(times) > FRAME_INTERVAL_S + 1e-6) + 1
            for piece in np.split(times, breaks):
                for start in range(0, len(piece), config.run_frames):
                    pieces.append((vehicle, piece[start : start + config.run_frames]))
        return pieces
    horizon = config.token_config.horizon_s
    for vehicle, times in _frames(log, config, 4.0 + horizon).items():
        have = set(np.round(times, 6).tolist())
        pieces.extend(
            (vehicle, np.array([t])) for t in times if round(t - FRAME_INTERVAL_S, 6) in have
        )
    return pieces


def sampling_summary(log: TrafficLog, config: SplitConfig) -> dict:
    """Plain-JSON note of how the split was drawn: the sampling, the candidate tokens
    (every scored t0 of every piece) and the share of them whose ego is stopped at t = 0
    (the split's stopped share under "uniform" sampling, in expectation)."""
    speeds = [
        log.speed[log.step_index(float(t)), vehicle]
        for vehicle, times in _pieces(log, config)
        for t in times
    ]
    stopped = float(np.mean(np.asarray(speeds) < STOPPED_SPEED_MPS)) if speeds else 0.0
    return {
        "ego_sampling": config.ego_sampling,
        "candidate_tokens": len(speeds),
        "candidate_stopped_share": round(stopped, 4),
    }


def select_tokens(
    log: TrafficLog, config: SplitConfig, roadmap: RoadMap | None = None
) -> list[_Spec]:
    """The split's tokens, drawn from the log with `config.seed` (deterministic) and
    `config.ego_sampling`. Two-stage starts are drawn on the drivable area of `roadmap`
    (see `_stage2_perturbation`)."""
    rng = np.random.default_rng([config.seed, 7])
    specs: list[_Spec] = []
    pieces = _pieces(log, config)
    weights = sampling_weights(
        log, [(v, float(t[0]), float(t[-1])) for v, t in pieces], config.ego_sampling
    )
    order = draw_order(weights, rng)
    if not config.two_stage:
        for r in order:
            vehicle, times = pieces[r]
            for k, t0 in enumerate(times):
                if len(specs) == config.tokens:
                    return specs
                prev = len(specs) - 1 if k > 0 else -1
                specs.append(_Spec(vehicle, float(t0), prev, 1, -1, False, (0.0, 0.0, 0.0)))
        return specs
    for c in order[: config.tokens]:
        vehicle, (t0,) = pieces[c]
        t0 = float(t0)
        specs.append(_Spec(vehicle, t0 - FRAME_INTERVAL_S, -1, 1, -1, True, (0.0, 0.0, 0.0)))
        entry = len(specs)
        specs.append(_Spec(vehicle, t0, entry - 1, 1, -1, False, (0.0, 0.0, 0.0)))
        # The logged rear-axle poses of the stage-2 predecessor and token.
        logged = [log.pose[log.step_index(round(t0 + t, 6)), vehicle] for t in (3.5, 4.0)]
        for _ in range(config.stage2_per_group):
            p = _stage2_perturbation(logged, roadmap, config, rng)
            specs.append(_Spec(vehicle, t0 + 3.5, -1, 2, entry, True, p))
            specs.append(_Spec(vehicle, t0 + 4.0, len(specs) - 1, 2, entry, False, p))
    return specs


def _write_chunk(path: pathlib.Path, rows: list[dict[str, np.ndarray]]) -> None:
    arrays = {
        name: np.stack([row[name] for row in rows]).astype(TOKEN_ARRAYS[name])
        for name in TOKEN_ARRAYS
    }
    for name in RAGGED_ARRAYS:
        arrays[f"{name}_count"] = np.array([len(row[name]) for row in rows], dtype=np.int64)
        arrays[name] = np.concatenate([row[name] for row in rows]).astype(np.int64)
    temporary = path.with_suffix(".tmp.npz")
    with open(temporary, "wb") as handle:
        np.savez(handle, **arrays)
    os.replace(temporary, path)


def _iter_chunk(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def generate_split(
    network: str | os.PathLike,
    config: SplitConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    overwrite: bool = False,
    chunk_size: int = _CHUNK,
) -> pathlib.Path:
    """Simulate, cut and render one split into `out_dir` (layout: `scenes.split`).

    Resumable: finished chunks of tokens are kept under `out_dir/.partial/<key>/` and reused
    by a rerun; the key hashes everything that determines the bytes (the network's bytes,
    every `SplitConfig` field, the format and generator versions, `chunk_size`), and chunks
    under another key are discarded (said on stderr), so a resumed split never mixes two
    networks or configs. The manifest is written last, so a directory without one is never
    mistaken for a complete split; one process writes a folder at a time (`writer_lock`; a
    second gets ValueError). The same network and config give byte-identical files,
    whatever `chunk_size`. A finished split asked for again is verified (sha256, cached)
    and made again if damaged or cut by an older generator (`GENERATOR_VERSION`).
    ValueError for a bad network, zero tokens, an `out_dir` that is not a folder, or an
    existing split made with another config (pass overwrite=True to replace it).
    """
    path, name = resolve_network(network)
    out = pathlib.Path(out_dir)
    _check_target(path, config, out, overwrite=overwrite, chunk_size=chunk_size)
    with writer_lock(out):
        return _generate_locked(path, name, config, out, progress, overwrite, chunk_size)


def generate_splits(
    network: str | os.PathLike,
    splits: Sequence[tuple[SplitConfig, str | os.PathLike]],
    *,
    workers: WorkerOptions = IN_PROCESS,
    progress: bool = True,
    overwrite: bool = False,
    chunk_size: int = _CHUNK,
) -> list[pathlib.Path]:
    """Several splits of one network, each (config, out_dir) one `generate_split`: one SUMO
    simulation and its tokens, independent of the others. `workers`: run them as tasks on
    Ray workers (`cluster.map_tasks`; a split per task, so at most len(splits) at once);
    each split's files are those `generate_split` writes here, byte for byte. Every
    target is checked before the first simulation starts (as `generate_split` checks one,
    plus two splits into one folder). Returns the split folders, in the order given.
    """
    path, name = resolve_network(network)
    outs = [pathlib.Path(out_dir) for _, out_dir in splits]
    seen: dict[pathlib.Path, str] = {}
    for (config, _), out in zip(splits, outs, strict=True):
        where = out.resolve()
        if where in seen:
            raise ValueError(
                f"splits {seen[where]!r} and {config.split!r} are both to be written to {out}"
            )
        seen[where] = config.split
        _check_target(path, config, out, overwrite=overwrite, chunk_size=chunk_size)
    # A worker resolves "berlin" in its own installation; paths travel absolute, so that
    # they do not depend on a worker's current directory (the split records the same name).
    network_arg = name if str(network) == BERLIN else str(path.resolve())
    inner = progress and not workers.uses_ray
    tasks = [
        (network_arg, config, str(out.resolve()), inner, overwrite, chunk_size)
        for (config, _), out in zip(splits, outs, strict=True)
    ]
    # Here each split shows its own bars; on workers one bar counts the finished splits.
    outer = progress and workers.uses_ray
    for _ in map_tasks(_generate_task, tasks, options=workers, desc="splits", progress=outer):
        pass
    return outs


def _generate_task(task: tuple[str, SplitConfig, str, bool, bool, int]) -> str:
    """One split of `generate_splits` (a module-level function: Ray workers import it)."""
    network, config, out, progress, overwrite, chunk_size = task
    generate_split(
        network, config, out, progress=progress, overwrite=overwrite, chunk_size=chunk_size
    )
    return out


def _check_target(
    network_path: pathlib.Path,
    config: SplitConfig,
    out: pathlib.Path,
    *,
    overwrite: bool,
    chunk_size: int,
) -> None:
    """The checks that need no simulation: ValueError for a bad chunk size, an `out` that
    is a file, a symlink or a folder of other files, or that holds a current split of
    another config or network (without `overwrite`)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size} must be >= 1")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"split folder {out} is a file or a symlink; choose another --out")
    ours = {MANIFEST, f"{MANIFEST}.tmp", NETWORK_FILE, ".partial"}
    ours |= {f"{name}.npy" for name in ARRAY_FILES}
    foreign = sorted(p.name for p in out.iterdir() if p.name not in ours) if out.is_dir() else []
    if foreign:
        raise ValueError(
            f"{out} is a folder that is not a split (it holds {', '.join(foreign[:3])}); "
            "choose another --out: a split is only written into its own folder"
        )
    network_sha = hashlib.sha256(network_bytes(network_path)).hexdigest()
    if _existing(out, config, network_sha) == "other" and not overwrite:
        raise _other_split(out)


def _other_split(out: pathlib.Path) -> ValueError:
    held = json.loads((out / MANIFEST).read_text()).get("split")
    return ValueError(
        f"{out} already holds split {held!r} made with another config "
        "or network; pass overwrite=True (--overwrite) or choose another --out"
    )


def _existing(out: pathlib.Path, config: SplitConfig, network_sha: str) -> str:
    """What `out` holds: "none" (no manifest, or one of an older generator, made again
    whatever its config: configs of older generators lack the newer fields, so their
    digests always differ), "same" (a current split of this config and network) or
    "other" (a current split of another config or network)."""
    manifest_path = out / MANIFEST
    if not manifest_path.exists():
        return "none"
    try:
        existing = json.loads(manifest_path.read_text())
    except ValueError:
        existing = {}
    same_network = existing.get("files", {}).get(NETWORK_FILE, {}).get("sha256") == network_sha
    same_args = existing.get("config_digest") == config.digest() and same_network
    version = existing.get("generator_version", 1)
    if not _SAME_BYTES_SINCE[config.two_stage] <= version <= GENERATOR_VERSION:
        return "none"
    return "same" if same_args else "other"


def _generate_locked(path, name, config, out, progress, overwrite, chunk_size) -> pathlib.Path:
    network_sha = hashlib.sha256(network_bytes(path)).hexdigest()
    manifest_path = out / MANIFEST
    held = _existing(out, config, network_sha)
    if held == "same" and not overwrite:
        try:
            open_split(out, verify="full")
            return out
        except ValueError as error:
            print(f"{error}; generating split {config.split!r} again", file=sys.stderr)
    elif held == "other" and not overwrite:
        raise _other_split(out)
    key = {
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "network_sha256": network_sha,
        "config": config.to_json(),
        "chunk_size": chunk_size,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    partial = out / ".partial" / digest
    others = [p for p in (out / ".partial").glob("*") if p != partial]
    if others:
        chunks = sum(len(list(p.glob("chunk_*.npz"))) for p in others)
        print(
            f"{out}: discarded {chunks} unfinished chunk(s) of another network, config or "
            f"generator version; generating split {config.split!r} afresh",
            file=sys.stderr,
        )
        for other in others:
            if other.is_dir():
                shutil.rmtree(other)
            else:
                other.unlink()
    roadmap = RoadMap.from_sumo(path)
    log = simulate(path, config.traffic_config, progress=progress)
    specs = select_tokens(log, config, roadmap)
    if len(specs) == 0:
        raise ValueError(
            f"split {config.split!r} has zero tokens: no vehicle is logged over a full token "
            f"window inside window_s={config.window_s}; widen the window or raise the traffic"
        )
    expected = (
        config.tokens if not config.two_stage else config.tokens * (2 + 2 * config.stage2_per_group)
    )
    if len(specs) < expected:
        raise ValueError(
            f"split {config.split!r}: only {len(specs)} of {expected} tokens fit the log "
            f"(window_s={config.window_s}, insert_rate_per_s={config.insert_rate_per_s}); "
            "ask for fewer tokens, a longer window or more traffic"
        )
    if manifest_path.exists():
        manifest_path.unlink()
    partial.mkdir(parents=True, exist_ok=True)
    token_config = config.token_config
    world = world_raster(roadmap, config.observation.world_resolution_m)
    grid = pixel_grid(config.observation)
    agent_now = int(np.flatnonzero(np.abs(token_config.agent_times()) < 1e-9)[0])
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    count = -(-len(specs) // chunk_size)
    chunks = [partial / f"chunk_{i:05d}.npz" for i in range(count)]
    bar = tqdm(total=len(specs), desc=f"tokens {config.split}", unit="tok", disable=not progress)
    for c, chunk_path in enumerate(chunks):
        start = c * chunk_size
        batch = specs[start : start + chunk_size]
        if chunk_path.exists():
            bar.update(len(batch))
            continue
        rows = []
        for i, spec in enumerate(batch):
            if spec.vehicle not in cache:
                cache[spec.vehicle] = (
                    ego_state_series(log, spec.vehicle),
                    driven_lanes(log, roadmap, spec.vehicle),
                )
            states, lanes = cache[spec.vehicle]
            token = make_token(
                log,
                roadmap,
                spec.vehicle,
                spec.t0,
                token_config,
                states=states,
                lanes=lanes,
                perturbation=spec.perturbation,
                index=start + i,
            )
            observation = render_token(world, token, agent_now, config.observation, grid)
            rows.append(
                token_row(
                    token,
                    observation,
                    prev=spec.prev,
                    stage=spec.stage,
                    group=spec.group,
                    is_prev=spec.is_prev,
                )
            )
            bar.update(1)
        _write_chunk(chunk_path, rows)
    bar.close()
    _assemble(out, chunks, len(specs), config, path, name, roadmap, log, token_config)
    shutil.rmtree(out / ".partial", ignore_errors=True)
    return out


def _assemble(out, chunks, count, config, network_path, network_name, roadmap, log, token_config):
    first = _iter_chunk(chunks[0])
    memmaps = {
        name: np.lib.format.open_memmap(
            out / f"{name}.npy",
            mode="w+",
            dtype=TOKEN_ARRAYS[name],
            shape=(count, *first[name].shape[1:]),
        )
        for name in TOKEN_ARRAYS
    }
    ragged = {name: [] for name in RAGGED_ARRAYS}
    counts = {name: [] for name in RAGGED_ARRAYS}
    start = 0
    for chunk_path in chunks:
        data = _iter_chunk(chunk_path)
        n = len(data["ego_pose"])
        for name in TOKEN_ARRAYS:
            memmaps[name][start : start + n] = data[name]
        for name in RAGGED_ARRAYS:
            ragged[name].append(data[name])
            counts[name].append(data[f"{name}_count"])
        start += n
    for array in memmaps.values():
        array.flush()
    del memmaps
    for name, offsets_name in RAGGED_ARRAYS.items():
        offsets = np.concatenate([[0], np.cumsum(np.concatenate(counts[name]))]).astype(np.int64)
        np.save(out / f"{offsets_name}.npy", offsets, allow_pickle=False)
        np.save(
            out / f"{name}.npy", np.concatenate(ragged[name]).astype(np.int64), allow_pickle=False
        )
    (out / NETWORK_FILE).write_bytes(network_bytes(network_path))
    stage = np.load(out / "stage.npy", allow_pickle=False)
    is_prev = np.load(out / "is_prev.npy", allow_pickle=False)
    command = np.load(out / "command.npy", allow_pickle=False)
    obs = config.observation
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "split": config.split,
        "seed": config.seed,
        "two_stage": config.two_stage,
        "network": {
            "name": network_name,
            "file": NETWORK_FILE,
            "lane_graph_fingerprint": roadmap.graph.fingerprint,
        },
        "counts": {
            "tokens": int(count),
            "scored": int(np.sum(~is_prev & (stage == 1))),
            "stage1": int(np.sum(stage == 1)),
            "stage2": int(np.sum(stage == 2)),
            "groups": int(np.sum(~is_prev & (stage == 1))) if config.two_stage else 0,
            "vehicles_simulated": len(log.vehicle_ids),
            "commands": command_counts(command),
        },
        "sizes": {
            "observation": [obs.size, obs.size, 3],
            "observation_pixel_m": obs.pixel_m,
            "agents": token_config.max_agents,
            "agent_times_s": token_config.agent_times().tolist(),
            "ego_state_times_s": token_config.ego_times(log.step_s).tolist(),
            "light_links": len(roadmap.light_links),
        },
        "fields": array_fields(),
        "config": config.to_json(),
        "config_digest": config.digest(),
        "traffic": dataclasses.asdict(config.traffic_config),
        # Light programs replaced, demand cap, teleports and the share of stopped vehicles
        # over simulation time (every 10 s).
        "traffic_run": log.traffic_summary(),
        # How the tokens were drawn, and the stopped share of all candidates.
        "sampling": sampling_summary(log, config),
    }
    # Written last: a folder with a manifest is a complete split.
    write_manifest(out, manifest, [*(f"{name}.npy" for name in ARRAY_FILES), NETWORK_FILE])


__all__ = [
    "EGO_SAMPLING",
    "GENERATOR_VERSION",
    "SplitConfig",
    "draw_order",
    "generate_split",
    "generate_splits",
    "moving_share",
    "sampling_summary",
    "sampling_weights",
    "select_tokens",
]
