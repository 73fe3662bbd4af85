"""A GTRS-Dense-like scoring planner, in Flax: score every entry of a fixed trajectory
vocabulary, drive the best.

Perception trunk: the patch stem of `train.planners.ltf` on a `token_grid x token_grid`
grid (32 x 32 = 1024 BEV tokens at every size, 2x2-pixel patches of the 64 px raster) plus
one ego-status token, width D, learned positional embedding. These Q = 1025 state tokens
are what the memory augmentation module edits with `use_priors` (the paper's integration
point for GTRS-Dense: "image features + ego-status"; MODULE.md: Q = 1025), exactly as for
LTF. Scoring head (GTRS's `HydraTrajHead`): each vocabulary entry's 8 poses are embedded by
an MLP into one query; transformer decoder layers let the V queries attend to the state
tokens; the ego-status encoding is added; one small MLP per output gives the imitation
logit and one logit per EPDMS sub-score (`vocabulary_scores.METRICS`). Unlike GTRS, the
queries do not attend to each other (V x V self-attention; at V = 4096 it would dominate
the step). The vocabulary itself is a parameter (as GTRS's `nn.Parameter`) that the
optimizer leaves frozen and the model reads through `stop_gradient`; it is set from the
k-means of the training split before the first step (`train.trainer`).

Inference: the entry with the best weighted log-score (`inference_scores`, GTRS's weights).
Training (`scoring_loss`): cross-entropy of the imitation logits against
softmax(-||entry - human||^2 / sigma) and a weighted binary cross-entropy per sub-score
against the cached EPDMS targets (GTRS's loss and weights).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax.core import unfreeze

from train.config import PlannerConfig, VocabularyConfig
from train.planners.ltf import DecoderLayer, PatchEncoder, state_tokens
from train.planners.vocabulary_scores import METRICS

# Parameter name of the frozen vocabulary [V, P, 3] (x, y metres, heading rad, ego frame).
VOCABULARY_KEY = "vocabulary"
IMITATION = "imi"
OUTPUTS = (IMITATION, *METRICS)

# GTRS-Dense inference weights (NVlabs/GTRS, navsim/agents/gtrs_dense/hydra_model.py,
# HydraTrajHead.forward): score = 0.03 log softmax(imi) + 0.1 log s(TLC) + 0.1 log s(NC)
# + 0.9 log s(DAC) + 0.2 log s(DDC) + 6.0 log(7 s(TTC) + 7 s(EP) + 3 s(LK)), s = sigmoid.
# GTRS has no HC term at inference.
INFERENCE_LOG_WEIGHTS = {IMITATION: 0.03, "tlc": 0.1, "nc": 0.1, "dac": 0.9, "ddc": 0.2}
INFERENCE_SUM_WEIGHT = 6.0
INFERENCE_SUM_TERMS = {"ttc": 7.0, "ep": 7.0, "lk": 3.0}
# GTRS-Dense training weights (gtrs_agent.py, GTRSAgent.__init__, trajectory_pdm_weight;
# imitation: trajectory_imi_weight = 1.0). HC's 1.0 is in GTRS's table without a head; here
# it is learned with that weight.
LOSS_WEIGHTS = {
    IMITATION: 1.0,
    "nc": 3.0,
    "dac": 3.0,
    "ttc": 4.0,
    "ep": 2.0,
    "ddc": 1.0,
    "lk": 2.0,
    "tlc": 3.0,
    "hc": 1.0,
}
# NC and DDC take 0.5 for a lesser violation; GTRS trains them as 0/1 with 0.5 -> 0
# (three_to_two_classes).
BINARISED = ("nc", "ddc")
# Metres per unit of an entry's x, y at the head's input (as LTF's position_scale).
_ENTRY_UNIT_M = 10.0


class TrajectoryScorer(nn.Module):
    """The planner. `memory` is a `prioreye_jax.Config` when `config.use_priors`, else None.

    __call__(observation uint8 [B,H,W,3], ego_status float32 [B,8],
             priors (V [B,N,Dm], X [B,N,2], mask [B,N]) or None, route (unused, None),
             train, return_logits=False)
      -> (poses float32 [B, P, 3] of the best-scoring entry, aux dict)
         and, with return_logits, also logits: name -> float32 [B, V] for `OUTPUTS`.
    aux: the module's aux with priors (empty without).
    """

    config: PlannerConfig
    vocabulary: VocabularyConfig
    memory: Any = None

    @nn.compact
    def __call__(
        self,
        observation: jax.Array,
        ego_status: jax.Array,
        priors: tuple[jax.Array, jax.Array, jax.Array] | None = None,
        route: jax.Array | None = None,
        *,
        train: bool = False,
        return_logits: bool = False,
        bev: bool = False,
    ) -> Any:
        cfg = self.config
        if route is not None:
            raise ValueError("the scoring planner takes no route input (planner.route_points=0)")
        if bev:
            raise ValueError("the scoring planner has no BEV head (planner.bev_weight=0)")
        tokens = PatchEncoder(cfg.token_grid, cfg.width, cfg.patch_blocks, name="encoder")(
            observation
        )
        status = nn.Dense(cfg.width, name="status_encoder")(ego_status.astype(jnp.float32))
        tokens = jnp.concatenate([tokens, status[:, None, :]], axis=1)
        tokens, aux = state_tokens(self, tokens, priors, train=train)
        entries = jax.lax.stop_gradient(
            self.param(
                VOCABULARY_KEY,
                nn.initializers.zeros,
                (self.vocabulary.size, cfg.num_poses, 3),
                jnp.float32,
            )
        )
        scale = jnp.array([_ENTRY_UNIT_M, _ENTRY_UNIT_M, 1.0], jnp.float32)
        flat = (entries / scale[None, None, :]).reshape(self.vocabulary.size, cfg.num_poses * 3)
        hidden = nn.relu(nn.Dense(cfg.width, name="head_entry_in")(flat))
        embedded = nn.Dense(cfg.width, name="head_entry_out")(hidden)
        queries = jnp.broadcast_to(embedded[None], (tokens.shape[0], *embedded.shape))
        for i in range(cfg.decoder_layers):
            queries = DecoderLayer(
                cfg.decoder_heads, cfg.mlp_ratio, cfg.dropout, name=f"decoder{i}"
            )(queries, tokens, train=train)
        queries = nn.LayerNorm(name="decoder_norm")(queries) + status[:, None, :]
        logits = {}
        for name in OUTPUTS:
            y = nn.relu(nn.Dense(cfg.width, name=f"head_{name}_hidden")(queries))
            logits[name] = nn.Dense(1, name=f"head_{name}_out")(y)[..., 0]
        best = jnp.argmax(inference_scores(logits), axis=-1)
        poses = entries[best]
        if return_logits:
            return poses, aux, logits
        return poses, aux


def inference_scores(logits: dict[str, jax.Array]) -> jax.Array:
    """GTRS-Dense's weighted log-score of every entry, float32 [B, V] (higher is better)."""
    sigmoid = {name: jax.nn.sigmoid(value) for name, value in logits.items()}
    score = jnp.float32(INFERENCE_LOG_WEIGHTS[IMITATION]) * jax.nn.log_softmax(
        logits[IMITATION], axis=-1
    )
    for name, weight in INFERENCE_LOG_WEIGHTS.items():
        if name != IMITATION:
            score = score + jnp.float32(weight) * jnp.log(sigmoid[name])
    mixed = sum(jnp.float32(w) * sigmoid[name] for name, w in INFERENCE_SUM_TERMS.items())
    return score + jnp.float32(INFERENCE_SUM_WEIGHT) * jnp.log(mixed)


