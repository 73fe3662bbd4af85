"""Training on a real tiny split and bank: steps, logs, checkpoints, resume, 2 devices,
retrofit, load_planner and the CLI.

One module-scoped run of the tiny config (6 steps, checkpoints at 3 and 6) serves most
tests; every other run reuses its compiled programs (same config, same process). The
kill test runs `train/main.py` in subprocesses, SIGKILLed and resumed, against it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import struct
import subprocess
import sys
import time

import jax
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
import shapely
from conftest import grid_training_data

from memory_bank import corrupt_priors
from scenes import corruptions
from scenes.split import open_split
from train import checkpoint, parallel
from train.config import load_file, override
from train.experiment import build_experiment, load_state
from train.metrics_log import read_jsonl
from train.pipeline import build_batch, make_retriever, step_indices, training_batches
from train.predict import load_planner
from train.retrofit import parameter_labels
from train.trainer import train_and_evaluate, validate

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOKENS = 16
PRIOR_DIM = 32


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 3x3 netgenerate grid, a 16-token split with SUMO traffic, and its memory bank."""
    root = tmp_path_factory.mktemp("train_data")
    return grid_training_data(root, tokens=TOKENS, prior_dim=PRIOR_DIM)


@pytest.fixture(scope="module")
def config():
    return load_file(str(ROOT / "train/configs/tiny.py"))


@pytest.fixture(scope="module")
def run(data, config, two_devices, tmp_path_factory):
    """The uninterrupted reference run: 6 steps, checkpoints at 3 and 6."""
    workdir = tmp_path_factory.mktemp("run_full")
    result = train_and_evaluate(
        config, workdir, split_dir=data["split"], bank_dir=data["bank"], progress=False
    )
    return workdir, result


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def _assert_trees_equal(a, b, *, rtol=0.0, atol=0.0):
    assert jax.tree.structure(jax.device_get(a)) == jax.tree.structure(jax.device_get(b))
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


# ----------------------------------------------------------------------- input pipeline


def test_batch_matches_split_and_retriever(data, config):
    split = open_split(data["split"])
    retriever = make_retriever(config.data, split, data["bank"])
    indices = np.array([5, 0, 5, 11])  # unsorted, with a repeat
    batch = build_batch(split, indices, retriever)
    np.testing.assert_array_equal(batch.observation, split.arrays["observation"][indices])
    np.testing.assert_array_equal(batch.ego_status, split.arrays["ego_status"][indices])
    np.testing.assert_array_equal(batch.target, split.arrays["future"][indices])
    for row, index in enumerate(indices):
        x, y, yaw = split.arrays["ego_pose"][index]
        one = retriever.retrieve(x, y, yaw, int(split.arrays["command"][index]))
        np.testing.assert_array_equal(batch.prior_embeddings[row], one.embeddings)
        np.testing.assert_array_equal(batch.prior_positions[row], one.positions)
        np.testing.assert_array_equal(batch.prior_mask[row], one.mask)
    assert batch.prior_embeddings.shape == (4, config.data.num_priors, PRIOR_DIM)
    assert batch.prior_mask.any(), "the tiny grid should give some valid priors"
    # Baseline batches carry no priors.
    assert build_batch(split, indices).priors() is None


def test_batch_corruptions_are_the_libraries(data, config):
    split = open_split(data["split"])
    retriever = make_retriever(config.data, split, data["bank"])
    indices = np.arange(4)
    frost = build_batch(split, indices, retriever, sensor_corruption="frost", seed=3)
    expected = corruptions.apply(np.asarray(split.arrays["observation"][:4]), "frost", 3)
    np.testing.assert_array_equal(frost.observation, expected)
    assert not np.array_equal(frost.observation, split.arrays["observation"][:4])
    spatial = build_batch(split, indices, retriever, prior_corruption="spatial", seed=3)
    poses = np.asarray(split.arrays["ego_pose"][:4])
    commands = np.asarray(split.arrays["command"][:4]).astype(np.int64)
    reference = corrupt_priors(retriever, poses, commands, "spatial", seed=3)
    np.testing.assert_array_equal(spatial.prior_positions, reference.positions)
    radius = np.linalg.norm(spatial.prior_positions[spatial.prior_mask], axis=-1)
    np.testing.assert_allclose(radius, 500.0, rtol=1e-5)
    again = build_batch(split, indices, retriever, prior_corruption="spatial", seed=3)
    np.testing.assert_array_equal(again.prior_positions, spatial.prior_positions)


def test_batch_bad_input(data, config):
    split = open_split(data["split"])
    with pytest.raises(ValueError, match="out of range"):
        build_batch(split, np.array([0, TOKENS]))
    with pytest.raises(ValueError, match="int"):
        build_batch(split, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="needs a retriever"):
        build_batch(split, np.array([0]), prior_corruption="visual")
    with pytest.raises(ValueError, match="unknown sensor corruption"):
        build_batch(split, np.array([0]), sensor_corruption="snow")
    retriever = make_retriever(config.data, split, data["bank"])
    with pytest.raises(ValueError, match="unknown prior corruption"):
        build_batch(split, np.array([0]), retriever, prior_corruption="noise")


