"""Scene validation at load time and at the planner boundary.

Every problem raises one ``InvalidSceneError`` naming the field and the offending value; the rules
are listed in docs/scene-format.md ("Validation"). Lane fields are named by lane id, e.g.
``map.lanes['1_0'].width``; array entries by index, e.g. ``agents.x[3, 20]``.
"""

from __future__ import annotations

import numbers

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.types import SIGNAL_STATES, AgentType, Scene, SignalState

MAX_EGO_LANE_DISTANCE = 10.0
"""The ego's rear axle must lie within this distance [m] of the drivable area; farther means the map and
the ego do not belong together (wrong frame, wrong map)."""

MIN_SEGMENT_LENGTH = 1e-6
"""Consecutive centreline points closer than this [m] are a repeated vertex: arc length would not be
strictly increasing and the heading there undefined."""


def _where(idx: tuple[int, ...]) -> str:
    return f"[{', '.join(map(str, idx))}]" if idx else ""


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0]) if mask.ndim else ()


def _finite(field: str, value: np.ndarray | float) -> None:
    arr = np.asarray(value, dtype=float)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = _first(bad)
        raise InvalidSceneError(f"{field}{_where(idx)}", float(arr[idx]), "must be finite")


def _positive(field: str, value: np.ndarray | float) -> None:
    _finite(field, value)
    arr = np.asarray(value, dtype=float)
    if (arr <= 0).any():
        idx = _first(arr <= 0)
        raise InvalidSceneError(f"{field}{_where(idx)}", float(arr[idx]), "must be positive")


def _angle(field: str, value: np.ndarray | float) -> None:
    """Finite and wrapped; the closed interval [-pi, pi] because atan2 returns +pi itself."""
    _finite(field, value)
    arr = np.asarray(value, dtype=float)
    bad = np.abs(arr) > np.pi
    if bad.any():
        idx = _first(bad)
        raise InvalidSceneError(f"{field}{_where(idx)}", float(arr[idx]), "angle [rad] must be wrapped to [-pi, pi)")


def _polygon(field: str, poly: np.ndarray) -> None:
    p = np.asarray(poly)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise InvalidSceneError(field, p.shape, "must have shape (V >= 3, 2)")
    _finite(field, p)


def validate_map(road: RoadMap) -> None:
    """Raise ``InvalidSceneError`` for the first problem of the map (lanes, graph, areas, crosswalks)."""
    if len(road.lanes) == 0:
        raise InvalidSceneError("map.lanes", {}, "the map has no lanes")
    _positive("map.resolution", road.resolution)
    for key, lane in road.lanes.items():
        f = f"map.lanes[{key!r}]"
        if not isinstance(key, str):
            raise InvalidSceneError(f"{f}.id", key, "lane ids must be strings")
        if lane.id != key:
            raise InvalidSceneError(f"{f}.id", lane.id, "does not match its key")
        c = np.asarray(lane.centerline)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise InvalidSceneError(f"{f}.centerline", c.shape, "must have shape (P >= 2, 2)")
        _finite(f"{f}.centerline", c)
        seg = np.hypot(*np.diff(c, axis=0).T)
        if (seg < MIN_SEGMENT_LENGTH).any():
            i = int(np.argmax(seg < MIN_SEGMENT_LENGTH))
            raise InvalidSceneError(f"{f}.centerline[{i + 1}]", c[i + 1].tolist(), "repeats the previous point")
        w = np.asarray(lane.width)
        if w.shape != (c.shape[0],):
            raise InvalidSceneError(f"{f}.width", w.shape, f"must have shape ({c.shape[0]},) like the centerline")
        _positive(f"{f}.width", w)
        _positive(f"{f}.speed_limit", lane.speed_limit)
        if lane.kind not in set(LaneKind):
            raise InvalidSceneError(f"{f}.kind", lane.kind, "unknown lane kind")
        for attr in ("left", "right", "opposite"):
            ref = getattr(lane, attr)
            if ref is not None and ref not in road.lanes:
                raise InvalidSceneError(f"{f}.{attr}", ref, "unknown lane id")
        for attr in ("successors", "predecessors"):
            for ref in getattr(lane, attr):
                if ref not in road.lanes:
                    raise InvalidSceneError(f"{f}.{attr}", ref, "unknown lane id")
    for i, poly in enumerate(road.areas):
        _polygon(f"map.areas[{i}]", poly)
    for i, poly in enumerate(road.crosswalks):
        _polygon(f"map.crosswalks[{i}]", poly)


