"""The closed-loop SUMO engine: SUMO (in-process via libsumo) drives the traffic, a planner drives the ego.

``SumoEngine`` loads a ``.net.xml`` (from ``interact.sim.network.build_network``), steps at ``DT`` = 0.1 s
with a fixed seed, adds vehicles and returns every vehicle's box each step. ``closed_loop`` runs one planner
on one scenario and returns a ``RunLog``: each step it builds a ``Scene`` (2 s of agent history), calls
``planner.plan``, tracks the planned trajectory one step with nuPlan's two-stage controller
(``interact.core.control.track``: LQR + kinematic bicycle with actuator lags) and places the ego in SUMO with
``vehicle.moveToXY`` so that SUMO's drivers perceive it and react. The reference ("expert") run is the same
scenario with SUMO's own driver as the ego (``expert_run``); ``closed_loop`` stores it as ``RunLog.expert``.

Frames and units: SUMO's network coordinates are the map frame (the networks keep their coordinates,
``--offset.disable-normalization``); metres, seconds, m/s. Agent boxes are centred, the ego is its rear axle.

SUMO facts relied on (checked against libsumo 1.28):

* ``vehicle.getPosition`` is the centre of the front bumper; ``vehicle.moveToXY`` takes the same point.
* ``vehicle.getAngle`` / the ``angle`` of ``moveToXY`` are navigational degrees: 0 = north (+y), clockwise,
  so heading [rad, CCW from +x] = radians(90 - angle).
* ``moveToXY(..., keepRoute=2)`` (bit 1 set, bit 0 clear): the vehicle is put at exactly (x, y) with its
  lateral offset, mapped to the closest lane of any edge (the route is replaced if that edge is not on it);
  it is assigned to the lane its front-bumper centre lies in, so drivers of that lane treat it as their
  leader from then on. The move takes effect in the next ``simulation.step`` and replaces SUMO's own
  movement of that vehicle for that step; SUMO infers its speed from the displacement.
* ``moveToXY`` on a vehicle that was added but not yet inserted inserts it at that position in the next step;
  until then no other query may be made on that vehicle (``getRoadID`` & co. segfault libsumo 1.28).
* ``moveToXY`` maps only onto lanes that allow the vehicle's class (SUMO issue #5383) and prefers lanes of edges
  on its route over nearer ones; with a lateral offset beyond half the lane's width plus half the vehicle's from
  the lane it maps to, ``keepRoute=2`` takes the vehicle off the network (lane "", no driver sees it). With
  ``--lanechange.duration`` that move segfaults libsumo 1.28 in the next step whenever the vehicle overhangs a
  lane border beside a neighbour lane while its body still reaches back onto the previous lane (found on work-zone
  and lane-drop networks; a vehicle wholly on one lane leaves safely). So ``place_ego`` never moves the ego off
  the network (``EGO_NET_MARGIN``), and the planner's ego has a class that every lane allows (``EGO_CLASS``).
* A vehicle inserted in a step (``depart`` = now) stands at its ``departPos`` (front bumper, lane coordinate)
  with its ``departSpeed`` after that step; it has not moved yet.
* ``--collision.action none`` keeps colliding vehicles in the simulation (the metrics detect collisions from
  the boxes) and ``--time-to-teleport -1`` stops SUMO from teleporting stuck vehicles away.
* libsumo is one global simulation per process: only one ``SumoEngine`` may be open at a time.
* ``vehicle.setStop(id, edge, pos, lane, duration)`` on a vehicle added at that position with speed 0 keeps it
  parked there; SUMO's drivers overtake a stopped vehicle on a two-way road through the opposite lane (the net's
  ``<neigh>`` lanes) when the oncoming traffic leaves a gap.

Static objects and jaywalking pedestrians (``interact.sim.objects``) join the vehicles' boxes with their
``AgentType``; a run with a goal ends when the ego reaches it (``interact.sim.goal``).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumo

from interact.core.control import LQRConfig, track
from interact.core.dynamics import STATE_DIM, StateIndex, center_xy, state_from_ego
from interact.core.geometry import interpolate_polyline, polyline_arclength, wrap_angle
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, SignalState, VehicleParams
from interact.planning.result import Planner
from interact.sim.behaviours import apply_behaviours, behaviour_modes
from interact.sim.goal import Goal
from interact.sim.log import RunLog, Tracks
from interact.sim.objects import Jaywalker, SceneObjects, StaticObject
from interact.sim.sumo_map import road_map_from_net
from interact.sim.traffic_lights import SignalReader

HISTORY_STEPS = 21
"""Agent history in a scene: 2 s at DT, the current step included."""

EGO_ID = "ego"
"""SUMO vehicle id of the ego (traffic must not use it)."""

MOVE_TO_XY_FREE = 2
"""``keepRoute`` of ``moveToXY``: exact position, any edge (see the module docstring)."""

EGO_CLASS = "custom1"
"""SUMO vehicle class of the planner's ego. The networks close lanes to ``network.CAR_CLASS`` only (SUMO's traffic;
the cones of a work zone are scene objects), so SUMO maps the ego onto the lane it really is in, also a closed one;
as a passenger car it would be put on the open neighbour lane with an offset that takes it off the network
(module docstring). The expert run's ego keeps SUMO's class: SUMO's driver must respect the closures."""

