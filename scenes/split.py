"""Splits on disk: the layout, and memory-mapped reading (`open_split`). Generation is
`scenes.generate`.

Layout of a split directory (T tokens, F agent/light frames at 2 Hz, A agent slots,
H ego states at 0.1 s, K light links of the map, Ti observation size):

  manifest.json           format version, split, seed, network, counts, sizes, config,
                          sha256 / shape / dtype of every file; written last
  network.net.xml         copy of the SUMO network (the split is self-contained)
  observation.npy         uint8   [T, Ti, Ti, 3]  nominal onboard raster (no corruption)
  ego_pose.npy            float64 [T, 3]      map-frame rear-axle x, y (m), yaw (rad), t = 0
  ego_status.npy          float32 [T, 8]      ego-frame vx, vy, ax, ay, command one-hot
  command.npy             int8    [T]         0 left, 1 forward, 2 right, 3 unknown
  future.npy              float32 [T, 8, 3]   logged poses 0.5..4.0 s, t = 0 rear-axle frame
  prev_index.npy          int64   [T]         token 0.5 s earlier in this split, -1 if none
  stage.npy               int8    [T]         1 original, 2 perturbed start (two-stage)
  group.npy               int64   [T]         stage-2: index of its stage-1 token; else -1
  is_prev.npy             bool    [T]         kept only as another token's 0.5 s predecessor
  perturbation.npy        float32 [T, 3]      stage-2 start offset: lateral m, heading rad,
                                              relative speed
  time_s.npy              float64 [T]         simulation time of t = 0
  ego_id.npy              int64   [T]         ego vehicle (column of the traffic log)
  ego_states.npy          float64 [T, H, 8]   x, y, yaw, vx, vy, ax, ay, yaw_rate (map frame
                                              poses, ego-frame rates), t = -1.5..horizon
  agent_ids.npy           int64   [T, A]      -1 = empty slot
  agent_boxes.npy         float32 [T, F, A, 5] centre x, y, yaw, length, width (map frame)
  agent_velocity.npy      float32 [T, F, A, 2] map-frame vx, vy
  agent_valid.npy         bool    [T, F, A]
  light_state.npy         uint8   [T, F, K]   SUMO link state chars, RoadMap.light_links order
  route_lane_offsets.npy  int64   [T + 1]     CSR into route_lanes.npy (lane indices)
  route_lanes.npy         int64   [sum]
  route_roadblock_offsets.npy, route_roadblocks.npy   the same for roadblock indices
Times of the ego_states rows and agent frames are in the manifest (`sizes`).

Two-stage splits (navhard-like): each entry is a stage-1 token t0 (is_prev False), its
predecessor t0 - 0.5 s (is_prev True), and `stage2_per_group` stage-2 tokens at t0 + 4 s
(group = t0's index) each with its own predecessor at t0 + 3.5 s (is_prev True, same
perturbation). Scored entries: stage == 1 and not is_prev. In one-stage splits every token
is scored; tokens come in runs of consecutive 2 Hz frames of one ego (the first of a run has
prev_index -1).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import os
import pathlib
from collections.abc import Iterator

import numpy as np

from folders import MANIFEST, manifest_sha256, read_array_folder
from roads.navsim import COMMAND_NAMES
from roads.roadmap import RoadMap
from scenes.tokens import AGENT_BOX_FIELDS, EGO_STATE_FIELDS, Token

FORMAT = "prioreye-scenes-split"
FORMAT_VERSION = 1
NETWORK_FILE = "network.net.xml"
# What every error opening a split ends with: generation resumes an unfinished split and
# makes a damaged or outdated one again.
REMEDY = (
    "rerun the command that made the split (`python -m scenes generate` with the same "
    "arguments resumes or regenerates it)"
)
# Per-token arrays: name -> dtype (shapes follow from the configs).
TOKEN_ARRAYS = {
    "observation": np.uint8,
    "ego_pose": np.float64,
    "ego_status": np.float32,
    "command": np.int8,
    "future": np.float32,
    "prev_index": np.int64,
    "stage": np.int8,
    "group": np.int64,
    "is_prev": np.bool_,
    "perturbation": np.float32,
    "time_s": np.float64,
    "ego_id": np.int64,
    "ego_states": np.float64,
    "agent_ids": np.int64,
    "agent_boxes": np.float32,
    "agent_velocity": np.float32,
    "agent_valid": np.bool_,
    "light_state": np.uint8,
}
# Ragged per-token arrays (int64 indices): name -> the stem of its CSR offsets [T + 1].
RAGGED_ARRAYS = {"route_lanes": "route_lane_offsets", "route_roadblocks": "route_roadblock_offsets"}
# Every array file of a split (stems), in manifest order.
ARRAY_FILES = (
    *TOKEN_ARRAYS,
    "route_lane_offsets",
    "route_lanes",
    "route_roadblock_offsets",
    "route_roadblocks",
)


def array_fields() -> dict[str, list[str]]:
    """The manifest's names of the columns of the split's arrays."""
    return {
        "ego_states": list(EGO_STATE_FIELDS),
        "agent_boxes": list(AGENT_BOX_FIELDS),
        "ego_status": ["vx", "vy", "ax", "ay", *COMMAND_NAMES],
        "command": list(COMMAND_NAMES),
    }


def token_row(
    token: Token, observation: np.ndarray, *, prev: int, stage: int, group: int, is_prev: bool
) -> dict[str, object]:
    """One token's entry in each of the split's arrays (`TOKEN_ARRAYS` and `RAGGED_ARRAYS`
    names), before the writer stacks them and casts them to their dtypes. prev: index of the
    0.5 s predecessor in the split (-1 if none); stage, group, is_prev as in the manifest's
    two-stage layout."""
    return {
        "observation": observation,
        "ego_pose": token.ego_pose,
        "ego_status": token.ego_status,
        "command": token.command,
        "future": token.future,
        "prev_index": prev,
        "stage": stage,
        "group": group,
        "is_prev": is_prev,
        "perturbation": token.perturbation,
        "time_s": token.time_s,
        "ego_id": token.ego_id,
        "ego_states": token.ego_states,
        "agent_ids": token.agent_ids,
        "agent_boxes": token.agent_boxes,
        "agent_velocity": token.agent_velocity,
        "agent_valid": token.agent_valid,
        "light_state": token.light_states,
        "route_lanes": token.route_lanes,
        "route_roadblocks": token.route_roadblocks,
    }


def command_counts(command: np.ndarray) -> dict[str, int]:
    """Tokens per driving command (command: int [T], indices into COMMAND_NAMES)."""
    return {name: int(np.sum(command == i)) for i, name in enumerate(COMMAND_NAMES)}


@dataclasses.dataclass(frozen=True)
class TwoStageEntry:
    """Token indices of one two-stage entry (EPDMS.md section 4): the original token, its
    predecessor 0.5 s earlier, its stage-2 tokens (t = 4 s, perturbed) and, in the same
    order, each stage-2 token's predecessor (t = 3.5 s, same perturbation)."""

    original: int
    previous: int
    stage2: tuple[int, ...]
    stage2_previous: tuple[int, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class Split:
    """A split opened from disk. `arrays` maps a name (file stem) to a read-only memmap."""

    directory: pathlib.Path
    manifest: dict
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.manifest["counts"]["tokens"])

    def __iter__(self) -> Iterator[Token]:
        return (self.token(i) for i in range(len(self)))

    @functools.cached_property
    def agent_times(self) -> np.ndarray:
        return np.asarray(self.manifest["sizes"]["agent_times_s"], dtype=np.float64)

    @functools.cached_property
    def ego_times(self) -> np.ndarray:
        return np.asarray(self.manifest["sizes"]["ego_state_times_s"], dtype=np.float64)

    def token(self, index: int) -> Token:
        """The token at `index` (copies out of the memmaps); IndexError if out of range."""
        if not 0 <= index < len(self):
            raise IndexError(f"token {index} out of range for split of {len(self)} tokens")
        a = self.arrays

        def ragged(name: str) -> np.ndarray:
            offsets = a[RAGGED_ARRAYS[name]]
            return np.array(a[name][offsets[index] : offsets[index + 1]])

        return Token(
            index=index,
            ego_pose=np.array(a["ego_pose"][index]),
            ego_status=np.array(a["ego_status"][index]),
            command=int(a["command"][index]),
            future=np.array(a["future"][index]),
            ego_times=self.ego_times,
            ego_states=np.array(a["ego_states"][index]),
            agent_times=self.agent_times,
            agent_ids=np.array(a["agent_ids"][index]),
            agent_boxes=np.array(a["agent_boxes"][index]),
            agent_velocity=np.array(a["agent_velocity"][index]),
            agent_valid=np.array(a["agent_valid"][index]),
            light_states=np.array(a["light_state"][index]),
            route_lanes=ragged("route_lanes"),
            route_roadblocks=ragged("route_roadblocks"),
            prev_index=int(a["prev_index"][index]),
            stage=int(a["stage"][index]),
            group=int(a["group"][index]),
            is_prev=bool(a["is_prev"][index]),
            perturbation=np.array(a["perturbation"][index]),
            time_s=float(a["time_s"][index]),
            ego_id=int(a["ego_id"][index]),
        )

    def entries(self) -> list[TwoStageEntry]:
        """The two-stage entries, in token order; ValueError for a one-stage split."""
        if not self.manifest.get("two_stage"):
            raise ValueError(f"{self.directory} is a one-stage split; it has no two-stage entries")
        stage, group = self.arrays["stage"], self.arrays["group"]
        is_prev, prev = self.arrays["is_prev"], self.arrays["prev_index"]
        out = []
        for original in np.flatnonzero((stage == 1) & ~is_prev):
            members = np.flatnonzero((group == original) & ~is_prev)
            out.append(
                TwoStageEntry(
                    original=int(original),
                    previous=int(prev[original]),
                    stage2=tuple(int(m) for m in members),
                    stage2_previous=tuple(int(prev[m]) for m in members),
                )
            )
        return out

    @functools.lru_cache(maxsize=1)  # noqa: B019 - one road map per open split is the point
    def roadmap(self) -> RoadMap:
        """The split's road map (from its copy of the network), checked against the manifest.

        A split whose map is not a SUMO network (e.g. a nuPlan GeoPackage imported by
        ``interop``) names its reader in the manifest: ``network.reader`` =
        ``"package.module:function"``, called with the path of ``network.file``.
        """
        network = self.manifest["network"]
        if network.get("reader"):
            module, _, function = network["reader"].partition(":")
            read = getattr(importlib.import_module(module), function)
            roadmap = read(self.directory / network["file"])
        else:
            roadmap = RoadMap.from_sumo(self.directory / NETWORK_FILE)
        expected = self.manifest["network"]["lane_graph_fingerprint"]
        if roadmap.graph.fingerprint != expected:
            raise ValueError(
                f"{self.directory / NETWORK_FILE} does not match the manifest's lane graph "
                f"(fingerprint differs); {REMEDY}"
            )
        return roadmap


