"""The INTERACT planner (paper Sec. III): anchors -> anchor-conditioned prediction -> per-anchor
trust-region iCEM -> selection.

``InteractConfig.paper()`` is the paper's literal algorithm (Eq. 11: argmax of the refined plans' continuous
score). The default ``InteractConfig()`` keeps that pipeline and adds what closed loop showed it needs, each a
switch documented at its field and measured in docs/planning.md: leader-aware anchors (``AnchorConfig``), the
selection of ``_select_strict`` (discrete PDM tiers of each candidate as the tracker executes it, stops, a
braking-aware safety forecast, a rear-gap check, comfort over the ego's past), plan consistency across the
cycles of a run (``_Memory``) and red lights as stopped objects."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from interact.core.comfort import JERK_WINDOW, comfortable
from interact.core.control import LQRConfig, track
from interact.core.dynamics import StateIndex, rollout, state_from_ego, trajectory_from_states
from interact.core.geometry import interpolate_polyline, project_to_polyline, wrap_angle
from interact.core.timing import DT
from interact.core.types import AgentType, Scene, Trajectory, VehicleParams
from interact.planning.anchors import AnchorConfig, AnchorSet, generate_anchors, route_lane_at_ego, speed_profile
from interact.planning.cem import CEMConfig, refine
from interact.planning.paths import centerline_path, current_lane
from interact.planning.pdm_closed import braking_fallback, braking_fallbacks, check_trajectory, obstacles_from
from interact.planning.result import PlanResult
from interact.planning.safety import RearGapConfig, rear_gap_ok, stops_inside_junction
from interact.planning.score import (
    ScoreConfig,
    ScoreTerms,
    ScoringContext,
    build_context,
    score_continuous,
    score_discrete,
)
from interact.planning.signals import is_signal_agent, with_signal_stops
from interact.prediction.base import Predictor
from interact.prediction.constant_velocity import ConstantVelocityPredictor


@dataclass(frozen=True)
class InteractConfig:
    """INTERACT settings. Defaults are the paper's; every ablation of Sec. IV-D is a switch."""

    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    cem: CEMConfig = field(default_factory=CEMConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    lqr: LQRConfig = field(default_factory=LQRConfig)
    use_anchors: bool = True
    """False = "w/o anchors" (Tab. II): every CEM instance starts from the hold-course controls
    (zero acceleration and steering rate) and has no trust region, as there is no intent to keep."""
    use_refinement: bool = True
    """False = "w/o refinement" (Tab. II): select among the anchors directly."""
    continuous_score: bool = True
    """False = "w/o continuous score" (Tab. II): CEM and selection use the discrete PDM score."""
    prediction_horizon: int = 50
    """Prediction steps at 0.1 s: 10 tokens x 0.5 s = 5 s; the extra second covers TTC at the end
    of the 4 s plan (Sec. IV-E)."""
    output_steps: int = 80
    """Length of the returned trajectory (8 s): the 4 s plan continued along its anchor's path at
    constant speed, so a tracker always has a reference (nuPlan/PDM output 8 s)."""
    seed: int = 0
    """Base seed; each cycle draws from ``default_rng([seed, scene.timestep])``."""
    brake_when_inadmissible: bool = True
    """When every refined plan's discrete PDM score is 0 (each collides, leaves the drivable area or drives
    against traffic under its own prediction), execute a controlled stop at ``emergency_decel`` instead of an
    arbitrary argmax among near-zero surrogate scores. Our choice: the paper does not say what happens then;
    PDM-Closed's emergency brake is the precedent (REFERENCE §2.4). Without it the ego kept rolling into a
    parked car, alternating between plans that all score 0."""
    emergency_decel: float = 4.05
    """Deceleration [m/s^2] of that stop (PDM's ``min_long_accel = -4.05``)."""
    safety_forecast: bool = True
    """Agents braking now keep braking in a second, ego-independent forecast (``ConstantVelocityPredictor(
    keep_braking=True)``) that the anchors' IDM leaders and ranking use, and under which a final candidate must
    not collide at fault to be admissible (ours: a constant-velocity forecast carries a braking leader's current
    speed on, so the gap closes faster than any plan expects; most lane-change collisions were that)."""
    safety_forecast_beside: float = 5.5
    """[m] With ``safety_forecast``, same-direction agents beside the ego or ahead in its neighbour lanes within this
    lateral distance keep braking as well (``ConstantVelocityPredictor(beside_half_width=)``; 0: only the leaders
    in the ego's lane; ours: tune lane changes 0.915 -> 0.959 on 30 runs, where the ego had crept into the side of
    a car that stopped beside it to let it in)."""
    stop_at_signals: bool = True
    """Red (and stoppable amber) lights as stopped objects at their stop lines (``planning.signals``, nuPlan /
    PDM-Closed's rule; the paper is silent, and PDM-Closed does the same here, so the comparison is fair)."""
    strict_selection: bool = True
    """Select among the refined plans, their anchors and the extra candidates (``brake_candidate``,
    ``plan_consistency``) by tiers of the discrete PDM score of what the tracker will execute: no at-fault
    collision, on the road, in direction, a safe rear gap (``rear_gap``) and TTC kept > the same without TTC >
    any positive discrete score > the rest; within the best non-empty tier, argmax of the continuous score plus
    the bonuses below (``goal_lane_bonus``, ``lane_hysteresis``, ``previous_bonus``, ``discomfort_penalty``).
    The brake rule above becomes "every candidate collides at fault" (an ego already off the road steers back).
    Ours, PDM-Closed's precedent (it selects by the discrete score); False is the paper's Eq. 11 (argmax of the
    continuous score of the refined plans)."""
    execution_consistent: bool = True
    """Judge each final candidate as the closed-loop tracker executes it (LQR + bicycle with actuator lags,
    ``control.track(..., lags=True)``, from the current state) and return the reference that was judged.
    Ours: the lag-free plan stopped 0.7 m closer to a leader than its tracked execution. The CEM samples
    themselves are scored lag-free (tracking every sample would double the refinement's cost)."""
    brake_candidate: bool = True
    """Add a controlled stop at ``emergency_decel`` along the current lane to the final candidates (ours: a
    stop that keeps clear is chosen before a plan that collides, without waiting for every plan to collide)."""
    hard_brake_decel: float = 6.0
    """Deceleration [m/s^2] of a second, harder stop among the candidates (ours; the CEM's bound): chosen only
    when nothing more comfortable keeps clear, since comfort ranks below safety in the tiers."""
    comfort_brake: tuple[float, float] | None = (3.8, 6.0)
    """(deceleration [m/s^2], jerk [m/s^3]) of a third stop among the candidates (``brake_candidate``), its
    deceleration ramped in from the ego's current acceleration at that jerk (``pdm_closed._braking_speeds``; ours;
    None: off). Tracked with the actuator lags, the ``emergency_decel`` step overshoots to -4.1..-4.5 m/s^2 from
    12-15 m/s and breaks nuPlan's comfort bounds (-4.05 m/s^2, 4.13 m/s^3); (3.8, 6.0) stays within them from 8-15
    m/s, braking at -1, 0 or +1 m/s^2, and stops 1.2-4.2 m later than the step
    (``tests/test_pdm_closed.py::test_a_jerk_limited_stop_executes_within_the_comfort_bounds_where_the_step_does_not``).
    Measured together with ``ttc_tier_max_decel`` (docs/planning.md)."""
    junction_stop_penalty: float = 0.0
    """Subtracted from the selection key of a candidate that stops inside a junction connector the ego has not
    entered yet (``safety.stops_inside_junction``; gap acceptance, ours; 0: off): among the plans of the best tier,
    waiting at the entry beats creeping in and stopping in the conflict zone. Off: 0.1 moved 18 tune
    unprotected turns from 0.977 to 0.975 (after the lane-raster fix the ego no longer stalls inside the junction
    often enough for it to matter)."""
    ttc_tier_max_decel: float = 4.05
    """[m/s^2] While some admissible candidate loses the TTC, a candidate whose execution brakes harder than this
    does not earn the TTC tier of ``strict_selection`` (``selection_tiers``; ours; inf: off): keeping a predicted TTC
    only by a hard stop broke the comfort bound, while the TTC violation the constant-velocity forecast of a
    crossing pedestrian predicted did not happen. With ``comfort_brake`` (a stop within the bound that can keep the
    TTC), on the 180 tune runs of docs/planning.md: mean 0.878 -> 0.879, jaywalker 0.988 -> 0.997, no at-fault
    collision either way. Applied to every candidate (before the rule above and the comfortable stop existed) it
    gave 30 tune jaywalker runs 0.988 -> 0.996 and the full cv benchmark all 0.807 -> 0.814 (jaywalker 0.989 ->
    0.998, comfort 0.95 -> 0.97; docs/results/bench-v8-cv), but it also demoted the plans that brake for a tight
    turn when no TTC is at stake, and the ego took the constructed 10 m-radius junction turn 1.9 m/s faster, its box
    9 cm over the lane edge
    (``tests/test_planner_closed_loop.py::test_junction_turn_stays_on_the_road_and_in_direction``).
    ``selection_tiers`` therefore applies it only while some admissible candidate loses the TTC."""
    rear_gap: RearGapConfig | None = field(default_factory=RearGapConfig)
    """Rear-gap check of lane-change candidates (``interact.planning.safety``); None disables it (ours)."""
    plan_consistency: bool = True
    """Keep state across the consecutive cycles of one run (reset when the timestep does not follow on, or by
    ``reset()``): the previous plan, shifted by one step, is a final candidate, and the CEM instance whose
    anchor follows the previous plan's lane starts from the previous refined controls shifted by one step
    (iCEM's warm start, shift + repeat the last control). Ours: plans re-drawn from scratch switched target
    lanes 19-22 times per failing run."""
    lane_hysteresis: float = 0.03
    """Bonus added to the selection key of candidates on the previous plan's lane (ours; with
    ``plan_consistency``): a new lane has to be better by this much of the continuous score."""
    goal_lane_bonus: float = 0.1
    """Added to the selection key per lane a candidate's path brings the ego closer to the route (goal) lane beside
    it, subtracted per lane away, while the ego's lane is off the route (ours; on the route, leaving it to pass an
    obstacle costs nothing extra: the continuous progress term's lateral pull, 1 m per m, is worth ~0.02 of
    the score for a whole lane, too little to give up speed for a gap, so the ego stayed in its ending lane until
    the gaps were gone). With ``one_lane_at_a_time`` a path gains at most one lane."""
    skip_closed_route_lane: bool = True
    """No ``goal_lane_bonus`` toward a route lane that static objects (cones, barriers) close within
    ``output_steps`` of driving (``bonus_target``, ``static_ahead_on_lane``; ours): in a construction zone whose
    cones close the route lane, the ego has left the route to pass them, and the bonus pulled its plans back
    toward the cones."""
    discomfort_penalty: float = 0.3
    """Subtracted from the selection key of a candidate whose executed trajectory, after the ego's last
    ``comfort_history_steps`` states, breaks a discrete comfort bound (ours: comfort is a preference below the
    safety tiers; one jerk anywhere costs a run its whole comfort term, 2/16 of the score, while a cycle of a slower
    plan costs a little progress). 0.3 instead of 0.1, on the 180 tune runs of docs/planning.md: unprotected-turn
    0.968 -> 0.972 (comfort breaks 4 -> 3), every other type unchanged."""
    comfort_history_steps: int = 15
    """Ego states of past cycles (with ``plan_consistency``) prepended to each candidate for its comfort, judged by
    nuPlan's closed-loop comfort metric itself (``interact.core.comfort``; ours: the jerk of switching plans
    happens where the past meets the candidate, invisible to the PDM score's 4 s window); 0 uses the PDM score's
    comfort term of the candidate alone."""
    previous_blend_steps: int = 10
    """Steps [0.1 s] over which the previous plan, re-timed to the ego (``shifted``), is blended onto the ego's pose
    (ours; with ``plan_consistency``); 0: not blended. Blending every cycle hides the ego's lateral offset from the
    plan from the tracker (the blended reference starts at the ego, and the one command executed per cycle sees no
    error; ``tests/test_closed_loop_parts.py``): in tune lane change s2006 the ego drove parallel to its plan 0.5 m
    off for seconds, and without the blend the lateral part of its 2 s plan error fell from 0.64 to 0.25 m. Kept at
    10 all the same: over the 180 tune runs of docs/planning.md 0 left the mean 2 s error at 0.64-0.65 m, cost the
    lane changes 0.959 -> 0.945 and two more comfort breaks, and in the constructed junction turn the ego kept an
    early plan that cut the corner."""
    previous_bonus: float = 0.01
    """Bonus added to the selection key of the previous plan itself (ours; with ``plan_consistency``): a plan
    is kept unless another in its tier is better by this much."""
    consistency_weight: float = 0.01
    """[1/m] subtracted from the selection key per metre of mean distance between a candidate's executed positions
    and the previous plan's over the next ``consistency_steps`` (ours; with ``plan_consistency``; Apollo-style
    consistency cost): a plan that differs a lot from the one being executed has to be that much better, so the
    ego does not alternate between intents that score alike."""
    consistency_steps: int = 20
    """Steps [0.1 s] over which ``consistency_weight`` compares a candidate with the previous plan (2 s, the plan
    consistency metric's horizon)."""

    @classmethod
    def paper(cls) -> InteractConfig:
        """The paper's literal algorithm (Sec. III): Eq. 1-2 anchors, lag-free plans, Eq. 11 selection, no brake,
        no rear check, no memory between cycles."""
        return cls(anchors=AnchorConfig.paper(), brake_when_inadmissible=False, strict_selection=False,
                   safety_forecast=False,
                   execution_consistent=False, brake_candidate=False, rear_gap=None, plan_consistency=False,
                   lane_hysteresis=0.0, previous_bonus=0.0, goal_lane_bonus=0.0, discomfort_penalty=0.0,
                   consistency_weight=0.0, comfort_brake=None, ttc_tier_max_decel=float("inf"))


@dataclass(frozen=True)
class _Memory:
    """What ``plan_consistency`` keeps from one cycle to the next: the cycle's timestep, the returned trajectory,
    the lane its path follows, the refined controls (T, 2) when a refined plan was selected, and the ego's recent
    states (for the comfort of what has been and will be executed)."""

    timestep: int
    trajectory: Trajectory
    lane_id: str | None
    controls: np.ndarray | None
    past: np.ndarray
    """(H, 7) the ego's states of the last H cycles, oldest first, the current cycle's last."""


class InteractPlanner:
    """``plan(scene) -> PlanResult``. The predictor is any ``Predictor`` (default constant velocity;
    the learned anchor-conditioned model plugs in the same way). With ``plan_consistency`` the planner keeps
    the previous cycle (``_Memory``) while timesteps follow on; ``reset()`` forgets it (a new run)."""

    name = "interact"

    def __init__(self, config: InteractConfig | None = None, predictor: Predictor | None = None,
                 vehicle: VehicleParams | None = None):
        self.config = config if config is not None else InteractConfig()
        self.predictor = predictor if predictor is not None else ConstantVelocityPredictor()
        self.vehicle = vehicle
        self._cv = ConstantVelocityPredictor(keep_braking=self.config.safety_forecast,
                                             beside_half_width=self.config.safety_forecast_beside)
        self._memory: _Memory | None = None

    def reset(self) -> None:
        """Forget the previous cycle (call between runs; a non-consecutive timestep does it too)."""
        self._memory = None

    def plan(self, scene: Scene) -> PlanResult:
        if self.vehicle is not None:  # one vehicle for dynamics and scoring alike
            scene = replace(scene, vehicle=self.vehicle)
        scene.validate()  # invalid input is the caller's error: raise InvalidSceneError
        vehicle = scene.vehicle
        t_start = time.perf_counter()
        memory = self._memory
        if memory is not None and memory.timestep + 1 != scene.timestep:
            memory = None
        self._memory = None
        try:
            result = self._plan(scene, vehicle, t_start, memory)
            check_trajectory(result.trajectory)  # a non-finite plan is no plan: the fallback below instead
            return result
        except Exception as exc:  # noqa: BLE001 - the planner must always return a feasible plan
            self._memory = None  # a failed cycle's plan must not warm-start the next one
            trajectory = braking_fallback(scene, vehicle, steps=self.config.output_steps)
            empty = np.zeros((0, self.config.anchors.horizon + 1, 7))
            return PlanResult(
                trajectory=trajectory, selected=-1, anchors=empty, refined=empty, predictions=None, scores={},
                timings_ms={"total": 1e3 * (time.perf_counter() - t_start)}, fell_back=True,
                error=f"{type(exc).__name__}: {exc}",
            )

    def _plan(self, scene: Scene, vehicle: VehicleParams, t_start: float, memory: _Memory | None) -> PlanResult:
        cfg = self.config
        if cfg.stop_at_signals:
            scene = with_signal_stops(scene, vehicle)  # red lights are stopped objects (nuPlan / PDM)
        rng = np.random.default_rng([cfg.seed % 2**64, scene.timestep % 2**64])  # identity for seeds, steps >= 0
        state0 = state_from_ego(scene.ego)
        u_min, u_max = np.asarray(cfg.cem.u_min), np.asarray(cfg.cem.u_max)
        here = current_lane(scene)
        try:  # one look-up for the anchors' paths and the goal-lane bonus
            route_lane = route_lane_at_ego(scene)
        except KeyError:
            route_lane = None
        norm = progress_normaliser(scene, cfg.anchors, here)
        timings: dict[str, float] = {}

        # 1. Anchors, ranked against an ego-independent constant-velocity forecast.
        t = time.perf_counter()
        cv_steps = max(cfg.prediction_horizon, cfg.anchors.idm_steps)
        cv = self._cv.predict(scene, state0[None, None], cv_steps, rng)  # braking agents keep braking (safety)
        rank_ctx = build_context(scene, cv, cfg.score)
        if cfg.use_anchors:
            anchors = generate_anchors(
                scene, lambda x: self._terms(x, rank_ctx, norm).total, cfg.anchors, u_min, u_max, vehicle, cfg.lqr,
                here, obstacles=obstacles_from(scene, cv, vehicle),
                admissible_fn=lambda x: score_discrete(x, rank_ctx, norm).multiplicative[0] >= 1.0,
                route_lane=route_lane,
            )
        else:
            anchors = hold_course_anchors(state0, cfg.anchors, vehicle)
        timings["anchors"] = _ms(t)

        # 2. One prediction per anchor: agents react to each intent (Eq. 4-5).
        t = time.perf_counter()
        prediction = self.predictor.predict(scene, anchors.states, cfg.prediction_horizon, rng)
        ctx = build_context(scene, prediction, cfg.score)
        timings["prediction"] = _ms(t)

        # 3. Trust-region refinement of every anchor against its own prediction (Eq. 6-10).
        t = time.perf_counter()
        anchor_terms = self._terms(anchors.states[:, None], ctx, norm)
        collides = anchor_terms.no_collision[:, 0] < 1.0
        weights = np.where(collides | (not cfg.use_anchors), 0.0, cfg.cem.trust_region_weight)
        if cfg.use_refinement:
            start_u = warm_start(anchors, memory, cfg.anchors.horizon) if cfg.plan_consistency else None
            result = refine(
                state0, anchors.controls, anchors.states, anchor_terms.total[:, 0],
                lambda x: self._terms(x, ctx, norm).total, weights, vehicle, cfg.cem, rng, initial_mean=start_u,
            )
            refined, refined_u, history = result.states, result.controls, result.history
            samples_xy, elite_mask = result.samples_xy, result.elite_mask
        else:
            refined, refined_u, history = anchors.states, anchors.controls, None
            samples_xy = elite_mask = None
        timings["refinement"] = _ms(t)

        # 4. Selection.
        t = time.perf_counter()
        if cfg.strict_selection:
            safety_ctx = rank_ctx if cfg.safety_forecast and np.any(self._cv.braking(scene) < 0.0) else None
            choice = self._select_strict(scene, state0, anchors, refined, refined_u, ctx, prediction, norm, here,
                                         memory, safety_ctx, route_lane)
        else:
            choice = self._select_paper(scene, anchors, refined, refined_u, ctx, norm)
        trajectory, selected, terms, emergency = choice.trajectory, choice.selected, choice.terms, choice.emergency
        if cfg.plan_consistency:
            past = state0[None] if memory is None else np.concatenate([memory.past, state0[None]])
            self._memory = _Memory(scene.timestep, trajectory, choice.lane_id, choice.controls,
                                   past[max(len(past) - cfg.comfort_history_steps, 0):])
        timings["selection"] = _ms(t)
        timings["total"] = _ms(t_start)

        scores = {name: values[:, 0] for name, values in terms.as_dict().items()}
        scores["anchor_total"] = anchor_terms.total[:, 0]
        return PlanResult(
            trajectory=trajectory, selected=selected, anchors=anchors.states, refined=refined,
            predictions=prediction, scores=scores, timings_ms=timings,
            extras={"anchor_labels": anchors.labels, "trust_weights": weights, "cem_history": history,
                    "progress_norm_m": norm, "num_candidates": len(anchors.candidate_scores),
                    "emergency_brake": bool(emergency), "selected_candidate": choice.kind,
                    "candidates": choice.candidates,
                    "cem_samples_xy": samples_xy, "cem_elite_mask": elite_mask},
        )

    def _select_paper(self, scene: Scene, anchors: AnchorSet, refined: np.ndarray, refined_u: np.ndarray,
                      ctx: ScoringContext, norm: float) -> _Choice:
        """Eq. 11: argmax of each refined plan's score under its own anchor's prediction; the optional brake when
        no refined plan has a positive discrete score."""
        cfg = self.config
        terms = self._terms(refined[:, None], ctx, norm)
        selected = int(np.argmax(terms.total[:, 0]))
        # Admissibility is judged by the discrete PDM score: the continuous surrogate is positive by design.
        emergency = cfg.brake_when_inadmissible and not np.any(score_discrete(refined[:, None], ctx, norm).total > 0)
        if emergency:
            trajectory = braking_fallback(scene, scene.vehicle, steps=cfg.output_steps, decel=cfg.emergency_decel,
                                          lqr=cfg.lqr)
        else:
            trajectory = extend_plan(refined[selected], refined_u[selected], anchors.paths[selected],
                                     cfg.output_steps, scene.vehicle, cfg.lqr)
        return _Choice(trajectory, selected, terms, bool(emergency), "refined", _lane(anchors, selected),
                       refined_u[selected], ())

    def _select_strict(self, scene: Scene, state0: np.ndarray, anchors: AnchorSet, refined: np.ndarray,
                       refined_u: np.ndarray, ctx: ScoringContext, prediction, norm: float, here: str,
                       memory: _Memory | None, safety_ctx: ScoringContext | None = None,
                       route_lane: str | None = None) -> _Choice:
        """Tiered selection by the discrete PDM score of the executed candidates (``InteractConfig.strict_selection``).

        Candidates: the N refined plans (as extended 8 s references), their N anchors (their references), the
        previous plan re-timed to the ego (``plan_consistency``, ``shifted``) and the controlled stops
        (``brake_candidate``). Each is tracked from ``state0`` (with the tracker's lags when
        ``execution_consistent``) and scored under the prediction of its own anchor (the extra candidates under
        that of the anchor nearest to them); the tiers, keys and the emergency rule are ``strict_selection``'s."""
        cfg, vehicle = self.config, scene.vehicle
        n, horizon, steps = len(refined), cfg.anchors.horizon, cfg.output_steps
        plans = [extend_plan(refined[i], refined_u[i], anchors.paths[i], steps, vehicle, cfg.lqr) for i in range(n)]
        plans += [reference_trajectory(anchors.references[i, : steps + 1], state0[:3]) for i in range(n)]
        kinds = ["refined"] * n + ["anchor"] * n
        lanes = [_lane(anchors, i) for i in range(n)] * 2
        controls: list[np.ndarray | None] = [refined_u[i] for i in range(n)] + [None] * n
        if memory is not None:
            plans.append(shifted(memory.trajectory, state0[:3], cfg.previous_blend_steps))
            kinds.append("previous")
            lanes.append(memory.lane_id)
            controls.append(None)
        if cfg.brake_candidate:
            decels, jerks = (cfg.emergency_decel, cfg.hard_brake_decel), (np.inf, np.inf)
            if cfg.comfort_brake is not None:
                decels, jerks = (*decels, cfg.comfort_brake[0]), (*jerks, cfg.comfort_brake[1])
            stops = braking_fallbacks(scene, vehicle, steps, decels, cfg.lqr, lane_id=here, jerks=jerks)
            plans += stops
            kinds += ["brake"] * len(stops)
            lanes += [here] * len(stops)
            controls += [None] * len(stops)
        poses = np.stack([p.poses[: steps + 1] for p in plans])
        if cfg.execution_consistent:
            _, executed = track(state0, poses, vehicle, cfg.lqr, num_steps=horizon, lags=True)
        else:  # the plans as planned: refined and anchor states lag-free, the extras tracked lag-free
            _, executed = track(state0, poses, vehicle, cfg.lqr, num_steps=horizon)
            executed[:n], executed[n: 2 * n] = refined, anchors.states
        rows = np.concatenate([np.arange(n), np.arange(n),
                               _nearest_rows(executed[2 * n:], anchors.states)]).astype(int)
        # Row k of the (N, 2 + E) batch: refined plan k, anchor k, then the E extras (each read in its own row).
        extras = executed[2 * n:]
        grid = np.concatenate([executed[:n, None], executed[n: 2 * n, None],
                               np.broadcast_to(extras[None], (n, *extras.shape))], axis=1)
        column = np.concatenate([np.zeros(n), np.ones(n), 2 + np.arange(len(extras))]).astype(int)
        discrete = score_discrete(grid, ctx, norm)
        continuous = self._terms(grid, ctx, norm)
        pick = (rows, column)
        count = len(plans)
        admissible = discrete.multiplicative[pick] >= 1.0
        if cfg.rear_gap is not None:
            admissible &= rear_gap_ok(executed, rows, prediction, scene, vehicle, cfg.rear_gap,
                                      lane_heading=lane_heading_at_ego(scene, here))
        if safety_ctx is not None:  # no at-fault collision with braking agents that keep braking either
            admissible &= score_discrete(executed[None], safety_ctx, norm).no_collision[0] >= 1.0
        tier = selection_tiers(admissible, discrete.ttc[pick] >= 1.0, discrete.total[pick] > 0.0,
                               executed[:, :, StateIndex.ACCEL].min(axis=-1), cfg.ttc_tier_max_decel)
        comfort_ok = discrete.comfort[pick] >= 1.0
        if cfg.comfort_history_steps > 0:
            # nuPlan's run-level comfort filters over the ego's past joined to each executed candidate. The filters
            # see only one side of the window's ends: its last half filter length is left out, and so is its first
            # unless the past reaches back to the run's first step, where the metric has the same edge.
            past = state0[None][:0] if memory is None else memory.past
            joined = np.concatenate([np.broadcast_to(past[None], (count, *past.shape)), executed], axis=1)
            edge = JERK_WINDOW // 2
            first = 0 if scene.timestep - len(past) <= 0 else edge
            comfort_ok = comfortable(joined, ctx.dt, vehicle.rear_axle_to_center, first, -edge)
        key = continuous.total[pick] - cfg.discomfort_penalty * ~comfort_ok
        if cfg.junction_stop_penalty > 0.0:
            key -= cfg.junction_stop_penalty * stops_inside_junction(executed, scene.map, vehicle)
        if cfg.goal_lane_bonus > 0.0:
            target = bonus_target(scene, here, route_lane, steps * DT if cfg.skip_closed_route_lane else None)
            if target is not None:
                key += cfg.goal_lane_bonus * lanes_gained(scene, here, lanes, target)
        if memory is not None:
            key += cfg.lane_hysteresis * np.array([lane is not None and lane == memory.lane_id for lane in lanes])
            key += cfg.previous_bonus * np.array([kind == "previous" for kind in kinds])
            if cfg.consistency_weight > 0.0:
                ahead = executed[:, 1: cfg.consistency_steps + 1, :2]
                deviation = np.linalg.norm(ahead - ahead[kinds.index("previous")], axis=-1).mean(axis=-1)
                key -= cfg.consistency_weight * deviation
        best_tier = tier.max()
        key = np.where(tier == best_tier, key, -np.inf)
        chosen = int(np.argmax(key))
        # Every candidate collides at fault under its prediction: stop (PDM's emergency brake). Being off the
        # road does not trigger it: the continuous drivable-area term steers back instead.
        emergency = bool(cfg.brake_when_inadmissible and np.all(discrete.no_collision[pick] <= 0.0))
        if emergency and "brake" in kinds:
            chosen = kinds.index("brake")
        trajectory = plans[chosen]
        if emergency and "brake" not in kinds:
            trajectory = braking_fallback(scene, vehicle, steps=steps, decel=cfg.emergency_decel, lqr=cfg.lqr)
        # The reported terms are Eq. 11's (each refined plan as planned, under its own prediction); the executed
        # candidates' tiers and keys are in the candidate table.
        terms = self._terms(refined[:, None], ctx, norm)
        selected = int(rows[chosen])
        table = tuple(zip(kinds, lanes, tier.tolist(), np.where(np.isfinite(key), key, np.nan).tolist(), strict=True))
        return _Choice(trajectory, selected, terms, emergency, kinds[chosen], lanes[chosen], controls[chosen], table)

    def _terms(self, states: np.ndarray, ctx: ScoringContext, norm: float) -> ScoreTerms:
        if self.config.continuous_score:
            return score_continuous(states, ctx, norm)
        return score_discrete(states, ctx, norm)


@dataclass(frozen=True)
class _Choice:
    """The outcome of a selection: the returned trajectory, the anchor index it belongs to, the reported terms
    (N, 1), whether the emergency brake fired, the kind of candidate (refined / anchor / previous / brake), its
    lane, its refined controls (None unless refined) and the table of all candidates."""

    trajectory: Trajectory
    selected: int
    terms: ScoreTerms
    emergency: bool
    kind: str
    lane_id: str | None
    controls: np.ndarray | None
    candidates: tuple[tuple[str, str | None, int, float], ...]
    """Per final candidate (strict selection): kind, lane, tier and selection key (NaN outside the best tier)."""


def selection_tiers(admissible: np.ndarray, ttc_kept: np.ndarray, positive: np.ndarray, min_accel: np.ndarray,
                    ttc_max_decel: float = float("inf")) -> np.ndarray:
    """(C,) tier of each final candidate in ``strict_selection``: 3 admissible (gates + rear gap) with the discrete
    TTC kept; 2 admissible; 1 inadmissible with a positive discrete score (a static-object graze); 0 the rest.
    While the TTC is at stake (some admissible candidate loses it), tier 3 also asks that the TTC be kept without
    braking harder than ``ttc_max_decel`` [m/s^2] (the executed acceleration ``min_accel`` [m/s^2] stays above
    ``-ttc_max_decel``; ``InteractConfig.ttc_tier_max_decel``): a plan that brakes hard for another reason (a tight
    turn) keeps its tier when no candidate loses the TTC."""
    if np.any(admissible & ~ttc_kept):
        ttc_kept = ttc_kept & (min_accel > -ttc_max_decel)
    return np.where(admissible, 2 + ttc_kept, np.where(positive, 1, 0)).astype(int)


def lanes_gained(scene: Scene, here: str, lanes: list[str | None], target: str | None = None) -> np.ndarray:
    """(C,) lanes by which each candidate lane is closer to the route lane beside the ego (``target``, default
    ``route_lane_at_ego``) than ``here`` is: the number of lateral (left / right neighbour) steps from ``here`` to it
    minus that from the candidate's lane; 0 for lanes without a lateral connection to it (or None)."""
    road = scene.map
    if target is None:
        try:
            target = route_lane_at_ego(scene)
        except KeyError:
            return np.zeros(len(lanes))
    steps = {target: 0}
    frontier = [target]
    while frontier:  # breadth-first over same-direction neighbours
        lane_id = frontier.pop(0)
        for other in (road.lanes[lane_id].left, road.lanes[lane_id].right):
            if other is not None and other in road.lanes and other not in steps:
                steps[other] = steps[lane_id] + 1
                frontier.append(other)
    if here not in steps:
        return np.zeros(len(lanes))
    return np.array([steps[here] - steps[lane] if lane in steps else 0.0 for lane in lanes], dtype=float)


def bonus_target(scene: Scene, here: str, route_lane: str | None, closed_within_s: float | None) -> str | None:
    """The lane ``goal_lane_bonus`` pulls toward, or None: the route lane beside the ego (``route_lane``) while the
    ego's lane ``here`` is off the route, unless (with ``closed_within_s`` [s], ``skip_closed_route_lane``) static
    objects close that route lane within that much driving (``static_ahead_on_lane``)."""
    if route_lane is None or here in scene.route.lane_ids:
        return None
    if closed_within_s is not None and static_ahead_on_lane(scene, route_lane, closed_within_s):
        return None
    return route_lane


def static_ahead_on_lane(scene: Scene, lane_id: str, seconds: float, min_distance: float = 30.0) -> bool:
    """Whether the footprint of a static agent (``AgentType.STATIC``: cones, barriers, not a red light's stop box;
    its width across the lane) overlaps lane ``lane_id`` or its successors (``paths.centerline_path``) between the
    ego's projection and ``seconds`` of driving at max(ego speed, the lane's limit) ahead (at least
    ``min_distance`` [m])."""
    agents = scene.agents
    static = (agents.types == AgentType.STATIC) & agents.valid[:, -1] & ~is_signal_agent(agents.ids)
    if not np.any(static):
        return False
    lane = scene.map.lanes[lane_id]
    ego = scene.ego
    reach = max(min_distance, seconds * max(ego.speed, lane.speed_limit or 0.0))
    s_ego = float(project_to_polyline(np.array([[ego.x, ego.y]]), lane.centerline, lane.arclength)[0][0])
    xy, s = centerline_path(scene, lane_id, s_ego + reach)
    points = np.stack([agents.x[static, -1], agents.y[static, -1]], axis=-1)
    s_obj, d_obj = project_to_polyline(points, xy, s)
    overlaps = np.abs(d_obj) < 0.5 * (float(np.min(lane.width)) + agents.width[static])
    return bool(np.any((s_obj > s_ego) & (s_obj < s_ego + reach) & overlaps))


def lane_heading_at_ego(scene: Scene, lane_id: str) -> float:
    """Heading [rad] of lane ``lane_id``'s centreline at the ego's projection onto it."""
    lane = scene.map.lanes[lane_id]
    s_ego, _ = project_to_polyline(np.array([scene.ego.x, scene.ego.y]), lane.centerline, lane.arclength)
    return float(interpolate_polyline(lane.centerline, lane.arclength, s_ego)[1])


def _lane(anchors: AnchorSet, i: int) -> str | None:
    return anchors.lane_ids[i] if anchors.lane_ids else None


def _nearest_rows(states: np.ndarray, anchor_states: np.ndarray) -> np.ndarray:
    """(C,) index of the anchor (N, T+1, 7) nearest to each candidate (C, T+1, 7) by mean position distance."""
    if len(states) == 0:
        return np.zeros(0, dtype=int)
    d = np.linalg.norm(states[:, None, :, :2] - anchor_states[None, :, :, :2], axis=-1).mean(axis=-1)
    return np.argmin(d, axis=1)


def reference_trajectory(poses: np.ndarray, start: np.ndarray | None = None, blend_steps: int = 10) -> Trajectory:
    """A ``Trajectory`` of reference poses (T+1, 3): speeds and accelerations by finite differences (the tracker
    reads only the poses). With ``start`` (the ego's rear-axle pose (3,)) and ``blend_steps`` > 0, the offset
    ``start - poses[0]`` is added with a weight falling linearly from 1 to 0 over ``blend_steps``, so the trajectory
    starts exactly at the ego and joins the reference after that many steps (1 s by default)."""
    poses = np.array(poses, dtype=float)
    if start is not None and blend_steps > 0:
        offset = np.asarray(start, dtype=float) - poses[0]
        offset[2] = wrap_angle(offset[2])
        weight = np.clip(1.0 - np.arange(len(poses)) / blend_steps, 0.0, 1.0)
        poses += weight[:, None] * offset
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T) / DT
    speed = np.append(step, step[-1]) if len(step) else np.zeros(len(poses))
    acceleration = np.append(0.0, np.diff(speed) / DT)
    return Trajectory(poses=poses.copy(), speed=speed, acceleration=acceleration)


