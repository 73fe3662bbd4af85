"""Traffic from SUMO's own engine (libsumo): random trips, logged at 0.1 s.

Every vehicle shares the NAVSIM ego box (`geometry.PACIFICA`), so any of them can be
the ego of a token. Poses are converted on the way in: SUMO's front-bumper position and
clockwise-from-north degrees become rear-axle x, y (m) and yaw (rad, CCW from +x).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from scenes.geometry import PACIFICA, VehicleParams, front_bumper_to_rear_axle, yaw_from_sumo_angle

# SUMO's min gap default for passenger cars (m); sumo.dlr.de/docs/Vehicle_Type_Parameter_Defaults
_MIN_GAP_M = 2.5


@dataclass(frozen=True)
class TrafficConfig:
    """How much traffic to simulate, and for how long.

    duration_s: simulated seconds (logged from t = step_s to duration_s).
    insert_rate_per_s: scheduled departures per second of simulated time (uniform spread).
    min_trip_m: random trips shorter than this (route length, m) are redrawn.
    heading_window_m: yaw from the vehicle's own path over this distance (`path_heading`).
    accel, decel: the cars' SUMO acceleration and braking (m/s^2).
    turn_lateral_accel, turn_yaw_rate: junction lanes get a speed limit so that a car on
      them stays below this lateral acceleration (m/s^2) and yaw rate (rad/s).
    seed: seeds both our trip sampling and SUMO's `--seed`.
    """

    duration_s: float = 60.0
    step_s: float = 0.1  # NAVSIM/nuPlan simulation step (s)
    insert_rate_per_s: float = 1.0
    min_trip_m: float = 150.0
    max_route_tries: int = 20
    # Heading from the chord of the travelled path over this distance (m); 0 = SUMO's angle.
    heading_window_m: float = 8.0
    # The expert drives inside NAVSIM's comfort bounds (EPDMS.md HC table: lon accel
    # (-4.05, 2.40) m/s^2, lat accel 4.89 m/s^2, yaw rate 0.95 rad/s), with a margin.
    accel: float = 2.0
    decel: float = 3.5
    turn_lateral_accel: float = 3.0
    turn_yaw_rate: float = 0.7
    seed: int = 0
    vehicle: VehicleParams = field(default_factory=VehicleParams)

    def __post_init__(self) -> None:
        if not self.duration_s > 0 or not self.step_s > 0:
            raise ValueError(
                f"duration_s={self.duration_s} and step_s={self.step_s} must both be > 0"
            )
        if self.insert_rate_per_s < 0:
            raise ValueError(f"insert_rate_per_s={self.insert_rate_per_s} must be >= 0")


@dataclass(frozen=True)
class Trip:
    """One vehicle's plan: departure time (s) and its route (SUMO edge ids, in order)."""

    depart_s: float
    edges: tuple[str, ...]


@dataclass(frozen=True)
class TrafficLog:
    """Every vehicle and every traffic-light link of one simulation, at `step_s`.

    Arrays (S steps, V vehicles, L light links):
      times        float64 [S]        simulation time after each step (s)
      valid        bool    [S, V]     the vehicle is in the network at that step
      pose         float64 [S, V, 3]  rear-axle x, y (m, map frame) and yaw (rad); NaN if invalid
      speed        float64 [S, V]     longitudinal speed (m/s), NaN if invalid
      accel        float64 [S, V]     longitudinal acceleration (m/s^2), NaN if invalid
      lane         int32   [S, V]     index into `lane_ids`, -1 if invalid
      light_state  uint8   [S, L]     SUMO link state characters (ord of 'r','y','G','g',...)
    Tables:
      vehicle_ids  [V] SUMO vehicle ids; routes [V] the edge sequence each vehicle drove;
      lane_ids     lane id strings referenced by `lane`;
      light_links  [L] (tl id, link index, incoming lane, junction-internal lane, outgoing lane).
    """

    times: np.ndarray
    vehicle_ids: tuple[str, ...]
    routes: tuple[tuple[str, ...], ...]
    valid: np.ndarray
    pose: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    lane: np.ndarray
    lane_ids: tuple[str, ...]
    light_links: tuple[tuple[str, int, str, str, str], ...]
    light_state: np.ndarray
    step_s: float
    vehicle: VehicleParams

    def step_index(self, time_s: float) -> int:
        """Index of the step whose time is `time_s` (s); ValueError if not logged."""
        i = int(round((time_s - self.times[0]) / self.step_s))
        if not (0 <= i < len(self.times)) or abs(self.times[i] - time_s) > 1e-6:
            raise ValueError(
                f"time {time_s} s is not a logged step (log covers {self.times[0]:.1f}.."
                f"{self.times[-1]:.1f} s at {self.step_s} s)"
            )
        return i


