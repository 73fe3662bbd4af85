"""Train a planner with or without PriorEye priors (resumable).

    python train/main.py --config train/configs/prioreye.py:demo --workdir runs/prioreye \
        --split data/splits/train --bank data/banks/berlin [--val-split data/splits/val]

Rerunning the same command resumes from the workdir's latest checkpoint.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

# Run as a script, Python puts train/ itself first on sys.path, where its modules
# (config, state, ...) would shadow top-level names; use the repository root instead.
_ROOT = pathlib.Path(__file__).resolve().parents[1]
if sys.path and pathlib.Path(sys.path[0]).resolve() == _ROOT / "train":
    sys.path[0] = str(_ROOT)


# After the sys.path fix above (E402); train.distributed imports JAX only when it starts.
from memory_bank.numbers import number_arg  # noqa: E402
from train import config as config_lib  # noqa: E402
from train import distributed  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train/main.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        required=True,
        help="config file, optionally with a size: train/configs/prioreye.py:tiny "
        "(sizes tiny, demo, paper; default demo)",
    )
    p.add_argument(
        "--workdir",
        required=True,
        help="run directory: config.json, checkpoints/, metrics.csv/.jsonl, tensorboard/",
    )
    p.add_argument("--split", required=True, help="training split (python -m scenes generate)")
    p.add_argument("--bank", help="memory bank directory (needed by configs with priors)")
    p.add_argument("--val-split", help="validation split, evaluated every eval_every steps")
    p.add_argument(
        "--target-cache",
        metavar="DIR",
        help="scoring planner (gtrs_*.py configs): folder of the cached EPDMS "
        "targets of its vocabulary on the split (default the workdir); runs "
        "on one split and vocabulary share it",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set optim.total_steps=100 --set seed=1 (repeatable)",
    )
    p.add_argument(
        "--stop-at-step",
        type=number_arg(int, low=0),
        help="end this run at that step without a final save (resume later)",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="skip the sha256 check of the split and the bank (sizes only); the "
        "check is cached, so it costs a full read only on a first open",
    )
    p.add_argument(
        "--build-metric-cache",
        action="store_true",
        help="build (or rebuild when stale) the --val-split's metric cache "
        "(<split>.metric_cache beside it) before training; val/epdms reads a "
        "current one there anyway, else prepares PDM-Closed in memory",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group(
        "multi-process training",
        "one process per host (or per group of devices); every process runs the same "
        "command with its own --process-id and builds only its share of each global batch. "
        "Also read from PRIOREYE_COORDINATOR, PRIOREYE_NUM_PROCESSES, PRIOREYE_PROCESS_ID.",
    )
    g.add_argument(
        "--coordinator", metavar="HOST:PORT", help="address of process 0's coordination service"
    )
    g.add_argument("--num-processes", type=int, help="number of processes in the run")
    g.add_argument("--process-id", type=int, help="this process's index, 0 .. P-1")
    g.add_argument(
        "--distributed",
        choices=["auto"],
        help="auto: let JAX detect the cluster (SLURM, Open MPI, Kubernetes, TPU)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        setup = distributed.setup_from(
            coordinator=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
            auto=args.distributed == "auto",
        )
        config = config_lib.load_file(args.config)
        for assignment in args.set:
            config = config_lib.override(config, assignment)
        # Imported after the config checks: JAX and the data libraries, ~14 s of import
        # (python -X importtime, load ~6), so a bad flag or config fails at once.
        from train.trainer import train_and_evaluate

        distributed.initialize(setup)
        if args.build_metric_cache and args.val_split and distributed.is_primary():
            from eval.metric_cache import build_metric_cache  # the scorer: asked for only

            build_metric_cache(args.val_split, verify=not args.no_verify, progress=not args.quiet)
        result = train_and_evaluate(
            config,
            args.workdir,
            split_dir=args.split,
            bank_dir=args.bank,
            val_split_dir=args.val_split,
            stop_at_step=args.stop_at_step,
            progress=not args.quiet,
            verify=not args.no_verify,
            target_cache_dir=args.target_cache,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if distributed.is_primary():
        print(f"{config.name}: step {result.step} in {args.workdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