def test_step_indices_are_seeded_epochs():
    batches = [step_indices(10, 3, seed=4, step=s) for s in range(6)]
    first_epoch = np.concatenate(batches[:3])
    assert len(set(first_epoch.tolist())) == 9  # 3 full batches, no repeats, 1 dropped
    order = np.random.default_rng([4, 0]).permutation(10)
    np.testing.assert_array_equal(first_epoch, order[:9])
    np.testing.assert_array_equal(
        np.concatenate(batches[3:]), np.random.default_rng([4, 1]).permutation(10)[:9]
    )
    np.testing.assert_array_equal(step_indices(10, 3, seed=4, step=4), batches[4])
    assert not np.array_equal(step_indices(10, 3, seed=5, step=0), batches[0])
    with pytest.raises(ValueError, match="exceeds"):
        step_indices(2, 3, seed=0, step=0)


def test_prefetch_serves_the_same_batches(data, config):
    split = open_split(data["split"])
    retriever = make_retriever(config.data, split, data["bank"])
    kwargs = dict(batch_size=4, seed=1, start_step=2, end_step=7)
    plain = list(training_batches(split, retriever, prefetch=0, **kwargs))
    ahead = list(training_batches(split, retriever, prefetch=2, **kwargs))
    assert [s for s, _ in plain] == [s for s, _ in ahead] == [2, 3, 4, 5, 6]
    for (_, a), (_, b) in zip(plain, ahead, strict=True):
        _assert_trees_equal(a, b)


# ------------------------------------------------------------------------------ training


def test_one_step_is_the_pure_step(run, data):
    """Step 3 -> 4 by hand equals the loop's, and its loss is the L1 of the train-mode
    forward pass recomputed here."""
    workdir, _ = run
    built, state3, step = load_state(workdir, step=3)
    assert step == 3 and int(state3.step) == 3
    split = open_split(data["split"])
    retriever = make_retriever(built.config.data, split, data["bank"])
    batch = build_batch(
        split,
        step_indices(TOKENS, built.config.data.batch_size, seed=built.config.seed, step=3),
        retriever,
    )
    state4, metrics = built.train_step(state3, parallel.shard_batch(batch, built.mesh))
    assert int(state4.step) == 4
    dropout_key = jax.random.fold_in(state3.key, state3.step)
    forward = jax.jit(
        lambda variables, b: built.model.apply(
            variables,
            b.observation,
            b.ego_status,
            b.priors(),
            train=True,
            rngs={"dropout": dropout_key},
            mutable=["batch_stats"],
        ),
        compiler_options={"xla_backend_optimization_level": 0},
    )
    (poses, _), updates = forward(
        {"params": state3.params, "batch_stats": state3.batch_stats}, batch
    )
    l1 = np.mean(np.abs(np.asarray(poses, np.float64) - batch.target))
    np.testing.assert_allclose(float(metrics["loss"]), l1, rtol=1e-5)
    _assert_trees_equal(state4.batch_stats, updates["batch_stats"], rtol=1e-6, atol=1e-7)
    unchanged = [
        jax.tree_util.keystr(path)
        for (path, a), b in zip(
            jax.tree_util.tree_leaves_with_path(jax.device_get(state3.params)),
            _leaves(state4.params),
            strict=True,
        )
        if np.array_equal(a, b)
    ]
    assert unchanged == [], "every parameter gets a nonzero AdamW update at lr > 0"
    # The loop ran the same step: continuing by hand reaches the run's final state.
    for s in (4, 5):
        indices = step_indices(TOKENS, 4, seed=built.config.seed, step=s)
        batch = parallel.shard_batch(build_batch(split, indices, retriever), built.mesh)
        state4, _ = built.train_step(state4, batch)
    _assert_trees_equal(state4.params, run[1].state.params, rtol=1e-6, atol=1e-7)


def test_logs_and_checkpoints(run, config):
    workdir, result = run
    assert result.step == config.optim.total_steps == 6
    rows = read_jsonl(workdir / "metrics.jsonl")
    assert [r["step"] for r in rows] == [2, 4, 6]
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in rows)
    assert 0.0 < rows[0]["memory/gate_mean"] < 1.0
    np.testing.assert_allclose(
        rows[0]["memory/attention_persistent"] + rows[0]["memory/attention_context"], 1.0, rtol=1e-5
    )
    header, *lines = (workdir / "metrics.csv").read_text().strip().splitlines()
    assert header.split(",")[0] == "step" and len(lines) == 3
    loss_column = header.split(",").index("loss")
    np.testing.assert_allclose(
        [float(x.split(",")[loss_column]) for x in lines], [r["loss"] for r in rows], rtol=1e-6
    )
    assert result.metrics["loss"] == rows[-1]["loss"]
    events = _read_events(next((workdir / "tensorboard").glob("events.out.tfevents.*")))
    tb_loss = [(step, value) for step, tag, value in events if tag == "loss"]
    assert [s for s, _ in tb_loss] == [2, 4, 6]
    np.testing.assert_allclose([v for _, v in tb_loss], [r["loss"] for r in rows], rtol=1e-6)
    manager = checkpoint.checkpoint_manager(workdir, create=False)
    assert manager.all_steps() == [3, 6]
    manager.close()
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["data"]["prior_dim"] == PRIOR_DIM and saved["data"]["image_shape"] == [64, 64]


