"""The PDM score in two forms with one structure, batched over K anchors x S samples.

Both forms score ego rear-axle state arrays ``states`` (K, S, T+1, 7) (``interact.core.dynamics``),
row k against the predicted agents of anchor k (or of the single anchor of an ego-independent
prediction), and return every term as a (K, S) array (``ScoreTerms``). The aggregation is PDM's
(REFERENCE §1.1) with nuPlan's speed-limit term added (§3.3)::

    M     = no_collision * drivable_area * driving_direction                     multiplicative gate
    W     = (w_p progress + w_ttc ttc + w_c comfort + w_sl speed_limit) / (w_p + w_ttc + w_c + w_sl)
    total = M * W,          (w_p, w_ttc, w_c, w_sl) = (5, 5, 2, 4)

``use_speed_limit=False`` drops the speed-limit term from W (PDM's own 5 / 5 / 2).

Discrete form, ``score_discrete`` (tuplan_garage ``PDMScorer``, REFERENCE §1), evaluated on the map rasters:

* ego areas per (candidate, t) from the lane polygons holding the four box corners and the centre:
  MULTIPLE_LANES (more than one polygon holds a corner and none holds all four), NON_DRIVABLE (a corner
  outside the drivable area), ONCOMING (the centre in no on-route lane);
* ``no_collision``: every box overlap of ego and agent at step t is classified in nuPlan's order (stopped
  ego; stopped track; track behind (> 150 deg); front bumper; lateral). Stopped-track and front collisions,
  and lateral ones while MULTIPLE_LANES or NON_DRIVABLE, are at fault and score 0 (agents) / 0.5 (static
  objects), min over all; a track of a not-at-fault collision is ignored afterwards by that candidate,
  tracks overlapping the ego now are ignored by all;
* ``drivable_area`` = 0 if NON_DRIVABLE at any step, else 1;
* ``driving_direction`` = 1 / 0.5 / 0 for D < 2 / < 6 / >= 6 m, D the longest run of consecutive ONCOMING
  steps summed over the centre's step lengths;
* ``progress`` = Δs⁺ M / max(Δs⁺ M) over the whole batch if that max exceeds 0.1 m, else 1 (0 where M = 0),
  with Δs⁺ = max(0, s(c_T) - s(c_0)) the arc length gained by the box centre along the route centreline;
  a fixed normaliser N (per anchor) replaces the batch max: min(1, Δs⁺ M / N);
* ``ttc`` = 0 if the ego box at step t, moved ahead at constant velocity by 0, 3, 6, 9 steps, overlaps an
  agent at step t + offset that is ahead (< 30 deg from the rear axle) or, while MULTIPLE_LANES,
  NON_DRIVABLE or in a junction, not behind; steps slower than 5e-3 m/s are skipped; a track of a hit that
  does not count is ignored afterwards by that candidate;
* ``comfort`` = 1 iff the Savitzky-Golay-filtered longitudinal acceleration, jerk magnitude, longitudinal
  jerk, yaw rate and yaw acceleration stay strictly within their bounds at every step (§1.8; the lateral
  acceleration bound is vacuous: kinematic states carry a_y = 0, as PDM's and nuPlan's do, §6);
* ``speed_limit`` = max(0, 1 - Σ_{t=1..T} max(0, v_t - v_lim(c_t)) dt / (2.23 m/s · T dt)) (nuPlan, §3.4),
  v_lim the highest limit of the lanes at the box centre, the route's limit off-lane.

Where this differs from tuplan_garage, it is for want of its inputs: polygon membership is read from the
map rasters (0.2 m cells; the drivable corners in no lane count as one extra polygon, PDM's car parks);
a track is "stopped" by its predicted speed at step t (PDM: its current speed, the same under constant
velocity); PDM's INTERSECTION layer is the junction-connector lanes; agents are read at every step
unless ``occupancy_sample_steps = 2`` reproduces PDM's 0.2 s occupancy maps; the route centreline is
projected on from its nearest vertex at 0.5 m spacing. Like PDM, a box straddling the joint of two
consecutive lanes is MULTIPLE_LANES.

Continuous form, ``score_continuous`` (paper Sec. III-C, Fig. 4): the same gate x weighted-average
structure, the same at-fault logic, ignore rules and filtered signals, with graded terms (the scales
σ, τ, m_lat, w_lat are ``ScoreConfig`` fields):

* ``no_collision`` = min over the counted (at-fault) collisions of φ + (1 - φ) exp(-p / σ_p), p the SAT
  penetration depth [m] and φ = 0 for agents, 0.5 for static objects; 1 without overlap;
* ``drivable_area`` = exp(-(δ / σ_d)^2), δ = max(0, max over steps and corners of the signed distance to
  the drivable area) [m]: 1 on the road, decreasing with the deepest off-road corner;
* ``driving_direction`` = max(0, 1 - D / 6 m), D as in the discrete form;
* ``progress`` = clip((Δs - w_lat (|d_T| - |d_0|)) / N, -1, 1) with Δs = s(c_T) - s(c_0) not clipped and d
  the lateral offset of the centre from the route (goal-lane) centreline: not gated, negative when the
  ego falls back, and pulled laterally toward the goal lane;
* ``ttc`` = min over steps t (every ``ttc_step_stride``-th) and agents of
  q = 1 - α ω (1 - h((τ - τ_lo) / (τ_hi - τ_lo))), the agent read at the same step t.
  In the ego box frame the agent centre is at (x, y); with its half extents e_lon, e_lat
  along / across the ego heading e, the bumper gap is g = x - l/2 - e_lon and the lateral clearance
  c = |y| - w/2 - e_lat; the closing speed is v_c = v_ego - u_agent . e and τ = max(g, 0) / v_c (∞ unless
  v_c > 0, so only slower agents ahead count); h(u) = 3u² - 2u³ on [0, 1]; ω = clip(1 - c / m_lat, 0, 1)
  is the corridor weight and α = clip(x / (l/2 + e_lon), 0, 1) how far the agent is ahead (1 once it is
  wholly ahead of the front bumper). q = 1 when nothing is closing;
* ``comfort`` = exp(-Σ_i max_t e_i(t) / σ_c), e_i = max(0, x_i - hi_i) / |hi_i| + max(0, lo_i - x_i) / |lo_i| the
  hinge excess of filtered signal i over its bounds, relative to the bound: 1 within all bounds;
* ``speed_limit`` as in the discrete form (it is continuous already).

Prediction step t is read for ego step t (both at the prediction's dt); steps past the prediction
horizon F (PDM's TTC reaches T + 9, so F >= T + 9 is exact) are clamped to F: the last predicted boxes
stand still.

Cost: everything candidate-independent is precomputed by ``build_context``; the pair terms run a broad
phase per (anchor, step, agent) against the whole cloud of S samples, then exact tests only on the
surviving (sample, agent) pairs; lane membership, drivable area, signed distance and speed limit are
raster look-ups. These loops over the (K, S, T+1) batch are compiled numba kernels (``score_kernels``);
numpy keeps the filters, the reductions over steps and the aggregation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial import cKDTree

from interact.core.dynamics import StateIndex
from interact.core.geometry import box_overlap_depth, interpolate_polyline
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.types import AgentType, Scene, VehicleParams
from interact.planning import score_kernels as kernels
from interact.prediction.base import Prediction


@dataclass(frozen=True)
class ScoreConfig:
    """Weights, thresholds and continuous-surrogate scales. Sources: REFERENCE_scoring_nuplan_interplan.md
    sections (§), the paper, or "chosen here" for the surrogate scales."""

    weight_progress: float = 5.0
    """PDM ``WEIGHTED_METRICS_WEIGHTS`` (§1.1) = nuPlan CLS (§3.3)."""
    weight_ttc: float = 5.0
    """§1.1 / §3.3."""
    weight_comfort: float = 2.0
    """§1.1 / §3.3."""
    weight_speed_limit: float = 4.0
    """nuPlan CLS ``speed_limit_compliance`` weight (§3.3; PDM omits the term)."""
    use_speed_limit: bool = True
    """Add nuPlan's speed-limit compliance as a weighted term (denominator 5+5+4+2); a control-space
    optimiser can exceed the limit, IDM proposals cannot (§6)."""

    driving_direction_compliance_m: float = 2.0
    """Oncoming stretch [m] below which driving direction scores 1 (§1.5)."""
    driving_direction_violation_m: float = 6.0
    """Oncoming stretch [m] from which it scores 0 (0.5 in between) (§1.5); the continuous term reaches 0 here."""
    static_collision_score: float = 0.5
    """At-fault collision score with a static object; 0 with agents (§1.3)."""
    collision_stopped_speed: float = 0.05
    """[m/s] ego / track at most this fast counts as stopped in the collision classification (§1.3)."""
    agent_behind_deg: float = 150.0
    """Track behind the ego if the angle between ego heading and rear axle -> track exceeds it (§1.3, §1.7)."""
    agent_ahead_deg: float = 30.0
    """Track ahead of the ego if that angle is below it (§1.7)."""
    ttc_offsets_steps: tuple[int, ...] = (0, 3, 6, 9)
    """Constant-velocity look-ahead of the ego box in the TTC check [steps] (§1.7)."""
    ttc_stopped_speed: float = 5e-3
    """[m/s] steps with a slower ego are skipped by the TTC check (§1.7)."""
    progress_distance_threshold: float = 0.1
    """[m] below this best (or fixed) normaliser every gated candidate gets progress 1 (§1.1)."""
    occupancy_sample_steps: int = 1
    """Agents are looked up at step ``(t // r) r``: PDM's occupancy maps exist every 2 steps (§2.6, ``r = 2``);
    1 uses the prediction at every step."""

    min_lon_accel: float = -4.05
    """[m/s^2] (§1.8)."""
    max_lon_accel: float = 2.40
    """[m/s^2] (§1.8)."""
    max_abs_jerk: float = 8.37
    """[m/s^3] jerk magnitude (§1.8)."""
    max_abs_lon_jerk: float = 4.13
    """[m/s^3] (§1.8)."""
    max_abs_yaw_rate: float = 0.95
    """[rad/s] (§1.8)."""
    max_abs_yaw_accel: float = 1.93
    """[rad/s^2] (§1.8)."""
    jerk_smoothing_window: int = 8
    """Savitzky-Golay window [steps] smoothing the acceleration before its derivative (§1.8)."""
    yaw_window: int = 5
    """Savitzky-Golay window [steps] of the yaw-rate / yaw-acceleration derivatives (§1.8)."""
    comfort_decimals: int = 8
    """PDM rounds every filtered comfort signal to this many decimals (``pdm_comfort_metrics``, §1.8;
    discrete form only)."""
    max_overspeed: float = 2.23
    """[m/s] nuPlan ``max_overspeed_value_threshold`` (§3.4)."""

    collision_depth_scale: float = 0.2
    """σ_p [m], chosen here: a 0.2 m deep at-fault overlap keeps exp(-1) of the gate, 1 m about 0.7 %."""
    offroad_scale: float = 0.5
    """σ_d [m], chosen here: Gaussian, so excursions within nuPlan's 0.3 m tolerance (§3.4) cost little
    (0.3 m -> 0.70) and 1 m off-road nearly closes the gate (0.02)."""
    ttc_time_lo: float = 0.3
    """τ_lo [s], chosen here: at or below it a closing agent in the corridor scores 0."""
    ttc_time_hi: float = 1.6
    """τ_hi [s], chosen here: from it on 1; [τ_lo, τ_hi] is centred on nuPlan's 0.95 s bound (§3.4)."""
    ttc_step_stride: int = 1
    """Continuous TTC is evaluated at every ``r``-th step (chosen here: 1, every step at 10 Hz; 2 evaluates
    it at 5 Hz, the rate of PDM's occupancy maps, §2.6, for about 0.1 ms less per CEM iteration)."""
    ttc_lateral_margin: float = 0.5
    """m_lat [m], chosen here: lateral clearance at which an agent leaves the ego's corridor."""
    comfort_scale: float = 0.2
    """σ_c, chosen here: exceeding one bound by 20 % of its value keeps exp(-1) of the comfort term."""
    progress_lateral_weight: float = 1.0
    """w_lat [m/m], chosen here: a metre closer to the route (goal lane) centreline is worth a metre of
    progress (paper Fig. 4: continuous progress pulls laterally toward the goal lane)."""
    progress_min: float = -1.0
    """Lower cap of the continuous progress term, chosen here: falling back by a whole normaliser."""
    route_spacing: float = 0.5
    """[m] chosen here: the route centreline is resampled at this spacing for the nearest-vertex
    projection (centimetre-exact on roads, like shapely's ``project`` in PDM)."""

    def __post_init__(self):
        weights = (self.weight_progress, self.weight_ttc, self.weight_comfort, self.weight_speed_limit)
        if min(weights) < 0 or self.weight_progress + self.weight_ttc + self.weight_comfort <= 0:
            raise ValueError(f"score weights must be >= 0 with a positive sum, got {weights}")
        if not 0 <= self.driving_direction_compliance_m <= self.driving_direction_violation_m:
            raise ValueError("need 0 <= driving_direction_compliance_m <= driving_direction_violation_m")
        if not self.ttc_offsets_steps or min(self.ttc_offsets_steps) < 0:
            raise ValueError(f"ttc_offsets_steps must be non-negative steps, got {self.ttc_offsets_steps}")
        if not 0 <= self.ttc_time_lo < self.ttc_time_hi:
            raise ValueError("need 0 <= ttc_time_lo < ttc_time_hi")
        if self.ttc_step_stride < 1:
            raise ValueError(f"ttc_step_stride must be >= 1, got {self.ttc_step_stride}")
        if self.occupancy_sample_steps < 1 or self.jerk_smoothing_window < 3 or self.yaw_window < 4:
            raise ValueError("need occupancy_sample_steps >= 1, jerk_smoothing_window >= 3, yaw_window >= 4")
        scales = (self.collision_depth_scale, self.offroad_scale, self.ttc_lateral_margin, self.comfort_scale,
                  self.max_overspeed, self.route_spacing)
        if min(scales) <= 0:
            raise ValueError(f"surrogate scales, max_overspeed and route_spacing must be positive, got {scales}")
        if self.progress_min > 0:
            raise ValueError(f"progress_min must be <= 0, got {self.progress_min}")


@dataclass(frozen=True, eq=False)
class ScoringContext:
    """Everything of one planning cycle that does not depend on the candidates (``build_context``).

    Agent arrays are time-major for gathering by (anchor, step, agent): ``agent_xy`` (Kp, F+1, A, 2)
    box centres [m], ``agent_heading`` (Kp, F+1, A) [rad], ``agent_velocity`` (Kp, F+1, A, 2) [m/s],
    ``agent_speed`` (Kp, F+1, A) [m/s], ``active`` (Kp, F+1, A) valid and not already collided;
    Kp is the prediction's number of anchors (K or 1). Per-agent (A,): sizes [m], ``agent_static``,
    ``agent_floor`` (the at-fault collision score: 0 agents, 0.5 static objects), ``ignored``.
    Lane look-up tables (L+1,) are indexed by raster lane index, entry -1 standing for "no lane".
    """

    config: ScoreConfig
    vehicle: VehicleParams
    dt: float
    """[s] step of the prediction and of the scored states."""
    road: RoadMap
    on_route: np.ndarray
    """(L+1,) bool: lanes of the route's roadblocks and of the roadblock chaining into its start."""
    junction: np.ndarray
    """(L+1,) bool: junction connectors (PDM's INTERSECTION layer, used by TTC)."""
    default_speed_limit: float
    """[m/s] the route's limit, used where the centre is on no lane."""
    route_xy: np.ndarray
    """(P, 2) route centreline resampled every ``route_spacing``; progress is measured along it."""
    route_s: np.ndarray
    """(P,) its arc length [m]."""
    route_tangent: np.ndarray
    """(P, 2) unit tangents."""
    route_tree: cKDTree
    agent_length: np.ndarray
    agent_width: np.ndarray
    agent_radius: np.ndarray
    """(A,) half-diagonals [m] for the broad phase."""
    agent_static: np.ndarray
    agent_floor: np.ndarray
    ignored: np.ndarray
    """(A,) tracks overlapping the ego box now (PDM ``collided_track_ids``), ignored by collision and TTC."""
    agent_xy: np.ndarray
    agent_heading: np.ndarray
    agent_velocity: np.ndarray
    agent_speed: np.ndarray
    active: np.ndarray

    @property
    def num_anchors(self) -> int:
        return self.agent_xy.shape[0]

    @property
    def horizon(self) -> int:
        """Prediction steps F."""
        return self.agent_xy.shape[1] - 1


@dataclass(frozen=True, eq=False)
class ScoreTerms:
    """Every term of the score, each (K, S). Gates and weighted terms in [0, 1] (continuous progress in
    [progress_min, 1]); ``progress_m`` the arc length [m] gained along the route (clipped at 0 in the
    discrete form); ``time_to_collision_s`` the time [s] of the first counted at-fault collision, inf if none."""

    no_collision: np.ndarray
    drivable_area: np.ndarray
    driving_direction: np.ndarray
    progress: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    speed_limit: np.ndarray
    multiplicative: np.ndarray
    weighted: np.ndarray
    total: np.ndarray
    progress_m: np.ndarray
    time_to_collision_s: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def build_context(scene: Scene, prediction: Prediction, config: ScoreConfig = ScoreConfig()) -> ScoringContext:
    """Precompute the candidate-independent parts of the score for one planning cycle.

    On-route lanes are the roadblocks (same-direction neighbours) of ``scene.route`` plus the roadblock
    of the lanes chaining into its first lane, so a centre just behind the route's start is not
    oncoming; progress is measured along the route (goal-lane) centreline.
    """
    road, vehicle, agents = scene.map, scene.vehicle, scene.agents
    if prediction.num_agents != agents.num:
        raise ValueError(f"prediction has {prediction.num_agents} agents, the scene {agents.num}")
    route = [lane_id for lane_id in scene.route.lane_ids if lane_id in road.lanes]
    if not route:
        raise ValueError(f"no lane of scene.route {scene.route.lane_ids} is in the map")

    on_route_ids = road.roadblock(route)
    entry = [p for lane_id in road.roadblock(route[:1]) for p in road.lanes[lane_id].predecessors]
    on_route_ids |= road.roadblock(entry)
    num_lanes = len(road.lanes)
    on_route = np.zeros(num_lanes + 1, dtype=bool)
    on_route[[road.lane_index[i] for i in on_route_ids]] = True
    junction = np.zeros(num_lanes + 1, dtype=bool)
    junction[:-1] = [lane.kind == LaneKind.CONNECTOR for lane in road.lanes.values()]

    xy, s = road.chain_polyline(route)
    s_new = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / config.route_spacing)) + 1))
    route_xy, route_heading = interpolate_polyline(xy, s, s_new)

    static = agents.types == AgentType.STATIC
    now = (agents.x[:, -1], agents.y[:, -1])
    overlap_now = box_overlap_depth(
        scene.ego.center_xy(vehicle), scene.ego.heading, vehicle.length, vehicle.width,
        np.stack(now, axis=-1), agents.heading[:, -1], agents.length, agents.width,
    )
    ignored = agents.valid[:, -1] & (overlap_now >= 0.0)
    # writable C copies (a prediction may hold broadcast views): the kernels compile for exactly these types
    velocity = np.array(np.moveaxis(prediction.velocity, 2, 1), dtype=float, order="C")
    return ScoringContext(
        config=config,
        vehicle=vehicle,
        dt=float(prediction.dt),
        road=road,
        on_route=on_route,
        junction=junction,
        default_speed_limit=float(road.lanes[route[0]].speed_limit),
        route_xy=route_xy,
        route_s=s_new,
        route_tangent=np.stack([np.cos(route_heading), np.sin(route_heading)], axis=-1),
        route_tree=cKDTree(route_xy),
        agent_length=np.asarray(agents.length, dtype=float),
        agent_width=np.asarray(agents.width, dtype=float),
        agent_radius=0.5 * np.hypot(agents.length, agents.width),
        agent_static=static,
        agent_floor=np.where(static, config.static_collision_score, 0.0),
        ignored=ignored,
        agent_xy=np.array(np.moveaxis(prediction.xy, 2, 1), dtype=float, order="C"),
        agent_heading=np.array(np.moveaxis(prediction.heading, 2, 1), dtype=float, order="C"),
        agent_velocity=velocity,
        agent_speed=np.hypot(velocity[..., 0], velocity[..., 1]),
        active=np.array(np.moveaxis(prediction.valid, 2, 1) & ~ignored, order="C"),
    )


