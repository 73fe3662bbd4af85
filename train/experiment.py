"""What a config turns into: model, optimizer, initial state and the jitted steps.

Built once per (config, devices) and cached, so several runs of one config in a process
(a resumed run, a test) reuse one compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import optax

from train import checkpoint, parallel, retrofit
from train.config import TrainConfig, from_dict, to_dict
from train.planners.gtrs import freeze_vocabulary
from train.state import (
    TrainState,
    build_model,
    compiler_options,
    make_init,
    make_optimizer,
)
from train.step import make_train_step, predict_step


@dataclasses.dataclass(frozen=True, eq=False)
class Experiment:
    """A config made concrete on a device mesh.

    train_step: jitted `(state, batch) -> (state, metrics)` (state replicated, batch split
      over the mesh). predict: jitted `(params, batch_stats, batch) -> (poses, aux)`.
    init: jitted `(params or None) -> TrainState` at step 0.
    """

    config: TrainConfig
    model: Any
    tx: optax.GradientTransformation
    mesh: jax.sharding.Mesh
    train_step: Callable[..., Any]
    predict: Callable[..., Any]
    init: Callable[[Any], TrainState]

    def abstract_state(self) -> TrainState:
        """Shapes, dtypes and (replicated) shardings of this experiment's train state."""
        shapes = jax.eval_shape(self.init, None)
        sharding = parallel.replicated(self.mesh)
        return jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes
        )

    def initial_state(self, params: Any = None) -> TrainState:
        """A fresh state (step 0), replicated over the mesh; `params` replace the initial
        ones when given (retrofit)."""
        return parallel.replicate(self.init(params), self.mesh)


def _optimizer(config: TrainConfig, model: Any) -> optax.GradientTransformation:
    tx = make_optimizer(config.optim)
    if config.retrofit is None and config.planner.family != "gtrs":
        return tx
    # The parameter tree the run starts from (adapters included), for the freeze labels.
    shapes = jax.eval_shape(make_init(config, model, optax.identity()), None)
    if config.retrofit is None:  # the scoring planner's vocabulary stays as it was set
        return freeze_vocabulary(tx, shapes.params)
    return retrofit.retrofit_optimizer(
        tx, shapes.params, train_decoder=config.retrofit.train_decoder
    )


@functools.lru_cache(maxsize=16)
def _build(config_json: str, devices: tuple[jax.Device, ...]) -> Experiment:
    config = from_dict(TrainConfig, json.loads(config_json))
    model = build_model(config)
    tx = _optimizer(config, model)
    mesh = parallel.data_mesh(devices)
    state_sharding = parallel.replicated(mesh)
    batch_sharding = parallel.data_sharding(mesh)
    options = compiler_options(config)
    lora_scale = config.retrofit.lora_scale if config.retrofit is not None else 1.0
    train_step = jax.jit(
        make_train_step(model, tx, lora_scale=lora_scale),
        in_shardings=(state_sharding, batch_sharding),
        out_shardings=(state_sharding, state_sharding),
        compiler_options=options,
    )
    predict = jax.jit(
        functools.partial(predict_step, apply_fn=model.apply, lora_scale=lora_scale),
        compiler_options=options,
    )
    init = jax.jit(make_init(config, model, tx), compiler_options=options)
    return Experiment(config, model, tx, mesh, train_step, predict, init)


def build_experiment(
    config: TrainConfig, devices: tuple[jax.Device, ...] | None = None
) -> Experiment:
    """The (cached) experiment of `config` on `devices` (default all `jax.devices()`)."""
    devices = tuple(jax.devices()) if devices is None else tuple(devices)
    return _build(json.dumps(to_dict(config), sort_keys=True), devices)


def load_state(
    workdir: str | pathlib.Path, *, step: int | None = None, devices: Any = None
) -> tuple[Experiment, TrainState, int]:
    """Restore a run: (experiment, train state, step) of `workdir`'s latest (or `step`)
    checkpoint. ValueError naming the workdir when it holds no config or checkpoint."""
    config = checkpoint.read_config(workdir)
    built = build_experiment(config, devices)
    manager = checkpoint.checkpoint_manager(workdir, create=False)
    try:
        available = manager.all_steps()
        if not available:
            raise ValueError(
                f"{workdir} holds no checkpoint yet (config.json is there: the run has not "
                "reached its first save); train longer or resume it"
            )
        chosen = max(available) if step is None else step
        if chosen not in available:
            raise ValueError(f"{workdir} has no checkpoint of step {step}; have {available}")
        state = checkpoint.restore(manager, built.abstract_state(), chosen)
    finally:
        manager.close()
    return built, state, int(chosen)
