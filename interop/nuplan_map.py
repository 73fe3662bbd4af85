"""nuPlan GeoPackage maps, both ways: ``roads.RoadMap`` -> ``map.gpkg`` and back.

The layout is the one nuplan-devkit's ``get_maps_api(map_root, version, name)`` opens
(``nuplan/database/maps_db/gpkg_mapsdb.py``, ``nuplan/common/maps/nuplan_map/*.py``)::

    <map_root>/nuplan-maps-v1.0.json            {name: {"version": v, "layers": {}}, ...}
    <map_root>/<name>/<v>/map.gpkg

Layers and the columns the devkit's map objects read (ids are the GeoPackage FIDs, shared by
lanes and lane connectors, as the authors' bank keys them):

    meta                  key, value (``projectedCoordSystem`` = the layers' CRS)
    lanes_polygons        fid, lane_fid, lane_group_fid, lane_index (0 = leftmost),
                          left_boundary_fid, right_boundary_fid, speed_limit_mps
    lane_connectors       fid, exit_lane_fid (the lane it leaves), entry_lane_fid (the lane
                          it enters), lane_group_connector_fid, speed_limit_mps,
                          traffic_light_stop_line_fids ("3,7" or "")
    gen_lane_connectors_scaled_width_polygons   lane_connector_fid, left/right_boundary_fid
    baseline_paths        lane_fid or lane_connector_fid (the centerline, driving order)
    boundaries            fid (lane edges, left and right of each baseline)
    lane_groups_polygons  fid (roadblocks); lane_group_connectors: fid, from_lane_group_fid,
                          to_lane_group_fid, intersection_fid (roadblock connectors)
    intersections, crosswalks, stop_polygons (stop_polygon_type_fid), road_segments,
    generic_drivable_areas, carpark_areas, walkways (the devkit's drivable area)

nuPlan connects lanes only through lane connectors, each from one lane to one lane. SUMO
splits some junction-internal lanes into pieces (``:J_6_0`` -> ``:J_11_0``, at internal
junctions); the writer merges each such chain into one lane connector and records the
pieces in extra columns (``source_*``, ignored by the devkit), so our own files read back
to exactly the SUMO lane graph (``ids="source"``). Coordinates are written in the projected
metric CRS (map frame minus the SUMO ``netOffset``), as nuPlan's are in UTM.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import re
import shutil
from collections.abc import Iterator, Sequence

import numpy as np
import shapely
from tqdm import tqdm

from roads.lane_graph import SUMO_DEFAULT_SPEED, SUMO_DEFAULT_WIDTH, LaneGraph
from roads.roadmap import LightLink, RoadMap, lane_polygon, roadblocks

# nuplan-devkit's default map version: the name of the json at the maps root.
MAP_VERSION = "nuplan-maps-v1.0"
FILE_NAME = "map.gpkg"
FORMAT_KEY = "prioreye_format"
FORMAT_VALUE = "prioreye-nuplan-gpkg/1"
# nuplan.common.maps.maps_datatypes.StopLineType
STOP_SIGN, TRAFFIC_LIGHT = 1, 2
# Layers nuplan-devkit's lane graph needs; a file without one of them cannot be read.
REQUIRED_LAYERS = ("meta", "lanes_polygons", "lane_connectors", "baseline_paths")
# The four locations nuplan-devkit's GPKGMapsDB opens when it starts (gpkg_mapsdb.py
# MAP_LOCATIONS) and the only map names NAVSIM's Scene accepts.
NUPLAN_LOCATIONS = (
    "sg-one-north",
    "us-ma-boston",
    "us-nv-las-vegas-strip",
    "us-pa-pittsburgh-hazelwood",
)
# CRS names that are geographic (degrees), not the projected metric frame nuPlan uses.
_GEOGRAPHIC = {"EPSG:4326", "EPSG:4258", "EPSG:4269", "EPSG:4979", "OGC:CRS84"}
# Written where a lane connector has no lane before (after) it, e.g. when that lane is closed
# to cars: an integer, as nuplan-devkit reads these columns as ids (a null would turn the
# whole column to floats, "123.0"). Read back as "none". Such connectors (and roadblock
# connectors holding only them) go to layers of their own, which the devkit does not load:
# it builds one incoming and one outgoing lane for every connector whatever id its row
# names, so a -1 in its own layers would be a lane "-1" that does not exist.
NO_LANE = -1
DANGLING_CONNECTORS = "prioreye_dangling_lane_connectors"
DANGLING_BLOCKS = "prioreye_dangling_lane_group_connectors"
# Foreign maps (no recorded offset): the map frame starts at the lanes' lower-left corner,
# rounded down to this grid (m), so coordinates stay small as in SUMO's frames.
_ORIGIN_GRID_M = 100.0


class GpkgLayoutError(ValueError):
    """A maps root, GeoPackage, layer or CRS that is not what nuPlan's map API reads."""


# ----------------------------------------------------------------------------- the maps root


def locate_map(
    map_root: str | os.PathLike, map_name: str, map_version: str = MAP_VERSION
) -> pathlib.Path:
    """Path of ``<map_root>/<map_name>/<version>/map.gpkg`` as the version json names it.

    A path to a ``.gpkg`` file is returned as is. GpkgLayoutError naming what is missing.
    """
    root = pathlib.Path(map_root)
    if root.suffix == ".gpkg":
        if not root.is_file():
            raise GpkgLayoutError(f"GeoPackage {root} does not exist")
        return root
    index = root / f"{map_version}.json"
    if not index.is_file():
        raise GpkgLayoutError(
            f"{root} is not a nuPlan maps root: {index.name} is missing (expected "
            f"<root>/{map_version}.json and <root>/<map>/<version>/{FILE_NAME})"
        )
    try:
        content = json.loads(index.read_text())
    except json.JSONDecodeError as error:
        raise GpkgLayoutError(f"{index} is not valid JSON ({error})") from None
    if map_name not in content or "version" not in content.get(map_name, {}):
        raise GpkgLayoutError(f"{index} has no map {map_name!r}; it lists {sorted(content)}")
    path = root / map_name / str(content[map_name]["version"]) / FILE_NAME
    if not path.is_file():
        raise GpkgLayoutError(f"{index} lists {map_name!r} but {path} does not exist")
    return path