def score_discrete(
    states: np.ndarray, ctx: ScoringContext, progress_norm: float | np.ndarray | None = None
) -> ScoreTerms:
    """PDM's score of ``states`` (K, S, T+1, 7) -> ``ScoreTerms`` of (K, S) (module docstring, REFERENCE §1).

    ``progress_norm=None`` normalises progress by the best gated progress of the whole batch (PDM's rule,
    used by PDM-Closed); a float or (K,) / (K, 1) array [m] is a fixed normaliser, so a candidate's score
    does not depend on the other candidates of the batch.
    """
    ego = _ego(states, ctx)
    cfg = ctx.config
    multiple, off_road = _area_flags(ctx, ego.center, ego.heading)
    oncoming = ~_lane_flags(ctx, ego.center, ctx.on_route)

    tidx = _time_index(ctx, ego.speed.shape[-1], np.zeros(1, dtype=int))[:, 0]
    triples = _broad_phase(ctx, ego.center, tidx, 0.0)
    no_collision, time_to_collision = _collisions(ego, ctx, tidx, triples, graded=False)
    drivable = np.where(off_road.any(axis=-1), 0.0, 1.0)
    stretch = _oncoming_stretch(ego.step, oncoming)
    direction = np.where(
        stretch < cfg.driving_direction_compliance_m, 1.0,
        np.where(stretch < cfg.driving_direction_violation_m, 0.5, 0.0),
    )
    gate = no_collision * drivable * direction

    s, _ = _route_coordinates(ctx, ego.center[:, :, [0, -1]])
    progress_m = np.maximum(s[..., 1] - s[..., 0], 0.0)
    progress = _normalised_progress(progress_m * gate, gate, progress_norm, cfg.progress_distance_threshold)

    in_junction = _lane_flags(ctx, states[..., :2], ctx.junction)
    ttc = _ttc_discrete(ego, ctx, multiple | off_road | in_junction)

    low, high, lo, hi = _comfort_extremes(states, ctx, rounded=True)
    comfortable = ((low > lo) & (high < hi)).all(axis=0)
    speed = _speed_limit(ego, ctx)
    return _aggregate(ctx, no_collision, drivable, direction, progress, ttc, comfortable.astype(float), speed,
                      progress_m, time_to_collision)


