"""CommonRoad scenario XML (formats 2018b and 2020a) → ``ImportedScene``. Needs the extra ``[commonroad]``.

CommonRoad conventions this converts from: states give the vehicle / obstacle CENTRE, ``orientation``
[rad] and a scalar ``velocity`` [m/s] along it; lanelets are left/right boundary polylines in driving
direction with adjacency flags saying whether the neighbour runs the same way; a planning problem holds
the ego's initial state and a goal region (lanelets, a shape, or only a time interval).
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from collections import deque
from pathlib import Path

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.geometry import wrap_angle
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, VehicleParams
from interact.io import (
    GoalRegion,
    ImportedScene,
    SceneImportError,
    check_file,
    check_points,
    focus,
    history_window,
    lane_geometry,
    route_to_goal,
)

SUPPORTED_VERSIONS = ("2018b", "2020a")
"""``commonRoadVersion`` values this importer is tested on (the files in ../shared/data/commonroad)."""

URBAN_SPEED_LIMIT = 13.89
"""[m/s] (50 km/h) for lanelets without a speed sign, upstream of none, in scenes not tagged as a highway."""
HIGHWAY_SPEED_LIMIT = 29.06
"""[m/s] (65 mph) for unsigned lanelets in scenes tagged ``highway`` or ``interstate``."""

MAX_STEPS = 10_000
"""Recording steps (1000 s at 10 Hz) an obstacle's states may reach: the recorded grids are obstacles x steps, so
a huge ``time`` must not size them (CommonRoad benchmarks last a few hundred steps)."""
MAX_GRID_CELLS = 4_000_000
"""Obstacles x steps of the recorded grids (six float64 grids: ~200 MB)."""

TIME_ONLY_ROUTE_MARGIN = 50.0
"""[m] a time-only goal's route covers beyond the distance the ego drives at its initial speed until the goal time."""

_AGENT_TYPES = {
    "CAR": AgentType.VEHICLE, "TRUCK": AgentType.VEHICLE, "BUS": AgentType.VEHICLE, "TAXI": AgentType.VEHICLE,
    "PRIORITY_VEHICLE": AgentType.VEHICLE, "MOTORCYCLE": AgentType.VEHICLE, "TRAIN": AgentType.VEHICLE,
    "UNKNOWN": AgentType.VEHICLE, "BICYCLE": AgentType.CYCLIST, "PEDESTRIAN": AgentType.PEDESTRIAN,
}
"""CommonRoad ``ObstacleType`` names of moving obstacles; everything else (parked vehicles, barriers,
construction zones, pillars, ...) is ``AgentType.STATIC``."""


