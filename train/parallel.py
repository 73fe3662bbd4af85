"""Data parallelism over `jax.devices()` with `jax.sharding`: the batch is split along its
first axis over a 1-D `data` mesh, the train state is replicated, and the jitted step is
the same program as on one device (XLA inserts the gradient all-reduce)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def data_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named `data` over `devices` (default: all of `jax.devices()`)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    """ValueError unless the global batch splits evenly over the mesh's devices."""
    devices = mesh.devices.size
    if batch_size % devices:
        raise ValueError(
            f"batch size {batch_size} does not split evenly over {devices} devices; use a "
            f"multiple of {devices} (data.batch_size)"
        )


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host numpy batch -> global jax arrays split along the batch axis.

    Uses `make_array_from_process_local_data`, so on several hosts each passes its own
    part of the batch (jax.distributed).
    """
    sharding = data_sharding(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place every array of `tree` fully on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))
