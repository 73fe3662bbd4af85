"""Score one token: simulate, run PDM-Closed, compute the nine sub-metrics, human filter, EPDMS.

``score_token`` is a pure per-token function (any process pool can map it); it never
raises on a bad token: the row comes back with ``valid=False`` and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from time import process_time

import numpy as np
from tqdm import tqdm

from eval.scoring.comfort import extended_comfort
from eval.scoring.config import ScoringConfig
from eval.scoring.geometry import (
    Tracks,
    ego_coords,
    metric_cache_tracks,
    quads_intersect,
    subset_tracks,
    tracks_at,
)
from eval.scoring.inputs import EgoHistory, Objects, Scene, validate_poses, validate_scene
from eval.scoring.metrics import (
    MapContext,
    RowMetrics,
    ego_progress,
    evaluate_rows,
    prepare_map,
    red_light_states,
    row_geometry,
    stage_clock,
)
from eval.scoring.pdm_closed import (
    PdmProposals,
    ProposalSetup,
    idm_rollout,
    pdm_closed,
    pdm_closed_proposals,
    proposal_setup,
    proposals_from,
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


def pdms(metrics: Metrics, config: ScoringConfig = DEFAULT_CONFIG) -> float:
    """NAVSIM v1's PDM score of one set of sub-metrics: NC DAC x (5 EP + 5 TTC + 2 C) / 12,
    with HC as the comfort C (navsim v1 docs/metrics.md; no DDC, TLC, LK, EC and no human
    filter). NAVSIM's navtrain / navtest scene filters were thresholds on it."""
    multiplier = metrics.nc * metrics.dac
    weights = (config.progress_weight, config.ttc_weight, config.history_comfort_weight)
    weighted = weights[0] * metrics.ep + weights[1] * metrics.ttc + weights[2] * metrics.hc
    return float(multiplier * weighted / sum(weights))


def human_filter(agent: Metrics, human: Metrics) -> Metrics:
    """Set the agent's sub-metric to 1 wherever the human's is exactly 0 (NAVSIM v2)."""
    values = agent.as_dict()
    for name, value in human.as_dict().items():
        if value == 0.0 and not math.isnan(values[name]):
            values[name] = 1.0
    return Metrics(**values)


def start_state(ego: EgoHistory, time: float | np.ndarray, config: ScoringConfig) -> np.ndarray:
    """The ego state (11,) a simulation starts from at ``time`` [s] (0, or -0.5 for EC's
    previous plan); (N, 11) for an array of N times.

    NAVSIM builds it from the log's EgoStatus (``ego_status_to_ego_state``): pose,
    velocity and acceleration only, so steering angle, yaw rate and yaw acceleration are
    0. ``config.start_log_steering`` keeps the log's (interpolated) values.
    """
    state = initial_state(ego, time)
    if not config.start_log_steering:
        state[..., [State.STEER, State.YAW_RATE, State.YAW_ACCEL]] = 0.0
    return state


def history_states(ego: EgoHistory, config: ScoringConfig) -> np.ndarray | None:
    """Logged states (H', 11) at 0.1 s from the first history time to -0.2 s (NAVSIM's HC).

    Yaw rate and yaw acceleration are 0 (NAVSIM interpolates EgoStates that carry no
    angular velocity) unless ``config.history_log_yaw_rate``. None when the history holds
    only the current state.
    """
    start = float(ego.times[0])
    times = np.arange(start, 0.0 - 1e-9, config.dt)[:-1]
    if len(times) == 0:
        return None
    states = initial_state(ego, times)
    if not config.history_log_yaw_rate:
        states[:, [State.YAW_RATE, State.YAW_ACCEL]] = 0.0
    return states