def shifted(trajectory: Trajectory, start: np.ndarray, blend_steps: int = 0) -> Trajectory:
    """The previous cycle's trajectory continued from where the ego is now: re-timed so that its index 0 is the
    ego's projection of ``start`` (3,) on it (nominally one step on; the tracker controls speed, not position, so a
    plan kept on its own clock would run away from a lagging ego), sampled at the same dt (linear in the index,
    the last step repeated beyond the end). With ``blend_steps`` > 0 it is blended onto the ego's pose over that many
    steps (``reference_trajectory``; ``InteractConfig.previous_blend_steps``); 0 keeps the plan's own path, so the
    tracker sees the ego's lateral offset from it and corrects it."""
    poses = trajectory.poses
    xy = poses[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    s_ego = float(project_to_polyline(np.asarray(start, dtype=float)[None, :2], xy, s)[0][0]) if s[-1] > 0 else 0.0
    index = np.arange(len(s), dtype=float)
    moving = np.concatenate([[True], np.diff(s) > 1e-9])  # np.interp needs increasing arc lengths
    tau = float(np.interp(s_ego, s[moving], index[moving]))
    query = tau + index
    last = len(poses) - 1
    base = np.minimum(query, last)
    heading = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(base, index, xy[:, 0]), np.interp(base, index, xy[:, 1]),
                    np.interp(base, index, heading)], axis=-1)
    out[:, :2] += np.maximum(query - last, 0.0)[:, None] * (xy[-1] - xy[-2])
    return reference_trajectory(out, start, blend_steps)


