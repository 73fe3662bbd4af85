"""Learning curves of training runs: train loss and validation metrics over steps.

    python -m eval.curves runs/demo/baseline_seed0 runs/demo/prioreye_seed0 --out runs/curves

reads each workdir's `metrics.csv` (written by `train.trainer`, `val/*` with `--val-split`)
and writes `curves.txt` (a table: training loss and validation ADE / EPDMS at every
validation step, and the step where val EPDMS, smoothed over 3 passes, plateaus) and
`curves.png` (loss and val EPDMS against steps, one line per run).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import pathlib
import sys
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # files only, as eval.plots

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from train.workdir import METRICS_CSV

# The plateau is read from the trailing mean of this many validation passes: on the demo's
# 160 val tokens EPDMS moves by 5-10 points between neighbouring passes of one run.
PLATEAU_WINDOW = 3
# A smoothed value within this much EPDMS (2 points) of the run's best smoothed value
# counts as reached.
PLATEAU_TOLERANCE = 0.02


@dataclasses.dataclass(frozen=True)
class Curve:
    """One run's logged rows. steps: int [R]; columns: name -> float [R] (NaN where a row
    has no value, e.g. `val/*` between validation passes)."""

    label: str
    steps: np.ndarray
    columns: dict[str, np.ndarray]

    def series(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(steps, values) of the rows where `name` was logged."""
        values = self.columns.get(name)
        if values is None:
            return np.zeros(0, np.int64), np.zeros(0)
        keep = np.isfinite(values)
        return self.steps[keep], values[keep]


def read_curve(workdir: str | pathlib.Path, label: str | None = None) -> Curve:
    """The curve of a training workdir (its `metrics.csv`). ValueError naming the path
    when there is none."""
    workdir = pathlib.Path(workdir)
    path = workdir / METRICS_CSV
    if not path.is_file():
        raise ValueError(f"no {METRICS_CSV} in {str(workdir)!r}: is it a training workdir?")
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path} holds no logged rows yet")
    names = [k for k in rows[0] if k != "step"]

    def number(text: str | None) -> float:
        return float(text) if text not in (None, "") else math.nan

    return Curve(
        label=label or workdir.name,
        steps=np.array([int(r["step"]) for r in rows], np.int64),
        columns={n: np.array([number(r.get(n)) for r in rows], np.float64) for n in names},
    )


def smoothed(values: np.ndarray, window: int = PLATEAU_WINDOW) -> np.ndarray:
    """Trailing mean of the last `window` values (fewer at the start)."""
    values = np.asarray(values, np.float64)
    total = np.r_[0.0, np.cumsum(values)]
    ends = np.arange(1, len(values) + 1)
    starts = np.maximum(ends - window, 0)
    return (total[ends] - total[starts]) / (ends - starts)


def plateau_step(
    steps: np.ndarray,
    values: np.ndarray,
    *,
    tolerance: float = PLATEAU_TOLERANCE,
    window: int = PLATEAU_WINDOW,
) -> int | None:
    """The first step whose smoothed value (`smoothed`, higher is better) is within
    `tolerance` of the best smoothed value of the run, or None for an empty series. A
    plateau at the last step means the run had not levelled off: train longer."""
    steps, values = np.asarray(steps), np.asarray(values, np.float64)
    if len(values) == 0:
        return None
    mean = smoothed(values, window)
    reached = np.flatnonzero(mean >= mean.max() - tolerance)
    return int(steps[reached[0]])


def curve_table(curves: Sequence[Curve], *, metric: str = "val/epdms") -> str:
    """Text table: per run and validation step, the training loss (mean of the logged
    window ending there), val ADE (m) and val EPDMS (percent); then the plateau step."""
    lines = [f"{'run':<20} {'step':>6} {'loss':>8} {'val ADE m':>9} {'val EPDMS':>9}"]
    for curve in curves:
        steps, values = curve.series(metric)
        loss = dict(zip(*curve.series("loss"), strict=True))
        ade = dict(zip(*curve.series("val/ade"), strict=True))
        if len(steps) == 0:
            steps = curve.steps  # no validation: the training loss alone
        for step in steps:
            value = dict(zip(*curve.series(metric), strict=True)).get(step, math.nan)
            lines.append(
                f"{curve.label:<20} {int(step):>6} {loss.get(step, math.nan):>8.4f} "
                f"{ade.get(step, math.nan):>9.3f} {100 * value:>9.1f}"
            )
        plateau = plateau_step(*curve.series(metric))
        if plateau is not None:
            best = 100 * float(np.max(smoothed(curve.series(metric)[1])))
            last = " (the last pass: not levelled off)" if plateau == steps[-1] else ""
            lines.append(
                f"{curve.label:<20} plateau: {metric} (mean of {PLATEAU_WINDOW} passes) within "
                f"{100 * PLATEAU_TOLERANCE:.0f} points of its best ({best:.1f}) from step "
                f"{plateau}{last}"
            )
    return "\n".join(lines)


def curve_plot(curves: Sequence[Curve], path: str | pathlib.Path) -> pathlib.Path:
    """PNG with two panels: training loss and val EPDMS (percent) against steps."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for curve in curves:
        left.plot(*curve.series("loss"), label=curve.label)
        steps, values = curve.series("val/epdms")
        right.plot(steps, 100 * values, marker="o", label=curve.label)
    left.set(xlabel="step", ylabel="train loss (L1)", title="training loss")
    right.set(xlabel="step", ylabel="val EPDMS (%)", title="validation EPDMS")
    for axis in (left, right):
        axis.grid(alpha=0.3)
    right.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_curves(runs: Mapping[str, str | pathlib.Path], out: str | pathlib.Path) -> str:
    """Read every run (label -> workdir), write `curves.txt` and `curves.png` under `out`;
    returns the table."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curves = [read_curve(workdir, label) for label, workdir in runs.items()]
    table = curve_table(curves)
    (out / "curves.txt").write_text(table + "\n")
    curve_plot(curves, out / "curves.png")
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m eval.curves",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("workdirs", nargs="+", help="training workdirs (with metrics.csv)")
    parser.add_argument("--out", required=True, help="folder for curves.txt and curves.png")
    args = parser.parse_args(argv)
    try:
        runs = {pathlib.Path(w).name: w for w in args.workdirs}
        print(write_curves(runs, args.out))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
