"""The road map of a SUMO network in nuPlan's terms, with shapely polygons.

nuPlan concept -> SUMO (SCENES.md):
  LANE            normal lane (``LaneGraph`` lane with ``is_connector`` False)
  LANE_CONNECTOR  junction-internal lane (``:J_...``)
  ROADBLOCK       edge (normal or internal): union of its lane polygons
  INTERSECTION    junction ``shape`` polygon
  CROSSWALK       crossing edge (lane shape buffered by half its width)
  red light       the connector (internal lane) of a traffic-light link whose state is 'r'
Lane polygons are centerlines buffered by half the lane width (flat caps). Only lanes that
allow passenger cars are kept (the lane graph's rule). The lanes themselves come from
``roads.LaneGraph.from_sumo``; this module adds the polygons and junction facts.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence

import numpy as np
import shapely
import shapely.ops
from shapely import STRtree

from roads.lane_graph import LaneGraph
from roads.networks import read_network

# Stop lines are drawn as a band this deep (m) at the end of a lane that meets a light or stop.
STOP_LINE_DEPTH_M = 0.5
# Junction types whose approaches carry a stop line (SUMO junction "type" attribute).
_STOP_JUNCTIONS = ("traffic_light", "traffic_light_right_on_red", "allway_stop", "priority_stop")


@dataclasses.dataclass(frozen=True)
class LightLink:
    """One traffic-light link: light `tl`, its `index` in the light's state string, the
    incoming lane, the governed connector (junction-internal lane) and the outgoing lane."""

    tl: str
    index: int
    incoming: str
    connector: str
    outgoing: str


@dataclasses.dataclass(frozen=True, eq=False)
class RoadMap:
    """A road network's lanes, polygons and junction facts (map frame, metres).

    L lanes (the lane graph's order), R roadblocks, J intersections, C crosswalks, K light links.

    Attributes:
      graph: the ``roads.LaneGraph`` (centerlines, successors, speed limits, widths).
      lane_polygons: shapely Polygon [L] (object array), centerline buffered by width / 2.
      lane_roadblock: int64 [L], roadblock index of each lane.
      roadblock_ids: str [R], SUMO edge ids (internal edges ``:J_k`` are roadblock connectors).
      roadblock_polygons: shapely Polygon [R], union of the roadblock's lane polygons.
      roadblock_is_connector: bool [R], True for junction-internal edges.
      intersection_ids: str [J], SUMO junction ids; intersection_polygons: shapely [J].
      crosswalk_ids: str [C]; crosswalk_polygons: shapely [C].
      stop_line_polygons: shapely [S], bands at the ends of lanes that meet a light or a stop
        sign; stop_line_lane: int64 [S], the lane each belongs to.
      light_links: [K] :class:`LightLink`, ordered by (tl, index, connector);
        light_connector: int64 [K], lane index of each link's connector (-1 if the link has
        no internal lane or it is closed to cars).
      bounds: float64 [4], (xmin, ymin, xmax, ymax) of all polygons.
      projection, net_offset: the map frame (SUMO ``projParameter``; ``netOffset`` in metres,
        map = projected + offset).
      source: file name of the network.
    """

    graph: LaneGraph
    lane_polygons: np.ndarray
    lane_roadblock: np.ndarray
    roadblock_ids: np.ndarray
    roadblock_polygons: np.ndarray
    roadblock_is_connector: np.ndarray
    intersection_ids: np.ndarray
    intersection_polygons: np.ndarray
    crosswalk_ids: np.ndarray
    crosswalk_polygons: np.ndarray
    stop_line_polygons: np.ndarray
    stop_line_lane: np.ndarray
    light_links: tuple[LightLink, ...]
    light_connector: np.ndarray
    bounds: np.ndarray
    projection: str
    net_offset: np.ndarray
    source: str

    # ---------------------------------------------------------------------------- builder

    @classmethod
    def from_sumo(cls, path: str | os.PathLike) -> RoadMap:
        """Read a SUMO ``.net.xml`` (lanes through ``LaneGraph.from_sumo``, the rest here).

        Raises ValueError if the file does not exist or is not a SUMO network.
        """
        path = pathlib.Path(path)
        root = read_network(path)
        graph = LaneGraph.from_sumo(path, root=root)
        if graph.num_lanes == 0:
            raise ValueError(f"{path} has no lanes open to passenger cars")
        return _build(graph, root)

    # ---------------------------------------------------------------------------- queries

    @functools.cached_property
    def lane_index(self) -> dict[str, int]:
        """Lane id -> lane index."""
        return self.graph.lane_index

    @functools.cached_property
    def roadblock_index(self) -> dict[str, int]:
        """Roadblock (edge) id -> roadblock index."""
        return {str(r): i for i, r in enumerate(self.roadblock_ids)}

    @functools.cached_property
    def _lane_tree(self) -> STRtree:
        return STRtree(self.lane_polygons)

    @functools.cached_property
    def _drivable_tree(self) -> STRtree:
        return STRtree(np.concatenate([self.roadblock_polygons, self.intersection_polygons]))

    def lanes_at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which lane polygons strictly contain which points.

        xy: [n, 2] (m). Returns (point index int64 [k], lane index int64 [k]) pairs.
        """
        points = shapely.points(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        point, lane = self._lane_tree.query(points, predicate="within")
        return point.astype(np.int64), lane.astype(np.int64)

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """bool [n]: point strictly inside some roadblock or intersection polygon."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        point, _ = self._drivable_tree.query(shapely.points(xy), predicate="within")
        out = np.zeros(len(xy), dtype=bool)
        out[point] = True
        return out

    def route_from_edges(self, edges: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Route lanes and roadblocks of a SUMO edge route.

        Roadblocks are the route's edges in order with, between two consecutive edges, the
        internal edges whose connectors join them. Returns (lane indices int64 [k], roadblock
        indices int64 [m]), both in route order. ValueError if an edge is unknown or two
        consecutive edges are not connected (the route leaves the network).
        """
        unknown = [e for e in edges if e not in self.roadblock_index]
        if unknown:
            raise ValueError(f"route uses edges that are not in {self.source}: {unknown}")
        blocks: list[int] = []
        for i, edge in enumerate(edges):
            blocks.append(self.roadblock_index[edge])
            if i + 1 < len(edges):
                joining = self._connectors_between(edge, edges[i + 1])
                if not joining and not self._adjacent(edge, edges[i + 1]):
                    raise ValueError(
                        f"route leaves the network: no connection from {edge!r} to "
                        f"{edges[i + 1]!r} in {self.source}"
                    )
                for lane in joining:
                    block = int(self.lane_roadblock[lane])
                    if block not in blocks:
                        blocks.append(block)
        blocks_array = np.asarray(blocks, dtype=np.int64)
        order = {b: k for k, b in enumerate(blocks)}
        lanes = np.flatnonzero(np.isin(self.lane_roadblock, blocks_array))
        lanes = lanes[
            np.argsort([order[int(self.lane_roadblock[j])] for j in lanes], kind="stable")
        ]
        return lanes.astype(np.int64), blocks_array

    def _adjacent(self, a: str, b: str) -> bool:
        lanes_a = np.flatnonzero(self.lane_roadblock == self.roadblock_index[a])
        block_b = self.roadblock_index[b]
        return any(
            int(self.lane_roadblock[s]) == block_b
            for j in lanes_a
            for s in self.graph.successors_of(j)
        )

    def _connectors_between(self, a: str, b: str) -> list[int]:
        """Connector lanes on paths from edge `a`'s lanes to edge `b`'s lanes."""
        block_b = self.roadblock_index[b]
        found: set[int] = set()
        for start in np.flatnonzero(self.lane_roadblock == self.roadblock_index[a]):
            stack = [(int(s), (int(s),)) for s in self.graph.successors_of(start)]
            while stack:
                lane, path = stack.pop()
                if int(self.lane_roadblock[lane]) == block_b:
                    found.update(path[:-1])
                elif self.graph.is_connector[lane] and len(path) < 8:
                    stack.extend((int(s), path + (int(s),)) for s in self.graph.successors_of(lane))
        return sorted(found)


def _polygon(points: np.ndarray) -> shapely.Polygon | None:
    if len(points) < 3:
        return None
    polygon = shapely.make_valid(shapely.Polygon(points))
    if polygon.is_empty or polygon.area <= 0:
        return None
    if polygon.geom_type != "Polygon":
        parts = [g for g in getattr(polygon, "geoms", []) if g.geom_type == "Polygon"]
        if not parts:
            return None
        polygon = max(parts, key=lambda g: g.area)
    return polygon


def _shape(text: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], dtype=np.float64)


