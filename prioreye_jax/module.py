"""The PriorEye memory augmentation module as pure JAX functions (MODULE.md).

`init(key, config) -> (params, state)` and
`apply(params, state, S, V, X, mask=None, *, train=False, rng=None) -> (S_out, state, aux)`.
The computation is written for one sample and `vmap`-ed over the batch; BatchNorm
statistics of the official phi are reduced over the named batch axis `BATCH_AXIS`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from prioreye_jax.config import Config

Array = jax.Array
Tree = dict[str, Any]

BATCH_AXIS = "batch"  # vmap axis name over which BatchNorm statistics are reduced
LAYER_NORM_EPS = 1e-5  # MODULE.md step 8 (torch default)
BATCH_NORM_EPS = 1e-5  # MODULE.md step 1 (torch default)
BATCH_NORM_MOMENTUM = 0.1  # MODULE.md step 1: running = 0.9 running + 0.1 batch
COSINE_EPS = 1e-8  # MODULE.md step 7 (torch cosine_similarity default)
GATE_BIAS_INIT = -2.0  # MODULE.md step 7: sigmoid(-2) ~ 0.12, gate starts near closed
SINUSOID_BASE = 10000.0  # MODULE.md step 2

NORMS = ("q_norm", "k_norm", "m_norm", "fusion_norm")
AUX_KEYS = (
    "attention_persistent",
    "attention_context",
    "gate_mean",
    "memory_norm",
    "valid_priors",
)


@dataclasses.dataclass(frozen=True)
class Params:
    """Module weights plus the static `Config` they were built for.

    A pytree: `weights` (nested dict of float32 arrays) are its leaves, `config` is static
    metadata, so `jax.jit(apply)` treats the configuration as a compile-time constant.
    Layout of `weights` (JAX layouts: dense kernels are `[in, out]`):
        persistent                 [K, D]           (if use_persistent)
        phi.conv1.kernel/bias      [Dm, D] / [D]    (official, if phi is used)
        phi.bn1.scale/bias         [D]
        phi.conv3.kernel/bias      [D, 3, D] / [D]  (in, tap, out; tap 0 reads slot n-1)
        phi.bn3.scale/bias         [D]
        phi.linear.kernel/bias     [Dm, D] / [D]    (paper variant)
        attention.query.kernel/bias      [D, D] / [D]
        attention.key_value.kernel/bias  [D, 2D] / [2D]  (columns: k, then v)
        attention.out.kernel/bias        [D, D] / [D]
        gate.hidden.kernel/bias    [2D + n_cues, D/4] / [D/4]
        gate.out.kernel/bias       [D/4, D] / [D]
        q_norm, k_norm, m_norm, fusion_norm: scale/bias [D]   (official)
    """

    config: Config
    weights: Tree

    def __getitem__(self, name: str) -> Any:
        return self.weights[name]


jax.tree_util.register_dataclass(Params, data_fields=["weights"], meta_fields=["config"])


# ----------------------------------------------------------------------------- init


def _random_bits(key: Array, shape: tuple[int, ...]) -> Array:
    """uint32 random bits from XLA's Philox generator, keyed by a `jax.random` key.

    `jax.random` (partitionable threefry) costs ~3 s of XLA CPU compile time per draw, the
    native generator ~0.3 s; the draws here (initial weights, dropout masks) need only be
    deterministic for a given key.
    """
    _, bits = jax.lax.rng_bit_generator(
        _key_words(key), shape, dtype=jnp.uint32, algorithm=jax.lax.RandomAlgorithm.RNG_PHILOX
    )
    return bits


def _key_words(key: Array, stream: int = 0) -> Array:
    """A key (typed, or raw uint32 data) as 4 uint32 words; `stream` gives independent
    sub-keys without a threefry hash."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = key.reshape(-1).astype(jnp.uint32)
    if words.shape[0] < 4:
        words = jnp.concatenate([words, jnp.zeros((4 - words.shape[0],), jnp.uint32)])
    return words[:4] ^ jnp.asarray([0, 0, 0, stream], jnp.uint32)


def _uniform01(key: Array, shape: tuple[int, ...]) -> Array:
    """float32 uniform on [0, 1) from the top 23 random bits."""
    mantissa = (_random_bits(key, shape) >> 9) | np.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0


