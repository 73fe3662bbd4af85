"""Poses and frames: SUMO's vehicle convention to ours, map frame to ego frame, the ego box.

SUMO reports a vehicle's *front bumper* position and an angle in degrees measured
clockwise from north (+y). We use the rear axle (or the box centre) and a yaw in
radians, counter-clockwise from +x, wrapped to [-pi, pi) (nuPlan's ``principal_value``,
which NAVSIM's simulation and scorer use). The one angle wrap, frame-transform pair and
vehicle box of the project; ``eval.scoring`` keeps standalone copies that a test holds equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParams:
    """Ego box of NAVSIM (Chrysler Pacifica); lengths in metres.

    Source: nuplan-devkit `get_pacifica_parameters()`, as quoted in EPDMS.md section 1.
    """

    width: float = 2.297
    front_length: float = 4.049  # rear axle -> front bumper
    rear_length: float = 1.127  # rear axle -> rear bumper
    rear_axle_to_center: float = 1.461
    wheel_base: float = 3.089

    @property
    def length(self) -> float:
        """Bumper to bumper (m)."""
        return self.front_length + self.rear_length


PACIFICA = VehicleParams()


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_sumo_angle(angle_deg: np.ndarray | float) -> np.ndarray:
    """SUMO angle (degrees, clockwise from north) -> yaw (radians, CCW from east), [-pi, pi)."""
    return wrap_angle(np.deg2rad(90.0 - np.asarray(angle_deg, dtype=np.float64)))


def sumo_angle_from_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """Inverse of `yaw_from_sumo_angle`: yaw (rad) -> SUMO angle (deg) in [0, 360)."""
    return (90.0 - np.rad2deg(np.asarray(yaw, dtype=np.float64))) % 360.0


def shift_along_heading(
    xy: np.ndarray, yaw: np.ndarray, distance: np.ndarray | float
) -> np.ndarray:
    """Move points `distance` metres along their heading.

    xy: [..., 2] (m); yaw: [...] (rad); distance: scalar or [...] (m, negative = backwards).
    Returns [..., 2] float64.
    """
    xy = np.asarray(xy, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    d = np.asarray(distance, dtype=np.float64)
    return xy + np.stack([np.cos(yaw), np.sin(yaw)], axis=-1) * d[..., None]


def front_bumper_to_rear_axle(
    front_xy: np.ndarray, yaw: np.ndarray, params: VehicleParams = PACIFICA
) -> np.ndarray:
    """SUMO front-bumper position [..., 2] -> rear-axle position [..., 2] (m)."""
    return shift_along_heading(front_xy, yaw, -params.front_length)


def front_bumper_to_center(front_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray) -> np.ndarray:
    """SUMO front-bumper position [..., 2] -> box centre [..., 2] for boxes of `length` (m)."""
    return shift_along_heading(front_xy, yaw, -0.5 * np.asarray(length, dtype=np.float64))


def rear_axle_to_center(
    rear_xy: np.ndarray, yaw: np.ndarray, params: VehicleParams = PACIFICA
) -> np.ndarray:
    """Rear-axle position [..., 2] -> box centre [..., 2] (m)."""
    return shift_along_heading(rear_xy, yaw, params.rear_axle_to_center)


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by `yaw` (rad) about z (pyquaternion's order, as nuPlan
    and NAVSIM store ``ego2global_rotation``)."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def quaternion_yaw(quaternion) -> float:
    """Yaw (rad) of a (w, x, y, z) quaternion, as pyquaternion's ``yaw_pitch_roll[0]``."""
    w, x, y, z = (float(v) for v in quaternion)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def to_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express map-frame poses in the frame of `origin`.

    poses: [..., 3] (x m, y m, yaw rad) or [..., 2] points; origin: [3] (x, y, yaw).
    Returns the same shape, float64; yaw wrapped to [-pi, pi).
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx = poses[..., 0] - origin[0]
    dy = poses[..., 1] - origin[1]
    out = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    if poses.shape[-1] == 3:
        out = np.concatenate([out, wrap_angle(poses[..., 2] - origin[2])[..., None]], axis=-1)
    return out


def boxes_to_frame(boxes: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """float64 copy of boxes [A, K >= 3] (x, y, yaw, then sizes: length, width, ...) with
    their poses in the frame of `origin` [3] (`to_frame`); the other columns kept."""
    local = np.asarray(boxes, dtype=np.float64).copy()
    local[:, :3] = to_frame(local[:, :3], np.asarray(origin, dtype=np.float64))
    return local


def from_frame(local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of `to_frame`: poses [..., 3] or points [..., 2] in `origin`'s frame -> map frame."""
    local = np.asarray(local, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * local[..., 0] - s * local[..., 1]
    y = origin[1] + s * local[..., 0] + c * local[..., 1]
    out = np.stack([x, y], axis=-1)
    if local.shape[-1] == 3:
        out = np.concatenate([out, wrap_angle(local[..., 2] + origin[2])[..., None]], axis=-1)
    return out


def box_corners(
    center_xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Corners of oriented boxes, counter-clockwise from front-left.

    center_xy: [..., 2]; yaw, length, width: [...]. Returns [..., 4, 2] (m).
    """
    center_xy = np.asarray(center_xy, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    half_l = 0.5 * np.asarray(length, dtype=np.float64)
    half_w = 0.5 * np.asarray(width, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    lx = signs[:, 0] * half_l[..., None]
    ly = signs[:, 1] * half_w[..., None]
    x = center_xy[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = center_xy[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], axis=-1)


def polyline_arc_length(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length [n] (m) of a polyline [n, 2], starting at 0."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) == 0:
        return np.zeros(0)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_on_polyline(xy: np.ndarray, point: np.ndarray) -> float:
    """Arc length (m) along polyline [n, 2] of the closest point to `point` [2]."""
    xy = np.asarray(xy, dtype=np.float64)
    point = np.asarray(point, dtype=np.float64)
    if len(xy) == 1:
        return 0.0
    a, b = xy[:-1], xy[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / denom, 0.0, 1.0)
    closest = a + t[:, None] * ab
    i = int(np.argmin(np.linalg.norm(closest - point, axis=1)))
    s = polyline_arc_length(xy)
    return float(s[i] + t[i] * np.sqrt(denom[i]))


def interpolate_polyline(xy: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    """Points at arc lengths `s` (m, clipped to the polyline) on polyline [n, 2]; [..., 2]."""
    xy = np.asarray(xy, dtype=np.float64)
    arc = polyline_arc_length(xy)
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, arc[-1])
    return np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=-1)
