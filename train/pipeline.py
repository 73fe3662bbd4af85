"""Input pipeline: fixed-shape batches from a dataset split and a memory-bank retriever.

Features (observation, ego status, priors) are computed without the ground truth; the
target (the logged future) is read beside them, never passed to the retriever. Priors are
retrieved on the fly by the numpy retriever, so every batch has the same shapes and the
jitted step never retraces. Optional prior / sensor corruptions serve the robustness
evaluation; they take a seed and are reproducible.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator
from typing import Any

import flax.struct
import numpy as np

from memory_bank import CORRUPTIONS, MemoryBank, Retriever, corrupt_priors
from scenes import corruptions
from train.config import DataConfig
from train.distributed import local_rows
from train.oracle import route_points as oracle_route
from train.sensors import bev_labels, camera_images

# NAVSIM ego status layout (SCENES.md): vx, vy, ax, ay, command one-hot (4).
EGO_STATUS_DIM = 8

RETRIEVAL_STRATEGIES = ("intention", "proximity")


@flax.struct.dataclass
class Batch:
    """One fixed-shape batch (a frozen pytree; numpy on the host, jax arrays on devices).

    observation: uint8 [B, H, W, 3] onboard raster. ego_status: float32 [B, 8].
    target: float32 [B, 8, 3] future poses (x, y metres, heading rad) in the ego frame.
    prior_embeddings: float32 [B, N, Dm]; prior_positions: float32 [B, N, 2] metres, ego
    frame; prior_mask: bool [B, N] (True = valid). The three prior fields are None for
    a planner without priors. route: float32 [B, R, 2] metres, ego frame, the oracle's
    privileged route points (`train.oracle`), None for every other planner.
    bev_target: uint8 [B, S, S] BEV semantic labels (`scenes.bev.BEV_CLASSES`) of the
    auxiliary perception head, training batches of planners with one only; else None.
    vocabulary_scores: float32 [B, V, M] the cached EPDMS sub-scores of every vocabulary
    entry on each token and vocabulary_valid: bool [B] whether the token has them
    (`train.planners.vocabulary_scores`); training batches of the scoring planner only.
    """

    observation: Any
    ego_status: Any
    target: Any
    prior_embeddings: Any = None
    prior_positions: Any = None
    prior_mask: Any = None
    route: Any = None
    bev_target: Any = None
    vocabulary_scores: Any = None
    vocabulary_valid: Any = None

    @property
    def size(self) -> int:
        """Number of samples B."""
        return int(self.observation.shape[0])

    def priors(self) -> tuple[Any, Any, Any] | None:
        """(V, X, mask) as the planner takes them, or None."""
        if self.prior_embeddings is None:
            return None
        return (self.prior_embeddings, self.prior_positions, self.prior_mask)


def make_retriever(
    data: DataConfig, split: Any, bank_dir: str | os.PathLike, *, verify: bool = True
) -> Any:
    """The retriever a config asks for (`data.retrieval`, `data.num_priors`), on the lane
    graph of `split`'s network and the memory bank in `bank_dir` (its sha256 checked, the
    verdict cached; `verify=False`: sizes and headers only)."""
    if data.retrieval not in RETRIEVAL_STRATEGIES:
        raise ValueError(
            f"unknown retrieval strategy {data.retrieval!r}; use one of {RETRIEVAL_STRATEGIES}"
        )
    bank = MemoryBank.load(bank_dir, verify="full" if verify else "size")
    return Retriever(
        split.roadmap().graph, bank, num_priors=data.num_priors, strategy=data.retrieval
    )


def _check_indices(indices: np.ndarray, num_tokens: int) -> np.ndarray:
    indices = np.asarray(indices)
    if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
        raise ValueError(f"token indices must be int [B], got {indices.dtype} {indices.shape}")
    if indices.size and (indices.min() < 0 or indices.max() >= num_tokens):
        raise ValueError(
            f"token indices {indices.min()}..{indices.max()} out of range for a split of "
            f"{num_tokens} tokens"
        )
    return indices.astype(np.int64)


def build_batch(
    split: Any,
    indices: np.ndarray,
    retriever: Any = None,
    *,
    prior_corruption: str | None = None,
    sensor_corruption: str | None = None,
    seed: int = 0,
    route_points: int = 0,
    observation: str = "camera",
    bev: Any = None,
    vocabulary_targets: Any = None,
) -> Batch:
    """The batch of tokens `indices` (int [B]) of an open split (`scenes.split.open_split`).

    retriever: a `memory_bank.Retriever` (priors from each token's map-frame pose and
      driving command), or None for a planner without priors.
    prior_corruption: None or one of `memory_bank.CORRUPTIONS` ("visual", "spatial",
      "both"), applied with `seed` (RETRIEVAL.md, paper Table 3).
    sensor_corruption: None or one of `scenes.corruptions.KINDS`, one overlay drawn from
      `seed` for the whole batch (a dirty lens stays on; paper Fig. 4 / Table 4).
    route_points: > 0 adds the oracle's route input (`train.oracle.route_points`).
    observation: the planner's (`PlannerConfig.observation`): "camera" and "none" read the
      split's raster, "front_camera" renders the forward camera (`train.sensors`); the
      sensor corruption is applied to whichever image it is.
    bev: a `scenes.bev.BevConfig` adds the BEV labels (`bev_target`) of the auxiliary head.
    vocabulary_targets: the scoring planner's cached targets of this split
      (`train.planners.vocabulary_scores.VocabularyTargets`), read beside the target.
    Returns host numpy arrays; the target is read beside the features, never used by them.
    """
    arrays = split.arrays
    indices = _check_indices(indices, len(arrays["ego_pose"]))
    # Sorted reads are sequential in the memmaps; the order is restored after.
    order = np.argsort(indices, kind="stable")
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))

    def read(name: str) -> np.ndarray:
        return np.asarray(arrays[name][indices[order]])[inverse]

    if observation == "front_camera":
        image = camera_images(split, indices)
    elif observation in ("camera", "none"):
        image = read("observation")
    else:
        raise ValueError(
            f"unknown observation {observation!r}; use 'camera' (the split's raster), "
            "'front_camera' or 'none'"
        )
    if sensor_corruption is not None:
        if sensor_corruption not in corruptions.KINDS:
            raise ValueError(
                f"unknown sensor corruption {sensor_corruption!r}; use one of {corruptions.KINDS}"
            )
        image = corruptions.apply(image, sensor_corruption, seed)
    priors: dict[str, np.ndarray] = {}
    if retriever is not None:
        poses = read("ego_pose")
        commands = read("command").astype(np.int64)
        retrieved = retriever.retrieve_batch(poses, commands)
        if prior_corruption is not None:
            if prior_corruption not in CORRUPTIONS:
                raise ValueError(
                    f"unknown prior corruption {prior_corruption!r}; use one of {CORRUPTIONS}"
                )
            retrieved = corrupt_priors(
                retriever, poses, commands, prior_corruption, seed=seed, priors=retrieved
            )
        priors = dict(
            prior_embeddings=np.asarray(retrieved.embeddings, np.float32),
            prior_positions=np.asarray(retrieved.positions, np.float32),
            prior_mask=np.asarray(retrieved.mask, bool),
        )
    elif prior_corruption is not None:
        raise ValueError(
            f"prior_corruption={prior_corruption!r} needs a retriever (this batch has no priors)"
        )
    route = None
    if route_points:
        route = oracle_route(split, indices, route_points)
    bev_target = None
    if bev is not None:
        bev_target = bev_labels(split, indices, bev)
    targets = {}
    if vocabulary_targets is not None:
        targets = dict(
            vocabulary_scores=np.asarray(vocabulary_targets.scores[indices[order]], np.float32)[
                inverse
            ],
            vocabulary_valid=np.asarray(vocabulary_targets.valid[indices], bool),
        )
    return Batch(
        observation=np.ascontiguousarray(image, np.uint8),
        bev_target=bev_target,
        ego_status=np.asarray(read("ego_status"), np.float32),
        target=np.asarray(read("future"), np.float32),
        route=route,
        **priors,
        **targets,
    )


def epoch_order(num_tokens: int, *, seed: int, epoch: int) -> np.ndarray:
    """The shuffled token order of one epoch, int64 [num_tokens] (same seed, same order)."""
    return np.random.default_rng([seed, epoch]).permutation(num_tokens).astype(np.int64)


def step_indices(num_tokens: int, batch_size: int, *, seed: int, step: int) -> np.ndarray:
    """Token indices of training step `step` (0-based): epochs of `num_tokens // batch_size`
    full batches of a fresh permutation each. A pure function of its arguments, so a
    resumed run reads exactly the batches an uninterrupted one would."""
    if batch_size > num_tokens:
        raise ValueError(
            f"batch_size={batch_size} exceeds the {num_tokens} tokens of the split; lower "
            "data.batch_size or generate a larger split"
        )
    steps_per_epoch = num_tokens // batch_size
    epoch, position = divmod(step, steps_per_epoch)
    order = epoch_order(num_tokens, seed=seed, epoch=epoch)
    return order[position * batch_size : (position + 1) * batch_size]


def training_batches(
    split: Any,
    retriever: Any,
    *,
    batch_size: int,
    seed: int,
    start_step: int,
    end_step: int,
    prefetch: int = 0,
    process_index: int = 0,
    process_count: int = 1,
    route_points: int = 0,
    observation: str = "camera",
    bev: Any = None,
    vocabulary_targets: Any = None,
) -> Iterator[tuple[int, Batch]]:
    """(step, batch) for steps start_step .. end_step - 1, batches by `step_indices`.

    prefetch > 0 builds that many batches ahead in a background thread (retrieval and
    memmap reads are numpy and release the GIL for much of their time).
    process_index / process_count: in a multi-process run, each process builds only its
    contiguous share of the global batch (`train.distributed.local_rows`).
    route_points, observation, bev: as `build_batch` takes them.
    vocabulary_targets: the scoring planner's cached targets (`build_batch`).
    """
    num_tokens = len(split.arrays["ego_pose"])

    def make(step: int) -> Batch:
        indices = step_indices(num_tokens, batch_size, seed=seed, step=step)
        indices = local_rows(indices, process_index=process_index, process_count=process_count)
        return build_batch(
            split,
            indices,
            retriever,
            route_points=route_points,
            observation=observation,
            bev=bev,
            vocabulary_targets=vocabulary_targets,
        )

    if prefetch <= 0:
        for step in range(start_step, end_step):
            yield step, make(step)
        return
    ready: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()
    finished = object()

    def produce() -> None:
        try:
            for step in range(start_step, end_step):
                if stop.is_set():
                    return
                ready.put((step, make(step)))
        except BaseException as error:  # handed to the consumer, raised there
            ready.put(error)
            return
        ready.put(finished)

    worker = threading.Thread(target=produce, daemon=True)
    worker.start()
    try:
        while True:
            item = ready.get()
            if item is finished:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        # Unblock a producer waiting on a full queue, then let it end.
        while worker.is_alive():
            try:
                ready.get_nowait()
            except queue.Empty:
                worker.join(timeout=0.05)
