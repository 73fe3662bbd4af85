"""What a split holds, in a few numbers: stopped egos, commands, places (`scenes info`)."""

from __future__ import annotations

import numpy as np

from roads.navsim import COMMAND_NAMES
from scenes.split import Split
from scenes.traffic import STOPPED_SPEED_MPS

# Side of the square map cells that count distinct places (m).
PLACE_CELL_M = 10.0


def scored_tokens(split: Split) -> np.ndarray:
    """int64 [N]: the tokens a split's scores are reported on (stage 1, not only a
    predecessor; in one-stage splits every token)."""
    stage = np.asarray(split.arrays["stage"])
    is_prev = np.asarray(split.arrays["is_prev"], dtype=bool)
    return np.flatnonzero((stage == 1) & ~is_prev).astype(np.int64)


def split_statistics(split: Split) -> dict:
    """Plain-JSON statistics over the scored tokens of `split`.

    stopped_ego_share: share whose ego moves slower than STOPPED_SPEED_MPS (0.5 m/s) at
      t = 0. command_share: share per driving command. distinct_cells: distinct
      PLACE_CELL_M (10 m) map cells of the ego at t = 0; distinct_egos: distinct ego
      vehicles. traffic_stopped_share: the share of stopped vehicles over the whole
      simulation (all vehicles, from the manifest; None for splits made before generator
      4 logged it). ego_sampling, candidate_stopped_share: how the tokens were drawn
      (`SplitConfig.ego_sampling`) and the stopped share of every candidate token, what
      uniform sampling would give (from the manifest; None before generator 5).
    """
    chosen = scored_tokens(split)
    count = len(chosen)
    status = np.asarray(split.arrays["ego_status"])[chosen]
    speed = np.hypot(status[:, 0], status[:, 1])
    command = np.asarray(split.arrays["command"])[chosen]
    pose = np.asarray(split.arrays["ego_pose"])[chosen]
    cells = np.floor(pose[:, :2] / PLACE_CELL_M).astype(np.int64)
    egos = np.asarray(split.arrays["ego_id"])[chosen]
    run = split.manifest.get("traffic_run", {})
    sampling = split.manifest.get("sampling", {})
    return {
        "scored_tokens": int(count),
        "stopped_ego_share": round(float(np.mean(speed < STOPPED_SPEED_MPS)), 4) if count else 0.0,
        "command_share": {
            name: round(float(np.mean(command == i)), 4) if count else 0.0
            for i, name in enumerate(COMMAND_NAMES)
        },
        "distinct_cells": int(len(np.unique(cells, axis=0))) if count else 0,
        "distinct_egos": int(len(np.unique(egos))),
        "traffic_stopped_share": run.get("stopped_share"),
        "ego_sampling": sampling.get("ego_sampling"),
        "candidate_stopped_share": sampling.get("candidate_stopped_share"),
    }


__all__ = ["PLACE_CELL_M", "scored_tokens", "split_statistics"]
