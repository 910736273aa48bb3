"""PDM-Closed (Dauner et al., CoRL 2023), re-implemented from tuplan_garage's planner (REFERENCE §2).

One planning cycle, as ``AbstractPDMClosedPlanner._get_closed_loop_trajectory``:

1. forecast: constant-velocity boxes for 8 s of the objects within ``map_radius`` of the ego centre
   (nearest first, per-type caps; REFERENCE §2.6);
2. proposals: the centreline from the current lane along successors and its parallel offsets
   (``lateral_offsets``), times IDM policies with target speeds ``fraction * v_limit`` of the current
   lane: 3 x 5 = 15 proposals. Each IDM state (progress s [m] along its path, speed v [m/s]) is unrolled
   by forward Euler at dt = 0.1 s::

       s*    = s_0 + v T + v (v - v_lead) / (2 sqrt(a_max b))
       gap   = max(s_lead - s - l_rear, s_0)
       a     = clip(a_max (1 - (v / v_target)^delta - (s* / gap)^2), -b, a_max),   delta = 10
       s'    = s + dt v,   v' = max(v + dt a, 0)

   and the proposal's rear-axle pose is the path pose at s. The leading object is re-searched every
   ``leading_agent_update_rate`` steps among the forecast boxes at that step that intersect the driving
   corridor (the path from the initial progress over ``v_target_max * 8 s``, buffered by half the ego
   width with square caps) and whose centroid projects ahead of the ego's progress: the nearest by
   polygon distance d gives ``s_lead = s + d``, ``l_rear = 0`` and ``v_lead = |v_obj| cos(psi_obj - psi_ego)``
   (0 for static objects); on a free road ``s_lead`` = path length and ``l_rear`` = half the ego length;
3. simulation: the 41 poses of each proposal are tracked by the LQR controller + kinematic bicycle model
   (``interact.core.control.track``; nuPlan's two-stage controller);
4. scoring: the PDM score of the simulated proposals against the forecast (``score_discrete`` with
   PDM's batch-relative progress normalisation), best = argmax;
5. emergency brake: if the best proposal's time to an at-fault collision is <= 2 s and the ego is at most
   5 m/s fast, brake to standstill; otherwise the best proposal is unrolled to 80 steps (8 s).

The output trajectory is the best proposal's IDM reference itself (path poses, IDM speeds and accelerations; no
controls), as tuplan_garage returns it: the closed-loop controller tracks it once, which is exactly the motion the
score simulated (step 3). Returning the tracked rollout instead would have it tracked twice, and the tracker lags a
braking reference (its speed target is the reference's 1 s ahead): a rollout of an IDM stop that ends 1 m (s_0)
behind a stopped car itself ends at the car, and tracking that again runs into it.

Where this differs from tuplan_garage (each for a reason given at the code):

* the leading object is also searched at the first step (tuplan_garage's ``t % 2 == 0`` rule leaves an
  all-zero leader there, so every proposal with v > 0 starts with one step at -b);
* the IDM speed is clamped at 0 (the reference never asks the tracker to reverse);
* the emergency stop is a bicycle rollout at -4.05 m/s^2 with the steering held, instead of PDM's straight
  poses spaced by a P-controller's "correcting velocity" that nuPlan's tracker then follows;
* the centreline is cut ``path_length`` ahead of the ego instead of a 30-roadblock search window;
* red lights (and amber ones the ego can still stop for comfortably) are thin static boxes at their stop lines,
  added to the scene before step 1 (``interact.planning.signals.with_signal_stops``), instead of PDM's
  connector-polygon pseudo-objects that only the leader search sees: the IDM stops behind them as behind any
  stopped object, and the score counts running the line as hitting one. Like PDM's red lights they are not
  tracked objects, so ``map_radius`` and the object caps do not apply to them (``forecast``).

Statelessness: tuplan_garage builds the centreline and the proposal paths once, at iteration 0, and only
refreshes the current lane's speed limit afterwards. This planner keeps no state between calls: every
``plan(scene)`` is iteration 0 of the given scene (the centreline is rebuilt from the current lane).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from interact.core.control import LQRConfig, track
from interact.core.dynamics import center_xy, rollout, state_from_ego, trajectory_from_states
from interact.core.geometry import box_overlap_depth, polyline_arclength, project_to_polyline
from interact.core.timing import DT
from interact.core.types import AgentType, Scene, Trajectory, VehicleParams
from interact.planning.paths import centerline_path, current_lane, offset_path, path_headings, sample_path
from interact.planning.result import PlanResult
from interact.planning.score import ScoreConfig, build_context, score_discrete
from interact.planning.signals import is_signal_agent, with_signal_stops
from interact.prediction.base import Prediction
from interact.prediction.constant_velocity import ConstantVelocityPredictor

CORRIDOR_SAMPLE_SPACING = 0.25
"""Arc-length spacing [m] of the corridor samples used to project objects onto a path (the Frenet
error of a chord is O(spacing^2 * curvature), far below a centimetre on roads)."""


@dataclass(frozen=True)
class PDMClosedConfig:
    """PDM-Closed settings; defaults are tuplan_garage's ``pdm_closed_planner.yaml`` unless noted."""

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    """IDM target speeds as fractions of the current lane's limit (``idm_policies.speed_limit_fraction``)."""
    fallback_target_velocity: float = 15.0
    """Speed [m/s] the fractions apply to when the lane has no usable limit (``fallback_target_velocity``)."""
    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)
    """Offsets [m] of the extra paths, left positive (``lateral_offsets``); the centreline comes first."""
    min_gap_to_lead_agent: float = 1.0
    """IDM s_0 [m] (``min_gap_to_lead_agent``)."""
    headway_time: float = 1.5
    """IDM T [s] (``headway_time``)."""
    accel_max: float = 1.5
    """IDM a_max [m/s^2] (``accel_max``)."""
    decel_max: float = 3.0
    """IDM b [m/s^2], positive (``decel_max``)."""
    idm_exponent: float = 10.0
    """IDM delta (``BatchIDMPolicy.propagate``: ``acceleration_exponent = 10``)."""
    brake_limit: float | None = None
    """Largest IDM deceleration [m/s^2], positive; None clips at ``decel_max`` as PDM does. Not in PDM: INTERACT's
    anchors keep b = ``decel_max`` in the desired gap but may brake harder when a leader does."""
    proposal_steps: int = 40
    """Scored proposal length in steps of 0.1 s (``proposal_sampling.num_poses``)."""
    trajectory_steps: int = 80
    """Output trajectory length in steps of 0.1 s (``trajectory_sampling.num_poses``)."""
    leading_agent_update_rate: int = 2
    """Steps between leading-object searches (``PDMGenerator.leading_agent_update_rate``)."""
    map_radius: float = 50.0
    """Objects farther than this [m] from the ego centre are ignored (``map_radius``)."""
    max_objects: tuple[tuple[AgentType, int], ...] = (
        (AgentType.VEHICLE, 50), (AgentType.PEDESTRIAN, 25), (AgentType.CYCLIST, 10), (AgentType.STATIC, 50),
    )
    """Nearest-first caps per type (``PDMObjectManager``: 50 vehicles, 25 pedestrians, 10 bicycles, 50 static)."""
    path_length: float = 300.0
    """Centreline length [m] ahead of the ego (ours: PDM searches 30 roadblocks; 300 m lies beyond anything
    reachable in 8 s, so the free-road 'leader at the path end' never brakes a proposal early)."""
    emergency_time_to_collision: float = 2.0
    """Brake when the best proposal collides (at fault) within this time [s]
    (``PDMEmergencyBrake.time_to_infraction_threshold``)."""
    emergency_max_ego_speed: float = 5.0
    """... and the ego is at most this fast [m/s] (``PDMEmergencyBrake.max_ego_speed``)."""
    emergency_decel: float = 4.05
    """Deceleration [m/s^2] of the emergency stop (``PDMEmergencyBrake.min_long_accel = -4.05``)."""
    fallback_decel: float = 3.0
    """Deceleration [m/s^2] of the controlled stop after an internal error (ours; = IDM ``decel_max``)."""
    lqr: LQRConfig = field(default_factory=LQRConfig)
    """Tracker of the proposal simulation (nuPlan ``lqr_tracker.yaml``)."""
    score: ScoreConfig = field(default_factory=lambda: ScoreConfig(use_speed_limit=False, occupancy_sample_steps=2))
    """PDM's own score: no speed-limit term (REFERENCE §1.1; ``use_speed_limit=True`` adds nuPlan's) and agents
    looked up on occupancy maps every 2 steps (§2.6)."""

    def __post_init__(self) -> None:
        if not self.speed_limit_fractions or min(self.speed_limit_fractions) <= 0.0:
            raise ValueError(f"speed_limit_fractions must be positive, got {self.speed_limit_fractions}")
        if self.trajectory_steps < self.proposal_steps or self.proposal_steps < 1:
            raise ValueError(
                f"need 1 <= proposal_steps <= trajectory_steps, got {self.proposal_steps}, {self.trajectory_steps}"
            )
        if self.leading_agent_update_rate < 1:
            raise ValueError(f"leading_agent_update_rate must be >= 1, got {self.leading_agent_update_rate}")

    @property
    def forecast_steps(self) -> int:
        """Forecast horizon: the output length, and at least the proposals plus PDM's 0.9 s TTC look-ahead."""
        return max(self.trajectory_steps, self.proposal_steps + 10)


