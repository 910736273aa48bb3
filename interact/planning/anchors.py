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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from interact.core.control import LQRConfig, track
from interact.core.dynamics import rollout, state_from_ego
from interact.core.geometry import interpolate_polyline, polyline_arclength, project_to_polyline
from interact.core.timing import DT
from interact.core.types import Scene, VehicleParams
from interact.planning.paths import centerline_path, current_lane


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
    fallback_speed_limit: float = 15.0
    """v_lim [m/s] where a lane has none (PDM-Closed's fallback_target_velocity, REFERENCE §2)."""
    reference_steps: int = 90
    """Length of each reference (8 s output + the tracker's 1 s look-ahead)."""


@dataclass(frozen=True)
class AnchorSet:
    """The selected anchors and the candidates they came from.

    ``states`` (N, T+1, 7) rear-axle states; ``controls`` (N, T, 2) (acceleration, steering rate)
    that reproduce them; ``references`` (N, R, 3) the tracked reference poses; ``paths`` the path
    polylines Gamma (xy (P, 2), s (P,)); ``labels`` e.g. ``"lane=1_2 join=3.0s kappa=0.8"``;
    ``candidate_scores`` (C,) the ranking score of every candidate and ``indices`` (N,) which
    candidates were kept.
    """

    states: np.ndarray
    controls: np.ndarray
    references: np.ndarray
    paths: tuple[tuple[np.ndarray, np.ndarray], ...]
    labels: tuple[str, ...]
    candidate_scores: np.ndarray
    indices: np.ndarray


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


def candidate_paths(
    scene: Scene, config: AnchorConfig, here: str | None = None
) -> list[tuple[str, float, np.ndarray, np.ndarray, float]]:
    """Bézier-joined paths: (lane id, join time, xy (P, 2), s (P,), speed limit) per candidate path.
    ``here`` is the ego's current lane (``paths.current_lane``; computed when not given)."""
    ego = scene.ego
    road = scene.map
    start = np.array([ego.x, ego.y, ego.heading])
    here = current_lane(scene) if here is None else here
    lanes = [here, road.lanes[here].left, road.lanes[here].right]
    route_here, _ = road.nearest_lane(start[:2], ego.heading, candidates=scene.route.lane_ids)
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
        s_ego, _ = project_to_polyline(start[None, :2], xy, s)
        limit = road.lanes[lane_id].speed_limit or config.fallback_speed_limit
        for join_time in config.join_times:
            s_join = float(s_ego[0]) + max(config.min_join_distance, ego.speed * join_time)
            p_join, h_join = interpolate_polyline(xy, s, np.array([s_join]))
            curve = bezier_join(start, np.array([p_join[0, 0], p_join[0, 1], h_join[0]]))
            rest = xy[s > s_join + 0.5]
            path = np.concatenate([curve, rest], axis=0)
            out.append((lane_id, join_time, path, polyline_arclength(path), limit))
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
) -> AnchorSet:
    """Candidates from paths x speed profiles, tracked, scored by ``score_fn`` (states (1, C, T+1, 7)
    -> (1, C)), and reduced to ``config.num_anchors`` by farthest-point sampling. ``here`` is the
    ego's current lane (computed when not given)."""
    ego = scene.ego
    paths = candidate_paths(scene, config, here)
    kappa = np.asarray(config.speed_fractions)
    targets = np.concatenate([kappa * limit for *_, limit in paths])
    _, s_all = speed_profile(ego.speed, targets, config.reference_steps, config.accel, config.decel)
    refs, labels, path_of = [], [], []
    for p, (lane_id, join_time, xy, s, _) in enumerate(paths):
        pos, heading = interpolate_polyline(xy, s, s_all[p * len(kappa) : (p + 1) * len(kappa)])
        refs.append(np.concatenate([pos, heading[..., None]], axis=-1))
        labels += [f"lane={lane_id} join={join_time:.1f}s kappa={k:.1f}" for k in kappa]
        path_of += [p] * len(kappa)
    references = np.concatenate(refs, axis=0)  # (C, R+1, 3)
    state0 = state_from_ego(ego)
    controls, _ = track(state0, references, vehicle, lqr or LQRConfig(), num_steps=config.horizon)
    controls = np.clip(controls, u_min, u_max)
    states = rollout(state0, controls, vehicle)
    scores = score_fn(states[None])[0]
    keep = farthest_point_sampling(states[:, 1:, :2], int(np.argmax(scores)), config.num_anchors)
    return AnchorSet(
        states=states[keep],
        controls=controls[keep],
        references=references[keep],
        paths=tuple((paths[path_of[i]][2], paths[path_of[i]][3]) for i in keep),
        labels=tuple(labels[i] for i in keep),
        candidate_scores=scores,
        indices=keep,
    )


def farthest_point_sampling(xy: np.ndarray, first: int, num: int) -> np.ndarray:
    """Indices of ``num`` trajectories (C, T, 2) chosen greedily to maximise the distance to the
    already chosen ones, starting from ``first``. Distance = mean over t of ||p_t^i - p_t^j||.
    Returns fewer than ``num`` only if there are fewer candidates."""
    count = xy.shape[0]
    num = min(num, count)
    chosen = [first]
    nearest = np.linalg.norm(xy - xy[first], axis=-1).mean(axis=-1)
    for _ in range(num - 1):
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, np.linalg.norm(xy - xy[nxt], axis=-1).mean(axis=-1))
    return np.asarray(chosen)
