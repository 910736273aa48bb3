"""nuPlan closed-loop (CLS) and interPlan metrics over a ``RunLog`` (REFERENCE_scoring_nuplan_interplan.md §3.3-3.4,
§4.5). Every metric is a pure function ``metric(log) -> MetricResult`` (its score and its details), vectorised over
time and agents; ``cls_score`` aggregates them::

    score = Π_{m in multiplicative} s_m  x  Σ_k w_k s_k / Σ_k w_k                                     (§3.3)
    multiplicative: no_ego_at_fault_collisions, drivable_area_compliance, ego_is_making_progress,
                    driving_direction_compliance
    weights w_k:    ego_progress_along_expert_route 5, time_to_collision_within_bound 5, speed_limit_compliance 4,
                    ego_is_comfortable 2 (+ lane_changes_to_goal 4 on interPlan lane-change scenarios, §4.5)

``plan_consistency`` (the executed position 2 s after each plan against that plan) is a diagnostic beside them,
no term of the score.

Geometry: the ego box is the vehicle's footprint around its centre (rear axle + ``rear_axle_to_center`` along the
heading); corners in ``box_corners`` order FL, RL, RR, FR. Agent boxes are centred. Two boxes collide when their
separating-axis overlap is positive (touching boxes, a measure-zero case, do not). Lane membership and the
drivable area come from the map rasters (``RoadMap.lanes_at`` / ``signed_distance``, 0.2 m cells).

Where this differs from nuplan-devkit it is for want of its map API: "lanes" are the ``RoadMap`` lanes (junction
connectors included, nuPlan's lane connectors); the expert route is the log's route lane chain (interPlan replaces
the expert trajectory by the route centreline, §4.4); an intersection is a ``LaneKind.CONNECTOR`` lane. The lane the
ego drives in at each step is tracked along the run as nuPlan's ``get_route`` does (``driven_lanes``).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from interact.core.comfort import COMFORT_BOUNDS
from interact.core.comfort import comfort_signals as core_comfort_signals
from interact.core.dynamics import StateIndex, center_xy
from interact.core.geometry import (
    box_corners,
    box_overlap_depth,
    project_to_polyline,
    segment_intersects_box,
    wrap_angle,
)
from interact.core.roadmap import LaneKind
from interact.core.types import AgentType
from interact.sim.log import RunLog

# ---------------------------------------------------------------------------------------------- thresholds
STOPPED_SPEED = 0.05
"""[m/s] ego / track at most this fast is stopped in the collision classification (§1.3, ``is_track_stopped``)."""
AGENT_BEHIND_DEG = 150.0
"""Track behind the ego when the angle between ego heading and rear axle -> track centre exceeds it (§1.3)."""
AGENT_AHEAD_DEG = 30.0
"""Track ahead of the ego when that angle is below it (§3.4 TTC)."""
COLLISION_THRESHOLDS = {"vehicle": 0, "vru": 0, "object": 1}
"""``max_violation_threshold_{vehicle,vru,object}`` of no_ego_at_fault_collisions (§3.4)."""
DRIVABLE_TOLERANCE = 0.3
"""[m] drivable_area_compliance ``max_violation_threshold`` (§3.4)."""
DIRECTION_HORIZON_S = 1.0
"""[s] driving_direction_compliance ``time_horizon`` (§3.4)."""
DIRECTION_COMPLIANCE_M, DIRECTION_VIOLATION_M = 2.0, 6.0
"""[m] driving direction: D < 2 -> 1, D < 6 -> 0.5, else 0 (§3.4)."""
PROGRESS_THRESHOLD_M = 2.0
"""[m] ``score_progress_threshold`` of ego_progress_along_expert_route (§3.4)."""
MIN_PROGRESS_RATIO = 0.2
"""``min_progress_threshold`` of ego_is_making_progress (§3.4)."""
TTC_STEP_S, TTC_HORIZON_S, LEAST_MIN_TTC_S = 0.1, 3.0, 0.95
"""[s] time_to_collision_within_bound: projection step, horizon, bound (§3.4)."""
TTC_STOPPED_SPEED = 5e-3
"""[m/s] steps with a slower ego are skipped by the TTC check (§3.4)."""
MAX_OVERSPEED = 2.23
"""[m/s] speed_limit_compliance ``max_overspeed_value_threshold`` (§3.4)."""
LANE_CHANGE_FALLBACK = 0.2607
"""interPlan's lane_changes_to_goal score when the initial lane-change count is undefined (§4.5)."""
WEIGHTS = {
    "ego_progress_along_expert_route": 5.0,
    "time_to_collision_within_bound": 5.0,
    "speed_limit_compliance": 4.0,
    "ego_is_comfortable": 2.0,
    "lane_changes_to_goal": 4.0,
}
"""CLS weights (§3.3) and interPlan's lane_changes_to_goal weight (§4.5)."""
MULTIPLICATIVE = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress", "driving_direction_compliance"
)
"""The multiplicative set of CLS and of interPlan's default (lane-change) types (§3.3, §4.5)."""
PASSING_MULTIPLICATIVE = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress", "passes_obstacle"
)
"""interPlan's multiplicative set of the stopped-vehicle and construction types (§4.5): passing needs the oncoming /
closed lane, so driving_direction_compliance joins the weighted mean (weight 1)."""
MULTIPLICATIVE_BY_TYPE = {
    "parked-vehicle": PASSING_MULTIPLICATIVE,
    "construction": PASSING_MULTIPLICATIVE,
    "jaywalker": (*MULTIPLICATIVE, "passes_obstacle"),
}
"""Scenario type -> its multiplicative set where it differs from ``MULTIPLICATIVE`` (interPlan, §4.5)."""


