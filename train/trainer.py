"""The training loop: data, steps, logs, checkpoints and resume, for one config."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from folders import MANIFEST, manifest_sha256, writer_lock
from scenes.camera import CameraConfig
from scenes.split import open_split
from train import checkpoint, distributed, parallel, retrofit
from train.config import TrainConfig
from train.experiment import Experiment, build_experiment, load_state
from train.metrics_log import MetricLog, format_row
from train.pipeline import build_batch, make_retriever, training_batches
from train.planners import vocabulary as vocab_lib
from train.planners import vocabulary_scores
from train.planners.gtrs import VOCABULARY_KEY
from train.state import TrainState
from train.workdir import config_path, has_checkpoints


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What a call of `train_and_evaluate` ends with: the state (on the mesh), its step,
    and the last logged training row (plus validation metrics when evaluated)."""

    state: TrainState
    step: int
    metrics: dict[str, float]


def resolve(config: TrainConfig, split: Any, retriever: Any) -> TrainConfig:
    """Fill the data-dependent fields: image size from the split's raster (or the front
    camera's), Dm from the bank."""
    height, width = split.arrays["observation"].shape[1:3]
    if config.planner.observation == "front_camera":
        height, width = CameraConfig().height_px, CameraConfig().width_px
    data = dataclasses.replace(config.data, image_shape=(int(height), int(width)))
    if retriever is not None:
        data = dataclasses.replace(data, prior_dim=int(retriever.bank.dim))
        if retriever.num_priors != config.data.num_priors:
            raise ValueError(
                f"retriever serves {retriever.num_priors} priors, config expects "
                f"N={config.data.num_priors}"
            )
    return dataclasses.replace(config, data=data)


def _check_workdir(workdir: pathlib.Path, config: TrainConfig) -> None:
    """A workdir belongs to one config: resuming with another one is an error. A config.json
    without any checkpoint (a run stopped before its first save) holds nothing to resume."""
    if not config_path(workdir).is_file() or not has_checkpoints(workdir):
        return
    existing = checkpoint.read_config(workdir)
    if existing != config:
        raise ValueError(
            f"{workdir} holds a run of another config ({existing.name}, size {existing.size}); "
            "use a new --workdir, or the same config to resume"
        )


def _retrofit_params(built: Experiment) -> Any:
    base_dir = built.config.retrofit.base_workdir
    if not base_dir:
        raise ValueError("retrofit needs retrofit.base_workdir: the baseline run's workdir")
    base, base_state, _ = load_state(base_dir, devices=built.mesh.devices.ravel().tolist())
    retrofit.check_compatible(built.config, base.config)
    # The module's initial weights come from a fresh init with this config's seed.
    params = built.initial_state().params
    return retrofit.merge_baseline(params, jax.device_get(base_state.params))


def _vocabulary_and_targets(
    config: TrainConfig,
    workdir: pathlib.Path,
    split_dir: Any,
    split: Any,
    target_cache_dir: Any,
    progress: bool,
    verify: bool,
) -> tuple[np.ndarray, Any]:
    """The scoring planner's vocabulary (read from `<workdir>/vocabulary`, else the k-means
    of the split's human futures, written there) and its EPDMS targets on the split (cached
    under `target_cache_dir`, default the workdir; computed once)."""

    folder = workdir / vocab_lib.FOLDER
    settings = config.vocabulary
    source = {
        "split_manifest_sha256": manifest_sha256(split_dir),
        "size": settings.size,
        "seed": settings.seed,
        "iterations": settings.iterations,
    }
    if (folder / MANIFEST).is_file():
        vocabulary, manifest = vocab_lib.load_vocabulary(folder, verify=verify)
        if manifest.get("source") != source:
            raise ValueError(
                f"{folder} was built from {manifest.get('source')}, this run needs {source}; "
                "use a new --workdir"
            )
    else:
        vocabulary = vocab_lib.build_vocabulary(
            np.asarray(split.arrays["future"]),
            size=settings.size,
            seed=settings.seed,
            iterations=settings.iterations,
        )
        if distributed.is_primary():
            vocab_lib.save_vocabulary(folder, vocabulary, source)
    root = workdir if target_cache_dir is None else pathlib.Path(target_cache_dir)

    def targets() -> Any:
        return vocabulary_scores.load_or_compute(
            split_dir, split, vocabulary, root, progress=progress, verify=verify
        )

    if jax.process_count() == 1:
        return vocabulary, targets()
    # Several processes: process 0 computes (or reads) the cache, the others then read it.
    found = targets() if distributed.is_primary() else None
    multihost_utils.sync_global_devices("vocabulary_targets")
    return vocabulary, found if found is not None else targets()


