"""orbax checkpoints of a `TrainState` in `<workdir>/checkpoints`, plus the run's config."""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp

from train.config import TrainConfig, load_json, save_json

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"


def checkpoint_manager(
    workdir: str | pathlib.Path, config: TrainConfig | None = None, *, create: bool = True
) -> ocp.CheckpointManager:
    """The run's `CheckpointManager` (keeps `config.keep_checkpoints` steps and removes
    unfinished step directories a killed run left; without a config, for reading, it
    deletes nothing)."""
    directory = pathlib.Path(workdir).absolute() / CHECKPOINT_DIR
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if config is None else config.keep_checkpoints,
        create=create,
        # A save writes `<step>.orbax-checkpoint-tmp-*` and renames it when complete: a
        # run killed mid-write leaves that directory, which a resumed run deletes.
        cleanup_tmp_directories=config is not None,
        # Synchronous saves: a run killed right after a save still has it on disk.
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(directory, options=options)


def save(manager: ocp.CheckpointManager, state: Any) -> None:
    """Save `state` under its own step (no-op if that step is already saved)."""
    step = int(jax.device_get(state.step))
    if step in manager.all_steps():
        return
    manager.save(step, args=ocp.args.StandardSave(state), force=True)
    manager.wait_until_finished()


def restore(manager: ocp.CheckpointManager, abstract_state: Any, step: int | None = None) -> Any:
    """Restore `step` (default the latest) into the structure, shapes and shardings of
    `abstract_state` (e.g. a fresh state, or `jax.eval_shape` of one)."""
    step = manager.latest_step() if step is None else step
    if step is None:
        raise ValueError(f"no checkpoint under {manager.directory}")
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    return manager.restore(step, args=ocp.args.StandardRestore(target))


def write_config(workdir: str | pathlib.Path, config: TrainConfig) -> None:
    """Record the resolved config of a run (how `train.predict` rebuilds the planner)."""
    path = pathlib.Path(workdir)
    path.mkdir(parents=True, exist_ok=True)
    save_json(config, path / CONFIG_FILE)


def read_config(workdir: str | pathlib.Path) -> TrainConfig:
    """The config a run in `workdir` was trained with."""
    path = pathlib.Path(workdir) / CONFIG_FILE
    if not path.is_file():
        raise ValueError(
            f"{workdir} holds no {CONFIG_FILE}: not a training workdir (train it with "
            "python train/main.py --config ... --workdir ...)"
        )
    return load_json(path)
