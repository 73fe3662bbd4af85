"""Model, optimizer and train state built from a `TrainConfig`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

import prioreye_jax
from train import lora
from train.config import OptimConfig, TrainConfig
from train.pipeline import EGO_STATUS_DIM, Batch
from train.planners import LatentTransFuser
from train.planners.gtrs import TrajectoryScorer


@flax.struct.dataclass
class TrainState:
    """Everything a run checkpoints, arrays only: step, params, optimizer state, the
    module's BatchNorm statistics, and the base PRNG key data (dropout keys are
    `fold_in(key, step)`, so a resumed run draws the same ones).

    The model and optimizer are not fields: they are rebuilt from the config, so the
    jitted step compiles once per config and an orbax checkpoint holds plain arrays.
    """

    step: jax.Array
    params: Any
    opt_state: Any
    batch_stats: Any
    key: jax.Array


def memory_config(config: TrainConfig) -> Any:
    """The `prioreye_jax.Config` of a config's memory module (None for the baseline).

    Its width D follows `planner.width` and Dm `data.prior_dim`; the rest comes from
    `config.module`.
    """
    if not config.planner.use_priors:
        return None
    fixed = {"dim": config.planner.width, "prior_dim": config.data.prior_dim}
    clash = {k: v for k, v in config.module.items() if k in fixed and v != fixed[k]}
    if clash:
        raise ValueError(
            f"module overrides {clash} contradict the planner width / bank dim {fixed}; set "
            "planner.width or data.prior_dim instead"
        )
    return prioreye_jax.Config(**{**dict(config.module), **fixed})


def build_model(config: TrainConfig) -> Any:
    """The planner module a config describes (`planner.family`: LTF or the scoring one)."""
    if config.planner.family == "gtrs":
        return TrajectoryScorer(config.planner, config.vocabulary, memory=memory_config(config))
    return LatentTransFuser(config.planner, memory=memory_config(config))


def learning_rate_schedule(optim: OptimConfig) -> optax.Schedule:
    """Linear warmup from 0 to `learning_rate`, then cosine decay to `end_factor` of it."""
    if optim.total_steps <= optim.warmup_steps:
        raise ValueError(
            f"optim.total_steps={optim.total_steps} must exceed optim.warmup_steps="
            f"{optim.warmup_steps}"
        )
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=optim.learning_rate,
        warmup_steps=optim.warmup_steps,
        decay_steps=optim.total_steps,
        end_value=optim.learning_rate * optim.end_factor,
    )


def make_optimizer(optim: OptimConfig) -> optax.GradientTransformation:
    """Gradient clipping then AdamW on the schedule (decay skips biases and norm scales)."""

    def decay_mask(params: Any) -> Any:
        return jax.tree.map(lambda p: p.ndim > 1, params)

    return optax.chain(
        optax.clip_by_global_norm(optim.grad_clip_norm),
        optax.adamw(
            learning_rate_schedule(optim), weight_decay=optim.weight_decay, mask=decay_mask
        ),
    )


def example_batch(config: TrainConfig, *, batch_size: int = 1) -> Batch:
    """A zero batch with the shapes the pipeline serves, to initialise parameters."""
    height, width = config.data.image_shape
    embedding_dim = config.data.prior_dim
    n = config.data.num_priors
    priors = {}
    if config.planner.use_priors:
        priors = dict(
            prior_embeddings=jnp.zeros((batch_size, n, embedding_dim), jnp.float32),
            prior_positions=jnp.zeros((batch_size, n, 2), jnp.float32),
            prior_mask=jnp.zeros((batch_size, n), bool),
        )
    route = None
    if config.planner.route_points:
        route = jnp.zeros((batch_size, config.planner.route_points, 2), jnp.float32)
    return Batch(
        route=route,
        observation=jnp.zeros((batch_size, height, width, 3), jnp.uint8),
        ego_status=jnp.zeros((batch_size, EGO_STATUS_DIM), jnp.float32),
        target=jnp.zeros((batch_size, config.planner.num_poses, 3), jnp.float32),
        **priors,
    )


def compiler_options(config: TrainConfig) -> dict[str, Any] | None:
    """XLA options of every program of a run (see `TrainConfig.fast_compile`)."""
    return {"xla_backend_optimization_level": 0} if config.fast_compile else None


def make_init(
    config: TrainConfig, model: Any, tx: optax.GradientTransformation
) -> Callable[[Any], TrainState]:
    """`init(params or None) -> TrainState` at step 0 for `model` and optimizer `tx`, from
    `config.seed`; given params replace the initialised ones (retrofit). The caller jits it
    (op-by-op initialisation compiles every op separately and is far slower)."""
    init_key, dropout_key = jax.random.split(jax.random.PRNGKey(config.seed))
    batch = example_batch(config)
    rank = config.retrofit.lora_rank if config.retrofit is not None else 0

    def init(given: Any) -> TrainState:
        variables = model.init(
            {"params": init_key},
            batch.observation,
            batch.ego_status,
            batch.priors(),
            batch.route,
            train=False,
        )
        fresh = variables["params"]
        if rank:
            fresh = {
                **fresh,
                lora.LORA_KEY: lora.init_adapters(
                    jax.random.fold_in(init_key, 1),
                    fresh,
                    rank=rank,
                    targets=config.retrofit.lora_targets,
                ),
            }
        chosen = fresh if given is None else given
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=chosen,
            opt_state=tx.init(chosen),
            batch_stats=variables.get("batch_stats", {}),
            key=dropout_key,
        )

    return init
