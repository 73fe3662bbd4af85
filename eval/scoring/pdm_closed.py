"""PDM-Closed: the EP normaliser's reference planner, also usable as a planner baseline.

15 proposals (the route centerline and +-1 m lateral offsets, times 5 IDM target
speeds) rolled out over 5 s, objects forecast at constant velocity; as NAVSIM's
PDM-Closed, each proposal's first 4 s are simulated with the LQR tracker and scored with
the EPDMS sub-metrics except EC, without history (HC 1); the best one wins and is the
5 s trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from scipy.spatial import cKDTree

from eval.scoring.config import ScoringConfig
from eval.scoring.geometry import (
    Tracks,
    box_corners,
    constant_velocity_tracks,
    ego_coords,
    quads_intersect,
    subset_tracks,
)
from eval.scoring.metrics import MapContext, RowGeometry, ego_progress, evaluate_rows
from eval.scoring.simulation import State, absolute_to_relative, simulate, wrap_angle

# PDM-Closed's forecasts advance in 0.2 s samples (PDMObservation observation_sample_res 2).
OBSERVATION_STRIDE = 2


@dataclass(frozen=True, eq=False)
class Path:
    """A polyline resampled by arc length: points (M, 2), headings (M,), stations (M,) [m]."""

    points: np.ndarray
    headings: np.ndarray
    stations: np.ndarray

    @cached_property
    def tree(self) -> cKDTree:
        """k-d tree over the path's vertices."""
        return cKDTree(self.points)

    def interpolate(self, station: np.ndarray, offset: float | np.ndarray = 0.0) -> np.ndarray:
        """Poses (..., 3) at ``station`` [m], shifted ``offset`` [m] to the left."""
        station = np.clip(station, self.stations[0], self.stations[-1])
        x = np.interp(station, self.stations, self.points[:, 0])
        y = np.interp(station, self.stations, self.points[:, 1])
        unwrapped = np.unwrap(self.headings)
        heading = np.interp(station, self.stations, unwrapped)
        x = x - np.sin(heading) * offset
        y = y + np.cos(heading) * offset
        return np.stack([x, y, wrap_angle(heading)], axis=-1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Station [m], signed lateral offset [m] (left +) and tangent heading of points (N, 2).

        The nearest vertex (k-d tree over the densely resampled path) selects the two
        adjacent segments; the point is projected on the closer one.
        """
        count = len(self.points)
        _, vertex = self.tree.query(points)
        candidates = np.stack([np.clip(vertex - 1, 0, count - 2), np.clip(vertex, 0, count - 2)])
        start, end = self.points[candidates], self.points[candidates + 1]  # (2, N, 2)
        seg = end - start
        seg_len2 = np.maximum(np.sum(seg**2, axis=-1), 1e-12)
        rel = points[None] - start
        frac = np.clip(np.sum(rel * seg, axis=-1) / seg_len2, 0.0, 1.0)
        nearest = start + frac[..., None] * seg
        dist2 = np.sum((points[None] - nearest) ** 2, axis=-1)
        pick = np.argmin(dist2, axis=0)
        rows = np.arange(len(points))
        index = candidates[pick, rows]
        seg, rel, frac = seg[pick, rows], rel[pick, rows], frac[pick, rows]
        station = self.stations[index] + frac * np.sqrt(seg_len2[pick, rows])
        cross = seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0]
        lateral = np.sign(cross) * np.sqrt(dist2[pick, rows])
        return station, lateral, np.arctan2(seg[:, 1], seg[:, 0])


def make_path(
    polyline: np.ndarray,
    resolution: float,
    start: float = 0.0,
    stop: float = np.inf,
) -> Path:
    """Resample a polyline (M, 2) every ``resolution`` metres between stations start/stop."""
    line = shapely.LineString(polyline)
    stop = min(stop, line.length)
    start = min(max(start, 0.0), stop)
    stations = np.arange(start, stop, resolution)
    stations = np.append(stations, stop)
    points = shapely.get_coordinates(shapely.line_interpolate_point(line, stations))
    delta = np.diff(points, axis=0)
    headings = np.arctan2(delta[:, 1], delta[:, 0])
    headings = np.append(headings, headings[-1])
    return Path(points=points, headings=headings, stations=stations)


@dataclass(frozen=True, eq=False)
class PdmClosedResult:
    """PDM-Closed's proposals and choice.

    Attributes:
        proposals: (15, S, 3) world-frame reference poses at dt (S = 51 for 5 s).
        states: (15, S, 11) simulated states.
        scores: (15,) internal score (EPDMS without EC).
        best: index of the selected proposal.
    """

    proposals: np.ndarray
    states: np.ndarray
    scores: np.ndarray
    best: int

    @property
    def trajectory(self) -> np.ndarray:
        """(S, 3) the selected proposal's world-frame poses."""
        return self.proposals[self.best]


def _leading_obstacles(
    path: Path,
    tracks: Tracks,
    red_polygons: list,
    offsets: np.ndarray,
    config: ScoringConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacles along each lateral path over time.

    Returns:
        rear station (S, A') [m] of each obstacle's rear edge, its along-path speed
        (S, A') [m/s], and on_path (O, S, A') bool per lateral offset.
    """
    steps = tracks.pose.shape[1]
    half_width = 0.5 * config.vehicle.width
    num = tracks.pose.shape[0]
    station = np.zeros((steps, 0))
    speed = np.zeros((steps, 0))
    on_path = np.zeros((len(offsets), steps, 0), dtype=bool)
    if num:
        # An object whose centre stays farther from the path's bounding box than the widest
        # lateral path reaches (offset + half ego width + half its diagonal) is never on a
        # path: it is not projected (its on_path stays False, station and speed unused).
        low, high = path.points.min(axis=0), path.points.max(axis=0)
        centres = tracks.pose[..., :2]  # (A, S, 2)
        outside = np.maximum(np.maximum(low - centres, centres - high), 0.0)
        reach = (
            np.abs(offsets).max()
            + half_width
            + 0.5 * np.hypot(tracks.size[:, 0], tracks.size[:, 1])
        )
        near = np.flatnonzero(
            (np.hypot(outside[..., 0], outside[..., 1]) <= reach[:, None]).any(axis=1)
        )
        station = np.zeros((steps, num))
        speed = np.zeros((steps, num))
        on_path = np.zeros((len(offsets), steps, num), dtype=bool)
        s, d, tangent = path.project(centres[near].reshape(-1, 2))
        s, d, tangent = (v.reshape(len(near), steps).T for v in (s, d, tangent))  # (S, A')
        relative = tracks.pose[near, :, 2].T - tangent
        length, width = tracks.size[near, 0], tracks.size[near, 1]
        half_long = 0.5 * (np.abs(length * np.cos(relative)) + np.abs(width * np.sin(relative)))
        half_lat = 0.5 * (np.abs(length * np.sin(relative)) + np.abs(width * np.cos(relative)))
        velocity = tracks.velocity[near].transpose(1, 0, 2)
        along = velocity[..., 0] * np.cos(tangent) + velocity[..., 1] * np.sin(tangent)
        station[:, near] = s - half_long
        speed[:, near] = np.maximum(along, 0.0)
        lateral_gap = np.abs(d[None] - offsets[:, None, None]) - half_lat[None]
        on_path[:, :, near] = (lateral_gap <= half_width) & tracks.valid[near].T[None]
    if red_polygons:
        # Each light polygon's entry: the least station of its exterior's vertices (all
        # polygons projected in one call).
        rings = np.array([p.exterior for p in red_polygons], dtype=object)
        vertices, polygon = shapely.get_coordinates(rings, return_index=True)
        stations = path.project(vertices)[0]
        entry = np.full(len(red_polygons), np.inf)
        np.minimum.at(entry, polygon, stations)
        station = np.concatenate([station, np.broadcast_to(entry, (steps, len(entry)))], axis=1)
        speed = np.concatenate([speed, np.zeros((steps, len(entry)))], axis=1)
        on_path = np.concatenate(
            [on_path, np.ones((len(offsets), steps, len(entry)), dtype=bool)], axis=2
        )
    return station, speed, on_path


@dataclass(frozen=True, eq=False)
class IdmProblem:
    """One token's IDM roll-out inputs along its lateral paths.

    Attributes:
        station0: ego's station on the path [m]; speed0: its speed [m/s].
        target: (15,) IDM target speeds [m/s].
        obstacle_station: (S', A') rear-edge station of each obstacle per 0.2 s sample.
        obstacle_speed: (S', A') along-path obstacle speed [m/s].
        on_path: (S', 15, A') bool, obstacle on proposal p's lateral path.
    """

    station0: float
    speed0: float
    target: np.ndarray
    obstacle_station: np.ndarray
    obstacle_speed: np.ndarray
    on_path: np.ndarray


def idm_problem(
    path: Path,
    start_state: np.ndarray,
    tracks: Tracks,
    red_polygons: list,
    speed_limit: float,
    config: ScoringConfig,
) -> IdmProblem:
    """Obstacles and targets of the 15 IDM policies (3 lateral paths x 5 target speeds)."""
    offsets = np.asarray(config.pdm_lateral_offsets)
    fractions = np.asarray(config.pdm_speed_fractions)
    path_index = np.repeat(np.arange(len(offsets)), len(fractions))
    sampled = subset_tracks(tracks, np.ones(len(tracks.ids), dtype=bool), OBSERVATION_STRIDE)
    obstacle_station, obstacle_speed, on_path = _leading_obstacles(
        path, sampled, red_polygons, offsets, config
    )
    relevant = on_path.any(axis=(0, 1))  # obstacles that are ever on a lateral path
    return IdmProblem(
        station0=float(path.project(start_state[None, :2])[0][0]),
        speed0=max(float(start_state[State.VX]), 0.0),
        target=np.tile(fractions, len(offsets)) * speed_limit,
        obstacle_station=obstacle_station[:, relevant],
        obstacle_speed=obstacle_speed[:, relevant],
        on_path=on_path[:, :, relevant][path_index].transpose(1, 0, 2),
    )


def idm_rollout(problems: list[IdmProblem], config: ScoringConfig) -> list[np.ndarray]:
    """Roll out the IDM policies of several tokens in one loop: stations (15, S) [m] each."""
    steps = int(round(config.pdm_horizon / config.dt)) + 1
    sizes = [len(p.target) for p in problems]
    rows = sum(sizes)
    samples = max(p.obstacle_station.shape[0] for p in problems)
    width = max(1, max(p.obstacle_station.shape[1] for p in problems))
    obstacle_station = np.full((samples, rows, width), np.inf)
    obstacle_speed = np.zeros((samples, rows, width))
    on_path = np.zeros((samples, rows, width), dtype=bool)
    station = np.zeros(rows)
    speed = np.zeros(rows)
    target = np.zeros(rows)
    row = 0
    for problem, size in zip(problems, sizes, strict=True):
        count = problem.obstacle_station.shape[1]
        block = slice(row, row + size)
        obstacle_station[:, block, :count] = problem.obstacle_station[:, None, :]
        obstacle_speed[:, block, :count] = problem.obstacle_speed[:, None, :]
        on_path[:, block, :count] = problem.on_path
        station[block], speed[block] = problem.station0, problem.speed0
        target[block] = problem.target
        row += size
    target = np.maximum(target, 1e-6)
    out = np.zeros((rows, steps))
    out[:, 0] = station
    sqrt_ab = 2.0 * np.sqrt(config.idm_accel_max * config.idm_decel_max)
    front = config.vehicle.front_length
    index = np.arange(rows)
    for step in range(1, steps):
        time = min((step - 1) // OBSERVATION_STRIDE, samples - 1)
        ahead = on_path[time] & (obstacle_station[time] > station[:, None])
        gap = np.where(ahead, obstacle_station[time] - station[:, None] - front, np.inf)
        nearest = np.argmin(gap, axis=1)
        lead_gap = gap[index, nearest]
        lead_speed = obstacle_speed[time][index, nearest]
        s_star = (
            config.idm_min_gap + speed * config.idm_headway + speed * (speed - lead_speed) / sqrt_ab
        )
        interaction = np.where(
            np.isfinite(lead_gap), (s_star / np.maximum(lead_gap, config.idm_min_gap)) ** 2, 0.0
        )
        accel = config.idm_accel_max * (1.0 - (speed / target) ** config.idm_exponent - interaction)
        accel = np.clip(accel, -config.idm_decel_max, config.idm_accel_max)
        station = station + speed * config.dt
        speed = np.maximum(speed + accel * config.dt, 0.0)
        out[:, step] = station
    bounds = np.cumsum([0, *sizes])
    return [out[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def idm_stations(
    path: Path,
    start_state: np.ndarray,
    tracks: Tracks,
    red_polygons: list,
    speed_limit: float,
    config: ScoringConfig,
) -> np.ndarray:
    """Roll out the 15 IDM policies along the lateral paths: stations (15, S) [m]."""
    problem = idm_problem(path, start_state, tracks, red_polygons, speed_limit, config)
    return idm_rollout([problem], config)[0]


@dataclass(frozen=True, eq=False)
class PdmProposals:
    """PDM-Closed's proposals before simulation.

    Attributes:
        poses: (15, S, 3) world-frame reference poses at dt, [:, 0] the ego pose.
        forecast: the objects forecast at constant velocity over the S steps.
        red: (P, S) bool red-light states PDM-Closed reacts to (held from t = 0).
    """

    poses: np.ndarray
    forecast: Tracks
    red: np.ndarray


@dataclass(frozen=True, eq=False)
class ProposalSetup:
    """Everything PDM-Closed needs before its IDM roll-out (see ``proposal_setup``)."""

    start_state: np.ndarray
    path: Path
    forecast: Tracks
    keep_light: np.ndarray
    problem: IdmProblem


def proposal_setup(
    start_state: np.ndarray,
    route_centerline: np.ndarray,
    speed_limit: float,
    context: MapContext,
    tracks: Tracks,
    red_now: np.ndarray,
    config: ScoringConfig,
) -> ProposalSetup:
    """Forecast, red lights, path and IDM problem of one token (arguments as in
    ``pdm_closed_proposals``)."""
    if not np.isfinite(speed_limit) or speed_limit <= 0:
        speed_limit = config.pdm_fallback_speed_limit
    steps = int(round(config.pdm_horizon / config.dt)) + 1
    forecast = constant_velocity_tracks(tracks, steps, config.dt)
    # Objects already touching the ego at t = 0 are ignored (PDM's collided tracks).
    ego_box = ego_coords(start_state, config.vehicle)[:4]
    if forecast.pose.shape[0]:
        # Step 0 only: the forecast's corners at every step are computed once, when scored.
        object_boxes = box_corners(forecast.pose[:, 0], forecast.size[:, 0], forecast.size[:, 1])
        touching = quads_intersect(np.broadcast_to(ego_box, object_boxes.shape), object_boxes)
        if touching.any():
            forecast = subset_tracks(forecast, ~touching)
    # Red lights the ego is already inside are ignored too.
    ego_polygon = shapely.Polygon(ego_box)
    keep_light = np.array(
        [
            bool(red) and not ego_polygon.within(polygon)
            for polygon, red in zip(context.light_polygons, red_now, strict=True)
        ],
        dtype=bool,
    )
    red_polygons = list(np.asarray(context.light_polygons, dtype=object)[keep_light])
    # Only the stretch of route the proposals can reach within the horizon matters.
    current = float(
        shapely.line_locate_point(
            shapely.LineString(route_centerline), shapely.Point(start_state[:2])
        )
    )
    reach = (max(float(start_state[State.VX]), speed_limit) + 2.0) * config.pdm_horizon + 50.0
    path = make_path(route_centerline, config.pdm_path_resolution, current - 10.0, current + reach)
    problem = idm_problem(path, start_state, forecast, red_polygons, speed_limit, config)
    return ProposalSetup(start_state, path, forecast, keep_light, problem)


def proposals_from(
    setup: ProposalSetup, stations: np.ndarray, config: ScoringConfig
) -> PdmProposals:
    """Poses of the 15 proposals from their IDM stations (15, S)."""
    offsets = np.repeat(np.asarray(config.pdm_lateral_offsets), len(config.pdm_speed_fractions))
    poses = setup.path.interpolate(stations, offsets[:, None])
    poses[:, 0] = setup.start_state[[State.X, State.Y, State.HEADING]]
    red_steps = np.repeat(setup.keep_light[:, None], stations.shape[1], axis=1)
    return PdmProposals(poses=poses, forecast=setup.forecast, red=red_steps)


def pdm_closed_proposals(
    start_state: np.ndarray,
    route_centerline: np.ndarray,
    speed_limit: float,
    context: MapContext,
    tracks: Tracks,
    red_now: np.ndarray,
    config: ScoringConfig,
) -> PdmProposals:
    """Build the 15 proposals from the current state.

    Args:
        start_state: (11,) current ego state.
        route_centerline: (M, 2) world polyline.
        speed_limit: [m/s]; NaN or <= 0 -> ``pdm_fallback_speed_limit``.
        context: prepared map.
        tracks: objects on the scoring grid (only their state at t = 0 is used).
        red_now: (P,) bool, red lights at t = 0 (held over the horizon).
    """
    setup = proposal_setup(
        start_state, route_centerline, speed_limit, context, tracks, red_now, config
    )
    return proposals_from(setup, idm_rollout([setup.problem], config)[0], config)


def selection_steps(config: ScoringConfig) -> int:
    """Poses of each proposal simulated and scored for the selection: the 4 s proposal
    horizon (41, NAVSIM), or the full trajectory horizon (51) with
    ``pdm_selection_with_history_5s``."""
    if config.pdm_selection_with_history_5s:
        return int(round(config.pdm_horizon / config.dt)) + 1
    return config.num_steps


def select_proposal(
    proposals: PdmProposals,
    states: np.ndarray,
    history: np.ndarray | None,
    context: MapContext,
    config: ScoringConfig,
    timings: dict[str, float] | None = None,
    geometry: RowGeometry | None = None,
) -> PdmClosedResult:
    """Score the simulated proposals (15, S, 11) (EPDMS without EC) and pick the best.

    ``states`` are the proposals' first ``selection_steps(config)`` poses simulated;
    ``history`` (H, 11) enters HC only with ``config.pdm_selection_with_history_5s``
    (NAVSIM's PDM-Closed scores without history: HC 1). Ties go to the lowest index, as
    NAVSIM's argmax. ``geometry``: ``row_geometry`` of ``states`` when already computed.
    ``timings`` (optional) accumulates seconds per metric under "reference_<metric>".
    """
    if not config.pdm_selection_with_history_5s:
        history = None
    rows = evaluate_rows(
        states,
        context,
        proposals.forecast,
        proposals.red,
        history,
        config,
        timings,
        "reference_",
        geometry=geometry,
    )
    ep = ego_progress(rows.progress, rows.multiplier, config)
    weights = (
        config.progress_weight,
        config.ttc_weight,
        config.lane_keeping_weight,
        config.history_comfort_weight,
    )
    weighted = (
        weights[0] * ep + weights[1] * rows.ttc + weights[2] * rows.lk + weights[3] * rows.hc
    ) / sum(weights)
    scores = rows.multiplier * weighted
    return PdmClosedResult(
        proposals=proposals.poses, states=states, scores=scores, best=int(np.argmax(scores))
    )


def pdm_closed(
    start_state: np.ndarray,
    history: np.ndarray | None,
    route_centerline: np.ndarray,
    speed_limit: float,
    context: MapContext,
    tracks: Tracks,
    red_now: np.ndarray,
    config: ScoringConfig,
) -> PdmClosedResult:
    """Run PDM-Closed from the current state (proposals, simulation, selection).

    ``history`` (H, 11) are the logged states before t = 0 (used by HC only with
    ``pdm_selection_with_history_5s``); the other arguments as in
    ``pdm_closed_proposals``.
    """
    proposals = pdm_closed_proposals(
        start_state, route_centerline, speed_limit, context, tracks, red_now, config
    )
    starts = np.broadcast_to(start_state, (len(proposals.poses), len(start_state)))
    poses = proposals.poses[:, : selection_steps(config)]
    states = simulate(starts, [poses], config)[0]
    return select_proposal(proposals, states, history, context, config)


def trajectory_to_plan(
    start_state: np.ndarray, trajectory: np.ndarray, config: ScoringConfig
) -> np.ndarray:
    """World poses at dt (S, 3) -> a planner output (8, 3) at 0.5 ... 4.0 s in the ego frame."""
    index = np.round(np.asarray(config.plan_times) / config.dt).astype(int)
    return absolute_to_relative(start_state[[State.X, State.Y, State.HEADING]], trajectory[index])
