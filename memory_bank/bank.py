"""The memory bank: embeddings of street-level images at nodes every few metres along lanes.

Nodes are stored lane by lane (per-lane node ranges in CSR form, sorted along the lane), so
the retriever reads a lane's nodes as one slice. Storage is a directory of plain ``.npy``
arrays plus a ``manifest.json`` (format version, map, frame, spacing, encoder, dtype,
checksums); it opens memory-mapped. No pickle anywhere.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

import numpy as np
from tqdm import tqdm

from folders import MANIFEST, read_array_folder, write_array_folder, writer_lock
from memory_bank.numbers import check_number
from roads.lane_graph import LaneGraph

# One place for the on-disk format version; bump it when the layout changes.
FORMAT_VERSION = 1
FORMAT_NAME = "prioreye-memory-bank"
# RETRIEVAL.md: nodes every 5 m along every lane centerline.
DEFAULT_SPACING = 5.0
EMBEDDING_DTYPES = ("float32", "float16", "int8")
# int8 embeddings use a symmetric per-node scale: value = int8 * scale, |int8| <= 127.
INT8_LEVELS = 127.0

Renderer = Callable[[np.ndarray], np.ndarray]
Encoder = Callable[[np.ndarray], np.ndarray]

_NODE_ARRAYS = (
    "node_xy",
    "node_heading",
    "node_lane",
    "node_order",
    "node_arclength",
    "node_capture",
    "lane_node_offsets",
    "embeddings",
)


@dataclasses.dataclass(frozen=True)
class Imperfections:
    """Street-View-like flaws applied by the builder (all off by default).

    Attributes:
      missing_rate: probability that a node has no image (the node is left out).
      duplicate_rate: probability that a node reuses the previous node's capture on the
        same lane (one panorama shared by several nodes): same embedding.
      position_noise: std (m) of Gaussian noise on each stored node coordinate (the image
        is taken at the true place; the recorded position is off).
      seed: seed of the random draws.
    """

    missing_rate: float = 0.0
    duplicate_rate: float = 0.0
    position_noise: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("missing_rate", "duplicate_rate"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value}")
        check_number("position_noise", self.position_noise, low=0.0)


@dataclasses.dataclass(frozen=True, eq=False)
class MemoryBank:
    """Nodes of the bank (M nodes, embedding dim Dm, L lanes of the graph it was built on).

    Attributes:
      node_xy: float64 [M, 2], map-frame node position (x, y), metres.
      node_heading: float32 [M], lane heading at the node, rad in (-pi, pi].
      node_lane: int32 [M], lane index in the lane graph.
      node_order: int32 [M], k of the node's nominal place ``k * spacing`` along its lane
        (gaps show missing nodes).
      node_arclength: float32 [M], distance of the node from the lane start, metres.
      node_capture: int32 [M], node whose image gave this node's embedding (itself unless
        the capture is shared).
      lane_node_offsets: int64 [L + 1], lane ``l``'s nodes are
        ``lane_node_offsets[l]:lane_node_offsets[l + 1]``, sorted along the lane.
      embeddings: [M, Dm] float32, float16 or int8 (possibly a read-only memory map).
      embedding_scale: float32 [M] for int8 (value = int8 * scale), else ``None``.
      manifest: metadata (format version, map name, frame, offset, spacing, encoder, dtype,
        graph fingerprint, imperfections, node count, file checksums once saved).
    """

    node_xy: np.ndarray
    node_heading: np.ndarray
    node_lane: np.ndarray
    node_order: np.ndarray
    node_arclength: np.ndarray
    node_capture: np.ndarray
    lane_node_offsets: np.ndarray
    embeddings: np.ndarray
    embedding_scale: np.ndarray | None
    manifest: Mapping[str, Any]

    @property
    def num_nodes(self) -> int:
        return len(self.node_xy)

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    @property
    def dtype(self) -> str:
        return str(self.embeddings.dtype)

    def embedding(self, nodes: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """float32 [..., Dm] embeddings of node indices ``nodes`` (int [...]), dequantized;
        written into ``out`` (float32 [..., Dm]) when given."""
        nodes = np.asarray(nodes)
        if out is None:
            out = np.empty((*nodes.shape, self.dim), np.float32)
        # A plain-ndarray view of a memory map indexes without np.memmap's per-call overhead.
        table = np.asarray(self.embeddings)
        if table.dtype == np.float32:
            np.take(table, nodes, axis=0, out=out)
        elif self.embedding_scale is None:
            out[...] = np.take(table, nodes, axis=0)
        else:
            scale = np.take(np.asarray(self.embedding_scale), nodes)[..., None]
            np.multiply(np.take(table, nodes, axis=0), scale, out=out)
        return out

    def lane_nodes(self, lane: int) -> np.ndarray:
        """int64 node indices of lane ``lane``, in order along the lane."""
        return np.arange(self.lane_node_offsets[lane], self.lane_node_offsets[lane + 1])

    # ------------------------------------------------------------------------------ build

    @classmethod
    def build(
        cls,
        graph: LaneGraph,
        encode: Encoder,
        render: Renderer,
        *,
        spacing: float = DEFAULT_SPACING,
        batch_size: int = 64,
        dtype: str = "float32",
        imperfections: Imperfections | None = None,
        encoder_name: str = "unnamed",
        renderer_name: str = "unnamed",
        map_name: str | None = None,
        network: str | None = None,
        directory: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
        progress: bool = True,
        run_batches: BatchRunner | None = None,
    ) -> MemoryBank:
        """Place nodes every ``spacing`` m along every lane, render and encode them.

        Args:
          graph: the lane graph (lanes and connectors).
          encode: ``images uint8 [n, H, W, 3] -> float32 [n, Dm]``.
          render: ``poses float64 [n, 3] (x m, y m, yaw rad, map frame) -> uint8 [n, H, W, 3]``.
          spacing: metres between nodes along a lane (first node at the lane start).
          batch_size: images rendered and encoded per call.
          dtype: stored embedding dtype, one of ``float32``, ``float16``, ``int8``.
          imperfections: missing nodes, shared captures, position noise.
          network: how to find the road network again (``"berlin"`` or a path), recorded.
          directory: if given, the bank is built straight into this folder, resumably: an
            interrupted build continues from its last finished batch when called again with
            the same arguments, and an existing bank there is only replaced at the very end
            (needs ``overwrite=True``).
          run_batches: how the batches are rendered and encoded: ``run_batches(poses)`` with
            ``poses`` a list of float64 [n, 3] capture poses (one entry per batch) yields
            ``(batch number, float32 [n, Dm])`` in any order (e.g. on workers, see
            ``scenes.street_view.build_bank``); default: ``render`` and ``encode`` here, in
            order. Each batch must be a pure function of its poses for a build to give the
            same bytes whatever runs it.
        Returns:
          The bank (memory-mapped from ``directory`` when one is given).
        """
        if run_batches is None:
            run_batches = functools.partial(_run_here, encode, render)
        check_number("spacing", spacing, low=0.0, low_open=True)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if dtype not in EMBEDDING_DTYPES:
            raise ValueError(f"dtype must be one of {EMBEDDING_DTYPES}, got {dtype!r}")
        imperfections = imperfections or Imperfections()
        layout = place_nodes(graph, spacing, imperfections)
        manifest = make_manifest(
            graph,
            map_name=map_name or graph.source,
            spacing=spacing,
            encoder_name=encoder_name,
            dim=None,
            renderer_name=renderer_name,
            dtype=dtype,
            node_count=len(layout["node_xy"]),
            imperfections=dataclasses.asdict(imperfections),
            network=network,
        )
        captures = np.unique(layout["node_capture"])
        if directory is None:
            batches = [
                layout["capture_pose"][captures[start : start + batch_size]]
                for start in range(0, len(captures), batch_size)
            ]
            if not batches:
                raise ValueError("the lane graph has no lanes: nothing to put in a bank")
            chunks: list[np.ndarray] = [None] * len(batches)  # type: ignore[list-item]
            for number, values in tqdm(
                run_batches(batches),
                total=len(batches),
                desc="memory bank",
                unit="batch",
                disable=not progress,
            ):
                chunks[number] = _checked_embeddings(values, len(batches[number]))
            values = np.concatenate(chunks)
            manifest["encoder"]["dim"] = int(values.shape[1])
            full = np.zeros((len(layout["node_xy"]), values.shape[1]), np.float32)
            full[:] = values[np.searchsorted(captures, layout["node_capture"])]
            embeddings, scale = quantize(full, dtype)
            return cls(
                embeddings=embeddings,
                embedding_scale=scale,
                manifest=manifest,
                **{k: layout[k] for k in _NODE_ARRAYS if k != "embeddings"},
            )
        return _build_into(
            pathlib.Path(directory),
            layout,
            captures,
            manifest,
            run_batches,
            batch_size,
            overwrite,
            progress,
        )

    # ---------------------------------------------------------------------------- storage

    def save(self, directory: str | os.PathLike[str], *, overwrite: bool = False) -> pathlib.Path:
        """Write the bank as ``manifest.json`` + ``.npy`` files; atomic replace of the folder.

        Only a bank (or an empty folder) is ever replaced: ValueError for a file, a symlink
        or a folder of something else, FileExistsError for a bank without ``overwrite``.
        """
        target = pathlib.Path(directory)
        check_replaceable(target, overwrite)
        write_array_folder(target, self._arrays(), dict(self.manifest))
        return target

    @classmethod
    def load(cls, directory: str | os.PathLike[str], *, verify: str = "full") -> MemoryBank:
        """Open a saved bank memory-mapped.

        Args:
          verify: ``"full"`` checks every file's sha256 (reads all bytes the first time;
            the verdict is cached by file size, mtime, ctime and inode, so reopening an
            unchanged bank costs a few ``stat`` calls);
            ``"size"`` checks headers, shapes, dtypes and file sizes only (catches
            truncation, not same-size tampering); ``"none"`` trusts the files' sizes
            (headers, shapes and dtypes are still checked).
        Raises:
          FileNotFoundError (``folders.NoManifestError``) for a folder without a manifest,
          or ValueError naming the file that is missing, truncated, of the wrong shape,
          tampered (checksum), or of an unknown format version.
        """
        manifest, arrays = read_array_folder(
            directory,
            kind=FORMAT_NAME,
            version=FORMAT_VERSION,
            verify=verify,
            what="memory bank",
            remedy="rebuild the bank",
            required=_NODE_ARRAYS,
        )
        return cls(
            embedding_scale=arrays.get("embedding_scale"),
            manifest=manifest,
            **{k: arrays[k] for k in _NODE_ARRAYS},
        )

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {k: getattr(self, k) for k in _NODE_ARRAYS}
        if self.embedding_scale is not None:
            arrays["embedding_scale"] = self.embedding_scale
        return {k: np.ascontiguousarray(v) for k, v in arrays.items()}  # stored in C order

    def with_dtype(self, dtype: str) -> MemoryBank:
        """The same bank with embeddings stored as ``dtype`` (float32, float16, int8)."""
        if dtype not in EMBEDDING_DTYPES:
            raise ValueError(f"dtype must be one of {EMBEDDING_DTYPES}, got {dtype!r}")
        embeddings, scale = quantize(self.embedding(np.arange(self.num_nodes)), dtype)
        manifest = {k: v for k, v in self.manifest.items() if k != "files"}
        manifest["dtype"] = dtype
        return dataclasses.replace(
            self, embeddings=embeddings, embedding_scale=scale, manifest=manifest
        )


def make_manifest(
    graph: LaneGraph,
    *,
    map_name: str,
    spacing: float,
    encoder_name: str,
    dim: int | None,
    renderer_name: str,
    dtype: str,
    node_count: int,
    imperfections: Mapping[str, Any],
    network: str | None,
) -> dict[str, Any]:
    """The manifest of a bank on ``graph`` (``files`` and checksums are added on save)."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "map_name": map_name,
        "network": network,
        "frame": {
            "projection": graph.projection,
            "net_offset": [float(v) for v in graph.net_offset],
        },
        "spacing": float(spacing),
        "encoder": {"name": encoder_name, "dim": dim},
        "renderer": renderer_name,
        "dtype": dtype,
        "node_count": int(node_count),
        "graph": {
            "fingerprint": graph.fingerprint,
            "num_lanes": graph.num_lanes,
            "source": graph.source,
        },
        "imperfections": dict(imperfections),
    }


