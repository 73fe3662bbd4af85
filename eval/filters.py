"""NAVSIM-style scene filters: cut a split down to the tokens worth scoring.

NAVSIM's navtrain / navtest keep only non-trivial scenes: a scene that a constant-velocity
agent already drives well, or one the human log itself fails, says nothing about a planner
(NAVSIM paper, data curation; autonomousvision/navsim docs/splits.md). A filter here is a
named set of rules applied to each scored token (for two-stage splits: each entry's
stage-1 token, and the entry is kept or dropped whole):

  stationary                the logged ego stays below `stationary_speed_mps` from t = 0
                            to the end of the 4 s plan horizon (checked without scoring)
  constant_velocity_solves  a constant-velocity, constant-heading plan (the ego's speed at
                            t = 0, straight ahead) scores more than `constant_velocity_max`
  human_fails               the logged human trajectory scores less than `human_min`
  unscorable                the scorer cannot score the token (its error is the reason)

`filter_split` writes the kept tokens as a new split in the same format
(`scenes.subset.write_subset`), with every token's verdict in its manifest under
"filter". CLI: `python -m eval.filters SRC --out DST [--filter navsim]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import sys

import numpy as np

from eval import adapter
from eval.metric_cache import MetricCache, find_metric_cache
from eval.scoring import epdms, pdms, prepare_token, score_tokens
from folders import MANIFEST
from roads.navsim import FRAME_INTERVAL_S, FUTURE_POSES
from scenes.split import Split, open_split
from scenes.subset import write_subset

# Reasons, in the order they are checked and listed.
STATIONARY = "stationary"
CONSTANT_VELOCITY_SOLVES = "constant_velocity_solves"
HUMAN_FAILS = "human_fails"
UNSCORABLE = "unscorable"


@dataclasses.dataclass(frozen=True)
class SceneFilter:
    """One named filter: which rules run and their thresholds (None = rule off).

    stationary_speed_mps: the ego is stationary if its logged speed stays below this
      (m/s) over t = 0 ... 4 s.
    constant_velocity_max: drop a token whose constant-velocity plan scores more than this
      (0..1).
    human_min: drop a token whose human log scores less than this (0..1).
    metric: the score both rules read. "pdms": NAVSIM v1's PDMS (`eval.scoring.pdms`) of
      the plan's and of the human's own sub-metrics, as NAVSIM filtered navtrain and
      navtest; "epdms": the token's EPDMS (the plan after the human filter) and the
      human log's EPDMS.
    """

    name: str
    description: str
    stationary_speed_mps: float | None = None
    constant_velocity_max: float | None = None
    human_min: float | None = None
    metric: str = "pdms"

    def __post_init__(self) -> None:
        if self.metric not in FILTER_METRICS:
            raise ValueError(f"filter metric {self.metric!r} must be one of {FILTER_METRICS}")

    @property
    def scores(self) -> bool:
        return self.constant_velocity_max is not None or self.human_min is not None


# Scores a filter's rules can read (SceneFilter.metric).
FILTER_METRICS = ("pdms", "epdms")

FILTERS = {
    # NAVSIM paper (Dauner et al. 2024), Sec. 3.1: scenes where the constant-velocity
    # agent exceeds a PDMS of 0.8 are removed as too simple, and scenes where the human
    # trajectory's PDMS is below 0.8 (mostly noisy annotations). 0.5 m/s: the speed below
    # which a token counts as a stopped ego (our rule; NAVSIM has none).
    "navsim": SceneFilter(
        name="navsim",
        description="NAVSIM navtrain/navtest curation: drop stationary egos, tokens a "
        "constant-velocity plan solves (PDMS > 0.8) and tokens the human log fails "
        "(PDMS < 0.8)",
        stationary_speed_mps=0.5,
        constant_velocity_max=0.8,
        human_min=0.8,
    ),
    # The same thresholds on EPDMS (with DDC, TLC, LK and EC; the plan after the human
    # filter), the rule this project used before it matched the paper's PDMS.
    "navsim_epdms": SceneFilter(
        name="navsim_epdms",
        description="as navsim, on EPDMS: drop stationary egos, tokens a constant-velocity "
        "plan solves (EPDMS > 0.8) and tokens the human log fails (EPDMS < 0.8)",
        stationary_speed_mps=0.5,
        constant_velocity_max=0.8,
        human_min=0.8,
        metric="epdms",
    ),
    "stationary": SceneFilter(
        name="stationary",
        description="drop tokens whose ego stays below 0.5 m/s over the 4 s horizon",
        stationary_speed_mps=0.5,
    ),
}


def constant_velocity_plans(ego_status: np.ndarray) -> np.ndarray:
    """Constant-velocity, constant-heading plans (NAVSIM's ConstantVelocityAgent).

    ego_status: [T, 8] (vx, vy m/s in the ego frame first). Returns float64 [T, 8, 3]:
    poses at 0.5 ... 4.0 s straight ahead at the ego's speed at t = 0, heading 0.
    """
    speed = np.hypot(ego_status[:, 0], ego_status[:, 1]).astype(np.float64)
    times = FRAME_INTERVAL_S * np.arange(1, FUTURE_POSES + 1)
    plans = np.zeros((len(speed), FUTURE_POSES, 3))
    plans[:, :, 0] = speed[:, None] * times[None, :]
    return plans


def stationary(split: Split, speed_mps: float) -> np.ndarray:
    """bool [T]: the logged ego speed stays below `speed_mps` over t = 0 ... 4 s."""
    times = split.ego_times
    rows = (times >= -1e-9) & (times <= FUTURE_POSES * FRAME_INTERVAL_S + 1e-9)
    states = np.asarray(split.arrays["ego_states"][:, rows], dtype=np.float64)
    return np.all(np.hypot(states[..., 3], states[..., 4]) < speed_mps, axis=1)


def _deciding_tokens(split: Split) -> np.ndarray:
    """Indices of the tokens a filter judges: all (one-stage) or each entry's original."""
    if not split.manifest.get("two_stage"):
        return np.arange(len(split))
    return np.array([entry.original for entry in split.entries()], dtype=np.int64)


def _members(split: Split, decided: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Every token that goes with the kept deciding tokens, ascending."""
    if not split.manifest.get("two_stage"):
        return np.sort(decided[kept])
    by_original = {entry.original: entry for entry in split.entries()}
    out: list[int] = []
    for original in decided[kept]:
        entry = by_original[int(original)]
        out += [entry.original, entry.previous, *entry.stage2, *entry.stage2_previous]
    return np.array(sorted(i for i in out if i >= 0), dtype=np.int64)


def judge(
    split: Split,
    scene_filter: SceneFilter,
    *,
    progress: bool = False,
    metric_cache: MetricCache | None = None,
) -> tuple[np.ndarray, list[list[str]], dict[int, tuple[float, float]]]:
    """The filter's verdict on each deciding token of `split`.

    Returns (decided [N] token indices, reasons [N] lists of reasons, empty = kept, and
    scores {token index: (constant-velocity score, human score)} for the scored tokens,
    in the filter's metric). Stationary tokens are not scored. `metric_cache`: the split's
    open metric cache, from which PDM-Closed and the human log are read instead of
    prepared here (same verdicts).
    """
    decided = _deciding_tokens(split)
    reasons: list[list[str]] = [[] for _ in decided]
    if scene_filter.stationary_speed_mps is not None:
        still = stationary(split, scene_filter.stationary_speed_mps)[decided]
        for k in np.flatnonzero(still):
            reasons[k].append(STATIONARY)
    scores: dict[int, tuple[float, float]] = {}
    if not scene_filter.scores:
        return decided, reasons, scores
    todo = [k for k in range(len(decided)) if not reasons[k]]
    status = np.asarray(split.arrays["ego_status"], dtype=np.float64)
    plans = constant_velocity_plans(status)
    prev_index = np.asarray(split.arrays["prev_index"], dtype=np.int64)
    indices = [int(decided[k]) for k in todo]
    previous = [plans[prev_index[i]] if prev_index[i] >= 0 else None for i in indices]
    if metric_cache is not None:
        missing = [i for i in indices if i in metric_cache.failures]
        if missing:  # as building its scene here would
            raise ValueError(metric_cache.failures[missing[0]])
        rows = metric_cache.score(indices, [plans[i] for i in indices], previous, progress=progress)
    else:
        roadmap = split.roadmap()
        scenes, prepared = [], []
        for index in indices:
            scene = adapter.scene(roadmap, split.token(index))
            scenes.append(scene)
            try:
                prepared.append(prepare_token(scene))
            except ValueError:
                prepared.append(None)  # scored as an invalid row naming the problem
        rows = score_tokens(
            scenes,
            [plans[i] for i in indices],
            previous_plans=previous,
            prepared=prepared,
            progress=progress,
        )
    for k, row in zip(todo, rows, strict=True):
        if not row.valid:
            reasons[k].append(f"{UNSCORABLE}: {row.error}")
            continue
        if scene_filter.metric == "pdms":
            constant, human = pdms(row.agent), pdms(row.human)
        else:
            constant, human = float(row.score), epdms(row.human)
        scores[int(decided[k])] = (round(constant, 6), round(human, 6))
        if scene_filter.constant_velocity_max is not None and (
            constant > scene_filter.constant_velocity_max
        ):
            reasons[k].append(CONSTANT_VELOCITY_SOLVES)
        if scene_filter.human_min is not None and human < scene_filter.human_min:
            reasons[k].append(HUMAN_FAILS)
    return decided, reasons, scores


def _source_key(src: pathlib.Path, scene_filter: SceneFilter) -> str:
    digest = hashlib.sha256((src / MANIFEST).read_bytes())
    digest.update(json.dumps(dataclasses.asdict(scene_filter), sort_keys=True).encode())
    return digest.hexdigest()[:16]


def filter_split(
    src_dir: str | pathlib.Path,
    out_dir: str | pathlib.Path,
    *,
    filter: str = "navsim",  # noqa: A002 - the name users pass on the command line
    progress: bool = True,
    metric_cache: str | pathlib.Path | None = None,
    build_metric_cache: bool = False,
) -> pathlib.Path:
    """Apply the named filter (`FILTERS`) to the split in `src_dir`; write the kept tokens
    to `out_dir` as a split (opens with `scenes.open_split`) and return out_dir.

    Its manifest's "filter" holds the filter (name, description, thresholds), the source
    (split, directory name, key), counts per reason, `kept` (source indices of the kept
    deciding tokens), `dropped` ([source index, [reasons]]) and `scores` ({source index:
    [constant-velocity score, human score]}, in the filter's metric). A finished `out_dir`
    made by the same filter from the same source is returned as it is. ValueError (before
    any work) for an unknown filter, a source that is not a finished split, out_dir ==
    src_dir, or a filter that keeps no token. The source's metric cache (`metric_cache`,
    default `<src>.metric_cache`; `eval.metric_cache.find_metric_cache`) is read when
    current and built first with `build_metric_cache`; without one the references are
    prepared here.
    """
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}; choose one of {sorted(FILTERS)}")
    scene_filter = FILTERS[filter]
    src, out = pathlib.Path(src_dir), pathlib.Path(out_dir)
    if out.resolve() == src.resolve():
        raise ValueError(f"--out {out} is the source split; write the filtered split elsewhere")
    split = open_split(src)
    key = _source_key(src, scene_filter)
    if (out / MANIFEST).is_file():
        existing = json.loads((out / MANIFEST).read_text()).get("filter", {})
        if existing.get("source", {}).get("key") == key:
            return out
    cache, _ = find_metric_cache(src, metric_cache, build=build_metric_cache, progress=progress)
    decided, reasons, scores = judge(split, scene_filter, progress=progress, metric_cache=cache)
    kept = np.array([not r for r in reasons], dtype=bool)
    if not kept.any():
        raise ValueError(
            f"filter {filter!r} drops every one of the {len(decided)} tokens of {src}; "
            "nothing to write"
        )
    counts: dict[str, int] = {}
    for r in reasons:
        for reason in r:
            name = reason.split(":", 1)[0]
            counts[name] = counts.get(name, 0) + 1
    note = {
        "filter": {
            **dataclasses.asdict(scene_filter),
            "source": {"split": split.manifest.get("split"), "directory": src.name, "key": key},
            "judged": int(len(decided)),
            "kept_count": int(kept.sum()),
            "dropped_count": int((~kept).sum()),
            "reason_counts": counts,
            "kept": [int(i) for i in decided[kept]],
            "dropped": [[int(decided[k]), reasons[k]] for k in np.flatnonzero(~kept)],
            "scores": {str(i): list(v) for i, v in sorted(scores.items())},
        }
    }
    return write_subset(split, _members(split, decided, kept), out, note=note)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m eval.filters",
        description="Write the tokens of a split that pass a scene filter as a new split.",
    )
    parser.add_argument("src", type=pathlib.Path, help="split directory to filter")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="filtered split")
    parser.add_argument(
        "--filter",
        default="navsim",
        choices=sorted(FILTERS),
        help="navsim: stationary, constant-velocity PDMS > 0.8, human PDMS < 0.8 "
        "(default); navsim_epdms: the same on EPDMS; stationary: only the stationary rule",
    )
    parser.add_argument(
        "--metric-cache",
        default=None,
        metavar="DIR",
        help="the source's metric cache (default: SRC.metric_cache beside it, read when current)",
    )
    parser.add_argument(
        "--build-metric-cache",
        action="store_true",
        help="build (or rebuild when stale) the source's metric cache first",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars, no summary")
    args = parser.parse_args(argv)
    try:
        out = filter_split(
            args.src,
            args.out,
            filter=args.filter,
            progress=not args.quiet,
            metric_cache=args.metric_cache,
            build_metric_cache=args.build_metric_cache,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if not args.quiet:
        note = json.loads((out / MANIFEST).read_text())["filter"]
        print(
            f"{out}: kept {note['kept_count']} of {note['judged']} tokens; dropped "
            f"{json.dumps(note['reason_counts'], sort_keys=True)}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "CONSTANT_VELOCITY_SOLVES",
    "FILTERS",
    "FILTER_METRICS",
    "HUMAN_FAILS",
    "STATIONARY",
    "UNSCORABLE",
    "SceneFilter",
    "constant_velocity_plans",
    "filter_split",
    "judge",
    "main",
    "stationary",
]
