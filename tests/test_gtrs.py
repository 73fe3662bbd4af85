"""The GTRS-Dense-like scoring planner: vocabulary k-means, cached EPDMS targets, the
planner's shapes and invariances, its loss and inference score, and training with resume
on a real tiny split (netgenerate grid, SUMO traffic, bank)."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_training_data

from scenes.split import open_split
from train.config import VocabularyConfig, load_file, override
from train.planners import vocabulary as vocab_lib
from train.planners import vocabulary_scores
from train.planners.gtrs import (
    INFERENCE_LOG_WEIGHTS,
    OUTPUTS,
    VOCABULARY_KEY,
    TrajectoryScorer,
    inference_scores,
    scoring_loss,
)
from train.state import memory_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOKENS = 16
PRIOR_DIM = 32


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 3x3 netgenerate grid, a 16-token split with SUMO traffic, and its memory bank."""
    root = tmp_path_factory.mktemp("gtrs_data")
    return grid_training_data(root, tokens=TOKENS, prior_dim=PRIOR_DIM)


# ------------------------------------------------------------------------------ vocabulary


def _slow_kmeans(points, count, seed, iterations):
    """k-means++ and Lloyd in plain Python loops (the same draws from the same generator)."""
    rng = np.random.default_rng(seed)
    n = len(points)

    def sq(a, b):
        return sum((float(x) - float(y)) ** 2 for x, y in zip(a, b, strict=True))

    chosen = [int(rng.integers(n))]
    for _ in range(1, count):
        nearest = [min(sq(p, points[c]) for c in chosen) for p in points]
        threshold, running, pick = rng.random() * sum(nearest), 0.0, n - 1
        for i, d in enumerate(nearest):
            running += d
            if running > threshold:
                pick = i
                break
        chosen.append(pick)
    centers = [list(map(float, points[c])) for c in chosen]
    assignment = [-1] * n
    for _ in range(iterations):
        new = []
        for p in points:
            distances = [sq(p, c) for c in centers]
            new.append(distances.index(min(distances)))
        if new == assignment:
            break
        assignment = new
        for k in range(count):
            members = [points[i] for i in range(n) if assignment[i] == k]
            assert members, "the reference set has no empty clusters"
            centers[k] = [
                sum(float(m[j]) for m in members) / len(members) for j in range(points.shape[1])
            ]
    return np.array(centers), np.array(assignment)


