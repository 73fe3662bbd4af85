"""MemoryBank: node placement, imperfections, storage round trips, integrity errors, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from memory_bank import Imperfections, MemoryBank, Retriever
from roads import LaneGraph, netgenerate


def gauss_encode(images: np.ndarray) -> np.ndarray:
    """Deterministic 64-d embedding of an image (seeded by its bytes)."""
    out = []
    for image in images:
        seed = int.from_bytes(image.tobytes()[:8].ljust(8, b"\0"), "little")
        out.append(np.random.default_rng(seed).standard_normal(64))
    return np.array(out, np.float32)


def xy_render(poses: np.ndarray) -> np.ndarray:
    """2x2 image carrying x and y (cm) as raw bytes, so every place renders differently."""
    raw = np.rint(poses[:, :2] * 100).astype("<i4").view(np.uint8).reshape(len(poses), 8)
    images = np.zeros((len(poses), 2, 2, 3), np.uint8)
    images.reshape(len(poses), 12)[:, :8] = raw
    return images


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    path = netgenerate(tmp_path_factory.mktemp("bank_net"), "grid", grid_number=3, grid_length=80.0)
    return LaneGraph.from_sumo(path)


@pytest.fixture(scope="module")
def bank(graph):
    return MemoryBank.build(graph, gauss_encode, xy_render, batch_size=50, progress=False)


def test_node_placement(graph, bank):
    spacing = 5.0
    expected = sum(max(1, int(np.ceil(length / spacing - 1e-9))) for length in graph.lane_length)
    assert bank.num_nodes == expected and bank.dim == 64
    for lane in range(graph.num_lanes):
        nodes = bank.lane_nodes(lane)
        np.testing.assert_array_equal(bank.node_order[nodes], np.arange(len(nodes)))
        np.testing.assert_allclose(bank.node_arclength[nodes], 5.0 * np.arange(len(nodes)))
        assert np.all(bank.node_lane[nodes] == lane)
        # Each node lies on its lane's centerline at its arclength (distance to vertices).
        line = graph.centerline(lane)
        for node in nodes[:3]:
            gap = np.min(np.hypot(*(line - bank.node_xy[node]).T))
            assert gap <= graph.max_spacing / 2 + 1e-9
        first = graph.vertex_offsets[lane]
        np.testing.assert_allclose(bank.node_xy[nodes[0]], graph.vertices[first])
        assert bank.node_heading[nodes[0]] == pytest.approx(graph.vertex_heading[first], abs=1e-6)
    assert bank.manifest["spacing"] == 5.0
    assert bank.manifest["graph"]["fingerprint"] == graph.fingerprint


def test_interpolated_position_on_hand_lane():
    lane = LaneGraph.from_polylines(["a"], [np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 9.0]])], {})
    built = MemoryBank.build(lane, gauss_encode, xy_render, spacing=4.0, progress=False)
    # Length 12: nodes at s = 0, 4, 8 -> (0, 0), (3, 1), (3, 5); headings 0, 90, 90 deg.
    np.testing.assert_allclose(built.node_xy, [[0, 0], [3, 1], [3, 5]], atol=1e-12)
    np.testing.assert_allclose(built.node_heading, [0, np.pi / 2, np.pi / 2], atol=1e-6)


def test_imperfections(graph, bank):
    flawed = MemoryBank.build(
        graph,
        gauss_encode,
        xy_render,
        progress=False,
        imperfections=Imperfections(
            missing_rate=0.3, duplicate_rate=0.4, position_noise=2.0, seed=4
        ),
    )
    kept = flawed.num_nodes / bank.num_nodes
    assert 0.62 < kept < 0.78
    recorded = flawed.manifest["imperfections"]
    assert recorded == {
        "missing_rate": 0.3,
        "duplicate_rate": 0.4,
        "position_noise": 2.0,
        "seed": 4,
    }
    # Missing nodes leave gaps in node_order; lanes stay sorted.
    assert np.any(np.diff(flawed.node_order) > 1)
    for lane in range(graph.num_lanes):
        assert np.all(np.diff(flawed.node_order[flawed.lane_nodes(lane)]) > 0)
    # Shared captures: same embedding as the capturing node, on the same lane.
    capture = np.asarray(flawed.node_capture)
    shared = capture != np.arange(flawed.num_nodes)
    assert 0.25 < shared.mean() < 0.45
    np.testing.assert_array_equal(flawed.embeddings[shared], flawed.embeddings[capture[shared]])
    np.testing.assert_array_equal(flawed.node_lane[shared], flawed.node_lane[capture[shared]])
    # Position noise: the offset from the true place has std ~2 m per axis.
    nominal = {
        (lane, order): xy
        for lane, order, xy in zip(bank.node_lane, bank.node_order, bank.node_xy, strict=True)
    }
    offsets = np.array(
        [
            xy - nominal[(lane, order)]
            for lane, order, xy in zip(
                flawed.node_lane, flawed.node_order, flawed.node_xy, strict=True
            )
        ]
    )
    assert offsets.std() == pytest.approx(2.0, rel=0.12)
    # Embeddings come from the true place, not the noisy one.
    unshared = ~shared
    keys = [(int(a), int(b)) for a, b in zip(flawed.node_lane, flawed.node_order, strict=True)]
    reference = {
        (int(a), int(b)): i
        for i, (a, b) in enumerate(zip(bank.node_lane, bank.node_order, strict=True))
    }
    rows = np.array([reference[k] for k in keys])
    np.testing.assert_array_equal(flawed.embeddings[unshared], bank.embeddings[rows[unshared]])
    with pytest.raises(ValueError, match="missing_rate must be in"):
        Imperfections(missing_rate=1.2)


@pytest.mark.parametrize("dtype", ["float32", "float16", "int8"])
def test_save_load_round_trip(tmp_path, graph, bank, dtype):
    stored = bank.with_dtype(dtype)
    folder = stored.save(tmp_path / f"bank_{dtype}")
    loaded = MemoryBank.load(folder)
    assert isinstance(loaded.embeddings, np.memmap)
    for name in (
        "node_xy",
        "node_heading",
        "node_lane",
        "node_order",
        "node_arclength",
        "node_capture",
        "lane_node_offsets",
        "embeddings",
    ):
        np.testing.assert_array_equal(np.asarray(getattr(loaded, name)), getattr(stored, name))
        assert getattr(loaded, name).dtype == getattr(stored, name).dtype
    assert loaded.dtype == dtype and loaded.manifest["dtype"] == dtype
    reference = bank.embedding(np.arange(bank.num_nodes)).astype(np.float64)
    values = loaded.embedding(np.arange(bank.num_nodes)).astype(np.float64)
    cosine = np.einsum("ij,ij->i", values, reference) / (
        np.linalg.norm(values, axis=1) * np.linalg.norm(reference, axis=1)
    )
    assert cosine.min() >= {"float32": 1.0 - 1e-7, "float16": 0.99999, "int8": 0.999}[dtype]
    if dtype == "int8":
        sizes = {name: (folder / f"{name}.npy").stat().st_size for name in ("embeddings",)}
        assert sizes["embeddings"] <= (bank.num_nodes * 64 * 4) / 3.9
    # Retrieval on the loaded bank equals retrieval on the in-memory one.
    poses = np.column_stack([graph.vertices[::97], graph.vertex_heading[::97]])
    commands = np.arange(len(poses)) % 4
    a = Retriever(graph, stored).retrieve_batch(poses, commands)
    b = Retriever(graph, loaded).retrieve_batch(poses, commands)
    np.testing.assert_array_equal(a.embeddings, b.embeddings)
    np.testing.assert_array_equal(a.node_ids, b.node_ids)


def test_integrity_errors(tmp_path, bank):
    folder = bank.save(tmp_path / "bank")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        bank.save(folder)
    # Same-size tampering: caught by the checksum (full verification), named by file.
    path = folder / "embeddings.npy"
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="embeddings.npy does not match its sha256"):
        MemoryBank.load(folder)
    MemoryBank.load(folder, verify="size")  # sizes and headers are still right
    # Truncation: caught by the size check even without hashing.
    lanes = folder / "node_lane.npy"
    lanes.write_bytes(lanes.read_bytes()[:-8])
    with pytest.raises(ValueError, match="node_lane.npy has .* bytes"):
        MemoryBank.load(folder, verify="size")
    # Unknown format version.
    other = bank.save(tmp_path / "bank2")
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["format_version"] = 99
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="unknown format version 99"):
        MemoryBank.load(other)
    with pytest.raises(FileNotFoundError, match="no memory bank"):
        MemoryBank.load(tmp_path / "nothing")
    with pytest.raises(ValueError, match="dtype must be one of"):
        bank.with_dtype("int4")


def test_bad_plugins_are_named(graph):
    with pytest.raises(ValueError, match="render must return uint8"):
        MemoryBank.build(graph, gauss_encode, lambda p: np.zeros((len(p), 2, 2, 3)), progress=False)
    with pytest.raises(ValueError, match="encode must return float"):
        MemoryBank.build(graph, lambda im: np.zeros(len(im)), xy_render, progress=False)
    with pytest.raises(ValueError, match="spacing must be a finite number > 0"):
        MemoryBank.build(graph, gauss_encode, xy_render, spacing=0.0)


class Interrupt(RuntimeError):
    pass


def test_resumable_build_keeps_existing_bank(tmp_path, graph, bank):
    folder = tmp_path / "bank"
    old = MemoryBank.build(graph, gauss_encode, xy_render, spacing=10.0, progress=False)
    old.save(folder)
    calls = []
    armed = [True]

    def flaky(images):
        calls.append(len(images))
        if len(calls) == 3 and armed[0]:
            armed[0] = False
            raise Interrupt("power cut")
        return gauss_encode(images)

    with pytest.raises(Interrupt):
        MemoryBank.build(
            graph, flaky, xy_render, batch_size=40, directory=folder, overwrite=True, progress=False
        )
    # The old bank is untouched and still loads.
    assert MemoryBank.load(folder).manifest["spacing"] == 10.0
    done_before = len(calls) - 1
    calls.clear()
    resumed = MemoryBank.build(
        graph, flaky, xy_render, batch_size=40, directory=folder, overwrite=True, progress=False
    )
    batches = -(-bank.num_nodes // 40)
    assert len(calls) == batches - done_before
    np.testing.assert_array_equal(np.asarray(resumed.embeddings), bank.embeddings)
    np.testing.assert_array_equal(np.asarray(resumed.node_xy), bank.node_xy)
    assert not any(p.name.endswith(".partial") for p in tmp_path.iterdir())
    with pytest.raises(FileExistsError):
        MemoryBank.build(graph, gauss_encode, xy_render, directory=folder, progress=False)