EGO_NET_MARGIN = 0.2
"""Smallest overlap [m] of the ego with its SUMO lane that ``place_ego`` keeps (module docstring: leaving the
network can crash SUMO); it absorbs the lane's curvature over one step."""

PLAN_LOG_POSES = 41
"""Poses of each step's planned trajectory kept in ``RunLog.plan_xy``: t = 0 and the 4 s planning horizon."""

SUMO_OPTIONS = (
    "--no-step-log", "true",
    "--no-warnings", "true",
    "--collision.action", "none",
    "--time-to-teleport", "-1",
    # SUMO's default lane change moves a car a whole lane sideways within one step (3.5 m in 0.1 s): every
    # agent's history and the training data would hold teleports. With a duration the lateral move is spread
    # over 3 s (at most ~0.12 m per step, measured on the lane-change and merge suites).
    "--lanechange.duration", "3",
)


# ---------------------------------------------------------------------------------------------- conversions
def sumo_angle_from_heading(heading: np.ndarray | float) -> np.ndarray:
    """SUMO angle [deg, clockwise from north, in [0, 360)] of a heading [rad, CCW from +x]."""
    return np.mod(90.0 - np.degrees(heading), 360.0)


def heading_from_sumo_angle(angle: np.ndarray | float) -> np.ndarray:
    """Heading [rad, CCW from +x, wrapped to [-pi, pi)] of a SUMO angle [deg, clockwise from north]."""
    return wrap_angle(np.radians(90.0 - np.asarray(angle, dtype=float)))


def front_from_rear_axle(x: float, y: float, heading: float, params: VehicleParams) -> tuple[float, float]:
    """Front-bumper centre [m] of a rear-axle pose (the point SUMO positions a vehicle by)."""
    d = params.front_length
    return x + d * math.cos(heading), y + d * math.sin(heading)


def rear_axle_from_front(x: float, y: float, heading: float, params: VehicleParams) -> tuple[float, float]:
    """Rear-axle position [m] of a front-bumper centre; inverse of ``front_from_rear_axle``."""
    d = params.front_length
    return x - d * math.cos(heading), y - d * math.sin(heading)


# ---------------------------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class VehicleTypeSpec:
    """A SUMO vehicle type (Krauss car following, LC2013 lane changing): ``length``, ``width``, ``min_gap`` [m],
    ``max_speed`` [m/s], ``accel`` / ``decel`` [m/s^2], ``sigma`` driver imperfection [0, 1], ``speed_factor``
    (desired speed / speed limit) and its standard deviation ``speed_dev`` (drawn per vehicle from the seed)."""

    id: str = "car"
    length: float = 4.5
    width: float = 1.8
    max_speed: float = 40.0
    accel: float = 2.6
    decel: float = 4.5
    sigma: float = 0.5
    min_gap: float = 2.5
    speed_factor: float = 1.0
    speed_dev: float = 0.1


@dataclass(frozen=True)
class VehicleSpec:
    """One SUMO vehicle: ``route`` edge ids; it departs at ``depart`` [s] on lane index ``depart_lane`` of the
    first edge (0 = rightmost) with its front bumper at ``depart_pos`` [m along the lane] and ``depart_speed``
    [m/s]. SUMO delays the insertion while the spot is unsafe. ``parked``: it stays stopped there for the whole run
    (depart speed 0; a SUMO stop)."""

    id: str
    route: tuple[str, ...]
    depart_lane: int = 0
    depart_pos: float = 0.0
    depart_speed: float = 0.0
    depart: float = 0.0
    vtype: VehicleTypeSpec = field(default_factory=VehicleTypeSpec)
    parked: bool = False


@dataclass(frozen=True)
class EgoStart:
    """The ego's start: rear axle on the centreline of SUMO lane ``lane_id`` at arc length ``position`` [m],
    heading along the lane, ``speed`` [m/s]."""

    lane_id: str
    position: float
    speed: float = 0.0

    def state(self, road: RoadMap) -> EgoState:
        """The start as a rear-axle ``EgoState`` on ``road``."""
        line = road.lanes[self.lane_id].centerline
        (x, y), heading = interpolate_polyline(line, polyline_arclength(line), self.position)
        return EgoState(float(x), float(y), float(heading), float(self.speed))