def path_heading(
    front: np.ndarray, valid: np.ndarray, fallback: np.ndarray, window_m: float
) -> np.ndarray:
    """Yaw (rad) [S, V] from the direction of travel of each vehicle's front bumper.

    SUMO turns a vehicle's angle at once where a lane's shape has a corner (OSM polylines
    have many), a yaw rate no car has. The heading here is the chord of the vehicle's own
    path from `window_m` / 2 behind to `window_m` / 2 ahead in travelled distance, so it
    turns over a few metres, as steering does. front: [S, V, 2] (m), valid: [S, V];
    fallback: [S, V] yaw used where the vehicle has not yet moved `window_m` / 4.
    """
    out = np.where(valid, fallback, np.nan)
    if window_m <= 0:
        return out
    half = window_m / 2.0
    for vehicle in range(front.shape[1]):
        steps = np.flatnonzero(valid[:, vehicle])
        if len(steps) < 2:
            continue
        path = front[steps, vehicle]
        travelled = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
        )
        # np.interp needs increasing sample points; stops repeat a distance, so nudge them.
        key = travelled + 1e-9 * np.arange(len(travelled))
        ahead = np.clip(travelled + half, 0.0, travelled[-1])
        behind = np.clip(travelled - half, 0.0, travelled[-1])
        chord = np.stack(
            [
                np.interp(ahead, key, path[:, i]) - np.interp(behind, key, path[:, i])
                for i in (0, 1)
            ],
            axis=-1,
        )
        moved = np.linalg.norm(chord, axis=1) >= half / 2.0
        out[steps[moved], vehicle] = np.arctan2(chord[moved, 1], chord[moved, 0])
    return out


def _start_sumo(network_path: str, config: TrafficConfig) -> None:
    import libsumo

    if not os.path.isfile(network_path):
        raise ValueError(f"SUMO network {network_path!r} does not exist; pass a .net.xml path")
    args = [
        "sumo",
        "-n",
        network_path,
        "--step-length",
        str(config.step_s),
        "--seed",
        str(config.seed),
        "--begin",
        "0",
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
        # Vehicles stuck behind a deadlock would be teleported by SUMO; a teleport is a
        # jump in the log, so we keep them in place instead.
        "--time-to-teleport",
        "-1",
        "--collision.action",
        "none",
        # SUMO changes lanes in one step by default: a 3.2 m sideways jump no driver makes.
        # Spread each change over 3 s of lateral motion instead.
        "--lanechange.duration",
        "3",
    ]
    try:
        libsumo.start(args)
    except libsumo.TraCIException as error:
        raise ValueError(
            f"SUMO could not load {network_path!r} as a network ({error}); "
            "pass a SUMO .net.xml file"
        ) from None