def quantize(values: np.ndarray, dtype: str) -> tuple[np.ndarray, np.ndarray | None]:
    """float32 [M, Dm] -> (stored embeddings [M, Dm] of ``dtype``, float32 [M] scale or None)."""
    values = np.asarray(values, np.float32)
    if dtype == "float32":
        return values, None
    if dtype == "float16":
        return values.astype(np.float16), None
    if dtype == "int8":
        peak = np.abs(values).max(axis=1)
        scale = np.where(peak > 0, peak / INT8_LEVELS, 1.0).astype(np.float32)
        return np.rint(values / scale[:, None]).astype(np.int8), scale
    raise ValueError(f"dtype must be one of {EMBEDDING_DTYPES}, got {dtype!r}")


def place_nodes(
    graph: LaneGraph, spacing: float, imperfections: Imperfections | None = None
) -> dict[str, np.ndarray]:
    """Nominal nodes at ``0, spacing, 2 spacing, ... < lane length`` on every lane (a lane
    shorter than ``spacing`` gets one node at its start), then the imperfections.

    Returns the node arrays of :class:`MemoryBank` (without embeddings) plus
    ``capture_pose`` float64 [M, 3]: the true pose (x, y, yaw) each node's image is taken at.
    """
    imperfections = imperfections or Imperfections()
    per_lane = np.maximum(1, np.ceil(graph.lane_length / spacing - 1e-9)).astype(np.int64)
    lane = np.repeat(np.arange(graph.num_lanes, dtype=np.int64), per_lane)
    order = np.arange(per_lane.sum()) - np.repeat(np.cumsum(per_lane) - per_lane, per_lane)
    arclength = order * spacing
    xy, heading = interpolate_along(graph, lane, arclength)
    rng = np.random.default_rng(imperfections.seed)
    keep = rng.random(len(lane)) >= imperfections.missing_rate
    lane, order, arclength, xy, heading = (a[keep] for a in (lane, order, arclength, xy, heading))
    count = len(lane)
    capture = np.arange(count, dtype=np.int64)
    shared = rng.random(count) < imperfections.duplicate_rate
    shared[0:1] = False
    shared[1:] &= lane[1:] == lane[:-1]
    # A shared node takes the capture of the nearest earlier node that is not shared.
    capture = np.maximum.accumulate(np.where(shared, 0, capture))
    noise = (
        rng.normal(0.0, imperfections.position_noise, (count, 2))
        if imperfections.position_noise > 0
        else np.zeros((count, 2))
    )
    offsets = np.zeros(graph.num_lanes + 1, np.int64)
    np.cumsum(np.bincount(lane, minlength=graph.num_lanes), out=offsets[1:])
    return {
        "node_xy": xy + noise,
        "node_heading": heading.astype(np.float32),
        "node_lane": lane.astype(np.int32),
        "node_order": order.astype(np.int32),
        "node_arclength": arclength.astype(np.float32),
        "node_capture": capture.astype(np.int32),
        "lane_node_offsets": offsets,
        "capture_pose": np.column_stack([xy, heading]),
    }


