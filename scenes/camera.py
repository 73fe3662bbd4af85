"""The forward perspective camera of the ego: what a front camera sees of the scene.

A pinhole camera on the ego's roof, looking ahead (the street views' projection,
`scenes.street_view`, with the dynamic scene added): each pixel's ray is cast against the
ground plane, which is coloured by the world raster's surface class (road, markings, stop
lines, crosswalks) and by the light state of signalised connectors, against the other
vehicles as 3D boxes, and against the signal heads of the traffic lights. The nearest hit
wins, so vehicles hide what is behind them (line of sight). Distance haze thickens
towards `range_m`; beyond it nothing is seen but haze; above the horizon is sky.

Signal heads are drawn oversized (a `SIGNAL_SIZE_M` cube `SIGNAL_BOTTOM_M` above the
connector's first metres, as on a gantry over the lane), so that a red light a few
seconds ahead covers a pixel or more of a 128 px image.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from memory_bank.numbers import check_number
from roads.geometry import boxes_to_frame, from_frame, to_frame
from scenes.observation import LIGHT_COLOURS, VEHICLE_COLOUR, colourise, paint_lights
from scenes.world import WorldRaster

CAMERA_VERSION = "front_camera_v1"
SKY_COLOUR = np.array([150.0, 185.0, 225.0])  # the street views' (scenes.street_view)
HAZE_COLOUR = np.array([190.0, 200.0, 210.0])
# Vehicles are boxes of the agent's length and width and this height (NAVSIM's ego, a
# Chrysler Pacifica, is 1.78 m high).
VEHICLE_HEIGHT_M = 1.78
SIGNAL_SIZE_M = 1.0
SIGNAL_BOTTOM_M = 2.5
SIGNAL_HOUSING = np.array([40.0, 40.0, 40.0])  # a light without a colour state (off)
# Brightness of a box face by the axis its ray enters through: end, side, top.
FACE_SHADE = np.array([1.0, 0.8, 1.25])


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The ego's front camera.

    width_px, height_px: image size (square pixels); fov_deg: horizontal field of view;
    height_m: camera height above the road; pitch_deg: downward tilt; forward_m: camera
    ahead of the rear axle; range_m: ground and objects farther than this (horizontal
    distance from the camera) are hidden in haze; world_resolution_m: cell size of the
    rasterised map. Default: 128 x 64 px, 90 degrees, 80 m (a 4 s plan at city speed
    reaches 40-55 m, the priors 100 m).
    """

    width_px: int = 128
    height_px: int = 64
    fov_deg: float = 90.0
    height_m: float = 1.6
    pitch_deg: float = 8.0
    forward_m: float = 1.5
    range_m: float = 80.0
    world_resolution_m: float = 0.25

    def __post_init__(self) -> None:
        check_number("camera width_px", self.width_px, low=8, integer=True)
        check_number("camera height_px", self.height_px, low=8, integer=True)
        check_number("camera fov_deg", self.fov_deg, low=10.0, high=170.0)
        check_number("camera height_m", self.height_m, low=0.0, low_open=True)
        check_number("camera range_m", self.range_m, low=0.0, low_open=True)
        for name in ("pitch_deg", "forward_m", "world_resolution_m"):
            check_number(f"camera {name}", getattr(self, name))

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return (self.width_px / 2) / np.tan(np.deg2rad(self.fov_deg) / 2)

    def axes(self) -> np.ndarray:
        """float64 [3, 3]: the camera's forward, right and down unit vectors (rows) in the
        ego frame (x forward, y left, z up)."""
        pitch = np.deg2rad(self.pitch_deg)
        return np.array(
            [
                [np.cos(pitch), 0.0, -np.sin(pitch)],
                [0.0, -1.0, 0.0],
                [-np.sin(pitch), 0.0, -np.cos(pitch)],
            ]
        )

    @property
    def position(self) -> np.ndarray:
        """float64 [3]: the camera centre in the ego frame (m)."""
        return np.array([self.forward_m, 0.0, self.height_m])


def pixel_rays(config: CameraConfig) -> np.ndarray:
    """float64 [H, W, 3]: the ray of each pixel centre in the ego frame (not normalised:
    its component along the optical axis is 1). Row 0 is the top, column 0 the left."""
    focal = config.focal_px
    u = (np.arange(config.width_px) + 0.5 - config.width_px / 2) / focal  # right
    v = (np.arange(config.height_px) + 0.5 - config.height_px / 2) / focal  # down
    uu, vv = np.meshgrid(u, v)
    forward, right, down = config.axes()
    return forward + uu[..., None] * right + vv[..., None] * down