def _normal(key: Array, shape: tuple[int, ...]) -> Array:
    """float32 standard normal by inverse CDF, sqrt(2) erfinv(u), u uniform on (-1, 1)."""
    lowest = np.float32(-1.0) + np.float32(2.0**-23)
    u = jnp.maximum(2.0 * _uniform01(key, shape) - 1.0, lowest)
    return np.float32(math.sqrt(2.0)) * jax.lax.erf_inv(u)


KEEP_MASK_MAX_BITS = 16  # random bits per dropout draw when 1 - p is no dyadic fraction


def _keep_mask(key: Array, shape: tuple[int, ...], drop: float) -> Array:
    """Dropout keep-mask, bool `shape`, each entry True with probability 1 - `drop`.

    Each draw takes `bits` random bits, the fewest for which (1 - drop) * 2**bits is a
    whole number (one bit at the default drop 0.5, so one word gives 32 draws), at most 16
    (the keep probability is then 1 - drop rounded to a multiple of 2**-16). The words come
    from `jax.random.bits`: XLA:CPU's Philox generator (`_random_bits`) took ~7 ms for the
    [32, 8, 65, 36] mask of a demo train step whatever the word count, threefry 0.3 ms.
    """
    keep = 1.0 - drop
    bits = next(
        (b for b in range(1, KEEP_MASK_MAX_BITS) if (keep * 2**b).is_integer()),
        KEEP_MASK_MAX_BITS,
    )
    threshold = round(keep * 2**bits)
    per_word = 32 // bits
    count = math.prod(shape)
    words = jax.random.bits(key, (-(-count // per_word),), jnp.uint32)
    shifts = jnp.arange(per_word, dtype=jnp.uint32) * np.uint32(bits)
    fields = (words[:, None] >> shifts[None, :]) & np.uint32(2**bits - 1)
    return (fields.reshape(-1)[:count] < np.uint32(threshold)).reshape(shape)


def _uniform_blocks(key: Array, blocks: list[tuple[tuple[int, ...], float]]) -> list[Array]:
    """U(-bound, bound) arrays for `(shape, bound)` blocks from one random draw.

    One draw per weight group keeps the compiled initialiser small (each random op
    costs seconds of XLA compile time on a CPU).
    """
    sizes = [math.prod(shape) for shape, _ in blocks]
    flat = 2.0 * _uniform01(key, (sum(sizes),)) - 1.0
    out, start = [], 0
    for (shape, bound), size in zip(blocks, sizes, strict=True):
        out.append(flat[start : start + size].reshape(shape) * bound)
        start += size
    return out


def _dense_blocks(fan_in: int, fan_out: int, taps: int = 1) -> list[tuple[tuple[int, ...], float]]:
    """torch Linear / Conv1d default init, U(+-1/sqrt(fan_in)) for kernel and bias."""
    bound = 1.0 / math.sqrt(fan_in * taps)
    shape = (fan_in, fan_out) if taps == 1 else (fan_in, taps, fan_out)
    return [(shape, bound), ((fan_out,), bound)]


def _affine(dim: int) -> Tree:
    return {"scale": jnp.ones((dim,), jnp.float32), "bias": jnp.zeros((dim,), jnp.float32)}


def _init_phi(key: Array, config: Config) -> Tree:
    if config.variant == "paper":
        kernel, bias = _uniform_blocks(key, _dense_blocks(config.prior_dim, config.dim))
        return {"linear": {"kernel": kernel, "bias": bias}}
    blocks = _dense_blocks(config.prior_dim, config.dim) + _dense_blocks(
        config.dim, config.dim, taps=3
    )
    kernel1, bias1, kernel3, bias3 = _uniform_blocks(key, blocks)
    return {
        "conv1": {"kernel": kernel1, "bias": bias1},
        "bn1": _affine(config.dim),
        "conv3": {"kernel": kernel3, "bias": bias3},
        "bn3": _affine(config.dim),
    }


def _init_attention(key: Array, config: Config) -> Tree:
    dim = config.dim
    # torch MultiheadAttention: xavier_uniform on the packed [3D, D] weight, zero biases,
    # out_proj with the Linear default.
    xavier = math.sqrt(6.0 / (3 * dim + dim))
    query, key_value, out = _uniform_blocks(
        key,
        [((dim, dim), xavier), ((dim, 2 * dim), xavier), ((dim, dim), 1.0 / math.sqrt(dim))],
    )
    return {
        "query": {"kernel": query, "bias": jnp.zeros((dim,), jnp.float32)},
        "key_value": {"kernel": key_value, "bias": jnp.zeros((2 * dim,), jnp.float32)},
        "out": {"kernel": out, "bias": jnp.zeros((dim,), jnp.float32)},
    }


def _init_gate(key: Array, config: Config) -> Tree:
    blocks = _dense_blocks(config.gate_inputs, config.gate_hidden)
    blocks += _dense_blocks(config.gate_hidden, config.dim)[:1]
    hidden_kernel, hidden_bias, out_kernel = _uniform_blocks(key, blocks)
    return {
        "hidden": {"kernel": hidden_kernel, "bias": hidden_bias},
        "out": {
            "kernel": out_kernel,
            "bias": jnp.full((config.dim,), GATE_BIAS_INIT, jnp.float32),
        },
    }


def _init_persistent(key: Array, config: Config) -> Array:
    return _normal(key, (config.num_persistent, config.dim))


def weight_initializers(config: Config) -> dict[str, Any]:
    """Top-level weight groups and their `key -> subtree` initialisers, in a fixed order.

    Shared by `init` and the Flax wrapper so both build the same tree.
    """
    groups: dict[str, Any] = {}
    if config.use_persistent:
        groups["persistent"] = lambda key: _init_persistent(key, config)
    if config.has_phi:
        groups["phi"] = lambda key: _init_phi(key, config)
    groups["attention"] = lambda key: _init_attention(key, config)
    groups["gate"] = lambda key: _init_gate(key, config)
    if config.variant == "official":
        for name in NORMS:
            groups[name] = lambda key, dim=config.dim: _affine(dim)
    return groups


def initial_state(config: Config) -> Tree:
    """BatchNorm running statistics: `{"phi": {"bn1"|"bn3": {mean, var, count}}}` or `{}`."""
    if not (config.has_phi and config.variant == "official"):
        return {}

    def stats() -> Tree:
        return {
            "mean": jnp.zeros((config.dim,), jnp.float32),
            "var": jnp.ones((config.dim,), jnp.float32),
            "count": jnp.zeros((), jnp.int32),  # torch num_batches_tracked
        }

    return {"phi": {"bn1": stats(), "bn3": stats()}}


def init(key: Array, config: Config) -> tuple[Params, Tree]:
    """Initialise weights as the authors' PyTorch module does (torch default inits,
    persistent tokens N(0, 1), gate output bias -2).

    Args:
        key: a `jax.random` key.
        config: the module configuration.
    Returns:
        (params, state): `Params` (weights + config) and the BatchNorm running statistics.
    """
    if not isinstance(config, Config):
        raise ValueError(f"init expects a prioreye_jax.Config, got {type(config).__name__}")
    return Params(config, _init_weights(key, config)), initial_state(config)


@functools.partial(jax.jit, static_argnames="config")
def _init_weights(key: Array, config: Config) -> Tree:
    # One compiled program instead of dozens of eagerly dispatched random ops.
    groups = weight_initializers(config)
    keys = [_key_words(key, stream) for stream in range(1, len(groups) + 1)]
    return {name: make(k) for (name, make), k in zip(groups.items(), keys, strict=True)}


def param_count(params: Params) -> int:
    """Number of trainable scalars (BatchNorm running statistics excluded)."""
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(params))


# ----------------------------------------------------------------------------- pieces


def sinusoid_2d(anchors: Array, dim: int) -> Array:
    """psi: 2D sinusoidal embedding of raw metres (MODULE.md step 2).

    Args:
        anchors: `[N, 2]` ego-frame (x forward, y left), metres.
        dim: output width D (divisible by 4).
    Returns:
        `[N, D]`: `[pe(x); pe(y)]`, each interleaving sin and cos over D/4 frequencies.
    """
    half = dim // 2
    # Frequencies as a float32 constant, the way the release computes them.
    rate = np.float32(-math.log(SINUSOID_BASE) / half)
    freq = np.exp(np.arange(0, half, 2, dtype=np.float32) * rate)  # [D/4]
    angles = anchors[:, :, None] * jnp.asarray(freq)[None, None, :]  # [N, 2, D/4]
    pe = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1)  # [N, 2, D/4, 2]
    return pe.reshape(anchors.shape[0], dim)


def _row(vector: Array, ndim: int) -> Array:
    """`[D]` -> `[1, ..., 1, D]` of rank `ndim` (explicit broadcasting, no rank promotion)."""
    return vector.reshape((1,) * (ndim - 1) + vector.shape)


def _linear(x: Array, p: Tree) -> Array:
    """`[T, in] @ kernel [in, out] + bias [out]` -> `[T, out]`."""
    return x @ p["kernel"] + p["bias"][None]


def _layer_norm(x: Array, p: Tree) -> Array:
    """LayerNorm over the last axis, eps 1e-5, biased variance (torch semantics)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=-1, keepdims=True)
    scale, bias = _row(p["scale"], x.ndim), _row(p["bias"], x.ndim)
    return centred * jax.lax.rsqrt(var + LAYER_NORM_EPS) * scale + bias


def _batch_norm(
    x: Array, p: Tree, stats: Tree, *, train: bool, axis_name: str | None
) -> tuple[Array, Tree]:
    """BatchNorm1d over slots (and the named batch axis), torch semantics.

    Args:
        x: `[N, D]` one sample's activations.
        p: scale/bias `[D]`; stats: running mean/var `[D]`, count `[]`.
    Returns:
        (normalised `[N, D]`, updated stats; unchanged in eval mode).
    """
    if not train:
        inv = jax.lax.rsqrt(stats["var"] + BATCH_NORM_EPS) * p["scale"]
        return (x - stats["mean"][None]) * inv[None] + p["bias"][None], stats
    samples = x.shape[0]
    mean = jnp.mean(x, axis=0)
    if axis_name is not None:
        mean = jax.lax.pmean(mean, axis_name)
        samples *= jax.lax.psum(1, axis_name)
    centred = x - mean[None]
    var = jnp.mean(centred * centred, axis=0)
    if axis_name is not None:
        var = jax.lax.pmean(var, axis_name)
    unbiased = var * (samples / (samples - 1))
    new_stats = {
        "mean": (1.0 - BATCH_NORM_MOMENTUM) * stats["mean"] + BATCH_NORM_MOMENTUM * mean,
        "var": (1.0 - BATCH_NORM_MOMENTUM) * stats["var"] + BATCH_NORM_MOMENTUM * unbiased,
        "count": stats["count"] + 1,
    }
    inv = jax.lax.rsqrt(var + BATCH_NORM_EPS) * p["scale"]
    return centred * inv[None] + p["bias"][None], new_stats


def _phi(
    priors: Array,
    weights: Tree,
    state: Tree,
    config: Config,
    *,
    train: bool,
    axis_name: str | None,
) -> tuple[Array, Tree]:
    """phi(V): `[N, Dm] -> [N, D]` (official: Conv1d k1, BN, ReLU, Conv1d k3, BN, ReLU)."""
    if config.variant == "paper":
        return _linear(priors, weights["linear"]), state
    stats = state["phi"]
    h = _linear(priors, weights["conv1"])
    h, bn1 = _batch_norm(h, weights["bn1"], stats["bn1"], train=train, axis_name=axis_name)
    h = jax.nn.relu(h)
    # Kernel-3 cross-correlation with zero padding: one matmul gives every tap's product,
    # y[n] = z[n-1, tap 0] + z[n, tap 1] + z[n+1, tap 2] (one fused shift-and-add).
    slots, dim = h.shape[0], config.dim
    z = (h @ weights["conv3"]["kernel"].reshape(dim, 3 * dim)).reshape(slots, 3, dim)
    padded = jnp.pad(z, ((1, 1), (0, 0), (0, 0)))
    h = padded[:slots, 0] + z[:, 1] + padded[2:, 2] + weights["conv3"]["bias"][None]
    h, bn3 = _batch_norm(h, weights["bn3"], stats["bn3"], train=train, axis_name=axis_name)
    return jax.nn.relu(h), {"phi": {"bn1": bn1, "bn3": bn3}}


def usable_priors(priors: Array, anchors: Array, config: Config) -> Array:
    """Slots whose numbers may enter the module at all: every embedding value finite with
    |v| <= config.max_prior_value, and a finite anchor.

    Args:
        priors: `[N, Dm]`; anchors: `[N, 2]` metres.
    Returns:
        `[N]` bool. Other slots are invalid and zeroed before phi whatever
        `zero_invalid_priors` says, so a huge or non-finite value never reaches phi's
        BatchNorm statistics or the attention scores.
    """
    # One max |v| per slot serves this and `valid_priors`' all-zero test (XLA computes it once).
    bounded = _largest_magnitude(priors) <= config.max_prior_value  # False for NaN
    return bounded & jnp.all(jnp.isfinite(anchors), axis=-1)


def _largest_magnitude(priors: Array) -> Array:
    """max |v| over the last axis, `[N, Dm] -> [N]`; NaN if the slot holds a NaN."""
    return jnp.max(jnp.abs(priors), axis=-1)


def valid_priors(priors: Array, anchors: Array, mask: Array | None, config: Config) -> Array:
    """Which context slots are valid (MODULE.md step 5, plus usable values).

    Args:
        priors: `[N, Dm]`; anchors: `[N, 2]` metres; mask: `[N]` bool or None.
    Returns:
        `[N]` bool: caller mask AND embedding not all zeros AND ||x|| <= max_prior_distance
        AND the slot usable (`usable_priors`: finite, |v| <= max_prior_value).
    """
    nonzero = _largest_magnitude(priors) != 0  # True for NaN (then not usable)
    near = jnp.sum(anchors * anchors, axis=-1) <= config.max_prior_distance**2
    valid = usable_priors(priors, anchors, config) & nonzero & near
    return valid if mask is None else valid & mask


def _safe_norm(x: Array) -> Array:
    """||x||_2 over the last axis, keepdims; zero gradient (not NaN) at x = 0."""
    squared = jnp.sum(x * x, axis=-1, keepdims=True)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _project_memory(memory: Array, weights: Tree, config: Config) -> Array:
    """Keys and values of memory rows: `[T, D] -> [T, 2D]` (LN_k first, official variant).

    Rows are independent, so P (shared by every sample) is projected once, outside the
    batch, and only the context rows are projected per sample.
    """
    if config.variant == "official":
        memory = _layer_norm(memory, weights["k_norm"])
    return _linear(memory, weights["attention"]["key_value"])


def _attention(
    queries: Array,
    key_values: Array,
    valid: Array,
    weights: Tree,
    config: Config,
    keep: Array | None,
) -> tuple[Array, Array, Array]:
    """torch `nn.MultiheadAttention(q, M, M)` with key padding and attention dropout.

    Args:
        queries: `[Q, D]` (already layer-normed); key_values: projected memory `[T, 2D]`
            (T = K + N, keys then values); valid: `[T]` bool.
        keep: dropout keep-mask `[H, Q, T]` bool (training), or None for no dropout.
    Returns:
        (attended `[Q, D]`, exactly zero for a query with no valid key;
         attention mass on the persistent slots and on the other slots, `[H, Q]` each,
         before dropout).
    """
    dim, heads, head_dim = config.dim, config.num_heads, config.head_dim
    count, slots = queries.shape[0], key_values.shape[0]
    scale = 1.0 / math.sqrt(head_dim)
    # Invalid keys as an additive -inf (exactly the -inf of a select): no select pass over
    # the scores forward, none in the backward pass.
    padding = jnp.where(valid, 0.0, -jnp.inf).astype(jnp.float32)  # [T]
    keys = key_values[:, :dim].reshape(slots, heads, head_dim)  # [T, H, hd]
    values = key_values[:, dim:].reshape(slots, heads, head_dim)
    folded = count > heads * slots
    if folded:
        # Many queries, few keys (GTRS-Dense: Q = 1025, H x T = 288): fold the query
        # projection into the keys and the output projection into the values, so that
        # both products are single [Q, D] x [D, H*T] / [Q, H*T] x [H*T, D] matmuls in the
        # queries' own layout (no per-head products of width hd, no [H, Q, hd]
        # transposes), for the same multiply-adds.
        query = weights["query"]
        kernel = query["kernel"].reshape(dim, heads, head_dim) * scale
        folded_keys = jnp.einsum("dhe,the->dht", kernel, keys).reshape(dim, heads * slots)
        bias = jnp.einsum("he,the->ht", query["bias"].reshape(heads, head_dim) * scale, keys)
        bias = (bias + padding[None, :]).reshape(heads * slots)
        scores = (queries @ folded_keys + bias[None, :]).reshape(count, heads, slots)
        if keep is not None:
            keep = keep.transpose(1, 0, 2)  # [Q, H, T]
    else:
        # Heads-major layouts so that both products are plain batched matmuls.
        q = _linear(queries, weights["query"]) * scale
        q = q.reshape(count, heads, head_dim).transpose(1, 0, 2)  # [H, Q, hd]
        scores = jnp.matmul(q, keys.transpose(1, 2, 0)) + padding[None, None, :]  # [H, Q, T]
    # Softmax that gives all-zero weights (not NaN) when every key is invalid. The aux
    # masses are read from the sums: no pass writes head-averaged weights.
    top = jax.lax.stop_gradient(jnp.max(scores, axis=-1, keepdims=True))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    expd = jnp.exp(scores - top)
    total = jnp.sum(expd, axis=-1, keepdims=True)
    normaliser = 1.0 / jnp.where(total > 0, total, 1.0)  # [H, Q, 1] (folded: [Q, H, 1])
    mixed, factor = expd, normaliser
    if keep is not None:
        mixed = jnp.where(keep, expd, 0.0)
        factor = normaliser * (1.0 / (1.0 - config.attention_dropout))
    if folded:
        out_kernel = weights["out"]["kernel"].reshape(heads, head_dim, dim)
        folded_values = jnp.einsum("the,hed->htd", values, out_kernel)
        weighted = (mixed * factor).reshape(count, heads * slots)
        out = weighted @ folded_values.reshape(heads * slots, dim) + weights["out"]["bias"][None]
    else:
        # The normalisation scales the [H, Q, hd] product, not the [H, Q, T] weights.
        out = jnp.matmul(mixed, values.transpose(1, 0, 2)) * factor
        out = _linear(out.transpose(1, 0, 2).reshape(count, dim), weights["out"])
    if not config.use_persistent:
        out = jnp.where(jnp.any(valid), out, 0.0)
    # Both masses from one product with 0/1 slot indicators (one pass over the weights, no
    # sliced copies); a context of invalid slots gets exactly zero mass.
    is_persistent = np.arange(slots) < config.memory_slots
    indicators = jnp.asarray(np.stack([is_persistent, ~is_persistent], axis=1), jnp.float32)
    masses = (expd @ indicators) * normaliser  # [H, Q, 2] (folded: [Q, H, 2])
    if folded:
        masses = masses.transpose(1, 0, 2)
    return out, masses[..., 0], masses[..., 1]


def _gate(state_tokens: Array, attended: Array, weights: Tree, config: Config) -> Array:
    """G = sigmoid(W2 gelu(W1 [s; m; d; c] + b1) + b2), `[Q, D]` (MODULE.md step 7).

    W1 is applied block by block (no concatenated `[Q, 2D + 2]` input)."""
    dim = config.dim
    kernel = weights["hidden"]["kernel"]
    pre = state_tokens @ kernel[:dim] + attended @ kernel[dim : 2 * dim]
    row = 2 * dim
    if config.gate_distance:
        distance = _safe_norm(state_tokens - attended) * (1.0 / math.sqrt(dim))
        pre = pre + distance * kernel[row][None]
        row += 1
    if config.gate_cosine:
        # A dot, not sum(s * m): XLA:CPU fuses that multiply-reduce into one YNNPACK call
        # that took ~1.4 ms at Q=1025 (the whole module ~8 ms); the einsum takes 0.07 ms.
        dot = jnp.einsum("qd,qd->q", state_tokens, attended)[:, None]
        s_norm = jnp.maximum(_safe_norm(state_tokens), COSINE_EPS)
        m_norm = jnp.maximum(_safe_norm(attended), COSINE_EPS)
        pre = pre + (dot / (s_norm * m_norm)) * kernel[row][None]
    h = jax.nn.gelu(pre + weights["hidden"]["bias"][None], approximate=False)
    return jax.nn.sigmoid(_linear(h, weights["out"]))


def _forward_one(
    weights: Tree,
    state: Tree,
    tokens: Array,
    priors: Array,
    anchors: Array,
    mask: Array | None,
    keep: Array | None,
    *,
    config: Config,
    train: bool,
    axis_name: str | None,
) -> tuple[Array, Tree, dict[str, Array]]:
    """One sample: S `[Q, D]`, V `[N, Dm]`, X `[N, 2]`, mask `[N]` -> S' `[Q, D]`."""
    official = config.variant == "official"
    valid = valid_priors(priors, anchors, mask, config)
    retained = valid if config.zero_invalid_priors else usable_priors(priors, anchors, config)
    priors = jnp.where(retained[:, None], priors, 0.0)
    anchors = jnp.where(retained[:, None], anchors, 0.0)

    key_values, memory_valid = [], []
    if config.use_persistent:
        key_values.append(_project_memory(weights["persistent"], weights, config))
        memory_valid.append(jnp.ones((config.num_persistent,), bool))
    new_state = state
    if config.use_context:
        context = jnp.zeros((priors.shape[0], config.dim), jnp.float32)
        if config.use_visual:
            visual, new_state = _phi(
                priors, weights["phi"], state, config, train=train, axis_name=axis_name
            )
            context = context + visual
        if config.use_spatial:
            context = context + sinusoid_2d(anchors, config.dim)
        key_values.append(_project_memory(context, weights, config))
        memory_valid.append(valid)

    queries = _layer_norm(tokens, weights["q_norm"]) if official else tokens
    attended, persistent_mass, context_mass = _attention(
        queries,
        jnp.concatenate(key_values, axis=0),
        jnp.concatenate(memory_valid, axis=0),
        weights["attention"],
        config,
        keep,
    )
    if official:
        # The barrier keeps XLA:CPU from fusing LN_m into the output projection's matmul:
        # that fused kernel took longer than the matmul and a separate LayerNorm together
        # (batch 64: ~5% of the module).
        attended = _layer_norm(jax.lax.optimization_barrier(attended), weights["m_norm"])
    gate = _gate(queries, attended, weights["gate"], config)
    contribution = gate * attended
    out = tokens + contribution
    if official:
        out = _layer_norm(out, weights["fusion_norm"])

    aux = {
        "attention_persistent": jnp.mean(persistent_mass),
        "attention_context": jnp.mean(context_mass),
        "gate_mean": jnp.mean(gate),
        "memory_norm": jnp.mean(_safe_norm(contribution)),
        "valid_priors": jnp.sum(valid.astype(jnp.int32)),
    }
    return out, new_state, aux


# ----------------------------------------------------------------------------- apply


def _check_inputs(
    config: Config, tokens: Array, priors: Array, anchors: Array, mask: Array | None
) -> bool:
    """Raise a ValueError naming the shapes if inputs do not fit; return `batched`."""
    shapes = f"S {tuple(tokens.shape)}, V {tuple(priors.shape)}, X {tuple(anchors.shape)}" + (
        "" if mask is None else f", mask {tuple(mask.shape)}"
    )
    if tokens.ndim not in (2, 3):
        raise ValueError(f"S must be [Q, D] or [B, Q, D]; got {shapes}")
    batched = tokens.ndim == 3
    lead = tokens.shape[:1] if batched else ()
    expected = {
        "S": lead + (tokens.shape[-2], config.dim),
        "V": lead + (priors.shape[-2] if priors.ndim >= 2 else -1, config.prior_dim),
        "X": lead + (priors.shape[-2] if priors.ndim >= 2 else -1, 2),
    }
    actual = {"S": tuple(tokens.shape), "V": tuple(priors.shape), "X": tuple(anchors.shape)}
    if mask is not None:
        expected["mask"] = expected["X"][:-1]
        actual["mask"] = tuple(mask.shape)
    for name, shape in expected.items():
        if actual[name] != shape:
            raise ValueError(
                f"{name} has shape {actual[name]}, expected {shape} for config dim={config.dim}, "
                f"prior_dim={config.prior_dim} ({'batched' if batched else 'one sample'}); "
                f"got {shapes}"
            )
    if tokens.shape[-2] < 1:
        raise ValueError(f"S has no state tokens (Q = 0); got {shapes}")
    for name, value in (("S", tokens), ("V", priors), ("X", anchors)):
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got dtype {value.dtype}")
    if mask is not None and mask.dtype != jnp.bool_:
        raise ValueError(f"mask must be bool (True = valid prior), got dtype {mask.dtype}")
    return batched


def apply(
    params: Params,
    state: Tree,
    S: Array,
    V: Array,
    X: Array,
    mask: Array | None = None,
    *,
    train: bool = False,
    rng: Array | None = None,
) -> tuple[Array, Tree, dict[str, Array]]:
    """Run the memory augmentation module.

    Inputs are checked here (a ValueError names the shapes that do not fit); the work runs
    in a program compiled once per (config, shapes, train) and inlined into a caller's
    `jax.jit`. With C only (use_persistent=False) and no valid slot the attended state S~
    is exactly zero.

    Args:
        params: from `init` or `convert.from_torch_state_dict` (carries the Config).
        state: BatchNorm running statistics (from `init`; `{}` when phi has no BatchNorm).
        S: state tokens `[Q, D]` or `[B, Q, D]`.
        V: visual priors `[N, Dm]` / `[B, N, Dm]`; an all-zero row is padding.
        X: prior anchors `[N, 2]` / `[B, N, 2]`, ego frame (x forward, y left), metres.
        mask: `[N]` / `[B, N]` bool, True = valid; AND-ed with the built-in validity
            (non-zero embedding, ||x|| <= max_prior_distance, every value finite and
            |v| <= max_prior_value). Slots holding NaN, Inf or larger values are treated as
            invalid and zeroed before phi, so they never reach the BatchNorm statistics
            (running statistics then equal those of a run with the slot masked); outputs
            stay finite.
        train: BatchNorm batch statistics (over batch and N) and attention dropout.
        rng: `jax.random` key for attention dropout; required when train=True and
            attention_dropout > 0.
    Returns:
        S_out: `[Q, D]` / `[B, Q, D]`, same dtype as S.
        state: updated running statistics in train mode, the input state in eval mode.
        aux: per sample (shape `[]` or `[B]`):
            attention_persistent: attention mass on P (head-averaged, summed over the K
                persistent slots, mean over queries; before dropout).
            attention_context: attention mass on valid context slots (the rest).
            gate_mean: mean of G over queries and channels.
            memory_norm: ||G * m||_2 per query, mean over queries.
            valid_priors: number of valid prior slots (int32).
    """
    if not isinstance(params, Params):
        raise ValueError(
            f"params must be prioreye_jax Params (from init or the converter), got "
            f"{type(params).__name__}"
        )
    config = params.config
    S, V, X = jnp.asarray(S), jnp.asarray(V), jnp.asarray(X)
    mask = None if mask is None else jnp.asarray(mask)
    batched = _check_inputs(config, S, V, X, mask)
    needs_rng = train and config.attention_dropout > 0
    if needs_rng and rng is None:
        raise ValueError(
            f"train=True with attention_dropout={config.attention_dropout} needs rng "
            "(a jax.random key)"
        )
    values_per_channel = (S.shape[0] if batched else 1) * V.shape[-2]
    if train and "phi" in state and values_per_channel < 2:
        raise ValueError(
            "BatchNorm in train mode needs more than one value per channel: got batch "
            f"{S.shape[0] if batched else 1} x N {V.shape[-2]} prior slots"
        )
    expected_state = jax.tree_util.tree_structure(initial_state(config))
    if jax.tree_util.tree_structure(state) != expected_state:
        raise ValueError(
            f"state does not fit this config ({config.variant} variant, phi "
            f"{'with' if 'phi' in initial_state(config) else 'without'} BatchNorm): expected "
            f"{expected_state}, got {jax.tree_util.tree_structure(state)}; pass the state "
            "returned by init or the converter"
        )
    return _apply_compiled(params, state, S, V, X, mask, rng if needs_rng else None, train=train)


@functools.partial(jax.jit, static_argnames="train")
def _apply_compiled(
    params: Params,
    state: Tree,
    S: Array,
    V: Array,
    X: Array,
    mask: Array | None,
    rng: Array | None,
    *,
    train: bool,
) -> tuple[Array, Tree, dict[str, Array]]:
    # Compiled once per (config, shapes, train): a call from eager code costs one XLA
    # compile instead of one per primitive; under an outer jit it is simply inlined.
    config = params.config
    batched = S.ndim == 3
    dtype = S.dtype
    S, V, X = S.astype(jnp.float32), V.astype(jnp.float32), X.astype(jnp.float32)
    weights = params.weights
    keep = None
    if rng is not None:
        # One draw for the whole batch: [B?, H, Q, T] keep-mask of the attention weights.
        slots = config.memory_slots + (V.shape[-2] if config.use_context else 0)
        shape = S.shape[:-1][:-1] + (config.num_heads, S.shape[-2], slots)
        keep = _keep_mask(rng, shape, config.attention_dropout)
    if not batched:
        out, state, aux = _forward_one(
            weights, state, S, V, X, mask, keep, config=config, train=train, axis_name=None
        )
        return out.astype(dtype), state, aux

    def one(tokens, priors, anchors, sample_mask, sample_keep):
        return _forward_one(
            weights,
            state,
            tokens,
            priors,
            anchors,
            sample_mask,
            sample_keep,
            config=config,
            train=train,
            axis_name=BATCH_AXIS,
        )

    out, state, aux = jax.vmap(
        one,
        in_axes=(0, 0, 0, None if mask is None else 0, None if keep is None else 0),
        out_axes=(0, None, 0),
        axis_name=BATCH_AXIS,
    )(S, V, X, mask, keep)
    return out.astype(dtype), state, aux