def warm_start(anchors: AnchorSet, memory: _Memory | None, horizon: int) -> np.ndarray | None:
    """iCEM's shift warm start: the CEM mean (N, T, 2) is each anchor's controls, except for the first anchor on
    the previous plan's lane, which starts from the previous refined controls shifted by one step (the last
    control repeated). None without a previous refined plan."""
    if memory is None or memory.controls is None or memory.lane_id is None:
        return None
    matches = [i for i, lane in enumerate(anchors.lane_ids) if lane == memory.lane_id]
    if not matches:
        return None
    mean = anchors.controls.copy()
    prev = memory.controls[:horizon]
    mean[matches[0]] = np.concatenate([prev[1:], prev[-1:]])
    return mean


def _ms(t: float) -> float:
    return 1e3 * (time.perf_counter() - t)


def progress_normaliser(scene: Scene, config: AnchorConfig, here: str) -> float:
    """Distance [m] the fastest speed profile (kappa = 1 at the limit of the current lane ``here``,
    Eq. 1-2) covers over the horizon. A property of the scene alone, so a candidate's progress score
    never depends on which other candidates share its batch."""
    limit = scene.map.lanes[here].speed_limit or config.fallback_speed_limit
    _, s = speed_profile(scene.ego.speed, np.array([limit]), config.horizon, config.accel, config.decel)
    return max(float(s[0, -1]), 1.0)