class CommonRoadImportError(SceneImportError):
    """A CommonRoad file cannot be imported; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def import_commonroad(path: str | Path, ego_time_step: int = 0, vehicle: VehicleParams | None = None) -> ImportedScene:
    """Import a CommonRoad scenario with its (first) planning problem.

    ``ego_time_step`` is the current step of the scene: it must be the planning problem's initial time
    step, the only step at which the ego is known (CommonRoad benchmarks start at 0, so agents then have
    no history). ``vehicle`` is the ego geometry (default the Pacifica) used to move the problem's
    centre position to the rear axle. Raises ``CommonRoadImportError`` for a missing or malformed file,
    an unsupported ``commonRoadVersion``, no planning problem, or a goal that no lane reaches.
    """
    path = Path(path)
    try:
        return _import_commonroad(path, ego_time_step, vehicle)
    except SceneImportError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
        # Every known problem is named by the checks; this keeps the one-error-type promise for the rest.
        raise CommonRoadImportError(path, f"malformed scenario ({type(exc).__name__}: {exc})") from None


def _import_commonroad(path: Path, ego_time_step: int, vehicle: VehicleParams | None) -> ImportedScene:
    vehicle = vehicle if vehicle is not None else VehicleParams()
    if isinstance(ego_time_step, bool) or not isinstance(ego_time_step, int):
        raise CommonRoadImportError(path, f"ego_time_step must be an integer, got {ego_time_step!r}")
    version = _check_file(path)
    try:
        # The XML reader itself rather than ``CommonRoadFileReader``, which only delegates XML files to it: that
        # facade also imports commonroad-io's protobuf reader, whose generated modules (protoc 3.20, pinned
        # protobuf==3.20.2) fail to import under the newer protobuf that other packages (e.g. ray) install.
        from commonroad.common.reader.file_reader_xml import XMLFileReader
    except ModuleNotFoundError as exc:
        raise CommonRoadImportError(path, "needs commonroad-io >= 2024.1: pip install 'interact[commonroad]'") from exc
    reader_log = logging.getLogger(XMLFileReader.__module__)
    level = reader_log.level
    # The reader warns once per junction that 2020a's successorsLeft/Right/Straight are "of deprecated format",
    # which it converts itself: tens of lines that say nothing to the user.
    reader_log.setLevel(logging.ERROR)
    try:
        scenario, problems = XMLFileReader(str(path)).open()
    except Exception as exc:  # noqa: BLE001 - the reader raises many types for bad content; name the file
        raise CommonRoadImportError(path, f"cannot read the scenario ({type(exc).__name__}: {exc})") from exc
    finally:
        reader_log.setLevel(level)
    if problems is None or not problems.planning_problem_dict:
        raise CommonRoadImportError(path, "has no planning problem (the ego's initial state and goal)")
    if not abs(float(scenario.dt) - 0.1) <= 1e-9:  # written so that NaN fails too
        raise CommonRoadImportError(path, f"time step {scenario.dt} s is not the planner's 0.1 s")
    problem_id, problem = min(problems.planning_problem_dict.items())

    road = _road_map(scenario, path)
    recorded = _recorded_agents(scenario, ego_time_step)
    init = problem.initial_state
    if int(init.time_step) != ego_time_step:
        raise CommonRoadImportError(
            path, f"ego_time_step {ego_time_step} is not the planning problem's initial time step {init.time_step}"
        )
    heading = float(wrap_angle(float(init.orientation)))
    centre = np.asarray(init.position, float)
    bad = check_points(centre, "the planning problem's initial position")
    if bad:
        raise CommonRoadImportError(path, bad)
    d = vehicle.rear_axle_to_center
    ego = EgoState(
        x=float(centre[0] - d * np.cos(heading)), y=float(centre[1] - d * np.sin(heading)), heading=heading,
        speed=float(init.velocity), acceleration=float(getattr(init, "acceleration", 0.0) or 0.0),
        yaw_rate=float(getattr(init, "yaw_rate", 0.0) or 0.0),
    )
    route, goal_meta, goal = _route(road, problem, scenario, centre, heading, float(init.velocity), path)
    meta = {
        "source": "commonroad", "name": str(scenario.scenario_id), "file": path.name, "format_version": version,
        "planning_problem_id": int(problem_id), "goal": goal_meta,
    }
    scene = Scene(
        map=road, ego=ego, agents=history_window(recorded, ego_time_step), route=route, vehicle=vehicle,
        timestep=ego_time_step, metadata=meta,
    )
    scene = focus(scene)
    try:
        scene.validate()
    except InvalidSceneError as exc:
        raise CommonRoadImportError(path, f"imports to an invalid scene ({exc})") from exc
    return ImportedScene(scene=scene, recorded=recorded, ego=None, goal=goal)


def _check_file(path: Path) -> str:
    """Parse the root element: reports malformed XML and unsupported versions before the reader sees the file."""
    check_file(path, CommonRoadImportError)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise CommonRoadImportError(path, f"malformed XML ({exc})") from exc
    # commonroad-io keys lanelets and obstacles by id: a second element with an id silently replaced the first.
    for tags in (("lanelet",), ("dynamicObstacle", "staticObstacle", "obstacle")):
        seen: set[str] = set()
        for tag in tags:
            for element in root.iter(tag):
                ident = element.get("id")
                if ident is not None and ident in seen:
                    raise CommonRoadImportError(path, f"duplicate {tag} id {ident}")
                seen.add(ident)
    if root.tag != "commonRoad":
        raise CommonRoadImportError(path, f"root element is <{root.tag}>, not <commonRoad>")
    version = root.get("commonRoadVersion")
    if version not in SUPPORTED_VERSIONS:
        raise CommonRoadImportError(
            path, f"unsupported commonRoadVersion {version!r} (supported: {', '.join(SUPPORTED_VERSIONS)})"
        )
    return version


def _is_crosswalk(lanelet) -> bool:
    return any(t.name == "CROSSWALK" for t in (lanelet.lanelet_type or ()))


def _road_map(scenario, path: Path) -> RoadMap:
    """Lanelets → lanes (crosswalk lanelets → crosswalk polygons); neighbours keep only same-direction ones."""
    network = scenario.lanelet_network
    lanelets = [ll for ll in network.lanelets if not _is_crosswalk(ll)]
    if not lanelets:
        raise CommonRoadImportError(path, "has no lanelets (a map is needed to plan)")
    known = {ll.lanelet_id for ll in lanelets}
    limits = _speed_limits(scenario, lanelets)

    def ref(lane_id) -> str | None:
        return str(lane_id) if lane_id is not None and lane_id in known else None

    lanes: dict[str, Lane] = {}
    for ll in lanelets:
        for side, vertices in (("left", ll.left_vertices), ("right", ll.right_vertices)):
            problem = check_points(vertices, f"lanelet {ll.lanelet_id}'s {side} bound")
            if problem:
                raise CommonRoadImportError(path, problem)
        centre, width = lane_geometry(ll.left_vertices, ll.right_vertices)
        if len(centre) < 2:
            raise CommonRoadImportError(path, f"lanelet {ll.lanelet_id} has zero length")
        opposite = None
        if ll.adj_left is not None and not ll.adj_left_same_direction:
            opposite = ref(ll.adj_left)
        elif ll.adj_right is not None and not ll.adj_right_same_direction:
            opposite = ref(ll.adj_right)
        types = {t.name for t in (ll.lanelet_type or ())}
        lanes[str(ll.lanelet_id)] = Lane(
            id=str(ll.lanelet_id), centerline=centre, width=width, speed_limit=limits[ll.lanelet_id],
            kind=LaneKind.CONNECTOR if "INTERSECTION" in types else LaneKind.DRIVING,
            left=ref(ll.adj_left) if ll.adj_left_same_direction else None,
            right=ref(ll.adj_right) if ll.adj_right_same_direction else None,
            opposite=opposite,
            successors=tuple(r for r in map(ref, ll.successor) if r is not None),
            predecessors=tuple(r for r in map(ref, ll.predecessor) if r is not None),
        )
    crosswalks = tuple(np.asarray(ll.polygon.vertices, float) for ll in network.lanelets if _is_crosswalk(ll))
    return RoadMap(lanes=lanes, crosswalks=crosswalks, metadata={"source": "commonroad"})


def _speed_limits(scenario, lanelets) -> dict[int, float]:
    """Per-lanelet limit [m/s]: its own MAX_SPEED signs, else inherited downstream from a predecessor, else the
    scene default (a sign holds until the next one; 2018b files and unsigned roads have none)."""
    sign_value: dict[int, float] = {}
    for sign in scenario.lanelet_network.traffic_signs:
        values = [
            float(v) for e in sign.traffic_sign_elements if e.traffic_sign_element_id.name == "MAX_SPEED"
            for v in e.additional_values[:1]
        ]
        if values:
            sign_value[sign.traffic_sign_id] = min(values)
    limits: dict[int, float] = {}
    for ll in lanelets:
        own = [sign_value[s] for s in ll.traffic_signs if s in sign_value]
        if own:
            limits[ll.lanelet_id] = min(own)
    by_id = {ll.lanelet_id: ll for ll in lanelets}
    queue = deque(limits)
    while queue:
        lane_id = queue.popleft()
        for succ in by_id[lane_id].successor:
            if succ in by_id and succ not in limits:
                limits[succ] = limits[lane_id]
                queue.append(succ)
    tags = {t.name for t in (scenario.tags or ())}
    default = HIGHWAY_SPEED_LIMIT if tags & {"HIGHWAY", "INTERSTATE"} else URBAN_SPEED_LIMIT
    return {ll.lanelet_id: limits.get(ll.lanelet_id, default) for ll in lanelets}


def _shape_size(shape) -> tuple[float, float]:
    """Length and width [m] of an obstacle shape: rectangles directly, circles by their diameter, other shapes
    by their bounding box (a conservative box for the planner's collision checks)."""
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    lo, hi = np.min(shape.vertices, axis=0), np.max(shape.vertices, axis=0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1])


