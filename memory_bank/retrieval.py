"""Intention-guided (and proximity) retrieval of fixed-N padded priors from a memory bank.

RETRIEVAL.md, as the authors' release does it: start lane within 5 m and 60 degrees, the
remaining length on it, a DFS over successor lanes to 100 m, the candidate whose turn angle
fits the driving command, then the first bank node in each 5 m bin ahead of the ego.

Everything is array code over precomputed tables, vectorised over a batch of poses; a
single query is a batch of one, so single and batched calls give identical arrays:
- a grid whose cells list every centerline vertex that can be near any point of the cell;
- per start lane, the DFS tree of successor lanes for remaining length 0 (the largest one);
  a query with remaining length r prunes it arithmetically (no graph walk per query).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from memory_bank.bank import MemoryBank
from memory_bank.lane_graph import GridIndex, LaneGraph, grid_index, point_segment_distance

# RETRIEVAL.md / release memory_config.py: N = 20 bins of 5 m, 5 m radius, 60 degrees.
NUM_PRIORS = 20
BIN_SIZE = 5.0
SEARCH_RADIUS = 5.0
HEADING_TOLERANCE = math.radians(60.0)
# NAVSIM driving command order: [left, forward, right, unknown].
COMMANDS = ("left", "forward", "right", "unknown")
# Turn angles are compared after rounding to this many degrees, so that parallel lanes
# (identical directions up to float rounding) tie and the first candidate in DFS order wins.
ANGLE_DECIMALS = 9
STRATEGIES = ("intention", "proximity")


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
    """

    offsets: np.ndarray
    lane: np.ndarray
    parent: np.ndarray
    total: np.ndarray
    parent_total: np.ndarray
    leaf: np.ndarray
    depth: np.ndarray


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
            children = succ[succ_offsets[lane]:succ_offsets[lane + 1]]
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
                    stack.append((child, index, total + length[child], total, depth + 1,
                                  path + (child,)))
        offsets.append(len(lane_out))
    return _Trees(
        offsets=np.array(offsets, np.int64),
        lane=np.array(lane_out, np.int64),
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
        raise ValueError(f"commands must be int [B={batch}] in 0..3 or one-hot [B, 4] "
                         f"({', '.join(COMMANDS)}), got {commands.dtype} {commands.shape}")
    if commands.size and (commands.min() < 0 or commands.max() > 3):
        raise ValueError(f"commands must lie in 0..3 ({', '.join(COMMANDS)}), got "
                         f"{commands.min()}..{commands.max()}")
    return commands.astype(np.int64)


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
    """

    def __init__(self, graph: LaneGraph, bank: MemoryBank, num_priors: int = NUM_PRIORS,
                 strategy: str = "intention", *, bin_size: float = BIN_SIZE,
                 search_radius: float = SEARCH_RADIUS,
                 heading_tolerance: float = HEADING_TOLERANCE, index_cell: float = 12.0,
                 node_cell: float = 20.0) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if num_priors < 1:
            raise ValueError(f"num_priors must be >= 1, got {num_priors}")
        if not (bin_size > 0 and search_radius >= 0 and 0 <= heading_tolerance <= math.pi):
            raise ValueError("bin_size must be > 0 m, search_radius >= 0 m and "
                             "heading_tolerance in [0, pi] rad")
        fingerprint = bank.manifest.get("graph", {}).get("fingerprint")
        if fingerprint != graph.fingerprint:
            raise ValueError(
                f"the memory bank was built on another lane graph (bank: "
                f"{bank.manifest.get('graph', {}).get('source')!r}, fingerprint "
                f"{str(fingerprint)[:12]}; graph: {graph.source!r}, {graph.fingerprint[:12]}); "
                "load the network the bank was built from")
        self.graph = graph
        self.bank = bank
        self.num_priors = int(num_priors)
        self.strategy = strategy
        self.bin_size = float(bin_size)
        self.lookahead = self.num_priors * self.bin_size
        self.search_radius = float(search_radius)
        self.heading_tolerance = float(heading_tolerance)
        self._node_xy = np.asarray(bank.node_xy, np.float64)
        self._lane_nodes = np.asarray(bank.lane_node_offsets, np.int64)
        self._segment_end = graph.segment_end
        if strategy == "intention":
            self._vertex_index = self._candidate_index(index_cell)
            self._trees = build_trees(graph, self.lookahead)
            first = graph.vertices[graph.vertex_offsets[:-1]]
            last = graph.vertices[graph.vertex_offsets[1:] - 1]
            chord = last - first
            norm = np.hypot(chord[:, 0], chord[:, 1])
            self._direction = chord / np.where(norm > 0, norm, 1.0)[:, None]
        else:
            self._node_index = grid_index(self._node_xy, self._node_xy, node_cell)

    def _candidate_index(self, cell: float) -> GridIndex:
        """Cell -> every vertex whose segment can lie within the start-lane radius (plus half
        the widest lane, plus one vertex spacing so the closest vertex is listed too) of some
        point of the cell; one cell lookup per query then finds all candidates."""
        graph = self.graph
        reach = self.search_radius + (graph.width.max() / 2 if graph.num_lanes else 0.0) \
            + graph.max_spacing
        a, b = graph.vertices, graph.vertices[self._segment_end]
        return grid_index(np.minimum(a, b) - reach, np.maximum(a, b) + reach, cell)

    # ------------------------------------------------------------------------------ public

    def retrieve(self, x: float, y: float, yaw: float, command: int | np.ndarray) -> Priors:
        """Priors for one map-frame pose (x, y m; yaw rad) and command (0..3 or one-hot [4])."""
        command = np.asarray(command)
        commands = command[None] if command.ndim == 1 else np.array([command])
        return self.retrieve_batch(np.array([[x, y, yaw]], np.float64), commands)[0]

    def retrieve_batch(self, poses: np.ndarray, commands: np.ndarray) -> Priors:
        """Priors for B poses: ``poses`` float [B, 3] (x m, y m, yaw rad, map frame),
        ``commands`` int [B] in 0..3 or one-hot [B, 4]; arrays stacked as [B, N, ...]."""
        poses = np.asarray(poses, np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must be float [B, 3] (x, y, yaw), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses hold NaN or inf; pass finite map-frame x, y (m), yaw (rad)")
        commands = parse_commands(commands, len(poses))
        if self.strategy == "proximity":
            nodes = self._nearest_nodes(poses)
        else:
            nodes = self._intention_nodes(poses, commands)
        return self._assemble(poses, nodes)

    def route(self, x: float, y: float, yaw: float, command: int) -> np.ndarray:
        """Lane indices (int64) of the path the intention strategy picks; empty if none."""
        poses = np.array([[x, y, yaw]], np.float64)
        start, vertex = self._start_lanes(poses)
        if start[0] < 0:
            return np.zeros(0, np.int64)
        chosen = self._choose(poses, parse_commands(np.array([command]), 1), start, vertex)
        return self._paths(chosen)[1]

    # --------------------------------------------------------------------------- internals

    def _start_lanes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start lane (int64 [B], -1 if none) and its vertex closest to the ego (int64 [B])."""
        graph = self.graph
        batch = len(poses)
        start = np.full(batch, -1, np.int64)
        vertex = np.full(batch, -1, np.int64)
        index = self._vertex_index
        cell = index.cell_of(poses[:, 0], poses[:, 1])
        first = index.offsets[cell]
        counts = index.offsets[cell + 1] - first
        if counts.sum() == 0:
            return start, vertex
        query = np.repeat(np.arange(batch), counts)
        v = index.items[_ranges(first, counts)]
        px, py = poses[query, 0], poses[query, 1]
        a = graph.vertices[v]
        b = graph.vertices[self._segment_end[v]]
        to_segment = point_segment_distance(px, py, a[:, 0], a[:, 1], b[:, 0], b[:, 1])
        to_vertex = np.hypot(px - a[:, 0], py - a[:, 1])
        lane = graph.vertex_lane[v]
        # Items of a cell ascend by vertex, hence by lane: (query, lane) runs are contiguous.
        group = query * graph.num_lanes + lane
        closest = _argmin_per_group(to_vertex, group)
        heads = np.flatnonzero(_first_of_groups(group))
        near = np.minimum.reduceat(to_segment, heads)
        lane_of, query_of, vertex_of = lane[closest], query[closest], v[closest]
        turn = np.abs(np.mod(graph.vertex_heading[vertex_of] - poses[query_of, 2] + np.pi,
                             2 * np.pi) - np.pi)
        ok = (near <= self.search_radius + graph.width[lane_of] / 2) \
            & (turn <= self.heading_tolerance)
        if not ok.any():
            return start, vertex
        kept = np.flatnonzero(ok)
        best = kept[_argmin_per_group(to_vertex[closest[kept]], query_of[kept])]
        start[query_of[best]] = lane_of[best]
        vertex[query_of[best]] = vertex_of[best]
        return start, vertex

    def _choose(self, poses: np.ndarray, commands: np.ndarray, start: np.ndarray,
                vertex: np.ndarray) -> np.ndarray:
        """Chosen DFS tree node (global index, -1 without start lane) per query."""
        graph, trees = self.graph, self._trees
        chosen = np.full(len(poses), -1, np.int64)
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
        candidate = (trees.parent_total[node] + r < self.lookahead) \
            & ((trees.total[node] + r >= self.lookahead) | trees.leaf[node])
        node, owner = node[candidate], owner[candidate]
        u = self._direction[s[owner]]
        w = self._direction[trees.lane[node]]
        angle = np.degrees(np.arctan2(u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0],
                                      u[:, 0] * w[:, 0] + u[:, 1] * w[:, 1]))
        angle = np.round(angle, ANGLE_DECIMALS)
        command = commands[valid][owner]
        # left: largest angle; right: smallest; forward and unknown: smallest |angle|.
        key = np.where(command == 0, -angle, np.where(command == 2, angle, np.abs(angle)))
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
        width = int(depth.max()) + 1
        table = np.full((len(valid), width), -1, np.int64)
        current = chosen[valid].copy()
        column = depth.copy()
        while True:
            alive = current >= 0
            if not alive.any():
                break
            table[alive, column[alive]] = trees.lane[current[alive]]
            current[alive] = trees.parent[current[alive]]
            column[alive] -= 1
        rows, cols = np.nonzero(table >= 0)
        return valid[rows], table[rows, cols]

    def _intention_nodes(self, poses: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Node index per (query, slot), int64 [B, N], -1 for empty slots."""
        batch, slots = len(poses), self.num_priors
        nodes = np.full((batch, slots), -1, np.int64)
        start, vertex = self._start_lanes(poses)
        chosen = self._choose(poses, commands, start, vertex)
        query, lane = self._paths(chosen)
        if len(query) == 0:
            return nodes
        first = self._lane_nodes[lane]
        counts = self._lane_nodes[lane + 1] - first
        node = _ranges(first, counts)
        owner = np.repeat(query, counts)
        xy = self._node_xy[node]
        delta = xy - poses[owner, :2]
        ahead = delta[:, 0] * np.cos(poses[owner, 2]) + delta[:, 1] * np.sin(poses[owner, 2]) \
            >= 0
        node, owner, xy, delta = node[ahead], owner[ahead], xy[ahead], delta[ahead]
        if len(node) == 0:
            return nodes
        # Ragged -> padded rows so each query's running distance is its own cumsum.
        heads = _first_of_groups(owner)
        column = np.arange(len(node)) - np.repeat(np.flatnonzero(heads),
                                                  np.diff(np.r_[np.flatnonzero(heads),
                                                                len(node)]))
        step = np.empty(len(node))
        step[heads] = np.hypot(delta[heads, 0], delta[heads, 1])
        inner = ~heads
        step[inner] = np.hypot(*(xy[inner] - xy[np.flatnonzero(inner) - 1]).T)
        width = int(column.max()) + 1
        table = np.full((batch, width), np.inf)
        table[owner, column] = step
        cumulative = np.cumsum(table, axis=1)[owner, column]
        keep = cumulative <= self.lookahead
        slot = np.floor(cumulative / self.bin_size).astype(np.int64)
        keep &= slot < slots
        owner, slot, node = owner[keep], slot[keep], node[keep]
        fresh = _first_of_groups(owner * (slots + 1) + slot)
        nodes[owner[fresh], slot[fresh]] = node[fresh]
        return nodes

    def _nearest_nodes(self, poses: np.ndarray) -> np.ndarray:
        """The N nodes nearest each pose, nearest first (ties by node index): int64 [B, N]."""
        batch, slots = len(poses), self.num_priors
        nodes = np.full((batch, slots), -1, np.int64)
        total = len(self._node_xy)
        if total == 0:
            return nodes
        index = self._node_index
        low, high = self._node_xy.min(axis=0), self._node_xy.max(axis=0)
        for row, (x, y, _) in enumerate(poses):
            # Beyond this radius the box holds every node of the bank.
            everything = math.hypot(max(abs(x - low[0]), abs(x - high[0])),
                                    max(abs(y - low[1]), abs(y - high[1])))
            radius = index.cell
            while True:
                found = index.items_in_box((x - radius, y - radius), (x + radius, y + radius))
                distance = np.hypot(self._node_xy[found, 0] - x, self._node_xy[found, 1] - y)
                inside = distance <= radius
                if inside.sum() >= slots or radius >= everything:
                    break
                radius *= 2.0
            found, distance = found[inside], distance[inside]
            order = np.lexsort((found, distance))[:slots]
            nodes[row, :len(order)] = found[order]
        return nodes

    def _assemble(self, poses: np.ndarray, nodes: np.ndarray) -> Priors:
        """Gather embeddings and ego-frame positions of node indices int64 [B, N] (-1 empty)."""
        batch, slots = nodes.shape
        mask = nodes >= 0
        rows, cols = np.nonzero(mask)
        picked = nodes[rows, cols]
        embeddings = np.zeros((batch, slots, self.bank.dim), np.float32)
        positions = np.zeros((batch, slots, 2), np.float32)
        lanes = np.full((batch, slots), -1, np.int32)
        if len(picked):
            embeddings[rows, cols] = self.bank.embedding(picked)
            dx = self._node_xy[picked, 0] - poses[rows, 0]
            dy = self._node_xy[picked, 1] - poses[rows, 1]
            cos, sin = np.cos(-poses[rows, 2]), np.sin(-poses[rows, 2])
            positions[rows, cols, 0] = dx * cos - dy * sin
            positions[rows, cols, 1] = dx * sin + dy * cos
            lanes[rows, cols] = np.asarray(self.bank.node_lane)[picked]
        return Priors(embeddings=embeddings, positions=positions, mask=mask, lane_ids=lanes,
                      node_ids=nodes.astype(np.int32))
