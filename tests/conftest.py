"""Strict JAX settings for the whole suite: no silent dtype or rank promotion."""

import os

import jax
import pytest

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(autouse=True, scope="session")
def _verdict_cache(tmp_path_factory):
    """Cached sha256 verdicts of the suite's files go to a temporary folder, not ~/.cache."""
    os.environ["PRIOREYE_CACHE"] = str(tmp_path_factory.mktemp("verdicts"))


def grid_training_data(root, *, tokens: int, prior_dim: int) -> dict:
    """A 3x3 netgenerate grid under `root`, a `tokens`-token train split with SUMO traffic
    and its memory bank of `prior_dim`-d embeddings: {"split", "bank", "root"}."""
    from roads import netgenerate
    from scenes.generate import SplitConfig, generate_split
    from scenes.observation import ObservationConfig
    from scenes.street_view import build_bank

    net = netgenerate(root, "grid", grid_number=3, grid_length=100)
    split_config = SplitConfig(
        split="train",
        seed=0,
        tokens=tokens,
        window_s=(10.0, 40.0),
        insert_rate_per_s=1.0,
        max_agents=8,
        observation=ObservationConfig(size=64),
    )
    generate_split(net, split_config, root / "split", progress=False)
    build_bank(net, root / "bank", size=32, dim=prior_dim, progress=False)
    return {"split": root / "split", "bank": root / "bank", "root": root}
