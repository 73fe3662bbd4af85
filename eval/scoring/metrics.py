"""The EPDMS sub-metrics of simulated ego states (NAVSIM v2 ``PDMScorer``), batched over rows.

Every function takes simulated states (B, T, 11) on the scoring grid t_k = k dt and
returns one value per row. Map areas use strict point-in-polygon tests (a point on a
boundary is outside), as shapely's ``within``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from time import process_time

import numpy as np
import shapely

from eval.scoring.comfort import history_comfort
from eval.scoring.config import ScoringConfig
from eval.scoring.geometry import (
    CENTER,
    FRONT_LEFT,
    FRONT_RIGHT,
    Tracks,
    bearing,
    candidate_pairs,
    corner_min_max,
    ego_coords,
)
from eval.scoring.inputs import RedLights, Scene
from eval.scoring.simulation import State

# Collision types (nuplan CollisionType).
STOPPED_EGO, STOPPED_TRACK, ACTIVE_FRONT, ACTIVE_REAR, ACTIVE_LATERAL = range(5)


@dataclass(frozen=True, eq=False)
class MapContext:
    """A scene's map prepared once for fast queries.

    Attributes:
        polygons: (N,) prepared polygons (lanes, then roadblocks, intersections, carparks).
        bounds: (N, 4) their bounds (xmin, ymin, xmax, ymax).
        is_lane: (N,) lane or lane connector.
        is_drivable: (N,) roadblock, intersection or carpark.
        is_intersection: (N,).
        on_route: (N,) lane/connector on the route.
        centerline: the route centerline.
        light_polygons: (P,) red-light candidate polygons.
        light_bounds: (P, 4) their bounds.
    """

    polygons: np.ndarray
    bounds: np.ndarray
    is_lane: np.ndarray
    is_drivable: np.ndarray
    is_intersection: np.ndarray
    on_route: np.ndarray
    centerline: shapely.LineString
    light_polygons: np.ndarray
    light_bounds: np.ndarray


def prepare_map(scene: Scene) -> MapContext:
    """Build the ``MapContext`` of a scene."""
    areas = scene.map
    lanes = np.asarray(areas.lanes, dtype=object)
    groups = [
        lanes,
        np.asarray(areas.roadblocks, dtype=object),
        np.asarray(areas.intersections, dtype=object),
        np.asarray(areas.carparks, dtype=object),
    ]
    sizes = [len(g) for g in groups]
    kind = np.repeat(np.arange(4), sizes)
    geometries = np.concatenate(groups) if sum(sizes) else np.empty(0, dtype=object)
    route = set(scene.route.lane_ids)
    on_route = np.zeros(len(geometries), dtype=bool)
    on_route[: sizes[0]] = [lane_id in route for lane_id in areas.lane_ids]
    lights = np.asarray(scene.red_lights.polygons, dtype=object)
    shapely.prepare(geometries)
    return MapContext(
        polygons=geometries,
        bounds=shapely.bounds(geometries).reshape(-1, 4),
        is_lane=kind == 0,
        is_drivable=kind >= 1,
        is_intersection=kind == 2,
        on_route=on_route,
        centerline=shapely.LineString(np.asarray(scene.route.centerline, dtype=np.float64)),
        light_polygons=lights,
        light_bounds=shapely.bounds(lights).reshape(-1, 4),
    )


def red_light_states(lights: RedLights, num_steps: int, dt: float) -> np.ndarray:
    """(P, S) bool: light p red at step k (state of the latest ``lights.times <= k dt``)."""
    red = np.asarray(lights.red, dtype=bool)
    if red.size == 0:
        return np.zeros((len(lights.polygons), num_steps), dtype=bool)
    times = np.asarray(lights.times, dtype=np.float64)
    index = np.searchsorted(times, np.arange(num_steps) * dt + 1e-9, side="right") - 1
    states = red[:, np.clip(index, 0, None)]
    states[:, index < 0] = False
    return states


@dataclass(frozen=True, eq=False)
class EgoAreas:
    """Per row and step (B, T) bools of where the ego box is."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    centre_in_intersection: np.ndarray
    rear_axle_in_intersection: np.ndarray

    def rows(self, index: slice | np.ndarray) -> EgoAreas:
        """The areas of the rows selected by ``index``."""
        return EgoAreas(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


# Point index of the rear axle in the map-area tests (after the 4 corners and the centre).
REAR_AXLE = CENTER + 1


def _in_bounds(xy: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Points (..., 2) inside (or on) boxes (..., 4) (xmin, ymin, xmax, ymax)."""
    x, y = xy[..., 0], xy[..., 1]
    inside_x = (x >= bounds[..., 0]) & (x <= bounds[..., 2])
    return inside_x & (y >= bounds[..., 1]) & (y <= bounds[..., 3])


def ego_areas(states: np.ndarray, coords: np.ndarray, context: MapContext) -> EgoAreas:
    """Classify every ego box against the map (bounding boxes, then exact point tests).

    Args:
        states: (B, T, 11); coords: (B, T, 5, 2) corners and centre.
    """
    batch, steps = states.shape[:2]
    corners = coords[:, :, :4].reshape(-1, 4, 2)
    # Box-level bounding-box candidates in numpy (the corners' box also holds the centre
    # and the rear axle), then exact strict point-in-polygon tests (shapely contains_xy on
    # prepared polygons) for the candidate pairs only.
    x0, x1 = corner_min_max(corners[..., 0])
    y0, y1 = corner_min_max(corners[..., 1])
    bounds = context.bounds
    # Polygons away from every box (outside the boxes' common bounding box) first.
    near = np.flatnonzero(
        (bounds[:, 0] <= x1.max())
        & (bounds[:, 2] >= x0.min())
        & (bounds[:, 1] <= y1.max())
        & (bounds[:, 3] >= y0.min())
    )
    near_bounds = bounds[near]
    overlap = (
        (x0[:, None] <= near_bounds[None, :, 2])
        & (x1[:, None] >= near_bounds[None, :, 0])
        & (y0[:, None] <= near_bounds[None, :, 3])
        & (y1[:, None] >= near_bounds[None, :, 1])
    )
    pair_box, pair_near = np.nonzero(overlap)
    pair_polygon = near[pair_near]
    # Only the tests a flag below reads: corners against every polygon, the centre against
    # on-route lanes and intersections, the rear axle against intersections; and only
    # points inside the polygon's bounds (a point outside them is never strictly inside).
    points = np.concatenate([coords[:, :, :5], states[:, :, None, :2]], axis=2).reshape(-1, 6, 2)
    wanted = np.ones((len(near), 6), dtype=bool)
    wanted[:, CENTER] = (context.on_route | context.is_intersection)[near]
    wanted[:, REAR_AXLE] = context.is_intersection[near]
    pair_xy = points[pair_box]  # (pairs, 6, 2)
    tested = wanted[pair_near] & _in_bounds(pair_xy, near_bounds[pair_near][:, None])
    pair, which = np.nonzero(tested)
    box_index, polygon_index, xy = pair_box[pair], pair_polygon[pair], pair_xy[pair, which]
    inside = shapely.contains_xy(context.polygons[polygon_index], xy[:, 0], xy[:, 1])
    box_index, which, polygon_index = box_index[inside], which[inside], polygon_index[inside]
    num_polygons = len(context.is_lane)
    num_boxes = batch * steps

    corner = which < 4
    lane_hits = corner & context.is_lane[polygon_index]
    # Sparse counts of corners per (box, lane): lanes touched, and whether one holds all 4.
    pairs, corners_in = np.unique(
        box_index[lane_hits] * num_polygons + polygon_index[lane_hits], return_counts=True
    )
    pair_box = pairs // num_polygons
    touched = np.bincount(pair_box, minlength=num_boxes) > 1
    holds_all = np.bincount(pair_box[corners_in == 4], minlength=num_boxes) > 0
    multiple_lanes = touched & ~holds_all

    drivable_hits = corner & context.is_drivable[polygon_index]
    covered = np.zeros(num_boxes * 4, dtype=bool)
    covered[box_index[drivable_hits] * 4 + which[drivable_hits]] = True
    covered = covered.reshape(num_boxes, 4)
    non_drivable = ~(covered[:, 0] & covered[:, 1] & covered[:, 2] & covered[:, 3])

    centre = which == CENTER
    on_route = np.zeros(num_boxes, dtype=bool)
    route_hits = centre & context.on_route[polygon_index]
    on_route[box_index[route_hits]] = True

    in_intersection = context.is_intersection[polygon_index]
    centre_junction = np.zeros(num_boxes, dtype=bool)
    centre_junction[box_index[centre & in_intersection]] = True
    rear_junction = np.zeros(num_boxes, dtype=bool)
    rear_junction[box_index[(which == REAR_AXLE) & in_intersection]] = True

    shape = (batch, steps)
    return EgoAreas(
        multiple_lanes=multiple_lanes.reshape(shape),
        non_drivable=non_drivable.reshape(shape),
        oncoming=~on_route.reshape(shape),
        centre_in_intersection=centre_junction.reshape(shape),
        rear_axle_in_intersection=rear_junction.reshape(shape),
    )


def segments_hit_quads(start: np.ndarray, end: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Do segments start-end (N, 2) touch or cross convex quads (N, 4, 2)? (N,) bool.

    Separating-axis test on the quad's two edge normals and the segment's normal.
    """
    segment = np.stack([start, end], axis=1)  # (N, 2, 2)
    axes = np.stack([quads[:, 1] - quads[:, 0], quads[:, 2] - quads[:, 1], end - start], axis=1)
    normals = np.stack([-axes[..., 1], axes[..., 0]], axis=-1)  # (N, 3, 2)
    proj_segment = np.einsum("npi,nai->nap", segment, normals)
    proj_quad = np.einsum("nqi,nai->naq", quads, normals)
    separated = (proj_segment.max(-1) < proj_quad.min(-1)) | (
        proj_quad.max(-1) < proj_segment.min(-1)
    )
    return ~separated.any(axis=1)


def no_at_fault_collision(
    states: np.ndarray,
    coords: np.ndarray,
    tracks: Tracks,
    areas: EgoAreas,
    config: ScoringConfig,
) -> np.ndarray:
    """NC (B,) in {0, 0.5, 1}: contacts typed and judged as NAVSIM does.

    Per row, objects are visited in time order; a non-at-fault contact makes the object
    ignored afterwards, an at-fault one scores 0 (agents) or 0.5 (static objects).
    """
    batch, steps = states.shape[:2]
    scores = np.ones(batch)
    object_corners = tracks.corners[:, :steps]
    rows, times, objects = candidate_pairs(
        coords[:, :, :4], object_corners, tracks.valid[:, :steps]
    )
    if len(rows) == 0:
        return scores
    # Walking the contacts in time order, an object's first contact decides: not at fault
    # -> ignored afterwards; at fault -> its cost (the same for all its later contacts).
    # So only the first contacts are typed (nuplan collision_utils order), all at once.
    first = _first_contacts(rows, objects, len(tracks.ids))
    rows, times, objects = rows[first], times[first], objects[first]
    ego = states[rows, times]
    speed = np.hypot(ego[:, State.VX], ego[:, State.VY])
    track_stopped = tracks.is_static[objects] | (
        tracks.first_speed[objects] <= config.stopped_speed_threshold
    )
    behind = bearing(ego, tracks.pose[objects, times, :2]) > np.deg2rad(
        config.agent_behind_angle_deg
    )
    front = segments_hit_quads(
        coords[rows, times, FRONT_LEFT],
        coords[rows, times, FRONT_RIGHT],
        object_corners[objects, times],
    )
    kind = np.select(
        [speed <= config.stopped_speed_threshold, track_stopped, behind, front],
        [STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT],
        default=ACTIVE_LATERAL,
    )
    off_lane = areas.multiple_lanes[rows, times] | areas.non_drivable[rows, times]
    at_fault = (
        (kind == ACTIVE_FRONT) | (kind == STOPPED_TRACK) | ((kind == ACTIVE_LATERAL) & off_lane)
    )
    value = np.where(
        tracks.is_agent[objects], config.agent_collision_score, config.static_collision_score
    )
    np.minimum.at(scores, rows[at_fault], value[at_fault])
    return scores


def _first_contacts(rows: np.ndarray, objects: np.ndarray, num_objects: int) -> np.ndarray:
    """Indices of the first (row, object) occurrence in arrays already in time order."""
    _, first = np.unique(rows * max(num_objects, 1) + objects, return_index=True)
    return first


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC (B,) in {0, 1}: 0 if any corner leaves the drivable area at any step."""
    return (~areas.non_drivable.any(axis=1)).astype(np.float64)


def driving_direction_compliance(
    coords: np.ndarray, areas: EgoAreas, config: ScoringConfig
) -> np.ndarray:
    """DDC (B,) in {0, 0.5, 1} from the oncoming progress over any 1 s window."""
    centre = coords[:, :, CENTER]
    progress = np.zeros(centre.shape[:2])
    progress[:, 1:] = np.linalg.norm(np.diff(centre, axis=1), axis=-1)
    counted = areas.oncoming
    if config.driving_direction_skip_intersections:
        counted = counted & ~areas.centre_in_intersection
    progress[~counted] = 0.0
    horizon = int(round(config.driving_direction_horizon / config.dt))
    cumulative = np.concatenate([np.zeros((len(progress), 1)), np.cumsum(progress, axis=1)], 1)
    steps = np.arange(progress.shape[1])
    start = np.maximum(0, steps - horizon)
    window = cumulative[:, steps + 1] - cumulative[:, start]  # sum over [t - horizon, t]
    worst = window.max(axis=1)
    return np.where(
        worst < config.driving_direction_compliance_threshold,
        1.0,
        np.where(worst < config.driving_direction_violation_threshold, 0.5, 0.0),
    )


def traffic_light_compliance(
    coords: np.ndarray, context: MapContext, red: np.ndarray
) -> np.ndarray:
    """TLC (B,) in {0, 1}: 0 if the ego box touches a red-light polygon while red.

    Args:
        coords: (B, T, 5, 2); red: (P, >=T) bool light states per step.
    """
    batch, steps = coords.shape[:2]
    scores = np.ones(batch)
    if len(context.light_polygons) == 0 or not red.any():
        return scores
    corners = coords[:, :, :4]
    low, high = corners.min(axis=2), corners.max(axis=2)  # (B, T, 2)
    bounds = context.light_bounds
    overlap = (
        (low[:, :, None, 0] <= bounds[None, None, :, 2])
        & (high[:, :, None, 0] >= bounds[None, None, :, 0])
        & (low[:, :, None, 1] <= bounds[None, None, :, 3])
        & (high[:, :, None, 1] >= bounds[None, None, :, 1])
        & red[None, :, :steps].transpose(0, 2, 1)
    )
    rows, times, lights = np.nonzero(overlap)
    if len(rows) == 0:
        return scores
    boxes = shapely.polygons(corners[rows, times])
    hit = shapely.intersects(boxes, context.light_polygons[lights])
    scores[np.unique(rows[hit])] = 0.0
    return scores


def raw_progress(coords: np.ndarray, context: MapContext) -> np.ndarray:
    """Progress (B,) [m] of the box centre along the route centerline, clipped at 0."""
    centre = coords[:, [0, -1], CENTER]  # (B, 2, 2)
    located = shapely.line_locate_point(context.centerline, shapely.points(centre))
    return np.clip(located[:, 1] - located[:, 0], 0.0, None)


def time_to_collision(
    states: np.ndarray,
    coords: np.ndarray,
    tracks: Tracks,
    areas: EgoAreas,
    config: ScoringConfig,
) -> np.ndarray:
    """TTC (B,) in {0, 1}: boxes projected ahead at constant speed for 0 ... 0.9 s."""
    batch, steps = states.shape[:2]
    offsets = np.asarray(config.ttc_future_steps)
    evaluated = steps - int(offsets.max())
    scores = np.ones(batch)
    if tracks.pose.shape[0] == 0 or evaluated <= 0:
        return scores
    speeds = np.hypot(states[..., State.VX], states[..., State.VY])
    heading = states[..., State.HEADING]
    velocity = np.stack([np.cos(heading) * speeds, np.sin(heading) * speeds], axis=-1)
    moved = (
        coords[:, :evaluated, None, :4]
        + velocity[:, :evaluated, None, None, :] * (offsets * config.dt)[None, None, :, None, None]
    )  # (B, E, K, 4, 2)
    target = np.arange(evaluated)[:, None] + offsets[None, :]  # (E, K)
    object_corners = tracks.corners[:, target]  # (A, E, K, 4, 2)
    object_valid = tracks.valid[:, target]
    num_offsets = len(offsets)
    rows, flat, objects = candidate_pairs(
        moved.reshape(batch, -1, 4, 2),
        object_corners.reshape(len(tracks.ids), -1, 4, 2),
        object_valid.reshape(len(tracks.ids), -1),
    )
    time, which = np.divmod(flat, num_offsets)
    # In time order, contacts while the ego is (nearly) stopped are skipped; an object's
    # first other contact decides: a violation scores 0, otherwise it is ignored afterwards.
    # So only those first contacts are judged.
    moving = np.flatnonzero(speeds[rows, time] >= config.ttc_stopped_speed_threshold)
    first = moving[_first_contacts(rows[moving], objects[moving], len(tracks.ids))]
    rows, time, which, objects = rows[first], time[first], which[first], objects[first]
    angle = bearing(states[rows, time], tracks.pose[objects, time + offsets[which], :2])
    risky_area = (
        areas.multiple_lanes[rows, time]
        | areas.non_drivable[rows, time]
        | areas.rear_axle_in_intersection[rows, time]
    )
    violation = (angle < np.deg2rad(config.agent_ahead_angle_deg)) | (
        risky_area & ~(angle > np.deg2rad(config.agent_behind_angle_deg))
    )
    scores[rows[violation]] = 0.0
    return scores


# Point-segment pairs up to which LK's distances are computed in numpy (GEOS beyond).
NUMPY_DISTANCE_PAIRS = 200_000


def farther_than(centerline: shapely.LineString, points: np.ndarray, limit: float) -> np.ndarray:
    """Whether each point (..., 2) lies more than ``limit`` [m] from ``centerline``: bool
    (...), the answer of ``shapely.distance(centerline, point) > limit``.

    Only the stretch of the line from its first to its last segment within ``limit + 1``
    m of the points' bounding box can hold the nearest segment of a point within the
    limit, and GEOS takes the minimum over segments, so that stretch gives the same
    answers. Distances to it are computed in numpy; the few points within a rounding
    tolerance (1e-6 m) of the limit are decided by GEOS on the stretch.
    """
    shape = points.shape[:-1]
    flat = points.reshape(-1, 2)
    vertices = shapely.get_coordinates(centerline)
    margin = limit + 1.0
    low, high = flat.min(axis=0) - margin, flat.max(axis=0) + margin
    start, end = vertices[:-1], vertices[1:]
    near = np.flatnonzero(
        (np.maximum(start, end) >= low).all(axis=1) & (np.minimum(start, end) <= high).all(axis=1)
    )
    if len(near) == 0:
        return np.ones(shape, dtype=bool)
    first, last = near[0], near[-1] + 1
    line = centerline
    if first > 0 or last < len(start):
        line = shapely.LineString(vertices[first : last + 1])
    if len(flat) * (last - first) > NUMPY_DISTANCE_PAIRS:
        return (shapely.distance(line, shapely.points(flat)) > limit).reshape(shape)
    origin, segment = start[first:last], end[first:last] - start[first:last]  # (S, 2)
    length2 = np.sum(segment**2, axis=-1)
    relative = flat[:, None, :] - origin[None]  # (N, S, 2)
    along = np.sum(relative * segment, axis=-1) / np.where(length2 > 0, length2, 1.0)
    offset = relative - np.clip(along, 0.0, 1.0)[..., None] * segment
    distance = np.sqrt(np.sum(offset**2, axis=-1).min(axis=1))
    beyond = distance > limit
    tolerance = 1e-6 + 1e-11 * float(np.abs(flat).max())
    unsure = np.flatnonzero(np.abs(distance - limit) <= tolerance)
    if len(unsure):
        beyond[unsure] = shapely.distance(line, shapely.points(flat[unsure])) > limit
    return beyond.reshape(shape)


def lane_keeping(
    coords: np.ndarray, context: MapContext, areas: EgoAreas, config: ScoringConfig
) -> np.ndarray:
    """LK (B,) in {0, 1}: 0 after 2 s (20 steps) in a row > 0.5 m off the centerline.

    Steps with the box centre inside an intersection are skipped without resetting
    the count.
    """
    exceeds = farther_than(
        context.centerline, coords[:, :, CENTER], config.lane_keeping_deviation_limit
    )
    required = int(np.ceil(config.lane_keeping_horizon_window / config.dt - 1e-9))
    # Run length of off-centre steps: steps outside intersections count (exceeding) or
    # reset it (not exceeding); steps inside carry it unchanged.
    outside = ~areas.centre_in_intersection
    counted = np.cumsum(outside & exceeds, axis=1)
    at_reset = np.maximum.accumulate(np.where(outside & ~exceeds, counted, 0), axis=1)
    run = counted - at_reset
    return np.where((run >= required).any(axis=1), 0.0, 1.0)


@dataclass(frozen=True)
class RowMetrics:
    """Sub-metrics per row before EP normalisation (each (B,))."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    progress: np.ndarray
    ttc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray

    @property
    def multiplier(self) -> np.ndarray:
        """NC x DAC x DDC x TLC (B,)."""
        return self.nc * self.dac * self.ddc * self.tlc

    def rows(self, index: slice) -> RowMetrics:
        """The metrics of the rows selected by ``index``."""
        return RowMetrics(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@dataclass(frozen=True, eq=False)
class RowGeometry:
    """What the sub-metrics read of simulated states (B, T, 11) that depends on the map
    alone, not on the objects, the lights or the history: the ego boxes, their map areas,
    and DAC, DDC, raw progress and LK (each (B,)). Rows are independent, so the rows of
    several evaluations can be computed in one call and selected afterwards."""

    states: np.ndarray
    coords: np.ndarray
    areas: EgoAreas
    dac: np.ndarray
    ddc: np.ndarray
    progress: np.ndarray
    lk: np.ndarray

    def rows(self, index: slice | np.ndarray) -> RowGeometry:
        """The geometry of the rows selected by ``index``."""
        return RowGeometry(
            **{
                f.name: getattr(self, f.name).rows(index)
                if f.name == "areas"
                else getattr(self, f.name)[index]
                for f in fields(self)
            }
        )


def stage_clock(timings: dict[str, float] | None) -> float:
    """CPU seconds now when ``timings`` are collected, else 0 (the clock is not read)."""
    return process_time() if timings is not None else 0.0


def _ticker(timings: dict[str, float] | None, prefix: str):
    def tick(name: str, start: float) -> float:
        if timings is None:
            return 0.0
        now = process_time()
        timings[prefix + name] = timings.get(prefix + name, 0.0) + now - start
        return now

    return tick


def row_geometry(
    states: np.ndarray,
    context: MapContext,
    config: ScoringConfig,
    timings: dict[str, float] | None = None,
    prefix: str = "",
) -> RowGeometry:
    """The map-only part of ``evaluate_rows`` for states (B, T, 11) (``timings`` as
    there)."""
    tick = _ticker(timings, prefix)
    start = stage_clock(timings)
    coords = ego_coords(states, config.vehicle)
    areas = ego_areas(states, coords, context)
    start = tick("map_areas", start)
    dac = drivable_area_compliance(areas)
    ddc = driving_direction_compliance(coords, areas, config)
    start = tick("dac_ddc", start)
    progress = raw_progress(coords, context)
    start = tick("ep", start)
    lk = lane_keeping(coords, context, areas, config)
    tick("lk", start)
    return RowGeometry(states, coords, areas, dac, ddc, progress, lk)


def evaluate_rows(
    states: np.ndarray,
    context: MapContext,
    tracks: Tracks,
    red: np.ndarray,
    history: np.ndarray | None,
    config: ScoringConfig,
    timings: dict[str, float] | None = None,
    prefix: str = "",
    with_history: np.ndarray | None = None,
    geometry: RowGeometry | None = None,
) -> RowMetrics:
    """All per-row sub-metrics of simulated states (B, T, 11).

    ``tracks`` and ``red`` must cover the T steps; ``history`` (H, 11) are the logged
    states before t = 0 used by HC, for the rows where ``with_history`` (B,) bool is
    True (None: all rows). ``geometry``: ``row_geometry`` of these states when already
    computed (None: computed here). ``timings`` (optional) accumulates seconds per stage
    under ``prefix + stage``.
    """
    if geometry is None:
        geometry = row_geometry(states, context, config, timings, prefix)
    tick = _ticker(timings, prefix)
    coords, areas = geometry.coords, geometry.areas
    start = stage_clock(timings)
    nc = no_at_fault_collision(states, coords, tracks, areas, config)
    start = tick("nc", start)
    tlc = traffic_light_compliance(coords, context, red)
    start = tick("tlc", start)
    ttc = time_to_collision(states, coords, tracks, areas, config)
    start = tick("ttc", start)
    if with_history is None or history is None or with_history.all():
        hc = history_comfort(states, history, config)
    else:
        hc = np.ones(len(states))
        hc[with_history] = history_comfort(states[with_history], history, config)
        hc[~with_history] = history_comfort(states[~with_history], None, config)
    tick("hc", start)
    return RowMetrics(
        nc=nc,
        dac=geometry.dac,
        ddc=geometry.ddc,
        tlc=tlc,
        progress=geometry.progress,
        ttc=ttc,
        lk=geometry.lk,
        hc=hc,
    )


def ego_progress(progress: np.ndarray, multiplier: np.ndarray, config: ScoringConfig) -> np.ndarray:
    """EP (B,) of rows scored together (NAVSIM's ``_aggregate_pdm_scores``).

    The normaliser is the best progress x multiplier over the rows; each row's raw
    progress (not weighted by its multiplier) over it, clipped to [0, 1]. When the
    normaliser is within ``progress_distance_threshold`` (5 m) every row gets 1.
    """
    best = (progress * multiplier).max()
    if best > config.progress_distance_threshold:
        return np.clip(progress / best, 0.0, 1.0)
    return np.ones(len(progress))


__all__ = [
    "EgoAreas",
    "MapContext",
    "RowGeometry",
    "RowMetrics",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_areas",
    "ego_progress",
    "evaluate_rows",
    "lane_keeping",
    "no_at_fault_collision",
    "prepare_map",
    "raw_progress",
    "red_light_states",
    "row_geometry",
    "time_to_collision",
    "traffic_light_compliance",
]
