"""Experiment configuration: frozen dataclasses, loaded from `train/configs/*.py` files.

A config file defines `get_config(size: str) -> TrainConfig`; the command line names it as
`path/to/config.py` or `path/to/config.py:size` (big_vision style). The resolved config is
written next to the checkpoints as `config.json`, which is how a trained planner is rebuilt.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from memory_bank.numbers import check_number
from roads.navsim import FUTURE_POSES
from scenes.bev import BevConfig

SIZES = ("tiny", "demo", "paper")


def _check_fields(owner: Any, prefix: str, ranges: Mapping[str, dict]) -> None:
    """`check_number` on each named field: "<prefix>.<field> must be ..." on failure."""
    for name, limits in ranges.items():
        check_number(f"{prefix}{name}", getattr(owner, name), **limits)


_COUNT = {"low": 1, "integer": True}
_STEPS = {"low": 0, "integer": True}
_POSITIVE = {"low": 0.0, "low_open": True}
_FRACTION = {"low": 0.0, "high": 1.0, "high_open": True}


PLANNER_FAMILIES = ("ltf", "gtrs")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The latent-TransFuser-like planner (see `train.planners.ltf`).

    width: token width D. encoder_channels: output channels of the stride-2 conv stages of
    the image encoder; the last stage's map is average-pooled to `token_grid x token_grid`
    tokens. decoder_layers / decoder_heads: the trajectory decoder. num_poses: 8 poses at
    0.5 s steps (NAVSIM, 4 s horizon). use_priors=False is the baseline; with True the
    memory augmentation module (hyper-parameters in `TrainConfig.module`) edits the tokens.
    position_scale: metres per unit of the head's raw x, y output. Targets reach ~40 m while
    the head starts near 0; a scale of ~10 m lets Adam's steps of ~learning-rate size reach
    them in hundreds of steps instead of thousands (1.0: TransFuser's plain regression).
    encoder: "conv" (the stride-2 conv stages of `encoder_channels`; the default, so an old
    run's config.json rebuilds the planner it trained) or "patch" (`token_grid x token_grid`
    patches, one dense layer each, then `patch_blocks` mixer blocks on the token grid;
    `encoder_channels` is then unused).
    observation: "camera" (the raster's tokens) or "none" (the blind baseline: no observation
    tokens, the planner sees the ego status and command only).
    family: "ltf" (`train.planners.ltf`, regresses the poses) or "gtrs" (`train.planners.gtrs`,
    a GTRS-Dense-like planner that scores the entries of a fixed trajectory vocabulary,
    `TrainConfig.vocabulary`; its perception trunk uses the patch stem on `token_grid`).
    route_points: 0, or the oracle's privileged input: that many points of the logged route's
    centerline ahead of the ego, 5 m apart (`train.oracle`), as extra tokens.
    observation="front_camera": the forward perspective camera (`scenes.camera`, rendered
    at batch time by `train.sensors`) instead of the split's top-down raster; its image
    tokens are fused into `token_grid x token_grid` BEV tokens by `fusion_layers` layers of
    learned BEV queries cross-attending to them (latent TransFuser's image-to-BEV fusion).
    bev_weight: weight of the auxiliary BEV semantic-segmentation loss (TransFuser's
    `bev_semantic_weight`, equal to its trajectory weight: 1.0 here against our unit-weight
    trajectory L1); 0 = no BEV head (the default, what an old config.json rebuilds).
    bev_size, bev_range_m: the label grid (`scenes.bev.BevConfig`: bev_size cells over
    bev_range_m ahead and bev_range_m / 2 to each side); bev_size must be a multiple of
    token_grid (each BEV token decodes a square patch of cells).
    """

    width: int = 256
    encoder_channels: tuple[int, ...] = (32, 64, 128, 256)
    token_grid: int = 8
    decoder_layers: int = 3
    decoder_heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    num_poses: int = FUTURE_POSES
    use_priors: bool = True
    position_scale: float = 1.0
    encoder: str = "conv"
    patch_blocks: int = 2
    observation: str = "camera"
    route_points: int = 0
    fusion_layers: int = 1
    bev_weight: float = 0.0
    bev_size: int = 32
    bev_range_m: float = 32.0
    family: str = "ltf"

    def __post_init__(self) -> None:
        if self.family not in PLANNER_FAMILIES:
            raise ValueError(
                f"unknown planner.family {self.family!r}; use one of {PLANNER_FAMILIES}"
            )
        counts = (
            "width",
            "token_grid",
            "decoder_layers",
            "decoder_heads",
            "mlp_ratio",
            "num_poses",
            "fusion_layers",
            "bev_size",
        )
        _check_fields(self, "planner.", {name: _COUNT for name in counts})
        _check_fields(
            self,
            "planner.",
            {
                "dropout": _FRACTION,
                "position_scale": _POSITIVE,
                "bev_weight": {"low": 0.0},
                "bev_range_m": _POSITIVE,
            },
        )
        if self.bev_weight > 0 and self.bev_size % self.token_grid:
            raise ValueError(
                f"planner.bev_size={self.bev_size} must be a multiple of planner.token_grid="
                f"{self.token_grid} (each BEV token decodes a square patch of label cells)"
            )
        if self.bev_weight > 0 and self.observation == "none":
            raise ValueError(
                "planner.bev_weight > 0 needs an observation: the blind planner "
                "(observation='none') has no perception tokens to decode"
            )

    @property
    def bev(self) -> Any:
        """The label grid (`scenes.bev.BevConfig`) of the BEV head, None without one."""
        if self.bev_weight <= 0:
            return None
        return BevConfig(size=self.bev_size, range_m=self.bev_range_m)
        for channels in self.encoder_channels:
            check_number("planner.encoder_channels", channels, **_COUNT)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Input pipeline: retrieval and batching.

    retrieval: "intention" (the paper's method) or "proximity" (Table 5 ablation).
    num_priors: N bins of 5 m (RETRIEVAL.md: N = 20, 100 m look-ahead).
    batch_size: global batch, split evenly over `jax.devices()`.
    prefetch: batches built ahead in a background thread (0 = build in the loop).
    image_shape: (H, W) pixels of the onboard raster; set from the split at training time.
    prior_dim: Dm of the bank's embeddings; set from the bank at training time.
    """

    retrieval: str = "intention"
    num_priors: int = 20
    batch_size: int = 64
    prefetch: int = 2
    image_shape: tuple[int, ...] = (64, 64)
    prior_dim: int = 768

    def __post_init__(self) -> None:
        _check_fields(
            self,
            "data.",
            {"num_priors": _COUNT, "batch_size": _COUNT, "prefetch": _STEPS, "prior_dim": _COUNT},
        )


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warmup then cosine decay to `end_factor * learning_rate`."""

    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    total_steps: int = 2000
    end_factor: float = 0.01
    grad_clip_norm: float = 1.0

    def __post_init__(self) -> None:
        _check_fields(
            self,
            "optim.",
            {
                "learning_rate": _POSITIVE,
                "weight_decay": {"low": 0.0},
                "warmup_steps": _STEPS,
                "total_steps": _COUNT,
                "end_factor": {"low": 0.0, "high": 1.0},
                "grad_clip_norm": _POSITIVE,
            },
        )


@dataclasses.dataclass(frozen=True)
class RetrofitConfig:
    """Retrofit mode: start from a trained baseline, freeze it, train only the module.

    base_workdir: the baseline run's workdir (its latest checkpoint is loaded).
    train_decoder: also train the trajectory decoder (the encoder stays frozen).
    lora_rank: rank of low-rank adapters on the frozen planner's dense and attention
      kernels, trained with the module (`train.lora`); 0: none.
    lora_scale: the adapters' update is scale * A @ B (LoRA's alpha / rank).
    lora_targets: path prefixes of the kernels to adapt ("decoder", "head_", ...); empty:
      every dense and attention kernel outside the memory module.
    """

    base_workdir: str = ""
    train_decoder: bool = False
    lora_rank: int = 0
    lora_scale: float = 1.0
    lora_targets: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.lora_rank, bool) or self.lora_rank < 0:
            raise ValueError(f"retrofit.lora_rank must be an integer >= 0, got {self.lora_rank}")
        if not math.isfinite(self.lora_scale) or self.lora_scale <= 0:
            raise ValueError(
                f"retrofit.lora_scale must be a finite number > 0, got {self.lora_scale}"
            )


