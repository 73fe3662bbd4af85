"""PNG figures for reports: grouped bar charts of result tables.

BEV figures of single scenes come from `scenes.plot`; this module only draws tables.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: reports are written on machines without a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from eval.report import Delta, Stat, Table  # noqa: E402
from eval.runner import best_and_worst  # noqa: E402
from scenes.plot import bev  # noqa: E402


def bar_series(table: Table) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """The numbers a bar chart of `table` draws.

    Returns (groups, series, means [S, G], stds [S, G]) in percent: one group per numeric
    column, one series per row (its label joins the row's text cells). Cells that are not
    numbers or were not evaluated are NaN (no bar).
    """
    numeric = [
        i for i in range(len(table.header)) if any(isinstance(row[i], Stat) for row in table.rows)
    ]
    groups = [table.header[i] for i in numeric]
    series: list[str] = []
    last_label = ""
    first_numeric = min(numeric) if numeric else len(table.header)
    for row in table.rows:
        # The label is the row's leading text cells (method, stage); trailing text cells
        # (e.g. a mean degradation) are not part of it.
        label = " ".join(str(c) for c in row[:first_numeric] if isinstance(c, str) and c)
        # Continuation rows (stage 2 of a planner) carry only the stage: prefix the planner.
        if row[0] == "" and last_label:
            label = f"{last_label} {label}".strip()
        elif row[0] != "":
            last_label = str(row[0])
        series.append(label)
    means = np.full((len(table.rows), len(numeric)), np.nan)
    stds = np.zeros_like(means)
    for r, row in enumerate(table.rows):
        for g, i in enumerate(numeric):
            cell = row[i]
            if isinstance(cell, Stat) and cell.n > 0:
                means[r, g] = 100.0 * cell.mean
                stds[r, g] = 100.0 * cell.std
    return groups, series, means, stds


def bar_chart(table: Table, path: str | Path) -> Path:
    """Grouped bar chart of `table` (percent, error bars = std over seeds) saved as PNG."""
    groups, series, means, stds = bar_series(table)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(groups) * max(1, len(series)) * 0.5), 4))
    for s, label in enumerate(series):
        ax.bar(
            x + (s - (len(series) - 1) / 2) * width,
            np.nan_to_num(means[s]),
            width,
            yerr=stds[s],
            label=label,
            capsize=2,
        )
    ax.set_xticks(x, groups, rotation=20, ha="right")
    ax.set_ylabel("percent")
    ax.set_title(table.title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bev_figure(
    roadmap, token, plans: dict[str, np.ndarray], path: str | Path, *, title: str = ""
) -> Path:
    """One token's BEV (map, route, agents, lights) with planned trajectories, as PNG.

    plans: name -> float [8, 3] ego-frame poses (x, y m, heading rad), drawn by `scenes.plot`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 5))
    bev(ax, roadmap, token, plans={k: np.asarray(v) for k, v in plans.items()})
    if title:
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def best_worst_figures(
    split,
    scores: np.ndarray,
    plans: dict[str, np.ndarray],
    out_dir: str | Path,
    *,
    name: str,
    candidates: np.ndarray,
    count: int = 2,
) -> list[Path]:
    """BEV figures of the `count` best and worst tokens of an open `scenes` split.

    scores: float [T] token scores that rank the tokens (NaN = not scored); plans: label ->
    float [T, 8, 3] plans drawn in every figure (`scenes.plot.bev` adds the human log). Files:
    `bev_<name>_best<k>.png`, `bev_<name>_worst<k>.png`.
    """
    best, worst = best_and_worst(candidates, scores, count)
    roadmap = split.roadmap()
    paths = []
    for kind, indices in (("best", best), ("worst", worst)):
        for rank, index in enumerate(indices):
            token = split.token(index)
            drawn = {label: poses[index] for label, poses in plans.items()}
            title = f"{name} token {index} ({kind} {rank + 1}), EPDMS {100 * scores[index]:.1f}"
            path = Path(out_dir) / f"bev_{name}_{kind}{rank + 1}.png"
            paths.append(bev_figure(roadmap, token, drawn, path, title=title))
    return paths


def interval_series(table: Table) -> tuple[list[str], list[str], np.ndarray]:
    """The numbers an interval chart of `table` draws: (columns, row labels,
    values [C, R, 3] as estimate, low, high) for each column of paired differences
    (`Delta`), in EPDMS points or percent; NaN where a row has none."""
    columns = [
        i for i in range(len(table.header)) if any(isinstance(row[i], Delta) for row in table.rows)
    ]
    first = min(columns) if columns else len(table.header)
    # A row's label: its text cells before the first interval (comparison; claim, paper).
    labels = [
        " ".join(str(c) for c in row[:first] if isinstance(c, str) and c) for row in table.rows
    ]
    values = np.full((len(columns), len(table.rows), 3), np.nan)
    for c, i in enumerate(columns):
        for r, row in enumerate(table.rows):
            cell = row[i]
            if isinstance(cell, Delta):
                scale = 1.0 if cell.relative else 100.0
                interval = cell.interval
                values[c, r] = [
                    scale * interval.estimate,
                    scale * interval.low,
                    scale * interval.high,
                ]
    return [table.header[i] for i in columns], labels, values


def interval_chart(table: Table, path: str | Path) -> Path:
    """Forest plot of `table`'s paired differences: one panel per column, one line per
    row, the estimate with its 95% interval, a line at 0 and, for the claims table, the
    paper's value as a cross; saved as PNG."""
    columns, labels, values = interval_series(table)
    paper = np.full(len(labels), np.nan)
    if "Paper" in table.header:
        at = table.header.index("Paper")
        for r, row in enumerate(table.rows):
            try:
                paper[r] = float(str(row[at]).rstrip("%"))
            except ValueError:
                pass  # "--": the paper gives no number
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    y = np.arange(len(labels))[::-1]
    fig, axes = plt.subplots(
        1,
        max(len(columns), 1),
        squeeze=False,
        figsize=(4.0 * max(len(columns), 1) + 3.0, 0.3 * len(labels) + 1.5),
    )
    for c, name in enumerate(columns):
        ax = axes[0, c]
        est, low, high = values[c, :, 0], values[c, :, 1], values[c, :, 2]
        ax.errorbar(
            est, y, xerr=[est - low, high - est], fmt="o", ms=3, capsize=2, label="ours, 95% CI"
        )
        if np.isfinite(paper).any():
            ax.plot(paper, y, "x", color="tab:red", label="paper")
            ax.legend(fontsize=7)
        ax.axvline(0.0, color="grey", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_yticks(y, labels if c == 0 else [""] * len(labels), fontsize=7)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(table.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # long row labels stay whole
    plt.close(fig)
    return path
