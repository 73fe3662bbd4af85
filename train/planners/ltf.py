"""A latent-TransFuser-like planner (the paper's LTF baseline), in Flax.

Camera raster -> image encoder -> 8x8 = 64 perception tokens, plus one ego-status token
(velocity, acceleration, command one-hot), width D, learned positional embedding. The image
encoder is a conv stack (`encoder="conv"`) or a patchify stem with small mixer blocks
(`encoder="patch"`, several times cheaper per step). With
`use_priors` the memory augmentation module edits these 65 state tokens (the paper's
integration point for LTF: "BEV features + ego-status"); a transformer decoder then lets a
learned trajectory query attend to them and regresses 8 poses (x, y, heading).
Baseline and +PriorEye differ only by that one module. Two reference planners bound the
baseline: the blind one (`observation="none"`: no observation tokens, ego status and
command only) and the oracle (`route_points > 0`: the logged route's centerline ahead as
extra tokens, privileged map input). `observation="front_camera"` takes the forward
perspective camera and fuses its image tokens into BEV tokens; `bev_weight > 0` adds
TransFuser's auxiliary BEV semantic head on the perception tokens.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from prioreye_jax.flax import MemoryAugmentation
from scenes.bev import BEV_CLASSES
from train.config import PlannerConfig

# TransFuser bounds the heading output with tanh * pi (navsim transfuser_model.py).
_HEADING_SCALE = jnp.pi
OBSERVATIONS = ("camera", "none", "front_camera")
# Route points enter in units of 10 m (they reach 100 m), as the head's positions leave.
_ROUTE_UNIT_M = 10.0


class ImageEncoder(nn.Module):
    """Stride-2 conv stages then average pooling to a `grid x grid` token map.

    images: uint8 [B, H, W, 3] -> tokens float32 [B, grid*grid, width].
    """

    channels: tuple[int, ...]
    grid: int
    width: int

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        x = images.astype(jnp.float32) / 255.0 - 0.5
        for i, ch in enumerate(self.channels):
            # No bias: the normalisation right after would cancel it (its gradient is 0).
            x = nn.Conv(ch, (3, 3), strides=(2, 2), use_bias=False, name=f"down{i}")(x)
            # GroupNorm, not BatchNorm: a frozen baseline (retrofit) then has no batch
            # statistics to keep consistent, and eval equals train-mode normalisation.
            x = nn.GroupNorm(num_groups=min(8, ch), name=f"norm{i}")(x)
            x = nn.relu(x)
            x = nn.Conv(ch, (3, 3), name=f"conv{i}")(x)
            x = nn.relu(x)
        height, width = x.shape[1], x.shape[2]
        if height % self.grid or width % self.grid:
            raise ValueError(
                f"encoder map {height}x{width} (image {images.shape[1]}x{images.shape[2]} after "
                f"{len(self.channels)} stride-2 stages) is not divisible into a "
                f"{self.grid}x{self.grid} token grid; change the image size or encoder_channels"
            )
        # Mean over each window by reshape (flax's avg_pool divides by an int, which strict
        # dtype promotion rejects).
        x = x.reshape(
            x.shape[0], self.grid, height // self.grid, self.grid, width // self.grid, x.shape[-1]
        ).mean(axis=(2, 4))
        x = nn.Dense(self.width, name="to_tokens")(x)
        return x.reshape(x.shape[0], self.grid * self.grid, self.width)


class DepthwiseConv3x3(nn.Module):
    """A 3x3 depthwise convolution with SAME zero padding, as a sum of nine shifted copies
    of the map: the same parameters and result as `nn.Conv(C, (3, 3),
    feature_group_count=C)`, which XLA's CPU backend runs ~20x slower (a grouped
    convolution has no fast path there).

    x: float32 [B, H, W, C] -> [B, H, W, C].
    """

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (3, 3, 1, channels), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        height, width = x.shape[1], x.shape[2]
        padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        taps = kernel[:, :, 0, :][:, :, None, None, None, :]  # [3, 3, 1, 1, 1, C]
        out = jnp.broadcast_to(bias[None, None, None, :], x.shape)
        for dy in range(3):
            for dx in range(3):
                out = out + padded[:, dy : dy + height, dx : dx + width] * taps[dy, dx]
        return out


class PatchEncoder(nn.Module):
    """Patchify stem: the image cut into `grid x grid` patches, each mapped to a token by one
    dense layer, then `blocks` ConvNeXt-like mixer blocks on the token grid (a 3x3
    depthwise conv mixes neighbouring tokens, a per-token MLP mixes channels, both residual).

    images: uint8 [B, H, W, 3] -> tokens float32 [B, grid*grid, width].
    """

    grid: int
    width: int
    blocks: int

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        batch, height, width, channels = images.shape
        if height % self.grid or width % self.grid:
            raise ValueError(
                f"image {height}x{width} is not divisible into a {self.grid}x{self.grid} "
                "token grid of patches; change the image size or token_grid"
            )
        ph, pw = height // self.grid, width // self.grid
        x = images.astype(jnp.float32) / 255.0 - 0.5
        x = x.reshape(batch, self.grid, ph, self.grid, pw, channels)
        x = x.transpose(0, 1, 3, 2, 4, 5).reshape(batch, self.grid, self.grid, ph * pw * channels)
        x = nn.Dense(self.width, name="patch")(x)
        for i in range(self.blocks):
            y = DepthwiseConv3x3(name=f"mix_space{i}")(x)
            y = nn.LayerNorm(name=f"mix_norm{i}")(y)
            y = nn.gelu(nn.Dense(2 * self.width, name=f"mix_in{i}")(y))
            x = x + nn.Dense(self.width, name=f"mix_out{i}")(y)
        x = nn.LayerNorm(name="out_norm")(x)
        return x.reshape(batch, self.grid * self.grid, self.width)


ENCODERS = ("conv", "patch")


def image_encoder(cfg: PlannerConfig) -> nn.Module:
    """The image encoder `cfg.encoder` names (module name "encoder" for both kinds)."""
    if cfg.encoder == "conv":
        return ImageEncoder(cfg.encoder_channels, cfg.token_grid, cfg.width, name="encoder")
    if cfg.encoder == "patch":
        return PatchEncoder(cfg.token_grid, cfg.width, cfg.patch_blocks, name="encoder")
    raise ValueError(f"unknown planner.encoder {cfg.encoder!r}; use one of {ENCODERS}")


class DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer: cross-attention of the queries to the state
    tokens, then an MLP. queries [B, P, D], tokens [B, Q, D] -> [B, P, D].

    No self-attention: the planner has a single (trajectory) query, for which it would be
    a fixed linear map with dead query/key weights (TransFuser's extra agent queries, which
    make it useful there, belong to its detection head, left out here)."""

    heads: int
    mlp_ratio: int
    dropout: float

    @nn.compact
    def __call__(self, queries: jax.Array, tokens: jax.Array, *, train: bool) -> jax.Array:
        width = queries.shape[-1]
        attend = dict(num_heads=self.heads, dropout_rate=self.dropout, deterministic=not train)
        y = nn.LayerNorm(name="norm_cross")(queries)
        queries = queries + nn.MultiHeadDotProductAttention(**attend, name="cross_attn")(y, tokens)
        y = nn.LayerNorm(name="norm_mlp")(queries)
        y = nn.Dense(width * self.mlp_ratio, name="mlp_in")(y)
        y = nn.Dropout(self.dropout, deterministic=not train)(nn.gelu(y))
        return queries + nn.Dense(width, name="mlp_out")(y)


