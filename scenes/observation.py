"""The onboard observation: an ego-centric raster limited to sensor range and line of sight.

A top-down, ego-aligned image (x forward = up, y left = left) around a roof sensor
`sensor_offset_m` ahead of the rear axle: road surface, lane markings, stop lines,
crosswalks, traffic-light states at the start of signalised connectors and other vehicles.
Everything farther than `range_m` from the sensor, or hidden behind a vehicle as seen from
the sensor (ray casting against the vehicles' boxes), is black: the planner only sees what
a real sensor would.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from memory_bank.numbers import check_number
from roads.geometry import boxes_to_frame, from_frame
from scenes.tokens import Token
from scenes.world import CROSSWALK, MARKING, OFFROAD, WorldRaster

# Colours (RGB, uint8) of surface classes, indexed by class id.
SURFACE_COLOURS = np.array(
    [
        [34, 52, 34],  # offroad
        [96, 96, 96],  # road
        [170, 170, 170],  # crosswalk (striped in `_colourise`)
        [235, 235, 235],  # lane marking
        [255, 255, 255],  # stop line
    ],
    dtype=np.uint8,
)
VEHICLE_COLOUR = np.array([40, 90, 230], dtype=np.uint8)
# With `ObservationConfig.vehicle_speed`, a vehicle's red channel rises from
# VEHICLE_COLOUR's (at rest) to 255 at this speed and above (m/s).
FULL_SPEED_COLOUR_MPS = 20.0
UNSEEN_COLOUR = np.array([0, 0, 0], dtype=np.uint8)
LIGHT_COLOURS = {
    ord("r"): (230, 30, 30),
    ord("u"): (230, 140, 30),  # red-yellow
    ord("y"): (240, 210, 30),
    ord("Y"): (240, 210, 30),
    ord("g"): (30, 200, 70),
    ord("G"): (30, 200, 70),
    ord("s"): (30, 200, 70),  # green after stop (right on red)
}


@dataclasses.dataclass(frozen=True)
class ObservationConfig:
    """Size and reach of the onboard raster.

    size: H = W pixels; range_m: sensor range (m) and the forward extent of the image; the
    image spans range_m ahead of the sensor and range_m / 2 to each side, so a pixel is
    range_m / size metres. The priors reach 100 m, three times past this default.
    vehicle_speed: draw each vehicle in a colour that says its speed (red channel from
    VEHICLE_COLOUR's at rest to 255 at FULL_SPEED_COLOUR_MPS), as a tracker or a radar
    would give it; off (the default), every vehicle has one colour and a single frame
    carries no motion.
    """

    size: int = 64
    range_m: float = 32.0
    sensor_offset_m: float = 1.5
    world_resolution_m: float = 0.25
    vehicle_speed: bool = False

    def __post_init__(self) -> None:
        check_number("observation size", self.size, low=8, integer=True)
        check_number("observation range_m", self.range_m, low=0, low_open=True)
        check_number("observation sensor_offset_m", self.sensor_offset_m)
        check_number(
            "observation world_resolution_m", self.world_resolution_m, low=0, low_open=True
        )
        if not isinstance(self.vehicle_speed, bool):
            raise ValueError(
                f"observation vehicle_speed must be a bool, got {self.vehicle_speed!r}"
            )

    def to_json(self) -> dict:
        """The config as JSON; `vehicle_speed` only when on, so configs written before it
        existed keep their digests."""
        out = dataclasses.asdict(self)
        if not self.vehicle_speed:
            del out["vehicle_speed"]
        return out

    @property
    def pixel_m(self) -> float:
        """Metres per pixel."""
        return self.range_m / self.size


def pixel_grid(config: ObservationConfig) -> np.ndarray:
    """float64 [H, W, 2] ego-frame (rear axle) coordinates of pixel centres; row 0 = far."""
    n, p = config.size, config.pixel_m
    forward = (n - np.arange(n) - 0.5) * p + config.sensor_offset_m
    lateral = (n / 2 - np.arange(n) - 0.5) * p
    return np.stack(np.meshgrid(forward, lateral, indexing="ij"), axis=-1)


def first_hits(
    sensor: np.ndarray, points: np.ndarray, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray casting from `sensor` [2] to each point [P, 2] against oriented boxes [B, 5].

    boxes: centre x, y, yaw, length, width (same frame as the points). Returns
    (hit int64 [P]: index of the first box the segment sensor -> point enters, -1 if none;
    inside bool [P]: the point lies in that box). Slab method in each box's frame.
    """
    if len(boxes) == 0:
        return np.full(len(points), -1, dtype=np.int64), np.zeros(len(points), dtype=bool)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    half = np.stack([boxes[:, 3], boxes[:, 4]], axis=-1) / 2.0  # [B, 2]

    def local(xy: np.ndarray) -> np.ndarray:
        dx = xy[..., 0, None] - boxes[:, 0]
        dy = xy[..., 1, None] - boxes[:, 1]
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)

    origin = local(sensor)  # [B, 2]
    target = local(points)  # [P, B, 2]
    direction = target - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / direction
        t1 = (-half - origin) * inv
        t2 = (half - origin) * inv
    t1 = np.where(np.abs(direction) < 1e-12, np.where(np.abs(origin) <= half, -np.inf, np.inf), t1)
    t2 = np.where(np.abs(direction) < 1e-12, np.where(np.abs(origin) <= half, np.inf, -np.inf), t2)
    t_enter = np.minimum(t1, t2).max(axis=-1)
    t_exit = np.maximum(t1, t2).min(axis=-1)
    hit = (t_enter <= t_exit) & (t_exit >= 0.0) & (t_enter <= 1.0)
    t_enter = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
    first = np.argmin(t_enter, axis=1)
    any_hit = np.isfinite(t_enter[np.arange(len(points)), first])
    inside_box = (np.abs(target) <= half).all(axis=-1)
    inside = any_hit & inside_box[np.arange(len(points)), first]
    return np.where(any_hit, first, -1).astype(np.int64), inside