def _read_events(path):
    """(step, tag, value) of every scalar in a TensorBoard event file (TFRecord framing:
    uint64 length, uint32 crc, payload, uint32 crc)."""
    from tensorboardX.proto import event_pb2

    out, raw = [], path.read_bytes()
    offset = 0
    while offset < len(raw):
        (length,) = struct.unpack("<Q", raw[offset : offset + 8])
        payload = raw[offset + 12 : offset + 12 + length]
        offset += 12 + length + 4
        event = event_pb2.Event.FromString(payload)
        for value in event.summary.value:
            out.append((event.step, value.tag, value.simple_value))
    return out


def test_resume_after_interruption_matches(run, data, config, tmp_path):
    workdir = tmp_path / "interrupted"
    first = train_and_evaluate(
        config,
        workdir,
        split_dir=data["split"],
        bank_dir=data["bank"],
        stop_at_step=5,
        progress=False,
    )
    assert first.step == 5
    manager = checkpoint.checkpoint_manager(workdir, create=False)
    assert manager.all_steps() == [3]  # steps 4 and 5 are lost, as in a kill after step 5
    manager.close()
    resumed = train_and_evaluate(
        config, workdir, split_dir=data["split"], bank_dir=data["bank"], progress=False
    )
    assert resumed.step == 6
    _assert_trees_equal(resumed.state.params, run[1].state.params)
    _assert_trees_equal(resumed.state.opt_state, run[1].state.opt_state)
    _assert_trees_equal(resumed.state.batch_stats, run[1].state.batch_stats)
    rows = read_jsonl(workdir / "metrics.jsonl")
    assert [r["step"] for r in rows] == [2, 4, 6]  # step 4 logged once, by the resumed run
    reference = read_jsonl(run[0] / "metrics.jsonl")
    # Row 4 of the resumed run averages step 4 alone (step 3 was in the lost window).
    np.testing.assert_allclose(
        [rows[0]["loss"], rows[2]["loss"]], [reference[0]["loss"], reference[2]["loss"]]
    )


# orbax names a step directory being written `<step>.orbax-checkpoint-tmp-<time>` and
# renames it to `<step>` once complete.
_UNFINISHED = ocp.path.step.TMP_DIR_SUFFIX


def _checkpoint_listing(workdir):
    """(complete steps, unfinished step directories) under `workdir/checkpoints`."""
    directory = workdir / checkpoint.CHECKPOINT_DIR
    names = os.listdir(directory) if directory.is_dir() else []
    return (
        sorted(int(n) for n in names if n.isdigit()),
        sorted(n for n in names if _UNFINISHED in n),
    )


def _kill_when(command, env, log_path, workdir, ready, *, timeout_s=300.0):
    """Start `command` and SIGKILL it as soon as `ready(steps, unfinished)` holds for its
    checkpoint listing. The listing is read again with the process stopped (SIGSTOP), so
    the kill lands in exactly the state checked; if that state has passed, the process
    goes on (SIGCONT) and the next one is awaited. Returns the listing at the kill."""
    with open(log_path, "w") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + timeout_s
    try:
        while process.poll() is None and time.monotonic() < deadline:
            if ready(*_checkpoint_listing(workdir)):
                # Only this test reaps the child: until then its pid is its own.
                os.kill(process.pid, signal.SIGSTOP)
                # Wait until it has stopped (signals are delivered asynchronously).
                _, status = os.waitpid(process.pid, os.WUNTRACED)
                if not os.WIFSTOPPED(status):
                    process.returncode = os.waitstatus_to_exitcode(status)
                    break
                listing = _checkpoint_listing(workdir)
                if ready(*listing):
                    process.kill()  # SIGKILL: no handler, no cleanup, no final save
                    process.wait()
                    assert process.returncode == -signal.SIGKILL
                    return listing
                os.kill(process.pid, signal.SIGCONT)
            time.sleep(0.001)
    finally:
        if process.returncode is None and process.poll() is None:
            process.kill()
            process.wait()
    pytest.fail(
        f"the run ended (returncode {process.returncode}) or timed out before it "
        f"could be killed:\n{log_path.read_text()[-3000:]}"
    )


