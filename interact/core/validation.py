"""Scene validation at load time and at the planner boundary.

Every problem raises one ``InvalidSceneError`` naming the field and the offending value; the rules
are listed in docs/scene-format.md ("Validation"). Lane fields are named by lane id, e.g.
``map.lanes['1_0'].width``; array entries by index, e.g. ``agents.x[3, 20]``.
"""

from __future__ import annotations

import numbers

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.geometry import points_in_polygon
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.types import SIGNAL_STATES, AgentType, Scene, SignalState

# Plausibility bounds: physical limits with a margin, so that no real recording or simulation is rejected while a
# value that cannot come from a road vehicle (a unit error, a corrupt field, a fuzzer) is named at the boundary
# instead of overflowing a planner (speed 1e308 gave an infinite plan). Each bound is listed in
# docs/scene-format.md ("Plausibility bounds").
MAX_ABS_COORDINATE = 1e7
"""[m] |x|, |y| of every position: UTM northings stay below 1e7 m and eastings below 1e6 m, local frames far
below; beyond it a coordinate is a unit or frame error."""
MAX_SPEED = 150.0
"""[m/s] forward speed of the ego and |velocity| of agents: above the fastest production car (~136 m/s)."""
MAX_REVERSE_SPEED = 20.0
"""[m/s] reversing speed of the ego: a reverse gear tops out far below (typically < 15 m/s)."""
MAX_ACCELERATION = 20.0
"""[m/s^2] |ego acceleration|: about 2 g, beyond tyre-road friction (~1.2 g) for braking and accelerating."""
MAX_STEERING_ANGLE = float(np.pi / 2)
"""[rad] |ego steering angle| and the vehicle's ``max_steering_angle``: a front wheel at 90 degrees is no steering
geometry (the bicycle model's tan(delta) diverges)."""
MAX_YAW_RATE = float(2 * np.pi)
"""[rad/s] |ego yaw rate|: a full turn per second, beyond a spinning car."""
MAX_VEHICLE_LENGTH = 30.0
"""[m] the ego's front and rear lengths, wheel base and |centre of gravity offset|: longer than an articulated
truck (EU limit 18.75 m, US trucks ~23 m)."""
MAX_VEHICLE_WIDTH = 5.0
"""[m] the ego's width: twice the legal 2.55 m, the widest escorted oversize loads."""
MAX_TIME_CONSTANT = 10.0
"""[s] the actuator lags (>= 0; negative is unstable): nuPlan's are 0.2 s and 0.05 s; 10 s would be no actuator."""
MAX_AGENT_SIZE = 100.0
"""[m] agent box length and width: no road user is longer (road trains reach ~54 m); a longer static object
(a barrier) must be given as several boxes."""
MAX_LANE_WIDTH = 20.0
"""[m] lane width: the widest single lanes (junction connectors, flared approaches) stay under ~10 m; a wider
"lane" is a road given as one lane, and costs the rasteriser in proportion."""
MAX_SPEED_LIMIT = MAX_SPEED
"""[m/s] lane speed limits: none is above what any vehicle can drive."""
MIN_RESOLUTION, MAX_RESOLUTION = 0.01, 10.0
"""[m] the raster cell size: below 1 cm adds nothing to a 0.3 m drivable-area tolerance, above 10 m a lane is
narrower than a cell."""
MAX_ABS_TIMESTEP = 2**31 - 1
"""Step index bound: 6.8 years at 10 Hz, longer than any recording (and it fits a 32-bit integer)."""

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


def _positive(field: str, value: np.ndarray | float, limit: float | None = None, reason: str = "") -> None:
    _finite(field, value)
    arr = np.asarray(value, dtype=float)
    if (arr <= 0).any():
        idx = _first(arr <= 0)
        raise InvalidSceneError(f"{field}{_where(idx)}", float(arr[idx]), "must be positive")
    if limit is not None:
        _at_most(field, arr, limit, reason)