def scoring_tracks(objects: Objects, start: np.ndarray, config: ScoringConfig) -> Tracks:
    """The objects on the 0.1 s scoring grid, as NAVSIM's metric cache interpolates them
    (``metric_cache_tracks``; ``tracks_at`` with ``config.strict_object_span``) and its
    ``LogReplayTrafficAgents`` hands them to the scorer: every object whose box
    intersects (touches) the ego box at t = 0 is removed from all frames, unless
    ``config.keep_agents_touching_ego``."""
    times = np.arange(config.num_steps) * config.dt
    if config.strict_object_span:
        tracks = tracks_at(objects, times)
    else:
        tracks = metric_cache_tracks(objects, times)
    if config.keep_agents_touching_ego or tracks.pose.shape[0] == 0:
        return tracks
    boxes = tracks.corners[:, 0]
    ego_box = np.broadcast_to(ego_coords(start, config.vehicle)[:4], boxes.shape)
    touching = quads_intersect(ego_box, boxes) & tracks.valid[:, 0]
    return subset_tracks(tracks, ~touching) if touching.any() else tracks


def _metrics(rows: RowMetrics, index: int, ep: float, ec: float = math.nan) -> Metrics:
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
    if timings is None:
        return 0.0
    now = process_time()
    timings[name] = timings.get(name, 0.0) + now - start
    return now


@dataclass(frozen=True, eq=False)
class PreparedToken:
    """The planner-independent part of a token's score (NAVSIM's metric cache).

    Build it once per token with ``prepare_token`` (or let ``score_tokens`` build it), or
    read it from a metric cache on disk (``eval.metric_cache``), and reuse it for every
    planner scored on that token: PDM-Closed's reference and the human log are simulated
    and scored only once.

    Attributes:
        token: the token's identifier (echoed in the rows).
        human_filter: apply NAVSIM's human filter to the agent's sub-metrics.
        human_poses: (8, 3) the logged human future in the ego frame (a planner's format).
        context: the prepared map.
        tracks: objects on the 0.1 s scoring grid.
        red: (P, 41) red-light states per step.
        start: (11,) ego state at t = 0; previous_start: at t = -0.5 s (None if the
            history is shorter).
        history: (H', 11) logged states for HC, or None.
        reference_trajectory: (S, 3) PDM-Closed's selected proposal, world-frame poses at
            dt (S = 51 for 5 s); reference_scores: (15,) its proposals' internal scores;
            reference_best: the index of the selected one.
        reference_states: (41, 11) the selected proposal's first 4 s simulated.
        rows: sub-metrics of [reference, human] (EP not yet normalised).
    """

    token: str
    human_filter: bool
    human_poses: np.ndarray
    context: MapContext
    tracks: Tracks
    red: np.ndarray
    start: np.ndarray
    previous_start: np.ndarray | None
    history: np.ndarray | None
    reference_trajectory: np.ndarray
    reference_scores: np.ndarray
    reference_best: int
    reference_states: np.ndarray
    rows: RowMetrics


@dataclass(frozen=True, eq=False)
class _Setup:
    scene: Scene
    context: MapContext
    tracks: Tracks
    red: np.ndarray
    start: np.ndarray
    previous_start: np.ndarray | None
    history: np.ndarray | None


def _setup(scene: Scene, config: ScoringConfig, context: MapContext | None) -> _Setup:
    validate_scene(scene, config.horizon)
    steps = config.num_steps
    offset = config.ec_frame_offset * config.dt
    start, previous_start = start_state(scene.ego, np.array([0.0, -offset]), config)
    if float(scene.ego.times[0]) > -offset + 1e-9:
        previous_start = None
    return _Setup(
        scene=scene,
        context=context or prepare_map(scene),
        tracks=scoring_tracks(scene.objects, start, config),
        red=red_light_states(scene.red_lights, steps, config.dt),
        start=start,
        previous_start=previous_start,
        history=history_states(scene.ego, config),
    )


def _reference_poses(start: np.ndarray, poses: np.ndarray, config: ScoringConfig) -> np.ndarray:
    """(41, 3) world reference of a planner output (8, 3) from the state ``start`` (11,)."""
    return _reference_poses_many(start, poses[None], config)[0]