def score_continuous(states: np.ndarray, ctx: ScoringContext, progress_norm: float | np.ndarray) -> ScoreTerms:
    """The continuous surrogate of the PDM score of ``states`` (K, S, T+1, 7) -> ``ScoreTerms`` of (K, S).

    ``progress_norm`` [m]: a positive float or (K,) / (K, 1) array, the distance that scores progress 1.
    """
    ego = _ego(states, ctx)
    cfg = ctx.config
    norm = _norm_array(progress_norm, ego.speed.shape[0])
    if norm is None or not (norm > 0).all():
        raise ValueError(f"score_continuous needs a positive progress_norm, got {progress_norm}")

    tidx = _time_index(ctx, ego.speed.shape[-1], np.zeros(1, dtype=int))[:, 0]
    collision_triples, ttc_triples = _pair_candidates(ego, ctx, tidx)
    no_collision, time_to_collision = _collisions(ego, ctx, tidx, collision_triples, graded=True)
    excursion = _offroad_excursion(ego, ctx)
    drivable = np.exp(-((excursion / cfg.offroad_scale) ** 2))
    stretch = _oncoming_stretch(ego.step, ~_lane_flags(ctx, ego.center, ctx.on_route))
    direction = np.maximum(1.0 - stretch / cfg.driving_direction_violation_m, 0.0)

    s, d = _route_coordinates(ctx, ego.center[:, :, [0, -1]])
    progress_m = s[..., 1] - s[..., 0]
    pulled = progress_m - cfg.progress_lateral_weight * (np.abs(d[..., 1]) - np.abs(d[..., 0]))
    progress = np.minimum(np.maximum(pulled / norm, cfg.progress_min), 1.0)

    ttc = _ttc_continuous(ego, ctx, tidx, ttc_triples)
    # max_t e_i(t) of the hinge excess: with lo < hi only one hinge is open at a time and both are monotone,
    # so it is the larger hinge of the extremes of signal i (the same floating-point value)
    low, high, lo, hi = _comfort_extremes(states, ctx, rounded=False)
    excess = np.maximum(np.maximum(high - hi, 0.0) / np.abs(hi), np.maximum(lo - low, 0.0) / np.abs(lo))
    comfort = np.exp(-excess.sum(axis=0) / cfg.comfort_scale)
    speed = _speed_limit(ego, ctx)
    return _aggregate(ctx, no_collision, drivable, direction, progress, ttc, comfort, speed, progress_m,
                      time_to_collision)


