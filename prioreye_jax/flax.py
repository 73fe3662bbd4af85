"""Flax Linen wrapper: the memory augmentation module inside any Linen planner."""

from __future__ import annotations

import flax.linen as nn
import jax

from prioreye_jax.config import Config
from prioreye_jax.module import Params, apply, initial_state, weight_initializers


class MemoryAugmentation(nn.Module):
    """PriorEye memory augmentation as a Linen module; computes exactly `prioreye_jax.apply`.

    Variables: `params` holds the same tree as `Params.weights` (so
    `{"params": params.weights, "batch_stats": state}` are this module's variables), and
    `batch_stats` holds the BatchNorm running statistics (`state`); it must be mutable
    when `train=True` with the official phi. Attention dropout draws from the `dropout` rng.

    Call: `(S [B, Q, D] or [Q, D], V [.., N, Dm], X [.., N, 2] metres, mask [.., N] bool or
    None, train=bool) -> (S_out like S, aux)`, aux as documented in `prioreye_jax.apply`
    (`[B]`-shaped arrays for batched input).
    """

    config: Config = Config()

    @nn.compact
    def __call__(
        self,
        S: jax.Array,
        V: jax.Array,
        X: jax.Array,
        mask: jax.Array | None = None,
        *,
        train: bool = False,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        weights = {
            name: self.param(name, make) for name, make in weight_initializers(self.config).items()
        }
        stats = {
            name: self.variable("batch_stats", name, lambda value=value: value)
            for name, value in initial_state(self.config).items()
        }
        needs_rng = train and self.config.attention_dropout > 0
        rng = self.make_rng("dropout") if needs_rng else None
        out, new_state, aux = apply(
            Params(self.config, weights),
            {name: variable.value for name, variable in stats.items()},
            S,
            V,
            X,
            mask,
            train=train,
            rng=rng,
        )
        # Like flax.linen.BatchNorm: running statistics do not move during init.
        if train and not self.is_initializing():
            for name, variable in stats.items():
                variable.value = new_state[name]
        return out, aux
