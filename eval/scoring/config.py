"""Every EPDMS constant in one place (NAVSIM v2 scorer, nuPlan Pacifica, PDM-Closed).

Units: metres, seconds, radians, m/s, m/s^2. Sources are the official NAVSIM v2 code
(``pdm_scorer.py``, ``pdm_comfort_metrics.py``, ``batch_lqr.py``,
``batch_kinematic_bicycle.py``, ``pdm_closed_planner``) and nuplan-devkit
(``get_pacifica_parameters``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleConfig:
    """Ego footprint (nuPlan's Chrysler Pacifica), all in metres."""

    width: float = 2.297  # nuplan get_pacifica_parameters
    front_length: float = 4.049  # rear axle -> front bumper
    rear_length: float = 1.127  # rear axle -> rear bumper
    rear_axle_to_center: float = 1.461  # (front_length - rear_length) / 2
    wheel_base: float = 3.089

    @property
    def length(self) -> float:
        """Bumper to bumper [m]."""
        return self.front_length + self.rear_length


@dataclass(frozen=True)
class ScoringConfig:
    """Constants of the simulation, the nine sub-metrics, aggregation and PDM-Closed."""

    vehicle: VehicleConfig = VehicleConfig()

    # Planner output and simulation sampling (NAVSIM: 8 poses at 2 Hz, scored at 10 Hz).
    num_plan_poses: int = 8
    plan_interval: float = 0.5  # [s]
    dt: float = 0.1  # [s] simulation / scoring step
    horizon: float = 4.0  # [s] -> 41 states

    # LQR tracker (batch_lqr.py).
    tracking_horizon: int = 10  # steps
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral err, heading err, steer
    r_lateral: float = 1.0
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10  # nuplan tracker_utils INITIAL_CURVATURE_PENALTY
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2  # [m/s]

    # Kinematic bicycle (batch_kinematic_bicycle.py).
    accel_time_constant: float = 0.2  # [s]
    steering_time_constant: float = 0.05  # [s]
    max_steering_angle: float = 1.0471975511965976  # pi / 3 [rad]

    # Collisions and TTC (pdm_scorer.py, pdm_scorer_utils.py, nuplan idm utils).
    stopped_speed_threshold: float = 5e-2  # [m/s] collision typing (nuplan collision_utils)
    ttc_stopped_speed_threshold: float = 5e-3  # [m/s] PDMScorerConfig.stopped_speed_threshold
    ttc_future_steps: tuple[int, ...] = (0, 3, 6, 9)  # arange(0, 10, 3): 1 s window
    agent_behind_angle_deg: float = 150.0  # nuplan is_agent_behind
    agent_ahead_angle_deg: float = 30.0  # nuplan is_agent_ahead
    static_collision_score: float = 0.5  # non-agent objects
    agent_collision_score: float = 0.0  # vehicles, pedestrians, bicycles

    # Driving direction (nuplan thresholds, PDMScorerConfig).
    driving_direction_horizon: float = 1.0  # [s]
    driving_direction_compliance_threshold: float = 2.0  # [m]
    driving_direction_violation_threshold: float = 6.0  # [m]
    # Oncoming progress inside an INTERSECTION is not counted (project spec); False counts
    # every oncoming step, as the NAVSIM v2.2 scorer's DDC does.
    driving_direction_skip_intersections: bool = True

    # Ego progress.
    progress_distance_threshold: float = 5.0  # [m] PDMScorerConfig (v2)

    # Lane keeping (hydraMDP++ in NAVSIM v2).
    lane_keeping_deviation_limit: float = 0.5  # [m]
    lane_keeping_horizon_window: float = 2.0  # [s]

    # History comfort (pdm_comfort_metrics.py): strict open bounds.
    max_abs_mag_jerk: float = 8.37  # [m/s^3]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    min_lon_accel: float = -4.05  # [m/s^2]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_yaw_rate: float = 0.95  # [rad/s]
    comfort_decimals: int = 8  # np.round after each filter
    # HC smooths lon/lat acceleration over the whole series and differentiates jerk over
    # the whole series (NAVSIM's _compute_* pass window_length=n_time); the defaults below
    # apply to the jerk's inner smoothing and to EC's features.
    acceleration_window: int = 8  # _extract_ego_acceleration default
    jerk_window: int = 15  # _extract_ego_jerk default (used by EC)
    yaw_window: int = 5  # _approximate_derivatives default
    history_duration: float = 1.5  # [s] logged past used by HC (t = -1.5 ... -0.2)

    # Extended comfort between consecutive frames (pdm_comfort_metrics.py).
    ec_acceleration_threshold: float = 0.7  # [m/s^2] RMS
    ec_jerk_threshold: float = 0.5  # [m/s^3]
    ec_yaw_rate_threshold: float = 0.1  # [rad/s]
    ec_yaw_accel_threshold: float = 0.1  # [rad/s^2]
    ec_frame_offset: int = 5  # steps between consecutive frames (0.5 s)

    # EPDMS weights (PDMScorerConfig v2).
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    lane_keeping_weight: float = 2.0
    history_comfort_weight: float = 2.0
    extended_comfort_weight: float = 2.0

    # Two-stage aggregation (run_pdm_score two-stage): w ~ exp(-d^2 / (2 sigma^2)).
    two_stage_variance: float = 0.1  # [m^2] sigma^2 of the endpoint weights

    # PDM-Closed reference planner (nuplan-garage / NAVSIM PDM-Closed).
    pdm_lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)  # [m] centerline and +-1 m
    pdm_speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # x speed limit
    pdm_fallback_speed_limit: float = 15.0  # [m/s]
    pdm_horizon: float = 5.0  # [s] proposal horizon (50 poses)
    idm_min_gap: float = 1.0  # [m]
    idm_headway: float = 1.5  # [s]
    idm_accel_max: float = 1.5  # [m/s^2]
    idm_decel_max: float = 3.0  # [m/s^2]
    idm_exponent: float = 10.0
    pdm_path_resolution: float = 1.0  # [m] spacing of the offset paths

    @property
    def num_steps(self) -> int:
        """Number of simulated states, t = 0 ... horizon at dt (41)."""
        return int(round(self.horizon / self.dt)) + 1

    @property
    def plan_times(self) -> tuple[float, ...]:
        """Times of the planner's poses [s]: 0.5 ... 4.0."""
        return tuple(self.plan_interval * (i + 1) for i in range(self.num_plan_poses))
