"""The planner, its configs, loss and schedule: shapes and values without training.

Parameter trees come from `jax.eval_shape` (nothing compiles), so these tests are fast.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import prioreye_jax
from train.config import (
    SIZES,
    DataConfig,
    OptimConfig,
    TrainConfig,
    from_dict,
    load_file,
    override,
    to_dict,
)
from train.retrofit import merge_baseline
from train.state import build_model, example_batch, learning_rate_schedule, make_optimizer
from train.step import displacement_errors, trajectory_loss

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = sorted(
    p for p in (ROOT / "train/configs").glob("*.py") if p.stem not in ("__init__", "common")
)


def _param_shapes(config: TrainConfig):
    model = build_model(config)
    batch = example_batch(config, batch_size=2)
    variables = jax.eval_shape(
        lambda: model.init(
            jax.random.PRNGKey(0), batch.observation, batch.ego_status, batch.priors()
        )
    )
    return variables


def _count(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def test_baseline_and_prioreye_differ_only_by_the_module():
    prioreye = _param_shapes(load_file(str(ROOT / "train/configs/prioreye.py:tiny")))
    baseline = _param_shapes(load_file(str(ROOT / "train/configs/baseline.py:tiny")))
    params = dict(prioreye["params"])
    memory = params.pop("memory")
    assert jax.tree.map(lambda x: x.shape, params) == jax.tree.map(
        lambda x: x.shape, dict(baseline["params"])
    )
    assert "batch_stats" not in baseline  # the planner itself keeps no batch statistics
    assert set(prioreye["batch_stats"]) == {"memory"}
    config = load_file(str(ROOT / "train/configs/prioreye.py:tiny"))
    reference, _ = jax.eval_shape(
        lambda: prioreye_jax.init(jax.random.key(0), build_model(config).memory)
    )
    assert _count(memory) == _count(reference.weights)


def test_paper_size_module_is_the_papers_713k():
    config = load_file(str(ROOT / "train/configs/prioreye.py:paper"))
    assert config.planner.width == 256 and config.data.prior_dim == 768
    memory = _param_shapes(config)["params"]["memory"]
    assert _count(memory) == 713_664  # MODULE.md / paper: 713K


def test_planner_outputs_and_token_count():
    config = load_file(str(ROOT / "train/configs/prioreye.py:tiny"))
    model = build_model(config)
    batch = example_batch(config, batch_size=3)
    variables = _param_shapes(config)
    (poses, aux) = jax.eval_shape(
        lambda v: model.apply(v, batch.observation, batch.ego_status, batch.priors()), variables
    )
    assert poses.shape == (3, 8, 3) and poses.dtype == jnp.float32
    assert {"attention_persistent", "attention_context", "gate_mean"} <= set(aux)
    assert variables["params"]["position"].shape == (65, config.planner.width)  # 8x8 + ego


def test_position_scale_multiplies_only_x_and_y():
    config = load_file(str(ROOT / "train/configs/baseline.py:tiny"))
    assert config.planner.position_scale == 10.0
    # An old run's config.json without the field means TransFuser's plain regression.
    plain = dataclasses.replace(config.planner, position_scale=1.0)
    loaded = from_dict(
        TrainConfig,
        {k: v for k, v in to_dict(config).items() if k != "planner"}
        | {
            "planner": {
                k: v for k, v in to_dict(config)["planner"].items() if k != "position_scale"
            }
        },
    )
    assert loaded.planner == plain
    batch = example_batch(config, batch_size=2)
    model = build_model(config)
    variables = model.init(jax.random.PRNGKey(1), batch.observation, batch.ego_status, None)
    scaled, _ = model.apply(variables, batch.observation, batch.ego_status, None)
    unscaled, _ = build_model(dataclasses.replace(config, planner=plain)).apply(
        variables, batch.observation, batch.ego_status, None
    )
    np.testing.assert_allclose(scaled[..., :2], 10.0 * unscaled[..., :2], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(scaled[..., 2], unscaled[..., 2])
    assert float(jnp.abs(unscaled[..., :2]).max()) > 0  # the check above is not 0 == 0


def test_planner_bad_input_is_a_clear_error():
    config = load_file(str(ROOT / "train/configs/prioreye.py:tiny"))
    odd = dataclasses.replace(config, data=dataclasses.replace(config.data, image_shape=(70, 70)))
    with pytest.raises(ValueError, match="not divisible into a 8x8 token grid"):
        _param_shapes(odd)
    # 72 px makes 9 px patches, but 9x9 maps after the conv encoder's three stride-2 stages.
    conv = dataclasses.replace(config.planner, encoder="conv")
    odd = dataclasses.replace(
        config, planner=conv, data=dataclasses.replace(config.data, image_shape=(72, 72))
    )
    with pytest.raises(ValueError, match="not divisible into a 8x8 token grid"):
        _param_shapes(odd)
    model = build_model(config)
    batch = example_batch(config)
    with pytest.raises(ValueError, match="uses priors"):
        jax.eval_shape(
            lambda: model.init(jax.random.PRNGKey(0), batch.observation, batch.ego_status, None)
        )


def test_loss_and_displacement_against_numpy():
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(4, 8, 3)).astype(np.float32)
    target = rng.normal(size=(4, 8, 3)).astype(np.float32)
    expected_l1 = np.abs(poses.astype(np.float64) - target).mean()
    distance = np.sqrt(((poses[..., :2] - target[..., :2]).astype(np.float64) ** 2).sum(-1))
    for fn in (lambda p, t: (trajectory_loss(p, t), displacement_errors(p, t)),):
        for call in (fn, jax.jit(fn)):
            loss, errors = call(poses, target)
            np.testing.assert_allclose(float(loss), expected_l1, rtol=1e-6)
            np.testing.assert_allclose(float(errors["ade"]), distance.mean(), rtol=1e-6)
            np.testing.assert_allclose(float(errors["fde"]), distance[:, -1].mean(), rtol=1e-6)
    # One sample at a time, averaged, equals the batch (equal weights per sample).
    per_sample = [float(trajectory_loss(poses[i : i + 1], target[i : i + 1])) for i in range(4)]
    np.testing.assert_allclose(np.mean(per_sample), expected_l1, rtol=1e-6)


def test_schedule_is_warmup_then_cosine():
    optim = OptimConfig(learning_rate=2e-3, warmup_steps=10, total_steps=110, end_factor=0.1)
    schedule = learning_rate_schedule(optim)
    end = 2e-3 * 0.1
    for step in (0, 5, 10, 35, 60, 110):
        if step <= 10:
            expected = 2e-3 * step / 10
        else:
            progress = (step - 10) / 100
            expected = end + (2e-3 - end) * 0.5 * (1 + math.cos(math.pi * progress))
        np.testing.assert_allclose(float(schedule(step)), expected, rtol=1e-5, atol=1e-12)
    with pytest.raises(ValueError, match="must exceed"):
        learning_rate_schedule(OptimConfig(warmup_steps=10, total_steps=10))


def test_weight_decay_skips_vectors():
    optim = OptimConfig(learning_rate=0.1, weight_decay=0.5, warmup_steps=0, total_steps=10)
    tx = make_optimizer(optim)
    params = {"kernel": jnp.ones((2, 2), jnp.float32), "bias": jnp.ones((2,), jnp.float32)}
    grads = jax.tree.map(jnp.zeros_like, params)
    with jax.numpy_dtype_promotion("standard"):  # optax's Adam (see train.step)
        updates, _ = jax.jit(tx.update)(grads, tx.init(params), params)
    np.testing.assert_allclose(updates["kernel"], -0.1 * 0.5 * np.ones((2, 2)), rtol=1e-6)
    np.testing.assert_array_equal(updates["bias"], np.zeros(2))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_files_load_at_every_size(path):
    for size in SIZES:
        config = load_file(f"{path}:{size}")
        assert isinstance(config, TrainConfig)
        assert from_dict(TrainConfig, to_dict(config)) == config  # JSON round trip
        if config.planner.use_priors:
            memory = build_model(config).memory
            assert isinstance(memory, prioreye_jax.Config)
            assert memory.dim == config.planner.width


def test_ablation_configs_set_the_table5_switches():
    def memory(name):
        return build_model(load_file(str(ROOT / f"train/configs/{name}.py"))).memory

    assert not memory("p_only").use_context and memory("p_only").use_persistent
    assert not memory("c_only").use_persistent and memory("c_only").use_context
    assert not memory("psi_only").use_visual and memory("psi_only").use_spatial
    assert not memory("phi_only").use_spatial and memory("phi_only").use_visual
    plain = memory("gate_plain")
    assert not plain.gate_distance and not plain.gate_cosine
    assert memory("gate_distance").gate_distance and not memory("gate_distance").gate_cosine
    assert memory("gate_cosine").gate_cosine and not memory("gate_cosine").gate_distance
    full = memory("prioreye")
    assert full.use_persistent and full.use_context and full.gate_distance and full.gate_cosine
    assert load_file(str(ROOT / "train/configs/proximity.py")).data.retrieval == "proximity"
    assert load_file(str(ROOT / "train/configs/prioreye.py")).data.retrieval == "intention"
    assert build_model(load_file(str(ROOT / "train/configs/baseline.py"))).memory is None


def test_config_errors_and_overrides(tmp_path):
    config = load_file(str(ROOT / "train/configs/prioreye.py:tiny"))
    changed = override(config, "optim.total_steps=50")
    assert changed.optim.total_steps == 50 and changed.optim == dataclasses.replace(
        config.optim, total_steps=50
    )
    assert override(config, "module.num_persistent=2").module["num_persistent"] == 2
    with pytest.raises(ValueError, match="no field 'total_step'"):
        override(config, "optim.total_step=50")
    with pytest.raises(ValueError, match="key=value"):
        override(config, "optim.total_steps")
    with pytest.raises(ValueError, match="unknown size"):
        load_file(str(ROOT / "train/configs/prioreye.py:huge"))
    with pytest.raises(ValueError, match="not found"):
        load_file(str(tmp_path / "missing.py"))
    with pytest.raises(ValueError, match="has no field"):
        from_dict(DataConfig, {"batch": 3})
    clash = dataclasses.replace(config, module={**config.module, "dim": 64})
    with pytest.raises(ValueError, match="contradict"):
        build_model(clash)


def test_merge_baseline_checks_shapes():
    fresh = {"encoder": {"w": np.zeros((2, 2))}, "memory": {"p": np.ones(3)}}
    base = {"encoder": {"w": np.full((2, 2), 7.0)}}
    merged = merge_baseline(fresh, base)
    np.testing.assert_array_equal(merged["encoder"]["w"], base["encoder"]["w"])
    np.testing.assert_array_equal(merged["memory"]["p"], np.ones(3))
    with pytest.raises(ValueError, match="other shapes"):
        merge_baseline(fresh, {"encoder": {"w": np.zeros((3, 2))}})
    with pytest.raises(ValueError, match="lacks parameters"):
        merge_baseline({**fresh, "head": {"b": np.zeros(1)}}, base)


def _init_apply(config, observation, ego_status, route=None, seed=1):
    model = build_model(config)
    variables = model.init(jax.random.PRNGKey(seed), observation, ego_status, None, route)
    return model, variables


def test_blind_planner_output_ignores_the_observation():
    rng = np.random.default_rng(0)
    first = rng.integers(0, 256, size=(3, 64, 64, 3), dtype=np.uint8)
    second = rng.integers(0, 256, size=(3, 64, 64, 3), dtype=np.uint8)
    status = rng.normal(size=(3, 8)).astype(np.float32)
    blind = load_file(str(ROOT / "train/configs/blind.py:tiny"))
    assert blind.planner.observation == "none" and not blind.planner.use_priors
    model, variables = _init_apply(blind, first, status)
    assert "encoder" not in variables["params"]
    assert variables["params"]["position"].shape == (1, blind.planner.width)  # ego token only
    a, _ = model.apply(variables, first, status, None)
    b, _ = model.apply(variables, second, status, None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other, _ = model.apply(variables, first, status[::-1].copy(), None)
    assert not np.allclose(np.asarray(other), np.asarray(a))  # it does read the ego status
    # The camera baseline of the same size does see the change (the check above can fail).
    baseline = load_file(str(ROOT / "train/configs/baseline.py:tiny"))
    model, variables = _init_apply(baseline, first, status)
    a, _ = model.apply(variables, first, status, None)
    b, _ = model.apply(variables, second, status, None)
    assert not np.allclose(np.asarray(a), np.asarray(b))


def test_oracle_planner_reads_its_route_tokens():
    oracle = load_file(str(ROOT / "train/configs/oracle.py:tiny"))
    assert oracle.planner.route_points == 20 and oracle.planner.observation == "camera"
    batch = example_batch(oracle, batch_size=2)
    assert batch.route.shape == (2, 20, 2)
    straight = np.stack([np.arange(1, 21) * 5.0, np.zeros(20)], -1)[None].repeat(2, 0)
    left = straight.copy()
    left[:, 10:, 1] = np.arange(1, 11) * 3.0
    model, variables = _init_apply(oracle, batch.observation, batch.ego_status, straight)
    # 64 camera tokens, the ego token and 20 route tokens.
    assert variables["params"]["position"].shape == (85, oracle.planner.width)
    a, _ = model.apply(variables, batch.observation, batch.ego_status, None, straight)
    b, _ = model.apply(variables, batch.observation, batch.ego_status, None, left)
    assert not np.allclose(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="route oracle input"):
        model.apply(variables, batch.observation, batch.ego_status, None, None)


def test_route_ahead_on_hand_made_lines():
    from train.oracle import route_ahead

    line = np.array([[0.0, 0.0], [200.0, 0.0]])
    # Ego 10 m along, 1 m left of the line, facing along it: points 5, 10, ... m ahead, 1 m
    # to the right.
    points = route_ahead(line, np.array([10.0, 1.0, 0.0]), 4)
    np.testing.assert_allclose(points, [[5, -1], [10, -1], [15, -1], [20, -1]], atol=1e-5)
    # Facing north (yaw pi/2) the same line lies to the right: x = -dy... rotated.
    points = route_ahead(line, np.array([10.0, 0.0, np.pi / 2]), 2)
    np.testing.assert_allclose(points, [[0, -5], [0, -10]], atol=1e-5)
    # An L-shaped line: 10 m east then north; from its start the 3rd point (15 m) is 5 m up
    # the second leg; past the end (30 m in all) points stay at the end.
    bent = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]])
    points = route_ahead(bent, np.array([0.0, 0.0, 0.0]), 8)
    np.testing.assert_allclose(points[2], [10, 5], atol=1e-5)
    np.testing.assert_allclose(points[5:], [[10, 20]] * 3, atol=1e-5)
    with pytest.raises(ValueError, match="centerline"):
        route_ahead(np.zeros((1, 2)), np.zeros(3), 2)


def test_patch_encoder_cuts_patches_row_major():
    from train.planners.ltf import PatchEncoder

    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, size=(2, 16, 16, 3), dtype=np.uint8)
    encoder = PatchEncoder(grid=2, width=5, blocks=0)
    variables = encoder.init(jax.random.PRNGKey(0), images)
    tokens = np.asarray(encoder.apply(variables, images), np.float64)
    kernel = np.asarray(variables["params"]["patch"]["kernel"], np.float64)
    x = images.astype(np.float64) / 255.0 - 0.5
    for gy in range(2):
        for gx in range(2):
            patch = x[:, 8 * gy : 8 * gy + 8, 8 * gx : 8 * gx + 8].reshape(2, -1)
            y = patch @ kernel  # bias starts at 0, the norm's scale at 1
            y = (y - y.mean(-1, keepdims=True)) / np.sqrt(y.var(-1, keepdims=True) + 1e-6)
            np.testing.assert_allclose(tokens[:, 2 * gy + gx], y, rtol=2e-4, atol=2e-4)


def test_old_config_json_keeps_the_conv_encoder():
    config = load_file(str(ROOT / "train/configs/baseline.py:demo"))
    assert config.planner.encoder == "patch"
    planner = {
        k: v
        for k, v in to_dict(config)["planner"].items()
        if k not in ("encoder", "patch_blocks", "observation", "route_points")
    }
    loaded = from_dict(TrainConfig, {**to_dict(config), "planner": planner})
    assert loaded.planner.encoder == "conv" and loaded.planner.observation == "camera"
    assert loaded.planner.route_points == 0
    params = _param_shapes(loaded)["params"]["encoder"]
    assert {"down0", "conv0", "to_tokens"} <= set(params)
    assert "patch" in _param_shapes(config)["params"]["encoder"]
    bad = dataclasses.replace(config, planner=dataclasses.replace(config.planner, encoder="vit"))
    with pytest.raises(ValueError, match="unknown planner.encoder"):
        _param_shapes(bad)


def test_depthwise_conv_equals_flax_grouped_conv():
    from train.planners.ltf import DepthwiseConv3x3

    x = np.random.default_rng(4).normal(size=(2, 5, 6, 7)).astype(np.float32)
    ours = DepthwiseConv3x3()
    variables = ours.init(jax.random.PRNGKey(0), x)
    variables = {
        "params": {
            "kernel": variables["params"]["kernel"],
            "bias": jnp.arange(7, dtype=jnp.float32),
        }
    }
    reference = nn.Conv(7, (3, 3), feature_group_count=7)
    assert jax.tree.map(jnp.shape, reference.init(jax.random.PRNGKey(0), x)) == jax.tree.map(
        jnp.shape, variables
    )
    np.testing.assert_allclose(
        ours.apply(variables, x), reference.apply(variables, x), rtol=1e-5, atol=1e-5
    )
    # A corner output by hand: SAME zero padding keeps only the in-map 2x2 taps.
    kernel = np.asarray(variables["params"]["kernel"])[..., 0, 3]
    corner = (x[0, :2, :2, 3] * kernel[1:, 1:]).sum() + 3.0
    np.testing.assert_allclose(ours.apply(variables, x)[0, 0, 0, 3], corner, rtol=1e-5)