def with_vocabulary(built: Experiment, vocabulary: np.ndarray) -> TrainState:
    """A fresh state of the scoring planner with its vocabulary set. The optimizer keeps no
    state for the frozen vocabulary, so only the parameter changes."""
    state = built.initial_state()
    expected = tuple(state.params[VOCABULARY_KEY].shape)
    if tuple(vocabulary.shape) != expected:
        raise ValueError(
            f"vocabulary {tuple(vocabulary.shape)} does not fit the planner's {expected}"
        )
    entries = parallel.replicate(np.asarray(vocabulary, np.float32), built.mesh)
    return state.replace(params={**state.params, VOCABULARY_KEY: entries})


def _mean_rows(rows: list[dict[str, Any]]) -> dict[str, float]:
    fetched = jax.device_get(rows)
    return {k: float(np.mean([r[k] for r in fetched])) for k in fetched[0]}


def _predict_global(
    built: Experiment, state: TrainState, split: Any, indices: np.ndarray, retriever: Any
) -> tuple[np.ndarray, np.ndarray]:
    """(predicted poses, targets) of the tokens `indices`, float64. In a multi-process run
    each process predicts its share on its devices and the shares are gathered."""
    inputs = dict(
        route_points=built.config.planner.route_points, observation=built.config.planner.observation
    )
    count = jax.process_count()
    if count == 1:
        batch = build_batch(split, indices, retriever, **inputs)
        predicted, _ = built.predict(state.params, state.batch_stats, batch)
        return (
            np.asarray(jax.device_get(predicted), np.float64),
            np.asarray(batch.target, np.float64),
        )
    local = distributed.local_rows(indices, process_index=jax.process_index(), process_count=count)
    batch = build_batch(split, local, retriever, **inputs)
    predicted, _ = built.predict(
        state.params, state.batch_stats, parallel.shard_batch(batch, built.mesh)
    )
    predicted = multihost_utils.process_allgather(predicted, tiled=True)
    target = build_batch(split, indices, retriever, **inputs).target
    return np.asarray(predicted, np.float64), np.asarray(target, np.float64)


