"""EPDMS evaluation of trained planners: paper-style tables, CSV, JSON and plots.

    python eval/epdms.py --checkpoint runs/baseline --checkpoint runs/prioreye \
        --split data/splits/test --split data/splits/navhard --bank data/banks/berlin \
        --conditions all --out runs/eval

Each --checkpoint is a training workdir (train/main.py); each --split a split directory
(python -m scenes generate; two-stage splits are aggregated navhard-style).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

# Run as a script, Python puts eval/ itself first on sys.path; use the repository root, so
# this checkout's packages are the ones imported.
_ROOT = pathlib.Path(__file__).resolve().parents[1]
if sys.path and pathlib.Path(sys.path[0]).resolve() == _ROOT / "eval":
    sys.path[0] = str(_ROOT)

from cluster import add_worker_flags  # noqa: E402 - after the sys.path fix above
from memory_bank.numbers import number_arg  # noqa: E402


def parser() -> argparse.ArgumentParser:
    """The command line of this script."""
    p = argparse.ArgumentParser(
        prog="eval/epdms.py",
        description=(
            "Restore trained planners, run them over splits (nominal, sensor corruptions, "
            "prior corruptions), score with NAVSIM-v2 EPDMS and write Table 1 / 3 / 4, "
            "their comparisons as paired differences with 95% bootstrap intervals and the "
            "paper's claims beside ours, as text, CSV, JSON and PNG."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        required=True,
        metavar="WORKDIR",
        help="training workdir with config.json and checkpoints (repeatable)",
    )
    p.add_argument(
        "--label",
        action="append",
        default=None,
        help="table label of each --checkpoint, in order (default: config name)",
    )
    p.add_argument(
        "--split",
        action="append",
        required=True,
        metavar="DIR",
        help="split directory (repeatable)",
    )
    p.add_argument("--bank", default=None, help="memory bank directory (planners with priors)")
    p.add_argument(
        "--conditions",
        default="nominal",
        help="comma list of: nominal, sensor (all five), prior (all three), all, "
        "or single conditions such as sensor/frost, prior/visual",
    )
    p.add_argument(
        "--table3",
        nargs=3,
        default=None,
        metavar=("BASELINE", "C_ONLY", "FULL"),
        help="labels of the planners for the prior-corruption table",
    )
    p.add_argument(
        "--no-references",
        action="store_true",
        help="skip the PDM-Closed and human-log reference rows",
    )
    p.add_argument(
        "--resamples",
        type=number_arg(int, low=1),
        default=None,
        help="bootstrap resamples of the paired comparisons (default: "
        "eval.paired.DEFAULT_RESAMPLES, 10000)",
    )
    p.add_argument(
        "--batch-size", type=number_arg(int, low=1), default=32, help="evaluation batch size"
    )
    p.add_argument(
        "--failed-tokens",
        choices=("zero", "drop"),
        default="zero",
        help="a token that cannot be scored (NaN plan, bad scene) scores 0 (zero, "
        "default) or is left out of the means as NAVSIM does (drop; the "
        "tables then say so)",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="skip the sha256 check of the splits and the bank (sizes only); the "
        "check is cached, so it costs a full read only on a first open",
    )
    p.add_argument(
        "--metric-cache",
        action="append",
        default=None,
        metavar="DIR",
        help="the metric cache of each --split, in order (default: "
        "<split>.metric_cache beside each split, read when it is current; "
        "without one the references are prepared in memory)",
    )
    p.add_argument(
        "--build-metric-cache",
        action="store_true",
        help="build (or rebuild when stale) each split's metric cache first "
        "(python -m eval.metric_cache build does only that)",
    )
    p.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="reuse the evaluation records in DIR made from the same split and "
        "checkpoint, and store new ones there (the format of eval.demo's "
        "runs/<size>/evaluations); default: evaluate everything",
    )
    p.add_argument("--out", default="runs/eval", help="report directory")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_worker_flags(p)  # scoring (PDM-Closed reference and every plan) on Ray workers
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    # After parsing: eval.cli brings the scorer, the runner and matplotlib, ~14 s of import
    # (python -X importtime, load ~7), so --help and a bad flag answer at once.
    from eval.cli import run_cli

    try:
        text = run_cli(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