def _finish(
    prepared: PreparedToken,
    poses: np.ndarray,
    agent_states: np.ndarray,
    previous_states: np.ndarray | None,
    config: ScoringConfig,
    timings: dict[str, float] | None,
    rows: RowMetrics | None = None,
) -> list[TokenScore]:
    """Score simulated plans (N, 41, 11) of one token against its prepared reference and
    human: one row per plan.

    ``poses``: (N, 8, 3) the plans; ``previous_states``: (N, 41, 11) their previous plans
    simulated, or None (EC dropped); ``rows``: the plans' sub-metrics when already
    evaluated (N rows), else None.
    """
    if rows is None:
        rows = evaluate_rows(
            agent_states,
            prepared.context,
            prepared.tracks,
            prepared.red,
            prepared.history,
            config,
            timings,
        )
    clock = stage_clock(timings)
    reference = prepared.rows
    reference_progress, reference_multiplier = reference.progress[0], reference.multiplier[0]
    multiplier = rows.multiplier
    human_ep = ego_progress(reference.progress[1:2], reference.multiplier[1:2], config)[0]
    # math.nan itself without a previous plan (rows compare equal by identity then).
    ec: Sequence[float] = [math.nan] * len(agent_states)
    if previous_states is not None:
        ec = extended_comfort(agent_states, previous_states, config)
    _tick(timings, "ec", clock)
    human = _metrics(reference, 1, human_ep)
    start_pose = prepared.start[[State.X, State.Y, State.HEADING]]
    out = []
    for index in range(len(agent_states)):
        pair = ego_progress(
            np.array([reference_progress, rows.progress[index]]),
            np.array([reference_multiplier, multiplier[index]]),
            config,
        )
        agent = _metrics(rows, index, pair[1], ec[index])
        filtered = human_filter(agent, human) if prepared.human_filter else agent
        out.append(
            TokenScore(
                token=prepared.token,
                valid=True,
                agent=agent,
                reference=_metrics(reference, 0, pair[0]),
                human=human,
                filtered=filtered,
                score=epdms(filtered, config),
                progress=float(rows.progress[index]),
                final_pose=tuple(
                    float(v) for v in relative_to_absolute(start_pose, poses[index, -1])
                ),
            )
        )
    return out


def _invalid(scene: object, error: Exception) -> TokenScore:
    message = str(error) if isinstance(error, ValueError) else f"{type(error).__name__}: {error}"
    return TokenScore(token=str(getattr(scene, "token", "?")), valid=False, error=message)


# Errors that make one token unscorable; anything else is a bug and propagates.
TOKEN_ERRORS = (
    ValueError,
    ArithmeticError,
    IndexError,
    TypeError,
    AttributeError,
    np.linalg.LinAlgError,
)