@dataclass(frozen=True)
class AgentBoxes:
    """All agents at one step (the ego excluded): ``ids`` (A,), ``length`` / ``width`` (A,) [m], box centre
    ``x``, ``y`` [m], ``heading`` [rad, CCW from +x], world-frame velocity ``vx``, ``vy`` [m/s], all (A,), and
    ``types`` (A,) ``AgentType`` codes (int8; None: all vehicles)."""

    ids: tuple[str, ...]
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    types: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.types is None:
            object.__setattr__(self, "types", np.full(len(self.ids), int(AgentType.VEHICLE), np.int8))


# ---------------------------------------------------------------------------------------------- engine
def sumo_binary() -> Path:
    """The ``sumo`` executable of the installed ``eclipse-sumo`` package (libsumo reads the command line only)."""
    return Path(sumo.SUMO_HOME) / "bin" / "sumo"


_LIBSUMO_ARROW_NOTICE = ("Warning! pyarrow is installed with version", " Try to uninstall pyarrow or install")


def import_libsumo():
    """The libsumo module, imported without its pyarrow notice (``SumoEngine`` imports it on first use).

    libsumo's ``__init__`` prints a two-line warning to stdout (which would corrupt ``--json`` output) whenever
    the installed pyarrow's version differs from the Arrow SUMO was built against (1.28: Arrow 23.0, used only
    for SUMO's Parquet outputs). The wheel bundles its own renamed libarrow, which pyarrow does not share, and no
    SUMO Parquet output is used here, so the notice does not apply. Its only switch, ``LIBSUMO_AS_TRACI=quiet``,
    also turns the ``traci`` package into a half-imported alias of libsumo; so the import's stdout is captured
    instead and everything but that notice is printed again.
    """
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import libsumo
    other = [line for line in printed.getvalue().splitlines() if not line.startswith(_LIBSUMO_ARROW_NOTICE)]
    if other:
        print("\n".join(other))
    return libsumo


