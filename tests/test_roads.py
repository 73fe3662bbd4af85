"""roads: the one angle wrap, frames and vehicle box, network resolving, and the scorer's
standalone copies of them (eval.scoring keeps its own so it runs without the rest)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval.scoring import simulation as scorer_simulation
from eval.scoring.config import ScoringConfig, VehicleConfig
from roads import (
    BERLIN,
    COMMAND_NAMES,
    FRAME_INTERVAL_S,
    FUTURE_POSES,
    PACIFICA,
    berlin_network,
    from_frame,
    resolve_network,
    to_frame,
    wrap_angle,
)
from roads.geometry import boxes_to_frame, quaternion_yaw, yaw_quaternion
from roads.navsim import FORWARD, LEFT, RIGHT, UNKNOWN


def test_wrap_angle_is_minus_pi_to_pi_half_open():
    angles = np.array([-math.pi, math.pi, 3 * math.pi, 0.5, -7.0, 2 * math.pi, -0.25])
    np.testing.assert_allclose(
        wrap_angle(angles),
        [-math.pi, -math.pi, -math.pi, 0.5, -7.0 + 2 * math.pi, 0.0, -0.25],
        atol=1e-12,
    )
    assert wrap_angle(math.pi) == -math.pi  # the boundary: [-pi, pi), as nuPlan's principal_value


def test_scorer_copies_agree_with_roads():
    rng = np.random.default_rng(0)
    angles = np.concatenate([rng.uniform(-20.0, 20.0, 200), [-math.pi, math.pi, 0.0, 3 * math.pi]])
    np.testing.assert_array_equal(scorer_simulation.wrap_angle(angles), wrap_angle(angles))

    origin = np.array([3.0, -2.0, 2.5])
    poses = np.stack(
        [rng.uniform(-50, 50, 30), rng.uniform(-50, 50, 30), rng.uniform(-4, 4, 30)], axis=-1
    )
    np.testing.assert_allclose(
        scorer_simulation.absolute_to_relative(origin, poses), to_frame(poses, origin), atol=1e-12
    )
    np.testing.assert_allclose(
        scorer_simulation.relative_to_absolute(origin, poses), from_frame(poses, origin), atol=1e-12
    )

    scorer = VehicleConfig()
    for name in ("width", "front_length", "rear_length", "rear_axle_to_center", "wheel_base"):
        assert getattr(PACIFICA, name) == getattr(scorer, name), name
    config = ScoringConfig()
    assert config.num_plan_poses == FUTURE_POSES == 8
    assert config.plan_interval == FRAME_INTERVAL_S == 0.5


def test_command_order_is_navsim():
    assert COMMAND_NAMES == ("left", "forward", "right", "unknown")
    assert [COMMAND_NAMES[i] for i in (LEFT, FORWARD, RIGHT, UNKNOWN)] == list(COMMAND_NAMES)


def test_resolve_network(tmp_path):
    assert resolve_network(BERLIN) == (berlin_network(), "berlin")
    path = tmp_path / "tiny.net.xml"
    path.write_text("<net/>")
    assert resolve_network(path) == (path, "tiny.net.xml")
    with pytest.raises(ValueError, match="'.*missing.net.xml' does not exist; pass 'berlin'"):
        resolve_network(tmp_path / "missing.net.xml")


def test_yaw_quaternion_round_trip():
    np.testing.assert_allclose(yaw_quaternion(np.pi / 2), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.0):
        assert abs(quaternion_yaw(yaw_quaternion(yaw)) - yaw) < 1e-12


def test_boxes_to_frame_moves_the_pose_and_keeps_the_sizes():
    boxes = np.array([[12.0, 5.0, np.pi / 2, 4.5, 1.8], [10.0, 7.0, 0.0, 3.0, 2.0]])
    local = boxes_to_frame(boxes, np.array([10.0, 5.0, np.pi / 2]))
    # Ego at (10, 5) facing +y: the first box is 2 m to its right, aligned with it.
    np.testing.assert_allclose(local[0], [0.0, -2.0, 0.0, 4.5, 1.8], atol=1e-12)
    np.testing.assert_allclose(local[1], [2.0, 0.0, -np.pi / 2, 3.0, 2.0], atol=1e-12)
    assert boxes[0, 0] == 12.0  # a copy: the input is unchanged
