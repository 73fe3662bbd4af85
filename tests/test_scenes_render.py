"""scenes: onboard raster (range, occlusion, lights), corruptions, street views, encoder."""

from __future__ import annotations

import hashlib

import jax
import numpy as np
import pytest

from memory_bank.bank import MemoryBank
from roads import LaneGraph, netgenerate
from roads.geometry import PACIFICA
from roads.roadmap import RoadMap
from scenes import corruptions
from scenes.encoder import ENCODER_VERSION, _forward, encoder_weights, make_encoder
from scenes.observation import (
    LIGHT_COLOURS,
    SURFACE_COLOURS,
    UNSEEN_COLOUR,
    VEHICLE_COLOUR,
    ObservationConfig,
    pixel_grid,
    render_observation,
)
from scenes.street_view import make_renderer
from scenes.world import ROAD, world_raster

LANE_Y = 200.0 - 1.6  # centre of lane A1B1_0 (driving east) in the 3x3 / 200 m grid


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    return netgenerate(
        tmp_path_factory.mktemp("grid"),
        "grid",
        seed=0,
        grid_number=3,
        grid_length=200.0,
        tls_set="B1",
    )


@pytest.fixture(scope="module")
def roadmap(network):
    return RoadMap.from_sumo(network)


@pytest.fixture(scope="module")
def world(roadmap):
    return world_raster(roadmap)


def _box(x: float, y: float = LANE_Y) -> np.ndarray:
    return np.array([[x, y, 0.0, PACIFICA.length, PACIFICA.width]])


def _footprint(config: ObservationConfig, ego: np.ndarray, box: np.ndarray) -> np.ndarray:
    """bool [H, W]: pixels whose centre lies inside an axis-aligned (yaw 0) box."""
    grid = pixel_grid(config)
    x = grid[..., 0] + ego[0]
    y = grid[..., 1] + ego[1]
    cx, cy, _, length, width = box[0]
    return (np.abs(x - cx) < length / 2 - 0.3) & (np.abs(y - cy) < width / 2 - 0.3)


def _is(image: np.ndarray, colour) -> np.ndarray:
    return (image == np.asarray(colour, dtype=np.uint8)).all(axis=-1)


