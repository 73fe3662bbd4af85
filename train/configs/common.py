"""Sizes shared by every experiment config: `tiny` (tests), `demo`, `paper`.

- tiny: a few-second run on 2 CPU cores; the shapes only, for tests.
- demo: what `make demo` trains: D=128, `DEMO_STEPS` steps of batch 32, a few minutes per
  model on 2 CPU cores.
- paper: the paper's LTF scale of the state tokens (D=256, 8 heads, K=16), 3 decoder
  layers, batch 64 and 20k steps; hours on a CPU, meant for a GPU or a long run. Train
  every configuration with at least 3 seeds (`--set seed=1`, ...) and report mean and spread.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from scenes.camera import CameraConfig
from train.config import DataConfig, OptimConfig, PlannerConfig, TrainConfig, VocabularyConfig

# Every size cuts the 64 px raster of `python -m scenes generate` into 8x8 patches of 8 px
# (`encoder="patch"`). The conv stack it replaced (three stride-2 stages of
# `encoder_channels`, `encoder="conv"`, still what an old config.json rebuilds) was ~80% of
# a demo train step; see the README's Training section for the measured step times.
_PLANNER = {
    "tiny": PlannerConfig(
        width=32,
        encoder_channels=(8, 16, 32),
        decoder_layers=1,
        decoder_heads=4,
        mlp_ratio=2,
        position_scale=10.0,
        encoder="patch",
    ),
    # x, y in units of 10 m: on the demo's 500 steps this took train ADE at step 100 from
    # 11.5 m to 2.3 m and the baseline's test EPDMS from 49.1 to 62.6 (one seed).
    "demo": PlannerConfig(
        width=128,
        encoder_channels=(32, 64, 128),
        decoder_layers=2,
        position_scale=10.0,
        encoder="patch",
    ),
    "paper": PlannerConfig(
        width=256,
        encoder_channels=(64, 128, 256),
        decoder_layers=3,
        position_scale=10.0,
        encoder="patch",
    ),
}
# Learning curves of the demo baseline and blind planner (1500-step runs, val EPDMS every
# 100 steps on the demo's 160 val tokens) rose until ~700-900 steps and then moved within
# their pass-to-pass noise (5-15 points); 1000 steps of the demo's cosine schedule are
# what its 20-minute budget allows for four models with the patch stem.
DEMO_STEPS = 1000

# The scoring planner (`family="gtrs"`, GTRS-Dense-like): the same width and decoder as
# LTF at each size, a 32 x 32 token grid (1024 BEV tokens + 1 ego token: Q = 1025, the
# module's GTRS-Dense setting), one mixer block (the 32 x 32 grid makes the stem 16x the
# work of LTF's 8 x 8), and a vocabulary of k-means entries (GTRS-Dense: 16,384; the
# demo's 256 keep the targets' V x T scorings to minutes per thousand tokens).
GTRS_TOKEN_GRID = 32
_GTRS = {
    "tiny": (dict(token_grid=GTRS_TOKEN_GRID), VocabularyConfig(size=8, iterations=10)),
    "demo": (dict(token_grid=GTRS_TOKEN_GRID, patch_blocks=1), VocabularyConfig(size=256)),
    "paper": (dict(token_grid=GTRS_TOKEN_GRID, patch_blocks=1), VocabularyConfig(size=4096)),
}
# GTRS-Dense's per-GPU batch (paper Sec. 4.1: 16) at the demo and paper sizes.
_GTRS_BATCH = {"tiny": 4, "demo": 16, "paper": 16}

_MODULE = {
    "tiny": {"num_persistent": 4, "num_heads": 4},
    "demo": {},
    "paper": {},
}
_DATA = {
    "tiny": DataConfig(batch_size=4, prefetch=0),
    "demo": DataConfig(batch_size=32, prefetch=2),
    "paper": DataConfig(batch_size=64, prefetch=4),
}
_OPTIM = {
    "tiny": OptimConfig(learning_rate=1e-3, warmup_steps=2, total_steps=6),
    # The demo's (and `python -m eval.demo`'s) step count; README "Results" has the learning
    # curves it comes from.
    "demo": OptimConfig(learning_rate=5e-4, warmup_steps=50, total_steps=DEMO_STEPS),
    "paper": OptimConfig(learning_rate=1e-4, warmup_steps=500, total_steps=20_000),
}
_SCHEDULE = {
    "tiny": dict(log_every=2, checkpoint_every=3, keep_checkpoints=5, fast_compile=True),
    "demo": dict(log_every=25, checkpoint_every=200, eval_every=100),
    "paper": dict(log_every=100, checkpoint_every=2000, eval_every=2000),
}


def _image_shape(observation: str) -> dict[str, Any]:
    """The front camera's image size (the raster's comes from the split at training)."""
    if observation != "front_camera":
        return {}
    camera = CameraConfig()
    return {"image_shape": (camera.height_px, camera.width_px)}


def experiment(
    name: str,
    size: str,
    *,
    use_priors: bool = True,
    module: Mapping[str, Any] | None = None,
    retrieval: str = "intention",
    observation: str = "camera",
    route_points: int = 0,
    bev_weight: float = 0.0,
    family: str = "ltf",
) -> TrainConfig:
    """The config of experiment `name` at `size`: planner with or without priors, module
    ablation switches (`prioreye_jax.Config` fields), the retrieval strategy, the
    planner's inputs (`observation="none"`: blind; `"front_camera"`: the forward camera;
    `route_points`: the route oracle), the weight of the auxiliary BEV head and the
    planner's family ("ltf", or "gtrs": the scoring planner with its vocabulary)."""
    if size not in _PLANNER:
        raise ValueError(f"unknown size {size!r}; use one of {sorted(_PLANNER)}")
    planner = dataclasses.replace(
        _PLANNER[size],
        use_priors=use_priors,
        observation=observation,
        route_points=route_points,
        bev_weight=bev_weight,
        family=family,
    )
    data = dataclasses.replace(_DATA[size], retrieval=retrieval, **_image_shape(observation))
    vocabulary = None
    if family == "gtrs":
        changes, vocabulary = _GTRS[size]
        planner = dataclasses.replace(planner, **changes)
        data = dataclasses.replace(data, batch_size=_GTRS_BATCH[size])
    return TrainConfig(
        name=name,
        size=size,
        planner=planner,
        module={**_MODULE[size], **(module or {})} if use_priors else {},
        data=data,
        optim=_OPTIM[size],
        vocabulary=vocabulary,
        **_SCHEDULE[size],
    )