def lane_polygon(graph: LaneGraph, lane: int) -> shapely.Polygon:
    """The lane's polygon: its centerline buffered by half its width, flat ends (SCENES.md);
    a one-point centerline is stretched by 1 mm first."""
    line = graph.centerline(lane)
    if len(line) < 2:
        line = np.vstack([line, line + 1e-3])
    return shapely.buffer(
        shapely.LineString(line), float(graph.width[lane]) / 2.0, cap_style="flat"
    )


def roadblocks(graph: LaneGraph) -> tuple[list[str], np.ndarray]:
    """(roadblock ids: the graph's edge ids, sorted; int64 [L] each lane's roadblock index)."""
    roadblock_ids = sorted(set(graph.edge_ids.tolist()))
    block_index = {r: i for i, r in enumerate(roadblock_ids)}
    lane_roadblock = np.array([block_index[str(e)] for e in graph.edge_ids], dtype=np.int64)
    return roadblock_ids, lane_roadblock


def _build(graph: LaneGraph, root: ElementTree.Element) -> RoadMap:
    lane_polygons = np.empty(graph.num_lanes, dtype=object)
    for lane in range(graph.num_lanes):
        lane_polygons[lane] = lane_polygon(graph, lane)

    roadblock_ids, lane_roadblock = roadblocks(graph)
    roadblock_polygons = np.empty(len(roadblock_ids), dtype=object)
    for i in range(len(roadblock_ids)):
        roadblock_polygons[i] = shapely.union_all(lane_polygons[lane_roadblock == i])
    roadblock_is_connector = np.array([r.startswith(":") for r in roadblock_ids], dtype=bool)

    junction_type: dict[str, str] = {}
    intersection_ids, intersection_polygons = [], []
    for junction in root.iter("junction"):
        jid, jtype = junction.get("id", ""), junction.get("type", "")
        junction_type[jid] = jtype
        if jtype == "internal" or not junction.get("shape"):
            continue
        polygon = _polygon(_shape(junction.get("shape", "")))
        if polygon is not None:
            intersection_ids.append(jid)
            intersection_polygons.append(polygon)

    crosswalk_ids, crosswalk_polygons = [], []
    edge_to_junction: dict[str, str] = {}
    for edge in root.iter("edge"):
        function = edge.get("function", "normal")
        if function == "normal":
            edge_to_junction[edge.get("id", "")] = edge.get("to", "")
        if function != "crossing":
            continue
        for lane in edge.iter("lane"):
            line = _shape(lane.get("shape", ""))
            if len(line) >= 2:
                width = float(lane.get("width", 4.0))
                crosswalk_ids.append(edge.get("id", ""))
                crosswalk_polygons.append(
                    shapely.buffer(shapely.LineString(line), width / 2.0, cap_style="flat")
                )

    lane_index = graph.lane_index
    links = []
    for connection in root.iter("connection"):
        tl = connection.get("tl")
        if tl is None:
            continue
        links.append(
            LightLink(
                tl=tl,
                index=int(connection.get("linkIndex", -1)),
                incoming=f"{connection.get('from')}_{connection.get('fromLane')}",
                connector=connection.get("via", ""),
                outgoing=f"{connection.get('to')}_{connection.get('toLane')}",
            )
        )
    links.sort(key=lambda k: (k.tl, k.index, k.connector))
    light_connector = np.array([lane_index.get(k.connector, -1) for k in links], dtype=np.int64)

    # Stop lines: ends of normal lanes entering a signalised or stop-controlled junction.
    controlled = {k.incoming for k in links}
    stop_polygons, stop_lanes = [], []
    for lane in range(graph.num_lanes):
        if graph.is_connector[lane]:
            continue
        lane_id = str(graph.lane_ids[lane])
        jtype = junction_type.get(edge_to_junction.get(str(graph.edge_ids[lane]), ""), "")
        if lane_id not in controlled and jtype not in _STOP_JUNCTIONS:
            continue
        line = graph.centerline(lane)
        arc = graph.vertex_arclength[graph.vertex_offsets[lane] : graph.vertex_offsets[lane + 1]]
        if arc[-1] < 2 * STOP_LINE_DEPTH_M:
            continue
        tail = shapely.ops.substring(shapely.LineString(line), arc[-1] - STOP_LINE_DEPTH_M, arc[-1])
        stop_polygons.append(shapely.buffer(tail, float(graph.width[lane]) / 2.0, cap_style="flat"))
        stop_lanes.append(lane)

    def objects(items: list) -> np.ndarray:
        out = np.empty(len(items), dtype=object)
        out[:] = items
        return out

    everything = np.concatenate([lane_polygons, objects(intersection_polygons)])
    bounds = np.asarray(shapely.total_bounds(everything), dtype=np.float64)
    return RoadMap(
        graph=graph,
        lane_polygons=lane_polygons,
        lane_roadblock=lane_roadblock,
        roadblock_ids=np.array(roadblock_ids, dtype=str),
        roadblock_polygons=roadblock_polygons,
        roadblock_is_connector=roadblock_is_connector,
        intersection_ids=np.array(intersection_ids, dtype=str),
        intersection_polygons=objects(intersection_polygons),
        crosswalk_ids=np.array(crosswalk_ids, dtype=str),
        crosswalk_polygons=objects(crosswalk_polygons),
        stop_line_polygons=objects(stop_polygons),
        stop_line_lane=np.array(stop_lanes, dtype=np.int64),
        light_links=tuple(links),
        light_connector=light_connector,
        bounds=bounds,
        projection=graph.projection,
        net_offset=np.asarray(graph.net_offset, dtype=np.float64),
        source=graph.source,
    )


__all__ = ["LightLink", "RoadMap", "STOP_LINE_DEPTH_M", "lane_polygon", "roadblocks"]