def validate_scene(scene: Scene) -> None:
    """Raise ``InvalidSceneError`` for the first problem found (rules: docs/scene-format.md)."""
    validate_map(scene.map)
    if not isinstance(scene.timestep, numbers.Integral) or isinstance(scene.timestep, bool):
        raise InvalidSceneError("timestep", scene.timestep, "must be an integer step index")
    v = scene.vehicle
    for name in ("width", "front_length", "rear_length", "wheel_base", "max_steering_angle"):
        _positive(f"vehicle.{name}", getattr(v, name))
    for name in ("cog_position_from_rear_axle", "accel_time_constant", "steering_time_constant"):
        _finite(f"vehicle.{name}", getattr(v, name))

    e = scene.ego
    for name in ("x", "y", "speed", "acceleration", "steering_angle", "yaw_rate"):
        _finite(f"ego.{name}", getattr(e, name))
    _angle("ego.heading", e.heading)
    dist = float(scene.map.signed_distance(np.array([e.x, e.y])))
    if dist > MAX_EGO_LANE_DISTANCE:
        raise InvalidSceneError(
            "ego", (e.x, e.y), f"is {dist:.1f} m outside the drivable area (more than {MAX_EGO_LANE_DISTANCE} m)"
        )

    a = scene.agents
    n = len(a.ids)
    if not all(isinstance(i, str) for i in a.ids):
        raise InvalidSceneError("agents.ids", next(i for i in a.ids if not isinstance(i, str)), "must be strings")
    if len(set(a.ids)) != n:
        dup = next(i for i in a.ids if a.ids.count(i) > 1)
        raise InvalidSceneError("agents.ids", dup, "duplicate agent id")
    for name in ("types", "length", "width"):
        shape = np.shape(getattr(a, name))
        if shape != (n,):
            raise InvalidSceneError(f"agents.{name}", shape, f"must have shape ({n},), one per agent id")
    hist = np.shape(a.x)
    if len(hist) != 2 or hist[0] != n or hist[1] < 1:
        raise InvalidSceneError("agents.x", hist, f"must have shape ({n}, H >= 1)")
    for name in ("y", "heading", "vx", "vy", "valid"):
        shape = np.shape(getattr(a, name))
        if shape != hist:
            raise InvalidSceneError(f"agents.{name}", shape, f"must have shape {hist} like agents.x")
    types = np.asarray(a.types)
    if n and not np.issubdtype(types.dtype, np.integer):
        raise InvalidSceneError("agents.types", types.dtype, "must hold integer AgentType codes")
    known = {int(t) for t in AgentType}
    for i, t in enumerate(types.tolist()):
        if t not in known:
            raise InvalidSceneError(f"agents.types[{i}]", t, f"unknown agent type (known: {sorted(known)})")
    _positive("agents.length", a.length)
    _positive("agents.width", a.width)
    for name in ("x", "y", "vx", "vy"):
        _finite(f"agents.{name}", getattr(a, name))
    _angle("agents.heading", a.heading)
    if np.asarray(a.valid).dtype != bool:
        raise InvalidSceneError("agents.valid", np.asarray(a.valid).dtype, "must be boolean")

    r = scene.route
    if len(r.lane_ids) == 0:
        raise InvalidSceneError("route.lane_ids", (), "the route is empty")
    for i, lane_id in enumerate(r.lane_ids):
        if lane_id not in scene.map.lanes:
            raise InvalidSceneError(f"route.lane_ids[{i}]", lane_id, "unknown lane id")
        prev = r.lane_ids[i - 1] if i else None
        if prev is not None and lane_id not in scene.map.lanes[prev].successors:
            raise InvalidSceneError(f"route.lane_ids[{i}]", lane_id, f"is not a successor of {prev!r} before it")
    if r.goal_xy is not None:
        g = np.asarray(r.goal_xy, dtype=float)
        if g.shape != (2,):
            raise InvalidSceneError("route.goal_xy", g.shape, "must have shape (2,)")
        _finite("route.goal_xy", g)
    _validate_signals(scene)


def _validate_signals(scene: Scene) -> None:
    """One ``SignalState`` per controlled lane of the map, a known state, a finite stop line."""
    seen: set[str] = set()
    for i, sig in enumerate(scene.signals):
        f = f"signals[{i}]"
        if not isinstance(sig, SignalState):
            raise InvalidSceneError(f, type(sig).__name__, "must be a SignalState")
        if sig.lane_id not in scene.map.lanes:
            raise InvalidSceneError(f"{f}.lane_id", sig.lane_id, "unknown lane id")
        if sig.lane_id in seen:
            raise InvalidSceneError(f"{f}.lane_id", sig.lane_id, "a second signal for this lane")
        seen.add(sig.lane_id)
        if sig.state not in SIGNAL_STATES:
            raise InvalidSceneError(f"{f}.state", sig.state, f"unknown signal state (known: {list(SIGNAL_STATES)})")
        xy = np.asarray(sig.stop_xy, dtype=float)
        if xy.shape != (2,):
            raise InvalidSceneError(f"{f}.stop_xy", xy.shape, "must have shape (2,)")
        _finite(f"{f}.stop_xy", xy)
        _angle(f"{f}.stop_heading", sig.stop_heading)