def turn_speed_limit(shape: np.ndarray, lateral_accel: float, yaw_rate: float) -> float:
    """Highest speed (m/s) on a polyline [n, 2] (m) keeping v^2 / R <= lateral_accel and
    v / R <= yaw_rate, R the tightest radius over 2 m of arc (inf for a straight line)."""
    from memory_bank.lane_graph import resample_polyline

    points = resample_polyline(np.asarray(shape, dtype=np.float64), 1.0)
    if len(points) < 5:
        return float("inf")
    a, b, c = points[:-4], points[2:-2], points[4:]
    # Circumradius of each triple: |ab| |bc| |ca| / (2 |cross|).
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    sides = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1)
    sides *= np.linalg.norm(c - a, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.where(cross > 1e-9, sides / (2.0 * cross), np.inf).min()
    return float(min(np.sqrt(lateral_accel * radius), yaw_rate * radius))


def _limit_turn_speeds(config: TrafficConfig) -> None:
    import libsumo

    for lane in libsumo.lane.getIDList():
        if not lane.startswith(":") or not _allows_cars(lane):
            continue
        limit = turn_speed_limit(
            np.array(libsumo.lane.getShape(lane)), config.turn_lateral_accel, config.turn_yaw_rate
        )
        if limit < libsumo.lane.getMaxSpeed(lane):
            libsumo.lane.setMaxSpeed(lane, max(limit, 1.0))


def _allows_cars(lane: str) -> bool:
    import libsumo

    allowed = libsumo.lane.getAllowed(lane)
    if allowed:
        return "passenger" in allowed
    return "passenger" not in libsumo.lane.getDisallowed(lane)


def _passenger_edges() -> list[str]:
    import libsumo

    edges = []
    for edge in libsumo.edge.getIDList():
        if edge.startswith(":"):
            continue
        if any(_allows_cars(f"{edge}_{k}") for k in range(libsumo.edge.getLaneNumber(edge))):
            edges.append(edge)
    return sorted(edges)


def _check_route(edges: Sequence[str], known: set[str]) -> None:
    import libsumo

    missing = [e for e in edges if e not in known]
    if missing:
        raise ValueError(
            f"route {list(edges)} uses edges not in the network (or closed to cars): {missing}"
        )
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        successors = {
            link[0].rsplit("_", 1)[0]
            for k in range(libsumo.edge.getLaneNumber(a))
            for link in libsumo.lane.getLinks(f"{a}_{k}")
        }
        if b not in successors:
            raise ValueError(
                f"route leaves the network: no connection from edge {a!r} to {b!r} "
                f"(successors of {a!r}: {sorted(successors)})"
            )


def random_trips(edges: Sequence[str], config: TrafficConfig) -> list[Trip]:
    """Seeded random origin-destination trips routed by SUMO (needs a running libsumo)."""
    import libsumo

    rng = np.random.default_rng(config.seed)
    count = int(np.floor(config.duration_s * config.insert_rate_per_s))
    trips = []
    for i in range(count):
        depart = i / config.insert_rate_per_s
        for _ in range(config.max_route_tries):
            a, b = rng.choice(len(edges), size=2, replace=False)
            route = libsumo.simulation.findRoute(edges[a], edges[b], vType="car")
            if len(route.edges) >= 2 and route.length >= config.min_trip_m:
                trips.append(Trip(depart, tuple(route.edges)))
                break
    return trips


def simulate(
    network_path: str | os.PathLike,
    config: TrafficConfig,
    trips: Sequence[Trip] | None = None,
    *,
    progress: bool = False,
) -> TrafficLog:
    """Run libsumo on `network_path` and log every vehicle and light link at `config.step_s`.

    trips: explicit trips (tests, hand-built scenarios); None draws random trips from
    `config.seed`. Same network, config and trips -> identical log.
    """
    import libsumo
    from libsumo import constants as tc
    from tqdm import tqdm

    network_path = os.fspath(network_path)
    _start_sumo(network_path, config)
    try:
        libsumo.vehicletype.copy("DEFAULT_VEHTYPE", "car")
        libsumo.vehicletype.setLength("car", config.vehicle.length)
        libsumo.vehicletype.setWidth("car", config.vehicle.width)
        libsumo.vehicletype.setMinGap("car", _MIN_GAP_M)
        libsumo.vehicletype.setAccel("car", config.accel)
        libsumo.vehicletype.setDecel("car", config.decel)
        _limit_turn_speeds(config)
        edges = _passenger_edges()
        if len(edges) < 2:
            raise ValueError(f"network {network_path!r} has fewer than 2 edges open to cars")
        if trips is None:
            trips = random_trips(edges, config)
        else:
            known = set(edges)
            for trip in trips:
                _check_route(trip.edges, known)
        vehicle_ids = tuple(f"veh{i}" for i in range(len(trips)))
        column = {v: i for i, v in enumerate(vehicle_ids)}
        for vid, trip in zip(vehicle_ids, trips, strict=True):
            libsumo.route.add(f"route_{vid}", list(trip.edges))
            libsumo.vehicle.add(
                vid,
                f"route_{vid}",
                typeID="car",
                depart=f"{trip.depart_s:.3f}",
                departLane="best",
                departSpeed="max",
            )

        lights = sorted(libsumo.trafficlight.getIDList())
        light_links = []
        for tl in lights:
            for index, links in enumerate(libsumo.trafficlight.getControlledLinks(tl)):
                for incoming, outgoing, via in links:
                    light_links.append((tl, index, incoming, via, outgoing))
        light_offsets = []
        for tl in lights:
            light_offsets.append([i for i, link in enumerate(light_links) if link[0] == tl])

        steps = int(round(config.duration_s / config.step_s))
        n = len(vehicle_ids)
        times = np.zeros(steps)
        pose = np.full((steps, n, 3), np.nan)
        speed = np.full((steps, n), np.nan)
        accel = np.full((steps, n), np.nan)
        lane = np.full((steps, n), -1, dtype=np.int32)
        light_state = np.zeros((steps, len(light_links)), dtype=np.uint8)
        front = np.full((steps, n, 2), np.nan)
        angle = np.full((steps, n), np.nan)
        lane_index: dict[str, int] = {}
        variables = [
            tc.VAR_POSITION,
            tc.VAR_ANGLE,
            tc.VAR_SPEED,
            tc.VAR_ACCELERATION,
            tc.VAR_LANE_ID,
        ]
        for k in tqdm(range(steps), desc="sumo", unit="step", disable=not progress, leave=False):
            libsumo.simulationStep()
            times[k] = libsumo.simulation.getTime()
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vid, variables)
            for vid, values in libsumo.vehicle.getAllSubscriptionResults().items():
                j = column[vid]
                front[k, j] = values[tc.VAR_POSITION]
                angle[k, j] = values[tc.VAR_ANGLE]
                speed[k, j] = values[tc.VAR_SPEED]
                accel[k, j] = values[tc.VAR_ACCELERATION]
                lane[k, j] = lane_index.setdefault(values[tc.VAR_LANE_ID], len(lane_index))
            for tl, positions in zip(lights, light_offsets, strict=True):
                state = libsumo.trafficlight.getRedYellowGreenState(tl)
                for i in positions:
                    light_state[k, i] = ord(state[light_links[i][1]])
        valid = lane >= 0
        yaw = path_heading(front, valid, yaw_from_sumo_angle(angle), config.heading_window_m)
        pose[..., :2] = front_bumper_to_rear_axle(front, yaw, config.vehicle)
        pose[..., 2] = yaw
        routes = tuple(trip.edges for trip in trips)
    finally:
        libsumo.close()
    return TrafficLog(
        times=times,
        vehicle_ids=vehicle_ids,
        routes=routes,
        valid=valid,
        pose=pose,
        speed=speed,
        accel=accel,
        lane=lane,
        lane_ids=tuple(sorted(lane_index, key=lane_index.get)),
        light_links=tuple(light_links),
        light_state=light_state,
        step_s=config.step_s,
        vehicle=config.vehicle,
    )


__all__ = ["PACIFICA", "TrafficConfig", "TrafficLog", "Trip", "random_trips", "simulate"]