class SumoEngine:
    """One SUMO simulation of ``net_path`` at ``DT`` with ``seed``; a context manager (``with SumoEngine(...)``).

    ``add_vehicle`` / ``add_ego`` queue vehicles, ``place_ego`` moves the ego, ``step`` advances SUMO by DT and
    returns the boxes of all other vehicles. ``step_index`` counts completed steps. Only one engine may be open
    per process (libsumo is global); opening a second raises ``RuntimeError``.
    """

    _open = False

    def __init__(self, net_path: str | os.PathLike, seed: int = 0, options: Sequence[str] = ()):
        self.net_path = Path(net_path)
        self.seed = int(seed)
        self.options = tuple(options)
        self.step_index = 0
        self._types: set[str] = set()
        self._dims: dict[str, tuple[float, float]] = {}
        self._objects = SceneObjects()

    def __enter__(self) -> SumoEngine:
        if SumoEngine._open:
            raise RuntimeError("a SumoEngine is already open in this process (libsumo is one global simulation)")
        libsumo = import_libsumo()
        self._sumo = libsumo
        libsumo.start([str(sumo_binary()), "-n", str(self.net_path), "--step-length", repr(DT), "--seed",
                       str(self.seed), *SUMO_OPTIONS, *self.options])
        SumoEngine._open = True
        return self

    def __exit__(self, *exc) -> None:
        self._sumo.close()
        SumoEngine._open = False

    def _ensure_type(self, spec: VehicleTypeSpec) -> None:
        if spec.id in self._types:
            return
        vt = self._sumo.vehicletype
        vt.copy("DEFAULT_VEHTYPE", spec.id)
        vt.setLength(spec.id, spec.length)
        vt.setWidth(spec.id, spec.width)
        vt.setMaxSpeed(spec.id, spec.max_speed)
        vt.setAccel(spec.id, spec.accel)
        vt.setDecel(spec.id, spec.decel)
        vt.setImperfection(spec.id, spec.sigma)
        vt.setMinGap(spec.id, spec.min_gap)
        vt.setSpeedFactor(spec.id, spec.speed_factor)
        vt.setSpeedDeviation(spec.id, spec.speed_dev)
        self._types.add(spec.id)

    def add_vehicle(self, spec: VehicleSpec) -> None:
        """Queue a SUMO-driven vehicle (inserted by SUMO at ``spec.depart`` or as soon as its spot is safe)."""
        self._ensure_type(spec.vtype)
        route_id = f"route_{spec.id}"
        self._sumo.route.add(route_id, list(spec.route))
        self._sumo.vehicle.add(spec.id, route_id, typeID=spec.vtype.id, depart=repr(float(spec.depart)),
                               departLane=str(spec.depart_lane), departPos=repr(float(spec.depart_pos)),
                               departSpeed=repr(float(spec.depart_speed)))
        self._dims[spec.id] = (spec.vtype.length, spec.vtype.width)
        if spec.parked:
            self._sumo.vehicle.setStop(spec.id, spec.route[0], float(spec.depart_pos), spec.depart_lane, 1e6)

    def add_objects(self, objects: SceneObjects) -> None:
        """Add static objects and jaywalkers (``objects.update`` moves the jaywalkers each step); their boxes
        follow the vehicles' in ``boxes``."""
        objects.add(self._sumo)
        self._objects = objects

    def add_ego(self, route: Sequence[str], state: np.ndarray, params: VehicleParams, max_speed: float = 40.0,
                external: bool = True) -> None:
        """Add the ego (id ``EGO_ID``, route = edge ids) at rear-axle ``state`` (7,): it is inserted there in the
        next step. ``external``: it will be moved by ``place_ego`` every step (its own driver never acts);
        otherwise SUMO drives it from there (the expert run)."""
        vtype = VehicleTypeSpec("ego_type", length=params.length, width=params.width, max_speed=max_speed)
        self._ensure_type(vtype)
        self._sumo.route.add("route_ego", list(route))
        self._sumo.vehicle.add(EGO_ID, "route_ego", typeID=vtype.id, depart="now",
                               departSpeed=repr(float(state[StateIndex.SPEED])))
        if external:
            self._sumo.vehicletype.setVehicleClass(vtype.id, EGO_CLASS)
            # No own lane changes: between moves SUMO must not re-plan the ego's lane.
            self._sumo.vehicle.setLaneChangeMode(EGO_ID, 0)
        self.place_ego(state, params)

    def place_ego(self, state: np.ndarray, params: VehicleParams) -> None:
        """Put the ego at rear-axle ``state`` (7,) in the next step (``moveToXY`` with ``MOVE_TO_XY_FREE``); where
        that would take it off SUMO's network, as far out as its lane keeps it (``_on_net``)."""
        heading = float(state[StateIndex.HEADING])
        x, y = front_from_rear_axle(float(state[StateIndex.X]), float(state[StateIndex.Y]), heading, params)
        x, y = self._on_net(x, y, params.width)
        self._sumo.vehicle.moveToXY(EGO_ID, "", -1, x, y, float(sumo_angle_from_heading(heading)), MOVE_TO_XY_FREE)

    def _on_net(self, x: float, y: float, width: float) -> tuple[float, float]:
        """Front bumper (x, y) [m], moved sideways towards the ego's current SUMO lane where its lateral offset from
        that lane would leave the ego (``width`` [m]) less than ``EGO_NET_MARGIN`` of overlap with it: SUMO keeps
        the ego on the net (module docstring), beside the road where the planner drives off it. The offset is
        extrapolated along the lane's direction at the ego; unchanged while the ego is on no lane (not inserted)."""
        veh = self._sumo.vehicle
        if EGO_ID not in veh.getIDList():
            return x, y
        lane = veh.getLaneID(EGO_ID)
        if not lane:
            return x, y
        qx, qy = veh.getPosition(EGO_ID)
        heading = math.radians(90.0 - self._sumo.lane.getAngle(lane, veh.getLanePosition(EGO_ID)))
        nx, ny = -math.sin(heading), math.cos(heading)  # left normal: SUMO's lateral offset is positive to the left
        lateral = veh.getLateralLanePosition(EGO_ID) + (x - qx) * nx + (y - qy) * ny
        limit = 0.5 * (self._sumo.lane.getWidth(lane) + width) - EGO_NET_MARGIN
        excess = lateral - float(np.clip(lateral, -limit, limit))
        return x - excess * nx, y - excess * ny

    def step(self) -> AgentBoxes:
        """Advance SUMO by DT; the boxes of all vehicles but the ego after the step."""
        self._sumo.simulation.step()
        self.step_index += 1
        return self.boxes()

    def has_ego(self) -> bool:
        """Whether the ego is in the simulation (it leaves when it passes the end of its last edge)."""
        return EGO_ID in self._sumo.vehicle.getIDList()

    def ego_state(self, params: VehicleParams, previous: np.ndarray | None = None) -> np.ndarray:
        """The ego's rear-axle state (7,) as SUMO has it (expert run): steering angle 0, yaw rate from the
        heading change since ``previous`` (7,) (0 without)."""
        veh = self._sumo.vehicle
        heading = float(heading_from_sumo_angle(veh.getAngle(EGO_ID)))
        fx, fy = veh.getPosition(EGO_ID)
        x, y = rear_axle_from_front(fx, fy, heading, params)
        yaw_rate = 0.0 if previous is None else float(wrap_angle(heading - previous[StateIndex.HEADING])) / DT
        return np.array([x, y, heading, veh.getSpeed(EGO_ID), veh.getAcceleration(EGO_ID), 0.0, yaw_rate])

    def boxes(self) -> AgentBoxes:
        """The current boxes of all vehicles but the ego (module docstring: front bumper -> centre, angle ->
        heading)."""
        veh = self._sumo.vehicle
        ids = tuple(v for v in veh.getIDList() if v != EGO_ID)
        n = len(ids)
        fx, fy, angle, speed = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        for i, v in enumerate(ids):
            fx[i], fy[i] = veh.getPosition(v)
            angle[i] = veh.getAngle(v)
            speed[i] = veh.getSpeed(v)
        dims = np.array([self._dims[v] for v in ids]).reshape(n, 2)
        heading = heading_from_sumo_angle(angle)
        c, s = np.cos(heading), np.sin(heading)
        half = 0.5 * dims[:, 0]
        extra = self._objects.boxes()
        return AgentBoxes(ids + extra["ids"], *(np.concatenate([a, extra[k]]) for k, a in (
            ("length", dims[:, 0]), ("width", dims[:, 1]), ("x", fx - half * c), ("y", fy - half * s),
            ("heading", heading), ("vx", speed * c), ("vy", speed * s),
            ("types", np.full(n, int(AgentType.VEHICLE), np.int8)))))

    @property
    def traci(self):
        """The running libsumo module (TraCI API), for per-step hooks such as ``interact.sim.behaviours``."""
        return self._sumo

    def vehicle_speed(self, vehicle_id: str) -> float:
        """SUMO's speed of one vehicle [m/s]."""
        return float(self._sumo.vehicle.getSpeed(vehicle_id))