@dataclass(frozen=True)
class ProposalPath:
    """A path the proposals follow: ``xy`` (P, 2) [m], arc length ``s`` (P,) [m], unwrapped vertex
    ``heading`` (P,) [rad] and its lateral ``offset`` [m] from the centreline."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    offset: float

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def poses(self, s_query: np.ndarray) -> np.ndarray:
        """Rear-axle poses (..., 3) at arc lengths (...)."""
        return sample_path(self.xy, self.s, s_query, self.heading)


@dataclass(frozen=True)
class Obstacles:
    """Forecast boxes for the leading-object search. ``xy`` (A, F+1, 2) centres [m], ``heading`` (A, F+1)
    [rad], ``valid`` (A, F+1) (False for ignored objects); ``speed`` (A,) current |v| [m/s] (0 for static
    objects), ``current_heading`` (A,) [rad]; ``length``, ``width`` (A,) [m]."""

    xy: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    speed: np.ndarray
    current_heading: np.ndarray
    length: np.ndarray
    width: np.ndarray


@dataclass(frozen=True)
class Proposals:
    """IDM proposals, K = paths x policies (path-major: index = path * policies + policy).

    ``path_index`` (K,), ``target_speed`` (K,) [m/s]; ``progress`` and ``speed`` (K, N+1) [m], [m/s];
    ``acceleration`` (K, N) applied IDM accelerations [m/s^2]; ``poses`` (K, N+1, 3) rear-axle path poses;
    ``lead_progress`` (K, N+1) [m] the leader's progress per step (path end on a free road)."""

    path_index: np.ndarray
    target_speed: np.ndarray
    progress: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    poses: np.ndarray
    lead_progress: np.ndarray