def project(points: np.ndarray, config: CameraConfig) -> np.ndarray:
    """float64 [N, 2]: (column, row) in pixels of ego-frame points [N, 3] (x forward, y
    left, z up; m), in the convention of `pixel_rays` (pixel (c, r) has its centre at
    (c, r)); NaN for points at or behind the camera plane."""
    relative = np.asarray(points, dtype=np.float64) - config.position
    forward, right, down = config.axes()
    depth = relative @ forward
    with np.errstate(divide="ignore", invalid="ignore"):
        column = config.focal_px * (relative @ right) / depth + config.width_px / 2 - 0.5
        row = config.focal_px * (relative @ down) / depth + config.height_px / 2 - 0.5
    out = np.stack([column, row], axis=-1)
    out[depth <= 1e-9] = np.nan
    return out


def ray_box_hits(
    origin: np.ndarray, rays: np.ndarray, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest entry of rays into upright 3D boxes (slab method in each box's frame).

    origin: [3]; rays: [P, 3] directions; boxes: [B, 7] centre x, y, yaw, length, width,
    bottom z, top z (same frame). Returns (t float64 [P]: ray parameter of the nearest
    entry, inf if none; box int64 [P]: its index, -1 if none; face int64 [P]: the axis it
    enters through, 0 = the box's ends, 1 = its sides, 2 = top or bottom). Boxes that
    contain the origin are not hit.
    """
    rays = np.asarray(rays, dtype=np.float64)
    count = len(rays)
    if len(boxes) == 0:
        return np.full(count, np.inf), np.full(count, -1, np.int64), np.zeros(count, np.int64)
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    half = np.stack([boxes[:, 3] / 2, boxes[:, 4] / 2, (boxes[:, 6] - boxes[:, 5]) / 2], -1)
    dx, dy = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
    start = np.stack(
        [c * dx + s * dy, -s * dx + c * dy, origin[2] - (boxes[:, 5] + boxes[:, 6]) / 2], -1
    )  # [B, 3]
    direction = np.stack(
        [
            c * rays[:, 0, None] + s * rays[:, 1, None],
            -s * rays[:, 0, None] + c * rays[:, 1, None],
            np.broadcast_to(rays[:, 2, None], (count, len(boxes))),
        ],
        -1,
    )  # [P, B, 3]
    parallel = np.abs(direction) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - start) / direction
        t2 = (half - start) / direction
    outside = np.abs(start) > half  # [B, 3]: a parallel ray outside a slab never enters it
    near = np.where(parallel, np.where(outside, np.inf, -np.inf), np.minimum(t1, t2))
    far = np.where(parallel, np.where(outside, -np.inf, np.inf), np.maximum(t1, t2))
    enter = near.max(axis=-1)
    face = near.argmax(axis=-1)
    hit = (enter <= far.min(axis=-1)) & (enter > 0.0)
    enter = np.where(hit, enter, np.inf)
    nearest = np.argmin(enter, axis=1)
    rows = np.arange(count)
    t = enter[rows, nearest]
    found = np.isfinite(t)
    return t, np.where(found, nearest, -1).astype(np.int64), np.where(found, face[rows, nearest], 0)


def make_camera(world: WorldRaster, config: CameraConfig | None = None):
    """The renderer of the ego's front camera over `world` (`scenes.world.world_raster`).

    Returns render(pose [3] map-frame rear-axle x, y (m), yaw (rad); agent_boxes [A, 5]
    map-frame boxes present now (centre x, y, yaw, length, width); light_states uint8 [K]
    link states in `RoadMap.light_links` order, or None) -> uint8 [H, W, 3].
    """
    config = CameraConfig() if config is None else config
    rays = pixel_rays(config).reshape(-1, 3)
    origin = config.position
    down = rays[:, 2] < -1e-9
    with np.errstate(divide="ignore"):
        t_ground = np.where(down, config.height_m / -np.where(down, rays[:, 2], -1.0), np.inf)
    ground_local = origin[:2] + rays[:, :2] * np.where(down, t_ground, 0.0)[:, None]
    horizontal = np.linalg.norm(rays[:, :2], axis=1)  # metres of horizontal travel per unit t
    ground_distance = np.where(down, t_ground * horizontal, np.inf)
    seen_ground = down & (ground_distance <= config.range_m)
    elevation = rays[:, 2] / np.linalg.norm(rays, axis=1)
    sky = np.clip(elevation / max(np.sin(np.deg2rad(config.fov_deg) / 2), 1e-6), 0.0, 1.0)
    sky_rgb = SKY_COLOUR * (1.0 - 0.35 * sky[:, None]) + np.array([0.0, 0.0, 20.0]) * sky[:, None]
    centroids = shapely.centroid(world.light_patches) if len(world.light_patches) else []
    signal_xy = np.array(
        [[p.x, p.y] if not p.is_empty else [np.nan, np.nan] for p in centroids]
    ).reshape(-1, 2)
    reach = config.range_m + abs(config.forward_m) + 10.0
    shape = (config.height_px, config.width_px, 3)

    def render(
        pose: np.ndarray, agent_boxes: np.ndarray, light_states: np.ndarray | None
    ) -> np.ndarray:
        pose = np.asarray(pose, dtype=np.float64)
        image = np.broadcast_to(HAZE_COLOUR, (len(rays), 3)).copy()
        image[~down] = sky_rgb[~down]
        # The ground.
        world_xy = from_frame(ground_local[seen_ground], pose)
        classes = world.lookup(world_xy)
        surface = colourise(classes, world_xy)
        if light_states is not None:
            paint_lights(world, world_xy, classes, surface, light_states, pose, reach)
        colour = np.zeros((len(rays), 3))
        colour[seen_ground] = surface
        t_near = np.where(seen_ground, t_ground, np.inf)
        # Vehicles and signal heads: 3D boxes [x, y, yaw, length, width, bottom, top].
        solids, solid_rgb = [], []
        if len(agent_boxes):
            local = boxes_to_frame(agent_boxes, pose)
            keep = (np.linalg.norm(local[:, :2] - origin[:2], axis=1) <= reach) & (
                local[:, 0] > origin[0] - 5.0
            )
            local = local[keep]
            solids.append(
                np.column_stack(
                    [local, np.zeros(len(local)), np.full(len(local), VEHICLE_HEIGHT_M)]
                )
            )
            solid_rgb.append(np.broadcast_to(VEHICLE_COLOUR.astype(np.float64), (len(local), 3)))
        if light_states is not None and len(signal_xy):
            local_xy = to_frame(np.column_stack([signal_xy, np.zeros(len(signal_xy))]), pose)[:, :2]
            near = np.isfinite(local_xy[:, 0]) & (
                np.linalg.norm(local_xy - origin[:2], axis=1) <= reach
            )
            near &= local_xy[:, 0] > origin[0]
            ks = np.flatnonzero(near)
            heads = (
                np.column_stack(
                    [
                        local_xy[ks],
                        np.zeros(len(ks)),
                        np.full((len(ks), 2), SIGNAL_SIZE_M),
                        np.full(len(ks), SIGNAL_BOTTOM_M),
                        np.full(len(ks), SIGNAL_BOTTOM_M + SIGNAL_SIZE_M),
                    ]
                )
                if len(ks)
                else np.zeros((0, 7))
            )
            solids.append(heads)
            solid_rgb.append(
                np.array(
                    [LIGHT_COLOURS.get(int(light_states[k]), SIGNAL_HOUSING) for k in ks],
                    dtype=np.float64,
                ).reshape(-1, 3)
            )
        if solids:
            boxes = np.concatenate(solids)
            box_rgb = np.concatenate(solid_rgb)
            t_box, index, face = ray_box_hits(origin, rays, boxes)
            in_range = t_box * horizontal <= config.range_m
            front = (index >= 0) & in_range & (t_box < t_near)
            colour[front] = np.clip(
                box_rgb[index[front]] * FACE_SHADE[face[front]][:, None], 0, 255
            )
            t_near = np.where(front, t_box, t_near)
        seen = np.isfinite(t_near)
        distance = t_near[seen] * horizontal[seen]
        haze = (0.8 * np.clip(distance / config.range_m, 0.0, 1.0) ** 2)[:, None]
        image[seen] = colour[seen] * (1.0 - haze) + HAZE_COLOUR * haze
        return np.clip(np.round(image), 0, 255).astype(np.uint8).reshape(shape)

    render.name = (
        f"{CAMERA_VERSION}({config.width_px}x{config.height_px},fov={config.fov_deg},"
        f"range={config.range_m})"
    )
    return render


__all__ = [
    "CAMERA_VERSION",
    "CameraConfig",
    "make_camera",
    "pixel_rays",
    "project",
    "ray_box_hits",
]