def validate(
    built: Experiment, state: TrainState, split: Any, retriever: Any, scored: Any = None
) -> dict[str, float]:
    """Eval-mode `val/loss` (L1), `val/ade` and `val/fde` (metres) over the first
    `eval_batches` batches of `split` (tokens in order), from the planner's predictions.

    scored: the same split opened for scoring (`eval.runner.ScoredSplit`); then `val/epdms`
    (in [0, 1], as `eval.runner.evaluate` reports it) is added, over every token of it.
    """
    size = built.config.data.batch_size
    count = min(built.config.eval_batches, len(split.arrays["ego_pose"]) // size)
    if count == 0:
        raise ValueError(f"validation split has fewer tokens than one batch of {size}")
    poses, targets = [], []
    for b in range(count):
        predicted, target = _predict_global(
            built, state, split, np.arange(b * size, (b + 1) * size), retriever
        )
        poses.append(predicted)
        targets.append(target)
    poses, targets = np.concatenate(poses), np.concatenate(targets)
    distance = np.linalg.norm(poses[..., :2] - targets[..., :2], axis=-1)
    metrics = {
        "val/loss": float(np.mean(np.abs(poses - targets))),
        "val/ade": float(distance.mean()),
        "val/fde": float(distance[:, -1].mean()),
    }
    if scored is not None:
        # Lazy: only validation EPDMS needs the scorer; importing eval.runner (scipy through
        # eval.scoring) added 18-20 s to train.trainer's 32 s (python -X importtime, load ~15).
        from eval import runner
        from train.predict import Planner

        planner = Planner(
            config=built.config,
            step=int(jax.device_get(state.step)),
            experiment=built,
            params=state.params,
            batch_stats=state.batch_stats,
        )
        summary, _, _ = runner.evaluate(planner, scored, retriever=retriever, batch_size=size)
        metrics["val/epdms"] = float(summary.epdms)
    return metrics


def train_and_evaluate(
    config: TrainConfig,
    workdir: str | os.PathLike,
    *,
    split_dir: str | os.PathLike,
    bank_dir: str | os.PathLike | None = None,
    val_split_dir: str | os.PathLike | None = None,
    stop_at_step: int | None = None,
    progress: bool = True,
    devices: Any = None,
    verify: bool = True,
    target_cache_dir: str | os.PathLike | None = None,
) -> TrainResult:
    """Train `config` on the split in `split_dir` (priors from the bank in `bank_dir`),
    writing config, checkpoints and logs to `workdir`; resumes from its latest checkpoint.

    stop_at_step: end this call at that step without a final save, as an interruption
      would (a later call resumes from the last checkpoint).
    devices: devices of the data-parallel mesh (default all of `jax.devices()`).
    verify: check the split's and the bank's sha256 (cached verdicts; False: sizes only).
    target_cache_dir: where the scoring planner (`planner.family="gtrs"`) caches its
      vocabulary's EPDMS targets on the split (default `workdir`); runs that share a split
      and vocabulary (baseline and +PriorEye, every seed) can share one folder.
    A resumed run must use the split and bank it started with (their manifests' digests are
    kept in the workdir); one process trains in a workdir at a time.
    """
    workdir = pathlib.Path(workdir)
    # Process 0 holds the workdir (the processes of one multi-host run share it).
    with writer_lock(workdir) if distributed.is_primary() else contextlib.nullcontext():
        return _train_locked(
            config,
            workdir,
            split_dir,
            bank_dir,
            val_split_dir,
            stop_at_step,
            progress,
            devices,
            verify,
            target_cache_dir,
        )


def _train_locked(
    config,
    workdir,
    split_dir,
    bank_dir,
    val_split_dir,
    stop_at_step,
    progress,
    devices,
    verify,
    target_cache_dir=None,
) -> TrainResult:
    check = "full" if verify else "size"
    split = open_split(split_dir, verify=check)
    retriever = None
    if config.planner.use_priors:
        if bank_dir is None:
            raise ValueError(
                f"config {config.name!r} uses priors: pass the memory bank (--bank DIR)"
            )
        retriever = make_retriever(config.data, split, bank_dir, verify=verify)
    config = resolve(config, split, retriever)
    # Before the validation split's scorer inputs are built (PDM-Closed on every token).
    _check_workdir(workdir, config)
    val_split = val_retriever = val_scored = None
    resuming = has_checkpoints(workdir)
    checkpoint.check_data(workdir, split_dir, bank_dir, resuming=resuming)
    if config.eval_every and val_split_dir is not None:
        # Lazy: only validation EPDMS needs the scorer; importing eval.runner (scipy through
        # eval.scoring) added 18-20 s to train.trainer's 32 s (python -X importtime, load ~15).
        from eval.runner import ScoredSplit

        # The scorer's inputs (PDM-Closed included) are read from the split's metric cache
        # when a current one sits beside it, else built here once; every validation pass
        # then plans and scores the whole split (val/epdms, the learning curve).
        val_scored = ScoredSplit.open(val_split_dir, progress=progress, verify=verify)
        val_split = val_scored.split
        if retriever is not None:
            val_retriever = make_retriever(config.data, val_split, bank_dir, verify=verify)
    # Every check before the first write: a refused command leaves no config.json behind.
    built = build_experiment(config, devices)
    parallel.check_batch_size(config.data.batch_size, built.mesh)
    distributed.check_mesh_order(built.mesh.devices.ravel().tolist())
    vocabulary = targets = None
    if config.planner.family == "gtrs":  # a split too small for the vocabulary stops here
        vocabulary, targets = _vocabulary_and_targets(
            config, workdir, split_dir, split, target_cache_dir, progress, verify
        )
    primary = distributed.is_primary()
    if primary:
        checkpoint.write_config(workdir, config)
        checkpoint.write_data(workdir, split_dir, bank_dir)
    manager = checkpoint.checkpoint_manager(workdir, config)
    # Process 0 alone writes logs; the others keep the same loop without files.
    log = MetricLog(workdir) if primary else None
    try:
        if manager.latest_step() is not None:
            state = checkpoint.restore(manager, built.abstract_state())
        elif config.retrofit is not None:
            state = built.initial_state(_retrofit_params(built))
        elif vocabulary is not None:
            state = with_vocabulary(built, vocabulary)
        else:
            state = built.initial_state()
        start = int(jax.device_get(state.step))
        if log is not None:
            log.drop_after(start)
        end = config.optim.total_steps
        if stop_at_step is not None:
            end = min(end, stop_at_step)
        last: dict[str, float] = {}
        window: list[dict[str, Any]] = []
        bar = tqdm(
            total=config.optim.total_steps,
            initial=start,
            desc=config.name,
            unit="step",
            disable=not (progress and primary),
            dynamic_ncols=True,
        )
        batches = training_batches(
            split,
            retriever,
            batch_size=config.data.batch_size,
            seed=config.seed,
            start_step=start,
            end_step=end,
            prefetch=config.data.prefetch,
            process_index=jax.process_index(),
            process_count=jax.process_count(),
            route_points=config.planner.route_points,
            observation=config.planner.observation,
            bev=config.planner.bev,
            vocabulary_targets=targets,
        )
        for step, batch in batches:
            state, metrics = built.train_step(state, parallel.shard_batch(batch, built.mesh))
            window.append(metrics)
            done = step + 1
            bar.update(1)
            if done % config.log_every == 0 or done == config.optim.total_steps:
                row = _mean_rows(window)
                window = []
                if val_split is not None and done % config.eval_every == 0:
                    row.update(validate(built, state, val_split, val_retriever, val_scored))
                if log is not None:
                    last = log.write(done, row)
                    (bar.write if progress else print)(format_row(last))
                else:
                    last = row
            if done % config.checkpoint_every == 0 or done == config.optim.total_steps:
                checkpoint.save(manager, state)
        bar.close()
    finally:
        if log is not None:
            log.close()
        manager.close()
    return TrainResult(state=state, step=int(jax.device_get(state.step)), metrics=last)
