"""Multi-process training on CPU: two local processes (one device each, gloo collectives)
reach the parameters of one process training the same global batches on two devices.
"""

from __future__ import annotations

import csv
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from roads import netgenerate
from scenes.generate import SplitConfig, generate_split
from scenes.observation import ObservationConfig
from scenes.split import open_split
from scenes.street_view import build_bank
from train import distributed
from train.config import load_file
from train.experiment import load_state
from train.pipeline import build_batch, make_retriever, step_indices, training_batches

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = str(ROOT / "train/configs/tiny.py")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 3x3 netgenerate grid, a 16-token split with SUMO traffic, and its memory bank."""
    root = tmp_path_factory.mktemp("distributed_data")
    net = netgenerate(root, "grid", grid_number=3, grid_length=100)
    split_config = SplitConfig(
        split="train",
        seed=0,
        tokens=16,
        window_s=(10.0, 40.0),
        insert_rate_per_s=1.0,
        max_agents=8,
        observation=ObservationConfig(size=64),
    )
    generate_split(net, split_config, root / "split", progress=False)
    build_bank(net, root / "bank", size=32, dim=32, progress=False)
    return {"split": root / "split", "bank": root / "bank"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _command(workdir, data, *extra):
    return [
        sys.executable,
        str(ROOT / "train/main.py"),
        "--config",
        TINY,
        "--workdir",
        str(workdir),
        "--split",
        str(data["split"]),
        "--bank",
        str(data["bank"]),
        "--quiet",
        *extra,
    ]


def test_local_rows_are_contiguous_shares():
    indices = np.arange(10, 18)
    shares = [distributed.local_rows(indices, process_index=p, process_count=4) for p in range(4)]
    np.testing.assert_array_equal(np.concatenate(shares), indices)
    np.testing.assert_array_equal(shares[2], [14, 15])
    with pytest.raises(ValueError, match="does not split evenly over 3 processes"):
        distributed.local_rows(indices, process_index=0, process_count=3)


def test_process_batches_are_shares_of_the_global_batch(data):
    config = load_file(TINY)
    split = open_split(data["split"])
    retriever = make_retriever(config.data, split, data["bank"])
    size = config.data.batch_size
    kwargs = dict(batch_size=size, seed=3, start_step=2, end_step=4)
    whole = list(training_batches(split, retriever, **kwargs))
    parts = [
        list(training_batches(split, retriever, **kwargs, process_index=p, process_count=2))
        for p in range(2)
    ]
    for (step, batch), (s0, b0), (s1, b1) in zip(whole, *parts, strict=True):
        assert step == s0 == s1
        expected = step_indices(len(split.arrays["ego_pose"]), size, seed=3, step=step)
        np.testing.assert_array_equal(batch.target, np.concatenate([b0.target, b1.target]))
        first_half = build_batch(split, expected[: size // 2], None)
        np.testing.assert_array_equal(b0.target, first_half.target)
        np.testing.assert_array_equal(
            batch.prior_embeddings, np.concatenate([b0.prior_embeddings, b1.prior_embeddings])
        )


def test_bad_process_flags_are_one_line(data, tmp_path):
    out = subprocess.run(
        _command(
            tmp_path / "w",
            data,
            "--coordinator",
            "127.0.0.1:1",
            "--num-processes",
            "2",
            "--process-id",
            "2",
        ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == "error: --process-id must be in [0, 1], got 2"
    assert not (tmp_path / "w").exists()


def test_two_processes_match_one_process_on_two_devices(data, tmp_path):
    """Process p builds rows [p B/2, (p+1) B/2) of each global batch; the step is one
    program over a 2-device mesh either way, so the parameters after the run agree to
    float round-off (a sum of two partial gradients is the same in either order)."""
    one_dir, multi_dir = tmp_path / "one", tmp_path / "multi"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    single = subprocess.Popen(
        _command(one_dir, data),
        env=dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    port = _free_port()
    workers = [
        subprocess.Popen(
            _command(multi_dir, data),
            env=dict(
                env,
                PRIOREYE_COORDINATOR=f"127.0.0.1:{port}",
                PRIOREYE_NUM_PROCESSES="2",
                PRIOREYE_PROCESS_ID=str(p),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for p in range(2)
    ]
    outputs = []
    try:
        for process in [single, *workers]:
            outputs.append(process.communicate(timeout=600))
            assert process.returncode == 0, outputs[-1][1][-3000:]
    finally:
        for process in [single, *workers]:
            if process.poll() is None:
                process.kill()
    # Only process 0 reports and logs.
    assert outputs[1][0].strip().endswith(f"step 6 in {multi_dir}")
    assert "step 6" not in outputs[2][0]
    with open(multi_dir / "metrics.csv", newline="") as handle:
        steps = [int(row["step"]) for row in csv.DictReader(handle)]
    assert steps == sorted(set(steps)) and steps[-1] == 6

    _, one, _ = load_state(one_dir, devices=jax.devices()[:1])
    _, multi, _ = load_state(multi_dir, devices=jax.devices()[:1])
    assert int(one.step) == int(multi.step) == 6
    for a, b in zip(
        jax.tree.leaves(jax.device_get(one.params)),
        jax.tree.leaves(jax.device_get(multi.params)),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    for a, b in zip(
        jax.tree.leaves(jax.device_get(one.batch_stats)),
        jax.tree.leaves(jax.device_get(multi.batch_stats)),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