def forecast(scene: Scene, config: PDMClosedConfig, vehicle: VehicleParams) -> Prediction:
    """Constant-velocity forecast (1, A, F+1) over ``config.forecast_steps``; objects beyond
    ``map_radius`` of the ego centre or beyond the per-type nearest-first caps are marked invalid. Stop-line boxes
    (``signals.with_signal_stops``) are kept at any distance and outside the caps: PDM's observation adds every red
    on-route connector, and only tracked objects are limited (``PDMObservation.update``)."""
    state0 = state_from_ego(scene.ego)
    pred = ConstantVelocityPredictor().predict(scene, state0[None, None], config.forecast_steps)
    agents = scene.agents
    dist = np.hypot(*(agents.current_xy() - center_xy(state0, vehicle)).T)
    stop_line = is_signal_agent(agents.ids)
    keep = agents.valid[:, -1] & ((dist <= config.map_radius) | stop_line)
    for agent_type, cap in config.max_objects:
        idx = np.flatnonzero(keep & (agents.types == agent_type) & ~stop_line)
        keep[idx[np.argsort(dist[idx], kind="stable")[cap:]]] = False
    return Prediction(pred.xy, pred.heading, pred.velocity, pred.valid & keep[None, :, None], pred.dt)


def obstacles_from(scene: Scene, prediction: Prediction, vehicle: VehicleParams) -> Obstacles:
    """Leading-object candidates from anchor 0 of ``prediction``. Objects that already overlap the ego
    are dropped (PDM ``collided_track_ids``; touching counts, as in the score)."""
    agents = scene.agents
    xy, heading = prediction.xy[0], prediction.heading[0]
    ego = scene.ego
    overlap = box_overlap_depth(
        center_xy(state_from_ego(ego), vehicle), ego.heading, vehicle.length, vehicle.width,
        xy[:, 0], heading[:, 0], agents.length, agents.width,
    )
    speed = np.where(agents.types == AgentType.STATIC, 0.0, np.hypot(agents.vx[:, -1], agents.vy[:, -1]))
    return Obstacles(
        xy=xy, heading=heading, valid=prediction.valid[0] & (overlap < 0.0)[:, None], speed=speed,
        current_heading=agents.heading[:, -1], length=agents.length, width=agents.width,
    )


def proposal_paths(scene: Scene, lane_id: str, config: PDMClosedConfig) -> list[ProposalPath]:
    """The centreline from ``lane_id`` (``config.path_length`` ahead of the ego) then its offsets."""
    ego_xy = np.array([[scene.ego.x, scene.ego.y]])
    lane = scene.map.lanes[lane_id]
    s_on_lane = float(np.clip(project_to_polyline(ego_xy, lane.centerline, lane.arclength)[0][0], 0.0, lane.length))
    xy, s = centerline_path(scene, lane_id, s_on_lane + config.path_length)
    paths = [ProposalPath(xy, s, path_headings(xy), 0.0)]
    for offset in config.lateral_offsets:
        off, heading = offset_path(xy, offset)
        paths.append(ProposalPath(off, polyline_arclength(off), heading, float(offset)))
    return paths


