"""What the EPDMS scorer needs to know about one token: plain arrays and shapely polygons.

Frames and units everywhere: a world frame in metres (x east, y north for UTM maps),
headings in radians counter-clockwise from +x, times in seconds relative to the token
(t = 0 is the moment the planner plans). The scorer never imports SUMO or ``scenes``;
an adapter fills these dataclasses from any source (SUMO logs, nuPlan, tests).

``validate_scene`` checks shapes and values and raises ``ValueError`` naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry


class ObjectKind(IntEnum):
    """Kinds of objects around the ego. The first three are "agents" (NC 0 when hit)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC = 3  # cones, barriers, generic static objects: NC 0.5 when hit


AGENT_KINDS = (ObjectKind.VEHICLE, ObjectKind.PEDESTRIAN, ObjectKind.BICYCLE)


@dataclass(frozen=True, eq=False)
class MapAreas:
    """Static map polygons near the token (world frame, metres).

    Attributes:
        lanes: (L,) object array of shapely Polygons, one per LANE or LANE_CONNECTOR
            (junction-internal lane). Used for *multiple_lanes* and, for those on the
            route, *oncoming* traffic.
        lane_ids: (L,) lane identifiers, unique; matched against ``Route.lane_ids``.
        lane_is_connector: (L,) bool, True for LANE_CONNECTORs.
        roadblocks: (R,) Polygons of ROADBLOCKs (an edge: the union of its lanes).
        intersections: (I,) Polygons of INTERSECTIONs (junction shapes).
        carparks: (C,) Polygons of CARPARK areas (may be empty).

    The drivable area is roadblocks + intersections + carparks (a box corner outside
    all of them is *non_drivable*).
    """

    lanes: np.ndarray
    lane_ids: tuple[str, ...]
    lane_is_connector: np.ndarray
    roadblocks: np.ndarray
    intersections: np.ndarray
    carparks: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=object))


@dataclass(frozen=True, eq=False)
class Route:
    """The ego's route.

    Attributes:
        lane_ids: ids of the on-route lanes and lane connectors (subset of
            ``MapAreas.lane_ids``; ids not in the map are ignored).
        centerline: (M, 2) float64 world-frame polyline [m], M >= 2, the concatenated
            centerlines of the on-route lanes from the ego's start lane onwards. Used for
            progress (EP), lane keeping (LK) and the PDM-Closed proposals.
        speed_limit: speed limit of the start lane [m/s]; NaN or <= 0 means unknown
            (PDM-Closed then uses 15 m/s).
    """

    lane_ids: tuple[str, ...]
    centerline: np.ndarray
    speed_limit: float = float("nan")


@dataclass(frozen=True, eq=False)
class Objects:
    """Boxes of the other road users and static objects over time (world frame).

    Annotations are usually at 2 Hz; the scorer interpolates them to 0.1 s. An object
    exists only inside the span where ``valid`` is True (no extrapolation).

    Attributes:
        times: (T,) float64 strictly increasing [s], relative to the token; must cover
            0 ... 4 s (PDM-Closed forecasts from the state at t = 0).
        ids: (A,) unique object identifiers.
        kinds: (A,) int, ``ObjectKind`` values.
        pose: (A, T, 3) float64 box centre x, y [m] and heading [rad].
        size: (A, 2) float64 box length, width [m] (> 0).
        velocity: (A, T, 2) float64 world-frame velocity vx, vy [m/s].
        valid: (A, T) bool, True where the object is observed.
    """

    times: np.ndarray
    ids: tuple[str, ...]
    kinds: np.ndarray
    pose: np.ndarray
    size: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray

    @property
    def num_objects(self) -> int:
        """A, the number of objects."""
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class RedLights:
    """Traffic-light states of the on-route lane connectors that have a light.

    Attributes:
        times: (K,) float64 strictly increasing [s] (NAVSIM: 0, 0.5, ..., 4.0). The state
            at time t is the one at the latest ``times[k] <= t`` (held per 0.5 s).
        lane_ids: (P,) ids of the lane connectors controlled by a light.
        polygons: (P,) object array of shapely Polygons of those lane connectors.
        red: (P, K) bool, True where the light of connector p is red at times[k].
    """

    times: np.ndarray
    lane_ids: tuple[str, ...]
    polygons: np.ndarray
    red: np.ndarray