# ---------------------------------------------------------------------------------------------- history
class AgentHistory:
    """Ring buffer of the last ``steps`` agent snapshots, giving each step's ``Agents`` (A, steps).

    Rows are agents in order of first appearance; a column is valid where that agent existed at that step
    (invalid entries hold zeros, so a scene stays finite). Mutable: ``push`` once per step.
    """

    _SERIES = 5  # x, y, heading, vx, vy
    # Step stamp of a slot never written. Not -1: in the first 2 s the window's columns reach back to steps < 0,
    # and a -1 stamp would mark the step -1 column valid (with zeros) for every agent.
    _NEVER = np.iinfo(np.int64).min

    def __init__(self, steps: int = HISTORY_STEPS):
        self.steps = steps
        self._row: dict[str, int] = {}
        self._data = np.zeros((0, steps, self._SERIES))
        self._time = np.full((0, steps), self._NEVER, dtype=np.int64)
        self._dims = np.zeros((0, 2))
        self._kinds = np.zeros(0, np.int8)
        self._t = -1
        self._current: np.ndarray = np.zeros(0, dtype=np.int64)
        self._current_ids: tuple[str, ...] = ()

    def push(self, boxes: AgentBoxes) -> None:
        """Record the snapshot of the next step."""
        self._t += 1
        new = [v for v in boxes.ids if v not in self._row]
        if new:
            for v in new:
                self._row[v] = len(self._row)
            grow = len(new)
            self._data = np.concatenate([self._data, np.zeros((grow, self.steps, self._SERIES))])
            self._time = np.concatenate([self._time, np.full((grow, self.steps), self._NEVER, dtype=np.int64)])
            self._dims = np.concatenate([self._dims, np.zeros((grow, 2))])
            self._kinds = np.concatenate([self._kinds, np.zeros(grow, np.int8)])
        rows = np.array([self._row[v] for v in boxes.ids], dtype=np.int64)
        slot = self._t % self.steps
        self._data[rows, slot] = np.stack([boxes.x, boxes.y, boxes.heading, boxes.vx, boxes.vy], axis=-1)
        self._time[rows, slot] = self._t
        self._dims[rows] = np.stack([boxes.length, boxes.width], axis=-1)
        self._kinds[rows] = boxes.types
        self._current, self._current_ids = rows, boxes.ids

    def agents(self) -> Agents:
        """The agents present at the latest step with their history, oldest column first."""
        times = np.arange(self._t - self.steps + 1, self._t + 1)
        order = times % self.steps
        rows = self._current
        data = self._data[rows][:, order]
        valid = self._time[rows][:, order] == times
        data = np.where(valid[..., None], data, 0.0)
        return Agents(self._current_ids, self._kinds[rows].copy(),
                      self._dims[rows, 0].copy(), self._dims[rows, 1].copy(), data[..., 0], data[..., 1],
                      data[..., 2], data[..., 3], data[..., 4], valid)