def crs_of(graph: LaneGraph) -> str:
    """The CRS of a SUMO map's projected frame: ``EPSG:326zz`` / ``327zz`` for UTM, else the
    PROJ string; GpkgLayoutError for an unprojected network (a netgenerate grid)."""
    projection = graph.projection.strip()
    if projection in ("", "!"):
        raise GpkgLayoutError(
            f"{graph.source} has no projection (SUMO projParameter '!'); pass a projected "
            "metric CRS for it, e.g. crs='EPSG:32633'"
        )
    match = re.search(r"\+proj=utm\b.*?\+zone=(\d+)", projection)
    if match and "+datum=WGS84" in projection:
        return f"EPSG:{(32700 if '+south' in projection else 32600) + int(match.group(1))}"
    return projection


# --------------------------------------------------------------------------------- writing


def _connector_chains(graph: LaneGraph) -> list[list[int]]:
    """Junction-internal lanes grouped into chains that run from lane to lane."""
    connector = graph.is_connector
    chains, seen = [], set()
    for lane in np.flatnonzero(connector):
        lane = int(lane)
        preds = graph.predecessors_of(lane)
        succs = graph.successors_of(lane)
        if len(preds) > 1 or len(succs) > 1:
            raise GpkgLayoutError(
                f"lane connector {graph.lane_ids[lane]!r} has {len(preds)} predecessors and "
                f"{len(succs)} successors; nuPlan connects exactly one lane to one lane"
            )
        if len(preds) == 1 and connector[preds[0]]:
            continue  # not the head of its chain
        chain = [lane]
        while (
            len(graph.successors_of(chain[-1])) == 1
            and connector[graph.successors_of(chain[-1])[0]]
            and int(graph.successors_of(chain[-1])[0]) not in chain
        ):
            chain.append(int(graph.successors_of(chain[-1])[0]))
        chains.append(chain)
        seen.update(chain)
    left = sorted(set(np.flatnonzero(connector).tolist()) - seen)
    if left:  # a cycle of connectors with no lane in it
        raise GpkgLayoutError(
            f"lane connectors {graph.lane_ids[left[:3]].tolist()} form a loop "
            "without a lane; nuPlan cannot hold it"
        )
    return chains


@dataclasses.dataclass(frozen=True)
class NuplanIds:
    """The nuPlan ids (GeoPackage FIDs) :func:`write_gpkg` gives a road map's objects.

    lane_fid: lane index -> fid of its lane, or of the lane connector its chain became.
    block_fid: roadblock index -> fid (lane groups first, then lane group connectors; the
      internal edges of a chain's later pieces get the fid of its first piece's).
    chains: lane indices of each lane connector, in driving order; chain_fid: their fids.
    connector_blocks: the roadblock connectors written (first pieces' internal edges);
    merged_blocks: each of them -> the internal edges it stands for (itself included).
    dangling: heads of the chains without a lane before or after them (the lane there is
      closed to cars); written to ``DANGLING_CONNECTORS``, not ``lane_connectors``.
    """

    lane_fid: dict[int, int]
    block_fid: dict[int, int]
    chains: list[list[int]]
    chain_fid: list[int]
    connector_blocks: list[int]
    merged_blocks: dict[int, list[int]]
    dangling: frozenset[int] = frozenset()

    def route(self, roadblocks: Sequence[int]) -> list[str]:
        """nuPlan roadblock ids of a route (roadblock indices), merged blocks once."""
        return list(dict.fromkeys(str(self.block_fid[int(b)]) for b in roadblocks))


def nuplan_ids(roadmap: RoadMap) -> NuplanIds:
    """The ids a road map's lanes and roadblocks get in the nuPlan files we write."""
    graph = roadmap.graph
    chains = _connector_chains(graph)
    normal = np.flatnonzero(~graph.is_connector)
    lane_fid = {int(lane): k + 1 for k, lane in enumerate(normal)}
    chain_fid = [len(normal) + 1 + k for k in range(len(chains))]
    for fid, chain in zip(chain_fid, chains, strict=True):
        for lane in chain:
            lane_fid[lane] = fid
    # A chain's lane connector belongs to the roadblock connector of its first piece; the
    # internal edges of later pieces join that one (nuPlan links lane group -> lane group
    # connector -> lane group, so an edge between two internal edges has no place).
    owner: dict[int, int] = {}
    for chain in chains:
        head = int(roadmap.lane_roadblock[chain[0]])
        for lane in chain:
            owner.setdefault(int(roadmap.lane_roadblock[lane]), head)
    normal_blocks = np.flatnonzero(~roadmap.roadblock_is_connector)
    connector_blocks = sorted(set(owner.values()))
    block_fid = {int(b): k + 1 for k, b in enumerate(normal_blocks)}
    block_fid.update({b: len(normal_blocks) + 1 + k for k, b in enumerate(connector_blocks)})
    for block, head in owner.items():
        block_fid[block] = block_fid[head]
    dangling = frozenset(
        chain[0]
        for chain in chains
        if len(graph.predecessors_of(chain[0])) == 0 or len(graph.successors_of(chain[-1])) == 0
    )
    return NuplanIds(
        lane_fid,
        block_fid,
        chains,
        chain_fid,
        connector_blocks,
        {b: [o for o, h in owner.items() if h == b] for b in connector_blocks},
        dangling,
    )


