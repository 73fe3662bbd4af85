"""Pure train and predict steps: `(state, batch) -> (state, metrics)`; the caller jits."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from train import lora
from train.pipeline import Batch
from train.planners.gtrs import VOCABULARY_KEY, TrajectoryScorer, scoring_loss
from train.state import TrainState


def trajectory_loss(poses: jax.Array, target: jax.Array) -> jax.Array:
    """Mean L1 over poses and (x, y, heading), TransFuser's trajectory loss.

    poses, target: float32 [B, P, 3] -> scalar.
    """
    return jnp.mean(jnp.abs(poses - target))


def bev_loss(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Mean softmax cross-entropy over cells of the BEV head (TransFuser's BEV semantic
    loss). logits: float32 [B, S, S, C]; labels: integer [B, S, S] class indices -> scalar."""
    log_p = jax.nn.log_softmax(logits, axis=-1)
    picked = jnp.take_along_axis(log_p, labels.astype(jnp.int32)[..., None], axis=-1)
    return -jnp.mean(picked)


def displacement_errors(poses: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
    """ADE and FDE in metres (mean over the batch). poses, target: [B, P, 3]."""
    distance = jnp.linalg.norm(poses[..., :2] - target[..., :2], axis=-1)
    return {"ade": jnp.mean(distance), "fde": jnp.mean(distance[:, -1])}


def _variables(params: Any, batch_stats: Any, lora_scale: float) -> dict[str, Any]:
    # Low-rank adapters (retrofit) are folded into their kernels; a no-op without them.
    variables = {"params": lora.materialize(params, scale=lora_scale)}
    if batch_stats:
        variables["batch_stats"] = batch_stats
    return variables


def summarise_aux(aux: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Batch means of the module's per-sample aux values (attention masses, gate, ...)."""
    return {
        f"memory/{name}": jnp.mean(value.astype(jnp.float32))
        for name, value in aux.items()
        if hasattr(value, "dtype") and jnp.issubdtype(value.dtype, jnp.number)
    }


TrainStep = Callable[[TrainState, Batch], tuple[TrainState, dict[str, jax.Array]]]


def make_train_step(
    model: Any, tx: optax.GradientTransformation, *, lora_scale: float = 1.0
) -> TrainStep:
    """The pure step `(state, batch) -> (state, metrics)` of `model` under optimizer `tx`.

    The caller jits it (and shards its inputs); metrics are scalars: loss, grad_norm,
    ade, fde (metres) and batch means of the module's aux; for the scoring planner
    (`train.planners.gtrs`) also each weighted term of its loss (`loss/<name>`), with
    ADE / FDE those of the entry it picks. lora_scale: of the retrofit's low-rank adapters,
    when the params hold any (`train.lora`).
    """
    bev_weight = float(getattr(getattr(model, "config", None), "bev_weight", 0.0))
    sigma = model.vocabulary.sigma if isinstance(model, TrajectoryScorer) else None
    return functools.partial(
        train_step,
        apply_fn=model.apply,
        tx=tx,
        lora_scale=lora_scale,
        bev_weight=bev_weight,
        imitation_sigma=sigma,
    )


def train_step(
    state: TrainState,
    batch: Batch,
    *,
    apply_fn: Any,
    tx: optax.GradientTransformation,
    lora_scale: float = 1.0,
    bev_weight: float = 0.0,
    imitation_sigma: float | None = None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimisation step on `batch`; returns the new state and scalar metrics. With
    `bev_weight > 0` the loss adds that times the BEV head's cross-entropy against
    `batch.bev_target` (`loss` is then the sum; `trajectory_loss` the L1 alone, `bev_loss`
    and the head's cell accuracy `bev_accuracy` beside it).

    imitation_sigma: None for a planner that regresses poses (TransFuser's L1); set for the
    scoring planner, whose loss is `train.planners.gtrs.scoring_loss` with that sigma.
    """
    if bev_weight > 0 and batch.bev_target is None:
        raise ValueError(
            "this planner trains a BEV head (planner.bev_weight > 0): build the "
            "batch with bev=config.planner.bev"
        )
    dropout_key = jax.random.fold_in(state.key, state.step)

    def loss_fn(params: Any) -> tuple[jax.Array, Any]:
        outputs, updates = apply_fn(
            _variables(params, state.batch_stats, lora_scale),
            batch.observation,
            batch.ego_status,
            batch.priors(),
            batch.route,
            train=True,
            bev=bev_weight > 0,
            rngs={"dropout": dropout_key},
            mutable=["batch_stats"],
            **({} if imitation_sigma is None else {"return_logits": True}),
        )
        if imitation_sigma is None:
            poses, aux = outputs
            loss = trajectory_loss(poses, batch.target)
            extra = {}
            if bev_weight > 0:
                logits = aux.pop("bev_logits")
                extra["bev_loss"] = bev_loss(logits, batch.bev_target)
                extra["bev_accuracy"] = jnp.mean(
                    (jnp.argmax(logits, axis=-1) == batch.bev_target.astype(jnp.int32)).astype(
                        jnp.float32
                    )
                )
                extra["trajectory_loss"] = loss
                loss = loss + jnp.float32(bev_weight) * extra["bev_loss"]
            return loss, (poses, aux, updates, extra)
        poses, aux, logits = outputs
        loss, terms = scoring_loss(
            logits,
            jax.lax.stop_gradient(params[VOCABULARY_KEY]),
            batch.target,
            batch.vocabulary_scores,
            batch.vocabulary_valid,
            sigma=imitation_sigma,
        )
        return loss, (poses, aux, updates, {f"loss/{k}": v for k, v in terms.items()})

    (loss, (poses, aux, updates, extra)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params
    )
    # optax's Adam bias correction raises a Python float to an int32 count, which strict
    # dtype promotion rejects; our own math above stays strict.
    with jax.numpy_dtype_promotion("standard"):
        param_updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, param_updates)
    new_state = state.replace(
        step=state.step + 1,
        params=params,
        opt_state=opt_state,
        batch_stats=updates.get("batch_stats", state.batch_stats),
    )
    metrics = {
        "loss": loss,
        "grad_norm": optax.tree.norm(grads),
        **displacement_errors(poses, batch.target),
        **summarise_aux(aux),
        **extra,
    }
    return new_state, metrics


def predict_step(
    params: Any, batch_stats: Any, batch: Batch, *, apply_fn: Any, lora_scale: float = 1.0
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eval-mode planning: poses float32 [B, P, 3] and the module's aux (per sample)."""
    return apply_fn(
        _variables(params, batch_stats, lora_scale),
        batch.observation,
        batch.ego_status,
        batch.priors(),
        batch.route,
        train=False,
    )