@dataclasses.dataclass(frozen=True)
class VocabularyConfig:
    """The fixed trajectory vocabulary of the scoring planner (`planner.family="gtrs"`).

    size: entries V, k-means centres of the training split's human futures in the ego frame
      (GTRS-Dense: 16,384; its smaller variants 4,096). seed / iterations: of the k-means
      (the vocabulary is a pure function of the split, size, seed and iterations; training
      seeds share it, and with it the cached EPDMS targets). sigma: temperature of the
      imitation target softmax(-sum of squared pose differences / sigma) (GTRS: 0.5).
    """

    size: int = 256
    seed: int = 0
    iterations: int = 25
    sigma: float = 0.5

    def __post_init__(self) -> None:
        _check_fields(
            self,
            "vocabulary.",
            {
                "size": {"low": 2, "integer": True},
                "seed": {"integer": True},
                "iterations": _COUNT,
                "sigma": _POSITIVE,
            },
        )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One experiment. `module` holds keyword overrides of `prioreye_jax.Config` (its width
    `dim` follows `planner.width`, its `prior_dim` follows `data.prior_dim`).

    log_every: steps per logged row (metrics averaged over them). checkpoint_every: steps
    between orbax saves (the last step is always saved). eval_every: steps between
    validation passes over `eval_batches` batches of a validation split (0 = never), each
    also scoring the whole split's EPDMS (`val/epdms`, the learning curve).
    fast_compile: compile with XLA's backend optimisation level 0: several times faster
    compiles, slower steps; for tiny runs (tests), where compiling dominates.
    vocabulary: the scoring planner's trajectory vocabulary (`planner.family="gtrs"`);
    None for LTF.
    """

    name: str = "prioreye"
    size: str = "demo"
    seed: int = 0
    planner: PlannerConfig = PlannerConfig()
    module: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    retrofit: RetrofitConfig | None = None
    vocabulary: VocabularyConfig | None = None
    log_every: int = 10
    checkpoint_every: int = 200
    keep_checkpoints: int = 3
    eval_every: int = 0
    eval_batches: int = 4
    fast_compile: bool = False

    def __post_init__(self) -> None:
        _check_fields(
            self,
            "",
            {
                "seed": {"integer": True},
                "log_every": _COUNT,
                "checkpoint_every": _COUNT,
                "keep_checkpoints": _COUNT,
                "eval_every": _STEPS,
                "eval_batches": _COUNT,
            },
        )
        for key, value in self.module.items():
            if isinstance(value, float):  # the module's own Config checks the ranges
                check_number(f"module.{key}", value)
        if (self.planner.family == "gtrs") != (self.vocabulary is not None):
            raise ValueError(
                f"planner.family={self.planner.family!r} with vocabulary="
                f"{self.vocabulary}: the scoring planner (gtrs) needs a vocabulary section "
                "and the LTF planner takes none"
            )


def _from_value(kind: Any, value: Any) -> Any:
    """Rebuild a typed value from its JSON form (tuples come back as lists)."""
    origin = typing.get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        if value is None:
            return None
        inner = [k for k in typing.get_args(kind) if k is not type(None)]
        return _from_value(inner[0], value)
    if dataclasses.is_dataclass(kind):
        return from_dict(kind, value)
    if origin is tuple:
        (item, *_rest) = typing.get_args(kind)
        return tuple(_from_value(item, v) for v in value)
    if origin in (Mapping, dict) or kind in (Mapping, dict):
        return dict(value)
    return value


def from_dict(cls: type, values: Mapping[str, Any]) -> Any:
    """Build dataclass `cls` from a (JSON-decoded) mapping; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown}; known fields: {sorted(names)}")
    return cls(**{k: _from_value(hints[k], v) for k, v in values.items()})


