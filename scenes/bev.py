"""Ground-truth BEV semantics: the target of the planner's auxiliary perception head.

TransFuser / latent TransFuser train a BEV semantic-segmentation head beside the planning
head (navsim `transfuser_model.py`, `_bev_semantic_head`; classes road, walkways,
centerlines, static objects, vehicles, pedestrians; loss weight equal to the trajectory's):
it is what forces the encoder to encode the scene rather than let the decoder drive from
the ego status. Ours is rendered from what the scorer knows about a token (the map, the
agents' boxes and the light states at t = 0), on an ego-aligned grid like the onboard
raster's (x forward = up, y left = left), with no range limit and no occlusion: a label
says what is there, not what the sensor sees.

Classes (`BEV_CLASSES`): offroad, road, marking (lane markings, stop lines, crosswalks),
vehicle, stop light (red, red-yellow, yellow: the connector's first metres), go light
(green). Vehicles are drawn over lights, lights over the surface.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from memory_bank.numbers import check_number
from roads.geometry import boxes_to_frame
from scenes.observation import ObservationConfig, ground_under, paint_lights, pixel_grid
from scenes.world import CROSSWALK, MARKING, ROAD, STOP_LINE, WorldRaster

BEV_CLASSES = ("offroad", "road", "marking", "vehicle", "stop_light", "go_light")
OFFROAD_CLASS, ROAD_CLASS, MARKING_CLASS, VEHICLE_CLASS, STOP_CLASS, GO_CLASS = range(6)
# World raster class -> BEV class.
_SURFACE_TO_BEV = np.zeros(256, dtype=np.uint8)
_SURFACE_TO_BEV[ROAD] = ROAD_CLASS
_SURFACE_TO_BEV[[CROSSWALK, MARKING, STOP_LINE]] = MARKING_CLASS
# SUMO link states (`scenes.observation.LIGHT_COLOURS`): must stop / may go.
STOP_STATES = tuple(ord(c) for c in "ruyY")
GO_STATES = tuple(ord(c) for c in "gGs")
LIGHT_LABELS = {**{s: STOP_CLASS for s in STOP_STATES}, **{s: GO_CLASS for s in GO_STATES}}


@dataclasses.dataclass(frozen=True)
class BevConfig:
    """The label grid: `size` x `size` cells over `range_m` ahead of a point `offset_m`
    ahead of the rear axle and `range_m / 2` to each side, the onboard raster's footprint
    (`scenes.observation.ObservationConfig` with the same three numbers gives the same
    cell centres). Default: 32 cells of 1 m over the default raster's 32 m."""

    size: int = 32
    range_m: float = 32.0
    offset_m: float = 1.5

    def __post_init__(self) -> None:
        check_number("bev size", self.size, low=2, integer=True)
        check_number("bev range_m", self.range_m, low=0, low_open=True)
        check_number("bev offset_m", self.offset_m)

    def grid(self) -> np.ndarray:
        """float64 [S, S, 2] ego-frame (rear axle) cell centres; row 0 = far, column 0 =
        left (the raster's layout)."""
        return pixel_grid(
            ObservationConfig(size=self.size, range_m=self.range_m, sensor_offset_m=self.offset_m)
        )


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """bool [P]: point [P, 2] lies inside (or on the edge of) any box [B, 5] (centre x, y,
    yaw, length, width; same frame as the points)."""
    points = np.asarray(points, dtype=np.float64)
    inside = np.zeros(len(points), dtype=bool)
    for x, y, yaw, length, width in np.asarray(boxes, dtype=np.float64):
        dx, dy = points[:, 0] - x, points[:, 1] - y
        c, s = np.cos(yaw), np.sin(yaw)
        inside |= (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)
    return inside


def render_bev(
    world: WorldRaster,
    pose: np.ndarray,
    agent_boxes: np.ndarray,
    light_states: np.ndarray | None,
    config: BevConfig,
    grid: np.ndarray | None = None,
) -> np.ndarray:
    """The label map of one token: uint8 [S, S] indices into `BEV_CLASSES`.

    pose: [3] ego rear-axle x, y (m), yaw (rad), map frame. agent_boxes: [A, 5] map-frame
    boxes present now. light_states: uint8 [K] link states (`RoadMap.light_links` order)
    or None. grid: `config.grid()`, passed to reuse it across tokens.
    """
    grid = config.grid() if grid is None else grid
    local, world_xy, surface = ground_under(world, pose, grid)
    labels = _SURFACE_TO_BEV[surface]
    if light_states is not None:
        paint_lights(
            world,
            world_xy,
            surface,
            labels,
            light_states,
            pose,
            config.range_m * 1.5 + abs(config.offset_m) + 5.0,
            LIGHT_LABELS,
        )
    if len(agent_boxes):
        labels[points_in_boxes(local, boxes_to_frame(agent_boxes, pose))] = VEHICLE_CLASS
    return labels.reshape(grid.shape[:2])


__all__ = ["BEV_CLASSES", "BevConfig", "points_in_boxes", "render_bev"]
