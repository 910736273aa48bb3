"""Synthetic scenes for tests and benchmarks: multi-lane roads (straight, curved, lane drop) and
traffic placed along them. Deterministic for a seed.

Lane ids are ``"{segment}_{k}"`` with ``k = 0`` the rightmost lane; lanes are cut into segments so
that the lane graph has successors. A road is described by a reference line ``p(s)`` (the centre
of lane 0); lane ``k`` lies ``k * lane_width`` to its left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from interact.core.roadmap import Lane, RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene

HISTORY_STEPS = 21
"""2 s of history plus the current step at 10 Hz (nuPlan's 2 s history buffer)."""


@dataclass(frozen=True)
class RoadSpec:
    """A multi-lane one-way road. ``radius`` > 0 bends it left (a quarter circle at most is
    sensible), ``None`` keeps it straight. ``drop_lane`` ends lane 0 at ``drop_at`` [m]."""

    num_lanes: int = 3
    length: float = 300.0
    lane_width: float = 3.5
    speed_limit: float = 15.0
    radius: float | None = None
    drop_at: float | None = None
    segment_length: float = 50.0
    point_spacing: float = 2.0


def _reference_line(spec: RoadSpec, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if spec.radius is None:
        return np.stack([s, np.zeros_like(s)], axis=-1), np.zeros_like(s)
    r = spec.radius
    return np.stack([r * np.sin(s / r), r * (1.0 - np.cos(s / r))], axis=-1), s / r


def build_road(spec: RoadSpec = RoadSpec()) -> RoadMap:
    """The lanes of ``spec`` as a ``RoadMap`` (no extra drivable areas)."""
    n_seg = int(np.ceil(spec.length / spec.segment_length))
    lanes: dict[str, Lane] = {}
    for seg in range(n_seg):
        s0 = seg * spec.segment_length
        s1 = min(spec.length, s0 + spec.segment_length)
        for k in range(spec.num_lanes):
            end = s1
            if k == 0 and spec.drop_at is not None:
                if s0 >= spec.drop_at:
                    continue
                end = min(s1, spec.drop_at)
            n = max(2, int(np.ceil((end - s0) / spec.point_spacing)) + 1)
            s = np.linspace(s0, end, n)
            ref, heading = _reference_line(spec, s)
            normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
            centre = ref + k * spec.lane_width * normal
            lanes[f"{seg}_{k}"] = Lane(
                id=f"{seg}_{k}",
                centerline=centre,
                width=np.full(n, spec.lane_width),
                speed_limit=spec.speed_limit,
            )
    out: dict[str, Lane] = {}
    for lane_id, lane in lanes.items():
        seg, k = map(int, lane_id.split("_"))
        left, right = f"{seg}_{k + 1}", f"{seg}_{k - 1}"
        succ, pred = f"{seg + 1}_{k}", f"{seg - 1}_{k}"
        out[lane_id] = Lane(
            id=lane.id,
            centerline=lane.centerline,
            width=lane.width,
            speed_limit=lane.speed_limit,
            left=left if left in lanes else None,
            right=right if right in lanes else None,
            successors=(succ,) if succ in lanes else (),
            predecessors=(pred,) if pred in lanes else (),
        )
    return RoadMap(out, metadata={"source": "synthetic", "spec": spec.__dict__})


def lane_ids_along(spec: RoadSpec, road: RoadMap, k: int, s_from: float = 0.0) -> tuple[str, ...]:
    """Ids of lane ``k`` from the segment containing ``s_from`` to the end of the road."""
    seg0 = int(s_from // spec.segment_length)
    ids = []
    for seg in range(seg0, int(np.ceil(spec.length / spec.segment_length))):
        if f"{seg}_{k}" in road.lanes:
            ids.append(f"{seg}_{k}")
    return tuple(ids)


def pose_on_lane(spec: RoadSpec, k: int, s: float) -> tuple[float, float, float]:
    """World pose (x, y, heading) at arc length ``s`` of the reference line on lane ``k``."""
    ref, heading = _reference_line(spec, np.array([s]))
    normal = np.array([-np.sin(heading[0]), np.cos(heading[0])])
    xy = ref[0] + k * spec.lane_width * normal
    return float(xy[0]), float(xy[1]), float(heading[0])


@dataclass(frozen=True)
class Vehicle:
    """A vehicle to place: lane ``k``, reference arc length ``s`` [m] of its centre, speed [m/s]."""

    k: int
    s: float
    speed: float
    length: float = 4.8
    width: float = 2.0
    type: AgentType = AgentType.VEHICLE


def traffic(
    spec: RoadSpec,
    rng: np.random.Generator,
    gap_range: tuple[float, float] = (10.0, 50.0),
    speed_fraction: tuple[float, float] = (0.6, 0.9),
    keep_clear: tuple[int, float, float] | None = None,
    s_range: tuple[float, float] | None = None,
) -> list[Vehicle]:
    """Vehicles on every lane with bumper gaps drawn uniformly from ``gap_range`` [m] (interPlan's
    density model) and speeds ``U(speed_fraction) * speed_limit``. ``keep_clear = (k, s, r)``
    leaves a radius ``r`` [m] around arc length ``s`` free on every lane (room for the ego)."""
    lo, hi = s_range if s_range is not None else (0.0, spec.length)
    out = []
    for k in range(spec.num_lanes):
        end = hi if (k != 0 or spec.drop_at is None) else min(hi, spec.drop_at - 5.0)
        s = lo + rng.uniform(0.0, gap_range[1])
        while s < end:
            length = float(rng.uniform(4.3, 5.2))
            if keep_clear is None or abs(s - keep_clear[1]) > keep_clear[2]:
                v = float(rng.uniform(*speed_fraction)) * spec.speed_limit
                out.append(Vehicle(k, s, v, length=length, width=float(rng.uniform(1.8, 2.1))))
            s += length + float(rng.uniform(*gap_range))
    return out


def agents_from_vehicles(spec: RoadSpec, vehicles: list[Vehicle], history: int = HISTORY_STEPS) -> Agents:
    """Agents with a constant-speed, lane-following history of ``history`` steps."""
    n = len(vehicles)
    shape = (n, history)
    x, y, h, vx, vy = (np.zeros(shape) for _ in range(5))
    back = (np.arange(history) - (history - 1)) * DT
    for i, veh in enumerate(vehicles):
        s_ref = veh.s + veh.speed * back
        # Arc length along lane k differs from the reference for curved roads; scale the speed.
        scale = 1.0 if spec.radius is None else spec.radius / (spec.radius - veh.k * spec.lane_width)
        ref, heading = _reference_line(spec, veh.s + (s_ref - veh.s) * scale)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        xy = ref + veh.k * spec.lane_width * normal
        x[i], y[i], h[i] = xy[:, 0], xy[:, 1], heading
        vx[i], vy[i] = veh.speed * np.cos(heading), veh.speed * np.sin(heading)
    return Agents(
        ids=tuple(f"veh_{i}" for i in range(n)),
        types=np.array([int(v.type) for v in vehicles], dtype=np.int8),
        length=np.array([v.length for v in vehicles], dtype=float),
        width=np.array([v.width for v in vehicles], dtype=float),
        x=x,
        y=y,
        heading=h,
        vx=vx,
        vy=vy,
        valid=np.ones(shape, dtype=bool),
    )


def make_scene(
    spec: RoadSpec = RoadSpec(),
    ego_lane: int = 1,
    ego_s: float = 50.0,
    ego_speed: float = 10.0,
    goal_lane: int | None = None,
    vehicles: list[Vehicle] | None = None,
    metadata: dict | None = None,
) -> Scene:
    """A scene on the road ``spec`` with the ego's rear axle on lane ``ego_lane`` at reference arc
    length ``ego_s`` and a route along ``goal_lane`` (default: the ego's lane) to the road's end."""
    road = build_road(spec)
    goal_lane = ego_lane if goal_lane is None else goal_lane
    x, y, heading = pose_on_lane(spec, ego_lane, ego_s)
    ego = EgoState(x=x, y=y, heading=heading, speed=ego_speed)
    route_ids = lane_ids_along(spec, road, goal_lane, ego_s)
    goal_xy = road.chain_polyline(route_ids)[0][-1]
    agents = agents_from_vehicles(spec, vehicles or [])
    return Scene(
        map=road,
        ego=ego,
        agents=agents,
        route=Route(lane_ids=route_ids, goal_xy=goal_xy),
        metadata={"source": "synthetic", **(metadata or {})},
    )


def dense_traffic_scene(seed: int = 0, spec: RoadSpec = RoadSpec(), ego_lane: int = 1, goal_lane: int | None = None,
                        ego_s: float = 60.0, ego_speed: float = 10.0, gap_range: tuple[float, float] = (10.0, 33.0)) -> Scene:
    """Dense traffic around the ego (interPlan's high density: gaps 10-33 m)."""
    rng = np.random.default_rng(seed)
    vehicles = traffic(spec, rng, gap_range=gap_range, keep_clear=(ego_lane, ego_s + 1.5, 9.0))
    return make_scene(spec, ego_lane, ego_s, ego_speed, goal_lane, vehicles, metadata={"seed": seed})


REFERENCE_SPEC = RoadSpec(num_lanes=3, length=400.0, speed_limit=15.0, drop_at=160.0)


def reference_scene() -> Scene:
    """The committed reference scene's recipe: a 3-lane road whose right lane (the ego's) ends
    100 m ahead, so the ego must change lanes into medium-dense traffic; ~30 agents within range."""
    rng = np.random.default_rng(7)
    vehicles = traffic(
        REFERENCE_SPEC, rng, gap_range=(10.0, 25.0), keep_clear=(0, 61.5, 10.0), s_range=(0.0, 240.0)
    )
    return make_scene(
        REFERENCE_SPEC, ego_lane=0, ego_s=60.0, ego_speed=10.0, goal_lane=1, vehicles=vehicles,
        metadata={"name": "reference-lane-drop", "seed": 7},
    )