def test_kmeans_matches_a_slow_reference_and_is_deterministic():
    rng = np.random.default_rng(7)
    blobs = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 5.0], [0.0, 12.0, -3.0], [8.0, 9.0, 1.0]])
    points = np.concatenate([b + rng.normal(size=(12, 3)) for b in blobs])
    centers, assignment = vocab_lib.kmeans(points, 4, seed=3, iterations=20)
    slow_centers, slow_assignment = _slow_kmeans(points, 4, 3, 20)
    np.testing.assert_allclose(centers, slow_centers, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(assignment, slow_assignment)
    again = vocab_lib.kmeans(points, 4, seed=3, iterations=20)
    np.testing.assert_array_equal(again[0], centers)
    # The four blobs are found: every centre lies within 1.5 of one blob's middle.
    nearest = np.sqrt(vocab_lib.squared_distances(centers, blobs)).min(axis=1)
    assert np.all(nearest < 1.5)
    other = vocab_lib.kmeans(points, 5, seed=4, iterations=20)[0]
    assert other.shape == (5, 3)


def test_kmeans_refills_an_empty_cluster():
    # Start with two centres on one point far from the data's second group: one cluster
    # empties in the first assignment and takes the point farthest from its centre.
    points = np.array([[0.0], [1.0], [10.0], [11.0]])
    centers, assignment = vocab_lib.lloyd(points, np.array([[0.0], [0.0], [100.0]]), 10)
    assert sorted(np.bincount(assignment, minlength=3)) == [1, 1, 2]
    assert np.all(np.isfinite(centers))


def test_vocabulary_headings_and_errors(tmp_path):
    # Two groups of futures: straight ahead, and to the left with headings around pi, whose
    # circular mean is pi (an arithmetic mean of +-(pi - 0.1) would give 0).
    straight = np.zeros((4, 8, 3))
    straight[..., 0] = np.arange(1, 9) * np.array([1.0, 1.1, 0.9, 1.0])[:, None]
    left = np.zeros((4, 8, 3))
    left[..., 1] = np.arange(1, 9) * np.array([2.0, 2.1, 1.9, 2.0])[:, None]
    left[..., 2] = np.array([1, -1, 1, -1])[:, None] * (np.pi - 0.1)
    vocabulary = vocab_lib.build_vocabulary(
        np.concatenate([straight, left]), size=2, seed=0, iterations=10
    )
    assert vocabulary.shape == (2, 8, 3) and vocabulary.dtype == np.float32
    turning = int(np.argmax(vocabulary[:, -1, 1]))
    np.testing.assert_allclose(np.abs(vocabulary[turning, :, 2]), np.pi, atol=1e-6)
    np.testing.assert_allclose(vocabulary[1 - turning, :, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(vocabulary[turning, :, 1], 2.0 * np.arange(1, 9), rtol=1e-6)
    with pytest.raises(ValueError, match="2 distinct human futures cannot make a vocabulary"):
        vocab_lib.build_vocabulary(
            np.concatenate([straight[:1]] * 3 + [left[:1]]), size=3, seed=0, iterations=5
        )
    # save == load, with the sha256 checked.
    folder = vocab_lib.save_vocabulary(tmp_path / "vocabulary", vocabulary, {"size": 2})
    loaded, manifest = vocab_lib.load_vocabulary(folder)
    np.testing.assert_array_equal(loaded, vocabulary)
    assert manifest["source"] == {"size": 2}
    poses = folder / "poses.npy"
    raw = bytearray(poses.read_bytes())
    raw[-1] ^= 1
    poses.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="poses.npy does not match its sha256"):
        vocab_lib.load_vocabulary(folder)


# -------------------------------------------------------------------------------- targets


def test_target_cache_equals_direct_scoring_and_loads_back(data, tmp_path):
    from eval import adapter
    from eval.scoring import prepare_token, score_token

    split = open_split(data["split"])
    vocabulary = vocab_lib.build_vocabulary(
        np.asarray(split.arrays["future"]), size=3, seed=0, iterations=10
    )
    targets = vocabulary_scores.load_or_compute(
        data["split"], split, vocabulary, tmp_path, progress=False
    )
    assert targets.scores.shape == (TOKENS, 3, len(vocabulary_scores.METRICS))
    assert targets.valid.all()
    assert not list(tmp_path.glob(".*partial"))  # the chunks are gone once written
    # Every entry scored alone through score_token (not the batched path) gives the same.
    roadmap = split.roadmap()
    for token in (0, 7, TOKENS - 1):
        scene = adapter.scene(roadmap, split.token(token))
        prepared = prepare_token(scene)
        for entry in range(3):
            row = score_token(scene, vocabulary[entry].astype(np.float64), prepared=prepared)
            expected = [getattr(row.agent, m) for m in vocabulary_scores.METRICS]
            np.testing.assert_allclose(targets.scores[token, entry], expected, rtol=1e-6)
    # A second call reads the cached folder (same arrays, nothing recomputed).
    stamp = (targets.folder / "scores.npy").stat().st_mtime_ns
    again = vocabulary_scores.load_or_compute(
        data["split"], split, vocabulary, tmp_path, progress=False
    )
    assert again.folder == targets.folder
    assert (again.folder / "scores.npy").stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.scores, targets.scores)
    manifest = json.loads((targets.folder / "manifest.json").read_text())
    assert manifest["metrics"] == list(vocabulary_scores.METRICS)
    assert manifest["files"]["scores"]["shape"] == [TOKENS, 3, 8]
    # Another vocabulary is another folder.
    other = vocabulary_scores.cache_key(data["split"], vocabulary[::-1].copy())
    assert other != vocabulary_scores.cache_key(data["split"], vocabulary)


def test_target_computation_resumes_from_finished_chunks(data, tmp_path):
    split = open_split(data["split"])
    vocabulary = vocab_lib.build_vocabulary(
        np.asarray(split.arrays["future"]), size=2, seed=1, iterations=5
    )
    key = vocabulary_scores.cache_key(data["split"], vocabulary)
    folder = tmp_path / f"vocabulary_targets_{key}"
    # A computation stopped after its first chunk of 8 tokens left this file (marked values,
    # so the test sees whether it is reused or scored again).
    partial = vocabulary_scores.partial_folder(folder, 8)
    partial.mkdir(parents=True)
    marked = np.full((8, 2, 8), 0.25, np.float32)
    np.savez(partial / "chunk_000000.npz", scores=marked, valid=np.ones(8, bool))
    targets = vocabulary_scores.load_or_compute(
        data["split"], split, vocabulary, tmp_path, progress=False, chunk_tokens=8
    )
    assert targets.folder == folder and not partial.exists()
    np.testing.assert_array_equal(targets.scores[:8], marked)
    direct, valid = vocabulary_scores.score_tokens_of(
        split, split.roadmap(), np.arange(8, 16), vocabulary
    )
    np.testing.assert_array_equal(targets.scores[8:], direct)
    np.testing.assert_array_equal(targets.valid[8:], valid)


# -------------------------------------------------------------------------------- planner


def _tiny(use_priors=True):
    config = load_file(str(ROOT / "train/configs/gtrs_prioreye.py:tiny"))
    config = override(config, f"planner.use_priors={json.dumps(use_priors)}")
    return dataclasses.replace(
        config, data=dataclasses.replace(config.data, prior_dim=16, num_priors=5)
    )


def _inputs(batch=3, seed=0):
    rng = np.random.default_rng(seed)
    observation = rng.integers(0, 256, (batch, 64, 64, 3), dtype=np.uint8)
    status = rng.normal(size=(batch, 8)).astype(np.float32)
    priors = (
        rng.normal(size=(batch, 5, 16)).astype(np.float32),
        rng.uniform(-50, 50, (batch, 5, 2)).astype(np.float32),
        np.array([[True] * 5, [True, True, False, False, False], [False] * 5][:batch]),
    )
    return observation, status, priors


def _model_and_params(config, vocabulary_seed=0):
    model = TrajectoryScorer(config.planner, config.vocabulary, memory=memory_config(config))
    observation, status, priors = _inputs()
    variables = jax.jit(model.init)(
        jax.random.PRNGKey(0), observation, status, priors if config.planner.use_priors else None
    )
    params = dict(variables["params"])
    size = config.vocabulary.size
    params[VOCABULARY_KEY] = jnp.asarray(
        np.random.default_rng(vocabulary_seed).normal(size=(size, 8, 3)) * [10.0, 3.0, 0.3],
        jnp.float32,
    )
    return model, {**variables, "params": params}


@pytest.fixture(scope="module")
def full_model():
    """The tiny +PriorEye scoring planner and its variables (a random vocabulary)."""
    config = _tiny()
    return (config, *_model_and_params(config))


def test_planner_shapes_jit_and_batching(full_model):
    config, model, variables = full_model
    params = variables["params"]
    # 32 x 32 BEV tokens + 1 ego token: the module's state is Q = 1025.
    assert params["position"].shape == (1025, config.planner.width)
    assert params[VOCABULARY_KEY].shape == (config.vocabulary.size, 8, 3)
    observation, status, priors = _inputs()

    def run(obs, st, pr):
        return model.apply(variables, obs, st, pr, return_logits=True)

    poses, aux, logits = run(observation, status, priors)
    assert poses.shape == (3, 8, 3) and set(logits) == set(OUTPUTS)
    assert all(v.shape == (3, config.vocabulary.size) for v in logits.values())
    assert aux["valid_priors"].tolist() == [5, 2, 0]
    # The plan is the vocabulary entry of the best weighted score.
    best = np.argmax(np.asarray(inference_scores(logits)), axis=1)
    np.testing.assert_array_equal(poses, np.asarray(params[VOCABULARY_KEY])[best])
    jitted_run = jax.jit(run)
    jitted = jitted_run(observation, status, priors)
    for a, b in zip(
        jax.tree.leaves((poses, logits)), jax.tree.leaves((jitted[0], jitted[2])), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    for i in range(3):  # one sample at a time (jitted: one compile for the three)
        alone = jitted_run(
            observation[i : i + 1], status[i : i + 1], tuple(p[i : i + 1] for p in priors)
        )
        for name in OUTPUTS:
            np.testing.assert_allclose(alone[2][name][0], logits[name][i], rtol=1e-5, atol=1e-5)
    plain = model.apply(variables, observation, status, priors)
    assert len(plain) == 2
    np.testing.assert_array_equal(plain[0], poses)
    with pytest.raises(ValueError, match="uses priors"):
        model.apply(variables, observation, status, None)


def test_baseline_ignores_priors_and_the_module_reads_them(full_model):
    config = _tiny(use_priors=False)
    model, variables = _model_and_params(config)
    assert "memory" not in variables["params"]
    observation, status, priors = _inputs()
    without = model.apply(variables, observation, status, None, return_logits=True)
    other = tuple(np.asarray(p) * 3 if p.dtype != bool else ~p for p in priors)
    for given in (priors, other):
        with_priors = model.apply(variables, observation, status, given, return_logits=True)
        for name in OUTPUTS:
            np.testing.assert_array_equal(with_priors[2][name], without[2][name])
    # With the module, other priors change the scores (the check above can fail).
    _, with_module, module_variables = full_model
    a = with_module.apply(module_variables, observation, status, priors, return_logits=True)[2]
    b = with_module.apply(module_variables, observation, status, other, return_logits=True)[2]
    assert float(jnp.max(jnp.abs(a["ep"][0] - b["ep"][0]))) > 1e-6


def test_inference_score_is_gtrs_weighting():
    # Two entries; every logit 0 except entry 1's DAC logit (log 3: sigmoid 3/4).
    logits = {name: jnp.zeros((1, 2), jnp.float32) for name in OUTPUTS}
    logits["dac"] = jnp.array([[0.0, math.log(3.0)]], jnp.float32)
    score = np.asarray(inference_scores(logits))[0]
    # 0.03 log(1/2) + (0.1 + 0.1 + 0.2) log(1/2) + 0.9 log(s_dac) + 6 log(7/2 + 7/2 + 3/2).
    base = 0.03 * math.log(0.5) + 0.4 * math.log(0.5) + 6.0 * math.log(8.5)
    np.testing.assert_allclose(
        score, [base + 0.9 * math.log(0.5), base + 0.9 * math.log(0.75)], rtol=1e-6
    )
    assert INFERENCE_LOG_WEIGHTS["dac"] == 0.9


def test_scoring_loss_by_hand():
    entries = jnp.array([[[0.0, 0.0, 0.0]] * 8, [[1.0, 0.0, 0.0]] * 8], jnp.float32)
    human = jnp.zeros((2, 8, 3), jnp.float32)
    logits = {name: jnp.zeros((2, 2), jnp.float32) for name in OUTPUTS}
    logits["nc"] = jnp.array([[2.0, -1.0], [5.0, 5.0]], jnp.float32)
    scores = np.zeros((2, 2, 8), np.float32)
    scores[0, :, 0] = [0.5, 1.0]  # NC 0.5 is a violation for the loss (-> 0)
    valid = jnp.array([True, False])  # the second token has no targets
    total, terms = scoring_loss(logits, entries, human, jnp.asarray(scores), valid, sigma=0.5)
    # Imitation: distances 0 and 8 (8 poses x 1 m^2), target softmax(-[0, 16]); logits 0.
    target = np.exp([0.0, -16.0]) / np.exp([0.0, -16.0]).sum()
    np.testing.assert_allclose(terms["imi"], -np.sum(target * np.log(0.5)), rtol=1e-6)

    def bce(x, y):
        p = 1 / (1 + math.exp(-x))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    np.testing.assert_allclose(terms["nc"], 3.0 * (bce(2.0, 0.0) + bce(-1.0, 1.0)) / 2, rtol=1e-5)
    # DAC: logits 0, labels 0 on the valid token: log 2 each, weight 3.
    np.testing.assert_allclose(terms["dac"], 3.0 * math.log(2.0), rtol=1e-6)
    np.testing.assert_allclose(total, sum(float(v) for v in terms.values()), rtol=1e-6)


def test_config_errors():
    config = load_file(str(ROOT / "train/configs/gtrs_baseline.py:tiny"))
    assert config.planner.family == "gtrs" and config.vocabulary is not None
    with pytest.raises(ValueError, match="needs a vocabulary section"):
        dataclasses.replace(config, vocabulary=None)
    with pytest.raises(ValueError, match="unknown planner.family"):
        override(config, "planner.family=gtr")
    with pytest.raises(ValueError, match="vocabulary.size"):
        VocabularyConfig(size=1)


# ------------------------------------------------------------------------------- training


def _leaves_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_training_resumes_and_keeps_the_vocabulary(data, tmp_path):
    from train import checkpoint
    from train.predict import load_planner
    from train.trainer import train_and_evaluate

    config = load_file(str(ROOT / "train/configs/gtrs_prioreye.py:tiny"))
    # An 8 x 8 grid (Q = 65) keeps the compile of this pipeline test short; the Q = 1025
    # trunk of the configs is the planner tests'.
    for assignment in (
        "optim.total_steps=2",
        "optim.warmup_steps=1",
        "checkpoint_every=1",
        "planner.token_grid=8",
    ):
        config = override(config, assignment)
    cache = tmp_path / "targets"
    common = dict(
        split_dir=data["split"], bank_dir=data["bank"], progress=False, target_cache_dir=cache
    )
    full = train_and_evaluate(config, tmp_path / "full", **common)
    assert full.step == 2 and math.isfinite(full.metrics["loss"])
    assert {"loss/imi", "loss/ttc", "memory/gate_mean"} <= set(full.metrics)
    stopped = train_and_evaluate(config, tmp_path / "resumed", stop_at_step=1, **common)
    assert stopped.step == 1
    manager = checkpoint.checkpoint_manager(tmp_path / "resumed", create=False)
    assert manager.all_steps() == [1]
    manager.close()
    resumed = train_and_evaluate(config, tmp_path / "resumed", **common)
    assert resumed.step == 2
    _leaves_equal(resumed.state.params, full.state.params)
    _leaves_equal(resumed.state.opt_state, full.state.opt_state)
    # One target cache for both runs; the vocabulary is the split's k-means, stored with
    # the run and frozen by the optimizer.
    assert len(list(cache.glob("vocabulary_targets_*"))) == 1
    split = open_split(data["split"])
    expected = vocab_lib.build_vocabulary(
        np.asarray(split.arrays["future"]),
        size=config.vocabulary.size,
        seed=0,
        iterations=config.vocabulary.iterations,
    )
    stored, _ = vocab_lib.load_vocabulary(tmp_path / "full" / vocab_lib.FOLDER)
    np.testing.assert_array_equal(stored, expected)
    np.testing.assert_array_equal(np.asarray(full.state.params[VOCABULARY_KEY]), expected)
    # Restored for evaluation, it plans vocabulary entries.
    from train.pipeline import build_batch

    planner = load_planner(tmp_path / "full")
    batch = build_batch(split, np.arange(4), planner.retriever(split, data["bank"]))
    poses, aux = planner.plan(batch)
    distance = np.abs(poses[:, None] - expected[None]).max(axis=(2, 3))
    assert np.all(distance.min(axis=1) == 0.0)
    assert aux["attention_context"].shape == (4,)


def test_too_small_split_stops_before_writing(data, tmp_path):
    from train.trainer import train_and_evaluate

    config = load_file(str(ROOT / "train/configs/gtrs_baseline.py:tiny"))
    config = override(config, "vocabulary.size=40")
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match="cannot make a vocabulary of 40 entries"):
        train_and_evaluate(config, workdir, split_dir=data["split"], progress=False)
    assert not (workdir / "config.json").exists()
