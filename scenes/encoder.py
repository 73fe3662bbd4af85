"""A frozen convolutional image encoder with fixed, versioned **random** weights.

Honest label: these are random features (no training, no pretrained checkpoint). They are
a stand-in for SigLIP2 base (768-d) behind the same `images -> embeddings` interface, so a
user's SigLIP2 or DINOv2 callable slots into `memory_bank.MemoryBank.build` in its place.
Random conv features still separate scenes by layout and colour (what the priors carry
here), and they are identical on every machine: weights come from numpy's PCG64 with a
fixed seed (stable across numpy versions and platforms), the version string names them.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ENCODER_VERSION = "random_conv_v1"
# Seed of the v1 weights; changing it (or the layers) must change ENCODER_VERSION.
_WEIGHT_SEED = 20260401
# (output channels, kernel, stride) of the conv stack; ReLU after each.
_LAYERS = ((32, 5, 2), (64, 3, 2), (128, 3, 2), (192, 3, 2))
# SigLIP2 base patch16-256 embedding width (RETRIEVAL.md).
EMBEDDING_DIM = 768


@dataclasses.dataclass(frozen=True)
class EncoderWeights:
    """Conv kernels HWIO float32 and biases, then a [4 * C_last, dim] projection."""

    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    projection: np.ndarray


def encoder_weights(dim: int = EMBEDDING_DIM) -> EncoderWeights:
    """The fixed v1 weights (He-scaled Gaussians from `_WEIGHT_SEED`)."""
    rng = np.random.default_rng(_WEIGHT_SEED)
    kernels, biases, channels = [], [], 3
    for out, k, _stride in _LAYERS:
        scale = np.sqrt(2.0 / (k * k * channels))
        kernels.append((rng.standard_normal((k, k, channels, out)) * scale).astype(np.float32))
        biases.append((rng.standard_normal(out) * 0.1).astype(np.float32))
        channels = out
    # Pooled features: global mean, global max, and the means of the top and bottom halves
    # (sky/far vs near ground in a forward view).
    projection = rng.standard_normal((4 * channels, dim)) / np.sqrt(4 * channels)
    return EncoderWeights(tuple(kernels), tuple(biases), projection.astype(np.float32))


def _forward(weights: EncoderWeights, images: jax.Array) -> jax.Array:
    x = images.astype(jnp.float32) / jnp.float32(127.5) - jnp.float32(1.0)
    for kernel, bias, (_out, _k, stride) in zip(
        weights.kernels, weights.biases, _LAYERS, strict=True
    ):
        x = jax.lax.conv_general_dilated(
            x,
            jnp.asarray(kernel),
            (stride, stride),
            "SAME",
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        x = jax.nn.relu(x + jnp.asarray(bias).reshape(1, 1, 1, -1))
    half = x.shape[1] // 2
    pooled = jnp.concatenate(
        [
            x.mean(axis=(1, 2)),
            x.max(axis=(1, 2)),
            x[:, : max(half, 1)].mean(axis=(1, 2)),
            x[:, half:].mean(axis=(1, 2)),
        ],
        axis=-1,
    )
    out = pooled @ jnp.asarray(weights.projection)
    return out / jnp.maximum(jnp.linalg.norm(out, axis=-1, keepdims=True), jnp.float32(1e-6))


def make_encoder(*, dim: int = EMBEDDING_DIM, batch_size: int = 64):
    """Encoder for the memory bank: encode(images uint8 [n, H, W, 3]) -> float32 [n, dim],
    L2-normalised. Jitted JAX on CPU (any H, W >= 16; one compile per image shape).
    `encode.name` records the version and dim for the bank's manifest."""
    if dim < 1 or batch_size < 1:
        raise ValueError(f"dim={dim} and batch_size={batch_size} must be >= 1")
    weights = encoder_weights(dim)
    forward = jax.jit(lambda images: _forward(weights, images))

    def encode(images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(
                f"encode needs uint8 images [n, H, W, 3], got {images.dtype} {images.shape}"
            )
        if min(images.shape[1:3]) < 16:
            raise ValueError(f"images must be at least 16x16 pixels, got {images.shape[1:3]}")
        out = np.zeros((len(images), dim), dtype=np.float32)
        for start in range(0, len(images), batch_size):
            chunk = images[start : start + batch_size]
            # Pad the last chunk to a full batch so one compiled shape serves every call.
            padded = np.zeros((batch_size, *chunk.shape[1:]), dtype=np.uint8)
            padded[: len(chunk)] = chunk
            out[start : start + len(chunk)] = np.asarray(forward(padded))[: len(chunk)]
        return out

    encode.name = f"{ENCODER_VERSION}(random features, dim={dim})"
    encode.dim = dim
    return encode


__all__ = ["EMBEDDING_DIM", "ENCODER_VERSION", "encoder_weights", "make_encoder"]