def _score_chunk(
    scenes: Sequence[Scene | None],
    plans: Sequence[np.ndarray],
    previous_plans: Sequence[np.ndarray | None],
    prepared: Sequence[PreparedToken | None],
    config: ScoringConfig,
    timings: dict[str, float] | None,
) -> list[TokenScore]:
    """Score tokens with one batched simulation of every plan that needs one."""
    results: list[TokenScore | None] = [None] * len(scenes)
    setups: dict[int, _Setup] = {}  # tokens without a prepared reference
    origins: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}  # (start, previous start)
    proposal_setups: dict[int, ProposalSetup] = {}
    proposals: dict[int, PdmProposals] = {}
    agents: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
    for index, scene in enumerate(scenes):
        clock = stage_clock(timings)
        ready = prepared[index]
        try:
            poses = validate_poses("poses", plans[index], config.num_plan_poses)
            previous = previous_plans[index]
            if previous is not None:
                previous = validate_poses("previous_poses", previous, config.num_plan_poses)
            if ready is None:
                setup = _setup(scene, config, None)
                clock = _tick(timings, "prepare", clock)
                proposal_setups[index] = proposal_setup(
                    setup.start,
                    np.asarray(scene.route.centerline, dtype=np.float64),
                    float(scene.route.speed_limit),
                    setup.context,
                    setup.tracks,
                    setup.red[:, 0],
                    config,
                )
                _tick(timings, "reference_proposals", clock)
                setups[index] = setup
                origins[index] = (setup.start, setup.previous_start)
            else:
                origins[index] = (ready.start, ready.previous_start)
            if origins[index][1] is None:
                previous = None
            agents[index] = (poses, previous)
        except TOKEN_ERRORS as error:
            results[index] = _invalid(ready if ready is not None else scene, error)

    # PDM-Closed's IDM roll-outs of all tokens in one loop.
    clock = stage_clock(timings)
    if proposal_setups:
        stations = idm_rollout([setup.problem for setup in proposal_setups.values()], config)
        for index, rollout in zip(proposal_setups, stations, strict=True):
            proposals[index] = proposals_from(proposal_setups[index], rollout, config)
    clock = _tick(timings, "reference_proposals", clock)

    # One simulation loop for all of them: the proposals' first 4 s in one group (and
    # their 5 s in another when a flag needs it), the 4 s plans in a third.
    long_rows, long_starts, short_rows, short_starts = [], [], [], []
    slots: dict[int, dict[str, object]] = {}
    long_count = 0
    for index, (start, previous_start) in origins.items():
        slot: dict[str, object] = {}
        if index in proposals:
            count = len(proposals[index].poses)
            slot["proposals"] = slice(long_count, long_count + count)
            long_count += count
            long_rows.append(proposals[index].poses)
            long_starts.append(np.broadcast_to(start, (count, NUM_STATE)))
            slot["human"] = len(short_starts)
            short_rows.append(
                _reference_poses(
                    start, np.asarray(setups[index].scene.human_poses, np.float64), config
                )
            )
            short_starts.append(start)
        poses, previous = agents[index]
        slot["agent"] = len(short_starts)
        short_rows.append(_reference_poses(start, poses, config))
        short_starts.append(start)
        if previous is not None:
            slot["previous"] = len(short_starts)
            short_rows.append(_reference_poses(previous_start, previous, config))
            short_starts.append(previous_start)
        slots[index] = slot
    groups, starts = [], []
    if long_rows:
        proposal_groups = _proposal_groups(np.concatenate(long_rows), config)
        groups += proposal_groups
        starts += [np.concatenate(long_starts)] * len(proposal_groups)
    if short_rows:
        groups.append(np.stack(short_rows))
        starts.append(np.stack(short_starts))
    simulated = simulate(np.concatenate(starts), groups, config) if groups else []
    proposal_states = simulated[: len(groups) - bool(short_rows)]
    short_states = simulated[-1] if short_rows else None
    _tick(timings, "simulation", clock)

    for index in origins:
        slot = slots[index]
        ready = prepared[index]
        try:
            agent_rows = None
            if ready is None:
                # The agent is scored in the same call as the reference and the human.
                ready, agent_rows = _prepared_from(
                    setups[index],
                    proposals[index],
                    [states[slot["proposals"]] for states in proposal_states],
                    short_states[slot["human"]],
                    config,
                    timings,
                    short_states[slot["agent"]],
                )
            poses, previous = agents[index]
            previous_states = short_states[slot["previous"]][None] if "previous" in slot else None
            results[index] = _finish(
                ready,
                poses[None],
                short_states[slot["agent"]][None],
                previous_states,
                config,
                timings,
                agent_rows,
            )[0]
        except TOKEN_ERRORS as error:
            results[index] = _invalid(ready if ready is not None else scenes[index], error)
    return [row for row in results if row is not None]