@contextlib.contextmanager
def unsynced_sqlite() -> Iterator[None]:
    """GDAL writes GeoPackages without SQLite's per-write syncs (0.2 s a layer) inside.

    For files renamed into place once complete, where the syncs buy nothing.
    """
    # GDAL (pyogrio) only where a GeoPackage is read or written: ~0.3 s of import (python
    # -X importtime, load ~7) that interop.navsim_logs and `python -m interop` otherwise pay.
    import pyogrio

    previous = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    try:
        yield
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": previous})


class _Layer:
    """Rows of one layer: geometries and named columns (None = null)."""

    def __init__(self, name: str, geometry_type: str | None):
        self.name, self.geometry_type = name, geometry_type
        self.geometries: list = []
        self.columns: dict[str, list] = {}

    def add(self, geometry=None, **values) -> None:
        count = len(self.geometries)
        for key in values:
            self.columns.setdefault(key, [None] * count)
        for key, column in self.columns.items():
            column.append(values.get(key))
        self.geometries.append(geometry)

    def write(self, path: pathlib.Path, crs: str) -> None:
        from pyogrio.raw import write  # GDAL: see unsynced_sqlite

        fields, names, masks = [], [], []
        for key, column in self.columns.items():
            kinds = {type(v) for v in column if v is not None}
            mask = np.array([v is None for v in column], bool)
            if kinds <= {int, np.int64}:
                array = np.array([0 if v is None else int(v) for v in column], np.int64)
            elif kinds <= {int, float, np.int64, np.float64}:
                array = np.array([np.nan if v is None else float(v) for v in column], np.float64)
            else:
                array = np.array(["" if v is None else str(v) for v in column], object)
            fields.append(array)
            names.append(key)
            masks.append(mask if mask.any() else None)
        if self.geometry_type is None:
            write(
                path, None, fields, fields=names, layer=self.name, driver="GPKG", field_mask=masks
            )
            return
        geometry = (
            np.array(shapely.to_wkb(np.array(self.geometries, dtype=object)), dtype=object)
            if self.geometries
            else np.zeros(0, dtype=object)
        )
        kinds = {g.geom_type for g in self.geometries}
        geometry_type = (
            kinds.pop() if len(kinds) == 1 else (self.geometry_type if not kinds else "Unknown")
        )
        write(
            path,
            geometry,
            fields,
            fields=names,
            layer=self.name,
            driver="GPKG",
            crs=crs,
            geometry_type=geometry_type,
            field_mask=masks,
        )