@dataclass(frozen=True)
class MetricResult:
    """A metric's score in [0, 1] and its details (JSON-serialisable values)."""

    score: float
    details: dict[str, Any] = field(default_factory=dict)


class CollisionType(enum.IntEnum):
    """nuPlan's collision classes, in the order they are tested (§1.3)."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_REAR = 2
    ACTIVE_FRONT = 3
    ACTIVE_LATERAL = 4


# ---------------------------------------------------------------------------------------------- geometry
def _ego_boxes(log: RunLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego box centres (N+1, 2), headings (N+1,) and corners (N+1, 4, 2) [m]."""
    heading = log.ego[:, StateIndex.HEADING]
    centre = center_xy(log.ego, log.vehicle)
    return centre, heading, box_corners(centre, heading, log.vehicle.length, log.vehicle.width)


def _agent_centres(log: RunLog) -> np.ndarray:
    """Agent box centres (N+1, A, 2) [m]."""
    return np.stack([log.agents.x, log.agents.y], axis=-1)


def _relative_angle(log: RunLog, track_xy: np.ndarray) -> np.ndarray:
    """Angle [rad] (N+1, A) between the ego heading and the vector rear axle -> track centre (nuPlan
    ``is_agent_ahead`` / ``is_agent_behind``); ``track_xy`` (N+1, A, 2)."""
    rel = track_xy - log.ego[:, None, :2]
    h = log.ego[:, None, StateIndex.HEADING]
    along = rel[..., 0] * np.cos(h) + rel[..., 1] * np.sin(h)
    across = -rel[..., 0] * np.sin(h) + rel[..., 1] * np.cos(h)
    return np.abs(np.arctan2(across, along))


def _in_common_or_connected_lanes(log: RunLog, corners: np.ndarray) -> np.ndarray:
    """(N+1,) whether the four ego corners lie in one common lane or in lanes connected to one lane by a successor
    / predecessor link (nuPlan ``get_timestamps_in_common_or_connected_route_objs``). False when a corner is in no
    lane (off-road or in a lane-less area) or the box straddles two side-by-side lanes."""
    road = log.map
    num_lanes = len(road.lane_ids)
    # near[i, j]: lane j is lane i or one of its successors / predecessors; row / column L is "no lane".
    near = np.zeros((num_lanes + 1, num_lanes + 1), dtype=bool)
    near[np.arange(num_lanes), np.arange(num_lanes)] = True
    for i, lane in enumerate(road.lanes.values()):
        for other in (*lane.successors, *lane.predecessors):
            if other in road.lane_index:
                near[i, road.lane_index[other]] = True
    slots = road.lanes_at(corners).astype(np.int64)  # (N+1, 4 corners, 4 slots)
    slots = np.where(slots < 0, num_lanes, slots)
    candidates = slots.reshape(len(slots), -1)  # (N+1, 16): every lane holding some corner
    # hit[t, c, k]: corner k's lanes include candidate c or a lane connected to it.
    hit = near[candidates[:, :, None, None], slots[:, None, :, :]].any(axis=-1)
    return (hit.all(axis=-1) & (candidates < num_lanes)).any(axis=-1)


