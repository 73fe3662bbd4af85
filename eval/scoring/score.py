"""Score one token: simulate, run PDM-Closed, compute the nine sub-metrics, human filter, EPDMS.

``score_token`` is a pure per-token function (any process pool can map it); it never
raises on a bad token: the row comes back with ``valid=False`` and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from time import process_time

import numpy as np
from tqdm import tqdm

from eval.scoring.comfort import extended_comfort
from eval.scoring.config import ScoringConfig
from eval.scoring.geometry import tracks_at
from eval.scoring.inputs import EgoHistory, Scene, validate_poses, validate_scene
from eval.scoring.metrics import (
    MapContext,
    ego_progress,
    evaluate_rows,
    prepare_map,
    red_light_states,
)
from eval.scoring.pdm_closed import (
    pdm_closed,
    pdm_closed_proposals,
    select_proposal,
    trajectory_to_plan,
)
from eval.scoring.results import Metrics, TokenScore
from eval.scoring.simulation import (
    NUM_STATE,
    State,
    initial_state,
    plan_to_reference,
    relative_to_absolute,
    simulate,
)

DEFAULT_CONFIG = ScoringConfig()


def epdms(metrics: Metrics, config: ScoringConfig = DEFAULT_CONFIG) -> float:
    """EPDMS of one set of sub-metrics: NC DAC DDC TLC x weighted mean of EP TTC LK HC EC.

    EC and its weight are dropped when EC is NaN (no plan 0.5 s earlier).
    """
    multiplier = metrics.nc * metrics.dac * metrics.ddc * metrics.tlc
    terms = [
        (config.progress_weight, metrics.ep),
        (config.ttc_weight, metrics.ttc),
        (config.lane_keeping_weight, metrics.lk),
        (config.history_comfort_weight, metrics.hc),
    ]
    if not math.isnan(metrics.ec):
        terms.append((config.extended_comfort_weight, metrics.ec))
    weighted = sum(w * v for w, v in terms) / sum(w for w, _ in terms)
    return float(multiplier * weighted)


def human_filter(agent: Metrics, human: Metrics) -> Metrics:
    """Set the agent's sub-metric to 1 wherever the human's is exactly 0 (NAVSIM v2)."""
    values = agent.as_dict()
    for name, value in human.as_dict().items():
        if value == 0.0 and not math.isnan(values[name]):
            values[name] = 1.0
    return Metrics(**values)


def history_states(ego: EgoHistory, config: ScoringConfig) -> np.ndarray | None:
    """Logged states (H', 11) at 0.1 s from the first history time to -0.2 s (NAVSIM's HC).

    None when the history holds only the current state.
    """
    start = float(ego.times[0])
    times = np.arange(start, 0.0 - 1e-9, config.dt)[:-1]
    if len(times) == 0:
        return None
    return initial_state(ego, times)


def _metrics(rows, index: int, ep: float, ec: float = math.nan) -> Metrics:
    return Metrics(
        nc=float(rows.nc[index]),
        dac=float(rows.dac[index]),
        ddc=float(rows.ddc[index]),
        tlc=float(rows.tlc[index]),
        ep=float(ep),
        ttc=float(rows.ttc[index]),
        lk=float(rows.lk[index]),
        hc=float(rows.hc[index]),
        ec=float(ec),
    )


def _tick(timings: dict[str, float] | None, name: str, start: float) -> float:
    now = process_time()
    if timings is not None:
        timings[name] = timings.get(name, 0.0) + now - start
    return now


def _score(
    scene: Scene,
    poses: np.ndarray,
    previous_poses: np.ndarray | None,
    config: ScoringConfig,
    context: MapContext | None,
    timings: dict[str, float] | None,
) -> TokenScore:
    clock = process_time()
    validate_scene(scene, config.horizon)
    poses = validate_poses("poses", poses, config.num_plan_poses)
    if previous_poses is not None:
        previous_poses = validate_poses("previous_poses", previous_poses, config.num_plan_poses)
    steps = config.num_steps
    start = initial_state(scene.ego, 0.0)
    history = history_states(scene.ego, config)
    context = context or prepare_map(scene)
    tracks = tracks_at(scene.objects, np.arange(steps) * config.dt)
    red = red_light_states(scene.red_lights, steps, config.dt)
    clock = _tick(timings, "prepare", clock)

    proposals = pdm_closed_proposals(
        start,
        np.asarray(scene.route.centerline, dtype=np.float64),
        float(scene.route.speed_limit),
        context,
        tracks,
        red[:, 0],
        config,
    )
    clock = _tick(timings, "reference_proposals", clock)

    # One batched simulation: PDM-Closed's 15 proposals (5 s), then the agent, the
    # human and (for EC) the agent's previous plan (4 s each).
    start_pose = start[[State.X, State.Y, State.HEADING]]
    plans = [poses, np.asarray(scene.human_poses, dtype=np.float64)]
    starts = [start, start]
    plan_starts = [start_pose, start_pose]
    has_previous = previous_poses is not None and float(scene.ego.times[0]) <= -(
        config.ec_frame_offset * config.dt
    ) + 1e-9
    if has_previous:
        previous_start = initial_state(scene.ego, -config.ec_frame_offset * config.dt)
        plans.append(previous_poses)
        starts.append(previous_start)
        plan_starts.append(previous_start[[State.X, State.Y, State.HEADING]])
    plan_times = np.asarray(config.plan_times)
    references = np.concatenate(
        [
            plan_to_reference(origin, plan[None], plan_times, config.dt, steps)
            for origin, plan in zip(plan_starts, plans, strict=True)
        ]
    )
    all_starts = np.concatenate(
        [np.broadcast_to(start, (len(proposals.poses), NUM_STATE)), np.stack(starts)]
    )
    pdm_states, states = simulate(all_starts, [proposals.poses, references], config)
    clock = _tick(timings, "simulation", clock)
    chosen = select_proposal(proposals, pdm_states, history, context, config, timings)
    # The reference row is the selected proposal's simulated first 4 s.
    states = np.concatenate([chosen.states[chosen.best : chosen.best + 1, :steps], states])

    rows = evaluate_rows(states[:3], context, tracks, red, history, config, timings)
    clock = process_time()
    pair = ego_progress(rows.progress[:2], rows.multiplier[:2], config)
    human_ep = ego_progress(rows.progress[2:3], rows.multiplier[2:3], config)[0]
    ec = math.nan
    if has_previous:
        ec = float(extended_comfort(states[1:2], states[3:4], config)[0])
    clock = _tick(timings, "ec", clock)

    agent = _metrics(rows, 1, pair[1], ec)
    human = _metrics(rows, 2, human_ep)
    filtered = human_filter(agent, human) if scene.human_filter else agent
    return TokenScore(
        token=scene.token,
        valid=True,
        agent=agent,
        reference=_metrics(rows, 0, pair[0]),
        human=human,
        filtered=filtered,
        score=epdms(filtered, config),
        progress=float(rows.progress[1]),
        final_pose=tuple(float(v) for v in relative_to_absolute(start_pose, poses[-1])),
    )


def score_token(
    scene: Scene,
    poses: np.ndarray,
    *,
    previous_poses: np.ndarray | None = None,
    config: ScoringConfig = DEFAULT_CONFIG,
    context: MapContext | None = None,
    timings: dict[str, float] | None = None,
) -> TokenScore:
    """EPDMS row of one token.

    Args:
        scene: the token's inputs (``eval.scoring.inputs.Scene``).
        poses: (8, 3) the planner's output: rear-axle x, y [m], heading [rad] at
            t = 0.5 ... 4.0 s in the ego rear-axle frame at t = 0.
        previous_poses: (8, 3) the same planner's output 0.5 s earlier (in the ego frame
            at t = -0.5 s), for EC; None drops EC and its weight.
        config: constants.
        context: a prepared map (``prepare_map(scene)``) to reuse across planners.
        timings: optional dict accumulating seconds per stage (benchmarks).
    Returns:
        the row; ``valid`` False with ``error`` set when the token cannot be scored.
    """
    try:
        return _score(scene, poses, previous_poses, config, context, timings)
    except ValueError as error:
        return TokenScore(token=str(getattr(scene, "token", "?")), valid=False, error=str(error))
    except (ArithmeticError, IndexError, TypeError, AttributeError, np.linalg.LinAlgError) as error:
        return TokenScore(
            token=str(getattr(scene, "token", "?")),
            valid=False,
            error=f"{type(error).__name__}: {error}",
        )


def score_tokens(
    scenes: Sequence[Scene],
    plans: Sequence[np.ndarray],
    *,
    previous_plans: Sequence[np.ndarray | None] | None = None,
    config: ScoringConfig = DEFAULT_CONFIG,
    progress: bool = True,
) -> list[TokenScore]:
    """Score a split token by token (bad tokens come back invalid, the rest are scored)."""
    if len(plans) != len(scenes):
        raise ValueError(f"{len(plans)} plans for {len(scenes)} scenes; give one plan per scene")
    previous = previous_plans if previous_plans is not None else [None] * len(scenes)
    if len(previous) != len(scenes):
        raise ValueError(f"{len(previous)} previous plans for {len(scenes)} scenes")
    iterator = zip(scenes, plans, previous, strict=True)
    return [
        score_token(scene, plan, previous_poses=prev, config=config)
        for scene, plan, prev in tqdm(
            iterator, total=len(scenes), desc="EPDMS", disable=not progress, leave=False
        )
    ]


def pdm_closed_plan(scene: Scene, config: ScoringConfig = DEFAULT_CONFIG) -> np.ndarray:
    """PDM-Closed as a planner: its selected trajectory as 8 poses (x, y, heading) at
    0.5 ... 4.0 s in the ego rear-axle frame, like a planner's output. (8, 3) float64."""
    validate_scene(scene, config.horizon)
    start = initial_state(scene.ego, 0.0)
    tracks = tracks_at(scene.objects, np.arange(config.num_steps) * config.dt)
    red = red_light_states(scene.red_lights, config.num_steps, config.dt)
    result = pdm_closed(
        start,
        history_states(scene.ego, config),
        np.asarray(scene.route.centerline, dtype=np.float64),
        float(scene.route.speed_limit),
        prepare_map(scene),
        tracks,
        red[:, 0],
        config,
    )
    return trajectory_to_plan(start, result.trajectory, config)


def invalid_rows(rows: Sequence[TokenScore]) -> list[TokenScore]:
    """The rows that could not be scored."""
    return [row for row in rows if not row.valid]


__all__ = [
    "epdms",
    "human_filter",
    "invalid_rows",
    "pdm_closed_plan",
    "score_token",
    "score_tokens",
]