def _proposal_groups(poses: np.ndarray, config: ScoringConfig) -> list[np.ndarray]:
    """The proposals' reference poses (15 x tokens, 51, 3) to simulate: their first 4 s
    (NAVSIM's selection and EP reference), and their 5 s when
    ``pdm_selection_with_history_5s`` or ``ep_reference_cut_5s`` needs it."""
    groups = [poses[:, : config.num_steps]]
    if config.pdm_selection_with_history_5s or config.ep_reference_cut_5s:
        groups.append(poses)
    return groups


def _prepared_from(
    setup: _Setup,
    proposals: PdmProposals,
    proposal_states: Sequence[np.ndarray],
    human_states: np.ndarray,
    config: ScoringConfig,
    timings: dict[str, float] | None,
    agent_states: np.ndarray | None = None,
) -> tuple[PreparedToken, RowMetrics | None]:
    """Select PDM-Closed's proposal and score it with the human log (and ``agent_states``
    (41, 11) when given, in the same call: rows are independent). ``proposal_states``
    are the simulations of ``_proposal_groups``. Returns the prepared token and the
    agent's metrics (None without ``agent_states``)."""
    short = proposal_states[0]
    long = proposal_states[-1]
    # The map-only metrics of the 4 s proposals, the human log and the agent in one call
    # (rows are independent; the objects and lights differ: PDM-Closed's forecast for the
    # proposals, the log for the others).
    others = [human_states] if agent_states is None else [human_states, agent_states]
    count = len(short)
    geometry = row_geometry(
        np.concatenate([short, np.stack(others)]), setup.context, config, timings, "reference_"
    )
    if config.pdm_selection_with_history_5s:
        chosen = select_proposal(proposals, long, setup.history, setup.context, config, timings)
    else:
        chosen = select_proposal(
            proposals,
            short,
            setup.history,
            setup.context,
            config,
            timings,
            geometry.rows(slice(0, count)),
        )
    # The reference row: the selected proposal's 4 s poses simulated (NAVSIM re-simulates
    # the metric cache's trajectory over the 4 s horizon), or its 5 s simulation cut.
    if config.ep_reference_cut_5s:
        reference_states = long[chosen.best, : config.num_steps]
        rows_geometry = row_geometry(
            np.concatenate([reference_states[None], np.stack(others)]),
            setup.context,
            config,
            timings,
            "human_reference_",
        )
    else:
        reference_states = short[chosen.best]
        rows_geometry = geometry.rows(np.array([chosen.best, *range(count, count + len(others))]))
    stacked = [reference_states, *others]
    # NAVSIM scores the human log alone and without history.
    with_history = np.ones(len(stacked), dtype=bool)
    with_history[1] = config.human_hc_with_history
    rows = evaluate_rows(
        np.stack(stacked),
        setup.context,
        setup.tracks,
        setup.red,
        setup.history,
        config,
        timings,
        "human_reference_",
        with_history,
        rows_geometry,
    )
    agent_rows = rows.rows(slice(2, 3)) if agent_states is not None else None
    prepared = PreparedToken(
        token=setup.scene.token,
        human_filter=bool(setup.scene.human_filter),
        human_poses=np.asarray(setup.scene.human_poses, dtype=np.float64),
        context=setup.context,
        tracks=setup.tracks,
        red=setup.red,
        start=setup.start,
        previous_start=setup.previous_start,
        history=setup.history,
        reference_trajectory=np.array(chosen.trajectory),
        reference_scores=chosen.scores,
        reference_best=int(chosen.best),
        reference_states=reference_states,
        rows=rows.rows(slice(0, 2)),
    )
    return prepared, agent_rows