class BevFusion(nn.Module):
    """Image tokens -> BEV tokens: `grid x grid` learned BEV queries (with their positional
    embedding) cross-attend to the image tokens through `layers` decoder layers, latent
    TransFuser's image-to-BEV fusion (a learned latent grid stands in for the LiDAR BEV).
    A top-down raster needs none: its patch tokens are BEV cells already.

    image_tokens float32 [B, T, D] -> BEV tokens float32 [B, grid*grid, D] (row-major,
    row 0 = far, as the BEV labels).
    """

    grid: int
    layers: int
    heads: int
    mlp_ratio: int
    dropout: float

    @nn.compact
    def __call__(self, image_tokens: jax.Array, *, train: bool) -> jax.Array:
        width = image_tokens.shape[-1]
        queries = self.param(
            "bev_queries",
            nn.initializers.normal(0.02),
            (self.grid * self.grid, width),
            jnp.float32,
        )
        queries = jnp.broadcast_to(queries[None], (image_tokens.shape[0], *queries.shape))
        for i in range(self.layers):
            queries = DecoderLayer(self.heads, self.mlp_ratio, self.dropout, name=f"fuse{i}")(
                queries, image_tokens, train=train
            )
        return nn.LayerNorm(name="fuse_norm")(queries)


class BevHead(nn.Module):
    """Auxiliary BEV semantic head (TransFuser's `_bev_semantic_head`, on our token grid):
    each of the `grid x grid` BEV tokens decodes the class logits of its `patch x patch`
    label cells.

    tokens float32 [B, grid*grid, D] -> logits float32 [B, grid*patch, grid*patch, classes].
    """

    grid: int
    patch: int
    classes: int

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        batch, width = tokens.shape[0], tokens.shape[-1]
        y = nn.gelu(nn.Dense(width, name="bev_hidden")(tokens))
        y = nn.Dense(self.patch * self.patch * self.classes, name="bev_out")(y)
        y = y.reshape(batch, self.grid, self.grid, self.patch, self.patch, self.classes)
        size = self.grid * self.patch
        return y.transpose(0, 1, 3, 2, 4, 5).reshape(batch, size, size, self.classes)