def driven_lanes(log: RunLog) -> np.ndarray:
    """The lane index (N+1,) the ego centre drives in at each step, -1 where no lane holds it: nuPlan's
    ``route_extractor.get_route`` + ``remove_extra_lane_connectors`` (the ``ego_driven_route`` of
    driving_direction_compliance, §3.4), which follows the ego's lane by continuity instead of taking whichever of
    the overlapping lanes a point lookup reports first (in a junction those include connectors of other turns
    running other ways).

    Forward, with H_t the lanes holding the centre at step t and C_t the candidate set:
    C_t = C_{t-1} ∩ H_t, else succ(C_{t-1}) ∩ H_t (the ego entered a successor), else a fresh search: the
    driving lanes in H_t, else its connectors (nuPlan queries the lane layer before the lane connectors).
    Backward, so that a set of overlapping connectors resolves to the one the ego ends up taking: a set with more
    than one lane becomes C_{t+1} where that is a proper subset, else its members leading into C_{t+1}.
    Per step the previous step's lane is kept while it is a candidate; otherwise the candidate whose centreline
    heading at the projection of the centre is closest to the ego heading, then the one nearest to its centreline
    (nuPlan takes the map's first object, which has no meaningful order; this choice never picks a lane running
    against the ego when one running with it holds the pose). Without a predecessor's memory or where only
    lanes of the other direction hold the centre, those are chosen: genuine wrong-way driving still counts.
    """
    road = log.map
    centre = center_xy(log.ego, log.vehicle)
    lanes = list(road.lanes.values())
    successors = [{road.lane_index[s] for s in lane.successors if s in road.lane_index} for lane in lanes]
    here = [{int(i) for i in row if i >= 0} for row in road.lanes_at(centre)]

    candidates: list[set[int]] = []
    previous: set[int] = set()
    for holding in here:
        current = previous & holding
        if not current:
            current = {j for i in previous for j in successors[i]} & holding
        if not current:
            current = {i for i in holding if lanes[i].kind != LaneKind.CONNECTOR} or holding
        candidates.append(current)
        previous = current
    for t in range(len(candidates) - 2, -1, -1):
        current, following = candidates[t], candidates[t + 1]
        if len(current) > 1 and following:
            leading = {i for i in current if successors[i] & following}
            candidates[t] = following if following < current else leading or current

    def mismatch(index: int, t: int) -> tuple[float, float]:
        lane = lanes[index]
        s, lateral = project_to_polyline(centre[t][None], lane.centerline, lane.arclength)
        lane_heading = np.interp(np.clip(s[0], 0.0, lane.length), lane.arclength, np.unwrap(lane.heading))
        return abs(float(wrap_angle(log.ego[t, StateIndex.HEADING] - lane_heading))), abs(float(lateral[0]))

    chosen = np.full(len(here), -1, dtype=np.int64)
    for t, current in enumerate(candidates):
        if t and chosen[t - 1] in current:
            chosen[t] = chosen[t - 1]
        elif current:
            chosen[t] = min(sorted(current), key=lambda i: mismatch(i, t))
    return chosen


# ---------------------------------------------------------------------------------------------- collisions
@dataclass(frozen=True)
class _Collisions:
    """First collision of each track: ``step`` (A,) (-1 = none), ``kind`` (A,) ``CollisionType`` (-1 = none),
    ``at_fault`` (A,) bool."""

    step: np.ndarray
    kind: np.ndarray
    at_fault: np.ndarray