def write_gpkg(
    roadmap: RoadMap,
    map_root: str | os.PathLike,
    map_name: str,
    *,
    crs: str | None = None,
    version: str = "1.0",
    map_version: str = MAP_VERSION,
    overwrite: bool = False,
    progress: bool = False,
    aliases: Sequence[str] = (),
) -> pathlib.Path:
    """Write a road map as ``<map_root>/<map_name>/<version>/map.gpkg`` in nuPlan's layout
    and list it in ``<map_root>/<map_version>.json`` (other maps listed there are kept).

    crs: the projected metric CRS of the file; default from the SUMO projection (UTM ->
      EPSG:326zz). Coordinates written = map frame - ``net_offset`` (the projected frame).
    aliases: further map names listed in the json, each a hard link (else a copy) of the
      same file: nuplan-devkit opens all of ``NUPLAN_LOCATIONS`` when it starts, so a maps
      root it can open has the map under each of the four names.
    Returns the path of the GeoPackage. FileExistsError if it exists and not ``overwrite``.
    """
    graph = roadmap.graph
    crs = crs or crs_of(graph)
    if crs.upper() in _GEOGRAPHIC:
        raise GpkgLayoutError(
            f"CRS {crs} is geographic (degrees); nuPlan maps use a projected "
            "metric CRS such as UTM (EPSG:326zz)"
        )
    if not map_name or any(c in map_name for c in "/\\"):
        raise GpkgLayoutError(f"map name {map_name!r} must be a plain non-empty name")
    root = pathlib.Path(map_root)
    path = root / map_name / version / FILE_NAME
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    offset = np.asarray(graph.net_offset, np.float64)

    def shift(geometry):
        return shapely.transform(geometry, lambda xy: xy - offset)

    ids = nuplan_ids(roadmap)
    chains, chain_fid, fid_of, block_fid = ids.chains, ids.chain_fid, ids.lane_fid, ids.block_fid
    normal = np.flatnonzero(~graph.is_connector)
    lane_fid = {int(lane): fid_of[int(lane)] for lane in normal}
    block_ids = [str(b) for b in roadmap.roadblock_ids]
    normal_blocks = [i for i in range(len(block_ids)) if not roadmap.roadblock_is_connector[i]]
    connector_blocks = ids.connector_blocks
    heads = {chain[0] for chain in chains}
    junction_fid = {str(j): k + 1 for k, j in enumerate(roadmap.intersection_ids)}

    layers = {
        name: _Layer(name, kind)
        for name, kind in [
            ("meta", None),
            ("lanes_polygons", "Polygon"),
            ("lane_connectors", "LineString"),
            ("gen_lane_connectors_scaled_width_polygons", "Polygon"),
            ("baseline_paths", "LineString"),
            ("boundaries", "LineString"),
            ("lane_groups_polygons", "Polygon"),
            ("lane_group_connectors", "Polygon"),
            ("intersections", "Polygon"),
            ("crosswalks", "Polygon"),
            ("stop_polygons", "Polygon"),
            ("road_segments", "Polygon"),
            ("generic_drivable_areas", "Polygon"),
            ("carpark_areas", "Polygon"),
            ("walkways", "Polygon"),
            (DANGLING_CONNECTORS, "LineString"),
            (DANGLING_BLOCKS, "Polygon"),
        ]
    }

    def boundary(line: shapely.LineString, half_width: float) -> tuple[int, int]:
        fids = []
        for side in (half_width, -half_width):
            edge = shapely.offset_curve(line, side) if line.length > 0 else line
            if edge.is_empty or edge.geom_type != "LineString":
                edge = line
            fid = len(layers["boundaries"].geometries) + 1
            layers["boundaries"].add(shift(edge), fid=fid)
            fids.append(fid)
        return fids[0], fids[1]

    def centerline(lanes: Sequence[int]) -> shapely.LineString:
        points = np.concatenate([graph.centerline(lane) for lane in lanes])
        if len(points) < 2:
            points = np.vstack([points, points])
        return shapely.LineString(points)

    # Stop lines: one per controlled lane end; a connector's light names its lane's stop line.
    light_lanes = {
        roadmap.lane_index[k.incoming]
        for k in roadmap.light_links
        if k.incoming in roadmap.lane_index
    }
    stop_of_lane: dict[int, int] = {}
    for k, (polygon, lane) in enumerate(
        zip(roadmap.stop_line_polygons, roadmap.stop_line_lane, strict=True)
    ):
        lane = int(lane)
        kind = TRAFFIC_LIGHT if lane in light_lanes else STOP_SIGN
        layers["stop_polygons"].add(
            shift(polygon), fid=k + 1, stop_polygon_type_fid=kind, lane_fid=lane_fid.get(lane)
        )
        stop_of_lane[lane] = k + 1
    lit_connectors = {int(c) for c in roadmap.light_connector if c >= 0}

    for lane in normal:
        lane = int(lane)
        block = int(roadmap.lane_roadblock[lane])
        siblings = np.flatnonzero(roadmap.lane_roadblock == block)
        index = int(graph.index_in_edge[lane])
        largest = int(graph.index_in_edge[siblings].max())
        line = centerline([lane])
        left, right = boundary(line, float(graph.width[lane]) / 2)
        fid = lane_fid[lane]
        layers["lanes_polygons"].add(
            shift(roadmap.lane_polygons[lane]),
            fid=fid,
            lane_fid=fid,
            lane_group_fid=block_fid[block],
            lane_index=largest - index,  # nuPlan: 0 = leftmost
            left_boundary_fid=left,
            right_boundary_fid=right,
            speed_limit_mps=float(graph.speed_limit[lane]),
            width=float(graph.width[lane]),
            source_lane_id=str(graph.lane_ids[lane]),
            source_order=lane,
            source_index=index,
        )
        layers["baseline_paths"].add(
            shift(line),
            fid=len(layers["baseline_paths"].geometries) + 1,
            lane_fid=fid,
            lane_connector_fid=None,
        )

    for fid, chain in zip(chain_fid, chains, strict=True):
        head, tail = chain[0], chain[-1]
        preds, succs = graph.predecessors_of(head), graph.successors_of(tail)
        line = centerline(chain)
        lights = (
            [stop_of_lane[int(preds[0])]]
            if (len(preds) and head in lit_connectors and int(preds[0]) in stop_of_lane)
            else []
        )
        block = int(roadmap.lane_roadblock[head])
        # The devkit gives every lane connector one incoming and one outgoing lane, whatever
        # id its row names: a connector without one of them is kept out of its layers.
        dangling = head in ids.dangling
        layers[DANGLING_CONNECTORS if dangling else "lane_connectors"].add(
            shift(line),
            fid=fid,
            exit_lane_fid=fid_of[int(preds[0])] if len(preds) else NO_LANE,
            entry_lane_fid=fid_of[int(succs[0])] if len(succs) else NO_LANE,
            lane_group_connector_fid=block_fid[block],
            speed_limit_mps=float(graph.speed_limit[head]),
            traffic_light_stop_line_fids=",".join(str(s) for s in lights),
            width=float(graph.width[head]),
            source_lane_ids=",".join(str(graph.lane_ids[lane]) for lane in chain),
            source_vertex_counts=",".join(
                str(int(np.diff(graph.vertex_offsets[lane : lane + 2])[0])) for lane in chain
            ),
            source_orders=",".join(str(lane) for lane in chain),
            source_widths=",".join(repr(float(graph.width[lane])) for lane in chain),
            source_speeds=",".join(repr(float(graph.speed_limit[lane])) for lane in chain),
            source_edge_ids=",".join(str(graph.edge_ids[lane]) for lane in chain),
            source_indices=",".join(str(int(graph.index_in_edge[lane])) for lane in chain),
            source_junction_ids=",".join(str(graph.junction_ids[lane]) for lane in chain),
        )
        if dangling:
            continue
        polygon = shapely.union_all([roadmap.lane_polygons[lane] for lane in chain])
        left, right = boundary(line, float(graph.width[head]) / 2)
        layers["gen_lane_connectors_scaled_width_polygons"].add(
            shift(polygon),
            fid=len(layers["gen_lane_connectors_scaled_width_polygons"].geometries) + 1,
            lane_connector_fid=fid,
            left_boundary_fid=left,
            right_boundary_fid=right,
        )
        layers["baseline_paths"].add(
            shift(line),
            fid=len(layers["baseline_paths"].geometries) + 1,
            lane_fid=None,
            lane_connector_fid=fid,
        )

    for b in normal_blocks:
        layers["lane_groups_polygons"].add(
            shift(roadmap.roadblock_polygons[b]), fid=block_fid[b], source_id=block_ids[b]
        )
        layers["road_segments"].add(shift(roadmap.roadblock_polygons[b]), fid=block_fid[b])
    for b in connector_blocks:
        lanes = [
            int(lane) for lane in np.flatnonzero(roadmap.lane_roadblock == b) if int(lane) in heads
        ]
        linked = [lane for lane in lanes if lane not in ids.dangling]
        # A roadblock connector holding only dangling connectors has no roadblock on one
        # side: kept out of the devkit's layers with them.
        target = "lane_group_connectors" if linked else DANGLING_BLOCKS
        lanes = linked or lanes
        head = lanes[0]
        preds = [
            int(p)
            for lane in lanes
            for p in graph.predecessors_of(int(lane))
            if not graph.is_connector[p]
        ]
        # The lane group the chain ends in: follow the connector chain to its lane.
        tail = head
        while (
            len(graph.successors_of(tail)) == 1
            and graph.is_connector[graph.successors_of(tail)[0]]
            and int(graph.successors_of(tail)[0]) != head
        ):
            tail = int(graph.successors_of(tail)[0])
        succs = [int(s) for s in graph.successors_of(tail)]
        junction = junction_fid.get(str(graph.junction_ids[head]))
        polygon = shapely.union_all(roadmap.roadblock_polygons[ids.merged_blocks[b]])
        layers[target].add(
            shift(polygon),
            fid=block_fid[b],
            from_lane_group_fid=block_fid[int(roadmap.lane_roadblock[preds[0]])]
            if preds
            else NO_LANE,
            to_lane_group_fid=block_fid[int(roadmap.lane_roadblock[succs[0]])]
            if succs and not graph.is_connector[succs[0]]
            else NO_LANE,
            intersection_fid=NO_LANE if junction is None else junction,
            source_id=block_ids[b],
        )
        if linked:
            layers["generic_drivable_areas"].add(shift(polygon), fid=block_fid[b])
    for k, (jid, polygon) in enumerate(
        zip(roadmap.intersection_ids, roadmap.intersection_polygons, strict=True)
    ):
        layers["intersections"].add(
            shift(polygon), fid=k + 1, intersection_type_fid=0, source_id=str(jid)
        )
    for k, (cid, polygon) in enumerate(
        zip(roadmap.crosswalk_ids, roadmap.crosswalk_polygons, strict=True)
    ):
        layers["crosswalks"].add(shift(polygon), fid=k + 1, source_id=str(cid))

    meta = {
        "projectedCoordSystem": crs,
        FORMAT_KEY: FORMAT_VALUE,
        "prioreye_net_offset": json.dumps([float(v) for v in offset]),
        "prioreye_projection": graph.projection,
        "prioreye_source": graph.source,
        "prioreye_max_spacing": repr(float(graph.max_spacing)),
        "prioreye_light_links": json.dumps(
            [[k.tl, k.index, k.incoming, k.connector, k.outgoing] for k in roadmap.light_links]
        ),
    }
    for key, value in meta.items():
        layers["meta"].add(None, key=key, value=value)

    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp.gpkg")
    if temporary.exists():
        temporary.unlink()
    with unsynced_sqlite():
        for layer in tqdm(
            layers.values(), desc=f"write {map_name}", unit="layer", disable=not progress
        ):
            layer.write(temporary, crs)
    os.replace(temporary, path)

    index = root / f"{map_version}.json"
    content = json.loads(index.read_text()) if index.is_file() else {}
    content[map_name] = {"version": version, "layers": {}}
    for alias in aliases:
        if alias == map_name:
            continue
        if not alias or any(c in alias for c in "/\\"):
            raise GpkgLayoutError(f"map name {alias!r} must be a plain non-empty name")
        target = root / alias / version / FILE_NAME
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            target.unlink()
        try:
            os.link(path, target)
        except OSError:
            shutil.copyfile(path, target)
        content[alias] = {"version": version, "layers": {}}
    index.write_text(json.dumps(content, indent=2, sort_keys=True) + "\n")
    return path