def test_occlusion_and_range(world):
    config = ObservationConfig()
    ego = np.array([40.0, LANE_Y, 0.0])  # on A1B1, facing east
    front = _box(55.0)  # 15 m ahead, same lane
    behind = _box(68.0)  # hidden behind `front`
    alone = render_observation(world, ego, behind, None, config)
    both = render_observation(world, ego, np.concatenate([front, behind]), None, config)
    hidden = _footprint(config, ego, behind)
    assert hidden.sum() > 10
    # In plain view the far car is drawn; behind the near car it is absent (unseen).
    assert _is(alone, VEHICLE_COLOUR)[hidden].all()
    assert not _is(both, VEHICLE_COLOUR)[hidden].any()
    assert _is(both, UNSEEN_COLOUR)[hidden].all()
    assert _is(both, VEHICLE_COLOUR)[_footprint(config, ego, front)].all()
    # The road right in front of the ego is road; past the sensor range it is unseen.
    size = config.size
    near = alone[size - 4, size // 2 - 3]  # ~2 m ahead, ~1.3 m left: on the lane
    np.testing.assert_array_equal(near, SURFACE_COLOURS[ROAD])
    assert _is(alone[0, :4], UNSEEN_COLOUR).all()  # far corners: > 32 m from the sensor


def test_light_state_is_drawn_at_the_connector(world, roadmap):
    config = ObservationConfig()
    ego = np.array([170.0, LANE_Y, 0.0])  # approaching B1 (the light) from the west
    links = [k for k, link in enumerate(roadmap.light_links) if link.incoming == "A1B1_0"]
    assert links
    states = np.zeros(len(roadmap.light_links), dtype=np.uint8)
    states[links] = ord("r")
    red = render_observation(world, ego, np.zeros((0, 5)), states, config)
    states[links] = ord("G")
    green = render_observation(world, ego, np.zeros((0, 5)), states, config)
    assert _is(red, LIGHT_COLOURS[ord("r")]).sum() > 5
    assert _is(green, LIGHT_COLOURS[ord("G")]).sum() == _is(red, LIGHT_COLOURS[ord("r")]).sum()
    assert not _is(green, LIGHT_COLOURS[ord("r")]).any()


# ---------------------------------------------------------------------------- corruptions


@pytest.fixture(scope="module")
def images(world):
    config = ObservationConfig()
    poses = [np.array([x, LANE_Y, 0.0]) for x in (30.0, 90.0, 150.0)]
    return np.stack([render_observation(world, p, _box(p[0] + 12), None, config) for p in poses])


@pytest.mark.parametrize("kind", corruptions.KINDS)
def test_corruptions_change_images_and_follow_their_seed(images, kind):
    out = corruptions.apply(images, kind, seed=4)
    assert out.dtype == np.uint8 and out.shape == images.shape
    assert (out != images).any(axis=-1).mean() > 0.02
    np.testing.assert_array_equal(out, corruptions.apply(images, kind, seed=4))
    assert (out != corruptions.apply(images, kind, seed=5)).any()
    if kind == "handprints":  # linear dodge only adds light
        assert (out.astype(int) >= images.astype(int)).all()


def test_corruption_blending_and_severity():
    grey = np.full((2, 64, 64, 3), 128, dtype=np.uint8)
    colour, alpha = corruptions.overlay("mud_heavy", 64, 64, 1)
    expected = np.clip(np.round(128 * (1 - alpha[..., None]) + colour * alpha[..., None]), 0, 255)
    np.testing.assert_array_equal(corruptions.apply(grey, "mud_heavy", 1)[0], expected)
    covered = {
        k: (corruptions.overlay(k, 64, 64, 1)[1] > 0.5).mean() for k in ("mud_mild", "mud_heavy")
    }
    assert covered["mud_mild"] < covered["mud_heavy"]
    np.testing.assert_array_equal(corruptions.apply(grey, "nominal", 0), grey)
    with pytest.raises(ValueError, match="unknown corruption"):
        corruptions.apply(grey, "rain", 0)
    with pytest.raises(ValueError, match="uint8"):
        corruptions.apply(grey.astype(np.float32), "frost", 0)


# ------------------------------------------------------------------- street views, encoder


def test_street_view_is_static_forward_and_drifts(network):
    render = make_renderer(None, network)
    poses = np.array([[100.0, LANE_Y, 0.0], [170.0, LANE_Y, 0.0], [100.0, LANE_Y, 0.0]])
    views = render(poses)
    assert views.shape == (3, 64, 64, 3) and views.dtype == np.uint8
    np.testing.assert_array_equal(views[0], views[2])
    # Looking along the lane: road grey at the bottom centre, sky (blue) at the top.
    bottom = views[0, -1, 32].astype(int)
    assert abs(bottom[0] - bottom[1]) < 4 and abs(bottom[1] - bottom[2]) < 4 and bottom[0] > 60
    top = views[0, 0, 32].astype(int)
    assert top[2] > top[0] + 30
    # 30 m before the junction at x = 200 the cross street is visible, 100 m before it is not:
    # the views differ in more than a few pixels.
    assert (views[0] != views[1]).any(axis=-1).sum() > 40
    drifted = make_renderer(None, network, drift=0.5, seed=1)(poses)
    assert (drifted != views).any()
    np.testing.assert_array_equal(drifted, make_renderer(None, network, drift=0.5, seed=1)(poses))
    np.testing.assert_array_equal(make_renderer(None, network, seed=9)(poses), views)
    with pytest.raises(ValueError, match="poses"):
        render(np.zeros((2, 2)))


def test_encoder_fixed_weights_batching_and_jit(images):
    encode = make_encoder(batch_size=4)
    images = np.concatenate([images[:2], corruptions.apply(images[2:], "mud_heavy", 0)])
    out = encode(images)
    assert out.shape == (3, 768) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-5)
    singles = np.concatenate([encode(images[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(out, singles, rtol=1e-5, atol=1e-6)
    eager = np.asarray(_forward(encoder_weights(), jax.numpy.asarray(images)))
    np.testing.assert_allclose(out, eager, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(make_encoder(batch_size=4)(images), out)
    assert float(out[0] @ out[2]) < 0.999  # different images, different features
    # The versioned weights: this digest changes only with ENCODER_VERSION.
    weights = encoder_weights()
    digest = hashlib.sha256()
    for array in (*weights.kernels, *weights.biases, weights.projection):
        digest.update(np.ascontiguousarray(array).tobytes())
    assert ENCODER_VERSION == "random_conv_v1"
    assert digest.hexdigest()[:16] == WEIGHTS_V1_DIGEST
    with pytest.raises(ValueError, match="uint8"):
        encode(images.astype(np.float32))


WEIGHTS_V1_DIGEST = "1e620cd7510760bd"  # sha256 prefix of the v1 weights


def test_memory_bank_build_with_street_views(tmp_path):
    network = netgenerate(tmp_path, "grid", seed=0, grid_number=2, grid_length=60.0)
    graph = LaneGraph.from_sumo(network)
    render = make_renderer(graph, network)
    encode = make_encoder(batch_size=64)
    bank = MemoryBank.build(
        graph,
        encode,
        render,
        batch_size=64,
        progress=False,
        encoder_name=encode.name,
        renderer_name=render.name,
    )
    values = np.asarray(bank.embedding(np.arange(bank.num_nodes)), dtype=np.float32)
    assert bank.num_nodes > 20 and values.shape == (bank.num_nodes, 768)
    np.testing.assert_allclose(np.linalg.norm(values, axis=1), 1.0, rtol=1e-3)
    # Each embedding is the encoder applied to the street view at that node.
    node = 5
    pose = np.array([[*bank.node_xy[node], float(bank.node_heading[node])]])
    np.testing.assert_allclose(values[node], encode(render(pose))[0], rtol=1e-4, atol=1e-5)


def test_memory_bank_cli_with_scenes_plugins(tmp_path, capsys):
    from memory_bank.cli import main as bank_main

    network = netgenerate(tmp_path, "grid", seed=0, grid_number=2, grid_length=60.0)
    status = bank_main(
        [
            "build",
            "--network",
            str(network),
            "--out",
            str(tmp_path / "bank"),
            "--renderer",
            "scenes.street_view:make_renderer",
            "--encoder",
            "scenes.encoder:make_encoder",
            "--quiet",
        ]
    )
    assert status == 0, capsys.readouterr().err
    bank = MemoryBank.load(tmp_path / "bank")
    assert bank.dim == 768 and bank.num_nodes > 20


def test_vehicle_speed_colours_each_vehicle_by_its_speed(world):
    plain, speed = ObservationConfig(), ObservationConfig(vehicle_speed=True)
    ego = np.array([40.0, LANE_Y, 0.0])
    near, far = _box(52.0), _box(52.0, LANE_Y + 8.0)  # side by side: both in plain view
    boxes = np.concatenate([near, far])
    velocity = np.array([[10.0, 0.0], [0.0, 30.0]])  # 10 m/s, and past full speed
    drawn = render_observation(world, ego, boxes, None, speed, agent_velocity=velocity)
    one_colour = render_observation(world, ego, boxes, None, plain)
    near_px, far_px = _footprint(plain, ego, near), _footprint(plain, ego, far)
    assert near_px.sum() > 10 and far_px.sum() > 10
    # Red channel: 40 at rest, + 215 x speed / 20 m/s (rounded), 255 from 20 m/s up.
    assert _is(drawn[near_px], (148, 90, 230)).all()  # 40 + round(107.5) = 148
    assert _is(drawn[far_px], (255, 90, 230)).all()
    assert _is(one_colour[near_px | far_px], VEHICLE_COLOUR).all()
    # Everything but the vehicles' pixels is the plain raster's.
    vehicles = _is(one_colour, VEHICLE_COLOUR)
    np.testing.assert_array_equal(drawn[~vehicles], one_colour[~vehicles])
    at_rest = render_observation(world, ego, boxes, None, speed, agent_velocity=velocity * 0)
    np.testing.assert_array_equal(at_rest, one_colour)
    with pytest.raises(ValueError, match="needs agent_velocity"):
        render_observation(world, ego, boxes, None, speed)
    with pytest.raises(ValueError, match="vehicle_speed must be a bool"):
        ObservationConfig(vehicle_speed=1)
    # The default config's JSON (and so every split digest made before) has no such key.
    assert "vehicle_speed" not in plain.to_json() and speed.to_json()["vehicle_speed"] is True
