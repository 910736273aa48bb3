"""Anchor generation from map geometry (paper Sec. III-A).

1. Paths: the ego's lane, its left and right neighbours and the route lane beside the ego. The ego
   is generally offset from a lane in position and heading, so a cubic Bézier curve joins the
   current rear-axle pose ``(x0, y0, psi0)`` to a point ``l_m = (x_m, y_m, psi_m)`` on the lane,
   with inner control points a third of the chord along each heading; the lane's centreline
   continues after ``l_m``. Several join points (early / late merge) give the same manoeuvre at
   different urgency.
2. Speed profiles (Eq. 1-2): profile k targets ``v_k = kappa_k v_lim`` and approaches it at a
   constant rate,  ``v_{t+1} = min(v_t + a_acc dt, v_k)`` if ``v_t < v_k`` else
   ``max(v_t - a_dec dt, v_k)``;  ``s_{t+1} = s_t + v_{t+1} dt``;  reference ``p_t = Gamma(s_t)``.
3. Each reference is tracked by the LQR controller and rolled out with the kinematic bicycle model,
   which gives dynamically feasible candidates and their control sequences (clipped to the CEM's
   control bounds and rolled out again, so the kept controls reproduce the anchor exactly).
4. Candidates are ranked by the score; ``N`` anchors are chosen by farthest-point sampling in
   trajectory space (mean position distance over the horizon) seeded with the best candidate.

Closed-loop additions (each an ``AnchorConfig`` switch; ``AnchorConfig.paper()`` turns them off):

* ``speed_model = "idm"``: the kappa targets of each lane are unrolled with PDM-Closed's IDM against the leader
  on that lane (agents on or entering it under a constant-velocity forecast, stopped objects, red-light
  pseudo-objects), so every path has "follow the leader" variants; Eq. 1 is IDM's free-road limit. The
  target is also capped by the curvature ahead,
  ``v_cap(s) = min_{s' >= s} sqrt(v_c(s')^2 + 2 b_c (s' - s))``,
  ``v_c = min(sqrt(a_lat / |k|), r_max / |k|)`` (lateral-acceleration and yaw-rate limits, k the lane's
  curvature), so turns are entered at a speed the comfort bounds allow.
* ``join_max_heading_change``: a join point never lies beyond the point where its lane has turned by more
  than this from the lane heading beside the ego, so a Bézier chord does not cut through a junction turn.
* ``one_lane_at_a_time``: the route lane beside the ego is a path only when it is the ego's lane or a
  neighbour (lane changes toward a goal two lanes away happen one lane at a time).
* ``admissible_first``: farthest-point sampling runs over the admissible candidates (discrete PDM gates
  pass under the forecast) first and fills up with the others only when fewer than N are admissible;
  ``lane_coverage`` seeds it with the best candidate of every lane.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from interact.core.control import LQRConfig, track
from interact.core.dynamics import rollout, state_from_ego
from interact.core.geometry import interpolate_polyline, polyline_arclength, project_to_polyline
from interact.core.timing import DT
from interact.core.types import Scene, VehicleParams
from interact.planning.paths import centerline_path, current_lane, path_headings
from interact.planning.pdm_closed import Obstacles, PDMClosedConfig, ProposalPath, generate_proposals, obstacles_from
from interact.prediction.constant_velocity import ConstantVelocityPredictor


@dataclass(frozen=True)
class AnchorConfig:
    """Anchor generation settings; defaults follow the paper (Sec. III-A, IV-B)."""

    num_anchors: int = 5
    """N, anchors kept after farthest-point sampling (Sec. IV-B)."""
    horizon: int = 40
    """T, steps of 0.1 s per anchor (4 s, Sec. IV-B)."""
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    """kappa_k of the five speed profiles v_k = kappa_k v_lim (Sec. III-A, Eq. 1; the values are
    PDM-Closed's IDM speed-limit fractions, REFERENCE §2, as the paper does not list them)."""
    accel: float = 1.5
    """a_acc [m/s^2] of Eq. 1 (PDM-Closed's IDM accel_max, REFERENCE §2)."""
    decel: float = 3.0
    """a_dec [m/s^2] of Eq. 1 (PDM-Closed's IDM decel_max, REFERENCE §2)."""
    join_times: tuple[float, ...] = (1.5, 3.0, 4.5)
    """Look-ahead times [s] of the Bézier join points l_m: early, medium and late merge (Sec. III-A
    "varying the point"; distance = max(min_join_distance, v0 * time))."""
    min_join_distance: float = 8.0
    """Shortest chord [m] of a join (so a standing ego still gets a drivable curve)."""
    join_delays: tuple[float, ...] = (1.5, 3.0)
    """Delays [s] of extra paths into each neighbour lane that first follow the ego's lane for
    ``max(min_join_distance, v0 * delay)`` and then join over ``v0 * join_times[1]`` (ours: every join of Sec. III-A
    leaves at once, so when a car runs beside the ego no lane change is admissible until it has gone; a delayed
    join, with the target lane's IDM braking behind that car, drops back into the gap it leaves)."""
    fallback_speed_limit: float = 15.0
    """v_lim [m/s] where a lane has none (PDM-Closed's fallback_target_velocity, REFERENCE §2)."""
    reference_steps: int = 90
    """Length of each reference (8 s output + the tracker's 1 s look-ahead)."""
    speed_model: str = "idm"
    """``"constant-rate"``: Eq. 1-2 literally (the paper); ``"idm"``: the kappa targets unrolled with IDM against
    the leader on each lane and capped by curvature (module docstring; ours: no paper anchor keeps a gap, so
    every anchor ran into a braking leader and CEM had to invent the stop). IDM's s_0, T and exponent are
    PDM-Closed's (``PDMClosedConfig``), a_max / b are ``accel`` / ``decel``."""
    max_lateral_accel: float = 4.0
    """a_lat [m/s^2] of the curvature cap (ours; nuPlan's comfort bound is 4.89); 0 disables the cap."""
    max_yaw_rate: float = 0.85
    """r_max [rad/s] of the curvature cap (ours: below nuPlan's 0.95 comfort bound)."""
    curve_decel: float = 2.0
    """b_c [m/s^2] of the curvature cap's look-ahead: how early the ego slows for a turn (ours)."""
    own_lane_offset_join: bool = True
    """Join the ego's own lane along its centreline, shifted sideways by the ego's offset from it, the offset fading
    with a smoothstep to 0 over the join distance (a Frenet-frame join; ours), instead of a cubic Bézier chord to the
    join point. Where the lane curves from the ego on (a junction connector), the chord keeps straight longer than
    the lane, and plans ran 0.5-0.8 m outside a left turn (tune unprotected-turn s2210). Only where the lane turns by
    more than ``OFFSET_JOIN_MIN_TURN`` within the join distance; neighbour lanes keep the Bézier. Tune
    unprotected turns (30 runs, after the lane-raster fix of 2026-12-22): 0.937 -> 0.968, at-fault collisions
    1 -> 0; False is the paper's Bézier join."""
    join_max_heading_change: float = 0.35
    """[rad] a join point lies before its lane turns by more than this (about 20 deg; ours: the paper's fixed
    look-ahead times bridged 8 m-radius junction turns); ``inf`` disables."""
    idm_steps: int = 50
    """Steps of the IDM unroll (ours: the 4 s plan plus the tracker's 1 s look-ahead; later reference poses
    continue at the last speed and serve only the 8 s output)."""
    idm_update_rate: int = 4
    """Steps between leader searches of the IDM unroll (ours: 0.4 s, half PDM's rate of 2 steps, for latency;
    the leader is searched at the first step either way)."""
    idm_brake_limit: float = 6.0
    """Hardest IDM deceleration [m/s^2] (ours: PDM clips at b = 3 m/s^2, which cannot follow a leader braking
    at 5; 6 is the CEM's bound). b stays ``decel`` in IDM's desired gap, so normal following is unchanged."""
    one_lane_at_a_time: bool = True
    """Drop the route lane beside the ego as a path unless it is the ego's lane or a neighbour (ours)."""
    admissible_first: bool = True
    """Farthest-point sampling over discretely admissible candidates first (ours)."""
    lane_coverage: bool = True
    """Seed farthest-point sampling with the best candidate of every lane (admissible ones first), so each lane
    keeps an anchor (ours: the ranking forecast can make a whole lane look worse for a cycle, and a lane that
    gets no anchor gets no prediction, no refinement and no chance)."""

    @classmethod
    def paper(cls) -> AnchorConfig:
        """The paper's literal anchor generation (Sec. III-A): Eq. 1-2 speed profiles, fixed join times, the
        route lane as a path wherever it is, farthest-point sampling over all candidates."""
        return cls(speed_model="constant-rate", max_lateral_accel=0.0, join_max_heading_change=float("inf"),
                   one_lane_at_a_time=False, admissible_first=False, lane_coverage=False, join_delays=(),
                   own_lane_offset_join=False)

    def __post_init__(self) -> None:
        if any(not delay > 0.0 for delay in self.join_delays):
            raise ValueError(f"join_delays must be positive [s], got {self.join_delays!r}")
        if self.speed_model not in ("idm", "constant-rate"):
            raise ValueError(f"speed_model must be 'idm' or 'constant-rate', got {self.speed_model!r}")
        if self.max_lateral_accel < 0 or self.max_yaw_rate <= 0 or self.curve_decel <= 0:
            raise ValueError("need max_lateral_accel >= 0, max_yaw_rate > 0 and curve_decel > 0")


@dataclass(frozen=True)
class AnchorSet:
    """The selected anchors and the candidates they came from.

    ``states`` (N, T+1, 7) rear-axle states; ``controls`` (N, T, 2) (acceleration, steering rate)
    that reproduce them; ``references`` (N, R, 3) the tracked reference poses; ``paths`` the path
    polylines Gamma (xy (P, 2), s (P,)); ``labels`` e.g. ``"lane=1_2 join=3.0s kappa=0.8"``;
    ``candidate_scores`` (C,) the ranking score of every candidate and ``indices`` (N,) which
    candidates were kept; ``lane_ids`` (N,) the lane each anchor's path ends on (None where it follows no lane).
    """

    states: np.ndarray
    controls: np.ndarray
    references: np.ndarray
    paths: tuple[tuple[np.ndarray, np.ndarray], ...]
    labels: tuple[str, ...]
    candidate_scores: np.ndarray
    indices: np.ndarray
    lane_ids: tuple[str | None, ...] = ()


def bezier_join(start: np.ndarray, end: np.ndarray, num: int = 32) -> np.ndarray:
    """Cubic Bézier (num, 2) from pose ``start`` (x, y, psi) to pose ``end``; inner control points
    one third of the chord along each pose's heading, so the curve leaves and meets tangentially."""
    chord = float(np.hypot(end[0] - start[0], end[1] - start[1]))
    p0, p3 = start[:2], end[:2]
    p1 = p0 + chord / 3.0 * np.array([np.cos(start[2]), np.sin(start[2])])
    p2 = p3 - chord / 3.0 * np.array([np.cos(end[2]), np.sin(end[2])])
    u = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3


def speed_profile(
    v0: float, targets: np.ndarray, steps: int, accel: float, decel: float, dt: float = DT
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1-2 for several targets at once: speeds and arc lengths (K, steps+1), s_0 = 0.

    The recursion of Eq. 1 never overshoots its target, so it has the closed form
    ``v_t = min(v0 + a_acc t dt, v_k)`` if ``v0 < v_k`` else ``max(v0 - a_dec t dt, v_k)``.
    """
    targets = np.asarray(targets, dtype=float)[:, None]
    t = np.arange(steps + 1) * dt
    v = np.where(v0 < targets, np.minimum(v0 + accel * t, targets), np.maximum(v0 - decel * t, targets))
    s = np.concatenate([np.zeros((len(targets), 1)), np.cumsum(v[:, 1:] * dt, axis=1)], axis=1)
    return v, s


OFFSET_JOIN_MIN_TURN = 0.1
"""[rad] ``own_lane_offset_join`` applies where the own lane turns by more than this within the join distance."""
MIN_CAPPED_JOIN = 3.0
"""[m] shortest join when a turn caps it (ours: a shorter Bézier chord asks for more steering than the bicycle's
rate limit gives)."""


def _turn_distance(xy: np.ndarray, s: np.ndarray, s_from: float, max_change: float) -> float:
    """Arc length [m] from ``s_from`` to the first vertex where the path heading differs from its heading at
    ``s_from`` by more than ``max_change`` [rad]; inf if it never does."""
    if not np.isfinite(max_change):
        return np.inf
    heading = path_headings(xy)
    h0 = np.interp(s_from, s, heading)
    beyond = np.flatnonzero((s > s_from) & (np.abs(heading - h0) > max_change))
    return float(s[beyond[0]] - s_from) if beyond.size else np.inf


def curvature_speed_cap(xy: np.ndarray, s: np.ndarray, config: AnchorConfig, spacing: float = 0.5) -> np.ndarray:
    """Speed cap (G,) [m/s] on the grid ``g * spacing`` of a path (module docstring): the largest speed from
    which the ego can slow at ``curve_decel`` to every later point's curvature speed
    ``min(sqrt(a_lat / |k|), r_max / |k|)``. Closed form of the backward recursion: with
    ``c(s') = v_c(s')^2 + 2 b_c s'``, ``v_cap(s)^2 = min_{s' >= s} c(s') - 2 b_c s`` (a reverse running min).
    Curvature is the heading's derivative on the grid, averaged over 3 m (polyline vertices carry it in steps)."""
    grid = np.arange(0.0, float(s[-1]) + spacing, spacing)
    if config.max_lateral_accel <= 0.0:
        return np.full(len(grid), np.inf)
    heading = np.interp(grid, s, path_headings(xy))
    window = max(int(round(3.0 / spacing)), 1)
    kappa = np.abs(np.gradient(heading, spacing))
    kappa = np.convolve(kappa, np.ones(window) / window, mode="same")
    kappa = np.maximum(kappa, 1e-4)
    v_c = np.minimum(np.sqrt(config.max_lateral_accel / kappa), config.max_yaw_rate / kappa)
    c = v_c**2 + 2.0 * config.curve_decel * grid
    running = np.minimum.accumulate(c[::-1])[::-1]
    return np.sqrt(np.maximum(running - 2.0 * config.curve_decel * grid, 0.0))


def idm_progress(
    scene: Scene, lanes: list[str], targets: np.ndarray, obstacles: Obstacles, config: AnchorConfig,
    vehicle: VehicleParams,
) -> np.ndarray:
    """Arc length travelled (len(lanes), M, R+1) [m] from the ego by IDM on each lane's centreline with targets
    (len(lanes), M) [m/s] against that lane's leader (``pdm_closed.generate_proposals``), capped by curvature."""
    steps = min(config.idm_steps, config.reference_steps)
    idm = replace(PDMClosedConfig(), accel_max=config.accel, decel_max=config.decel, trajectory_steps=steps,
                  proposal_steps=min(config.horizon, steps), leading_agent_update_rate=config.idm_update_rate,
                  brake_limit=config.idm_brake_limit)
    ego = scene.ego
    length = max(float(np.max(targets)), ego.speed) * config.reference_steps * DT + 30.0
    paths, caps = [], []
    for lane_id in lanes:
        xy, s = centerline_path(scene, lane_id, length)
        paths.append(ProposalPath(xy, s, path_headings(xy), 0.0))
        caps.append(curvature_speed_cap(xy, s, config))
    grid = max(len(c) for c in caps)
    cap = np.stack([np.pad(c, (0, grid - len(c)), mode="edge") for c in caps])
    proposals = generate_proposals(scene, paths, targets, obstacles, idm, vehicle, speed_cap=cap)
    travelled = proposals.progress - proposals.progress[:, :1]
    # Beyond the IDM unroll the reference goes on at the last speed (only the tracker's look-ahead reads it).
    extra = config.reference_steps - steps
    tail = travelled[:, -1:] + proposals.speed[:, -1:] * DT * np.arange(1, extra + 1)
    return np.concatenate([travelled, tail], axis=1).reshape(len(lanes), targets.shape[1], -1)


def leader_obstacles(scene: Scene, config: AnchorConfig, vehicle: VehicleParams) -> Obstacles:
    """Leader candidates for the IDM speed model: every agent under a constant-velocity forecast over
    ``config.reference_steps`` (``pdm_closed.obstacles_from``)."""
    state0 = state_from_ego(scene.ego)
    forecast = ConstantVelocityPredictor().predict(scene, state0[None, None], config.reference_steps)
    return obstacles_from(scene, forecast, vehicle)


def route_lane_at_ego(scene: Scene) -> str:
    """The route lane nearest to the ego (``RoadMap.nearest_lane`` among ``scene.route.lane_ids``, matching the
    ego's heading); ``KeyError`` when no route lane is in the map."""
    ego = scene.ego
    return scene.map.nearest_lane(np.array([ego.x, ego.y]), ego.heading, candidates=scene.route.lane_ids)[0]


def candidate_paths(
    scene: Scene, config: AnchorConfig, here: str | None = None, route_lane: str | None = None
) -> list[tuple[str, float, np.ndarray, np.ndarray, float]]:
    """Bézier-joined paths: (lane id, join time, xy (P, 2), s (P,), speed limit) per candidate path; a negative join
    time is minus the delay of a delayed join (``join_delays``).
    ``here`` is the ego's current lane (``paths.current_lane``) and ``route_lane`` the route lane nearest to the
    ego (``route_lane_at_ego``); each is computed when not given."""
    ego = scene.ego
    road = scene.map
    start = np.array([ego.x, ego.y, ego.heading])
    here = current_lane(scene) if here is None else here
    lanes = [here, road.lanes[here].left, road.lanes[here].right]
    route_here = route_lane_at_ego(scene) if route_lane is None else route_lane
    if not config.one_lane_at_a_time or route_here in lanes:
        lanes.append(route_here)
    limit_here = road.lanes[here].speed_limit or config.fallback_speed_limit
    length = max(limit_here, ego.speed) * config.reference_steps * DT + 30.0
    out = []
    seen: set[str] = set()
    for lane_id in lanes:
        if lane_id is None or lane_id in seen:
            continue
        seen.add(lane_id)
        xy, s = centerline_path(scene, lane_id, length)
        s_ego, d_ego = project_to_polyline(start[None, :2], xy, s)
        limit = road.lanes[lane_id].speed_limit or config.fallback_speed_limit
        reach = _turn_distance(xy, s, float(s_ego[0]), config.join_max_heading_change)
        # Where the own lane curves within this distance, its joins follow the centreline (``offset_join``).
        curves_within = (_turn_distance(xy, s, float(s_ego[0]), OFFSET_JOIN_MIN_TURN)
                         if config.own_lane_offset_join and lane_id == here else np.inf)
        used: list[float] = []
        for join_time in config.join_times:
            distance = max(config.min_join_distance, ego.speed * join_time)
            if distance > reach:  # the lane turns before the join point: join before the turn
                distance = max(reach, MIN_CAPPED_JOIN)
            if any(abs(distance - d) < 1.0 for d in used):
                continue  # capped joins collapse onto one path
            used.append(distance)
            s_join = float(s_ego[0]) + distance
            if curves_within < distance:
                curve = offset_join(xy, s, float(s_ego[0]), float(d_ego[0]), s_join)
            else:
                p_join, h_join = interpolate_polyline(xy, s, np.array([s_join]))
                curve = bezier_join(start, np.array([p_join[0, 0], p_join[0, 1], h_join[0]]))
            rest = xy[s > s_join + 0.5]
            path = np.concatenate([curve, rest], axis=0)
            out.append((lane_id, join_time, path, polyline_arclength(path), limit))
        if lane_id == here:
            here_path = (xy, s, float(s_ego[0]))
        elif config.join_delays:
            out += _delayed_joins(start, here_path, lane_id, xy, s, limit, ego.speed, config)
    return out


def offset_join(xy: np.ndarray, s: np.ndarray, s_from: float, offset: float, s_to: float, num: int = 32) -> np.ndarray:
    """``num`` points (num, 2) [m] of the centreline (xy (P, 2), s (P,)) between arc lengths ``s_from`` and ``s_to``,
    moved to the left by ``offset * (1 - 3 u^2 + 2 u^3)``, u = (s - s_from) / (s_to - s_from): the ego's lateral
    offset (left positive) at the start, fading smoothly (zero slope at both ends) to the centreline at the join
    point."""
    s_q = np.linspace(s_from, s_to, num)
    u = (s_q - s_from) / max(s_to - s_from, 1e-9)
    pos, heading = interpolate_polyline(xy, s, s_q)
    shift = offset * (1.0 - 3.0 * u**2 + 2.0 * u**3)
    return pos + shift[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)


def _delayed_joins(start: np.ndarray, here_path: tuple[np.ndarray, np.ndarray, float], lane_id: str,
                   xy: np.ndarray, s: np.ndarray, limit: float, speed: float,
                   config: AnchorConfig) -> list[tuple[str, float, np.ndarray, np.ndarray, float]]:
    """``join_delays``' paths into lane ``lane_id`` (centreline xy, s): a Bézier onto the ego's lane (``here_path``:
    its centreline xy, s and the ego's arc length on it) at the delay distance, a second Bézier from there onto
    the target lane, then the target lane: (lane id, -delay, xy, s, limit), the negative join time marking a delayed
    join (labelled ``join-after=``)."""
    here_xy, here_s, s_here = here_path
    out = []
    for delay in config.join_delays:
        stay = max(config.min_join_distance, speed * delay)
        p_stay, h_stay = interpolate_polyline(here_xy, here_s, np.array([s_here + stay]))
        mid = np.array([p_stay[0, 0], p_stay[0, 1], h_stay[0]])
        s_mid, _ = project_to_polyline(mid[None, :2], xy, s)
        s_join = float(s_mid[0]) + max(config.min_join_distance, speed * config.join_times[len(config.join_times) // 2])
        p_join, h_join = interpolate_polyline(xy, s, np.array([s_join]))
        first = bezier_join(start, mid)
        second = bezier_join(mid, np.array([p_join[0, 0], p_join[0, 1], h_join[0]]))
        path = np.concatenate([first, second[1:], xy[s > s_join + 0.5]], axis=0)
        out.append((lane_id, -delay, path, polyline_arclength(path), limit))
    return out


def generate_anchors(
    scene: Scene,
    score_fn: Callable[[np.ndarray], np.ndarray],
    config: AnchorConfig,
    u_min: np.ndarray,
    u_max: np.ndarray,
    vehicle: VehicleParams,
    lqr: LQRConfig | None = None,
    here: str | None = None,
    obstacles: Obstacles | None = None,
    admissible_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    route_lane: str | None = None,
) -> AnchorSet:
    """Candidates from paths x speed profiles, tracked, scored by ``score_fn`` (states (1, C, T+1, 7)
    -> (1, C)), and reduced to ``config.num_anchors`` by farthest-point sampling. ``here`` is the
    ego's current lane (computed when not given). ``obstacles`` (the leader candidates of a constant-velocity
    forecast over ``reference_steps``, ``leader_obstacles``) serves ``speed_model="idm"`` (computed when not given);
    ``admissible_fn`` (states (1, C, T+1, 7) -> (C,) bool) by ``admissible_first``; ``route_lane`` is
    ``candidate_paths``'."""
    ego = scene.ego
    paths = candidate_paths(scene, config, here, route_lane)
    kappa = np.asarray(config.speed_fractions)
    if config.speed_model == "idm":
        if obstacles is None:
            obstacles = leader_obstacles(scene, config, vehicle)
        lanes = list(dict.fromkeys(lane_id for lane_id, *_ in paths))
        limits = {lane_id: limit for lane_id, *_, limit in paths}
        travelled = idm_progress(scene, lanes, kappa[None] * np.array([[limits[lane] for lane in lanes]]).T,
                                 obstacles, config, vehicle)
        s_all = np.concatenate([travelled[lanes.index(lane_id)] for lane_id, *_ in paths])
    else:
        targets = np.concatenate([kappa * limit for *_, limit in paths])
        _, s_all = speed_profile(ego.speed, targets, config.reference_steps, config.accel, config.decel)
    refs, labels, path_of = [], [], []
    for p, (lane_id, join_time, xy, s, _) in enumerate(paths):
        pos, heading = interpolate_polyline(xy, s, s_all[p * len(kappa) : (p + 1) * len(kappa)])
        refs.append(np.concatenate([pos, heading[..., None]], axis=-1))
        join = f"join={join_time:.1f}s" if join_time >= 0 else f"join-after={-join_time:.1f}s"
        labels += [f"lane={lane_id} {join} kappa={k:.1f}" for k in kappa]
        path_of += [p] * len(kappa)
    references = np.concatenate(refs, axis=0)  # (C, R+1, 3)
    state0 = state_from_ego(ego)
    controls, _ = track(state0, references, vehicle, lqr or LQRConfig(), num_steps=config.horizon)
    controls = np.clip(controls, u_min, u_max)
    states = rollout(state0, controls, vehicle)
    scores = score_fn(states[None])[0]
    pool = np.arange(len(scores))
    if config.admissible_first and admissible_fn is not None:
        admissible = np.flatnonzero(admissible_fn(states[None]))
        pool = admissible if admissible.size else pool
    first = [int(pool[np.argmax(scores[pool])])]
    if config.lane_coverage:  # the best candidate of every other lane next, so no lane goes unexplored
        lane_of = np.array([paths[path_of[i]][0] for i in range(len(scores))])
        for lane_id in [lane for lane in dict.fromkeys(lane_of[pool]) if lane != lane_of[first[0]]]:
            members = pool[lane_of[pool] == lane_id]
            first.append(int(members[np.argmax(scores[members])]))
        first = first[: config.num_anchors]
    keep = farthest_point_sampling(states[:, 1:, :2], first, config.num_anchors, pool)
    return AnchorSet(
        states=states[keep],
        controls=controls[keep],
        references=references[keep],
        paths=tuple((paths[path_of[i]][2], paths[path_of[i]][3]) for i in keep),
        labels=tuple(labels[i] for i in keep),
        candidate_scores=scores,
        indices=keep,
        lane_ids=tuple(paths[path_of[i]][0] for i in keep),
    )


def farthest_point_sampling(xy: np.ndarray, first: int | list[int], num: int,
                            pool: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``num`` trajectories (C, T, 2) chosen greedily to maximise the distance to the
    already chosen ones, starting from ``first`` (one index or several seeds). Distance = mean over t of
    ||p_t^i - p_t^j||. With ``pool`` (indices), candidates are drawn from the pool first and from the rest only
    once the pool is used up. Returns fewer than ``num`` only if there are fewer candidates."""
    count = xy.shape[0]
    num = min(num, count)
    chosen = [first] if isinstance(first, int | np.integer) else list(first)
    nearest = np.min([np.linalg.norm(xy - xy[c], axis=-1).mean(axis=-1) for c in chosen], axis=0)
    preferred = np.zeros(count, dtype=bool)
    preferred[np.arange(count) if pool is None else pool] = True
    for _ in range(num - len(chosen)):
        taken = np.zeros(count, dtype=bool)
        taken[chosen] = True
        open_pool = preferred & ~taken
        # Pool members first: the rest are ranked below every untaken pool member.
        rank = np.where(open_pool, nearest, np.where(taken, -np.inf, -1.0 / (1.0 + nearest)))
        nxt = int(np.argmax(rank))
        chosen.append(nxt)
        nearest = np.minimum(nearest, np.linalg.norm(xy - xy[nxt], axis=-1).mean(axis=-1))
    return np.asarray(chosen)