def colourise(classes: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] colours of surface classes [...] at map points xy [..., 2] (zebra
    stripes on crosswalks come from the map coordinates, so they are fixed to the world)."""
    rgb = SURFACE_COLOURS[classes]
    stripes = (classes == CROSSWALK) & ((np.floor((xy[..., 0] + xy[..., 1]) / 0.7) % 2) == 0)
    rgb[stripes] = SURFACE_COLOURS[MARKING]
    return rgb


def paint_lights(
    world: WorldRaster,
    world_xy: np.ndarray,
    classes: np.ndarray,
    rgb: np.ndarray,
    light_states: np.ndarray,
    pose: np.ndarray,
    reach: float,
    colours: dict = LIGHT_COLOURS,
) -> None:
    """Colour, in place, the road points of `world_xy` [P, 2] (surface `classes` [P],
    colours `rgb` [P, 3]) that lie on a signalised connector's first metres with the state
    of its light (`colours`: state -> value, default `LIGHT_COLOURS`; states without one
    are left alone; `scenes.bev` passes class labels for a label array `rgb` [P]). Only
    lights within `reach` metres (a square) of `pose` are looked at."""
    if not len(world.light_patches):
        return
    view = shapely.box(pose[0] - reach, pose[1] - reach, pose[0] + reach, pose[1] + reach)
    for k in world.light_tree.query(view):
        colour = colours.get(int(light_states[k]))
        if colour is None:
            continue
        inside = shapely.contains_xy(world.light_patches[k], world_xy[:, 0], world_xy[:, 1])
        rgb[inside & (classes != OFFROAD)] = colour


def ground_under(
    world: WorldRaster, pose: np.ndarray, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What lies under an ego-frame grid [..., 2] (m) at `pose` [3] (map frame): the grid's
    points float64 [P, 2] (ego frame), the same points in the map frame [P, 2] and the
    world's surface class under each, uint8 [P]."""
    local = np.asarray(grid, dtype=np.float64).reshape(-1, 2)
    world_xy = from_frame(local, np.asarray(pose, dtype=np.float64))
    return local, world_xy, world.lookup(world_xy)