def hold_course_anchors(state0: np.ndarray, config: AnchorConfig, vehicle: VehicleParams) -> AnchorSet:
    """The "w/o anchors" start: N copies of the zero-control rollout (keep speed and steering)."""
    n, horizon = config.num_anchors, config.horizon
    controls = np.zeros((n, horizon, 2))
    states = rollout(state0, controls, vehicle)
    path = straight_on_path(states[0], 100.0)
    reference = extend_plan(states[0], controls[0], path, config.reference_steps, vehicle, LQRConfig()).poses
    return AnchorSet(states, controls, np.repeat(reference[None], n, axis=0), (path,) * n,
                     ("hold-course",) * n, np.zeros(n), np.arange(n))


def straight_on_path(states: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """A path polyline (xy (P, 2), s (P,)) [m]: the positions of ``states`` (T+1, 7), then ``length`` m straight on
    along the last heading; repeated points (a standing ego) are dropped so that s is strictly increasing."""
    xy = states[:, :2]
    ahead = xy[-1] + length * np.array([np.cos(states[-1, 2]), np.sin(states[-1, 2])])
    path_xy = np.concatenate([xy, ahead[None]], axis=0)
    path_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_xy, axis=0).T))])
    keep = np.unique(path_s, return_index=True)[1]
    return path_xy[keep], path_s[keep]


def extend_plan(states: np.ndarray, controls: np.ndarray, path: tuple[np.ndarray, np.ndarray], steps: int,
                vehicle: VehicleParams, lqr: LQRConfig) -> Trajectory:
    """The plan (T+1, 7) continued to ``steps`` steps by tracking its anchor's path at the final speed."""
    horizon = states.shape[0] - 1
    extra = steps - horizon
    if extra <= 0:
        return trajectory_from_states(states[: steps + 1], controls[:steps])
    xy, s = path
    s_end, _ = project_to_polyline(states[-1:, :2], xy, s)
    v_end = max(float(states[-1, 3]), 0.0)
    s_ref = s_end[0] + v_end * DT * np.arange(extra + lqr.tracking_horizon + 1)
    pos, heading = interpolate_polyline(xy, s, s_ref)
    reference = np.concatenate([pos, heading[:, None]], axis=-1)[None]
    tail_u, tail_x = track(states[-1], reference, vehicle, lqr, num_steps=extra)
    return trajectory_from_states(np.concatenate([states, tail_x[0, 1:]]), np.concatenate([controls, tail_u[0]]))
