"""Boxes, object tracks at the scoring rate, and fast box-box intersection tests."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from eval.scoring.config import VehicleConfig
from eval.scoring.inputs import AGENT_KINDS, ObjectKind, Objects
from eval.scoring.simulation import State, wrap_angle

# Corner order of nuPlan/PDM ego boxes (BBCoordsIndex): the front bumper is 0 -> 3.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


@dataclass(frozen=True, eq=False)
class Tracks:
    """Object boxes at the scoring steps (t_k = k dt), world frame.

    Attributes:
        ids: (A,) object ids.
        pose: (A, S, 3) box centre x, y [m], heading [rad].
        size: (A, 2) length, width [m].
        velocity: (A, S, 2) world-frame velocity [m/s].
        valid: (A, S) bool, the object exists at that step.
        is_agent: (A,) bool, vehicle / pedestrian / bicycle (else static object).
        is_static: (A,) bool, ``ObjectKind.STATIC``.
        first_speed: (A,) speed at the object's first valid step (NAVSIM types
            collisions with the object's first observation).
    """

    ids: tuple[str, ...]
    pose: np.ndarray
    size: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    is_agent: np.ndarray
    is_static: np.ndarray
    first_speed: np.ndarray

    @property
    def speed(self) -> np.ndarray:
        """(A, S) speed [m/s]."""
        return np.hypot(self.velocity[..., 0], self.velocity[..., 1])

    @cached_property
    def corners(self) -> np.ndarray:
        """(A, S, 4, 2) box corners: front-left, rear-left, rear-right, front-right."""
        return box_corners(self.pose, self.size[:, None, 0], self.size[:, None, 1])


def box_corners(pose: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of boxes centred at pose (..., 3) with length/width (...)."""
    cos, sin = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    half_l, half_w = 0.5 * np.asarray(length), 0.5 * np.asarray(width)
    signs_l = np.array([1.0, -1.0, -1.0, 1.0])
    signs_w = np.array([1.0, 1.0, -1.0, -1.0])
    dl = half_l[..., None] * signs_l
    dw = half_w[..., None] * signs_w
    x = pose[..., 0, None] + dl * cos[..., None] - dw * sin[..., None]
    y = pose[..., 1, None] + dl * sin[..., None] + dw * cos[..., None]
    return np.stack([x, y], axis=-1)


def ego_coords(states: np.ndarray, vehicle: VehicleConfig) -> np.ndarray:
    """Ego box corners and centre (..., 5, 2) from rear-axle states (..., 11).

    Order: front-left, rear-left, rear-right, front-right, centre (PDM's BBCoordsIndex).
    The box centre is ``rear_axle_to_center`` ahead of the rear axle.
    """
    heading = states[..., State.HEADING]
    cos, sin = np.cos(heading), np.sin(heading)
    centre = np.stack(
        [
            states[..., State.X] + vehicle.rear_axle_to_center * cos,
            states[..., State.Y] + vehicle.rear_axle_to_center * sin,
            heading,
        ],
        axis=-1,
    )
    corners = box_corners(centre, np.full(heading.shape, vehicle.length), vehicle.width)
    return np.concatenate([corners, centre[..., None, :2]], axis=-2)


def tracks_at(objects: Objects, times: np.ndarray) -> Tracks:
    """Interpolate annotated objects to ``times`` [s] (x, y, unwrapped heading, velocity).

    An object is valid at t when both bracketing annotations are valid (or t hits a valid
    annotation exactly); outside the annotated span it does not exist.
    """
    num = objects.num_objects
    if num == 0:
        return Tracks(
            ids=(),
            pose=np.zeros((0, len(times), 3)),
            size=np.zeros((0, 2)),
            velocity=np.zeros((0, len(times), 2)),
            valid=np.zeros((0, len(times)), dtype=bool),
            is_agent=np.zeros(0, dtype=bool),
            is_static=np.zeros(0, dtype=bool),
            first_speed=np.zeros(0),
        )
    base = np.asarray(objects.times, dtype=np.float64)
    valid = np.asarray(objects.valid, dtype=bool)
    pose = np.asarray(objects.pose, dtype=np.float64)
    velocity = np.asarray(objects.velocity, dtype=np.float64)
    if len(base) == 1:
        index = np.zeros(len(times), dtype=int)
        frac = np.zeros(len(times))
        upper = index
        inside = np.abs(times - base[0]) < 1e-9
    else:
        index = np.clip(np.searchsorted(base, times, side="right") - 1, 0, len(base) - 2)
        frac = np.clip((times - base[index]) / (base[index + 1] - base[index]), 0.0, 1.0)
        upper = index + 1
        inside = (times >= base[0] - 1e-9) & (times <= base[-1] + 1e-9)
    heading = np.unwrap(pose[..., 2], axis=-1)
    values = np.concatenate([pose[..., :2], heading[..., None], velocity], axis=-1)
    low, high = values[:, index], values[:, upper]
    out = low + frac[None, :, None] * (high - low)
    exact_low = frac < 1e-9
    exact_high = frac > 1 - 1e-9
    valid_t = (
        (valid[:, index] & valid[:, upper])
        | (exact_low[None, :] & valid[:, index])
        | (exact_high[None, :] & valid[:, upper])
    ) & inside[None, :]
    return _tracks(objects, out, valid_t)