class _TrackRecorder:
    """Collects every step's ``AgentBoxes`` and turns them into ``Tracks`` (ids in order of first appearance)."""

    def __init__(self) -> None:
        self._frames: list[AgentBoxes] = []

    def push(self, boxes: AgentBoxes) -> None:
        self._frames.append(boxes)

    def tracks(self) -> Tracks:
        column: dict[str, int] = {}
        for frame in self._frames:
            for v in frame.ids:
                column.setdefault(v, len(column))
        steps, num = len(self._frames), len(column)
        series = {k: np.full((steps, num), np.nan) for k in ("x", "y", "heading", "vx", "vy")}
        valid = np.zeros((steps, num), dtype=bool)
        length, width, types = np.zeros(num), np.zeros(num), np.zeros(num, np.int8)
        for t, frame in enumerate(self._frames):
            cols = np.array([column[v] for v in frame.ids], dtype=np.int64)
            for k, arr in series.items():
                arr[t, cols] = getattr(frame, k)
            valid[t, cols] = True
            length[cols], width[cols], types[cols] = frame.length, frame.width, frame.types
        return Tracks(tuple(column), types, length, width, valid=valid,
                      **series)


# ---------------------------------------------------------------------------------------------- runs
def route_edges(lane_ids: Sequence[str], start_lane: str) -> tuple[str, ...]:
    """SUMO edge ids of a lane route (lane ``E_i`` is on edge ``E``; internal ``:...`` lanes are skipped), starting
    with the start lane's edge."""
    edges: list[str] = []
    for lane_id in (start_lane, *lane_ids):
        if lane_id.startswith(":"):
            continue
        edge = lane_id.rsplit("_", 1)[0]
        if not edges or edges[-1] != edge:
            edges.append(edge)
    return tuple(edges)


@dataclass(frozen=True)
class ScenarioRun:
    """What a run needs besides the planner: the net, the SUMO traffic, the ego's start, its route (SUMO lane
    ids, a successor chain in the net's ``RoadMap``) and optional goal [m] (with ``end_at_goal`` the run ends when the
    ego reaches it; training-data generation keeps the full duration),
    the number of DT steps, the seed, the ego vehicle, SUMO options, and the scripted ``statics`` and
    ``pedestrians`` (``interact.sim.objects``)."""

    net_path: Path
    traffic: tuple[VehicleSpec, ...]
    ego_start: EgoStart
    route_lanes: tuple[str, ...]
    steps: int
    seed: int = 0
    goal_xy: tuple[float, float] | None = None
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    scenario_id: str = ""
    sumo_options: tuple[str, ...] = ()
    statics: tuple[StaticObject, ...] = ()
    pedestrians: tuple[Jaywalker, ...] = ()
    end_at_goal: bool = True

    def goal(self, road: RoadMap) -> Goal | None:
        """The goal on the route (``interact.sim.goal``), None without ``goal_xy``."""
        return None if self.goal_xy is None else Goal.on_route(road, self.route_lanes, self.goal_xy)


def _expert_drive(run: ScenarioRun, road: RoadMap, driver: EgoDriver | None = None) -> tuple[np.ndarray, Tracks]:
    """``expert_run``'s ego states (M+1, 7) and the agent tracks of the same M+1 steps; ``driver`` changes SUMO's
    parameters of the ego's driver (default: SUMO's defaults)."""
    start = state_from_ego(run.ego_start.state(road))
    modes = behaviour_modes(run.traffic)
    recorder = _TrackRecorder()
    objects, goal = SceneObjects(run.statics, run.pedestrians), run.goal(road)
    with SumoEngine(run.net_path, run.seed, run.sumo_options) as engine:
        for spec in run.traffic:
            engine.add_vehicle(spec)
        engine.add_objects(objects)
        engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id), start, run.vehicle, external=False)
        if driver is not None:
            driver.apply(engine.traci, EGO_ID)
        boxes = engine.step()
        recorder.push(boxes)
        states = [engine.ego_state(run.vehicle)]
        for t in range(run.steps):
            # The same behaviour modes as in closed loop: cautious agents yield to SUMO's ego too.
            apply_behaviours(engine.traci, states[-1], run.vehicle, boxes, modes, DT)
            objects.update(engine.traci, center_xy(states[-1], run.vehicle), t)
            boxes = engine.step()
            if not engine.has_ego():
                break
            recorder.push(boxes)
            states.append(engine.ego_state(run.vehicle, states[-1]))
            if run.end_at_goal and goal is not None and goal.reached(states[-1], run.vehicle):
                break
    return np.array(states), recorder.tracks()


def goal_metadata(goal: Goal | None, ego: np.ndarray, expert: np.ndarray, vehicle: VehicleParams) -> dict:
    """``RunLog.metadata`` entries ``goal_reached_step`` / ``expert_goal_reached_step``: the first step at which the
    ego (N+1, 7) / the expert (M+1, 7) states reach the goal, None if never (or without a goal)."""
    if goal is None:
        return {"goal_reached_step": None, "expert_goal_reached_step": None}
    return {"goal_reached_step": goal.first_reached(ego, vehicle),
            "expert_goal_reached_step": goal.first_reached(expert, vehicle)}