@dataclass(frozen=True, eq=False)
class EgoHistory:
    """The logged ego states up to the token (rear axle, nuPlan conventions).

    Usually 4 frames at 2 Hz (t = -1.5, -1.0, -0.5, 0); any strictly increasing times
    ending at 0 work. The last entry is the current state that the simulation starts
    from; the state at t = -0.5 s starts the previous frame's plan for EC.

    Attributes:
        times: (H,) float64 strictly increasing [s], last entry 0.0, H >= 1.
        pose: (H, 3) rear-axle x, y [m] and heading [rad], world frame.
        velocity: (H, 2) rear-axle velocity in the ego frame (longitudinal, lateral) [m/s].
        acceleration: (H, 2) rear-axle acceleration in the ego frame [m/s^2].
        yaw_rate: (H,) [rad/s].
        steering_angle: (H,) front-wheel steering angle [rad] (0 if unknown).
    """

    times: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw_rate: np.ndarray
    steering_angle: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything the scorer needs for one token.

    Attributes:
        token: identifier of the token (echoed in the result row).
        map: static map areas near the ego.
        route: on-route lanes, centerline and speed limit.
        objects: other road users and static objects over time.
        red_lights: traffic-light polygons and states over time.
        ego: logged ego history ending at t = 0 (the simulation's start state).
        human_poses: (8, 3) the logged human future: x, y [m], heading [rad] of the rear
            axle at t = 0.5 ... 4.0 s in the ego rear-axle frame at t = 0 (x forward,
            y left), the same format as a planner's output.
        human_filter: apply NAVSIM's human filter (original, non-synthetic scenes).
    """

    token: str
    map: MapAreas
    route: Route
    objects: Objects
    red_lights: RedLights
    ego: EgoHistory
    human_poses: np.ndarray
    human_filter: bool = True


# shapely.GeometryType.POLYGON and MULTIPOLYGON.
_POLYGON_TYPE_IDS = (int(shapely.GeometryType.POLYGON), int(shapely.GeometryType.MULTIPOLYGON))


def _polygons(name: str, value: object) -> None:
    array = np.asarray(value, dtype=object)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of shapely Polygons, got shape {array.shape}")
    try:  # one vectorised check; the loop below only runs to name the first bad entry
        types = shapely.get_type_id(array)  # (np.isin is slow on arrays this small)
        if np.all((types == _POLYGON_TYPE_IDS[0]) | (types == _POLYGON_TYPE_IDS[1])):
            return
    except TypeError:
        pass
    for index, geometry in enumerate(array):
        if not isinstance(geometry, BaseGeometry) or geometry.geom_type not in (
            "Polygon",
            "MultiPolygon",
        ):
            raise ValueError(
                f"{name}[{index}] is {type(geometry).__name__}, expected a shapely Polygon"
            )


def _finite(name: str, value: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        wanted = tuple("*" if s is None else s for s in shape)
        raise ValueError(f"{name} has shape {array.shape}, expected {wanted}")
    if not np.issubdtype(array.dtype, np.number) and array.dtype != bool:
        raise ValueError(f"{name} must be numeric, got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf; fill or drop those entries")
    return array


def _increasing(name: str, times: np.ndarray) -> None:
    if times.size > 1 and not np.all(np.diff(times) > 0):
        raise ValueError(f"{name} must be strictly increasing, got {times.tolist()}")


def validate_poses(name: str, poses: object, num_poses: int = 8) -> np.ndarray:
    """Check a planned trajectory: (num_poses, 3) finite x, y [m], heading [rad].

    Returns it as float64; raises ValueError naming the problem otherwise.
    """
    array = np.asarray(poses, dtype=np.float64)
    if array.shape != (num_poses, 3):
        raise ValueError(
            f"{name} has shape {array.shape}, expected ({num_poses}, 3) poses "
            f"(x, y, heading) at 0.5 ... {0.5 * num_poses:.1f} s; pad or resample the plan"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf at rows {np.where(~np.isfinite(array))[0]}")
    return array


def validate_scene(scene: Scene, horizon: float = 4.0) -> None:
    """Raise ValueError naming the first malformed field of ``scene``."""
    areas = scene.map
    for name in ("lanes", "roadblocks", "intersections", "carparks"):
        _polygons(f"map.{name}", getattr(areas, name))
    if len(areas.lane_ids) != len(areas.lanes):
        raise ValueError(
            f"map.lane_ids has {len(areas.lane_ids)} ids for {len(areas.lanes)} lane polygons"
        )
    _finite("map.lane_is_connector", areas.lane_is_connector, (len(areas.lanes),))
    if len(areas.roadblocks) + len(areas.intersections) + len(areas.carparks) == 0:
        raise ValueError("map has no roadblock, intersection or carpark polygon: no drivable area")

    centerline = _finite("route.centerline", scene.route.centerline, (None, 2))
    if len(centerline) < 2 or shapely.LineString(centerline).length <= 0:
        raise ValueError("route.centerline needs at least two distinct points")

    objects = scene.objects
    times = _finite("objects.times", objects.times, (None,))
    _increasing("objects.times", times)
    num, steps = len(objects.ids), len(times)
    if len(set(objects.ids)) != num:
        raise ValueError("objects.ids must be unique")
    kinds = _finite("objects.kinds", objects.kinds, (num,))
    if num and not np.all((kinds[:, None] == np.array([k.value for k in ObjectKind])).any(axis=1)):
        raise ValueError(f"objects.kinds must be ObjectKind values 0..3, got {np.unique(kinds)}")
    _finite("objects.pose", objects.pose, (num, steps, 3))
    size = _finite("objects.size", objects.size, (num, 2))
    if num and not np.all(size > 0):
        raise ValueError("objects.size must be positive (length, width in metres)")
    _finite("objects.velocity", objects.velocity, (num, steps, 2))
    _finite("objects.valid", objects.valid, (num, steps))
    if num and (times[0] > 1e-9 or times[-1] < horizon - 1e-9):
        raise ValueError(
            f"objects.times span [{times[0]}, {times[-1]}] s must cover 0 ... {horizon} s"
        )

    lights = scene.red_lights
    light_times = _finite("red_lights.times", lights.times, (None,))
    _increasing("red_lights.times", light_times)
    _polygons("red_lights.polygons", lights.polygons)
    if len(lights.lane_ids) != len(lights.polygons):
        raise ValueError("red_lights.lane_ids and red_lights.polygons differ in length")
    _finite("red_lights.red", lights.red, (len(lights.polygons), len(light_times)))

    ego = scene.ego
    ego_times = _finite("ego.times", ego.times, (None,))
    if ego_times.size == 0 or abs(ego_times[-1]) > 1e-9:
        raise ValueError(f"ego.times must end at 0.0 (the token time), got {ego_times.tolist()}")
    _increasing("ego.times", ego_times)
    size_h = len(ego_times)
    _finite("ego.pose", ego.pose, (size_h, 3))
    _finite("ego.velocity", ego.velocity, (size_h, 2))
    _finite("ego.acceleration", ego.acceleration, (size_h, 2))
    _finite("ego.yaw_rate", ego.yaw_rate, (size_h,))
    _finite("ego.steering_angle", ego.steering_angle, (size_h,))
    validate_poses("human_poses", scene.human_poses)