def _collisions(log: RunLog) -> _Collisions:
    centre, heading, corners = _ego_boxes(log)
    tr = log.agents
    overlap = box_overlap_depth(
        centre[:, None], heading[:, None], log.vehicle.length, log.vehicle.width,
        _agent_centres(log), tr.heading, tr.length[None], tr.width[None],
    )
    hit = np.nan_to_num(overlap, nan=-1.0) > 0.0
    hit &= tr.valid
    collided = hit.any(axis=0)
    step = np.where(collided, np.argmax(hit, axis=0), -1)
    agents = np.flatnonzero(collided)
    t = step[agents]
    kind = np.full(tr.num, -1, dtype=np.int64)
    at_fault = np.zeros(tr.num, dtype=bool)
    if agents.size:
        ego_speed = np.abs(log.ego[t, StateIndex.SPEED])
        track_stopped = (tr.types[agents] == AgentType.STATIC) | (tr.speed[t, agents] <= STOPPED_SPEED)
        behind = _relative_angle(log, _agent_centres(log))[t, agents] > np.radians(AGENT_BEHIND_DEG)
        front = segment_intersects_box(
            corners[t, 0], corners[t, 3], _agent_centres(log)[t, agents], tr.heading[t, agents],
            tr.length[agents], tr.width[agents],
        )
        # nuPlan's order: the first matching class wins.
        k = np.select(
            [ego_speed <= STOPPED_SPEED, track_stopped, behind, front],
            [CollisionType.STOPPED_EGO, CollisionType.STOPPED_TRACK, CollisionType.ACTIVE_REAR,
             CollisionType.ACTIVE_FRONT],
            CollisionType.ACTIVE_LATERAL,
        )
        between_lanes = ~_in_common_or_connected_lanes(log, corners)[t]
        kind[agents] = k
        at_fault[agents] = (
            (k == CollisionType.ACTIVE_FRONT) | (k == CollisionType.STOPPED_TRACK)
            | ((k == CollisionType.ACTIVE_LATERAL) & between_lanes)
        )
    return _Collisions(step, kind, at_fault)


def _category(agent_type: int) -> str:
    if agent_type == AgentType.STATIC:
        return "object"
    if agent_type in (AgentType.PEDESTRIAN, AgentType.CYCLIST):
        return "vru"
    return "vehicle"


def no_ego_at_fault_collisions(log: RunLog) -> MetricResult:
    """nuPlan ``no_ego_at_fault_collisions`` (§3.4, classification §1.3).

    Each track's first overlap with the ego is classified: stopped ego (ego speed <= 0.05 m/s); stopped track
    (static objects always, agents at <= 0.05 m/s); active rear (track centre > 150 deg from the ego heading, seen
    from the rear axle); active front (the front bumper FL-FR touches the track box); else active lateral. At fault:
    front, stopped track, and lateral while the ego corners are not in common / connected lanes. Score
    Π_cat max(0, 1 - n_cat / (thr_cat + 1)) over vehicles (thr 0), VRUs (pedestrians, cyclists; 0) and objects (1).
    Details: every collision (track id, step, type, at fault) and the at-fault counts per category.
    """
    col = _collisions(log)
    counts = dict.fromkeys(COLLISION_THRESHOLDS, 0)
    events = []
    for a in np.flatnonzero(col.step >= 0):
        cat = _category(int(log.agents.types[a]))
        events.append({"track": log.agents.ids[a], "step": int(col.step[a]), "type": CollisionType(col.kind[a]).name,
                       "category": cat, "at_fault": bool(col.at_fault[a])})
        counts[cat] += int(col.at_fault[a])
    score = float(np.prod([max(0.0, 1.0 - n / (COLLISION_THRESHOLDS[c] + 1)) for c, n in counts.items()]))
    return MetricResult(score, {"collisions": events, "at_fault_counts": counts})


# ---------------------------------------------------------------------------------------------- map compliance
def drivable_area_compliance(log: RunLog) -> MetricResult:
    """nuPlan ``drivable_area_compliance`` (§3.4): 0 if at any step an ego corner lies more than 0.3 m outside the
    drivable area (signed distance of the corner to its boundary), else 1. Details: the largest corner distance
    outside [m] (negative: always inside) and the first violating step (-1 = none)."""
    _, _, corners = _ego_boxes(log)
    outside = log.map.signed_distance(corners).max(axis=-1)  # (N+1,)
    violation = outside > DRIVABLE_TOLERANCE
    first = int(np.argmax(violation)) if violation.any() else -1
    return MetricResult(float(not violation.any()), {"max_distance_outside_m": float(outside.max()),
                                                     "first_violation_step": first})


