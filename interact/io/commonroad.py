"""CommonRoad scenarios (XML 2018b / 2020a; commonroad-io's 2024 protobuf) → ``ImportedScene``. Needs the extra
``[commonroad]``.

CommonRoad conventions this converts from: states give the vehicle / obstacle CENTRE, ``orientation``
[rad] and a scalar ``velocity`` [m/s] along it, at integer steps of the file's ``timeStepSize`` (resampled here to
the scene's 0.1 s, ``resample_recording``); lanelets are left/right boundary polylines in driving direction with
adjacency flags saying whether the neighbour runs the same way; traffic lights sit on the lanelets they stop, with a
cycle of colours in time steps; a planning problem holds the ego's initial state and a goal of one or more
alternative states (a point, a rectangle, a circle, a polygon, a shape group or lanelets, and / or time, velocity
and orientation intervals). Files without a planning problem (maps) cannot be planned on and say so.
"""

from __future__ import annotations

import contextlib
import logging
import re
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import NoReturn

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.geometry import wrap_angle
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, SignalState, VehicleParams
from interact.io import (
    GOAL_RADIUS_M,
    GoalRegion,
    ImportedScene,
    SceneImportError,
    check_file,
    check_points,
    crop_map,
    focus,
    history_window,
    lane_geometry,
    resample_recording,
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

MAX_TIME_STEP_S = 1.0
"""[s] the coarsest ``timeStepSize`` resampled to 0.1 s (CommonRoad files use 0.04-0.2 s; beyond 1 s linear
interpolation no longer follows a vehicle through a turn)."""
GOAL_LANE_SEARCH_M = 10.0
"""[m] a goal shape or point over no lanelet routes to the nearest lane within this distance of its centre."""
CIRCLE_VERTICES = 32
"""Vertices of the polygon a circular goal becomes (area within 0.7 % of the circle's)."""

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
    """Import a CommonRoad scenario with its (first) planning problem: an ``.xml`` file, or a 2024 protobuf scenario
    given as any one of its map, dynamic and scenario ``.pb`` files or as their folder (``protobuf_scenario_files``),
    converted as the XML is.

    ``ego_time_step`` is the current step of the scene in 0.1 s steps: it must be the planning problem's initial
    time step (converted from the file's time step), the only step at which the ego is known (CommonRoad benchmarks
    start at 0, so agents then have no history). ``vehicle`` is the ego geometry (default the Pacifica) used to move
    the problem's centre position to the rear axle. Raises ``CommonRoadImportError`` (one line naming the file and
    the problem) for a missing or malformed file (a 2024 scenario's missing file named), an unsupported
    ``commonRoadVersion`` or time step, a map without a planning problem, a planning problem without a map, or a
    goal that no lane reaches.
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
    scenario, problems, version, points = (_read_protobuf(path) if path.suffix == ".pb" or path.is_dir()
                                           else _read_xml(path))
    network = scenario.lanelet_network
    has_problem = problems is not None and bool(problems.planning_problem_dict)
    if not has_problem:
        empty = not (scenario.dynamic_obstacles or scenario.static_obstacles)
        raise CommonRoadImportError(path, f"{'map only, ' if empty else ''}not a planning scene: has no planning "
                                          f"problem (the ego's initial state and goal); it holds {_contents(scenario)}")
    if not any(not _is_crosswalk(ll) for ll in network.lanelets):
        raise CommonRoadImportError(path, "planning problem only, not a planning scene: no lanelets (a map is "
                                          "needed to plan)")
    src_dt = float(scenario.dt)
    if not 0.0 < src_dt <= MAX_TIME_STEP_S:  # written so that NaN fails too
        raise CommonRoadImportError(path, f"time step (timeStepSize) {src_dt} s is outside (0, {MAX_TIME_STEP_S}] s")
    ratio = src_dt / DT  # scene steps per file step
    problem_id, problem = min(problems.planning_problem_dict.items())

    road = _road_map(scenario, path)
    recorded = resample_recording(_recorded_agents(scenario, int(problem.initial_state.time_step)), src_dt, DT)
    init = problem.initial_state
    init_step = float(init.time_step) * ratio
    if abs(init_step - round(init_step)) > 1e-6:
        raise CommonRoadImportError(path, f"planning problem initial time step {init.time_step} at {src_dt} s is "
                                          f"not on the 0.1 s grid")
    if round(init_step) != ego_time_step:
        raise CommonRoadImportError(
            path, f"ego_time_step {ego_time_step} is not the planning problem's initial time step "
                  f"{round(init_step)}" + ("" if ratio == 1.0 else f" (step {init.time_step} at {src_dt} s)")
        )
    heading = float(wrap_angle(float(init.orientation)))
    centre = _point(init.position)[:2]
    bad = check_points(centre, "the planning problem's initial position")
    if bad:
        raise CommonRoadImportError(path, bad)
    d = vehicle.rear_axle_to_center
    ego = EgoState(
        x=float(centre[0] - d * np.cos(heading)), y=float(centre[1] - d * np.sin(heading)), heading=heading,
        speed=float(init.velocity), acceleration=float(getattr(init, "acceleration", 0.0) or 0.0),
        yaw_rate=float(getattr(init, "yaw_rate", 0.0) or 0.0),
    )
    last_step = recorded.x.shape[1] - 1
    route, goal_meta, goal = _route(road, problem, network, centre, heading, float(init.velocity), ratio,
                                    last_step, path, {k: xy for (pid, k), xy in points.items() if pid == problem_id})
    task = [centre[None], *(road.lanes[i].centerline for i in route.lane_ids), *goal.shapes]
    road = crop_map(road, np.concatenate(task), keep=route.lane_ids)
    signals = _signals(scenario, road, last_step, ratio)
    meta = {
        "source": "commonroad", "name": str(scenario.scenario_id), "file": path.resolve().name,
        "format_version": version,
        "time_step_s": src_dt, "planning_problem_id": int(problem_id), "goal": goal_meta,
    }
    scene = Scene(
        map=road, ego=ego, agents=history_window(recorded, ego_time_step), route=route, vehicle=vehicle,
        timestep=ego_time_step, metadata=meta, signals=signals[ego_time_step] if signals else (),
    )
    scene = focus(scene)
    try:
        scene.validate()
    except InvalidSceneError as exc:
        raise CommonRoadImportError(path, f"imports to an invalid scene ({exc})") from exc
    return ImportedScene(scene=scene, recorded=recorded, ego=None, goal=goal, signals=signals)


def _contents(scenario) -> str:
    """What a scenario holds, for the messages of files that are not planning scenes."""
    network = scenario.lanelet_network
    obstacles = len(scenario.dynamic_obstacles) + len(scenario.static_obstacles)
    return (f"{len(network.lanelets)} lanelets, {len(network.traffic_lights)} traffic lights, "
            f"{len(network.traffic_signs)} traffic signs, {obstacles} obstacles")


@contextlib.contextmanager
def _quiet_reader(module: str):
    """The reader's logger at ERROR while reading: it warns once per junction that 2020a's successorsLeft/Right/
    Straight are "of deprecated format", which it converts itself: tens of lines that say nothing to the user."""
    log = logging.getLogger(module)
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def _read_xml(path: Path):
    """(scenario, planning problem set, commonRoadVersion) of an XML file, through commonroad-io's XML reader."""
    version, tree = _check_file(path)
    points = _goal_points(tree)
    try:
        # The XML reader itself rather than ``CommonRoadFileReader``, which only delegates XML files to it: that
        # facade also imports commonroad-io's protobuf reader, whose generated modules (protoc 3.20, pinned
        # protobuf==3.20.2) fail to import under the newer protobuf that other packages (e.g. ray) install.
        from commonroad.common.reader.file_reader_xml import XMLFileReader
    except ModuleNotFoundError as exc:
        raise CommonRoadImportError(path, "needs commonroad-io >= 2024.1: pip install 'interact[commonroad]'") from exc
    with _quiet_reader(XMLFileReader.__module__), warnings.catch_warnings():
        # "Not a valid scenario ID" for benchmark ids outside CommonRoad's naming scheme (e.g. ZAM_test_0-1).
        warnings.simplefilter("ignore", UserWarning)
        try:
            if points:  # the goal points replaced by circles (_goal_points): the reader reads a copy
                with tempfile.TemporaryDirectory() as tmp:
                    copy = Path(tmp) / path.name
                    tree.write(copy)
                    scenario, problems = XMLFileReader(str(copy)).open()
            else:
                scenario, problems = XMLFileReader(str(path)).open()
        except Exception as exc:  # noqa: BLE001 - the reader raises many types for bad content; name the file
            raise CommonRoadImportError(path, f"cannot read the scenario ({type(exc).__name__}: {exc})") from exc
    return scenario, problems, version, points


def _goal_points(tree: ET.ElementTree) -> dict[tuple[int, int], np.ndarray]:
    """The goal states whose position is a point, {(planning problem id, goal state index): (2,) [m]}, each replaced
    in ``tree`` by a circle of ``GOAL_RADIUS_M``: the format allows a point, commonroad-io's reader refuses one
    (its goal positions must be occupancies), and the importer gives the point back its own condition."""
    points = {}
    for problem in tree.getroot().iter("planningProblem"):
        for k, state in enumerate(problem.findall("goalState")):
            position = state.find("position")
            point = None if position is None else position.find("point")
            if point is None:
                continue
            xy = np.array([float(point.findtext("x")), float(point.findtext("y"))])
            points[(int(problem.get("id")), k)] = xy
            position.remove(point)
            circle = ET.SubElement(position, "circle")
            ET.SubElement(circle, "radius").text = repr(GOAL_RADIUS_M)
            centre = ET.SubElement(circle, "center")
            ET.SubElement(centre, "x").text, ET.SubElement(centre, "y").text = repr(float(xy[0])), repr(float(xy[1]))
    return points


def _read_protobuf(path: Path):
    """(scenario, planning problem set, format, goal points) of a protobuf scenario given as a ``.pb`` file or a
    folder.

    Two protobuf layouts exist: the single-file ``CommonRoad`` message of commonroad-io 2022-2023 (the format of
    ../shared/data's DEU_Starnberg-1_1_T-1.pb), which the commonroad-io releases that this importer needs no longer
    read, and the 2024 split of a scenario into a map, a dynamic (obstacles) and a scenario (planning problems)
    file (``protobuf_scenario_files``), which commonroad-io reads together. A single-file message is identified by
    its header (field 1: ``ScenarioInformation`` with the version string) and described by counting its top-level
    fields, so that a map says it is a map. A folder stands for the one 2024 scenario file in it."""
    if path.is_dir():
        found = sorted(path.glob(f"*{PROTOBUF_SCENARIO_SUFFIX}"))
        if len(found) != 1:
            listed = f" ({', '.join(p.name for p in found)}): name one of them" if found else ""
            raise CommonRoadImportError(path, f"holds {len(found)} CommonRoad 2024 protobuf scenario files "
                                              f"(*{PROTOBUF_SCENARIO_SUFFIX}), not one{listed}")
        path = found[0]
    check_file(path, CommonRoadImportError)
    data = path.read_bytes()
    fields = _protobuf_fields(data)
    header = _protobuf_fields(fields.get(1, [b""])[0]) if fields and isinstance(fields.get(1, [b""])[0], bytes) \
        else None
    version = header.get(1, [b""])[0] if header else b""
    if isinstance(version, bytes) and version[:2] == b"20" and len(version) == 5:
        counts = {name: len(fields.get(number, [])) for number, name in
                  ((4, "lanelets"), (6, "traffic lights"), (5, "traffic signs"), (8, "static obstacles"),
                   (9, "dynamic obstacles"), (12, "planning problems"))}
        described = ", ".join(f"{n} {name}" for name, n in counts.items())
        if counts["planning problems"] == 0:
            raise CommonRoadImportError(path, f"map only, not a planning scene: a single-file CommonRoad protobuf "
                                              f"(format {version.decode()}) with {described}")
        raise CommonRoadImportError(path, f"single-file CommonRoad protobuf of commonroad-io 2022-2023 (format "
                                          f"{version.decode()}, {described}): the installed commonroad-io reads "
                                          "only 2024 protobuf files; convert it to XML with commonroad-io 2023.x")
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
        from commonroad.common.reader.file_reader_protobuf import ProtobufFileReaderDynamic, ProtobufFileReaderMap
    except ModuleNotFoundError as exc:
        raise CommonRoadImportError(path, "needs commonroad-io >= 2024.1: pip install 'interact[commonroad]'") from exc
    except ImportError as exc:  # the generated modules need protobuf 3.20 (see _read_xml)
        raise CommonRoadImportError(path, f"commonroad-io's protobuf reader does not load ({exc})") from exc
    files = protobuf_scenario_files(path)
    if files is None:
        _lone_protobuf_file(path, ProtobufFileReaderMap, ProtobufFileReaderDynamic)
    with warnings.catch_warnings():  # "Not a valid scenario ID", as in _read_xml
        warnings.simplefilter("ignore", UserWarning)
        try:
            scenario, problems, _ = CommonRoadFileReader(
                filename_map=str(files["map"]), filename_dynamic=str(files["dynamic"]),
                filename_scenario=str(files["scenario"])).open_all()
        except Exception as exc:  # noqa: BLE001 - the factories raise many types for bad content; name the file
            names = ", ".join(f.name for f in files.values())
            raise CommonRoadImportError(path, f"cannot read the 2024 protobuf scenario ({names}: "
                                              f"{type(exc).__name__}: {exc})") from exc
    if scenario.tags is None:
        # 2024 keeps a scenario's tags on its planning problems; the speed-limit default reads the scenario's.
        scenario.tags = set().union(*(p.scenario_tags or () for p in problems.planning_problem_dict.values()))
    return scenario, problems, "2024", {}


PROTOBUF_SCENARIO_SUFFIX = "-SC.pb"
"""commonroad-io's name of a 2024 scenario file: ``SCENARIO_ID-SC.pb`` (planning problems) beside ``SCENARIO_ID.pb``
(the dynamic file: obstacles, traffic light cycles) and ``COUNTRY_MAP-ID.pb`` (the map file, the scenario id's
map part), as ``CommonRoadFileWriter`` names them."""
_PROTOBUF_PARTS = {"map": "lanelets", "dynamic": "obstacles", "scenario": "planning problems"}
"""What each of a 2024 scenario's files holds, for the message naming a missing one."""


def _map_name(scenario_id: str) -> str | None:
    """The map file's stem of a 2024 scenario id (``[C-]COUNTRY_MAP-ID_CONFIG_...`` -> ``COUNTRY_MAP-ID``, as
    commonroad-io's ``complete_map_name``); None for an id outside that scheme."""
    match = re.fullmatch(r"(?:C-)?([A-Z]{3}_[^_]+-\d+)_.+", scenario_id)
    return match.group(1) if match else None


def protobuf_scenario_files(path: Path) -> dict[str, Path] | None:
    """The map, dynamic and scenario files {part: path} of the 2024 protobuf scenario that ``path`` (any one of
    them) belongs to, by commonroad-io's naming (``PROTOBUF_SCENARIO_SUFFIX``); None for a file that names no
    scenario file (a lone map or dynamic file). Raises ``CommonRoadImportError`` naming a missing file, and for a
    map file of several scenarios."""
    folder = path.parent
    if path.name.endswith(PROTOBUF_SCENARIO_SUFFIX):
        scenario_id = path.name[:-len(PROTOBUF_SCENARIO_SUFFIX)]
    elif (folder / f"{path.stem}{PROTOBUF_SCENARIO_SUFFIX}").is_file():
        scenario_id = path.stem
    else:
        users = sorted(p for p in folder.glob(f"*{PROTOBUF_SCENARIO_SUFFIX}")
                       if _map_name(p.name[:-len(PROTOBUF_SCENARIO_SUFFIX)]) == path.stem)
        if len(users) > 1:
            raise CommonRoadImportError(path, f"the 2024 protobuf map file of {len(users)} scenarios "
                                              f"({', '.join(p.name for p in users)}): name one of their files")
        if not users:
            return None
        scenario_id = users[0].name[:-len(PROTOBUF_SCENARIO_SUFFIX)]
    map_name = _map_name(scenario_id)
    if map_name is None:
        raise CommonRoadImportError(path, f"2024 protobuf scenario id {scenario_id!r} names no map file (expected "
                                          "COUNTRY_MAP-ID_CONFIG_..., the map file being COUNTRY_MAP-ID.pb)")
    files = {"map": folder / f"{map_name}.pb", "dynamic": folder / f"{scenario_id}.pb",
             "scenario": folder / f"{scenario_id}{PROTOBUF_SCENARIO_SUFFIX}"}
    for part, file in files.items():
        if not file.is_file():
            raise CommonRoadImportError(path, f"2024 protobuf scenario {scenario_id}: its {part} file "
                                              f"({_PROTOBUF_PARTS[part]}) {file.name} is missing from {folder}")
    return files


def scenario_paths(folder: Path) -> list[Path]:
    """The CommonRoad scenarios in ``folder``, one path each, sorted: every ``.xml``, every 2024 protobuf scenario
    as its scenario file (its map and dynamic files are part of it, not scenarios of their own) and every other
    ``.pb`` (single-file protobufs, lone map or dynamic files: the importer says what they are)."""
    pbs = set(folder.glob("*.pb"))
    parts = set()
    for path in pbs:
        if path.name.endswith(PROTOBUF_SCENARIO_SUFFIX):
            scenario_id = path.name[:-len(PROTOBUF_SCENARIO_SUFFIX)]
            parts |= {folder / f"{scenario_id}.pb", folder / f"{_map_name(scenario_id)}.pb"}
    return sorted([*folder.glob("*.xml"), *(pbs - parts)])


def _lone_protobuf_file(path: Path, map_reader, dynamic_reader) -> NoReturn:
    """Raise the message of a 2024 file that names no scenario file: a map file (not a planning scene), a dynamic
    file whose scenario file is missing, or no CommonRoad protobuf at all."""
    try:
        network, _ = map_reader(str(path)).open()
    except Exception as exc:  # noqa: BLE001 - a DecodeError or the factories' errors; try it as a dynamic file
        map_error = exc
    else:
        raise CommonRoadImportError(path, f"map only, not a planning scene: a CommonRoad 2024 map file with "
                                          f"{len(network.lanelets)} lanelets, {len(network.traffic_lights)} traffic "
                                          f"lights (no 2024 scenario file *{PROTOBUF_SCENARIO_SUFFIX} beside it "
                                          "names it as its map)")
    try:
        dynamic_reader(str(path)).open()
    except Exception:  # noqa: BLE001 - neither layout: report the map reader's error
        raise CommonRoadImportError(path, f"not a CommonRoad protobuf file ({type(map_error).__name__}: "
                                          f"{map_error})") from map_error
    raise CommonRoadImportError(path, f"a CommonRoad 2024 dynamic file (obstacles) whose scenario file (planning "
                                      f"problems) {path.stem}{PROTOBUF_SCENARIO_SUFFIX} is missing from {path.parent}")


def _protobuf_fields(data: bytes) -> dict[int, list] | None:
    """Top-level fields of a protobuf message without a schema: field number -> values (varints as int, length-
    delimited as bytes, fixed 32/64-bit as bytes); None where ``data`` is not a well-formed message."""
    fields: dict[int, list] = {}
    pos, end = 0, len(data)

    def varint() -> int:
        nonlocal pos
        value = shift = 0
        while True:
            if pos >= end or shift > 63:
                raise ValueError("truncated varint")
            byte = data[pos]
            pos += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value

    try:
        while pos < end:
            key = varint()
            number, wire = key >> 3, key & 7
            if wire == 0:
                value = varint()
            elif wire in (1, 5):
                size = 8 if wire == 1 else 4
                value, pos = data[pos:pos + size], pos + size
            elif wire == 2:
                size = varint()
                value, pos = data[pos:pos + size], pos + size
            else:
                return None
            if pos > end or number == 0:
                return None
            fields.setdefault(number, []).append(value)
    except ValueError:
        return None
    return fields


def _check_file(path: Path) -> tuple[str, ET.ElementTree]:
    """Parse the file: reports malformed XML and unsupported versions before the reader sees the file; returns the
    version and the parsed tree."""
    check_file(path, CommonRoadImportError)
    try:
        tree = ET.parse(path)
        root = tree.getroot()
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
    return version, tree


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
    return np.asarray(value, float)[:2]


def _interval(states, name: str) -> tuple[float, float] | None:
    """The hull (lo, hi) of attribute ``name``'s intervals over the goal states that set it, else None (an exact
    value is the interval of that value)."""
    found = [getattr(st, name) for st in states if getattr(st, name, None) is not None]
    if not found:
        return None
    lo = [float(getattr(i, "start", i)) for i in found]
    hi = [float(getattr(i, "end", i)) for i in found]
    return min(lo), max(hi)


def _polygons(position) -> list[np.ndarray]:
    """Polygons (V, 2) [m] of a goal shape (commonroad-io's occupancies: rectangle, circle, polygon, or a group of
    them), through its shapely geometry; circles become ``CIRCLE_VERTICES``-gons."""
    import shapely

    geometry = position.shapely_object
    out = []
    for part in getattr(geometry, "geoms", [geometry]):
        if isinstance(part, shapely.Point):  # a circle given as a point buffer-free: make it a polygon
            part = part.buffer(float(getattr(position, "radius", 0.0)) or 1e-3, quad_segs=CIRCLE_VERTICES // 4)
        if hasattr(part, "geoms"):
            out.extend(_polygons(type("G", (), {"shapely_object": part})()))
            continue
        if isinstance(part, shapely.Polygon) and part.area > 0.0:
            if getattr(position, "radius", None) is not None:  # shapely's circle: a fixed vertex count
                part = shapely.Point(part.centroid).buffer(float(position.radius), quad_segs=CIRCLE_VERTICES // 4)
            out.append(np.asarray(part.exterior.coords, float)[:-1])
    return out


def _scene_steps(interval: tuple[float, float] | None, ratio: float) -> tuple[int, int] | None:
    """A goal time interval in file steps -> (first, last) 0.1 s steps inside it."""
    if interval is None:
        return None
    return int(np.ceil(interval[0] * ratio - 1e-6)), int(np.floor(interval[1] * ratio + 1e-6))


def _goal_state(state, lane_ids: list[str], ratio: float, path: Path) -> GoalRegion:
    """One goal state as a ``GoalRegion``: its lanelets, point or shape, and its time, speed and heading intervals."""
    position = getattr(state, "position", None)
    xy, shapes = None, ()
    if position is not None and not lane_ids:
        if hasattr(position, "shapely_object") and not isinstance(position, np.ndarray):
            shapes = tuple(_polygons(position))
            if not shapes:
                raise CommonRoadImportError(path, f"goal position {position!r} has no area")
        else:
            xy = _point(position)
        for polygon in shapes if xy is None else (xy,):
            bad = check_points(polygon, "the goal position")
            if bad:
                raise CommonRoadImportError(path, bad)
    return GoalRegion(
        lane_ids=tuple(lane_ids), xy=xy, shapes=shapes, steps=_scene_steps(_interval([state], "time_step"), ratio),
        speed=_interval([state], "velocity"), heading=_interval([state], "orientation"),
    )


def _route(road: RoadMap, problem, network, centre: np.ndarray, heading: float, speed: float, ratio: float,
           last_step: int, path: Path, points: dict[int, np.ndarray]):
    """Route, goal metadata and ``GoalRegion`` from the goal (module docstring).

    Each goal state is one alternative region (``GoalRegion.alternatives``); the route runs to the lanes of any of
    them: its lanelets, else the lanes under its shape or point (else the nearest lane within
    ``GOAL_LANE_SEARCH_M``). A goal without any position (only time, velocity or orientation intervals) routes
    along the straightest successor chain the ego covers at its initial speed until the goal's last time (or the
    recording's ``last_step``), plus ``TIME_ONLY_ROUTE_MARGIN``. ``points``: the goal states given as a point, by
    index (``_goal_points``)."""
    goal = problem.goal
    by_state = goal.lanelets_of_goal_position or {}
    regions = [_goal_state(st, [str(i) for i in by_state.get(k, ())], ratio, path)
               for k, st in enumerate(goal.state_list)]
    regions = [replace(r, xy=points[k], shapes=()) if k in points and not r.lane_ids else r
               for k, r in enumerate(regions)]
    routing: list[str] = []
    for region, state in zip(regions, goal.state_list, strict=True):
        routing.extend(region.lane_ids)
        if region.xy is None and not region.shapes:
            continue
        if region.shapes:
            found = list(network.find_lanelet_by_shapely_shape(state.position.shapely_object))
        else:
            found = [i for ids in network.find_lanelet_by_position([region.xy]) for i in ids]
        found_ids = [str(i) for i in found if str(i) in road.lanes]
        if not found_ids:
            probe = region.xy if region.xy is not None else np.mean(np.concatenate(region.shapes), axis=0)
            lane_id, dist = road.nearest_lane(probe)
            if dist <= GOAL_LANE_SEARCH_M:
                found_ids = [lane_id]
        routing.extend(found_ids)
    lane_goals = sorted({i for r in regions for i in r.lane_ids})
    times = [r.steps for r in regions if r.steps is not None]
    speeds = [r.speed for r in regions if r.speed is not None]
    headings = [r.heading for r in regions if r.heading is not None]
    hull = GoalRegion(
        lane_ids=tuple(lane_goals), xy=next((r.xy for r in regions if r.xy is not None), None),
        shapes=tuple(p for r in regions for p in r.shapes),
        steps=(min(t[0] for t in times), max(t[1] for t in times)) if times else None,
        speed=(min(v[0] for v in speeds), max(v[1] for v in speeds)) if speeds else None,
        heading=(min(h[0] for h in headings), max(h[1] for h in headings)) if headings else None,
        alternatives=tuple(regions) if len(regions) > 1 else (),
    )
    kinds = sorted({"lanelets" if r.lane_ids else "shape" if r.shapes else "point" if r.xy is not None else
                    "time_only" if r.steps is not None else "state_only" for r in regions})
    meta = {
        "kind": kinds[0] if len(kinds) == 1 else "+".join(kinds),
        "states": len(regions),
        "lanelets": lane_goals,
        "time_step": None if hull.steps is None else list(hull.steps),
        "velocity": None if hull.speed is None else list(hull.speed),
        "orientation": None if hull.heading is None else list(hull.heading),
    }
    start, _ = road.nearest_lane(centre, heading=heading)
    if not routing:
        last = hull.steps[1] if hull.steps is not None else last_step
        lane_ids = tuple(road.follow(start, speed * DT * last + TIME_ONLY_ROUTE_MARGIN))
        return Route(lane_ids=lane_ids, goal_xy=None), meta, hull
    lane_ids = route_to_goal(road, start, [g for g in dict.fromkeys(routing) if g in road.lanes])
    if lane_ids is None:
        raise CommonRoadImportError(
            path, f"no lane reaches the goal lanelets {sorted(set(routing))} from the ego's lanelet {start}"
        )
    goal_xy = hull.xy if hull.xy is not None else road.lanes[lane_ids[-1]].centerline[-1].copy()
    return Route(lane_ids=lane_ids, goal_xy=np.asarray(goal_xy, float)), meta, hull


_SIGNAL_STATES = {"RED": "red", "RED_YELLOW": "red", "YELLOW": "amber", "GREEN": "green", "INACTIVE": "unknown"}
"""CommonRoad ``TrafficLightState`` -> scene signal state (red-amber means green follows, but not yet: red, as
SUMO's ``u``)."""
_RESTRICTIVE = ("red", "amber", "unknown", "green")
"""Where several lights stop the way into one lane, the scene keeps the most restrictive state."""
_DIRECTIONS = {"ALL": ("left", "straight", "right"), "LEFT": ("left",), "STRAIGHT": ("straight",),
               "RIGHT": ("right",), "LEFT_STRAIGHT": ("left", "straight"), "STRAIGHT_RIGHT": ("straight", "right"),
               "LEFT_RIGHT": ("left", "right")}


def _signals(scenario, road: RoadMap, last_step: int, ratio: float) -> tuple[tuple[SignalState, ...], ...]:
    """The signal states of every 0.1 s step ``0 .. last_step`` (empty without traffic lights).

    A light on lanelet L controls the entry into L's successors (the junction lanelets, the scene format's
    controlled lanes), those of its direction where L is an intersection incoming with outgoing lanelets per
    direction; the stop line is L's stop line where it has one, else the end of L's centreline. The state at scene
    step j is the light's cycle at file step floor(j / ratio); an inactive light is ``unknown``."""
    network = scenario.lanelet_network
    lights = {tl.traffic_light_id: tl for tl in network.traffic_lights}
    if not lights:
        return ()
    by_direction: dict[int, dict[str, set]] = {}
    for intersection in network.intersections:
        for incoming in intersection.incomings:
            out = {"left": set(incoming.outgoing_left or ()), "straight": set(incoming.outgoing_straight or ()),
                   "right": set(incoming.outgoing_right or ())}
            for lanelet_id in incoming.incoming_lanelets:
                by_direction[lanelet_id] = out
    links: list[tuple[str, int, tuple[float, float], float]] = []  # controlled lane, light, stop xy, heading
    for ll in network.lanelets:
        if str(ll.lanelet_id) not in road.lanes:
            continue
        lane = road.lanes[str(ll.lanelet_id)]
        if ll.stop_line is not None and ll.stop_line.start is not None and ll.stop_line.end is not None:
            stop = 0.5 * (np.asarray(ll.stop_line.start, float)[:2] + np.asarray(ll.stop_line.end, float)[:2])
        else:
            stop = lane.centerline[-1]
        tangent = lane.centerline[-1] - lane.centerline[-2]
        stop_heading = float(wrap_angle(np.arctan2(tangent[1], tangent[0])))
        for light_id in ll.traffic_lights:
            light = lights.get(light_id)
            if light is None:
                continue
            successors = set(ll.successor)
            if ll.lanelet_id in by_direction and light.direction is not None:
                ways = by_direction[ll.lanelet_id]
                allowed = set().union(*(ways[w] for w in _DIRECTIONS.get(light.direction.name, ("left", "straight",
                                                                                                   "right"))))
                if allowed & successors:
                    successors &= allowed
            for succ in sorted(successors):
                if str(succ) in road.lanes:
                    links.append((str(succ), light_id, (float(stop[0]), float(stop[1])), stop_heading))
    out = []
    for j in range(last_step + 1):
        file_step = int(np.floor(j / ratio + 1e-9))
        states: dict[str, SignalState] = {}
        for lane_id, light_id, stop_xy, stop_heading in links:
            light = lights[light_id]
            state = "unknown" if not light.active else _SIGNAL_STATES.get(
                light.get_state_at_time_step(file_step).name, "unknown")
            old = states.get(lane_id)
            if old is None or _RESTRICTIVE.index(state) < _RESTRICTIVE.index(old.state):
                states[lane_id] = SignalState(lane_id, state, stop_xy, stop_heading)
        out.append(tuple(states[k] for k in sorted(states)))
    return tuple(out)
