"""Intention-guided (and proximity) retrieval of fixed-N padded priors from a memory bank.

RETRIEVAL.md, as the authors' release does it: start lane within 5 m and 60 degrees, the
remaining length on it, a DFS over successor lanes to 100 m, the candidate whose turn angle
fits the driving command, then the first bank node in each 5 m bin ahead of the ego.

Queries read precomputed tables, never walk Python objects of the map:
- a grid whose cells list every centerline vertex that can be near any point of the cell,
  split into runs of one lane each;
- per start lane, the DFS tree of successor lanes for remaining length 0 (the largest one),
  with each node's turn angle; a query with remaining length r prunes it arithmetically;
- the bank's per-lane node ranges, sorted along the lane.
``Retriever.retrieve`` is a scalar path for one pose (few numpy calls), ``retrieve_batch``
array code over many poses; both do the same arithmetic on the same tables, and the tests
hold them equal element for element and equal to a slow reference of RETRIEVAL.md.

Why two paths: the array code pays about a hundred numpy calls whatever the batch, so one
pose sent as a batch of one costs 3.3-3.4x the scalar path (Berlin, CPU time: 0.27 against
0.082 ms idle, 0.37 against 0.11 ms at load 2.7; `bench/retrieval.py`, column "batch of 1"),
above BENCHMARKS.md's 0.1 ms single-query target; and the scalar path alone gives about
12k queries/s, under the 20k batched target. The proximity strategy's node search has one
path (a single pose is a batch of one: 0.14 ms).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math

import numpy as np

from memory_bank.bank import MemoryBank
from roads.lane_graph import GridIndex, LaneGraph, grid_index
from roads.navsim import COMMAND_NAMES

# RETRIEVAL.md / release memory_config.py: N = 20 bins of 5 m, 5 m radius, 60 degrees.
NUM_PRIORS = 20
BIN_SIZE = 5.0
SEARCH_RADIUS = 5.0
HEADING_TOLERANCE = math.radians(60.0)
# Turn angles are compared after rounding to this many degrees, so that parallel lanes
# (identical directions up to float rounding) tie and the first candidate in DFS order wins.
ANGLE_DECIMALS = 9
STRATEGIES = ("intention", "proximity")
# Proximity retrieval first looks at the (2 r + 1)^2 node-grid cells around a query, r this.
PROXIMITY_REACH = 1


@dataclasses.dataclass(frozen=True)
class Priors:
    """Retrieved priors for one pose (shapes below) or a batch (a leading B on every array).

    Attributes:
      embeddings: float32 [N, Dm], zero in empty slots.
      positions: float32 [N, 2], node (x, y) in the ego frame (x forward, y left), metres;
        zero in empty slots.
      mask: bool [N], True where a slot holds a node.
      lane_ids: int32 [N], lane index (into ``LaneGraph.lane_ids``) of each slot's node,
        -1 when empty.
      node_ids: int32 [N], bank node index of each slot, -1 when empty.
    """

    embeddings: np.ndarray
    positions: np.ndarray
    mask: np.ndarray
    lane_ids: np.ndarray
    node_ids: np.ndarray

    def __getitem__(self, index) -> Priors:
        """Select along the batch axis (``priors[3]``, ``priors[:8]``)."""
        return Priors(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))


@dataclasses.dataclass(frozen=True, eq=False)
class _Trees:
    """DFS trees of successor lanes (remaining length 0), one per start lane, in CSR form.

    Tree nodes of start lane ``s`` are ``offsets[s]:offsets[s + 1]`` in DFS pre-order; the
    root (the start lane itself) comes first. ``total`` is the summed full length of the lanes
    after the start up to and including the node; ``parent_total`` the parent's (-inf for
    the root); ``leaf`` marks dead ends and cycle closures; ``parent`` is a global index.
    ``keys[c]`` (float64 [4, T]) is what command ``c`` minimises over candidates ending at the
    node: the turn angle (deg, rounded) from the start lane to the node's lane, negated for
    left, as is for right, absolute for forward and unknown.
    """

    offsets: np.ndarray
    lane: np.ndarray
    parent: np.ndarray
    total: np.ndarray
    parent_total: np.ndarray
    leaf: np.ndarray
    depth: np.ndarray
    keys: np.ndarray


def lane_directions(graph: LaneGraph) -> np.ndarray:
    """float64 [L, 2]: unit vector from each lane's first to last vertex ((0, 0) if equal)."""
    first = graph.vertices[graph.vertex_offsets[:-1]]
    chord = graph.vertices[graph.vertex_offsets[1:] - 1] - first
    norm = np.hypot(chord[:, 0], chord[:, 1])
    return chord / np.where(norm > 0, norm, 1.0)[:, None]


