"""Scene validation at load time and at the planner boundary.

Every problem raises one ``InvalidSceneError`` naming the field and the offending value.
"""

from __future__ import annotations

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.types import AgentType, Scene

MAX_EGO_LANE_DISTANCE = 10.0
"""The ego's rear axle must lie within this distance [m] of the drivable area; farther means the map and
the ego do not belong together (wrong frame, wrong map)."""


def _finite(field: str, value: np.ndarray | float) -> None:
    arr = np.asarray(value, dtype=float)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0]) if arr.ndim else ()
        where = f"[{', '.join(map(str, idx))}]" if idx else ""
        raise InvalidSceneError(f"{field}{where}", float(arr[idx] if idx else arr), "must be finite")


def _positive(field: str, value: np.ndarray | float) -> None:
    _finite(field, value)
    arr = np.asarray(value, dtype=float)
    if (arr <= 0).any():
        idx = tuple(int(i) for i in np.argwhere(arr <= 0)[0]) if arr.ndim else ()
        where = f"[{', '.join(map(str, idx))}]" if idx else ""
        raise InvalidSceneError(f"{field}{where}", float(arr[idx] if idx else arr), "must be positive")


def validate_map(road: RoadMap) -> None:
    if len(road.lanes) == 0:
        raise InvalidSceneError("map.lanes", {}, "the map has no lanes")
    for key, lane in road.lanes.items():
        f = f"map.lanes[{key!r}]"
        if lane.id != key:
            raise InvalidSceneError(f"{f}.id", lane.id, "does not match its key")
        c = np.asarray(lane.centerline)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise InvalidSceneError(f"{f}.centerline", c.shape, "must have shape (P >= 2, 2)")
        _finite(f"{f}.centerline", c)
        if np.asarray(lane.width).shape != (c.shape[0],):
            raise InvalidSceneError(f"{f}.width", np.asarray(lane.width).shape, f"must have shape ({c.shape[0]},) like the centerline")
        _positive(f"{f}.width", lane.width)
        _positive(f"{f}.speed_limit", lane.speed_limit)
        if lane.length <= 0:
            raise InvalidSceneError(f"{f}.centerline", lane.length, "has zero length")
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
        p = np.asarray(poly)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
            raise InvalidSceneError(f"map.areas[{i}]", p.shape, "must have shape (V >= 3, 2)")
        _finite(f"map.areas[{i}]", p)


def validate_scene(scene: Scene) -> None:
    """Raise ``InvalidSceneError`` for the first problem found (see module docstring)."""
    validate_map(scene.map)
    v = scene.vehicle
    for name in ("width", "front_length", "rear_length", "wheel_base", "max_steering_angle"):
        _positive(f"vehicle.{name}", getattr(v, name))
    for name in ("accel_time_constant", "steering_time_constant"):
        _finite(f"vehicle.{name}", getattr(v, name))

    e = scene.ego
    for name in ("x", "y", "heading", "speed", "acceleration", "steering_angle", "yaw_rate"):
        _finite(f"ego.{name}", getattr(e, name))
    dist = float(scene.map.signed_distance(np.array([e.x, e.y])))
    if dist > MAX_EGO_LANE_DISTANCE:
        raise InvalidSceneError(
            "ego", (e.x, e.y), f"is {dist:.1f} m outside the drivable area (more than {MAX_EGO_LANE_DISTANCE} m)"
        )

    a = scene.agents
    n = len(a.ids)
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
    known = {int(t) for t in AgentType}
    for i, t in enumerate(np.asarray(a.types).tolist()):
        if int(t) not in known:
            raise InvalidSceneError(f"agents.types[{i}]", t, f"unknown agent type (known: {sorted(known)})")
    _positive("agents.length", a.length)
    _positive("agents.width", a.width)
    for name in ("x", "y", "heading", "vx", "vy"):
        _finite(f"agents.{name}", getattr(a, name))
    if np.asarray(a.valid).dtype != bool:
        raise InvalidSceneError("agents.valid", np.asarray(a.valid).dtype, "must be boolean")

    r = scene.route
    if len(r.lane_ids) == 0:
        raise InvalidSceneError("route.lane_ids", (), "the route is empty")
    for i, lane_id in enumerate(r.lane_ids):
        if lane_id not in scene.map.lanes:
            raise InvalidSceneError(f"route.lane_ids[{i}]", lane_id, "unknown lane id")
    if r.goal_xy is not None:
        g = np.asarray(r.goal_xy, dtype=float)
        if g.shape != (2,):
            raise InvalidSceneError("route.goal_xy", g.shape, "must have shape (2,)")
        _finite("route.goal_xy", g)