def _at_most(field: str, value: np.ndarray | float, limit: float, reason: str) -> None:
    """``|value| <= limit`` (finite checked before)."""
    arr = np.abs(np.asarray(value, dtype=float))
    bad = arr > limit
    if bad.any():
        idx = _first(bad)
        raise InvalidSceneError(f"{field}{_where(idx)}", float(np.asarray(value, dtype=float)[idx]),
                                f"implausible: |value| > {limit:g} ({reason})")


def _in_range(field: str, value: float, lo: float, hi: float, reason: str) -> None:
    _finite(field, value)
    if not lo <= float(value) <= hi:
        raise InvalidSceneError(field, float(value), f"implausible: outside [{lo:g}, {hi:g}] ({reason})")


def _coordinates(field: str, value: np.ndarray | float) -> None:
    _finite(field, value)
    _at_most(field, value, MAX_ABS_COORDINATE, "coordinates [m] beyond any map frame")


def _text(field: str, value: str) -> None:
    """A string that can be written as UTF-8: JSON's \\ud800 escapes can carry lone surrogates, which then fail
    in every print and save."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise InvalidSceneError(field, value, "is not valid Unicode text (a lone surrogate)") from None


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
    _coordinates(field, p)


def validate_map(road: RoadMap) -> None:
    """Raise ``InvalidSceneError`` for the first problem of the map (lanes, graph, areas, crosswalks)."""
    if len(road.lanes) == 0:
        raise InvalidSceneError("map.lanes", {}, "the map has no lanes")
    _in_range("map.resolution", road.resolution, MIN_RESOLUTION, MAX_RESOLUTION, "raster cell size [m]")
    for key, lane in road.lanes.items():
        f = f"map.lanes[{key!r}]"
        if not isinstance(key, str):
            raise InvalidSceneError(f"{f}.id", key, "lane ids must be strings")
        _text(f"{f}.id", key)
        if lane.id != key:
            raise InvalidSceneError(f"{f}.id", lane.id, "does not match its key")
        c = np.asarray(lane.centerline)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise InvalidSceneError(f"{f}.centerline", c.shape, "must have shape (P >= 2, 2)")
        _coordinates(f"{f}.centerline", c)
        seg = np.hypot(*np.diff(c, axis=0).T)
        if (seg < MIN_SEGMENT_LENGTH).any():
            i = int(np.argmax(seg < MIN_SEGMENT_LENGTH))
            raise InvalidSceneError(f"{f}.centerline[{i + 1}]", c[i + 1].tolist(), "repeats the previous point")
        w = np.asarray(lane.width)
        if w.shape != (c.shape[0],):
            raise InvalidSceneError(f"{f}.width", w.shape, f"must have shape ({c.shape[0]},) like the centerline")
        _positive(f"{f}.width", w, MAX_LANE_WIDTH, "lane width [m]")
        _positive(f"{f}.speed_limit", lane.speed_limit, MAX_SPEED_LIMIT, "speed limit [m/s]")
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
    if abs(int(scene.timestep)) > MAX_ABS_TIMESTEP:
        raise InvalidSceneError("timestep", scene.timestep, f"implausible: |timestep| > {MAX_ABS_TIMESTEP} (6.8 "
                                                            "years at 10 Hz)")
    v = scene.vehicle
    for name in ("front_length", "rear_length", "wheel_base"):
        _positive(f"vehicle.{name}", getattr(v, name), MAX_VEHICLE_LENGTH, "vehicle length [m]")
    _positive("vehicle.width", v.width, MAX_VEHICLE_WIDTH, "vehicle width [m]")
    _positive("vehicle.max_steering_angle", v.max_steering_angle)
    if not v.max_steering_angle < MAX_STEERING_ANGLE:
        raise InvalidSceneError("vehicle.max_steering_angle", v.max_steering_angle,
                                "implausible: must be below pi/2 (a wheel at 90 degrees does not steer)")
    _finite("vehicle.cog_position_from_rear_axle", v.cog_position_from_rear_axle)
    _at_most("vehicle.cog_position_from_rear_axle", v.cog_position_from_rear_axle, MAX_VEHICLE_LENGTH,
             "vehicle length [m]")
    for name in ("accel_time_constant", "steering_time_constant"):
        _in_range(f"vehicle.{name}", getattr(v, name), 0.0, MAX_TIME_CONSTANT, "actuator lag [s]; negative is unstable")

    e = scene.ego
    _coordinates("ego.x", e.x)
    _coordinates("ego.y", e.y)
    _in_range("ego.speed", e.speed, -MAX_REVERSE_SPEED, MAX_SPEED, "speed [m/s], negative reversing")
    _finite("ego.acceleration", e.acceleration)
    _at_most("ego.acceleration", e.acceleration, MAX_ACCELERATION, "acceleration [m/s^2], about 2 g")
    _finite("ego.steering_angle", e.steering_angle)
    _at_most("ego.steering_angle", e.steering_angle, MAX_STEERING_ANGLE, "steering angle [rad]")
    _finite("ego.yaw_rate", e.yaw_rate)
    _at_most("ego.yaw_rate", e.yaw_rate, MAX_YAW_RATE, "yaw rate [rad/s], a turn per second")
    _angle("ego.heading", e.heading)
    dist = ego_drivable_distance(scene.map, np.array([e.x, e.y]))
    if dist > MAX_EGO_LANE_DISTANCE:
        raise InvalidSceneError(
            "ego", (e.x, e.y), f"is {dist:.1f} m outside the drivable area (more than {MAX_EGO_LANE_DISTANCE} m)"
        )

    a = scene.agents
    n = len(a.ids)
    if not all(isinstance(i, str) for i in a.ids):
        raise InvalidSceneError("agents.ids", next(i for i in a.ids if not isinstance(i, str)), "must be strings")
    for i, agent_id in enumerate(a.ids):
        _text(f"agents.ids[{i}]", agent_id)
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
    _positive("agents.length", a.length, MAX_AGENT_SIZE, "agent box size [m]")
    _positive("agents.width", a.width, MAX_AGENT_SIZE, "agent box size [m]")
    for name in ("x", "y"):
        _coordinates(f"agents.{name}", getattr(a, name))
    for name in ("vx", "vy"):
        _finite(f"agents.{name}", getattr(a, name))
    speed = np.hypot(np.asarray(a.vx, dtype=float), np.asarray(a.vy, dtype=float))
    _at_most("agents.speed (hypot(vx, vy))", speed, MAX_SPEED, "speed [m/s]")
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
        _coordinates("route.goal_xy", g)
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
        _coordinates(f"{f}.stop_xy", xy)
        _angle(f"{f}.stop_heading", sig.stop_heading)


def ego_drivable_distance(road: RoadMap, xy: np.ndarray) -> float:
    """Distance [m] of the point ``xy`` (2,) to the drivable area (0 inside), without building the map raster:
    the raster's size follows the map's extent, validation's cost must not. Uses the raster where it is built
    already (the planners' repeated validation of one map), else the exact distance to the lane polygons and areas
    (polygons whose bounding box is farther than the best distance so far are skipped)."""
    if "raster" in road.__dict__:  # cached_property storage: built, so the lookup costs nothing
        return max(float(road.signed_distance(xy)), 0.0)
    best = np.inf
    for poly in road.drivable_polygons:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        if np.hypot(*np.maximum(np.maximum(lo - xy, xy - hi), 0.0)) >= best:
            continue
        if points_in_polygon(xy, poly):
            return 0.0
        a, b = poly, np.roll(poly, -1, axis=0)
        d = b - a
        den = np.einsum("ij,ij->i", d, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(np.where(den > 0, np.einsum("ij,ij->i", xy - a, d) / den, 0.0), 0.0, 1.0)
        best = min(best, float(np.min(np.hypot(*(a + t[:, None] * d - xy).T))))
    return best
