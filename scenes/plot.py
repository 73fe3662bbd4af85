"""Bird's-eye view of a token (as the paper's Fig. 5): map, route, agents, priors, plans.

Drawn in the ego frame at t = 0 with x (forward) pointing up and y (left) pointing left,
metres. Matplotlib only (works with the Agg backend).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import shapely
from matplotlib.patches import Polygon as Patch

from roads.geometry import PACIFICA, box_corners, rear_axle_to_center, to_frame
from roads.navsim import COMMAND_NAMES
from roads.roadmap import RoadMap
from scenes.tokens import Token


def _plot_xy(local: np.ndarray) -> np.ndarray:
    """Ego-frame points [..., 2] -> plot coordinates (-y, x): forward is up."""
    return np.stack([-local[..., 1], local[..., 0]], axis=-1)


def _patch(ax, corners: np.ndarray, pose: np.ndarray, **style) -> None:
    """Add one map-frame polygon [k, 2] to the axes, in the ego frame of `pose`."""
    ax.add_patch(Patch(_plot_xy(to_frame(corners, pose)), closed=True, **style))


def _polygons(ax, geometries, pose, **style) -> None:
    for geometry in geometries:
        for part in getattr(geometry, "geoms", [geometry]):
            if part.is_empty or part.geom_type != "Polygon":
                continue
            _patch(ax, np.asarray(part.exterior.coords), pose, **style)


def bev(
    ax,
    roadmap: RoadMap,
    token: Token,
    priors: object | None = None,
    plans: Mapping[str, np.ndarray] | Sequence[np.ndarray] | np.ndarray | None = None,
    *,
    radius_m: float = 60.0,
    frame: int | None = None,
):
    """Draw one token on a matplotlib Axes.

    priors: anything with `positions` [N, 2] (ego frame, m) and `mask` [N] (e.g.
      `memory_bank` Priors); drawn as numbered dots. plans: one [8, 3] ego-frame trajectory,
      a list of them, or a dict name -> trajectory. frame: agent frame to draw (default t=0).
    Returns the Axes.
    """
    pose = np.asarray(token.ego_pose, dtype=np.float64)
    view = shapely.box(
        pose[0] - radius_m, pose[1] - radius_m, pose[0] + radius_m, pose[1] + radius_m
    )

    def near(polygons: np.ndarray) -> np.ndarray:
        if len(polygons) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(shapely.intersects(polygons, view))

    ax.set_facecolor("#e9efe6")
    _polygons(
        ax,
        roadmap.intersection_polygons[near(roadmap.intersection_polygons)],
        pose,
        facecolor="#c9c9c9",
        edgecolor="none",
        zorder=1,
    )
    lanes = near(roadmap.lane_polygons)
    _polygons(
        ax,
        roadmap.lane_polygons[lanes],
        pose,
        facecolor="#d6d6d6",
        edgecolor="#9a9a9a",
        linewidth=0.4,
        zorder=2,
    )
    route = np.intersect1d(lanes, np.asarray(token.route_lanes, dtype=np.int64))
    _polygons(
        ax,
        roadmap.lane_polygons[route],
        pose,
        facecolor="#bcd3f2",
        edgecolor="#7d9cc7",
        linewidth=0.4,
        zorder=3,
    )
    _polygons(
        ax,
        roadmap.crosswalk_polygons[near(roadmap.crosswalk_polygons)],
        pose,
        facecolor="none",
        edgecolor="#555555",
        hatch="////",
        linewidth=0.3,
        zorder=4,
    )
    _polygons(
        ax,
        roadmap.stop_line_polygons[near(roadmap.stop_line_polygons)],
        pose,
        facecolor="#ffffff",
        edgecolor="#333333",
        linewidth=0.3,
        zorder=4,
    )

    now = int(np.argmin(np.abs(token.agent_times))) if frame is None else int(frame)
    red = token.red_connectors(roadmap, now)
    _polygons(
        ax,
        roadmap.lane_polygons[np.intersect1d(red, lanes)],
        pose,
        facecolor="#e8483b",
        edgecolor="none",
        alpha=0.6,
        zorder=5,
    )

    valid = token.agent_valid[now]
    boxes = token.agent_boxes[now][valid].astype(np.float64)
    for corner in box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]):
        _patch(ax, corner, pose, facecolor="#3f6fd8", edgecolor="#1d3a80", linewidth=0.6, zorder=6)
    centre = rear_axle_to_center(pose[:2], pose[2])
    ego = box_corners(centre, pose[2], PACIFICA.length, PACIFICA.width)
    _patch(ax, ego, pose, facecolor="#2ca25f", edgecolor="#105a30", linewidth=0.8, zorder=7)
    human = np.concatenate([np.zeros((1, 3)), np.asarray(token.future, dtype=np.float64)])
    ax.plot(
        *_plot_xy(human[:, :2]).T, "--", color="#105a30", linewidth=1.2, label="human log", zorder=8
    )

    if priors is not None:
        positions = np.asarray(priors.positions, dtype=np.float64)
        mask = np.asarray(priors.mask, dtype=bool)
        shown = _plot_xy(positions[mask])
        ax.scatter(
            shown[:, 0],
            shown[:, 1],
            s=14,
            color="#f28e2b",
            edgecolor="#7a3d00",
            linewidth=0.5,
            label="priors",
            zorder=9,
        )
    if plans is not None:
        if isinstance(plans, Mapping):
            items = list(plans.items())
        elif isinstance(plans, np.ndarray) and plans.ndim == 2:
            items = [("plan", plans)]
        else:
            items = [(f"plan {k}", p) for k, p in enumerate(plans)]
        for name, plan in items:
            path = np.concatenate([np.zeros((1, 2)), np.asarray(plan, dtype=np.float64)[:, :2]])
            ax.plot(*_plot_xy(path).T, "-o", markersize=2.5, linewidth=1.4, label=name, zorder=10)

    ax.set_title(
        f"token {token.index}  command: {COMMAND_NAMES[token.command]}  stage {token.stage}",
        fontsize=9,
    )
    ax.set_xlim(-radius_m, radius_m)
    ax.set_ylim(-radius_m * 0.4, radius_m * 1.6)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, left is left)")
    ax.set_ylabel("x (m, forward)")
    ax.legend(loc="lower right", fontsize=7)
    return ax


__all__ = ["bev"]
