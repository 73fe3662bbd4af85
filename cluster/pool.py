"""Independent tasks on workers, results handed back as they finish.

One function serves every parallel stage of the project (bank building, scoring, ...):

    for index, result in map_tasks(render_tile, tiles, options=WorkerOptions(workers=2)):
        save(index, result)

- `workers=1` without an address runs every task here, in order, with no Ray import.
- `workers=N` starts a local Ray cluster of N CPUs (once per process) and keeps at most N
  tasks in flight.
- `address="HOST:PORT"` (or "auto") joins an existing Ray cluster (as many tasks in flight as
  it has CPUs, or `workers` when that is set above 1); every node needs this package
  installed (`pip install -e .[ray]` on each).

Ray is an optional dependency (`pip install -e .[ray]`); asking for workers without it is a
one-line error. A task whose worker process dies (killed, out of memory) is run again, up
to `max_retries` times; a task that raises is not retried (the error is the caller's to
see: the exception the task raised, as in this process). Results are the task function's
return values, so the caller decides the order of what it writes: a stage whose tasks are
pure functions of their inputs gives the same bytes whatever the worker count.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm


@dataclasses.dataclass(frozen=True)
class WorkerOptions:
    """workers: how many tasks run at once (1: in this process, no Ray). address: an
    existing Ray cluster ("HOST:PORT" or "auto"); None starts a local one when workers > 1.
    max_retries: reruns of a task whose worker died."""

    workers: int = 1
    address: str | None = None
    max_retries: int = 3

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"--workers must be an integer >= 1, got {self.workers!r}")
        if self.address is not None and not self.address.strip():
            raise ValueError("--ray-address must be HOST:PORT or auto, got an empty string")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")

    @property
    def uses_ray(self) -> bool:
        return self.address is not None or self.workers > 1


IN_PROCESS = WorkerOptions()  # every task here, in order


# Ray picks this machine's outward address for a new local cluster unless this (its own
# switch for desktop platforms, read when ray is imported) sends it to the loopback.
_LOOPBACK_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _ray(options: WorkerOptions) -> Any:
    if options.address is None:
        # A local cluster stays on the loopback interface: nothing leaves this machine.
        os.environ.setdefault(_LOOPBACK_ONLY, "0")
    try:
        import ray  # optional: only a parallel run needs it
    except ImportError:
        raise ValueError(
            f"--workers {options.workers} / --ray-address need Ray: pip install -e '.[ray]'"
        ) from None
    if not ray.is_initialized():
        if options.address is not None:
            ray.init(address=options.address, log_to_driver=False)
        else:
            ray.init(num_cpus=options.workers, include_dashboard=False, log_to_driver=False)
    return ray


def map_tasks(
    function: Callable[..., Any],
    tasks: Sequence[Any],
    *,
    options: WorkerOptions = IN_PROCESS,
    desc: str = "tasks",
    progress: bool = True,
) -> Iterator[tuple[int, Any]]:
    """Yield (index into `tasks`, function(tasks[index])) for every task, as each finishes
    (in order when run here). `function` must be importable by name on the workers (a
    module-level function) and its argument and result picklable for transport."""
    if not options.uses_ray:
        for index, task in enumerate(tqdm(tasks, desc=desc, disable=not progress, leave=False)):
            yield index, function(task)
        return
    ray = _ray(options)
    remote = ray.remote(max_retries=options.max_retries, retry_exceptions=False)(function)
    limit = options.workers
    if options.address is not None and options.workers == 1:
        # On a cluster without an explicit --workers, keep every CPU of it busy.
        limit = max(1, int(ray.cluster_resources().get("CPU", 1)))
    pending: dict[Any, int] = {}
    submitted = 0
    with tqdm(total=len(tasks), desc=desc, disable=not progress, leave=False) as bar:
        while submitted < len(tasks) or pending:
            while submitted < len(tasks) and len(pending) < limit:
                pending[remote.remote(tasks[submitted])] = submitted
                submitted += 1
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                index = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as error:
                    # The task's own exception, as the in-process path raises it (one
                    # line for a CLI to print); the worker's traceback stays its cause.
                    if isinstance(error.cause, Exception):
                        raise error.cause from error
                    raise
                bar.update(1)
                yield index, result


def add_worker_flags(parser: Any) -> None:
    """--workers N and --ray-address ADDR on an argparse parser (`options_from` reads them)."""
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="tasks run at once: 1 (default) in this process; N > 1 on a local "
        "Ray cluster started for the run (pip install -e '.[ray]')",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        metavar="HOST:PORT",
        help="run the tasks on an existing Ray cluster ('auto': the one this machine belongs to)",
    )


def options_from(args: Any) -> WorkerOptions:
    """The WorkerOptions of parsed `add_worker_flags` flags (ValueError on bad values)."""
    return WorkerOptions(workers=args.workers, address=args.ray_address)