def driving_direction_compliance(log: RunLog) -> MetricResult:
    """nuPlan ``driving_direction_compliance`` (§3.4).

    Per step, the progress [m] of the ego centre along the centreline of the lane it drives in (``driven_lanes``;
    arc length of the closest centreline point, minus the previous step's on the same lane; 0 on the step it enters
    a lane and off lanes); summed over sliding windows of the last 1 s (n = 10 steps: steps t - n .. t);
    D = |min window sum|. D < 2 m -> 1, D < 6 m -> 0.5, else 0. Details: D [m].
    """
    centre, _, _ = _ego_boxes(log)
    lane = driven_lanes(log)
    s = np.full(len(centre), np.nan)
    lanes = list(log.map.lanes.values())
    for index in np.unique(lane[lane >= 0]):
        on = lane == index
        road_lane = lanes[index]
        proj, _ = project_to_polyline(centre[on], road_lane.centerline, road_lane.arclength)
        s[on] = np.clip(proj, 0.0, road_lane.length)
    same = (lane[1:] == lane[:-1]) & (lane[1:] >= 0)
    progress = np.concatenate([[0.0], np.where(same, s[1:] - s[:-1], 0.0)])
    n = int(round(DIRECTION_HORIZON_S / log.dt))
    cum = np.concatenate([[0.0], np.cumsum(progress)])
    idx = np.arange(len(progress))
    window = cum[idx + 1] - cum[np.maximum(0, idx - n)]
    worst = float(abs(min(window.min(), 0.0)))
    score = 1.0 if worst < DIRECTION_COMPLIANCE_M else 0.5 if worst < DIRECTION_VIOLATION_M else 0.0
    return MetricResult(score, {"max_negative_progress_m": worst})


def speed_limit_compliance(log: RunLog) -> MetricResult:
    """nuPlan ``speed_limit_compliance`` (§3.4): overspeed v_t - limit_t > 0 per step t = 1..N, the limit being the
    highest limit of the lanes at the ego centre (nuPlan takes the maximum of the adjacent limits on connectors;
    off lanes there is no limit); score max(0, 1 - Σ overspeed dt / (2.23 m/s · N dt)). Details: the mean and
    largest overspeed [m/s]."""
    centre, _, _ = _ego_boxes(log)
    limit = log.map.speed_limit_at(centre[1:], default=np.inf)
    over = np.maximum(0.0, np.abs(log.ego[1:, StateIndex.SPEED]) - limit)
    if over.size == 0:
        return MetricResult(1.0, {"mean_overspeed_mps": 0.0, "max_overspeed_mps": 0.0})
    score = max(0.0, 1.0 - float(over.mean()) / MAX_OVERSPEED)
    return MetricResult(score, {"mean_overspeed_mps": float(over.mean()), "max_overspeed_mps": float(over.max())})


# ---------------------------------------------------------------------------------------------- progress
def _route_progress(log: RunLog, states: np.ndarray) -> float:
    """Arc length [m] gained by the box centre of ``states`` (M, 7) along the route centreline (un-clipped
    projection, so falling back is negative)."""
    xy, s = log.map.chain_polyline(log.route.lane_ids)
    proj, _ = project_to_polyline(center_xy(states[[0, -1]], log.vehicle), xy, s)
    return float(proj[1] - proj[0])


def ego_progress_along_expert_route(log: RunLog) -> MetricResult:
    """nuPlan ``ego_progress_along_expert_route`` (§3.4): ego and expert centre progress along the expert route
    (the route lane chain's centreline); ratio = min(1, max(ego, 2) / max(expert, 2)), 0 if the ego fell back more
    than 2 m, 1 without a route. Details: both progresses [m]."""
    if not log.route.lane_ids:
        return MetricResult(1.0, {"ego_progress_m": None, "expert_progress_m": None})
    ego, expert = _route_progress(log, log.ego), _route_progress(log, log.expert)
    if ego < -PROGRESS_THRESHOLD_M:
        ratio = 0.0
    else:
        ratio = min(1.0, max(ego, PROGRESS_THRESHOLD_M) / max(expert, PROGRESS_THRESHOLD_M))
    return MetricResult(ratio, {"ego_progress_m": ego, "expert_progress_m": expert})


def ego_is_making_progress(log: RunLog, progress: MetricResult | None = None) -> MetricResult:
    """nuPlan ``ego_is_making_progress`` (§3.4): 1 iff the progress ratio is at least 0.2 (``progress`` reuses an
    ``ego_progress_along_expert_route`` result)."""
    progress = progress or ego_progress_along_expert_route(log)
    return MetricResult(float(progress.score >= MIN_PROGRESS_RATIO), {"progress_ratio": progress.score})


