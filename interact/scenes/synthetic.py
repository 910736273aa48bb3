"""Synthetic scenes for tests and benchmarks: multi-lane roads (straight, curved, lane drop) and
traffic placed along them. Deterministic for a seed.

Lane ids are ``"{segment}_{k}"`` with ``k = 0`` the rightmost lane; lanes are cut into segments so
that the lane graph has successors. A road is described by a reference line ``p(s)`` (the centre
of lane 0); lane ``k`` lies ``k * lane_width`` to its left. On a bend of signed radius ``r`` lane
``k`` is a concentric arc of radius ``r - k * lane_width``, so its own arc length is
``s * (r - k * lane_width) / r`` at reference arc length ``s``.

The committed reference scene (``REFERENCE_SCENE_PATH``) is written from ``reference_scene()`` by
``python -m interact.scenes.synthetic --write-reference``; a test keeps the two equal.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from interact.core.geometry import wrap_angle
from interact.core.roadmap import Lane, RoadMap
from interact.core.scene_file import load_scene, save_scene
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene

HISTORY_STEPS = 21
"""2 s of history plus the current step at 10 Hz (nuPlan's 2 s history buffer)."""

REFERENCE_SCENE_PATH = Path(__file__).with_name("data") / "reference.json"
"""The committed reference scene (package data), generated from ``reference_scene()``."""


@dataclass(frozen=True)
class RoadSpec:
    """A multi-lane one-way road along a reference line (the centre of lane 0).

    ``radius`` [m] bends the road: positive to the left, negative to the right, ``None`` keeps it
    straight (a quarter circle or so is sensible). ``drop_at`` [m] ends lane 0 at that reference arc
    length (a lane drop). Lanes are cut every ``segment_length`` [m] and sampled every
    ``point_spacing`` [m] at most; widths [m], speed limit [m/s].
    """

    num_lanes: int = 3
    length: float = 300.0
    lane_width: float = 3.5
    speed_limit: float = 15.0
    radius: float | None = None
    drop_at: float | None = None
    segment_length: float = 50.0
    point_spacing: float = 2.0

    def __post_init__(self):
        for name in ("length", "lane_width", "speed_limit", "segment_length", "point_spacing"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RoadSpec.{name} must be positive, got {getattr(self, name)}")
        if self.num_lanes < 1:
            raise ValueError(f"RoadSpec.num_lanes must be at least 1, got {self.num_lanes}")
        if self.radius is not None:
            # The innermost lane edge must keep a positive radius, else the lanes fold over themselves.
            w = self.lane_width
            inner = self.radius - (self.num_lanes - 0.5) * w if self.radius > 0 else -self.radius - 0.5 * w
            if inner <= 0:
                raise ValueError(f"RoadSpec.radius {self.radius} is too tight for {self.num_lanes} lanes")
        if self.drop_at is not None and not (0 < self.drop_at < self.length and self.num_lanes >= 2):
            raise ValueError(f"RoadSpec.drop_at must lie in (0, length) on a road of >= 2 lanes, got {self.drop_at}")

    def lane_scale(self, k: int) -> float:
        """Arc length of lane ``k`` per metre of reference arc length (1 on a straight road)."""
        return 1.0 if self.radius is None else (self.radius - k * self.lane_width) / self.radius

    def lane_end(self, k: int) -> float:
        """Reference arc length [m] where lane ``k`` ends."""
        return self.drop_at if (k == 0 and self.drop_at is not None) else self.length


def _reference_line(spec: RoadSpec, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 2) [m] and headings (...) [rad] of the reference line at arc lengths ``s`` [m]."""
    if spec.radius is None:
        return np.stack([s, np.zeros_like(s)], axis=-1), np.zeros_like(s)
    r = spec.radius
    return np.stack([r * np.sin(s / r), r * (1.0 - np.cos(s / r))], axis=-1), wrap_angle(s / r)


def _lane_points(spec: RoadSpec, k: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 2) [m] and headings (...) [rad] on the centre of lane ``k`` at reference arc lengths ``s``."""
    ref, heading = _reference_line(spec, s)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return ref + k * spec.lane_width * normal, heading


def build_road(spec: RoadSpec = RoadSpec()) -> RoadMap:
    """The lanes of ``spec`` as a ``RoadMap`` (no extra drivable areas)."""
    n_seg = int(np.ceil(spec.length / spec.segment_length))
    lanes: dict[str, Lane] = {}
    for seg in range(n_seg):
        s0 = seg * spec.segment_length
        for k in range(spec.num_lanes):
            end = min(spec.lane_end(k), s0 + spec.segment_length)
            if end - s0 < 1e-3:  # the lane has ended (lane drop) before this segment
                continue
            n = max(2, int(np.ceil((end - s0) * abs(spec.lane_scale(k)) / spec.point_spacing)) + 1)
            centre, _ = _lane_points(spec, k, np.linspace(s0, end, n))
            lanes[f"{seg}_{k}"] = Lane(
                id=f"{seg}_{k}", centerline=centre, width=np.full(n, spec.lane_width), speed_limit=spec.speed_limit
            )

    def known(lane_id: str) -> str | None:
        return lane_id if lane_id in lanes else None

    out: dict[str, Lane] = {}
    for lane_id, lane in lanes.items():
        seg, k = map(int, lane_id.split("_"))
        out[lane_id] = dataclasses.replace(
            lane,
            left=known(f"{seg}_{k + 1}"),
            right=known(f"{seg}_{k - 1}"),
            successors=tuple(filter(None, [known(f"{seg + 1}_{k}")])),
            predecessors=tuple(filter(None, [known(f"{seg - 1}_{k}")])),
        )
    return RoadMap(out, metadata={"source": "synthetic", "spec": dataclasses.asdict(spec)})


def lane_ids_along(spec: RoadSpec, road: RoadMap, k: int, s_from: float = 0.0) -> tuple[str, ...]:
    """Ids of lane ``k`` from the segment containing ``s_from`` to the end of the lane (a successor chain)."""
    seg0 = int(s_from // spec.segment_length)
    ids = []
    for seg in range(seg0, int(np.ceil(spec.length / spec.segment_length))):
        if f"{seg}_{k}" not in road.lanes:
            break
        ids.append(f"{seg}_{k}")
    return tuple(ids)


def pose_on_lane(spec: RoadSpec, k: int, s: float) -> tuple[float, float, float]:
    """World pose (x, y [m], heading [rad]) at reference arc length ``s`` [m] on the centre of lane ``k``."""
    xy, heading = _lane_points(spec, k, np.array([s]))
    return float(xy[0, 0]), float(xy[0, 1]), float(heading[0])


@dataclass(frozen=True)
class Vehicle:
    """A vehicle to place: lane ``k``, reference arc length ``s`` [m] of its centre, speed [m/s], size [m]."""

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
    """Vehicles on every lane, bumper to bumper gaps [m] drawn uniformly from ``gap_range``
    (interPlan's density model), lengths U(4.3, 5.2) m, widths U(1.8, 2.1) m and speeds
    ``U(speed_fraction) * speed_limit``.

    Every box lies wholly on its lane between the reference arc lengths ``s_range`` [m] (default
    the whole road) and before the lane's end, so boxes never overlap and never leave the drivable
    area. ``keep_clear = (k, s, r)`` keeps every box at least ``r`` [m] (along the lane) away from
    reference arc length ``s`` on lane ``k`` and its two neighbours: room for the ego (put ``s`` at its
    box centre, ``r`` > half its length) and for it to change lanes.
    """
    lo, hi = s_range if s_range is not None else (0.0, spec.length)
    out = []
    for k in range(spec.num_lanes):
        scale = spec.lane_scale(k)
        # Positions along lane k in its own arc length, so that gaps are true bumper gaps on bends.
        u_end = min(hi, spec.lane_end(k)) * scale
        rear = max(lo, 0.0) * scale + rng.uniform(0.0, gap_range[1])
        while True:
            length = float(rng.uniform(4.3, 5.2))
            width = float(rng.uniform(1.8, 2.1))
            speed = float(rng.uniform(*speed_fraction)) * spec.speed_limit
            front = rear + length
            if front > u_end:
                break
            clear = True
            if keep_clear is not None and abs(k - keep_clear[0]) <= 1:
                u_c, r = keep_clear[1] * scale, keep_clear[2]
                clear = front < u_c - r or rear > u_c + r
            if clear:
                out.append(Vehicle(k, (rear + 0.5 * length) / scale, speed, length=length, width=width))
            rear = front + float(rng.uniform(*gap_range))
    return out


def agents_from_vehicles(spec: RoadSpec, vehicles: list[Vehicle], history: int = HISTORY_STEPS) -> Agents:
    """Agents with a constant-speed, lane-following history of ``history`` steps at DT.

    History steps whose box centre lies before the start of the road are marked invalid (the
    vehicle was not yet on the map).
    """
    n = len(vehicles)
    shape = (n, history)
    x, y, h, vx, vy = (np.zeros(shape) for _ in range(5))
    valid = np.ones(shape, dtype=bool)
    back = (np.arange(history) - (history - 1)) * DT  # (H,) [s], 0 at the current step
    for i, veh in enumerate(vehicles):
        s_ref = veh.s + veh.speed * back / spec.lane_scale(veh.k)
        xy, heading = _lane_points(spec, veh.k, s_ref)
        x[i], y[i], h[i] = xy[:, 0], xy[:, 1], heading
        vx[i], vy[i] = veh.speed * np.cos(heading), veh.speed * np.sin(heading)
        valid[i] = s_ref >= 0.0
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
        valid=valid,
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
    length ``ego_s`` [m], speed ``ego_speed`` [m/s], and a route along ``goal_lane`` (default: the
    ego's lane) from the ego's segment to the lane's end, which is the goal."""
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


def dense_traffic_scene(
    seed: int = 0,
    spec: RoadSpec = RoadSpec(),
    ego_lane: int = 1,
    goal_lane: int | None = None,
    ego_s: float = 60.0,
    ego_speed: float = 10.0,
    gap_range: tuple[float, float] = (10.0, 33.0),
) -> Scene:
    """Dense traffic around the ego (interPlan's high density: gaps 10-33 m), room kept around it."""
    rng = np.random.default_rng(seed)
    vehicles = traffic(spec, rng, gap_range=gap_range, keep_clear=(ego_lane, ego_s + 1.5, 9.0))
    return make_scene(spec, ego_lane, ego_s, ego_speed, goal_lane, vehicles, metadata={"seed": seed})


REFERENCE_SPEC = RoadSpec(num_lanes=3, length=400.0, speed_limit=15.0, drop_at=160.0)
REFERENCE_SEED = 8


def reference_scene() -> Scene:
    """The committed reference scene's recipe: a straight 3-lane road whose right lane (the ego's)
    ends 100 m ahead, so the ego must change into the middle lane (the route) through medium-dense
    traffic (gaps 8-20 m), with a gap kept open beside it; ~30 agents, all within 150 m of the ego."""
    rng = np.random.default_rng(REFERENCE_SEED)
    vehicles = traffic(
        REFERENCE_SPEC, rng, gap_range=(8.0, 20.0), keep_clear=(0, 61.5, 10.0), s_range=(0.0, 210.0)
    )
    return make_scene(
        REFERENCE_SPEC, ego_lane=0, ego_s=60.0, ego_speed=10.0, goal_lane=1, vehicles=vehicles,
        metadata={"name": "reference-lane-drop", "seed": REFERENCE_SEED},
    )


def load_reference_scene() -> Scene:
    """The committed reference scene, read and validated from ``REFERENCE_SCENE_PATH``."""
    return load_scene(REFERENCE_SCENE_PATH)


def _main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m interact.scenes.synthetic", description=__doc__.split("\n")[0])
    parser.add_argument("--write-reference", action="store_true", help=f"write {REFERENCE_SCENE_PATH}")
    args = parser.parse_args(argv)
    if not args.write_reference:
        parser.error("nothing to do (use --write-reference)")
    path = save_scene(reference_scene(), REFERENCE_SCENE_PATH)
    print(f"wrote {path}")


if __name__ == "__main__":
    _main()