def split_key(directory: str | os.PathLike) -> str:
    """What a result computed on the split in `directory` depends on: 16 hex digits of the
    sha256 of its manifest (config, generator version and every file's sha256).
    ValueError for a folder without a manifest."""
    digest = manifest_sha256(directory)
    if digest is None:
        raise ValueError(f"{directory} has no {MANIFEST}: not a split")
    return digest[:16]


def open_split(directory: str | os.PathLike, *, verify: str = "full") -> Split:
    """Open a split directory memory-mapped.

    verify: "full" (every file present with the recorded size and sha256; default: the
    verdict is cached by file size, mtime, ctime and inode, so only the first open of an
    unchanged split reads every byte), "size" (sizes only: `--no-verify`) or "none".
    ValueError naming the file for a missing manifest (incomplete generation), an unknown
    format version, or a missing / truncated / altered file.
    """
    directory = pathlib.Path(directory)
    manifest, arrays = read_array_folder(
        directory,
        kind=FORMAT,
        version=FORMAT_VERSION,
        verify=verify,
        what="split",
        remedy=REMEDY,
    )
    return Split(directory=directory, manifest=manifest, arrays=arrays)


__all__ = [
    "ARRAY_FILES",
    "FORMAT",
    "FORMAT_VERSION",
    "NETWORK_FILE",
    "RAGGED_ARRAYS",
    "TOKEN_ARRAYS",
    "Split",
    "TwoStageEntry",
    "array_fields",
    "command_counts",
    "open_split",
    "split_key",
    "token_row",
]