def idm_acceleration(
    v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, v_target: np.ndarray, config: PDMClosedConfig
) -> np.ndarray:
    """IDM acceleration [m/s^2] (see the module docstring) for speeds v, bumper gaps ``gap`` [m]
    (clamped below at s_0), leader speeds and target speeds [m/s]; all broadcast."""
    s0, b = config.min_gap_to_lead_agent, config.decel_max
    s_star = s0 + v * config.headway_time + v * (v - v_lead) / (2.0 * np.sqrt(config.accel_max * b))
    free = (v / v_target) ** config.idm_exponent
    a = config.accel_max * (1.0 - free - (s_star / np.maximum(gap, s0)) ** 2)
    return np.clip(a, -(b if config.brake_limit is None else config.brake_limit), config.accel_max)


def box_distance(
    center_a: np.ndarray, heading_a: np.ndarray, length_a: np.ndarray, width_a: np.ndarray,
    center_b: np.ndarray, heading_b: np.ndarray, length_b: np.ndarray, width_b: np.ndarray,
) -> np.ndarray:
    """Euclidean distance (...) [m] between oriented boxes, 0 if they overlap; inputs broadcast, centres (..., 2).

    For disjoint convex polygons the closest pair contains a vertex of one of them, so the distance is the
    smallest vertex-to-box distance ``|max(|q| - h, 0)|`` over the 4 + 4 vertices, q a vertex in the other
    box's frame and h that box's half size. Overlap (edge crossings with no vertex inside included) is the
    separating-axis test on the four face normals.
    """
    hla, hwa = 0.5 * np.asarray(length_a), 0.5 * np.asarray(width_a)
    hlb, hwb = 0.5 * np.asarray(length_b), 0.5 * np.asarray(width_b)
    ca, sa, cb, sb = np.cos(heading_a), np.sin(heading_a), np.cos(heading_b), np.sin(heading_b)
    d = np.asarray(center_b) - np.asarray(center_a)
    cos_rel, sin_rel = ca * cb + sa * sb, ca * sb - sa * cb  # B's heading in A's frame
    # Centre of B in A's frame and of A in B's frame.
    xa, ya = d[..., 0] * ca + d[..., 1] * sa, -d[..., 0] * sa + d[..., 1] * ca
    xb, yb = -(d[..., 0] * cb + d[..., 1] * sb), d[..., 0] * sb - d[..., 1] * cb
    sign_l, sign_w = np.array([1.0, -1.0, -1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0])

    def vertices_to_box(x, y, hl_v, hw_v, c, s, hl_box, hw_box):
        # vertices (..., 4) of a box centred at (x, y) with heading (c, s), in the frame of the other box
        lon, lat = (hl_v * c)[..., None] * sign_l, (hl_v * s)[..., None] * sign_l
        lon, lat = lon - (hw_v * s)[..., None] * sign_w, lat + (hw_v * c)[..., None] * sign_w
        ex = np.maximum(np.abs(x[..., None] + lon) - hl_box[..., None], 0.0)
        ey = np.maximum(np.abs(y[..., None] + lat) - hw_box[..., None], 0.0)
        return np.sqrt(ex**2 + ey**2).min(axis=-1)

    dist = np.minimum(
        vertices_to_box(xa, ya, hlb, hwb, cos_rel, sin_rel, hla, hwa),
        vertices_to_box(xb, yb, hla, hwa, cos_rel, -sin_rel, hlb, hwb),
    )
    ac, as_ = np.abs(cos_rel), np.abs(sin_rel)
    separated = (
        (np.abs(xa) > hla + hlb * ac + hwb * as_) | (np.abs(ya) > hwa + hlb * as_ + hwb * ac)
        | (np.abs(xb) > hlb + hla * ac + hwa * as_) | (np.abs(yb) > hwb + hla * as_ + hwa * ac)
    )
    return np.where(separated, dist, 0.0)