# ---------------------------------------------------------------------------------------------- TTC
def time_to_collision_within_bound(log: RunLog) -> MetricResult:
    """nuPlan ``time_to_collision_within_bound`` (§3.4).

    At every step where the ego moves faster than 5e-3 m/s, the ego box and the relevant tracks are projected at
    constant speed along their headings to t = 0.1, 0.2, ... 2.9 s; a track's TTC is the first t of box overlap.
    Relevant: valid, not collided with the ego at or before this step, and ahead (< 30 deg from the heading, seen
    from the rear axle) or, while the ego is between lanes / off-road or its rear axle is in a junction connector,
    not behind (<= 150 deg). The TTC is 0 at steps of an at-fault collision. Score 1 iff min TTC > 0.95 s at every
    step. Details: min TTC [s] (None if no track ever closes in) and its step.
    """
    centre, heading, corners = _ego_boxes(log)
    tr = log.agents
    col = _collisions(log)
    v_ego = np.abs(log.ego[:, StateIndex.SPEED])
    steps = np.arange(len(centre))
    collided = (col.step[None] >= 0) & (col.step[None] <= steps[:, None])
    angle = _relative_angle(log, _agent_centres(log))
    junction = np.array([lane.kind == LaneKind.CONNECTOR for lane in log.map.lanes.values()] + [False])
    slots = log.map.lanes_at(log.ego[:, :2]).astype(np.int64)
    in_junction = junction[np.where(slots < 0, len(junction) - 1, slots)].any(axis=-1)
    exposed = ~_in_common_or_connected_lanes(log, corners) | in_junction
    relevant = tr.valid & ~collided & (v_ego[:, None] > TTC_STOPPED_SPEED)
    relevant &= (angle < np.radians(AGENT_AHEAD_DEG)) | (exposed[:, None] & (angle <= np.radians(AGENT_BEHIND_DEG)))

    times = np.arange(1, int(round(TTC_HORIZON_S / TTC_STEP_S))) * TTC_STEP_S  # 0.1 .. 2.9 s
    ttc = np.full(len(centre), np.inf)
    t_idx, a_idx = np.nonzero(relevant)
    if t_idx.size:
        ego_dir = np.stack([np.cos(heading[t_idx]), np.sin(heading[t_idx])], axis=-1)
        ego_c = centre[t_idx, None] + (v_ego[t_idx, None, None] * times[None, :, None]) * ego_dir[:, None]
        h = tr.heading[t_idx, a_idx]
        trk_dir = np.stack([np.cos(h), np.sin(h)], axis=-1)
        trk_c = _agent_centres(log)[t_idx, a_idx, None] + (
            tr.speed[t_idx, a_idx, None, None] * times[None, :, None]) * trk_dir[:, None]
        depth = box_overlap_depth(ego_c, heading[t_idx, None], log.vehicle.length, log.vehicle.width,
                                  trk_c, h[:, None], tr.length[a_idx, None], tr.width[a_idx, None])
        hit = depth > 0.0  # (pairs, times)
        pair_ttc = np.where(hit.any(axis=-1), times[np.argmax(hit, axis=-1)], np.inf)
        np.minimum.at(ttc, t_idx, pair_ttc)
    at_fault_steps = col.step[col.at_fault]
    ttc[at_fault_steps] = 0.0
    worst = int(np.argmin(ttc))
    min_ttc = float(ttc[worst])
    return MetricResult(float(min_ttc > LEAST_MIN_TTC_S), {
        "min_ttc_s": None if np.isinf(min_ttc) else min_ttc,
        "min_ttc_step": None if np.isinf(min_ttc) else worst,
    })


# ---------------------------------------------------------------------------------------------- comfort
def comfort_signals(log: RunLog) -> dict[str, np.ndarray]:
    """nuPlan's six comfort signals (N+1,) over the whole run (``interact.core.comfort``, §1.8 notes)."""
    return core_comfort_signals(log.ego, log.dt, log.vehicle.rear_axle_to_center)


def ego_is_comfortable(log: RunLog) -> MetricResult:
    """nuPlan ``ego_is_comfortable`` (§3.4): 1 iff all six ``comfort_signals`` stay strictly within
    ``COMFORT_BOUNDS`` over the whole run. Details: each signal's min / max and whether it held."""
    details = {}
    ok = True
    for name, signal in comfort_signals(log).items():
        lo, hi = COMFORT_BOUNDS[name]
        held = bool(lo < signal.min() and signal.max() < hi)
        ok &= held
        details[name] = {"min": float(signal.min()), "max": float(signal.max()), "within_bound": held}
    return MetricResult(float(ok), details)