def _recorded_agents(scenario, current_step: int) -> Agents:
    """All obstacles over the recording, column j = step j; static ones hold their pose at every step."""
    dynamic = list(scenario.dynamic_obstacles)
    static = list(scenario.static_obstacles)
    steps = [int(s.time_step) for o in dynamic for s in _states(o)]
    if min(steps, default=0) < 0 or max(steps, default=0) >= MAX_STEPS:
        bad = min(steps) if min(steps) < 0 else max(steps)
        raise ValueError(f"an obstacle state at time step {bad}, outside 0..{MAX_STEPS - 1}")
    last = max([current_step, *steps])
    a, t = len(dynamic) + len(static), last + 1
    if a * t > MAX_GRID_CELLS:
        raise ValueError(f"{a} obstacles x {t} steps exceed the importer's limit of {MAX_GRID_CELLS} states")
    x, y, heading, vx, vy = (np.zeros((a, t)) for _ in range(5))
    valid = np.zeros((a, t), bool)
    ids, types, length, width = [], [], np.zeros(a), np.zeros(a)
    for i, obstacle in enumerate(dynamic + static):
        ids.append(str(obstacle.obstacle_id))
        is_static = i >= len(dynamic)
        types.append(AgentType.STATIC if is_static else _AGENT_TYPES.get(obstacle.obstacle_type.name, AgentType.STATIC))
        length[i], width[i] = _shape_size(obstacle.obstacle_shape)
        states = [(k, obstacle.initial_state) for k in range(t)] if is_static else [(s.time_step, s) for s in
                                                                                    _states(obstacle)]
        for k, s in states:
            h = float(wrap_angle(float(s.orientation)))
            v = 0.0 if is_static else float(getattr(s, "velocity", 0.0) or 0.0)
            position = np.asarray(s.position, float)
            if check_points(position, "an obstacle position"):
                raise ValueError(f"obstacle {obstacle.obstacle_id}: {check_points(position, 'position')}")
            x[i, k], y[i, k] = position
            heading[i, k], vx[i, k], vy[i, k] = h, v * np.cos(h), v * np.sin(h)
            valid[i, k] = True
    return Agents(tuple(ids), np.asarray(types, np.int8), length, width, x, y, heading, vx, vy, valid)


