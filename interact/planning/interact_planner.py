"""The INTERACT planner (paper Sec. III): anchors -> anchor-conditioned prediction -> per-anchor
trust-region iCEM -> argmax selection."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from interact.core.control import LQRConfig, track
from interact.core.dynamics import rollout, state_from_ego, trajectory_from_states
from interact.core.geometry import interpolate_polyline, project_to_polyline
from interact.core.timing import DT
from interact.core.types import Scene, Trajectory, VehicleParams
from interact.planning.anchors import AnchorConfig, AnchorSet, generate_anchors, speed_profile
from interact.planning.cem import CEMConfig, refine
from interact.planning.paths import current_lane
from interact.planning.pdm_closed import braking_fallback
from interact.planning.result import PlanResult
from interact.planning.score import (
    ScoreConfig,
    ScoreTerms,
    ScoringContext,
    build_context,
    score_continuous,
    score_discrete,
)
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


class InteractPlanner:
    """``plan(scene) -> PlanResult``. The predictor is any ``Predictor`` (default constant velocity;
    the learned anchor-conditioned model plugs in the same way)."""

    name = "interact"

    def __init__(self, config: InteractConfig | None = None, predictor: Predictor | None = None,
                 vehicle: VehicleParams | None = None):
        self.config = config if config is not None else InteractConfig()
        self.predictor = predictor if predictor is not None else ConstantVelocityPredictor()
        self.vehicle = vehicle
        self._cv = ConstantVelocityPredictor()

    def plan(self, scene: Scene) -> PlanResult:
        if self.vehicle is not None:  # one vehicle for dynamics and scoring alike
            scene = replace(scene, vehicle=self.vehicle)
        scene.validate()  # invalid input is the caller's error: raise InvalidSceneError
        vehicle = scene.vehicle
        t_start = time.perf_counter()
        try:
            return self._plan(scene, vehicle, t_start)
        except Exception as exc:  # noqa: BLE001 - the planner must always return a feasible plan
            trajectory = braking_fallback(scene, vehicle, steps=self.config.output_steps)
            empty = np.zeros((0, self.config.anchors.horizon + 1, 7))
            return PlanResult(
                trajectory=trajectory, selected=-1, anchors=empty, refined=empty, predictions=None, scores={},
                timings_ms={"total": 1e3 * (time.perf_counter() - t_start)}, fell_back=True,
                error=f"{type(exc).__name__}: {exc}",
            )

    def _plan(self, scene: Scene, vehicle: VehicleParams, t_start: float) -> PlanResult:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, scene.timestep])
        state0 = state_from_ego(scene.ego)
        u_min, u_max = np.asarray(cfg.cem.u_min), np.asarray(cfg.cem.u_max)
        here = current_lane(scene)
        norm = progress_normaliser(scene, cfg.anchors, here)
        timings: dict[str, float] = {}

        # 1. Anchors, ranked against an ego-independent constant-velocity forecast.
        t = time.perf_counter()
        cv = self._cv.predict(scene, state0[None, None], cfg.prediction_horizon, rng)
        rank_ctx = build_context(scene, cv, cfg.score)
        if cfg.use_anchors:
            anchors = generate_anchors(
                scene, lambda x: self._terms(x, rank_ctx, norm).total, cfg.anchors, u_min, u_max, vehicle, cfg.lqr,
                here,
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
            result = refine(
                state0, anchors.controls, anchors.states, anchor_terms.total[:, 0],
                lambda x: self._terms(x, ctx, norm).total, weights, vehicle, cfg.cem, rng,
            )
            refined, refined_u, history = result.states, result.controls, result.history
            samples_xy, elite_mask = result.samples_xy, result.elite_mask
        else:
            refined, refined_u, history = anchors.states, anchors.controls, None
            samples_xy = elite_mask = None
        timings["refinement"] = _ms(t)

        # 4. Selection: argmax of each refined plan's score under its own anchor's prediction (Eq. 11).
        t = time.perf_counter()
        terms = self._terms(refined[:, None], ctx, norm)
        total = terms.total[:, 0]
        selected = int(np.argmax(total))
        # Admissibility is judged by the discrete PDM score: the continuous surrogate is positive by design.
        emergency = cfg.brake_when_inadmissible and not np.any(score_discrete(refined[:, None], ctx, norm).total > 0)
        if emergency:
            trajectory = braking_fallback(scene, vehicle, steps=cfg.output_steps, decel=cfg.emergency_decel,
                                          lqr=cfg.lqr)
        else:
            trajectory = extend_plan(refined[selected], refined_u[selected], anchors.paths[selected],
                                     cfg.output_steps, vehicle, cfg.lqr)
        timings["selection"] = _ms(t)
        timings["total"] = _ms(t_start)

        scores = {name: values[:, 0] for name, values in terms.as_dict().items()}
        scores["anchor_total"] = anchor_terms.total[:, 0]
        return PlanResult(
            trajectory=trajectory, selected=selected, anchors=anchors.states, refined=refined,
            predictions=prediction, scores=scores, timings_ms=timings,
            extras={"anchor_labels": anchors.labels, "trust_weights": weights, "cem_history": history,
                    "progress_norm_m": norm, "num_candidates": len(anchors.candidate_scores),
                    "emergency_brake": bool(emergency),
                    "cem_samples_xy": samples_xy, "cem_elite_mask": elite_mask},
        )

    def _terms(self, states: np.ndarray, ctx: ScoringContext, norm: float) -> ScoreTerms:
        if self.config.continuous_score:
            return score_continuous(states, ctx, norm)
        return score_discrete(states, ctx, norm)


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
    return AnchorSet(states, controls, states[..., :3].copy(), (path,) * n,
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