def test_killed_run_resumes_to_the_uninterrupted_result(run, data, config, tmp_path):
    """`train/main.py` SIGKILLed inside a checkpoint write after its first complete
    checkpoint, then the same command again, ends in the uninterrupted run's state with
    each logged step once."""
    workdir = tmp_path / "killed"
    total = config.optim.total_steps
    # A save every step (the arithmetic is the reference run's): the run is still
    # training when its first checkpoint completes, and each later write is a chance to
    # stop it inside one.
    command = [
        sys.executable,
        str(ROOT / "train/main.py"),
        "--config",
        str(ROOT / "train/configs/tiny.py"),
        "--workdir",
        str(workdir),
        "--split",
        str(data["split"]),
        "--bank",
        str(data["bank"]),
        "--quiet",
        "--set",
        "checkpoint_every=1",
        "--set",
        f"keep_checkpoints={total}",
    ]
    # The rerun loads the first process's compiled programs from this cache.
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )

    # Killed while writing a checkpoint, with an earlier one complete (checked with the
    # process stopped: a write whose rename has happened no longer counts).
    killed, unfinished = _kill_when(
        command,
        env,
        tmp_path / "killed.log",
        workdir,
        lambda steps, unfinished: bool(steps and unfinished),
    )
    assert killed and max(killed) < total, "the kill must come before the end"
    (partial,) = unfinished
    assert ocp.path.step.step_from_checkpoint_name(partial) == max(killed) + 1
    assert checkpoint.read_config(workdir) == dataclasses.replace(
        checkpoint.read_config(run[0]), checkpoint_every=1, keep_checkpoints=total
    )
    # The unfinished directory is no checkpoint to orbax: the latest complete one is used.
    manager = checkpoint.checkpoint_manager(workdir, create=False)
    assert manager.all_steps() == killed
    manager.close()

    # The same command again runs to the end.
    finished = subprocess.run(
        command, capture_output=True, text=True, env=env, timeout=300, check=False
    )
    assert finished.returncode == 0, finished.stderr[-3000:]
    assert f"step {total} in {workdir}" in finished.stdout
    steps, unfinished = _checkpoint_listing(workdir)
    assert steps == list(range(1, total + 1)) and unfinished == []  # partial write removed

    _, state, step = load_state(workdir)
    assert step == int(state.step) == total
    reference = run[1].state
    _assert_trees_equal(state.params, reference.params)
    _assert_trees_equal(state.opt_state, reference.opt_state)
    _assert_trees_equal(state.batch_stats, reference.batch_stats)

    # Each logged step once, in order. A row averages the steps its process ran since
    # the previous row: inside one process that is the reference run's row; a row right
    # after a resume averages fewer steps, recomputed here from the checkpoint resumed.
    rows = read_jsonl(workdir / "metrics.jsonl")
    expected = read_jsonl(run[0] / "metrics.jsonl")
    assert [r["step"] for r in rows] == [r["step"] for r in expected] == [2, 4, 6]
    header, *lines = (workdir / "metrics.csv").read_text().strip().splitlines()
    assert header.startswith("step,") and [int(x.split(",")[0]) for x in lines] == [2, 4, 6]
    built = build_experiment(checkpoint.read_config(run[0]))  # the reference run's programs
    split = open_split(data["split"])
    retriever = make_retriever(built.config.data, split, data["bank"])
    starts = [0, max(killed)]
    for row, want in zip(rows, expected, strict=True):
        start = max(s for s in starts if s < row["step"])  # the process that logged it
        if start > row["step"] - config.log_every:
            _, resumed, _ = load_state(workdir, step=start)
            window = []
            for s in range(start, row["step"]):
                indices = step_indices(
                    TOKENS, built.config.data.batch_size, seed=built.config.seed, step=s
                )
                batch = parallel.shard_batch(build_batch(split, indices, retriever), built.mesh)
                resumed, metrics = built.train_step(resumed, batch)
                window.append(jax.device_get(metrics))
            want = {
                "step": row["step"],
                **{k: float(np.mean([m[k] for m in window])) for k in window[0]},
            }
        assert row == want, (row["step"], start)


def test_workdir_of_another_config_is_refused(run, data, config):
    other = override(config, "seed=7")
    with pytest.raises(ValueError, match="another config"):
        train_and_evaluate(
            other, run[0], split_dir=data["split"], bank_dir=data["bank"], progress=False
        )
    with pytest.raises(ValueError, match="--bank"):
        train_and_evaluate(config, run[0], split_dir=data["split"], progress=False)


_TWO_DEVICE_SCRIPT = """
import json, sys, jax
from train.config import load_file
from train.trainer import train_and_evaluate, validate
config = load_file(sys.argv[1])
result = train_and_evaluate(config, sys.argv[2], split_dir=sys.argv[3], bank_dir=sys.argv[4],
                            stop_at_step=3, progress=False)
leaf = jax.tree.leaves(result.state.params)[0]
print(json.dumps({"devices": jax.device_count(), "step": result.step,
                  "param_devices": len(leaf.sharding.device_set)}))
"""


@pytest.fixture(scope="module")
def two_devices(data, tmp_path_factory):
    """The tiny config trained to step 3 on 2 forced CPU devices, in a subprocess started
    before the reference run (its compile overlaps ours on the second core)."""
    workdir = tmp_path_factory.mktemp("two_devices") / "run"
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", PYTHONPATH=str(ROOT)
    )
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _TWO_DEVICE_SCRIPT,
            str(ROOT / "train/configs/tiny.py"),
            str(workdir),
            str(data["split"]),
            str(data["bank"]),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    yield workdir, process
    if process.poll() is None:
        process.kill()
        process.communicate()