def _corridor_hits(
    path: ProposalPath, s_from: float, s_to: float, obstacles: Obstacles, times: np.ndarray, half_width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which boxes intersect the corridor and their centroid progress, each (A, U) for steps ``times`` (U,).

    Corridor = the path between arc lengths ``s_from`` and ``s_to`` buffered by ``half_width`` with
    square caps. In the path's local Frenet frame it is the band ``[s_from - w, s_to + w] x [-w, w]``,
    and a box with centre ``(s_c, d_c)`` and relative heading ``dpsi`` spans ``s_c +- r_s``, ``d_c +- r_d``
    with ``r_s = |l/2 cos dpsi| + |b/2 sin dpsi|`` and ``r_d = |l/2 sin dpsi| + |b/2 cos dpsi|``
    (exact where the path is straight over the box)."""
    num = len(obstacles.length)
    hits = np.zeros((num, len(times)), dtype=bool)
    progress = np.full((num, len(times)), -np.inf)
    lo, hi = max(s_from - half_width, 0.0), min(s_to, path.length) + half_width
    s_grid = np.append(np.arange(lo, min(hi, path.length), CORRIDOR_SAMPLE_SPACING), min(hi, path.length))
    grid = path.poses(s_grid)
    xy, valid = obstacles.xy[:, times], obstacles.valid[:, times]
    # Cheap prefilter: boxes whose centre never comes near the corridor's bounding box.
    reach = half_width + 0.5 * np.hypot(obstacles.length, obstacles.width)[:, None]
    box_lo, box_hi = grid[:, :2].min(axis=0), grid[:, :2].max(axis=0)
    near = valid & np.all((xy >= box_lo - reach[..., None]) & (xy <= box_hi + reach[..., None]), axis=-1)
    rows = np.flatnonzero(near.any(axis=1))
    if rows.size == 0:
        return hits, progress
    pts = xy[rows]
    _, j = cKDTree(grid[:, :2]).query(pts.reshape(-1, 2))
    j = j.reshape(pts.shape[:-1])
    rel = pts - grid[j, :2]
    c, s = np.cos(grid[j, 2]), np.sin(grid[j, 2])
    s_c = s_grid[j] + rel[..., 0] * c + rel[..., 1] * s
    d_c = -rel[..., 0] * s + rel[..., 1] * c
    dpsi = obstacles.heading[rows][:, times] - grid[j, 2]
    hl, hw = 0.5 * obstacles.length[rows, None], 0.5 * obstacles.width[rows, None]
    r_s = np.abs(hl * np.cos(dpsi)) + np.abs(hw * np.sin(dpsi))
    r_d = np.abs(hl * np.sin(dpsi)) + np.abs(hw * np.cos(dpsi))
    inside = near[rows] & (np.abs(d_c) <= r_d + half_width) & (s_c + r_s >= s_from - half_width)
    inside &= s_c - r_s <= min(s_to, path.length) + half_width
    hits[rows] = inside
    progress[rows] = s_c
    return hits, progress


def generate_proposals(
    scene: Scene,
    paths: list[ProposalPath],
    target_speeds: np.ndarray,
    obstacles: Obstacles,
    config: PDMClosedConfig,
    vehicle: VehicleParams,
    speed_cap: np.ndarray | None = None,
    cap_spacing: float = 0.5,
) -> Proposals:
    """Unroll the IDM policies along every path for ``config.trajectory_steps`` (PDM ``PDMGenerator``).

    All K proposals are unrolled to the full 8 s at once: a proposal's continuation depends only on its
    own state, so this equals PDM's 4 s unroll followed by the extension of the selected one.

    ``target_speeds`` (M,) [m/s] applies to every path, or (len(paths), M) gives each path its own. Not in
    PDM (INTERACT's leader-aware anchors use both): ``speed_cap`` (len(paths), G) [m/s] caps the target speed
    at arc length ``g * cap_spacing`` of each path (from its start, clamped to the grid), e.g. a curvature
    limit; IDM then follows ``min(v_target, cap(s))``.
    """
    n, rate = config.trajectory_steps, config.leading_agent_update_rate
    target_speeds = np.asarray(target_speeds, dtype=float)
    num_pol = target_speeds.shape[-1]
    path_index = np.repeat(np.arange(len(paths)), num_pol)
    v_target = target_speeds.reshape(-1) if target_speeds.ndim == 2 else np.tile(target_speeds, len(paths))
    k_all = len(path_index)
    ego_xy = np.array([[scene.ego.x, scene.ego.y]])
    s_init = np.array([project_to_polyline(ego_xy, p.xy, p.s)[0][0] for p in paths])
    path_length = np.array([p.length for p in paths])[path_index]

    # Leading-object candidates per path for every search step: the first step, then every `rate` steps.
    # (tuplan_garage searches only when t % rate == 0, so its first step brakes on an all-zero leader;
    # we search at t = 1 as its comment intends.)
    search_steps = np.array(sorted({1, *range(rate, n + 1, rate)}))
    column = np.full(n + 1, -1)
    column[search_steps] = np.arange(len(search_steps))
    corridor = float(np.max(v_target)) * n * DT
    hits, obj_progress = zip(
        *(_corridor_hits(p, s_init[i], s_init[i] + corridor, obstacles, search_steps, 0.5 * vehicle.width)
          for i, p in enumerate(paths)),
        strict=True,
    )
    hits, obj_progress = np.stack(hits)[path_index], np.stack(obj_progress)[path_index]  # (K, A, U)
    cand = np.flatnonzero(hits.any(axis=(0, 2)))  # objects that ever enter a corridor
    hits, obj_progress = hits[:, cand], obj_progress[:, cand]

    s = np.empty((k_all, n + 1))
    v = np.empty((k_all, n + 1))
    a = np.empty((k_all, n))
    lead = np.empty((k_all, n + 1))
    s[:, 0] = s_init[path_index]
    v[:, 0] = max(scene.ego.speed, 0.0)
    lead[:, 0] = path_length
    x_lead, v_lead, l_rear = path_length.copy(), np.zeros(k_all), np.full(k_all, 0.5 * vehicle.length)
    for t in range(1, n + 1):
        if column[t] >= 0:
            x_lead, v_lead, l_rear = path_length.copy(), np.zeros(k_all), np.full(k_all, 0.5 * vehicle.length)
            ahead = hits[:, :, column[t]] & (obj_progress[:, :, column[t]] > s[:, t - 1, None])  # (K, C)
            if ahead.any():
                pose = _path_poses(paths, path_index, s[:, t - 1])
                heading = pose[:, 2]
                centre = pose[:, :2] + vehicle.rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], -1)
                kk, cc = np.nonzero(ahead)
                obj = cand[cc]
                dist = np.full(ahead.shape, np.inf)
                dist[kk, cc] = box_distance(
                    centre[kk], heading[kk], vehicle.length, vehicle.width,
                    obstacles.xy[obj, t], obstacles.heading[obj, t], obstacles.length[obj], obstacles.width[obj],
                )
                nearest = np.argmin(dist, axis=1)
                found = np.isfinite(dist[np.arange(k_all), nearest])
                obj = cand[nearest]
                projected = obstacles.speed[obj] * np.cos(obstacles.current_heading[obj] - heading)
                x_lead = np.where(found, s[:, t - 1] + dist[np.arange(k_all), nearest], x_lead)
                v_lead = np.where(found, projected, 0.0)
                l_rear = np.where(found, 0.0, l_rear)
        v_goal = v_target
        if speed_cap is not None:
            cell = np.clip((s[:, t - 1] / cap_spacing).astype(int), 0, speed_cap.shape[1] - 1)
            v_goal = np.maximum(np.minimum(v_target, speed_cap[path_index, cell]), 0.1)  # IDM needs v_goal > 0
        acc = idm_acceleration(v[:, t - 1], x_lead - s[:, t - 1] - l_rear, v_lead, v_goal, config)
        v[:, t] = np.maximum(v[:, t - 1] + DT * acc, 0.0)  # PDM's Euler step does not clamp; we never reverse
        a[:, t - 1] = (v[:, t] - v[:, t - 1]) / DT
        s[:, t] = s[:, t - 1] + DT * v[:, t - 1]
        lead[:, t] = x_lead

    return Proposals(path_index, v_target, s, v, a, _path_poses(paths, path_index, s), lead)


def _path_poses(paths: list[ProposalPath], path_index: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses (K, ..., 3) of proposals following ``paths[path_index[k]]`` at arc lengths ``s`` (K, ...)."""
    out = np.empty(s.shape + (3,))
    for i, p in enumerate(paths):
        out[path_index == i] = p.poses(s[path_index == i])
    return out


def _braking_speeds(v0: float, decel: float, steps: int, a0: float = 0.0, jerk: float = float("inf")) -> np.ndarray:
    """Speeds (steps+1,) [m/s] of a stop at ``decel`` [m/s^2]: ``max(v0 - decel t, 0)``, or with a finite ``jerk``
    [m/s^3] the acceleration ramps from the current ``a0`` down to ``-decel`` at that rate first,
    ``a_k = max(min(a0, 0) - jerk k dt, -decel)`` (a braking ego keeps its deceleration as the ramp's start)."""
    if not np.isfinite(jerk):
        return np.maximum(max(v0, 0.0) - decel * DT * np.arange(steps + 1), 0.0)
    accel = np.maximum(min(a0, 0.0) - jerk * DT * np.arange(1, steps + 1), -decel)
    return np.maximum(max(v0, 0.0) + np.concatenate([[0.0], np.cumsum(accel * DT)]), 0.0)


def _straight_braking(scene: Scene, vehicle: VehicleParams, steps: int, decel: float) -> Trajectory:
    """Open-loop bicycle rollout braking at ``decel`` with the steering held (steering rate 0)."""
    state0 = state_from_ego(scene.ego)
    v = _braking_speeds(scene.ego.speed, decel, steps)
    controls = np.stack([np.diff(v) / DT, np.zeros(steps)], axis=-1)
    states = rollout(state0, controls, vehicle)
    return trajectory_from_states(states, controls)


OFF_ROUTE_DISTANCE = 10.0
"""[m] an ego rear axle farther than this from its current lane's polygon (``current_lane``: the nearest on-route
lane) is off every route lane: the lane's centreline is no path from the ego (it gave PDM-Closed 81 identical
poses 45 m away), so the planners brake straight instead (``braking_fallbacks``, ``PDMClosedPlanner``)."""


def check_trajectory(trajectory: Trajectory) -> None:
    """Raise ``FloatingPointError`` unless every pose, speed, acceleration and control of ``trajectory`` is finite
    (the planners' last check before returning a plan; a non-finite plan becomes their fallback)."""
    parts = {"poses": trajectory.poses, "speed": trajectory.speed, "acceleration": trajectory.acceleration,
             "controls": trajectory.controls}
    for name, value in parts.items():
        if value is not None and not np.isfinite(np.asarray(value, dtype=float)).all():
            raise FloatingPointError(f"the plan's {name} are not finite")


def off_route_distance(scene: Scene, lane_id: str) -> float:
    """Distance [m] of the ego's rear axle to lane ``lane_id``'s polygon (0 inside)."""
    return float(scene.map.nearest_lane(np.array([scene.ego.x, scene.ego.y]), candidates=[lane_id])[1])


def braking_fallback(
    scene: Scene, vehicle: VehicleParams | None = None, steps: int = 80, decel: float = 3.0,
    lqr: LQRConfig | None = None,
) -> Trajectory:
    """Controlled stop along the current lane: ``steps`` steps of 0.1 s, speeds ``max(v0 - decel t, 0)``.

    The reference poses lie on the current lane's centreline (``current_lane``, ``centerline_path``) at the
    braking distances, extended straight beyond a lane that ends, and are tracked by the LQR controller +
    kinematic bicycle model (``lqr``, default nuPlan's), so the result starts at the ego state and is
    dynamically feasible. If even that fails, the bicycle model brakes open loop with the steering held.
    Never raises for a valid scene.
    """
    return braking_fallbacks(scene, vehicle, steps, (decel,), lqr)[0]


def braking_fallbacks(
    scene: Scene, vehicle: VehicleParams | None = None, steps: int = 80, decels: tuple[float, ...] = (3.0,),
    lqr: LQRConfig | None = None, lane_id: str | None = None, jerks: tuple[float, ...] | None = None,
) -> list[Trajectory]:
    """``braking_fallback`` for several decelerations [m/s^2] at once: one lane look-up (skipped when the caller
    passes the ego's ``current_lane`` as ``lane_id``) and one batched tracker call (the tracker's rows are
    independent, so each equals its own ``braking_fallback``); the fallback of the open-loop stop applies to all
    of them. ``jerks`` [m/s^3] (one per deceleration, inf: a step) ramps each stop's deceleration in from the ego's
    current acceleration (``_braking_speeds``)."""
    vehicle = vehicle or scene.vehicle
    lqr = lqr or LQRConfig()
    jerks = (float("inf"),) * len(decels) if jerks is None else jerks
    if len(jerks) != len(decels):
        raise ValueError(f"{len(jerks)} jerks for {len(decels)} decelerations")
    speeds = [_braking_speeds(scene.ego.speed, decel, steps, scene.ego.acceleration, jerk)
              for decel, jerk in zip(decels, jerks, strict=True)]
    try:
        lane_id = current_lane(scene) if lane_id is None else lane_id
        if off_route_distance(scene, lane_id) > OFF_ROUTE_DISTANCE:
            raise ValueError("the ego is off every route lane: no lane to stop along")
        lane = scene.map.lanes[lane_id]
        ego_xy = np.array([[scene.ego.x, scene.ego.y]])
        s_lane = max(float(project_to_polyline(ego_xy, lane.centerline, lane.arclength)[0][0]), 0.0)
        references = []
        for v in speeds:  # each stop's own path: the lane as far as it brakes, then straight on
            travel = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
            reach = travel[-1] + 10.0
            xy, s = centerline_path(scene, lane_id, s_lane + reach)
            s_ego = float(project_to_polyline(ego_xy, xy, s)[0][0])
            heading = path_headings(xy)
            end = xy[-1] + reach * np.array([np.cos(heading[-1]), np.sin(heading[-1])])
            xy = np.concatenate([xy, end[None]])
            s = np.append(s, s[-1] + reach)
            references.append(sample_path(xy, s, s_ego + travel, np.append(heading, heading[-1])))
        controls, states = track(state_from_ego(scene.ego), np.stack(references), vehicle, lqr, num_steps=steps)
        if not np.isfinite(states).all():
            raise FloatingPointError("non-finite braking rollout")
        return [trajectory_from_states(x, u) for x, u in zip(states, controls, strict=True)]
    except Exception:  # noqa: BLE001 - the fallback itself must not fail
        # Finite for every valid scene: validation bounds the speed, and the rollout only brakes.
        return [_straight_braking(scene, vehicle, steps, decel) for decel in decels]


class PDMClosedPlanner:
    """``plan(scene) -> PlanResult`` with tuplan_garage's PDM-Closed (module docstring). Deterministic and
    stateless; ``vehicle`` overrides ``scene.vehicle``."""

    name = "pdm-closed"

    def __init__(self, config: PDMClosedConfig = PDMClosedConfig(), vehicle: VehicleParams | None = None):
        self.config = config
        self.vehicle = vehicle

    def plan(self, scene: Scene) -> PlanResult:
        scene.validate()  # invalid input is the caller's error: InvalidSceneError
        vehicle = self.vehicle or scene.vehicle
        scene = replace(scene, vehicle=vehicle)  # one vehicle for proposals, simulation and score
        t_start = time.perf_counter()
        try:
            result = self._plan(scene, vehicle, t_start)
            check_trajectory(result.trajectory)
            return result
        except Exception as exc:  # noqa: BLE001 - a valid scene always gets a feasible plan
            trajectory = braking_fallback(scene, vehicle, self.config.trajectory_steps, self.config.fallback_decel,
                                          self.config.lqr)
            empty = np.zeros((0, self.config.proposal_steps + 1, 7))
            return PlanResult(
                trajectory=trajectory, selected=-1, anchors=empty, refined=empty, predictions=None, scores={},
                timings_ms={"total": _ms(t_start)}, fell_back=True, error=f"{type(exc).__name__}: {exc}",
            )

    def _plan(self, scene: Scene, vehicle: VehicleParams, t_start: float) -> PlanResult:
        cfg = self.config
        scene = with_signal_stops(scene, vehicle)  # red lights are stopped objects (nuPlan / PDM)
        state0 = state_from_ego(scene.ego)
        timings: dict[str, float] = {}

        # 1. Environment forecast.
        t = time.perf_counter()
        prediction = forecast(scene, cfg, vehicle)
        timings["prediction"] = _ms(t)

        # 2. Centreline, offset paths and IDM proposals.
        t = time.perf_counter()
        lane_id = current_lane(scene)
        off = off_route_distance(scene, lane_id)
        if off > OFF_ROUTE_DISTANCE:  # not PDM's case (it assumes an ego on its route): brake, reported as a fallback
            raise ValueError(f"the ego is {off:.1f} m from the nearest route lane {lane_id!r} (more than "
                             f"{OFF_ROUTE_DISTANCE:g} m): no proposal path starts at it")
        limit = scene.map.lanes[lane_id].speed_limit
        limit = limit if np.isfinite(limit) and limit > 0.0 else cfg.fallback_target_velocity
        paths = proposal_paths(scene, lane_id, cfg)
        proposals = generate_proposals(
            scene, paths, np.asarray(cfg.speed_limit_fractions) * limit, obstacles_from(scene, prediction, vehicle),
            cfg, vehicle,
        )
        timings["proposals"] = _ms(t)

        # 3. Simulation: LQR tracking + kinematic bicycle of the 4 s proposals.
        t = time.perf_counter()
        _, simulated = track(state0, proposals.poses[:, : cfg.proposal_steps + 1], vehicle, cfg.lqr)
        timings["simulation"] = _ms(t)

        # 4. PDM score (batch-relative progress) and selection.
        t = time.perf_counter()
        terms = score_discrete(simulated[None], build_context(scene, prediction, cfg.score), progress_norm=None)
        total = terms.total[0]
        selected = int(np.argmax(total))
        timings["scoring"] = _ms(t)

        # 5. Emergency brake, else the selected proposal continued to 8 s and tracked.
        t = time.perf_counter()
        emergency = bool(
            terms.time_to_collision_s[0, selected] <= cfg.emergency_time_to_collision
            and scene.ego.speed <= cfg.emergency_max_ego_speed
        )
        if emergency:
            trajectory = _straight_braking(scene, vehicle, cfg.trajectory_steps, cfg.emergency_decel)
        else:
            # Trajectory.acceleration[k] is the acceleration that led to pose k (the ego's own at k = 0).
            trajectory = Trajectory(poses=proposals.poses[selected].copy(), speed=proposals.speed[selected].copy(),
                                    acceleration=np.append(scene.ego.acceleration, proposals.acceleration[selected]))
        timings["simulation"] += _ms(t)
        timings["total"] = _ms(t_start)

        return PlanResult(
            trajectory=trajectory, selected=selected, anchors=simulated, refined=simulated, predictions=prediction,
            scores={name: np.asarray(values).reshape(-1) for name, values in terms.as_dict().items()},
            timings_ms=timings,
            extras={
                "emergency_brake": emergency, "current_lane": lane_id, "reference_poses": proposals.poses[selected],
                "target_speeds": proposals.target_speed, "lateral_offsets": np.array([paths[i].offset for i in
                                                                                    proposals.path_index]),
                "idm_speed": proposals.speed,
            },
        )


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)