# ---------------------------------------------------------------------------------------------------- helpers
@dataclass(frozen=True, eq=False)
class _Ego:
    """Per-state ego quantities, each (K, S, T+1) unless noted; ``kp`` (K,) the prediction row of each anchor."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    speed: np.ndarray
    center: np.ndarray
    """(K, S, T+1, 2) box centres [m]."""
    step: np.ndarray
    """Centre displacement [m] since the previous step, 0 at t = 0."""
    kp: np.ndarray

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """The kernels' ``ego`` argument (``score_kernels``)."""
        return self.center, self.x, self.y, self.cos, self.sin, self.speed


def _ego(states: np.ndarray, ctx: ScoringContext) -> _Ego:
    states = np.asarray(states, dtype=float)
    if states.ndim != 4 or states.shape[-1] != len(StateIndex):
        raise ValueError(f"states must be (K, S, T+1, {len(StateIndex)}), got {states.shape}")
    num_anchors, _, num_times, _ = states.shape
    if ctx.num_anchors not in (1, num_anchors):
        raise ValueError(f"prediction has {ctx.num_anchors} anchors, states {num_anchors}")
    if num_times < 4:
        raise ValueError(f"need at least 3 steps (T+1 >= 4) for the comfort filters, got T+1 = {num_times}")
    columns = (int(StateIndex.X), int(StateIndex.Y), int(StateIndex.HEADING), int(StateIndex.SPEED))
    x, y, heading, cos, sin, speed, center, step = kernels.ego_states(np.ascontiguousarray(states), columns,
                                                                      ctx.vehicle.rear_axle_to_center)
    return _Ego(x, y, heading, cos, sin, speed, center, step, _prediction_rows(ctx, num_anchors))