# ---------------------------------------------------------------------------------------------- interPlan
def _ego_lane(log: RunLog, driven: np.ndarray, step: int) -> str:
    """The lane of the ego centre at ``step``: the lane it drives in (``driven`` = ``driven_lanes(log)``), else,
    off lanes, the nearest lane by distance and heading (``RoadMap.nearest_lane``)."""
    if driven[step] >= 0:
        return log.map.lane_ids[driven[step]]
    centre = center_xy(log.ego[step], log.vehicle)
    return log.map.nearest_lane(centre, float(log.ego[step, StateIndex.HEADING]))[0]


def _lane_changes(log: RunLog, start: str) -> int | None:
    """Fewest lane changes from lane ``start`` to a route lane: 0-1 breadth-first search where a left / right
    neighbour costs 1 and a successor / predecessor 0 (the lateral lane count in the road's cross-section).
    None when no route lane is reachable."""
    goal = set(log.route.lane_ids)
    best = {start: 0}
    queue = deque([start])
    while queue:
        lane_id = queue.popleft()
        cost = best[lane_id]
        if lane_id in goal:
            return cost
        lane = log.map.lanes[lane_id]
        steps = [(n, 0) for n in (*lane.successors, *lane.predecessors)] + [(lane.left, 1), (lane.right, 1)]
        for nxt, extra in steps:
            if nxt is None or nxt not in log.map.lanes or best.get(nxt, np.inf) <= cost + extra:
                continue
            best[nxt] = cost + extra
            if extra:
                queue.append(nxt)
            else:
                queue.appendleft(nxt)
    return None


def lane_changes_to_goal(log: RunLog) -> MetricResult:
    """interPlan ``lane_changes_to_goal`` (§4.5): n0, n1 lane changes still needed from the ego's lane to the goal
    (route) lanes at the first and the last step. n0 = 0: 1 if n1 = 0 else 0.5; n0 > 0: max(0, 1 - n1 / n0);
    0.2607 (interPlan's fallback) if n0 is undefined. An unreachable goal at the end counts as n1 = n0. Details:
    both counts."""
    driven = driven_lanes(log)
    n0 = _lane_changes(log, _ego_lane(log, driven, 0))
    n1 = _lane_changes(log, _ego_lane(log, driven, log.num_steps - 1))
    details = {"initial_lane_changes": n0, "final_lane_changes": n1}
    if n0 is None:
        return MetricResult(LANE_CHANGE_FALLBACK, details)
    n1 = n0 if n1 is None else n1
    score = (1.0 if n1 == 0 else 0.5) if n0 == 0 else max(0.0, 1.0 - n1 / n0)
    return MetricResult(score, details)


def passes_obstacle(log: RunLog, obstacle_ids: tuple[str, ...]) -> MetricResult:
    """interPlan ``ego_sorts_{stopped_vehicle,construction_zone,jaywalking_pedestrian}`` (§4.5): 1 iff the ego's
    centre ends at least as far along the route centreline as the farthest projection of any obstacle track
    (every valid step of the tracks ``obstacle_ids``: a parked vehicle, the cones, the pedestrian's whole crossing),
    i.e. the ego got past the obstacle. Arc lengths are measured from the ego's start; ids not in the log are
    ignored, and without any obstacle the score is 1. Details: the ego's and the obstacle's arc length [m]."""
    cols = [i for i, a in enumerate(log.agents.ids) if a in set(obstacle_ids)]
    if not cols or not log.route.lane_ids:
        return MetricResult(1.0, {"ego_progress_m": None, "obstacle_progress_m": None})
    xy, s = log.map.chain_polyline(log.route.lane_ids)
    ego, _ = project_to_polyline(center_xy(log.ego[[0, -1]], log.vehicle), xy, s)
    tr = log.agents
    valid = tr.valid[:, cols]
    pts = np.stack([tr.x[:, cols][valid], tr.y[:, cols][valid]], axis=-1)
    obstacle, _ = project_to_polyline(pts, xy, s)
    far = float(obstacle.max()) - float(ego[0])
    gained = float(ego[1] - ego[0])
    return MetricResult(float(gained >= far), {"ego_progress_m": gained, "obstacle_progress_m": far})


# ---------------------------------------------------------------------------------------------- plan consistency
PLAN_CONSISTENCY_HORIZON_S = 2.0
"""[s] how far after a plan ``plan_consistency`` compares the executed position with it (issue 11)."""


@dataclass(frozen=True)
class PlanConsistency:
    """``plan_consistency`` of a run: mean and 95th percentile [m] of the per-step distance, over ``steps`` steps."""

    mean_m: float
    p95_m: float
    steps: int


