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
    seed: seeds both our trip sampling and SUMO's `--seed`.
    """

    duration_s: float = 60.0
    step_s: float = 0.1  # NAVSIM/nuPlan simulation step (s)
    insert_rate_per_s: float = 1.0
    min_trip_m: float = 150.0
    max_route_tries: int = 20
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
    ]
    try:
        libsumo.start(args)
    except libsumo.TraCIException as error:
        raise ValueError(
            f"SUMO could not load {network_path!r} as a network ({error}); "
            "pass a SUMO .net.xml file"
        ) from None


def _passenger_edges() -> list[str]:
    import libsumo

    edges = []
    for edge in libsumo.edge.getIDList():
        if edge.startswith(":"):
            continue
        lane = f"{edge}_0"
        for k in range(libsumo.edge.getLaneNumber(edge)):
            lane = f"{edge}_{k}"
            allowed = libsumo.lane.getAllowed(lane)
            if (not allowed and "passenger" not in libsumo.lane.getDisallowed(lane)) or (
                "passenger" in allowed
            ):
                edges.append(edge)
                break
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
        yaw = yaw_from_sumo_angle(angle)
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