def _prediction_rows(ctx: ScoringContext, num_anchors: int) -> np.ndarray:
    """(K,) the prediction row of each anchor: its own, or the single one of an ego-independent prediction."""
    return np.arange(num_anchors) if ctx.num_anchors == num_anchors else np.zeros(num_anchors, dtype=np.intp)


def _agents(ctx: ScoringContext) -> tuple[np.ndarray, ...]:
    """The kernels' ``agents`` argument (``score_kernels``)."""
    return (ctx.agent_xy, ctx.agent_heading, ctx.agent_velocity, ctx.agent_speed, ctx.active, ctx.agent_length,
            ctx.agent_width, ctx.agent_radius, ctx.agent_static, ctx.agent_floor)


def _raster(ctx: ScoringContext) -> tuple:
    """The kernels' ``raster`` argument (``score_kernels``): grid, flat layers, and the index of the extra
    polygon (the "no lane" entry of the lane tables)."""
    raster = ctx.road.raster
    grid = raster.grid
    return ((float(grid.x0), float(grid.y0), float(grid.resolution), int(grid.shape[0]), int(grid.shape[1])),
            raster.lane_slots.reshape(-1, raster.lane_slots.shape[-1]), raster.drivable.reshape(-1),
            raster.sdf.reshape(-1), raster.speed_limit.reshape(-1), len(ctx.on_route) - 1)