def plan_consistency(log: RunLog, horizon_s: float = PLAN_CONSISTENCY_HORIZON_S) -> PlanConsistency | None:
    """How far the executed run ends up from each step's plan ``horizon_s`` later (a diagnostic, no score term)::

        e_t = || p_{t+k} - q_{t,k} ||_2 [m],   k = round(horizon_s / dt)

    p_{t+k}: the executed rear-axle position (``RunLog.ego`` x, y) at step t + k; q_{t,k}: pose k of the plan
    returned at step t (``RunLog.plan_xy[t, k]``). Over the steps t with t + k logged and q_{t,k} finite: the mean
    and the 95th percentile of e_t. A planner whose plans are what the tracker executes, and which does not re-plan
    elsewhere every cycle, keeps e_t small. None without plans (an expert run, a version-1 log) or without any such
    step (a run shorter than k steps, plans shorter than k + 1 poses)."""
    if log.plan_xy is None:
        return None
    k = int(round(horizon_s / log.dt))
    n = log.num_steps - k
    if n <= 0 or log.plan_xy.shape[1] <= k:
        return None
    error = np.hypot(*(log.ego[k:, :2] - log.plan_xy[:n, k].astype(float)).T)
    error = error[np.isfinite(error)]  # steps without a plan are NaN rows
    if error.size == 0:
        return None
    return PlanConsistency(float(error.mean()), float(np.percentile(error, 95)), int(error.size))


# ---------------------------------------------------------------------------------------------- aggregate
def compute_metrics(log: RunLog, lane_changes: bool = False,
                    obstacles: tuple[str, ...] = ()) -> dict[str, MetricResult]:
    """Every CLS metric of ``log`` (and interPlan's lane_changes_to_goal if ``lane_changes``, passes_obstacle if
    ``obstacles`` names the obstacle's track ids), by nuPlan name."""
    progress = ego_progress_along_expert_route(log)
    out = {
        "no_ego_at_fault_collisions": no_ego_at_fault_collisions(log),
        "drivable_area_compliance": drivable_area_compliance(log),
        "ego_is_making_progress": ego_is_making_progress(log, progress),
        "driving_direction_compliance": driving_direction_compliance(log),
        "ego_progress_along_expert_route": progress,
        "time_to_collision_within_bound": time_to_collision_within_bound(log),
        "speed_limit_compliance": speed_limit_compliance(log),
        "ego_is_comfortable": ego_is_comfortable(log),
    }
    if lane_changes:
        out["lane_changes_to_goal"] = lane_changes_to_goal(log)
    if obstacles:
        out["passes_obstacle"] = passes_obstacle(log, obstacles)
    return out


def aggregate(scores: dict[str, float], multiplicative: tuple[str, ...] = MULTIPLICATIVE) -> dict[str, float]:
    """CLS aggregation (§3.3 / §4.5) of metric scores by name: the product of the ``multiplicative`` ones times the
    weighted mean of the others (``WEIGHTS``, default weight 1). Returns the scores plus ``multiplicative``,
    ``weighted`` and ``score``."""
    gate = float(np.prod([scores[m] for m in multiplicative]))
    weighted_names = [m for m in scores if m not in multiplicative]
    weights = np.array([WEIGHTS.get(m, 1.0) for m in weighted_names])
    values = np.array([scores[m] for m in weighted_names])
    weighted = float(weights @ values / weights.sum()) if weighted_names else 1.0
    return {**scores, "multiplicative": gate, "weighted": weighted, "score": gate * weighted}


def cls_score(log: RunLog, lane_changes: bool = False, obstacles: tuple[str, ...] = (),
              scenario_type: str = "") -> dict[str, float]:
    """The scenario's CLS score with every term (the same set in reactive and non-reactive mode, §3.3); with
    ``lane_changes`` interPlan's lane_changes_to_goal enters the weighted mean with weight 4, with ``obstacles``
    its passes_obstacle term is computed; the multiplicative set is ``scenario_type``'s (``MULTIPLICATIVE_BY_TYPE``,
    §4.5)."""
    scores = {name: r.score for name, r in compute_metrics(log, lane_changes, obstacles).items()}
    multiplicative = MULTIPLICATIVE_BY_TYPE.get(scenario_type, MULTIPLICATIVE) if obstacles else MULTIPLICATIVE
    return aggregate(scores, multiplicative)