def imitation_target(entries: jax.Array, human: jax.Array, sigma: float) -> jax.Array:
    """GTRS's imitation target: softmax over entries of -sum_(poses, x y heading)
    (entry - human)^2 / sigma. entries [V, P, 3], human [B, P, 3] -> float32 [B, V]."""
    distance = jnp.sum((entries[None] - human[:, None]) ** 2, axis=(-2, -1))
    return jax.nn.softmax(-distance / jnp.float32(sigma), axis=-1)


def scoring_loss(
    logits: dict[str, jax.Array],
    entries: jax.Array,
    human: jax.Array,
    scores: jax.Array,
    valid: jax.Array,
    *,
    sigma: float,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The weighted sum of GTRS's losses and each weighted term.

    logits: name -> [B, V] (`OUTPUTS`). entries [V, P, 3]; human [B, P, 3] the logged
    future; scores [B, V, M] the cached sub-scores (`METRICS` order); valid [B] bool, tokens
    whose scores exist (the others add only the imitation term).
    """
    target = imitation_target(entries, human, sigma)
    terms = {IMITATION: -jnp.mean(jnp.sum(target * jax.nn.log_softmax(logits[IMITATION]), -1))}
    weight = valid.astype(jnp.float32)[:, None]
    count = jnp.maximum(jnp.sum(weight) * jnp.float32(scores.shape[1]), jnp.float32(1.0))
    for m, name in enumerate(METRICS):
        label = scores[..., m]
        if name in BINARISED:
            label = jnp.where(label == jnp.float32(0.5), jnp.float32(0.0), label)
        x = logits[name]
        # Binary cross-entropy with logits, the stable form max(x, 0) - x y + log(1 + e^-|x|).
        bce = jnp.maximum(x, 0.0) - x * label + jnp.log1p(jnp.exp(-jnp.abs(x)))
        terms[name] = jnp.sum(bce * weight) / count
    weighted = {name: jnp.float32(LOSS_WEIGHTS[name]) * value for name, value in terms.items()}
    return sum(weighted.values()), weighted


def freeze_vocabulary(base: Any, params: Any) -> Any:
    """The optax transformation `base` on every parameter but the vocabulary, which gets
    zero updates (and so no weight decay either): it stays the k-means entries it was set
    to."""

    labels = {
        name: jax.tree.map(lambda _, n=name: "freeze" if n == VOCABULARY_KEY else "train", sub)
        for name, sub in unfreeze(params).items()
    }
    return optax.multi_transform({"train": base, "freeze": optax.set_to_zero()}, labels)