def render_observation(
    world: WorldRaster,
    pose: np.ndarray,
    agent_boxes: np.ndarray,
    light_states: np.ndarray | None,
    config: ObservationConfig,
    grid: np.ndarray | None = None,
    agent_velocity: np.ndarray | None = None,
) -> np.ndarray:
    """Render one onboard raster.

    pose: [3] ego rear-axle x, y (m), yaw (rad), map frame. agent_boxes: [A, 5] map-frame
    boxes present now (centre x, y, yaw, length, width). light_states: uint8 [K] link states
    (`RoadMap.light_links` order) or None for no lights. agent_velocity: [A, 2] map-frame
    velocities (m/s) of the boxes, needed when `config.vehicle_speed`. Returns uint8
    [H, W, 3].
    """
    if config.vehicle_speed:
        if agent_velocity is None or len(agent_velocity) != len(agent_boxes):
            raise ValueError(
                "an observation with vehicle_speed needs agent_velocity [A, 2] beside the "
                f"{len(agent_boxes)} agent boxes"
            )
        speed = np.hypot(*np.asarray(agent_velocity, np.float64).T[:2])
    grid = pixel_grid(config) if grid is None else grid
    shape = grid.shape[:2]
    local, world_xy, classes = ground_under(world, pose, grid)
    rgb = colourise(classes, world_xy)

    if light_states is not None:
        paint_lights(
            world,
            world_xy,
            classes,
            rgb,
            light_states,
            pose,
            config.range_m + config.sensor_offset_m + 5.0,
        )

    sensor = np.array([config.sensor_offset_m, 0.0])
    if len(agent_boxes):
        local_boxes = boxes_to_frame(agent_boxes, pose)
        # Boxes wholly out of sensor range can neither be seen nor hide anything seen.
        reach = config.range_m + 0.5 * np.hypot(local_boxes[:, 3], local_boxes[:, 4])
        near = np.linalg.norm(local_boxes[:, :2] - sensor, axis=1) <= reach
        local_boxes = local_boxes[near]
        hit, inside = first_hits(sensor, local, local_boxes)
        rgb[hit >= 0] = UNSEEN_COLOUR
        if config.vehicle_speed:
            colours = np.repeat(VEHICLE_COLOUR[None], len(local_boxes), axis=0)
            fraction = np.minimum(speed[near] / FULL_SPEED_COLOUR_MPS, 1.0)
            red = VEHICLE_COLOUR[0] + np.round((255 - VEHICLE_COLOUR[0]) * fraction)
            colours[:, 0] = red.astype(np.uint8)
            rgb[inside] = colours[hit[inside]]
        else:
            rgb[inside] = VEHICLE_COLOUR
    distance = np.linalg.norm(local - sensor, axis=1)
    rgb[distance > config.range_m] = UNSEEN_COLOUR
    return rgb.reshape(*shape, 3)


def render_token(
    world: WorldRaster,
    token: Token,
    now: int,
    config: ObservationConfig,
    grid: np.ndarray | None = None,
) -> np.ndarray:
    """The onboard raster of a token: its ego pose, and the agents (boxes, velocities) and
    light states of its agent frame `now` (the frame at t = 0). uint8 [H, W, 3]."""
    valid = token.agent_valid[now]
    return render_observation(
        world,
        token.ego_pose,
        token.agent_boxes[now][valid],
        token.light_states[now],
        config,
        grid,
        token.agent_velocity[now][valid],
    )


__all__ = [
    "FULL_SPEED_COLOUR_MPS",
    "LIGHT_COLOURS",
    "ObservationConfig",
    "SURFACE_COLOURS",
    "UNSEEN_COLOUR",
    "VEHICLE_COLOUR",
    "colourise",
    "first_hits",
    "ground_under",
    "paint_lights",
    "pixel_grid",
    "render_observation",
    "render_token",
]