def _tracks(objects: Objects, states: np.ndarray, valid: np.ndarray) -> Tracks:
    """Tracks of `objects` from interpolated states [A, T, 5] (x, y, unwrapped heading,
    vx, vy) and their validity [A, T]."""
    pose = np.concatenate([states[..., :2], wrap_angle(states[..., 2:3])], axis=-1)
    speed = np.hypot(states[..., 3], states[..., 4])
    first = np.argmax(valid, axis=1)
    kinds = np.asarray(objects.kinds)
    return Tracks(
        ids=tuple(objects.ids),
        pose=pose,
        size=np.asarray(objects.size, dtype=np.float64),
        velocity=states[..., 3:5],
        valid=valid,
        is_agent=(kinds[..., None] == np.array([k.value for k in AGENT_KINDS])).any(axis=-1),
        is_static=kinds == ObjectKind.STATIC.value,
        first_speed=np.where(valid.any(axis=1), speed[np.arange(len(valid)), first], 0.0),
    )


def metric_cache_tracks(objects: Objects, times: np.ndarray) -> Tracks:
    """Objects at ``times`` [s] as NAVSIM's metric cache interpolates them.

    ``MetricCacheProcessor._interpolate_gt_observation``: only the annotations inside
    [times[0], times[-1]] count; an object exists from its first to its last valid one
    there, interpolated linearly across any gap (x, y, unwrapped heading, velocity); an
    object with a single valid annotation there is present at every time at that state.
    """
    base = np.asarray(objects.times, dtype=np.float64)
    window = (base >= times[0] - 1e-9) & (base <= times[-1] + 1e-9)
    valid = np.asarray(objects.valid, dtype=bool) & window[None, :]
    num, samples = valid.shape
    if num == 0 or samples == 0:
        return tracks_at(objects, times)
    pose = np.asarray(objects.pose, dtype=np.float64)
    velocity = np.asarray(objects.velocity, dtype=np.float64)
    index = np.arange(samples)
    # Forward-fill every object's last valid annotation, so consecutive valid ones are
    # adjacent for np.unwrap (the filled copies add zero steps).
    last = np.maximum.accumulate(np.where(valid, index, -1), axis=1)
    only = np.argmax(valid, axis=1)  # first valid annotation (0 if none)
    filled = np.take_along_axis(pose[..., 2], np.where(last >= 0, last, only[:, None]), axis=1)
    heading = np.unwrap(filled, axis=-1)
    values = np.concatenate(
        [pose[..., :2], heading[..., None], velocity], axis=-1
    )  # (A, N, 5): heading valid at valid annotations
    # The bracketing valid annotations of each query time.
    position = np.searchsorted(base, times + 1e-9, side="right") - 1  # last sample <= t
    before = np.where(position >= 0, last[:, np.clip(position, 0, None)], -1)  # (A, T)
    following = np.minimum.accumulate(np.where(valid, index, samples)[:, ::-1], axis=1)[
        :, ::-1
    ]  # first valid annotation at or after each sample
    after_position = np.searchsorted(base, times - 1e-9, side="left")  # first sample >= t
    after = np.where(
        after_position < samples, following[:, np.clip(after_position, 0, samples - 1)], samples
    )
    single = valid.sum(axis=1) == 1
    present = ((before >= 0) & (after < samples)) | single[:, None]
    # Absent times (and single annotations) read the first valid annotation.
    low = np.where(present & ~single[:, None], before, only[:, None])
    high = np.where(present & ~single[:, None], after, only[:, None])
    rows = np.arange(num)[:, None]
    span = base[high] - base[low]
    frac = np.where(span > 0, (times[None, :] - base[low]) / np.where(span > 0, span, 1.0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)
    start, end = values[rows, low], values[rows, high]
    out = start + frac[..., None] * (end - start)
    return _tracks(objects, out, present)


def constant_velocity_tracks(tracks: Tracks, num_steps: int, dt: float) -> Tracks:
    """Forecast the objects valid at step 0 at constant velocity for ``num_steps`` steps.

    PDM-Closed's view of the future: boxes move along their current velocity, heading
    kept. Objects not valid at step 0 are dropped.
    """
    keep = tracks.valid[:, 0]
    pose0 = tracks.pose[keep, 0]
    velocity0 = tracks.velocity[keep, 0]
    steps = np.arange(num_steps) * dt
    pose = np.repeat(pose0[:, None, :], num_steps, axis=1)
    pose[..., :2] += velocity0[:, None, :] * steps[None, :, None]
    return Tracks(
        ids=tuple(i for i, k in zip(tracks.ids, keep, strict=True) if k),
        pose=pose,
        size=tracks.size[keep],
        velocity=np.repeat(velocity0[:, None, :], num_steps, axis=1),
        valid=np.ones((int(keep.sum()), num_steps), dtype=bool),
        is_agent=tracks.is_agent[keep],
        is_static=tracks.is_static[keep],
        first_speed=np.hypot(velocity0[:, 0], velocity0[:, 1]),
    )


def corner_min_max(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over a last axis of 4 (explicit pairs: much faster than reductions)."""
    a, b, c, d = values[..., 0], values[..., 1], values[..., 2], values[..., 3]
    return (
        np.minimum(np.minimum(a, b), np.minimum(c, d)),
        np.maximum(np.maximum(a, b), np.maximum(c, d)),
    )


def quads_intersect(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Do convex quadrilaterals (rectangles) intersect, touching included?

    Separating-axis test on the edge normals of both. Args: (N, 4, 2) each.
    Returns bool (N,).
    """
    edges = np.concatenate(
        [first[:, 1:3] - first[:, 0:2], second[:, 1:3] - second[:, 0:2]], axis=1
    )  # (N, 4 axes, 2)
    normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
    low_a, high_a = corner_min_max(np.einsum("nci,nai->nac", first, normals))
    low_b, high_b = corner_min_max(np.einsum("nci,nai->nac", second, normals))
    separated = (high_a < low_b) | (high_b < low_a)  # (N, 4 axes)
    return ~(separated[:, 0] | separated[:, 1] | separated[:, 2] | separated[:, 3])


def candidate_pairs(
    ego_corners: np.ndarray, object_corners: np.ndarray, object_valid: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Indices (row, step, object) where an ego box and an object box intersect.

    Args:
        ego_corners: (B, S, 4, 2) ego boxes per row and step.
        object_corners: (A, S, 4, 2) object boxes at the same steps.
        object_valid: (A, S) bool.
    Returns:
        (rows, steps, objects) index arrays, sorted by step, then row, then object.
    """
    empty = np.zeros(0, dtype=int)
    if object_corners.shape[0] == 0:
        return empty, empty, empty
    ego_x0, ego_x1 = corner_min_max(ego_corners[..., 0])  # (B, S)
    ego_y0, ego_y1 = corner_min_max(ego_corners[..., 1])
    obj_x0, obj_x1 = corner_min_max(object_corners[..., 0])  # (A, S)
    obj_y0, obj_y1 = corner_min_max(object_corners[..., 1])
    obj_x0 = np.where(object_valid, obj_x0, np.inf)
    obj_y0 = np.where(object_valid, obj_y0, np.inf)
    obj_x1 = np.where(object_valid, obj_x1, -np.inf)
    obj_y1 = np.where(object_valid, obj_y1, -np.inf)
    # Objects whose boxes never come near any ego box are dropped first.
    near = (
        (obj_x0.min(axis=1) <= ego_x1.max())
        & (obj_x1.max(axis=1) >= ego_x0.min())
        & (obj_y0.min(axis=1) <= ego_y1.max())
        & (obj_y1.max(axis=1) >= ego_y0.min())
    )
    keep = np.nonzero(near)[0]
    if len(keep) == 0:
        return empty, empty, empty
    # Axis-aligned bounding boxes overlap (B, A, S), then the exact test on those pairs.
    close = (
        (ego_x0[:, None] <= obj_x1[None, keep])
        & (ego_x1[:, None] >= obj_x0[None, keep])
        & (ego_y0[:, None] <= obj_y1[None, keep])
        & (ego_y1[:, None] >= obj_y0[None, keep])
    )
    rows, objs, steps = np.nonzero(close)
    if len(rows):
        hit = quads_intersect(ego_corners[rows, steps], object_corners[keep[objs], steps])
        rows, objs, steps = rows[hit], objs[hit], steps[hit]
    order = np.lexsort((objs, rows, steps))
    return rows[order], steps[order], keep[objs[order]]


def bearing(ego_states: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Absolute angle [rad] between the ego heading and the direction rear axle -> point.

    Args:
        ego_states: (..., 11) states; points: (..., 2).
    """
    dx = points[..., 0] - ego_states[..., State.X]
    dy = points[..., 1] - ego_states[..., State.Y]
    return np.abs(wrap_angle(np.arctan2(dy, dx) - ego_states[..., State.HEADING]))


def subset_tracks(tracks: Tracks, keep: np.ndarray, stride: int = 1) -> Tracks:
    """The objects where ``keep`` (A,) bool, every ``stride``-th step."""
    return Tracks(
        ids=tuple(i for i, k in zip(tracks.ids, keep, strict=True) if k),
        pose=tracks.pose[keep, ::stride],
        size=tracks.size[keep],
        velocity=tracks.velocity[keep, ::stride],
        valid=tracks.valid[keep, ::stride],
        is_agent=tracks.is_agent[keep],
        is_static=tracks.is_static[keep],
        first_speed=tracks.first_speed[keep],
    )