def prepare_token(scene: Scene, config: ScoringConfig = DEFAULT_CONFIG) -> PreparedToken:
    """Simulate and score the planner-independent parts of a token once (PDM-Closed's
    reference and the human log); pass the result to ``score_token(..., prepared=...)``.

    Raises ValueError naming the malformed field of a bad scene.
    """
    setup = _setup(scene, config, None)
    proposals = pdm_closed_proposals(
        setup.start,
        np.asarray(scene.route.centerline, dtype=np.float64),
        float(scene.route.speed_limit),
        setup.context,
        setup.tracks,
        setup.red[:, 0],
        config,
    )
    count = len(proposals.poses)
    human = _reference_poses(setup.start, np.asarray(scene.human_poses, np.float64), config)
    groups = _proposal_groups(proposals.poses, config)
    starts = np.concatenate(
        [np.broadcast_to(setup.start, (count * len(groups), NUM_STATE)), setup.start[None]]
    )
    *proposal_states, human_states = simulate(starts, [*groups, human[None]], config)
    return _prepared_from(setup, proposals, proposal_states, human_states[0], config, None)[0]


def score_token(
    scene: Scene,
    poses: np.ndarray,
    *,
    previous_poses: np.ndarray | None = None,
    config: ScoringConfig = DEFAULT_CONFIG,
    prepared: PreparedToken | None = None,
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
        prepared: ``prepare_token(scene)`` to reuse PDM-Closed and the human log across
            planners (None: computed here).
        timings: optional dict accumulating CPU seconds per stage (benchmarks).
    Returns:
        the row; ``valid`` False with ``error`` set when the token cannot be scored.
    """
    return _score_chunk([scene], [poses], [previous_poses], [prepared], config, timings)[0]


def score_tokens(
    scenes: Sequence[Scene],
    plans: Sequence[np.ndarray],
    *,
    previous_plans: Sequence[np.ndarray | None] | None = None,
    prepared: Sequence[PreparedToken | None] | None = None,
    config: ScoringConfig = DEFAULT_CONFIG,
    batch_size: int = 32,
    progress: bool = True,
    timings: dict[str, float] | None = None,
) -> list[TokenScore]:
    """Score a split: bad tokens come back invalid, the rest are scored.

    Tokens are processed in chunks of ``batch_size`` whose simulations (PDM-Closed
    proposals, human logs, plans) run in one batched loop; results equal
    ``score_token`` one by one. ``scenes[i]`` may be None where ``prepared[i]`` is given
    (e.g. read from a metric cache).
    """
    count = len(scenes)
    if len(plans) != count:
        raise ValueError(f"{len(plans)} plans for {count} scenes; give one plan per scene")
    previous = list(previous_plans) if previous_plans is not None else [None] * count
    ready = list(prepared) if prepared is not None else [None] * count
    if len(previous) != count or len(ready) != count:
        raise ValueError(
            f"{len(previous)} previous plans and {len(ready)} prepared tokens for {count} scenes"
        )
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    rows: list[TokenScore] = []
    chunks = range(0, count, batch_size)
    for begin in tqdm(
        chunks, desc="EPDMS", disable=not progress or count <= batch_size, leave=False
    ):
        end = min(begin + batch_size, count)
        rows += _score_chunk(
            scenes[begin:end],
            plans[begin:end],
            previous[begin:end],
            ready[begin:end],
            config,
            timings,
        )
    return rows


def score_candidates(
    prepared: PreparedToken,
    plans: np.ndarray,
    *,
    previous_plans: np.ndarray | None = None,
    config: ScoringConfig = DEFAULT_CONFIG,
    batch_size: int = 512,
    timings: dict[str, float] | None = None,
) -> list[TokenScore]:
    """EPDMS rows of many candidate plans of one token against its prepared reference.

    Only the plans are simulated and scored (in batches of ``batch_size`` rows); PDM-Closed
    and the human log come from ``prepared`` (``prepare_token`` or a metric cache on disk,
    ``eval.metric_cache.MetricCache.prepared``). Row i equals
    ``score_token(scene, plans[i], previous_poses=previous_plans[i], prepared=prepared)``
    field by field: each plan's EP is normalised against the PDM-Closed reference alone,
    as when it is scored by itself (continuous values agree to ~1e-12: a batch of plans is
    simulated with other float rounding than one plan, as in ``score_tokens``). Use it to
    score a trajectory vocabulary per token.

    Args:
        prepared: the token's planner-independent part.
        plans: (N, 8, 3) x, y [m], heading [rad] at 0.5 ... 4.0 s in the ego rear-axle
            frame at t = 0.
        previous_plans: (N, 8, 3) each plan's counterpart 0.5 s earlier (ego frame at
            t = -0.5 s), for EC; None (or a token without 0.5 s of history) drops EC.
        config: the constants ``prepared`` was built with.
        batch_size: plans simulated and scored at once (memory ~ 50 kB per plan).
        timings: optional dict accumulating CPU seconds per stage.
    Returns:
        one valid ``TokenScore`` per plan, in order.
    Raises:
        ValueError naming the first malformed plan (shape or non-finite values).
    """
    plans = np.asarray(plans, dtype=np.float64)
    shape = (config.num_plan_poses, 3)
    for name, value in (("plans", plans), ("previous_plans", previous_plans)):
        if value is None:
            continue
        value = np.asarray(value, dtype=np.float64)
        if value.ndim != 3 or value.shape[1:] != shape or len(value) != len(plans):
            raise ValueError(
                f"{name} has shape {value.shape}, expected ({len(plans)}, {shape[0]}, 3) "
                "poses (x, y, heading) per plan"
            )
        bad = np.flatnonzero(~np.isfinite(value).all(axis=(1, 2)))
        if len(bad):
            raise ValueError(f"{name}[{bad[0]}] contains NaN or inf ({len(bad)} plans do)")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if prepared.previous_start is None:
        previous_plans = None
    previous = None if previous_plans is None else np.asarray(previous_plans, np.float64)
    rows: list[TokenScore] = []
    for begin in range(0, len(plans), batch_size):
        chunk = plans[begin : begin + batch_size]
        clock = stage_clock(timings)
        count = len(chunk)
        references = [_reference_poses_many(prepared.start, chunk, config)]
        starts = [np.broadcast_to(prepared.start, (count, NUM_STATE))]
        if previous is not None:
            references.append(
                _reference_poses_many(
                    prepared.previous_start, previous[begin : begin + batch_size], config
                )
            )
            starts.append(np.broadcast_to(prepared.previous_start, (count, NUM_STATE)))
        references = [np.concatenate(references)]
        simulated = simulate(np.concatenate(starts), references, config)[0]
        _tick(timings, "simulation", clock)
        agent_states = simulated[:count]
        previous_states = simulated[count:] if previous is not None else None
        rows += _finish(prepared, chunk, agent_states, previous_states, config, timings)
    return rows


def _reference_poses_many(
    start: np.ndarray, poses: np.ndarray, config: ScoringConfig
) -> np.ndarray:
    """(N, 41, 3) world references of planner outputs (N, 8, 3) from the state ``start``."""
    return plan_to_reference(
        start[[State.X, State.Y, State.HEADING]],
        poses,
        np.asarray(config.plan_times),
        config.dt,
        config.num_steps,
    )


def pdm_closed_plan(scene: Scene, config: ScoringConfig = DEFAULT_CONFIG) -> np.ndarray:
    """PDM-Closed as a planner: its selected trajectory as 8 poses (x, y, heading) at
    0.5 ... 4.0 s in the ego rear-axle frame, like a planner's output. (8, 3) float64."""
    validate_scene(scene, config.horizon)
    start = start_state(scene.ego, 0.0, config)
    tracks = scoring_tracks(scene.objects, start, config)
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
    "PreparedToken",
    "epdms",
    "human_filter",
    "invalid_rows",
    "pdm_closed_plan",
    "prepare_token",
    "score_candidates",
    "score_token",
    "score_tokens",
]