def state_tokens(
    planner: nn.Module, tokens: jax.Array, priors: Any, *, train: bool
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The planners' state tokens: `tokens` [B, Q, D] plus a learned positional embedding
    (parameter "position" [Q, D]), then, with `planner.config.use_priors`, edited by the
    memory augmentation module (submodule "memory", `planner.memory` its Config) from
    priors (V [B,N,Dm], X [B,N,2], mask [B,N]). Called inside the planner's compact
    `__call__`. Returns (tokens [B, Q, D], the module's aux or {})."""
    cfg = planner.config
    position = planner.param(
        "position", nn.initializers.normal(0.02), (tokens.shape[1], cfg.width), jnp.float32
    )
    tokens = tokens + position[None]
    if not cfg.use_priors:
        return tokens, {}
    if priors is None or planner.memory is None:
        raise ValueError("this planner uses priors (use_priors=True): pass (V, X, mask)")
    embeddings, positions, mask = priors
    return MemoryAugmentation(planner.memory, name="memory")(
        tokens, embeddings, positions, mask, train=train
    )


class LatentTransFuser(nn.Module):
    """The planner. `memory` is a `prioreye_jax.Config` when `config.use_priors`, else None.

    __call__(observation uint8 [B,H,W,3], ego_status float32 [B,8],
             priors: (V [B,N,Dm], X [B,N,2] metres ego frame, mask [B,N] bool) or None,
             route: float32 [B, route_points, 2] metres ego frame (the oracle) or None,
             train, bev) -> (poses float32 [B, num_poses, 3] (x, y metres, heading rad, ego
                        frame), aux dict: the module's aux when priors are used, plus with
                        `bev=True` "bev_logits" float32 [B, S, S, classes] of the BEV head).
    The BEV head decodes the perception tokens before the memory module edits them.
    """

    config: PlannerConfig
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
        bev: bool = False,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        cfg = self.config
        if cfg.observation not in OBSERVATIONS:
            raise ValueError(
                f"unknown planner.observation {cfg.observation!r}; use one of {OBSERVATIONS}"
            )
        parts = []
        bev_logits = None
        if cfg.observation in ("camera", "front_camera"):
            perception = image_encoder(cfg)(observation)
            if cfg.observation == "front_camera":
                perception = BevFusion(
                    cfg.token_grid,
                    cfg.fusion_layers,
                    cfg.decoder_heads,
                    cfg.mlp_ratio,
                    cfg.dropout,
                    name="fusion",
                )(perception, train=train)
            if cfg.bev_weight > 0:
                # Built whenever the config has it, so train and eval share one tree.
                bev_logits = BevHead(
                    cfg.token_grid,
                    cfg.bev_size // cfg.token_grid,
                    len(BEV_CLASSES),
                    name="bev_head",
                )(perception)
            parts.append(perception)
        status_token = nn.Dense(cfg.width, name="status_encoder")(ego_status.astype(jnp.float32))
        parts.append(status_token[:, None, :])
        if cfg.route_points:
            if route is None or route.shape[1:] != (cfg.route_points, 2):
                got = None if route is None else tuple(route.shape)
                raise ValueError(
                    f"this planner takes the route oracle input [B, {cfg.route_points}, 2] "
                    f"(planner.route_points={cfg.route_points}), got {got}: build the batch "
                    "with route_points"
                )
            y = route.astype(jnp.float32) / jnp.float32(_ROUTE_UNIT_M)
            y = nn.gelu(nn.Dense(cfg.width, name="route_in")(y))
            parts.append(nn.Dense(cfg.width, name="route_out")(y))
        tokens, aux = state_tokens(self, jnp.concatenate(parts, axis=1), priors, train=train)
        if bev:
            if bev_logits is None:
                raise ValueError(
                    "bev=True needs a planner with a BEV head (planner.bev_weight > 0)"
                )
            aux = {**aux, "bev_logits": bev_logits}
        query = self.param("trajectory_query", nn.initializers.normal(0.02), (1, cfg.width))
        queries = jnp.broadcast_to(query[None], (tokens.shape[0], 1, cfg.width))
        for i in range(cfg.decoder_layers):
            queries = DecoderLayer(
                cfg.decoder_heads, cfg.mlp_ratio, cfg.dropout, name=f"decoder{i}"
            )(queries, tokens, train=train)
        queries = nn.LayerNorm(name="decoder_norm")(queries)
        hidden = nn.relu(nn.Dense(cfg.width, name="head_hidden")(queries[:, 0]))
        raw = nn.Dense(cfg.num_poses * 3, name="head_out")(hidden)
        raw = raw.reshape(raw.shape[0], cfg.num_poses, 3)
        heading = jnp.tanh(raw[..., 2:3]) * _HEADING_SCALE
        position = raw[..., :2] * jnp.float32(cfg.position_scale)
        poses = jnp.concatenate([position, heading], axis=-1)
        return poses, aux