def expert_run(run: ScenarioRun, road: RoadMap) -> np.ndarray:
    """The reference ego states (M+1, 7), M <= ``run.steps``: SUMO's own driver drives the ego from its start
    along the route's edges through the same traffic (it stops early if the ego leaves the network)."""
    return _expert_drive(run, road)[0]


@dataclass(frozen=True)
class EgoDriver:
    """SUMO driver parameters of a SUMO-driven ego (``expert_log``; the training-data generator varies them):
    ``speed_factor`` (desired speed / limit), ``imperfection`` (Krauss sigma), LC2013's ``lc_speed_gain`` and
    ``lc_assertive``. The defaults are SUMO's."""

    speed_factor: float = 1.0
    imperfection: float = 0.5
    lc_speed_gain: float = 1.0
    lc_assertive: float = 1.0

    def apply(self, traci, vehicle_id: str) -> None:
        traci.vehicle.setSpeedFactor(vehicle_id, self.speed_factor)
        traci.vehicle.setImperfection(vehicle_id, self.imperfection)
        traci.vehicle.setParameter(vehicle_id, "laneChangeModel.lcSpeedGain", repr(self.lc_speed_gain))
        traci.vehicle.setParameter(vehicle_id, "laneChangeModel.lcAssertive", repr(self.lc_assertive))


def expert_log(run: ScenarioRun, driver: EgoDriver | None = None) -> RunLog:
    """The expert run (``expert_run``) as a ``RunLog`` of its own, with the agent tracks of that run: the benchmark
    planner ``idm`` (SUMO's own driver as the ego; its expert is itself, so its progress ratio is 1). ``driver``:
    other SUMO parameters for the ego's driver (training data)."""
    road = road_map_from_net(run.net_path)
    route = Route(run.route_lanes, None if run.goal_xy is None else np.asarray(run.goal_xy, dtype=float))
    states, tracks = _expert_drive(run, road, driver)
    metadata = {"expert": "sumo_driver", "planner": "idm", "fallbacks": 0,
                **goal_metadata(run.goal(road), states, states, run.vehicle)}
    return RunLog(road, route, states, tracks, states, run.vehicle, run.scenario_id, run.seed, metadata)


class PlannerDriver:
    """The planner's side of one closed-loop run, shared by ``closed_loop`` (SUMO drives the agents) and
    ``interact.sim.replay`` (recorded agents replay): each step builds the ``Scene`` (map, ego, agents, route),
    calls ``planner.plan`` and tracks the plan one DT with nuPlan's two-stage controller (``control.track``: LQR +
    kinematic bicycle with actuator lags). It keeps what the ``RunLog`` reports: the fallback and emergency-brake
    counts, each step's planned path and the simulation overhead. Mutable: one per run; ``lqr`` defaults to
    ``LQRConfig()``. A planner that keeps state across cycles (``reset()``, INTERACT's plan consistency) is reset
    here, so one planner object can drive several runs."""

    def __init__(self, planner: Planner, road: RoadMap, route: Route, vehicle: VehicleParams,
                 lqr: LQRConfig | None = None):
        self.planner, self.road, self.route, self.vehicle = planner, road, route, vehicle
        self.lqr = LQRConfig() if lqr is None else lqr
        if callable(getattr(planner, "reset", None)):
            planner.reset()
        self.fallbacks = 0
        self.emergency_brakes = 0
        self._plans: list[np.ndarray] = []
        self._overhead_s: list[float] = []
        self._planning_s = 0.0

    def step(self, state: np.ndarray, agents: Agents, timestep: int,
             signals: tuple[SignalState, ...] = ()) -> np.ndarray:
        """Plan on the scene with the ego at rear-axle ``state`` (7,), ``agents`` (their history), ``timestep`` and
        the traffic ``signals`` of that step (none: a recording without signals); return the ego's state (7,) one
        DT later."""
        scene = Scene(self.road, EgoState(*(float(v) for v in state)), agents, self.route, self.vehicle,
                      timestep=timestep, signals=signals)
        t0 = time.perf_counter()
        result = self.planner.plan(scene)
        self._planning_s = time.perf_counter() - t0
        self.fallbacks += bool(result.fell_back)
        self.emergency_brakes += bool(result.extras.get("emergency_brake", False))
        self._plans.append(result.trajectory.poses[:PLAN_LOG_POSES, :2].astype(np.float32))
        _, states = track(state, result.trajectory.poses[None], self.vehicle, self.lqr, num_steps=1, lags=True)
        return states[0, 1].copy()

    def lap(self, started: float) -> None:
        """End the step begun at ``started`` (``time.perf_counter()``): its time less the planner's is simulation
        overhead (agent update + scene building + tracking)."""
        self._overhead_s.append(time.perf_counter() - started - self._planning_s)

    def plan_xy(self, num_steps: int) -> np.ndarray:
        """``RunLog.plan_xy`` (num_steps, ``PLAN_LOG_POSES``, 2): each step's planned rear-axle path; NaN where a
        step has no plan (the last)."""
        plan_xy = np.full((num_steps, PLAN_LOG_POSES, 2), np.nan, dtype=np.float32)
        for t, plan in enumerate(self._plans[:num_steps]):
            plan_xy[t, : len(plan)] = plan
        return plan_xy

    def metadata(self, expert: str, mode: str) -> dict:
        """``RunLog.metadata``: the kind of ``expert``, the agents' ``mode`` (reactive / nonreactive), the planner's
        name, the fallback and emergency-brake counts and the overhead [ms] p50 / p95 / max."""
        ms = 1e3 * np.array(self._overhead_s) if self._overhead_s else np.zeros(1)
        return {
            "expert": expert,
            "mode": mode,
            "planner": getattr(self.planner, "name", type(self.planner).__name__),
            "fallbacks": self.fallbacks,
            "emergency_brakes": self.emergency_brakes,
            "overhead_ms": {"p50": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())},
        }