def _adam_second_moment(opt_state):
    """The `nu` tree of the AdamW state inside the optimizer chain."""
    found = [
        x
        for x in jax.tree.leaves(opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
        if isinstance(x, optax.ScaleByAdamState)
    ]
    assert len(found) == 1
    return found[0].nu


def test_two_devices_match_one(run, two_devices, config):
    workdir, process = two_devices
    stdout, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr[-3000:]
    report = json.loads(stdout.strip().splitlines()[-1])
    assert report == {"devices": 2, "step": 3, "param_devices": 2}
    _, two, _ = load_state(workdir, step=3, devices=jax.devices()[:1])
    _, one, _ = load_state(run[0], step=3, devices=jax.devices()[:1])
    # Same global batch, same dropout masks (partitionable threefry), BatchNorm over the
    # whole batch: only the order of float reductions differs. Except where the loss
    # gradient is zero in exact arithmetic (a bias right before a normalisation, attention
    # key biases: softmax ignores them): there AdamW normalises round-off, so such entries
    # drift by up to the learning rate per step whatever the device count. They are told
    # apart by their Adam second moment (RMS gradient below 1e-6); the rest must agree.
    steps, b2 = 3, 0.999  # optax.adamw default b2
    drift = steps * config.optim.learning_rate * 1.01
    rms = jax.tree.map(
        lambda nu: np.sqrt(np.asarray(nu) / (1 - b2**steps)),
        jax.device_get(_adam_second_moment(one.opt_state)),
    )
    pairs = zip(
        jax.tree_util.tree_leaves_with_path(jax.device_get(one.params)),
        jax.tree.leaves(jax.device_get(two.params)),
        jax.tree.leaves(rms),
        strict=True,
    )
    tight = 0
    for (path, expected), got, gradient in pairs:
        free = gradient < 1e-6
        name = jax.tree_util.keystr(path)
        np.testing.assert_allclose(got[free], expected[free], atol=drift, err_msg=name)
        np.testing.assert_allclose(got[~free], expected[~free], rtol=1e-4, atol=2e-6, err_msg=name)
        tight += int((~free).sum())
    total = sum(x.size for x in jax.tree.leaves(one.params))
    assert tight > 0.97 * total, f"only {tight} of {total} parameters compared tightly"
    # Running means see the drifting biases (a bias before BatchNorm shifts its mean).
    _assert_trees_equal(two.batch_stats, one.batch_stats, rtol=1e-5, atol=drift)


# ------------------------------------------------------------------------ load_planner


def test_load_planner_round_trip(run, data):
    workdir, result = run
    planner = load_planner(workdir)
    assert planner.step == 6 and planner.use_priors
    assert planner.config == checkpoint.read_config(workdir)
    _assert_trees_equal(planner.params, result.state.params)
    _assert_trees_equal(planner.batch_stats, result.state.batch_stats)
    split = open_split(data["split"])
    retriever = planner.retriever(split, data["bank"])
    batch = build_batch(split, np.array([3, 9, 0, 1]), retriever)
    poses, aux = planner.plan(batch)
    assert poses.dtype == np.float32 and poses.shape == (4, 8, 3)
    assert np.all(np.abs(poses[..., 2]) <= np.pi)
    for name in ("attention_persistent", "attention_context", "gate_mean"):
        assert aux[name].shape == (4,)
    np.testing.assert_allclose(
        aux["attention_persistent"] + aux["attention_context"], 1.0, rtol=1e-5
    )
    np.testing.assert_array_equal(aux["valid_priors"], batch.prior_mask.sum(axis=1))
    # Batched == one at a time.
    for row in range(4):
        single, single_aux = planner.plan(jax.tree.map(lambda x, r=row: x[r : r + 1], batch))
        np.testing.assert_allclose(single[0], poses[row], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(single_aux["gate_mean"][0], aux["gate_mean"][row], rtol=1e-5)
    # Without priors all attention goes to the persistent memory.
    corrupted = build_batch(split, np.array([3, 9, 0, 1]), retriever, prior_corruption="spatial")
    _, corrupted_aux = planner.plan(corrupted)
    np.testing.assert_allclose(corrupted_aux["attention_persistent"], 1.0, rtol=1e-5)
    with pytest.raises(ValueError, match="uses priors"):
        planner.plan(build_batch(split, np.array([3])))
    # Validation metrics = the planner's predictions scored here, over tokens 0..15.
    plans = np.concatenate(
        [
            planner.plan(build_batch(split, np.arange(k, k + 4), retriever))[0]
            for k in range(0, TOKENS, 4)
        ]
    ).astype(np.float64)
    target = np.asarray(split.arrays["future"][:TOKENS], np.float64)
    metrics = validate(planner.experiment, result.state, split, retriever)
    np.testing.assert_allclose(metrics["val/loss"], np.abs(plans - target).mean(), rtol=1e-6)
    distance = np.linalg.norm(plans[..., :2] - target[..., :2], axis=-1)
    np.testing.assert_allclose(metrics["val/ade"], distance.mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["val/fde"], distance[:, -1].mean(), rtol=1e-6)


def test_load_planner_errors(run, tmp_path):
    with pytest.raises(ValueError, match="no config.json"):
        load_planner(tmp_path / "nothing")
    half = tmp_path / "half"
    checkpoint.write_config(half, checkpoint.read_config(run[0]))
    with pytest.raises(ValueError, match="no checkpoint"):
        load_planner(half)
    with pytest.raises(ValueError, match="no checkpoint of step 4"):
        load_planner(run[0], step=4)


# ----------------------------------------------------------------------------- retrofit


def _baseline_run(reference_workdir, workdir):
    """A real baseline run directory at step 0 (config + orbax checkpoint), on the data
    shapes of the reference run."""
    base = load_file(str(ROOT / "train/configs/baseline.py:tiny"))
    base = dataclasses.replace(base, data=checkpoint.read_config(reference_workdir).data)
    checkpoint.write_config(workdir, base)
    built = build_experiment(base)
    manager = checkpoint.checkpoint_manager(workdir, base)
    state = built.initial_state()
    checkpoint.save(manager, state)
    manager.close()
    return state


def test_retrofit_starts_from_the_baseline_and_freezes_it(run, data, tmp_path):
    base_state = _baseline_run(run[0], tmp_path / "baseline")
    retro = load_file(str(ROOT / "train/configs/retrofit.py:tiny"))
    retro = override(retro, f"retrofit.base_workdir={json.dumps(str(tmp_path / 'baseline'))}")
    retro = override(retro, "optim.warmup_steps=0")  # a nonzero learning rate at step 0
    # Step 0 only: the retrofit state is assembled, no step compiled (the optimizer is
    # checked directly below).
    result = train_and_evaluate(
        retro,
        tmp_path / "retro",
        split_dir=data["split"],
        bank_dir=data["bank"],
        stop_at_step=0,
        progress=False,
    )
    params = jax.device_get(result.state.params)
    base = jax.device_get(base_state.params)
    assert set(params) == set(base) | {"memory"}
    for name in base:
        _assert_trees_equal(params[name], base[name])
    built = build_experiment(checkpoint.read_config(tmp_path / "retro"))
    grads = jax.tree.map(lambda p: np.ones_like(p), params)
    with jax.numpy_dtype_promotion("standard"):  # optax's Adam, as in train.step
        updates, _ = jax.jit(built.tx.update)(grads, result.state.opt_state, result.state.params)
    updates = jax.device_get(updates)
    for name, tree in updates.items():
        moved = [bool(np.any(u != 0)) for u in jax.tree.leaves(tree)]
        assert moved == [name == "memory"] * len(moved), name
    labels = parameter_labels(params, train_decoder=True)
    trained = sorted(n for n, tree in labels.items() if set(jax.tree.leaves(tree)) == {"train"})
    assert trained == [
        "decoder0",
        "decoder_norm",
        "head_hidden",
        "head_out",
        "memory",
        "trajectory_query",
    ]
    frozen = sorted(n for n, tree in labels.items() if set(jax.tree.leaves(tree)) == {"freeze"})
    assert frozen == ["encoder", "position", "status_encoder"]
    # A run with priors is no baseline to retrofit.
    bad = override(retro, f"retrofit.base_workdir={json.dumps(str(run[0]))}")
    with pytest.raises(ValueError, match="trained with priors"):
        train_and_evaluate(
            bad, tmp_path / "bad", split_dir=data["split"], bank_dir=data["bank"], progress=False
        )


def test_lora_retrofit_starts_bit_identical_and_trains_only_adapters(run, data, tmp_path):
    """Retrofit with rank-2 adapters: at step 0 the adapted planner plans exactly as the
    frozen one (B = 0); after two steps only the adapters and the module have moved."""
    base_state = _baseline_run(run[0], tmp_path / "baseline")
    retro = load_file(str(ROOT / "train/configs/retrofit.py:tiny"))
    retro = override(retro, f"retrofit.base_workdir={json.dumps(str(tmp_path / 'baseline'))}")
    retro = override(retro, "optim.warmup_steps=0")
    retro = override(retro, "retrofit.lora_rank=2")
    start = train_and_evaluate(
        retro,
        tmp_path / "start",
        split_dir=data["split"],
        bank_dir=data["bank"],
        stop_at_step=0,
        progress=False,
    )
    params = jax.device_get(start.state.params)
    assert set(params) == set(jax.device_get(base_state.params)) | {"memory", "lora"}
    assert "decoder0/cross_attn/query/kernel" in params["lora"]
    assert all(not np.any(a["b"]) for a in params["lora"].values())
    built = build_experiment(checkpoint.read_config(tmp_path / "start"))
    batch = build_batch(
        open_split(data["split"]),
        np.arange(4),
        make_retriever(built.config.data, open_split(data["split"]), data["bank"]),
    )
    adapted, _ = built.predict(params, start.state.batch_stats, batch)
    plain = {k: v for k, v in params.items() if k != "lora"}
    frozen, _ = built.predict(plain, start.state.batch_stats, batch)
    np.testing.assert_array_equal(np.asarray(adapted), np.asarray(frozen))

    trained = train_and_evaluate(
        retro,
        tmp_path / "trained",
        split_dir=data["split"],
        bank_dir=data["bank"],
        stop_at_step=2,
        progress=False,
    )
    after = jax.device_get(trained.state.params)
    for name, tree in jax.device_get(base_state.params).items():
        _assert_trees_equal(after[name], tree)  # the frozen planner, bit for bit
    moved_b = [bool(np.any(a["b"])) for a in after["lora"].values()]
    assert any(moved_b), "no adapter moved in two steps"
    memory_moved = [
        bool(np.any(x != y))
        for x, y in zip(
            jax.tree.leaves(after["memory"]), jax.tree.leaves(params["memory"]), strict=True
        )
    ]
    assert any(memory_moved)


# ---------------------------------------------------------------------------------- CLI


def test_cli_help_and_errors(data, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    help_out = subprocess.run(
        [sys.executable, str(ROOT / "train/main.py"), "--help"],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert help_out.returncode == 0
    for flag in ("--config", "--workdir", "--split", "--bank", "--set", "--stop-at-step"):
        assert flag in help_out.stdout
    missing = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train/main.py"),
            "--config",
            "train/configs/nope.py",
            "--workdir",
            str(tmp_path / "w"),
            "--split",
            str(data["split"]),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        check=False,
    )
    assert missing.returncode == 2
    assert "config file 'train/configs/nope.py' not found" in missing.stderr


# ---------------------------------------------------------- no silent wrong result


def _copy_run(workdir, to):
    import shutil

    shutil.copytree(workdir, to, copy_function=shutil.copy2)
    return to


def test_resume_checks_split_bank_and_checkpoint_files(run, data, config, tmp_path, capsys):
    import shutil

    from train.main import main

    workdir = _copy_run(run[0], tmp_path / "run")
    # Another split (here: the same files under another manifest) is not resumed from.
    other = tmp_path / "other_split"
    shutil.copytree(data["split"], other)
    manifest = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps({**manifest, "split": "other"}))
    with pytest.raises(ValueError, match="was trained on another --split"):
        train_and_evaluate(config, workdir, split_dir=other, bank_dir=data["bank"], progress=False)
    bank = tmp_path / "other_bank"
    shutil.copytree(data["bank"], bank)
    manifest = json.loads((bank / "manifest.json").read_text())
    (bank / "manifest.json").write_text(json.dumps({**manifest, "renderer": "other"}))
    with pytest.raises(ValueError, match="was trained on another --bank"):
        train_and_evaluate(config, workdir, split_dir=data["split"], bank_dir=bank, progress=False)
    # Zeroed bytes in the latest checkpoint: one clear line, on resume and on load.
    latest = workdir / "checkpoints" / "6"
    victim = max((p for p in latest.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    victim.write_bytes(bytes(victim.stat().st_size))
    with pytest.raises(ValueError, match="checkpoint of step 6 .* is damaged"):
        load_planner(workdir)
    assert (
        main(
            [
                "--config",
                str(ROOT / "train/configs/tiny.py"),
                "--workdir",
                str(workdir),
                "--split",
                str(data["split"]),
                "--bank",
                str(data["bank"]),
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is damaged" in err and victim.name in err


def test_tampered_data_and_bad_settings_stop_training_early(run, data, tmp_path, capsys):
    import shutil

    from train.main import main

    tiny = str(ROOT / "train/configs/tiny.py")
    split = tmp_path / "split"
    shutil.copytree(data["split"], split)
    ego = np.load(split / "ego_states.npy", mmap_mode="r+")
    ego[..., 0] += 4.0  # shifted 4 m in place
    ego.flush()
    del ego
    workdir = tmp_path / "w"
    base = ["--config", tiny, "--workdir", str(workdir), "--bank", str(data["bank"]), "--quiet"]
    assert main([*base, "--split", str(split)]) == 2
    assert "ego_states.npy does not match its sha256" in capsys.readouterr().err
    bank = tmp_path / "bank"
    shutil.copytree(data["bank"], bank)
    embeddings = np.load(bank / "embeddings.npy", mmap_mode="r+")
    embeddings[:] = 0.0
    embeddings.flush()
    del embeddings
    with pytest.raises(ValueError, match="embeddings.npy does not match its sha256"):
        make_retriever(load_file(tiny).data, open_split(data["split"]), bank)
    # Bad settings: one line each, and no config.json that would block the fixed command.
    for setting, words in (
        ("optim.learning_rate=NaN", "optim.learning_rate must be"),
        ("optim.total_steps=1.5", "optim.total_steps must be an integer"),
        ("planner.dropout=1", "planner.dropout must be"),
        ("module.attention_dropout=2", "attention_dropout"),
    ):
        assert main([*base, "--split", str(data["split"]), "--set", setting]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, (setting, err)
        assert not (workdir / "config.json").exists(), setting
    with pytest.raises(SystemExit):
        main([*base, "--split", str(data["split"]), "--stop-at-step", "-1"])
    assert "argument --stop-at-step: must be an integer >= 0" in capsys.readouterr().err
    # A config.json without any checkpoint (a run stopped before its first save) does not
    # hold the workdir: the corrected command starts.
    checkpoint.write_config(workdir, override(load_file(tiny), "seed=9"))
    assert main([*base, "--split", str(data["split"]), "--stop-at-step", "0"]) == 0
    assert checkpoint.read_config(workdir).seed == load_file(tiny).seed


def test_validation_scores_epdms_and_logs_it(run, data, config, tmp_path):
    from eval import runner

    workdir, result = run
    planner = load_planner(workdir)
    scored = runner.ScoredSplit.open(data["split"])
    retriever = planner.retriever(scored.split, data["bank"])
    metrics = validate(planner.experiment, result.state, scored.split, retriever, scored)
    summary, rows, _ = runner.evaluate(
        planner, scored, retriever=retriever, batch_size=config.data.batch_size
    )
    assert metrics["val/epdms"] == summary.epdms
    # One-stage: the mean token score over the valid rows.
    valid = [r.score for r in rows if r.valid]
    assert len(valid) >= TOKENS // 2 and 0.0 <= metrics["val/epdms"] <= 1.0
    np.testing.assert_allclose(metrics["val/epdms"], np.mean(valid), rtol=1e-9)
    # The references read from a metric cache give the same val/epdms.
    from eval.metric_cache import build_metric_cache

    cache = build_metric_cache(data["split"], tmp_path / "val_cache", progress=False)
    cached = runner.ScoredSplit.open(data["split"], metric_cache=cache)
    assert cached.metric_cache is not None
    assert (
        validate(planner.experiment, result.state, cached.split, retriever, cached)["val/epdms"]
        == metrics["val/epdms"]
    )
    # In a run with a validation split, metrics.csv holds val/epdms at the eval steps.
    validating = override(config, "eval_every=2")
    train_and_evaluate(
        validating,
        tmp_path,
        split_dir=data["split"],
        bank_dir=data["bank"],
        val_split_dir=data["split"],
        stop_at_step=4,
        progress=False,
    )
    header, *lines = (tmp_path / "metrics.csv").read_text().strip().splitlines()
    columns = header.split(",")
    assert {"loss", "val/ade", "val/epdms"} <= set(columns)
    values = [float(line.split(",")[columns.index("val/epdms")]) for line in lines]
    assert len(values) == 2 and all(0.0 <= v <= 1.0 for v in values)


def test_oracle_route_points_lie_on_the_route(data):
    from train.oracle import route_points

    split = open_split(data["split"])
    batch = build_batch(split, np.arange(TOKENS), route_points=20)
    assert batch.route.shape == (TOKENS, 20, 2) and batch.route.dtype == np.float32
    np.testing.assert_array_equal(batch.route, route_points(split, np.arange(TOKENS), 20))
    graph = split.roadmap().graph
    from roads.geometry import from_frame

    for index in range(TOKENS):
        token = split.token(index)
        lanes = shapely.MultiLineString([graph.centerline(int(j)) for j in token.route_lanes])
        points = from_frame(batch.route[index].astype(np.float64), token.ego_pose)
        # Every point is on the centerline of one of the route's lanes.
        gaps = shapely.distance(shapely.points(points), lanes)
        assert gaps.max() < 1e-3, (index, gaps.max())
        # The first point is ahead of the ego, and consecutive points at most 5 m apart.
        assert batch.route[index, 0, 0] > 0.0
        steps = np.linalg.norm(np.diff(batch.route[index], axis=0), axis=1)
        assert steps.max() <= 5.0 + 1e-3


def test_front_camera_and_bev_labels_of_a_batch(data):
    from scenes.bev import BevConfig, render_bev
    from scenes.camera import make_camera
    from scenes.world import world_raster

    split = open_split(data["split"])
    indices = np.array([3, 0, 3, 9])
    batch = build_batch(split, indices, observation="front_camera", bev=BevConfig())
    assert batch.observation.shape == (4, 64, 128, 3) and batch.bev_target.shape == (4, 32, 32)
    world = world_raster(split.roadmap(), 0.25)
    render = make_camera(world)
    now = int(np.flatnonzero(np.abs(split.agent_times) < 1e-9)[0])
    for row, index in enumerate(indices):
        token = split.token(int(index))
        boxes = token.agent_boxes[now][token.agent_valid[now]]
        lights = token.light_states[now]
        np.testing.assert_array_equal(batch.observation[row], render(token.ego_pose, boxes, lights))
        np.testing.assert_array_equal(
            batch.bev_target[row], render_bev(world, token.ego_pose, boxes, lights, BevConfig())
        )
    # The sensor corruption acts on the camera; the raster path is unchanged.
    mud = build_batch(
        split, indices, observation="front_camera", sensor_corruption="mud_heavy", seed=2
    )
    np.testing.assert_array_equal(
        mud.observation, corruptions.apply(batch.observation, "mud_heavy", 2)
    )
    raster = build_batch(split, indices)
    np.testing.assert_array_equal(raster.observation, split.arrays["observation"][indices])
    assert raster.bev_target is None
    with pytest.raises(ValueError, match="unknown observation"):
        build_batch(split, indices, observation="lidar")


def test_bev_head_step_adds_its_weighted_cross_entropy(data):
    """One train step of the front-camera planner: loss = L1 + bev_weight * CE, with the
    parts logged beside it; a batch without labels is refused."""
    from scenes.bev import BevConfig

    config = load_file(str(ROOT / "train/configs/front_camera.py:tiny"))
    config = override(config, "planner.bev_weight=0.5")
    built = build_experiment(config, jax.devices()[:1])
    split = open_split(data["split"])
    batch = build_batch(split, np.arange(4), observation="front_camera", bev=BevConfig())
    state = built.initial_state()
    _, metrics = built.train_step(state, parallel.shard_batch(batch, built.mesh))
    total = float(metrics["trajectory_loss"]) + 0.5 * float(metrics["bev_loss"])
    np.testing.assert_allclose(float(metrics["loss"]), total, rtol=1e-5)
    assert 0.0 <= float(metrics["bev_accuracy"]) <= 1.0
    assert float(metrics["bev_loss"]) > 0.5  # an untrained head is far from the labels
    with pytest.raises(ValueError, match="BEV head"):
        built.train_step(state, parallel.shard_batch(batch.replace(bev_target=None), built.mesh))