def turn_angle(first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Signed angle (deg, left positive, rounded to ANGLE_DECIMALS) between unit vectors."""
    angle = np.degrees(
        np.arctan2(
            first[..., 0] * last[..., 1] - first[..., 1] * last[..., 0],
            first[..., 0] * last[..., 0] + first[..., 1] * last[..., 1],
        )
    )
    return np.round(angle, ANGLE_DECIMALS)


def build_trees(graph: LaneGraph, lookahead: float) -> _Trees:
    """DFS trees to ``lookahead`` metres over successors for every start lane (RETRIEVAL.md 3).

    A branch ends once the summed length of the lanes after the start reaches
    ``lookahead``, at a dead end, or when the next lane is already on the path (kept once).
    """
    lane_out, parent_out, total_out, ptotal_out, leaf_out, depth_out = [], [], [], [], [], []
    offsets = [0]
    succ_offsets = graph.successor_offsets.tolist()
    succ = graph.successors.tolist()
    length = graph.lane_length.tolist()
    for start in range(graph.num_lanes):
        # Stack of (lane, parent global index, total, parent total, depth, path set).
        stack = [(start, -1, 0.0, -math.inf, 0, (start,))]
        while stack:
            lane, parent, total, ptotal, depth, path = stack.pop()
            index = len(lane_out)
            children = succ[succ_offsets[lane] : succ_offsets[lane + 1]]
            closing = parent >= 0 and lane in path[:-1]
            leaf = closing or not children or total >= lookahead
            lane_out.append(lane)
            parent_out.append(parent)
            total_out.append(total)
            ptotal_out.append(ptotal)
            leaf_out.append(leaf)
            depth_out.append(depth)
            if not leaf:
                # Reversed so that pops visit successors in their stored order.
                for child in reversed(children):
                    stack.append(
                        (child, index, total + length[child], total, depth + 1, path + (child,))
                    )
        offsets.append(len(lane_out))
    lanes = np.array(lane_out, np.int64)
    counts = np.diff(np.array(offsets, np.int64))
    direction = lane_directions(graph)
    root = np.repeat(np.arange(graph.num_lanes), counts)
    angle = turn_angle(direction[root], direction[lanes])
    # Command order [left, forward, right, unknown]: left takes the largest angle, right the
    # smallest, forward and unknown the smallest |angle| (RETRIEVAL.md step 5).
    keys = np.stack([-angle, np.abs(angle), angle, np.abs(angle)])
    return _Trees(
        keys=keys,
        offsets=np.array(offsets, np.int64),
        lane=lanes,
        parent=np.array(parent_out, np.int64),
        total=np.array(total_out, np.float64),
        parent_total=np.array(ptotal_out, np.float64),
        leaf=np.array(leaf_out, bool),
        depth=np.array(depth_out, np.int64),
    )


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + c)`` for each pair (int64)."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    shift = np.repeat(starts - (np.cumsum(counts) - counts), counts)
    return np.arange(total, dtype=np.int64) + shift


def _first_of_groups(keys: np.ndarray) -> np.ndarray:
    """Flags marking the first element of each run of equal consecutive keys."""
    flags = np.ones(len(keys), bool)
    flags[1:] = keys[1:] != keys[:-1]
    return flags


def _argmin_per_group(values: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Index of the first minimum of ``values`` within each run of equal ``group`` keys."""
    starts = np.flatnonzero(_first_of_groups(group))
    minimum = np.minimum.reduceat(values, starts)
    run = np.cumsum(_first_of_groups(group)) - 1
    hits = np.flatnonzero(values == minimum[run])
    return hits[_first_of_groups(run[hits])]


def parse_commands(commands: np.ndarray, batch: int) -> np.ndarray:
    """Commands as int [B] in 0..3 or one-hot float/int/bool [B, 4] -> int64 [B]."""
    commands = np.asarray(commands)
    if commands.ndim == 2 and commands.shape == (batch, 4):
        return np.argmax(commands, axis=1).astype(np.int64)
    if commands.shape != (batch,) or not np.issubdtype(commands.dtype, np.integer):
        raise ValueError(
            f"commands must be int [B={batch}] in 0..3 or one-hot [B, 4] "
            f"({', '.join(COMMAND_NAMES)}), got {commands.dtype} {commands.shape}"
        )
    if commands.size and (commands.min() < 0 or commands.max() > 3):
        raise ValueError(
            f"commands must lie in 0..3 ({', '.join(COMMAND_NAMES)}), got "
            f"{commands.min()}..{commands.max()}"
        )
    return commands.astype(np.int64)


def _segment_table(graph: LaneGraph) -> np.ndarray:
    """float64 [5, V] per vertex: x, y, dx, dy of the segment leaving it, 1 / length^2 (0 for
    a lane's last vertex, whose segment is the vertex itself)."""
    end = graph.segment_end
    ax, ay = graph.vertices[:, 0], graph.vertices[:, 1]
    dx, dy = graph.vertices[end, 0] - ax, graph.vertices[end, 1] - ay
    length2 = dx * dx + dy * dy
    inverse = np.where(length2 > 0, 1.0 / np.where(length2 > 0, length2, 1.0), 0.0)
    return np.stack([ax, ay, dx, dy, inverse])


def _distances(
    x, y, table: np.ndarray, positions: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance from points (x, y) to listed segments and to their first vertex.

    ``table`` holds columns of :func:`_segment_table` ([5, K]); x, y are scalars or [K];
    ``positions``: float64 ``arange(K)`` if the caller has one at hand.
    Returns (float64 [K] squared segment distance, complex128 [K] squared vertex distance
    + 1j * position), the complex form so one ``minimum.reduceat`` yields each run's
    nearest vertex and where it is (complex order is lexicographic).
    """
    px = x - table[0]
    py = y - table[1]
    dx, dy = table[2], table[3]
    t = (px * dx + py * dy) * table[4]
    np.maximum(t, 0.0, out=t)
    np.minimum(t, 1.0, out=t)
    ex = px - t * dx
    ey = py - t * dy
    closest = np.empty(len(px), np.complex128)
    closest.real = px * px + py * py
    closest.imag = np.arange(len(px)) if positions is None else positions
    return ex * ex + ey * ey, closest


@dataclasses.dataclass(frozen=True, eq=False)
class _StartIndex:
    """Cell -> centerline vertices that can matter for a start lane anywhere in the cell, split
    into runs of one lane each (items ascend by vertex, hence by lane, within a cell).

    Attributes:
      grid: the cell lists (items are vertex indices).
      run_offsets: int64 [C + 1]: runs of cell ``c`` are ``run_offsets[c]:run_offsets[c+1]``.
      run_start: int64 [R], position of the run's first item in ``grid.items``.
      run_length: int64 [R], items in the run.
      run_lane: int64 [R], the lane of the run.
      run_reach2: float64 [R], squared start-lane reach of that lane (radius + width / 2).
    """

    grid: GridIndex
    run_offsets: np.ndarray
    run_start: np.ndarray
    run_length: np.ndarray
    run_lane: np.ndarray
    run_reach2: np.ndarray


class Retriever:
    """Fixed-N priors from a memory bank for ego poses and driving commands.

    Args:
      graph: the lane graph the bank was built on.
      bank: the memory bank.
      num_priors: N slots (bins of ``bin_size`` m; look-ahead N * bin_size m).
      strategy: ``"intention"`` (the paper's) or ``"proximity"`` (N nearest nodes).
      bin_size: metres per slot.
      search_radius: start-lane radius (m) around the ego, beyond half the lane width.
      heading_tolerance: rad; start lanes whose heading differs more are dropped.
      index_cell, node_cell: grid cell sizes (m) of the start-lane and node indexes.
      chunk: poses processed together in ``retrieve_batch`` (keeps work arrays in cache).

    ``retrieve`` runs a scalar path tuned for one pose; ``retrieve_batch`` runs array code
    over many poses. Both apply the same arithmetic to the same tables, and the tests hold
    them equal element for element.
    """

    def __init__(
        self,
        graph: LaneGraph,
        bank: MemoryBank,
        num_priors: int = NUM_PRIORS,
        strategy: str = "intention",
        *,
        bin_size: float = BIN_SIZE,
        search_radius: float = SEARCH_RADIUS,
        heading_tolerance: float = HEADING_TOLERANCE,
        index_cell: float = 10.0,
        node_cell: float = 20.0,
        chunk: int = 256,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if num_priors < 1 or chunk < 1:
            raise ValueError(f"num_priors and chunk must be >= 1, got {num_priors}, {chunk}")
        if not (bin_size > 0 and search_radius >= 0 and 0 <= heading_tolerance <= math.pi):
            raise ValueError(
                "bin_size must be > 0 m, search_radius >= 0 m and heading_tolerance in [0, pi] rad"
            )
        fingerprint = bank.manifest.get("graph", {}).get("fingerprint")
        if fingerprint != graph.fingerprint:
            raise ValueError(
                f"the memory bank was built on another lane graph (bank: "
                f"{bank.manifest.get('graph', {}).get('source')!r}, fingerprint "
                f"{str(fingerprint)[:12]}; graph: {graph.source!r}, {graph.fingerprint[:12]}); "
                "load the network the bank was built from"
            )
        self.graph = graph
        self.bank = bank
        self.num_priors = int(num_priors)
        self.strategy = strategy
        self.bin_size = float(bin_size)
        self.lookahead = self.num_priors * self.bin_size
        self.search_radius = float(search_radius)
        self.heading_tolerance = float(heading_tolerance)
        self.chunk = int(chunk)
        node_xy = np.asarray(bank.node_xy, np.float64)
        self._node_xy = node_xy
        self._node_x = np.ascontiguousarray(node_xy[:, 0])
        self._node_y = np.ascontiguousarray(node_xy[:, 1])
        self._node_lane = np.asarray(bank.node_lane, np.int32)
        self._lane_nodes = np.asarray(bank.lane_node_offsets, np.int64)
        if strategy == "intention":
            self._start_index = self._build_start_index(index_cell)
            self._segments = _segment_table(graph)
            # The scalar path's tables: segments in cell order (a query slices a view instead
            # of gathering), and per-cell / per-run numbers as Python ints and floats.
            start = self._start_index
            self._cell_segments = np.ascontiguousarray(self._segments[:, start.grid.items])
            counts = np.diff(start.grid.offsets)
            self._positions = np.arange(int(counts.max()) if len(counts) else 0, dtype=np.float64)
            self._cell_offsets = start.grid.offsets.tolist()
            self._cell_runs = start.run_offsets.tolist()
            run_cell = np.repeat(np.arange(len(counts)), np.diff(start.run_offsets))
            self._run_local = start.run_start - start.grid.offsets[run_cell]
            self._run_reach2 = start.run_reach2.tolist()
            self._run_lane = start.run_lane.tolist()
            self._vertex_heading = graph.vertex_heading.tolist()
            self._trees = build_trees(graph, self.lookahead)
            self._tree_lane = self._trees.lane.tolist()
            self._tree_parent = self._trees.parent.tolist()
            self._lane_nodes_list = self._lane_nodes.tolist()
            self._node_x_list = self._node_x.tolist()
            self._node_y_list = self._node_y.tolist()
        else:
            self._node_index = grid_index(node_xy, node_xy, node_cell)

    def _build_start_index(self, cell: float) -> _StartIndex:
        """Every vertex whose segment can lie within the start-lane reach (plus one vertex
        spacing, so the lane's closest vertex is listed too) of some point of the cell."""
        graph = self.graph
        reach = (
            self.search_radius
            + (graph.width.max() / 2 if graph.num_lanes else 0.0)
            + graph.max_spacing
        )
        a, b = graph.vertices, graph.vertices[graph.segment_end]
        grid = grid_index(np.minimum(a, b) - reach, np.maximum(a, b) + reach, cell)
        lanes = graph.vertex_lane[grid.items]
        cells = np.repeat(np.arange(len(grid.offsets) - 1), np.diff(grid.offsets))
        fresh = np.ones(len(lanes), bool)
        fresh[1:] = (lanes[1:] != lanes[:-1]) | (cells[1:] != cells[:-1])
        run_start = np.flatnonzero(fresh)
        run_offsets = np.zeros(len(grid.offsets), np.int64)
        np.cumsum(
            np.bincount(cells[run_start], minlength=len(grid.offsets) - 1), out=run_offsets[1:]
        )
        run_lane = lanes[run_start]
        run_reach = self.search_radius + graph.width[run_lane] * 0.5
        return _StartIndex(
            grid=grid,
            run_offsets=run_offsets,
            run_start=run_start,
            run_length=np.diff(np.r_[run_start, len(lanes)]),
            run_lane=run_lane,
            run_reach2=run_reach * run_reach,
        )

    # ------------------------------------------------------------------------------ public

    def retrieve(self, x: float, y: float, yaw: float, command: int | np.ndarray) -> Priors:
        """Priors for one map-frame pose (x, y m; yaw rad) and command (0..3 or one-hot [4])."""
        x, y, yaw = float(x), float(y), float(yaw)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            raise ValueError("pose holds NaN or inf; pass finite map-frame x, y (m), yaw (rad)")
        if isinstance(command, int | np.integer) and not isinstance(command, bool):
            code = int(command)
            if not 0 <= code <= 3:
                raise ValueError(
                    f"commands must lie in 0..3 ({', '.join(COMMAND_NAMES)}), got {code}"
                )
        else:
            command = np.asarray(command)
            commands = command[None] if command.ndim == 1 else np.array([command])
            code = int(parse_commands(commands, 1)[0])
        if self.strategy == "proximity":
            nodes = self._nearest_nodes(np.array([[x, y, yaw]]))[0]
            nodes = nodes[nodes >= 0]
            return self._assemble_one(
                yaw,
                list(range(len(nodes))),
                nodes.tolist(),
                (self._node_x[nodes] - x).tolist(),
                (self._node_y[nodes] - y).tolist(),
            )
        return self._assemble_one(yaw, *self._nodes_one(x, y, yaw, code))

    def retrieve_batch(
        self,
        poses: np.ndarray,
        commands: np.ndarray,
        *,
        out: Priors | None = None,
        workers: int = 1,
    ) -> Priors:
        """Priors for B poses: ``poses`` float [B, 3] (x m, y m, yaw rad, map frame),
        ``commands`` int [B] in 0..3 or one-hot [B, 4]; arrays stacked as [B, N, ...].

        ``out``: Priors of the same shapes and dtypes to fill in place (reusing one buffer
        across calls saves allocating and first-touching B x N x Dm floats each time).
        ``workers``: threads sharing the chunks of the batch (results do not depend on it).
        """
        poses = np.asarray(poses, np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must be float [B, 3] (x, y, yaw), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses hold NaN or inf; pass finite map-frame x, y (m), yaw (rad)")
        commands = parse_commands(commands, len(poses))
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        batch, slots = len(poses), self.num_priors
        shapes = {
            "embeddings": ((batch, slots, self.bank.dim), np.float32),
            "positions": ((batch, slots, 2), np.float32),
            "mask": ((batch, slots), bool),
            "lane_ids": ((batch, slots), np.int32),
            "node_ids": ((batch, slots), np.int32),
        }
        if out is None:
            out = Priors(
                **{name: np.empty(shape, dtype) for name, (shape, dtype) in shapes.items()}
            )
        for name, (shape, dtype) in shapes.items():
            array = getattr(out, name)
            if array.shape != shape or array.dtype != dtype:
                raise ValueError(
                    f"out.{name} is {array.dtype} {array.shape}, expected {np.dtype(dtype)} {shape}"
                )
        parts = [
            slice(begin, min(begin + self.chunk, batch)) for begin in range(0, batch, self.chunk)
        ]
        if workers > 1 and len(parts) > 1:
            # Chunks fill disjoint rows; numpy releases the GIL inside its larger loops.
            with concurrent.futures.ThreadPoolExecutor(workers) as pool:
                list(pool.map(lambda part: self._fill(out, part, poses, commands), parts))
        else:
            for part in parts:
                self._fill(out, part, poses, commands)
        return out

    def _fill(self, out: Priors, part: slice, poses: np.ndarray, commands: np.ndarray) -> None:
        if self.strategy == "proximity":
            nodes = self._nearest_nodes(poses[part])
        else:
            nodes = self._intention_nodes(poses[part], commands[part])
        self._assemble_into(out, part, poses[part], nodes)

    def route(self, x: float, y: float, yaw: float, command: int) -> np.ndarray:
        """Lane indices (int64) of the path the intention strategy picks; empty if none."""
        if self.strategy != "intention":
            raise ValueError("route() belongs to the intention strategy")
        code = int(parse_commands(np.array([command]), 1)[0])
        start, vertex = self._start_one(float(x), float(y), float(yaw))
        if start < 0:
            return np.zeros(0, np.int64)
        return np.array(self._path_one(self._choose_one(start, vertex, code)), np.int64)

    # ------------------------------------------------------------------- one pose, scalar

    def _start_one(self, x: float, y: float, yaw: float) -> tuple[int, int]:
        """(start lane, its closest vertex) for one pose, (-1, -1) if none."""
        index = self._start_index
        grid = index.grid
        i = min(max(int((x - grid.origin[0]) // grid.cell), 0), grid.shape[0] - 1)
        j = min(max(int((y - grid.origin[1]) // grid.cell), 0), grid.shape[1] - 1)
        cell = i * grid.shape[1] + j
        first, stop = self._cell_offsets[cell], self._cell_offsets[cell + 1]
        if first == stop:
            return -1, -1
        segment2, closest = _distances(
            x, y, self._cell_segments[:, first:stop], self._positions[: stop - first]
        )
        r0, r1 = self._cell_runs[cell], self._cell_runs[cell + 1]
        local = self._run_local[r0:r1]
        near2 = np.minimum.reduceat(segment2, local).tolist()
        # Complex minimum is lexicographic: (smallest squared distance, first position).
        closest = np.minimum.reduceat(closest, local).tolist()
        # A cell has few runs (lanes): plain floats from here, the same IEEE operations as
        # the batch path's arrays (Python's float % and np.mod agree to the bit).
        best, best_distance, best_vertex = -1, math.inf, -1
        reach2, heading, items = self._run_reach2, self._vertex_heading, grid.items
        for k in range(r1 - r0):
            if not near2[k] <= reach2[r0 + k]:
                continue
            vertex = int(items[first + int(closest[k].imag)])
            turn = abs((heading[vertex] - yaw + math.pi) % (2 * math.pi) - math.pi)
            if turn <= self.heading_tolerance and closest[k].real < best_distance:
                best, best_distance, best_vertex = r0 + k, closest[k].real, vertex
        if best < 0:
            return -1, -1
        return self._run_lane[best], best_vertex

    def _choose_one(self, start: int, vertex: int, command: int) -> int:
        """Chosen DFS tree node (global index) for one pose with a start lane."""
        trees = self._trees
        remaining = self.graph.lane_length[start] - self.graph.vertex_arclength[vertex]
        a, b = int(trees.offsets[start]), int(trees.offsets[start + 1])
        candidate = (trees.parent_total[a:b] + remaining < self.lookahead) & (
            (trees.total[a:b] + remaining >= self.lookahead) | trees.leaf[a:b]
        )
        nodes = np.flatnonzero(candidate)
        return a + int(nodes[np.argmin(trees.keys[command, a:b][nodes])])

    def _path_one(self, node: int) -> list[int]:
        lane, parent = self._tree_lane, self._tree_parent
        path = []
        while node >= 0:
            path.append(lane[node])
            node = parent[node]
        return path[::-1]

    def _nodes_one(
        self, x: float, y: float, yaw: float, command: int
    ) -> tuple[list[int], list[int], list[float], list[float]]:
        """Filled slots of one pose (RETRIEVAL.md steps 1-6): slot indices, node indices and
        the nodes' offsets from the ego (dx, dy map frame, m), in slot order."""
        filled: tuple[list[int], list[int], list[float], list[float]] = ([], [], [], [])
        start, vertex = self._start_one(x, y, yaw)
        if start < 0:
            return filled
        path = self._path_one(self._choose_one(start, vertex, command))
        # Few nodes per query: plain loops over Python floats beat a dozen numpy calls. Same
        # float64 operations in the same order as the batch path, so results agree to the bit.
        offsets, node_x, node_y = self._lane_nodes_list, self._node_x_list, self._node_y_list
        cos, sin = math.cos(yaw), math.sin(yaw)
        lookahead, bin_size, slots = self.lookahead, self.bin_size, self.num_priors
        cumulative, previous_x, previous_y, last = 0.0, 0.0, 0.0, -1
        slot_list, node_list, dx_list, dy_list = filled
        for lane in path:
            for node in range(offsets[lane], offsets[lane + 1]):
                dx, dy = node_x[node] - x, node_y[node] - y
                if dx * cos + dy * sin < 0:
                    continue  # behind the ego
                ex, ey = dx - previous_x, dy - previous_y
                cumulative += math.sqrt(ex * ex + ey * ey)
                slot = int(cumulative / bin_size)
                if cumulative > lookahead or slot >= slots:
                    return filled
                if slot != last:
                    slot_list.append(slot)
                    node_list.append(node)
                    dx_list.append(dx)
                    dy_list.append(dy)
                    last = slot
                previous_x, previous_y = dx, dy
        return filled

    def _assemble_one(
        self, yaw: float, slots: list[int], nodes: list[int], dxs: list[float], dys: list[float]
    ) -> Priors:
        """Priors of one pose from its filled slots (see :meth:`_nodes_one`)."""
        count = self.num_priors
        embeddings = np.zeros((count, self.bank.dim), np.float32)
        positions = np.zeros((count, 2), np.float32)
        mask = np.zeros(count, bool)
        lanes = np.full(count, -1, np.int32)
        node_ids = np.full(count, -1, np.int32)
        if slots:
            where = np.array(slots, np.intp)
            picked = np.array(nodes, np.int64)
            dx, dy = np.array(dxs), np.array(dys)
            embeddings[where] = self.bank.embedding(picked)
            cos, sin = math.cos(-yaw), math.sin(-yaw)
            positions[where, 0] = dx * cos - dy * sin
            positions[where, 1] = dx * sin + dy * cos
            mask[where] = True
            lanes[where] = self._node_lane[picked]
            node_ids[where] = picked
        return Priors(
            embeddings=embeddings, positions=positions, mask=mask, lane_ids=lanes, node_ids=node_ids
        )

    # --------------------------------------------------------------------- many poses, arrays

    def _start_lanes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start lane (int64 [B], -1 if none) and its vertex closest to the ego (int64 [B])."""
        index = self._start_index
        grid = index.grid
        batch = len(poses)
        start = np.full(batch, -1, np.int64)
        vertex = np.full(batch, -1, np.int64)
        x, y, yaw = poses[:, 0], poses[:, 1], poses[:, 2]
        cell = grid.cell_of(x, y)
        first = grid.offsets[cell]
        counts = grid.offsets[cell + 1] - first
        if counts.sum() == 0:
            return start, vertex
        position = _ranges(first, counts)
        query = np.repeat(np.arange(batch), counts)
        segment2, closest = _distances(x[query], y[query], self._segments[:, grid.items[position]])
        run_first = index.run_offsets[cell]
        run_counts = index.run_offsets[cell + 1] - run_first
        run = _ranges(run_first, run_counts)
        starts = index.run_start[run] + np.repeat(np.cumsum(counts) - counts - first, run_counts)
        near2 = np.minimum.reduceat(segment2, starts)
        ok = np.flatnonzero(near2 <= index.run_reach2[run])
        if len(ok) == 0:
            return start, vertex
        closest = np.minimum.reduceat(closest, starts)[ok]
        closest_vertex = grid.items[position[closest.imag.astype(np.int64)]]
        run_query = np.repeat(np.arange(batch), run_counts)[ok]
        turn = np.abs(
            np.mod(self.graph.vertex_heading[closest_vertex] - yaw[run_query] + np.pi, 2 * np.pi)
            - np.pi
        )
        keep = np.flatnonzero(turn <= self.heading_tolerance)
        if len(keep) == 0:
            return start, vertex
        best = keep[_argmin_per_group(closest.real[keep], run_query[keep])]
        start[run_query[best]] = index.run_lane[run[ok[best]]]
        vertex[run_query[best]] = closest_vertex[best]
        return start, vertex

    def _choose(self, commands: np.ndarray, start: np.ndarray, vertex: np.ndarray) -> np.ndarray:
        """Chosen DFS tree node (global index, -1 without start lane) per query."""
        graph, trees = self.graph, self._trees
        chosen = np.full(len(start), -1, np.int64)
        valid = np.flatnonzero(start >= 0)
        if len(valid) == 0:
            return chosen
        s = start[valid]
        remaining = graph.lane_length[s] - graph.vertex_arclength[vertex[valid]]
        first = trees.offsets[s]
        counts = trees.offsets[s + 1] - first
        node = _ranges(first, counts)
        owner = np.repeat(np.arange(len(valid)), counts)
        r = remaining[owner]
        candidate = np.flatnonzero(
            (trees.parent_total[node] + r < self.lookahead)
            & ((trees.total[node] + r >= self.lookahead) | trees.leaf[node])
        )
        node, owner = node[candidate], owner[candidate]
        key = trees.keys[commands[valid][owner], node]
        pick = _argmin_per_group(key, owner)
        chosen[valid[owner[pick]]] = node[pick]
        return chosen

    def _paths(self, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flattened lane paths of chosen tree nodes: (query int64 [P], lane int64 [P])."""
        trees = self._trees
        valid = np.flatnonzero(chosen >= 0)
        if len(valid) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        depth = trees.depth[chosen[valid]]
        table = np.full((len(valid), int(depth.max()) + 1), -1, np.int64)
        current = chosen[valid].copy()
        column = depth.copy()
        alive = np.arange(len(valid))
        while len(alive):
            table[alive, column[alive]] = trees.lane[current[alive]]
            current[alive] = trees.parent[current[alive]]
            column[alive] -= 1
            alive = alive[current[alive] >= 0]
        rows, cols = np.nonzero(table >= 0)
        return valid[rows], table[rows, cols]

    def _intention_nodes(self, poses: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Node index per (query, slot), int64 [B, N], -1 for empty slots."""
        batch, slots = len(poses), self.num_priors
        nodes = np.full((batch, slots), -1, np.int64)
        start, vertex = self._start_lanes(poses)
        query, lane = self._paths(self._choose(commands, start, vertex))
        if len(query) == 0:
            return nodes
        first = self._lane_nodes[lane]
        counts = self._lane_nodes[lane + 1] - first
        node = _ranges(first, counts)
        owner = np.repeat(query, counts)
        dx = self._node_x[node] - poses[owner, 0]
        dy = self._node_y[node] - poses[owner, 1]
        # math.cos, not np.cos: the scalar path uses it, and the two must agree to the bit.
        cos = np.array([math.cos(v) for v in poses[:, 2].tolist()])
        sin = np.array([math.sin(v) for v in poses[:, 2].tolist()])
        ahead = np.flatnonzero(dx * cos[owner] + dy * sin[owner] >= 0)
        node, owner, dx, dy = node[ahead], owner[ahead], dx[ahead], dy[ahead]
        if len(node) == 0:
            return nodes
        # Steps: ego to the first node, then node to node; each query's running distance is
        # the cumsum of its own row (sequential, as in the scalar path).
        heads = _first_of_groups(owner)
        head_at = np.flatnonzero(heads)
        column = np.arange(len(node)) - np.repeat(head_at, np.diff(np.r_[head_at, len(node)]))
        previous_x = np.empty(len(node))
        previous_y = np.empty(len(node))
        previous_x[1:], previous_y[1:] = dx[:-1], dy[:-1]
        previous_x[heads], previous_y[heads] = 0.0, 0.0
        ex, ey = dx - previous_x, dy - previous_y
        table = np.full((batch, int(column.max()) + 1), np.inf)
        table[owner, column] = np.sqrt(ex * ex + ey * ey)
        cumulative = np.cumsum(table, axis=1)[owner, column]
        slot = (cumulative / self.bin_size).astype(np.int64)
        keep = np.flatnonzero((cumulative <= self.lookahead) & (slot < slots))
        owner, slot, node = owner[keep], slot[keep], node[keep]
        fresh = _first_of_groups(owner * (slots + 1) + slot)
        nodes[owner[fresh], slot[fresh]] = node[fresh]
        return nodes

    def _nearest_nodes(self, poses: np.ndarray) -> np.ndarray:
        """The N nodes nearest each pose, nearest first (ties by node index): int64 [B, N].

        Array code over the batch: each query takes the nodes of the (2r + 1)^2 grid cells
        around its own; if at least N of them lie closer than the block's nearest edge
        (nothing outside the block can be closer), its N nearest are final, otherwise r
        doubles for the queries still open. A block covering the whole grid takes every node.
        """
        batch, slots = len(poses), self.num_priors
        nodes = np.full((batch, slots), -1, np.int64)
        if len(self._node_xy) == 0 or batch == 0:
            return nodes
        grid = self._node_index
        nx, ny = grid.shape
        x, y = poses[:, 0], poses[:, 1]
        # Unclipped cell of each query; the grid holds every node, so a block side at or
        # beyond the grid's edge has no node behind it.
        ci = np.floor((x - grid.origin[0]) / grid.cell).astype(np.int64)
        cj = np.floor((y - grid.origin[1]) / grid.cell).astype(np.int64)
        pending = np.arange(batch)
        reach = PROXIMITY_REACH
        while len(pending):
            qi, qj, qx, qy = ci[pending], cj[pending], x[pending], y[pending]
            i0, i1 = np.maximum(qi - reach, 0), np.minimum(qi + reach, nx - 1)
            j0, j1 = np.maximum(qj - reach, 0), np.minimum(qj + reach, ny - 1)
            everything = (
                (qi - reach <= 0)
                & (qi + reach >= nx - 1)
                & (qj - reach <= 0)
                & (qj + reach >= ny - 1)
            )
            # Distance from the query to the nearest block side with cells behind it.
            sides = np.stack(
                [
                    np.where(
                        qi - reach > 0, qx - (grid.origin[0] + (qi - reach) * grid.cell), np.inf
                    ),
                    np.where(
                        qi + reach < nx - 1,
                        grid.origin[0] + (qi + reach + 1) * grid.cell - qx,
                        np.inf,
                    ),
                    np.where(
                        qj - reach > 0, qy - (grid.origin[1] + (qj - reach) * grid.cell), np.inf
                    ),
                    np.where(
                        qj + reach < ny - 1,
                        grid.origin[1] + (qj + reach + 1) * grid.cell - qy,
                        np.inf,
                    ),
                ]
            )
            # A margin for the rounding of cell boundaries.
            radius = sides.min(axis=0) - 1e-6 * (1.0 + np.abs(qx) + np.abs(qy))
            rows = np.maximum(i1 - i0 + 1, 0) * (j1 >= j0)
            owner_row = np.repeat(np.arange(len(pending)), rows)
            i = i0[owner_row] + (
                np.arange(len(owner_row)) - np.repeat(np.cumsum(rows) - rows, rows)
            )
            first = grid.offsets[i * ny + j0[owner_row]]
            counts = grid.offsets[i * ny + j1[owner_row] + 1] - first
            found = grid.items[_ranges(first, counts)]
            owner = np.repeat(owner_row, counts)
            distance = np.hypot(self._node_x[found] - qx[owner], self._node_y[found] - qy[owner])
            near = distance < radius[owner]
            close = np.bincount(owner[near], minlength=len(pending))
            done = everything | (close >= slots)
            # A finished query's N nearest all lie within its radius (or it took everything).
            take = done[owner] & (near | everything[owner])
            found, owner, distance = found[take], owner[take], distance[take]
            order = np.lexsort((found, distance, owner))
            found, owner = found[order], owner[order]
            heads = np.flatnonzero(_first_of_groups(owner))
            rank = np.arange(len(owner)) - np.repeat(heads, np.diff(np.r_[heads, len(owner)]))
            keep = rank < slots
            nodes[pending[owner[keep]], rank[keep]] = found[keep]
            pending = pending[~done]
            reach *= 2
        return nodes

    def _assemble_into(
        self, out: Priors, part: slice, poses: np.ndarray, nodes: np.ndarray
    ) -> None:
        """Write embeddings and ego-frame positions of node indices int64 [b, N] (-1 empty)
        into rows ``part`` of the batch outputs."""
        mask = nodes >= 0
        empty = ~mask
        out.mask[part] = mask
        out.node_ids[part] = nodes
        embeddings = out.embeddings[part]
        if not mask.any():
            embeddings[...] = 0.0
            out.positions[part] = 0.0
            out.lane_ids[part] = -1
            return
        picked = np.where(mask, nodes, 0)
        self.bank.embedding(picked, out=embeddings)
        embeddings[empty] = 0.0
        yaw = poses[:, 2].tolist()
        cos = np.array([math.cos(-v) for v in yaw])[:, None]
        sin = np.array([math.sin(-v) for v in yaw])[:, None]
        dx = self._node_x[picked] - poses[:, :1]
        dy = self._node_y[picked] - poses[:, 1:2]
        positions = out.positions[part]
        positions[..., 0] = dx * cos - dy * sin
        positions[..., 1] = dx * sin + dy * cos
        positions[empty] = 0.0
        out.lane_ids[part] = np.where(mask, self._node_lane[picked], -1)