def _points(xy: np.ndarray) -> np.ndarray:
    """Points (..., 2) as a contiguous (N, 2) array."""
    return np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)


def _lane_flags(ctx: ScoringContext, xy: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Whether points (..., 2) lie in a lane l with ``table[l]`` (the (L+1,) lane tables: ``on_route``,
    ``junction``); ONCOMING_TRAFFIC is the centre in no on-route lane."""
    return kernels.lane_flags(_points(xy), table, _raster(ctx)).reshape(xy.shape[:-1])


def _area_flags(ctx: ScoringContext, center: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MULTIPLE_LANES and NON_DRIVABLE_AREA (...) of ego boxes with centres (..., 2) and headings (...).

    A drivable corner in no lane lies in an extra area (junction interior, parking): all such corners
    count as one more polygon, PDM's car-park polygons.
    """
    heading = np.asarray(heading, dtype=float)
    flat = heading.reshape(-1)
    multiple, off_road = kernels.area_flags(_points(center), np.cos(flat), np.sin(flat), 0.5 * ctx.vehicle.length,
                                            0.5 * ctx.vehicle.width, _raster(ctx))
    return multiple.reshape(heading.shape), off_road.reshape(heading.shape)


def _oncoming_stretch(step: np.ndarray, oncoming: np.ndarray) -> np.ndarray:
    """Longest distance [m] driven in one run of consecutive ONCOMING steps: (..., T+1) -> (...)."""
    num_times = step.shape[-1]
    stretch = kernels.oncoming_stretch(np.ascontiguousarray(step, dtype=float).reshape(-1, num_times),
                                       np.ascontiguousarray(oncoming, dtype=bool).reshape(-1, num_times))
    return stretch.reshape(step.shape[:-1])


def _route_coordinates(ctx: ScoringContext, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length (clamped to the route, like shapely's ``project``) and signed lateral offset [m]
    (left positive) of points (..., 2) on the route centreline, from the nearest resampled vertex."""
    points = _points(xy)
    _, nearest = ctx.route_tree.query(points)
    s, lateral = kernels.route_coordinates(points, nearest, ctx.route_xy, ctx.route_s, ctx.route_tangent)
    return s.reshape(xy.shape[:-1]), lateral.reshape(xy.shape[:-1])


def _norm_array(progress_norm: float | np.ndarray | None, num_anchors: int) -> np.ndarray | None:
    """A fixed progress normaliser as an array broadcasting against (K, S): (K,) becomes (K, 1)."""
    if progress_norm is None:
        return None
    norm = np.asarray(progress_norm, dtype=float)
    if norm.ndim == 1:
        norm = norm[:, None]
    if norm.ndim > 2 or (norm.ndim and norm.shape[0] not in (1, num_anchors)):
        raise ValueError(f"progress_norm must be a float or (K,) / (K, 1) with K = {num_anchors}, got {norm.shape}")
    return norm


def _normalised_progress(gated: np.ndarray, gate: np.ndarray, progress_norm, threshold: float) -> np.ndarray:
    """PDM's progress term (§1.1) from gated progress Δs⁺ M [m], by the batch max or a fixed normaliser."""
    fallback = np.where(gate == 0.0, 0.0, 1.0)  # nobody moves: every gated candidate scores 1
    norm = _norm_array(progress_norm, gated.shape[0])
    if norm is None:
        best = gated.max()
        return gated / best if best > threshold else fallback
    return np.where(norm > threshold, np.minimum(gated / np.maximum(norm, threshold), 1.0), fallback)


def _time_index(ctx: ScoringContext, num_times: int, offsets: np.ndarray) -> np.ndarray:
    """Prediction step (T+1, J) of ego step t at look-ahead ``offsets`` (J,), on PDM's occupancy grid of
    ``occupancy_sample_steps`` and clamped to the horizon F."""
    r = ctx.config.occupancy_sample_steps
    t = np.arange(num_times)[:, None] + np.asarray(offsets)[None, :]
    return np.minimum((t // r) * r, ctx.horizon)


def _ego_radius(ctx: ScoringContext) -> float:
    """Half-diagonal of the ego box [m]."""
    return 0.5 * float(np.hypot(ctx.vehicle.length, ctx.vehicle.width))


def _triples(triples: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Pair candidates (anchor, step or slot, agent) as contiguous int arrays (``np.nonzero`` gives strided ones)."""
    return tuple(np.ascontiguousarray(index, dtype=np.intp) for index in triples)


def _broad_phase(ctx: ScoringContext, center: np.ndarray, tidx: np.ndarray,
                 extra: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triples (anchor k, slot n, agent a) that may overlap for some sample of anchor k.

    ``center`` (K, S, N, 2) ego box centres at N slots (steps, or steps x look-ahead) read against the
    agents at prediction steps ``tidx`` (N,). A triple survives if the agent centre is within
    ``r_ego + r_agent + extra`` [m] of the box bounding the S sample centres of (k, n), so the
    per-sample work only touches agents near the whole sample cloud.
    """
    center = np.ascontiguousarray(center, dtype=float)
    reach = _ego_radius(ctx) + ctx.agent_radius + extra
    return kernels.box_broad_phase(center, np.ascontiguousarray(tidx), _prediction_rows(ctx, center.shape[0]),
                                   _agents(ctx), reach)


def _collisions(ego: _Ego, ctx: ScoringContext, tidx: np.ndarray, triples: tuple[np.ndarray, ...],
                graded: bool) -> tuple[np.ndarray, np.ndarray]:
    """No-at-fault-collision term and time to the first counted at-fault collision [s], both (K, S).

    ``triples`` (anchor, step, agent) from a broad phase, agents read at steps ``tidx`` (T+1,).
    Discrete: each counted collision scores the agent's floor (0 / 0.5); graded: floor + (1 - floor)
    exp(-depth / σ_p). Classification, ignore rules and the first time are the same in both
    (``score_kernels.collisions``).
    """
    cfg, vehicle = ctx.config, ctx.vehicle
    score, first = kernels.collisions(
        _triples(triples), np.ascontiguousarray(tidx), ego.kp, ego.arrays, _agents(ctx), _raster(ctx), vehicle.length,
        vehicle.width, cfg.collision_stopped_speed, math.cos(math.radians(cfg.agent_behind_deg)), graded,
        cfg.collision_depth_scale, ctx.dt,
    )
    shape = ego.speed.shape[:2]
    return score.reshape(shape), first.reshape(shape)


def _ttc_discrete(ego: _Ego, ctx: ScoringContext, exposed: np.ndarray) -> np.ndarray:
    """PDM's binary TTC (K, S); ``exposed`` (K, S, T+1) = MULTIPLE_LANES | NON_DRIVABLE | in a junction.

    Slot n = t J + j is the ego box of step t moved ahead at constant velocity by ``ttc_offsets_steps[j]``,
    which orders the touches like PDM's loops (``score_kernels.ttc_discrete``).
    """
    cfg, vehicle = ctx.config, ctx.vehicle
    num_anchors, num_samples, num_times = ego.speed.shape
    offsets = np.asarray(cfg.ttc_offsets_steps)
    forward = np.stack([ego.cos, ego.sin], axis=-1)
    shift = ego.speed[..., None] * (offsets * ctx.dt)  # (K, S, T+1, J)
    center = (ego.center[..., None, :] + shift[..., None] * forward[..., None, :]).reshape(
        num_anchors, num_samples, num_times * len(offsets), 2)
    tidx = _time_index(ctx, num_times, offsets).reshape(-1)
    triples = _broad_phase(ctx, center, tidx, 0.0)
    ttc = kernels.ttc_discrete(
        triples, tidx, len(offsets), ego.kp, center, ego.arrays, exposed, _agents(ctx), vehicle.length, vehicle.width,
        cfg.ttc_stopped_speed, math.cos(math.radians(cfg.agent_ahead_deg)),
        math.cos(math.radians(cfg.agent_behind_deg)),
    )
    return ttc.reshape(num_anchors, num_samples)


def _ttc_continuous(ego: _Ego, ctx: ScoringContext, tidx: np.ndarray, triples: tuple[np.ndarray, ...]) -> np.ndarray:
    """Continuous TTC (K, S): the worst pair term over steps and agents (module docstring), over the
    broad-phase ``triples`` (anchor, step, agent) with agents read at steps ``tidx``
    (``score_kernels.ttc_continuous``)."""
    cfg, vehicle = ctx.config, ctx.vehicle
    ttc = kernels.ttc_continuous(
        _triples(triples), np.ascontiguousarray(tidx), ego.kp, ego.arrays, _agents(ctx), vehicle.length, vehicle.width,
        cfg.ttc_lateral_margin, cfg.ttc_time_lo, cfg.ttc_time_hi, cfg.ttc_step_stride,
    )
    return ttc.reshape(ego.speed.shape[:2])


def _pair_candidates(ego: _Ego, ctx: ScoringContext, tidx: np.ndarray) -> tuple[tuple[np.ndarray, ...], ...]:
    """Broad phase of the continuous form: triples (anchor k, step t, agent a) for the collision and for
    the TTC term (at its steps, t = 0 mod ``ttc_step_stride``), each a superset of those that can matter
    for some sample of anchor k (``score_kernels.pair_candidates``).

    Against the mean pose of the samples (centre c̄, unit direction ē) with their spread R = max |c - c̄|
    and chord χ = max |e - ē|, a sample sees the agent at x, y within ε = R + |c_a - c̄| χ of the mean
    frame's x̄, ȳ, and closes at most at v_max - u·ē + |u| χ. Boxes can overlap only if
    |c_a - c̄| <= R + r_ego + r_agent; the TTC term is 1 unless the agent can be ahead (x > 0), in the
    corridor (clearance < m_lat) and closer than the gap closed in τ_hi.
    """
    cfg, vehicle = ctx.config, ctx.vehicle
    return kernels.pair_candidates(
        ego.arrays, np.ascontiguousarray(tidx), ego.kp, _agents(ctx), _ego_radius(ctx), 0.5 * vehicle.length,
        0.5 * vehicle.width, cfg.ttc_lateral_margin, cfg.ttc_time_hi, cfg.ttc_step_stride,
    )


def _offroad_excursion(ego: _Ego, ctx: ScoringContext) -> np.ndarray:
    """δ (K, S): the largest signed distance [m] of any box corner outside the drivable area, 0 if none.

    The bilinear signed distance (``RoadMap.signed_distance``) at a point lies within a cell diagonal of
    the value of its nearest cell, so corners whose nearest cell is deeper inside than a cell diagonal
    contribute 0 exactly; only the corners nearer the boundary are interpolated
    (``score_kernels.offroad_excursion``).
    """
    return kernels.offroad_excursion(ego.arrays, 0.5 * ctx.vehicle.length, 0.5 * ctx.vehicle.width, _raster(ctx))


@lru_cache(maxsize=64)
def _savgol_operators(num_times: int, jerk_window: int, yaw_window: int, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """The comfort filters (``scipy.signal.savgol_filter``, mode 'interp') along time as matrices: the filters
    are linear, so filtering the identity gives each once, and ``signal @ matrix`` filters a batch (..., T+1).

    Stage 1 (5, T+1, T+1), one per signal: SG(poly 2, horizon), SG(poly 2, ``jerk_window``) twice,
    SG'(poly 2, ``yaw_window``), SG''(poly 3, ``yaw_window``); stage 2 (T+1, T+1): SG'(poly 2, horizon).
    """

    def operator(window: int, polyorder: int, deriv: int) -> np.ndarray:
        window = min(window, num_times)
        return savgol_filter(np.eye(num_times), window, polyorder, deriv=deriv, delta=delta, axis=0).T

    smooth = operator(jerk_window, 2, 0)
    first = np.stack([operator(num_times, 2, 0), smooth, smooth, operator(yaw_window, 2, 1),
                      operator(yaw_window, 3, 2)])
    second = np.ascontiguousarray(operator(num_times, 2, 1))
    first.setflags(write=False)
    second.setflags(write=False)
    return first, second


def _comfort_signals(states: np.ndarray, ctx: ScoringContext, rounded: bool) -> tuple[np.ndarray, ...]:
    """The filtered comfort signals (5, K, S, T+1) with their lower and upper bounds (5, 1, 1, 1), as PDM
    computes them (§1.8).

    lon. acceleration: SG(a, poly 2, whole horizon); jerk magnitude / lon. jerk: SG'(SG(|a| / a, poly 2,
    window 8), poly 2, whole horizon); yaw rate / acceleration: SG' / SG''(unwrapped heading, poly 2 / 3,
    window 5). ``rounded`` rounds each stage to ``comfort_decimals`` like PDM (discrete form).
    """
    cfg = ctx.config
    num_anchors, num_samples, num_times, _ = states.shape
    first, second = _savgol_operators(num_times, cfg.jerk_smoothing_window, cfg.yaw_window, ctx.dt)
    # stage 1 filters every signal (one matrix product per signal), stage 2 differentiates the smoothed
    # accelerations into the jerks
    columns = (int(StateIndex.ACCEL), int(StateIndex.HEADING))
    signals = np.matmul(kernels.comfort_inputs(np.ascontiguousarray(states, dtype=float), columns), first)
    if rounded:
        np.round(signals, cfg.comfort_decimals, out=signals)
    signals[1:3] = signals[1:3] @ second
    if rounded:
        np.round(signals[1:3], cfg.comfort_decimals, out=signals[1:3])
    hi = np.array([cfg.max_lon_accel, cfg.max_abs_jerk, cfg.max_abs_lon_jerk, cfg.max_abs_yaw_rate,
                   cfg.max_abs_yaw_accel])
    lo = np.array([cfg.min_lon_accel, -cfg.max_abs_jerk, -cfg.max_abs_lon_jerk, -cfg.max_abs_yaw_rate,
                   -cfg.max_abs_yaw_accel])
    shape = (5, num_anchors, num_samples, num_times)
    return signals.reshape(shape), lo[:, None, None, None], hi[:, None, None, None]


def _comfort_extremes(states: np.ndarray, ctx: ScoringContext, rounded: bool) -> tuple[np.ndarray, ...]:
    """min_t and max_t (5, K, S) of the filtered comfort signals, with their bounds lo, hi (5, 1, 1)."""
    signals, lo, hi = _comfort_signals(states, ctx, rounded)
    return signals.min(axis=-1), signals.max(axis=-1), lo[..., 0], hi[..., 0]


def _speed_limit(ego: _Ego, ctx: ScoringContext) -> np.ndarray:
    """nuPlan speed-limit compliance (K, S) over steps 1..T (§3.4); the limits are the raster's float32."""
    excess = kernels.overspeed(ego.arrays, np.float32(ctx.default_speed_limit), _raster(ctx))
    return np.maximum(0.0, 1.0 - excess.mean(axis=-1) / ctx.config.max_overspeed)


def _aggregate(ctx: ScoringContext, no_collision, drivable, direction, progress, ttc, comfort, speed, progress_m,
               time_to_collision) -> ScoreTerms:
    """Gate x weighted average (§1.1), the speed-limit term weighted only if ``use_speed_limit``."""
    cfg = ctx.config
    multiplicative = no_collision * drivable * direction
    weighted = cfg.weight_progress * progress + cfg.weight_ttc * ttc + cfg.weight_comfort * comfort
    weight_sum = cfg.weight_progress + cfg.weight_ttc + cfg.weight_comfort
    if cfg.use_speed_limit:
        weighted = weighted + cfg.weight_speed_limit * speed
        weight_sum += cfg.weight_speed_limit
    weighted = weighted / weight_sum
    return ScoreTerms(
        no_collision=no_collision, drivable_area=drivable, driving_direction=direction, progress=progress,
        ttc=ttc, comfort=comfort, speed_limit=speed, multiplicative=multiplicative, weighted=weighted,
        total=multiplicative * weighted, progress_m=progress_m, time_to_collision_s=time_to_collision,
    )