def closed_loop(run: ScenarioRun, planner: Planner, lqr: LQRConfig | None = None, expert: bool = True) -> RunLog:
    """Run ``planner`` in closed loop on ``run`` (reactive: SUMO's drivers react to the ego) -> ``RunLog``.

    Step 0 is the state after SUMO's insertion step. Each of the ``run.steps`` steps: scene (map, ego,
    ``HISTORY_STEPS`` of agent history, route, signals) -> ``planner.plan`` -> one step of ``control.track`` with
    actuator lags on the planned poses -> ``place_ego`` -> SUMO step. The run ends early when the ego reaches its
    goal (``metadata['goal_reached_step']``; the expert run ends there too) or leaves the network. ``expert``:
    ``RunLog.expert`` is ``expert_run`` (else the ego's own states, for tests that do
    not need the progress ratio; ``metadata['expert']`` says which). ``lqr`` defaults to ``LQRConfig()``.
    ``metadata['overhead_ms']`` holds the per-step simulation overhead (SUMO step + scene building + tracking,
    planner excluded): p50 / p95 / max. ``RunLog.plan_xy`` holds each step's planned rear-axle path (its first
    ``PLAN_LOG_POSES`` poses), for videos.
    """
    road = road_map_from_net(run.net_path)
    route = Route(run.route_lanes, None if run.goal_xy is None else np.asarray(run.goal_xy, dtype=float))
    state = state_from_ego(run.ego_start.state(road))
    driver = PlannerDriver(planner, road, route, run.vehicle, lqr)
    modes = behaviour_modes(run.traffic)  # agent id -> assertive / cautious, carried by the vehicle-type ids
    history, recorder = AgentHistory(), _TrackRecorder()
    ego_states = [state]
    objects, goal = SceneObjects(run.statics, run.pedestrians), run.goal(road)
    with SumoEngine(run.net_path, run.seed, run.sumo_options) as engine:
        for spec in run.traffic:
            engine.add_vehicle(spec)
        engine.add_objects(objects)
        engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id), state, run.vehicle)
        signals = SignalReader(engine.traci, road)
        boxes = engine.step()
        for t in range(run.steps):
            t0 = time.perf_counter()
            history.push(boxes)
            recorder.push(boxes)
            state = driver.step(state, history.agents(), t, signals.read())
            engine.place_ego(state, run.vehicle)
            # Cautious agents yield to the ego's swept path before SUMO moves them (interPlan's behaviours).
            apply_behaviours(engine.traci, state, run.vehicle, boxes, modes, DT)
            objects.update(engine.traci, center_xy(ego_states[-1], run.vehicle), t)  # the ego at step t, as SUMO has it
            boxes = engine.step()
            driver.lap(t0)
            ego_states.append(state)
            if not engine.has_ego() or (run.end_at_goal and goal is not None and goal.reached(state, run.vehicle)):
                break
        history.push(boxes)
        recorder.push(boxes)
    ego_log = np.array(ego_states).reshape(-1, STATE_DIM)
    reference = expert_run(run, road) if expert else ego_log
    metadata = {**driver.metadata("sumo_driver" if expert else "ego_states", mode="reactive"),
                **goal_metadata(goal, ego_log, reference, run.vehicle)}
    return RunLog(road, route, ego_log, recorder.tracks(), reference, run.vehicle, run.scenario_id, run.seed,
                  metadata, plan_xy=driver.plan_xy(len(ego_log)))