# --------------------------------------------------------------------------------- reading


def _read_layer(path: pathlib.Path, name: str, available: set[str], required: bool = True):
    """(crs, geometries (shapely array or None), {column: array}, fids) of one layer."""
    from pyogrio.raw import read  # GDAL: see unsynced_sqlite

    if name not in available:
        if required:
            raise GpkgLayoutError(
                f"{path} has no layer {name!r} (it has {sorted(available)}); a nuPlan map "
                f"needs {', '.join(REQUIRED_LAYERS)}"
            )
        return None, np.zeros(0, dtype=object), {}, np.zeros(0, np.int64)
    meta, fids, geometry, fields = read(path, layer=name, return_fids=True)
    columns = {str(k): v for k, v in zip(meta["fields"], fields, strict=True)}
    shapes = shapely.from_wkb(geometry) if geometry is not None else None
    return meta["crs"], shapes, columns, np.asarray(fids, np.int64)


def _ints(values) -> list[int | None]:
    """Integer ids of a column (None where null, empty or ``NO_LANE``)."""
    out = []
    for v in values:
        if v is None or (isinstance(v, float) and math.isnan(v)) or v == "" or int(v) < 0:
            out.append(None)
        else:
            out.append(int(v))
    return out


def read_roadmap(
    map_root: str | os.PathLike,
    map_name: str | None = None,
    *,
    ids: str = "auto",
    map_version: str = MAP_VERSION,
) -> RoadMap:
    """Read a nuPlan GeoPackage into a ``RoadMap`` (its ``graph`` is the ``LaneGraph``).

    map_root, map_name: a maps root and map name (as ``get_maps_api``), or a ``.gpkg`` path.
    ids: ``"nuplan"``: lanes and lane connectors keep their nuPlan ids (the FIDs, as the
      authors' bank names them), one lane per row; ``"source"``: a file we wrote gives back
      the SUMO lanes (chained connectors split again, SUMO ids); ``"auto"``: ``source`` when
      the file has our columns, else ``nuplan``.
    The map frame is the file's projected CRS plus ``net_offset`` (our files: the SUMO
    ``netOffset`` they were written with; other files: minus the lanes' lower-left corner
    rounded down to 100 m). Widths: our ``width`` column, else lane polygon area / length.
    GpkgLayoutError (one line) for a wrong layout, a missing layer or a geographic or
    inconsistent CRS.
    """
    import pyogrio  # GDAL: see unsynced_sqlite

    if ids not in ("auto", "nuplan", "source"):
        raise ValueError(f"ids must be 'auto', 'nuplan' or 'source', got {ids!r}")
    if map_name is None and pathlib.Path(map_root).suffix != ".gpkg":
        raise GpkgLayoutError(f"{map_root} is not a .gpkg file; pass a map name with a maps root")
    path = locate_map(map_root, map_name or "", map_version)
    try:
        available = {str(row[0]) for row in pyogrio.list_layers(path)}
    except Exception as error:  # GDAL's own errors have no common type
        raise GpkgLayoutError(f"{path} is not a GeoPackage GDAL can open ({error})") from None
    missing_layers = [name for name in REQUIRED_LAYERS if name not in available]
    if missing_layers:
        raise GpkgLayoutError(
            f"{path} lacks layers {missing_layers} (it has {sorted(available)});"
            f" a nuPlan map needs {', '.join(REQUIRED_LAYERS)}"
        )
    _, _, meta_columns, _ = _read_layer(path, "meta", available)
    if "key" not in meta_columns or "value" not in meta_columns:
        raise GpkgLayoutError(f"{path}: layer 'meta' needs columns key, value")
    meta = dict(zip(meta_columns["key"].tolist(), meta_columns["value"].tolist(), strict=True))
    crs = meta.get("projectedCoordSystem")
    if not crs:
        raise GpkgLayoutError(f"{path}: layer 'meta' has no projectedCoordSystem")
    if str(crs).upper() in _GEOGRAPHIC:
        raise GpkgLayoutError(
            f"{path}: projectedCoordSystem {crs} is geographic (degrees); "
            "nuPlan maps are in a projected metric CRS such as UTM"
        )

    def layer(name: str, required: bool = True):
        layer_crs, shapes, columns, fids = _read_layer(path, name, available, required)
        if layer_crs is not None and layer_crs != crs:
            raise GpkgLayoutError(
                f"{path}: layer {name!r} is in {layer_crs} but meta says {crs}; reproject it "
                f"(ogr2ogr -t_srs {crs}) or fix the meta layer"
            )
        return shapes, columns, fids

    lane_shapes, lane_cols, lane_fids = layer("lanes_polygons")
    conn_shapes, conn_cols, conn_fids = layer("lane_connectors")
    base_shapes, base_cols, _ = layer("baseline_paths")
    if ids != "nuplan" and DANGLING_CONNECTORS in available:
        # Our connectors without a lane on one side: their geometry is their baseline.
        extra_shapes, extra_cols, extra_fids = layer(DANGLING_CONNECTORS)
        conn_cols = {
            key: np.concatenate(
                [
                    np.asarray(values, dtype=object),
                    np.asarray(extra_cols.get(key, [None] * len(extra_fids)), dtype=object),
                ]
            )
            for key, values in conn_cols.items()
        }
        conn_fids = np.concatenate([conn_fids, extra_fids])
        base_shapes = np.concatenate([base_shapes, extra_shapes])
        base_cols = {
            "lane_fid": np.concatenate(
                [np.asarray(base_cols["lane_fid"], object), np.full(len(extra_fids), None, object)]
            ),
            "lane_connector_fid": np.concatenate(
                [np.asarray(base_cols["lane_connector_fid"], object), extra_fids.astype(object)]
            ),
        }
    cpoly_shapes, cpoly_cols, _ = layer("gen_lane_connectors_scaled_width_polygons", False)
    group_shapes, group_cols, group_fids = layer("lane_groups_polygons", False)
    gconn_shapes, gconn_cols, gconn_fids = layer("lane_group_connectors", False)
    inter_shapes, inter_cols, inter_fids = layer("intersections", False)
    cross_shapes, cross_cols, cross_fids = layer("crosswalks", False)
    stop_shapes, stop_cols, _ = layer("stop_polygons", False)
    for name, columns, needed in [
        ("lanes_polygons", lane_cols, ("lane_group_fid",)),
        ("lane_connectors", conn_cols, ("exit_lane_fid", "entry_lane_fid")),
        ("baseline_paths", base_cols, ("lane_fid", "lane_connector_fid")),
    ]:
        missing = [c for c in needed if c not in columns]
        if missing:
            raise GpkgLayoutError(f"{path}: layer {name!r} lacks columns {missing}")
    overlap = set(lane_fids.tolist()) & set(conn_fids.tolist())
    if overlap:
        raise GpkgLayoutError(
            f"{path}: ids {sorted(overlap)[:3]} name both a lane and a lane "
            "connector; lane ids must be unique across the two layers"
        )

    mode = ids
    if mode == "auto":
        mode = (
            "source"
            if "source_lane_ids" in conn_cols and "source_lane_id" in lane_cols
            else "nuplan"
        )
    if mode == "source" and not ("source_lane_ids" in conn_cols and "source_lane_id" in lane_cols):
        raise GpkgLayoutError(
            f"{path} was not written from a SUMO network (no source_* "
            "columns); read it with ids='nuplan'"
        )

    baseline: dict[int, np.ndarray] = {}
    for shape, lane, conn in zip(
        base_shapes,
        _ints(base_cols["lane_fid"]),
        _ints(base_cols["lane_connector_fid"]),
        strict=True,
    ):
        key = lane if lane is not None else conn
        if key is not None:
            baseline[key] = shapely.get_coordinates(shape)
    missing = [int(f) for f in np.concatenate([lane_fids, conn_fids]) if int(f) not in baseline]
    if missing:
        raise GpkgLayoutError(f"{path}: lanes {missing[:3]} have no baseline path")

    if "prioreye_net_offset" in meta:
        offset = np.asarray(json.loads(meta["prioreye_net_offset"]), np.float64)
    else:
        corner = np.min(np.concatenate(list(baseline.values())), axis=0)
        offset = -np.floor(corner / _ORIGIN_GRID_M) * _ORIGIN_GRID_M

    def speed(value) -> float:
        return (
            float(value) if value is not None and np.isfinite(float(value)) else SUMO_DEFAULT_SPEED
        )

    def width_from(polygon, line: np.ndarray) -> float:
        length = float(np.sum(np.hypot(*np.diff(line, axis=0).T))) if len(line) > 1 else 0.0
        if polygon is None or length < 0.5 or polygon.is_empty:
            return SUMO_DEFAULT_WIDTH
        return float(polygon.area) / length

    cpoly = {}
    if cpoly_shapes is not None and "lane_connector_fid" in cpoly_cols:
        cpoly = {
            f: s for f, s in zip(_ints(cpoly_cols["lane_connector_fid"]), cpoly_shapes, strict=True)
        }
    # Lanes: (order key, id, polyline, width, speed, connector, edge, index, junction, polygon)
    rows: list[tuple] = []
    exit_of: dict[str, str | None] = {}
    entry_of: dict[str, str | None] = {}
    first_piece: dict[int, str] = {}
    last_piece: dict[int, str] = {}
    lane_name: dict[int, str] = {}
    group_name = {
        int(f): (
            str(group_cols["source_id"][k])
            if mode == "source" and "source_id" in group_cols
            else str(int(f))
        )
        for k, f in enumerate(group_fids)
    }
    gconn_name = {
        int(f): (
            str(gconn_cols["source_id"][k])
            if mode == "source" and "source_id" in gconn_cols
            else str(int(f))
        )
        for k, f in enumerate(gconn_fids)
    }
    lane_index_col = _ints(lane_cols.get("lane_index", [None] * len(lane_fids)))
    groups = _ints(lane_cols["lane_group_fid"])
    for k, fid in enumerate(lane_fids.tolist()):
        line = baseline[fid]
        name = str(lane_cols["source_lane_id"][k]) if mode == "source" else str(fid)
        lane_name[fid] = first_piece[fid] = last_piece[fid] = name
        width = (
            float(lane_cols["width"][k])
            if "width" in lane_cols and np.isfinite(lane_cols["width"][k])
            else width_from(lane_shapes[k], line)
        )
        group = groups[k]
        siblings = [i for i, g in enumerate(groups) if g == group]
        largest = max((lane_index_col[i] or 0) for i in siblings)
        order = int(lane_cols["source_order"][k]) if mode == "source" else k
        index = (
            int(lane_cols["source_index"][k])
            if mode == "source"
            else largest - (lane_index_col[k] or 0)
        )
        rows.append(
            (
                order,
                name,
                line,
                width,
                speed(lane_cols.get("speed_limit_mps", [None] * len(lane_fids))[k]),
                False,
                group_name.get(group, str(group)),
                index,
                "",
                lane_shapes[k] if mode == "nuplan" else None,
            )
        )
    exits = _ints(conn_cols["exit_lane_fid"])
    entries = _ints(conn_cols["entry_lane_fid"])
    conn_groups = _ints(conn_cols.get("lane_group_connector_fid", [None] * len(conn_fids)))
    pieces_of: dict[int, list[str]] = {}
    for k, fid in enumerate(conn_fids.tolist()):
        line = baseline[fid]
        sp = speed(conn_cols.get("speed_limit_mps", [None] * len(conn_fids))[k])
        group = conn_groups[k]
        if mode == "source":

            def split(column: str, k: int = k) -> list[str]:
                return str(conn_cols[column][k]).split(",")

            names, counts = (
                split("source_lane_ids"),
                [int(c) for c in split("source_vertex_counts")],
            )
            if sum(counts) != len(line):
                raise GpkgLayoutError(
                    f"{path}: lane connector {fid} has {len(line)} vertices "
                    f"but its pieces count {sum(counts)}"
                )
            starts = np.concatenate([[0], np.cumsum(counts)])
            for j, name in enumerate(names):
                rows.append(
                    (
                        int(split("source_orders")[j]),
                        name,
                        line[starts[j] : starts[j + 1]],
                        float(split("source_widths")[j]),
                        float(split("source_speeds")[j]),
                        True,
                        split("source_edge_ids")[j],
                        int(split("source_indices")[j]),
                        split("source_junction_ids")[j],
                        None,
                    )
                )
        else:
            names = [str(fid)]
            polygon = cpoly.get(fid)
            width = (
                float(conn_cols["width"][k])
                if "width" in conn_cols and np.isfinite(conn_cols["width"][k])
                else width_from(polygon, line)
            )
            junction = ""
            if group is not None and "intersection_fid" in gconn_cols:
                position = np.flatnonzero(gconn_fids == group)
                if len(position):
                    value = _ints([gconn_cols["intersection_fid"][position[0]]])[0]
                    junction = "" if value is None else str(value)
            rows.append(
                (
                    len(lane_fids) + k,
                    names[0],
                    line,
                    width,
                    sp,
                    True,
                    gconn_name.get(group, str(group)),
                    0,
                    junction,
                    polygon,
                )
            )
        pieces_of[fid] = names
        lane_name[fid] = names[0]
        first_piece[fid], last_piece[fid] = names[0], names[-1]
    successors: dict[str, set[str]] = {}
    for k, fid in enumerate(conn_fids.tolist()):
        names = pieces_of[fid]
        for a, b in zip(names[:-1], names[1:], strict=True):
            successors.setdefault(a, set()).add(b)
        if exits[k] is not None and exits[k] in last_piece:
            successors.setdefault(last_piece[exits[k]], set()).add(names[0])
        if entries[k] is not None and entries[k] in first_piece:
            successors.setdefault(names[-1], set()).add(first_piece[entries[k]])
        exit_of[names[0]] = last_piece.get(exits[k]) if exits[k] is not None else None
        entry_of[names[-1]] = first_piece.get(entries[k]) if entries[k] is not None else None

    rows.sort(key=lambda row: row[0])
    spacing = float(meta.get("prioreye_max_spacing", 1.0))
    graph = LaneGraph.from_polylines(
        [r[1] for r in rows],
        [r[2] + offset for r in rows],
        {k: sorted(v) for k, v in successors.items()},
        width=[r[3] for r in rows],
        speed_limit=[r[4] for r in rows],
        is_connector=[r[5] for r in rows],
        edge_ids=[r[6] for r in rows],
        index_in_edge=[r[7] for r in rows],
        junction_ids=[r[8] for r in rows],
        max_spacing=spacing,
        source=meta.get("prioreye_source", path.name) if mode == "source" else path.name,
        projection=str(meta.get("prioreye_projection", crs)) if mode == "source" else str(crs),
        net_offset=offset,
    )

    def moved(shapes):
        return (
            np.array([shapely.transform(s, lambda xy: xy + offset) for s in shapes], dtype=object)
            if shapes is not None and len(shapes)
            else np.zeros(0, dtype=object)
        )

    lane_polygons = np.empty(graph.num_lanes, dtype=object)
    for lane, row in enumerate(rows):
        polygon = row[9]
        if polygon is not None and not polygon.is_empty:
            lane_polygons[lane] = shapely.transform(polygon, lambda xy: xy + offset)
        else:
            lane_polygons[lane] = lane_polygon(graph, lane)

    roadblock_ids, lane_roadblock = roadblocks(graph)
    layer_polygon = {}
    if mode == "nuplan":
        layer_polygon.update(
            {str(int(f)): s for f, s in zip(group_fids, moved(group_shapes), strict=True)}
        )
        layer_polygon.update(
            {str(int(f)): s for f, s in zip(gconn_fids, moved(gconn_shapes), strict=True)}
        )
    roadblock_polygons = np.empty(len(roadblock_ids), dtype=object)
    connector_block = np.zeros(len(roadblock_ids), bool)
    for i, rid in enumerate(roadblock_ids):
        members = lane_roadblock == i
        roadblock_polygons[i] = layer_polygon.get(rid) or shapely.union_all(lane_polygons[members])
        connector_block[i] = bool(graph.is_connector[members].all())

    def names_of(fids, columns) -> np.ndarray:
        if mode == "source" and "source_id" in columns:
            return np.array([str(v) for v in columns["source_id"]], dtype=str)
        return np.array([str(int(f)) for f in fids], dtype=str)

    intersection_polygons = moved(inter_shapes)
    crosswalk_polygons = moved(cross_shapes)
    stop_polygons = moved(stop_shapes)
    stop_lane = []
    fid_lane = {fid: graph.lane_index[name] for fid, name in lane_name.items()}
    ends = graph.vertices[graph.vertex_offsets[1:] - 1] if graph.num_lanes else np.zeros((0, 2))
    stop_lane_col = _ints(stop_cols.get("lane_fid", [None] * len(stop_polygons)))
    for polygon, lane_fid in zip(stop_polygons, stop_lane_col, strict=True):
        if lane_fid is not None and lane_fid in fid_lane:
            stop_lane.append(fid_lane[lane_fid])
        else:  # the normal lane whose end is nearest the stop line
            centre = np.asarray(polygon.centroid.coords[0])
            distance = np.hypot(*(ends - centre).T) + np.where(graph.is_connector, 1e9, 0.0)
            stop_lane.append(int(np.argmin(distance)))

    if mode == "source" and "prioreye_light_links" in meta:
        links = [
            LightLink(str(t), int(i), str(a), str(c), str(b))
            for t, i, a, c, b in json.loads(meta["prioreye_light_links"])
        ]
    else:
        links = []
        stops = conn_cols.get("traffic_light_stop_line_fids", [""] * len(conn_fids))
        for k, fid in enumerate(conn_fids.tolist()):
            if stops[k] is not None and str(stops[k]).replace(" ", ""):
                links.append(
                    LightLink(
                        str(fid),
                        0,
                        exit_of.get(pieces_of[fid][0]) or "",
                        pieces_of[fid][0],
                        entry_of.get(pieces_of[fid][-1]) or "",
                    )
                )
        links.sort(key=lambda k: (k.tl, k.index, k.connector))
    light_connector = np.array(
        [graph.lane_index.get(k.connector, -1) for k in links], dtype=np.int64
    )

    everything = np.concatenate([lane_polygons, intersection_polygons])
    return RoadMap(
        graph=graph,
        lane_polygons=lane_polygons,
        lane_roadblock=lane_roadblock,
        roadblock_ids=np.array(roadblock_ids, dtype=str),
        roadblock_polygons=roadblock_polygons,
        roadblock_is_connector=connector_block,
        intersection_ids=names_of(inter_fids, inter_cols),
        intersection_polygons=intersection_polygons,
        crosswalk_ids=names_of(cross_fids, cross_cols),
        crosswalk_polygons=crosswalk_polygons,
        stop_line_polygons=stop_polygons,
        stop_line_lane=np.array(stop_lane, dtype=np.int64),
        light_links=tuple(links),
        light_connector=light_connector,
        bounds=np.asarray(shapely.total_bounds(everything), dtype=np.float64),
        projection=graph.projection,
        net_offset=offset,
        source=graph.source,
    )


def read_source_roadmap(path: str | os.PathLike) -> RoadMap:
    """``read_roadmap(path, ids="source")``: a file we wrote, with its SUMO lane ids."""
    return read_roadmap(path, ids="source")


def read_nuplan_roadmap(path: str | os.PathLike) -> RoadMap:
    """``read_roadmap(path, ids="nuplan")``: any nuPlan file, with nuPlan ids."""
    return read_roadmap(path, ids="nuplan")


def read_lane_graph(
    map_root: str | os.PathLike,
    map_name: str | None = None,
    *,
    ids: str = "auto",
    map_version: str = MAP_VERSION,
) -> LaneGraph:
    """The ``LaneGraph`` of a nuPlan GeoPackage (see :func:`read_roadmap`)."""
    return read_roadmap(map_root, map_name, ids=ids, map_version=map_version).graph


__all__ = [
    "MAP_VERSION",
    "NUPLAN_LOCATIONS",
    "GpkgLayoutError",
    "NuplanIds",
    "crs_of",
    "locate_map",
    "nuplan_ids",
    "read_lane_graph",
    "read_nuplan_roadmap",
    "read_roadmap",
    "read_source_roadmap",
    "unsynced_sqlite",
    "write_gpkg",
]