def _states(obstacle) -> list:
    trajectory = getattr(obstacle.prediction, "trajectory", None)
    return [obstacle.initial_state] + (list(trajectory.state_list) if trajectory is not None else [])


def _point(value) -> np.ndarray:
    """(2,) [m] of a position: an array, or commonroad-io's ``Point`` (a shape's centre in newer releases)."""
    if hasattr(value, "x") and hasattr(value, "y"):
        return np.array([float(value.x), float(value.y)])
    return np.asarray(value, float)


def _interval(states, name: str) -> tuple[float, float] | None:
    """The hull (lo, hi) of attribute ``name``'s intervals over the goal states that set it, else None."""
    found = [getattr(st, name) for st in states if getattr(st, name, None) is not None]
    if not found:
        return None
    return min(float(i.start) for i in found), max(float(i.end) for i in found)


def _route(road: RoadMap, problem, scenario, centre: np.ndarray, heading: float, speed: float, path: Path):
    """Route, goal metadata and ``GoalRegion`` from the goal: its lanelets (or those under its shape), else - a
    goal given only as a time interval - the straightest successor chain the ego covers until the goal time.

    A goal of several states becomes the union of their lanelets and the hull of their time, speed and
    orientation intervals."""
    goal = problem.goal
    goal_lanes: list[str] = []
    for ids in (goal.lanelets_of_goal_position or {}).values():
        goal_lanes.extend(str(i) for i in ids)
    has_position = any(getattr(s, "position", None) is not None for s in goal.state_list)
    if has_position and not goal_lanes:
        for state in goal.state_list:
            # A goal shape is one shape or a ShapeGroup of several; each one's centre picks its lanelets.
            centres = [_point(getattr(s, "center", s)) for s in getattr(state.position, "shapes", [state.position])]
            for ids in scenario.lanelet_network.find_lanelet_by_position(centres):
                goal_lanes.extend(str(i) for i in ids)
    times = _interval(goal.state_list, "time_step")
    speeds = _interval(goal.state_list, "velocity")
    headings = _interval(goal.state_list, "orientation")
    meta = {
        "lanelets": sorted(set(goal_lanes)),
        "time_step": None if times is None else [int(times[0]), int(times[1])],
        "velocity": None if speeds is None else list(speeds),
        "orientation": None if headings is None else list(headings),
    }
    region = GoalRegion(
        lane_ids=tuple(meta["lanelets"]), steps=None if times is None else (int(times[0]), int(times[1])),
        speed=speeds, heading=headings,
    )
    start, _ = road.nearest_lane(centre, heading=heading)
    if not has_position:
        horizon_s = 0.1 * meta["time_step"][1] if times is not None else 0.0
        lane_ids = tuple(road.follow(start, speed * horizon_s + TIME_ONLY_ROUTE_MARGIN))
        meta["kind"] = "time_only"
        return Route(lane_ids=lane_ids, goal_xy=None), meta, region
    lane_ids = route_to_goal(road, start, [g for g in goal_lanes if g in road.lanes])
    if lane_ids is None:
        raise CommonRoadImportError(
            path, f"no lane reaches the goal lanelets {meta['lanelets']} from the ego's lanelet {start}"
        )
    meta["kind"] = "lanelets"
    return Route(lane_ids=lane_ids, goal_xy=road.lanes[lane_ids[-1]].centerline[-1].copy()), meta, region