def to_dict(config: TrainConfig) -> dict[str, Any]:
    """Plain-JSON form of a config."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def save_json(config: TrainConfig, path: str | Path) -> None:
    """Write `config` as indented JSON."""
    Path(path).write_text(json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n")


def load_json(path: str | Path) -> TrainConfig:
    """Read a config written by `save_json`."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no config at {path}: is this a training workdir (train/main.py)?")
    return from_dict(TrainConfig, json.loads(path.read_text()))


def load_file(spec: str) -> TrainConfig:
    """Load `path.py` or `path.py:size` and call its `get_config(size)`."""
    path, _, size = spec.partition(":")
    size = size or "demo"
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r} in {spec!r}; use one of {SIZES}")
    file = Path(path)
    if not file.is_file() or file.suffix != ".py":
        raise ValueError(f"config file {path!r} not found; pass e.g. train/configs/prioreye.py")
    spec_obj = importlib.util.spec_from_file_location(f"_train_config_{file.stem}", file)
    module = importlib.util.module_from_spec(spec_obj)
    spec_obj.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{path} defines no get_config(size)")
    config = module.get_config(size)
    if not isinstance(config, TrainConfig):
        raise ValueError(f"{path}: get_config returned {type(config).__name__}, not TrainConfig")
    return config


def override(config: TrainConfig, assignment: str) -> TrainConfig:
    """Apply one `dotted.key=value` override (value parsed as JSON, else kept as text).

    Example: `override(config, "optim.total_steps=100")`.
    """
    key, sep, text = assignment.partition("=")
    if not sep or not key:
        raise ValueError(f"override {assignment!r} is not key=value (e.g. optim.total_steps=100)")
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    values = to_dict(config)
    node = values
    *parents, leaf = key.split(".")
    for part in parents:
        if not isinstance(node.get(part), dict):
            raise ValueError(f"override {key!r}: {part!r} is not a config section")
        node = node[part]
    if leaf not in node and not (parents and parents[-1] == "module"):
        raise ValueError(f"override {key!r}: no field {leaf!r}; known: {sorted(node)}")
    node[leaf] = value
    return from_dict(TrainConfig, values)
