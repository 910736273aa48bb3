"""Rear awareness for lane changes: does a candidate cut in front of traffic closing from behind?

The PDM score cannot see this: nuPlan's collision classification exempts tracks behind the ego and its TTC
check looks ahead only, so a plan that merges 9 m in front of a car closing at 5 m/s scores as well as one
that waits. This check is ours (MOBIL's safety criterion, Kesting et al. 2007, on predicted boxes).

For candidate c, step t (every ``stride``-th) and predicted agent a, in the frame of the ego box at t (centre
``c_t``, heading ``e_t``, normal ``n_t``), with the agent centre at ``(x, y)``, its half length ``l_a/2``:

    gap   g   = -x - l/2 - l_a/2              agent front bumper to ego rear bumper [m]
    lateral   |y| < (w + w_a)/2 + m_lat       the agent is in the ego's corridor
    closing   v_c = u_a . e_t - v_ego,t        [m/s]

Only agents that were not already behind the ego in its own lane at t = 0 count (a follower in the ego's lane
is that follower's business), and only at steps where the ego has moved sideways by more than ``min_shift``
from its start (it is entering another lane). Both are measured across the direction of the ego's lane at the
ego (``lane_heading``), not across the ego's heading: an ego angled 5 deg while it merges would otherwise see its
own-lane follower 85 m behind 7 m to the side, and its straight-on travel as a lane change. The step is unsafe if
the agent is behind (x < 0) and

    g < g_min + T_h u_a          (too short a gap at the follower's speed), or
    v_c > 0  and  v_c^2 / (2 max(g - s_0, eps)) > b_safe      (the follower would have to brake harder).

A candidate passes if no step is unsafe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from interact.core.dynamics import StateIndex, center_xy
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.types import AgentType, Scene, VehicleParams
from interact.prediction.base import Prediction


@dataclass(frozen=True)
class RearGapConfig:
    """Rear-gap check settings (module docstring); values chosen here, MOBIL-style."""

    min_gap: float = 2.0
    """g_min [m], the shortest bumper gap to a follower."""
    time_headway: float = 0.4
    """T_h [s] added to the gap per m/s of the follower's speed."""
    safe_decel: float = 3.0
    """b_safe [m/s^2], the hardest braking a lane change may impose on a follower (IDM's decel_max)."""
    standstill_gap: float = 1.0
    """s_0 [m], the gap the follower keeps when stopped."""
    lateral_margin: float = 0.3
    """m_lat [m], lateral clearance below which an agent counts as in the ego's corridor."""
    own_lane_half_width: float = 1.6
    """[m] an agent behind the ego within this lateral offset at t = 0 is its own-lane follower (ignored)."""
    min_shift: float = 0.5
    """[m] the ego's lateral displacement from its start from which a step counts as entering a lane."""
    stride: int = 2
    """Check every ``stride``-th step (0.2 s at the default, PDM's occupancy-map rate)."""


def rear_gap_ok(
    states: np.ndarray, rows: np.ndarray, prediction: Prediction, scene: Scene, vehicle: VehicleParams,
    config: RearGapConfig = RearGapConfig(), lane_heading: float | None = None,
) -> np.ndarray:
    """(C,) bool: candidate c (rear-axle states (C, T+1, 7)) judged against prediction anchor ``rows[c]`` keeps
    a safe gap to every agent closing from behind (module docstring). ``lane_heading`` [rad]: the direction of
    the ego's lane at the ego, across which own-lane followers and the sideways shift are measured (default the
    ego's heading)."""
    agents = scene.agents
    num_c, num_t = states.shape[0], states.shape[1]
    moving = (agents.types != AgentType.STATIC) & (agents.types != AgentType.PEDESTRIAN)
    if agents.num == 0 or not moving.any():
        return np.ones(num_c, dtype=bool)
    idx = np.flatnonzero(moving)
    steps = np.arange(0, num_t, config.stride)
    t_pred = np.minimum(steps, prediction.horizon)
    xy = prediction.xy[rows][:, idx][:, :, t_pred]  # (C, A, U, 2)
    vel = prediction.velocity[rows][:, idx][:, :, t_pred]
    valid = prediction.valid[rows][:, idx][:, :, t_pred]
    ego = states[:, steps]  # (C, U, 7)
    centre = center_xy(ego, vehicle)
    heading = ego[..., StateIndex.HEADING]
    e = np.stack([np.cos(heading), np.sin(heading)], axis=-1)[:, None]  # (C, 1, U, 2)
    n = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)[:, None]
    rel = xy - centre[:, None]
    lon, lat = (rel * e).sum(-1), (rel * n).sum(-1)  # (C, A, U)
    half_len_a = 0.5 * agents.length[idx][None, :, None]
    gap = -lon - 0.5 * vehicle.length - half_len_a
    corridor = np.abs(lat) < 0.5 * (vehicle.width + agents.width[idx][None, :, None]) + config.lateral_margin
    u = (vel * e).sum(-1)
    closing = u - ego[:, None, :, StateIndex.SPEED]
    # The ego's own-lane followers at t = 0, across the lane's direction.
    start = states[0, 0]
    psi0 = start[StateIndex.HEADING] if lane_heading is None else lane_heading
    e0 = np.array([np.cos(psi0), np.sin(psi0)])
    n0 = np.array([-e0[1], e0[0]])
    rel0 = np.stack([agents.x[idx, -1], agents.y[idx, -1]], axis=-1) - center_xy(start, vehicle)
    own_follower = (rel0 @ e0 < 0) & (np.abs(rel0 @ n0) < config.own_lane_half_width)
    shift = np.abs((states[:, steps, :2] - start[:2]) @ n0)  # (C, U) lateral displacement from the start
    brake = np.where(closing > 0, closing**2 / (2.0 * np.maximum(gap - config.standstill_gap, 1e-3)), 0.0)
    unsafe = (gap < config.min_gap + config.time_headway * np.maximum(u, 0.0)) | (brake > config.safe_decel)
    unsafe &= valid & corridor & (lon < 0) & ~own_follower[None, :, None] & (shift > config.min_shift)[:, None]
    return ~unsafe.any(axis=(1, 2))


JUNCTION_STOP_SPEED = 0.5
"""[m/s] below this an executed candidate counts as stopped (``stops_inside_junction``)."""


def stops_inside_junction(states: np.ndarray, road: RoadMap, vehicle: VehicleParams) -> np.ndarray:
    """(C,) bool: candidate c's executed states (C, T+1, 7) come to a stop (speed < ``JUNCTION_STOP_SPEED``) with the
    ego's centre inside a junction connector (``LaneKind.CONNECTOR``, the conflict zone), while the ego is not on a
    connector now. Gap acceptance (ours, the issue's "wait at the entry, never stop inside the zone"): a plan that
    enters the junction and then stops for priority traffic blocks the crossing traffic and gets stuck where the
    oncoming cars pass; the plan that waits before the entry stays outside every other movement's path."""
    connector = np.array([lane.kind == LaneKind.CONNECTOR for lane in road.lanes.values()] + [False])
    if not connector.any() or len(states) == 0:
        return np.zeros(len(states), dtype=bool)
    slots = road.lanes_at(center_xy(states, vehicle))
    inside = connector[np.where(slots < 0, -1, slots)].any(axis=-1)  # (C, T+1)
    if inside[0, 0]:
        return np.zeros(len(states), dtype=bool)  # already inside (every candidate starts at the ego): drive out
    stopped = np.abs(states[..., StateIndex.SPEED]) < JUNCTION_STOP_SPEED
    return (inside & stopped).any(axis=-1)