def interpolate_along(
    graph: LaneGraph, lane: np.ndarray, arclength: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points at ``arclength`` (m, clipped to the lane) along lanes ``lane`` (int [n]).

    Returns (float64 [n, 2] map-frame xy, float64 [n] heading rad of the segment there).
    """
    lane = np.asarray(lane, np.int64)
    s = np.clip(np.asarray(arclength, np.float64), 0.0, graph.lane_length[lane])
    # Lanes laid end to end on one axis (1 m gaps) so one searchsorted serves all lanes.
    base = np.concatenate([[0.0], np.cumsum(graph.lane_length + 1.0)])[:-1]
    key = graph.vertex_arclength + base[graph.vertex_lane]
    first = graph.vertex_offsets[lane]
    last = graph.vertex_offsets[lane + 1] - 1
    index = np.clip(np.searchsorted(key, base[lane] + s, side="right") - 1, first, last)
    after = np.minimum(index + 1, last)
    span = graph.vertex_arclength[after] - graph.vertex_arclength[index]
    t = np.where(span > 0, (s - graph.vertex_arclength[index]) / np.where(span > 0, span, 1), 0)
    xy = graph.vertices[index] + t[:, None] * (graph.vertices[after] - graph.vertices[index])
    return xy, graph.vertex_heading[index]


def encode_views(encode: Encoder, render: Renderer, poses: np.ndarray) -> np.ndarray:
    """float32 [n, Dm] embeddings of the views rendered at `poses` (float64 [n, 3]);
    ValueError when the renderer or the encoder breaks its contract."""
    images = np.asarray(render(poses))
    if (
        images.dtype != np.uint8
        or images.ndim != 4
        or images.shape[0] != len(poses)
        or images.shape[-1] != 3
    ):
        raise ValueError(
            f"render must return uint8 [n={len(poses)}, H, W, 3] images, got "
            f"{images.dtype} {images.shape}"
        )
    return _checked_embeddings(encode(images), len(poses))


def _checked_embeddings(values: Any, count: int) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim != 2 or values.shape[0] != count or not np.issubdtype(values.dtype, np.floating):
        raise ValueError(
            f"encode must return float [n={count}, Dm] embeddings, got "
            f"{values.dtype} {values.shape}"
        )
    if not np.all(np.isfinite(values)):
        raise ValueError("encode returned non-finite embeddings (NaN or inf)")
    return values.astype(np.float32)


# run_batches(list of capture poses [n, 3] per batch) -> (batch number, embeddings) pairs
BatchRunner = Callable[[list[np.ndarray]], Iterable[tuple[int, np.ndarray]]]


def _run_here(
    encode: Encoder, render: Renderer, poses: list[np.ndarray]
) -> Iterator[tuple[int, np.ndarray]]:
    for number, batch in enumerate(poses):
        yield number, encode_views(encode, render, batch)


# ------------------------------------------------------------------------------ file helpers


def is_bank_folder(path: pathlib.Path) -> bool:
    """Whether ``path`` is a folder (not a symlink) whose manifest says it is a bank."""
    if path.is_symlink() or not path.is_dir():
        return False
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and manifest.get("format") == FORMAT_NAME


def check_replaceable(target: pathlib.Path, overwrite: bool) -> None:
    """Refuse, before anything is written, to put a bank where it would delete what is not
    ours: ValueError for a file, a symlink or a non-empty folder that is not a bank;
    FileExistsError for a bank without ``overwrite``."""
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise ValueError(
            f"{target} is not a memory bank (a file or a symlink); choose "
            "another --out, --overwrite only replaces a bank folder"
        )
    if target.is_dir() and any(target.iterdir()) and not is_bank_folder(target):
        raise ValueError(
            f"{target} is a folder that is not a memory bank (no bank manifest); "
            "choose another --out, --overwrite only replaces a bank folder"
        )
    if target.exists() and not overwrite and any(target.iterdir()):
        raise FileExistsError(f"{target} exists; pass overwrite=True to replace it")


def _build_into(
    target: pathlib.Path,
    layout: dict[str, np.ndarray],
    captures: np.ndarray,
    manifest: dict[str, Any],
    run_batches: BatchRunner,
    batch_size: int,
    overwrite: bool,
    progress: bool,
) -> MemoryBank:
    """Resumable build: each finished batch is a file ``.<name>.partial/batch_<k>.npy``,
    written under a temporary name and renamed, so a file that exists is complete."""
    check_replaceable(target, overwrite)
    if len(captures) == 0:
        raise ValueError("the lane graph has no lanes: nothing to put in a bank")
    with writer_lock(target):
        return _build_locked(target, layout, captures, manifest, run_batches, batch_size, progress)


def _build_locked(
    target: pathlib.Path,
    layout: dict[str, np.ndarray],
    captures: np.ndarray,
    manifest: dict[str, Any],
    run_batches: BatchRunner,
    batch_size: int,
    progress: bool,
) -> MemoryBank:
    partial = target.with_name(f".{target.name}.partial")
    key = hashlib.sha256(
        json.dumps(manifest, sort_keys=True, default=str).encode()
        + layout["node_xy"].tobytes()
        + str(batch_size).encode()
    ).hexdigest()
    key_path = partial / "build_key.txt"
    if not (key_path.is_file() and key_path.read_text() == key):
        # Another build's leftovers (other network, options or batch size): start afresh.
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        key_path.write_text(key)
    starts = range(0, len(captures), batch_size)
    chunks = [partial / f"batch_{number:07d}.npy" for number in range(len(starts))]
    done = sum(chunk.is_file() for chunk in chunks)
    missing = [k for k, chunk in enumerate(chunks) if not chunk.is_file()]
    poses = [layout["capture_pose"][captures[starts[k] : starts[k] + batch_size]] for k in missing]
    with tqdm(
        total=len(chunks), initial=done, desc="memory bank", unit="batch", disable=not progress
    ) as bar:
        for number, values in run_batches(poses):
            chunk = chunks[missing[number]]
            values = _checked_embeddings(values, len(poses[number]))
            temporary = chunk.with_suffix(".tmp.npy")
            np.save(temporary, values, allow_pickle=False)
            os.replace(temporary, chunk)
            bar.update(1)
    parts = [np.load(chunk, allow_pickle=False) for chunk in chunks]
    dims = sorted({part.shape[1] for part in parts})
    if len(dims) != 1:
        raise ValueError(f"encode returned embeddings of different sizes across batches: {dims}")
    values = np.concatenate(parts)
    manifest["encoder"]["dim"] = int(values.shape[1])
    full = values[np.searchsorted(captures, layout["node_capture"])]
    embeddings, scale = quantize(full, manifest["dtype"])
    bank = MemoryBank(
        embeddings=embeddings,
        embedding_scale=scale,
        manifest=manifest,
        **{k: layout[k] for k in _NODE_ARRAYS if k != "embeddings"},
    )
    bank.save(target, overwrite=True)
    shutil.rmtree(partial)
    return MemoryBank.load(target, verify="size")
