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
* ``moveToXY`` on a vehicle that was added but not yet inserted inserts it at that position in the next step.
* A vehicle inserted in a step (``depart`` = now) stands at its ``departPos`` (front bumper, lane coordinate)
  with its ``departSpeed`` after that step; it has not moved yet.
* ``--collision.action none`` keeps colliding vehicles in the simulation (the metrics detect collisions from
  the boxes) and ``--time-to-teleport -1`` stops SUMO from teleporting stuck vehicles away.
* libsumo is one global simulation per process: only one ``SumoEngine`` may be open at a time.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumo

from interact.core.control import LQRConfig, track
from interact.core.dynamics import STATE_DIM, StateIndex, state_from_ego
from interact.core.geometry import interpolate_polyline, polyline_arclength, wrap_angle
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, VehicleParams
from interact.planning.result import Planner
from interact.sim.behaviours import apply_behaviours, behaviour_modes
from interact.sim.log import RunLog, Tracks
from interact.sim.sumo_map import road_map_from_net

HISTORY_STEPS = 21
"""Agent history in a scene: 2 s at DT, the current step included."""

EGO_ID = "ego"
"""SUMO vehicle id of the ego (traffic must not use it)."""

MOVE_TO_XY_FREE = 2
"""``keepRoute`` of ``moveToXY``: exact position, any edge (see the module docstring)."""

SUMO_OPTIONS = (
    "--no-step-log", "true",
    "--no-warnings", "true",
    "--collision.action", "none",
    "--time-to-teleport", "-1",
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
    [m/s]. SUMO delays the insertion while the spot is unsafe."""

    id: str
    route: tuple[str, ...]
    depart_lane: int = 0
    depart_pos: float = 0.0
    depart_speed: float = 0.0
    depart: float = 0.0
    vtype: VehicleTypeSpec = field(default_factory=VehicleTypeSpec)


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
    """All SUMO vehicles at one step (the ego excluded): ``ids`` (A,), ``length`` / ``width`` (A,) [m], box centre
    ``x``, ``y`` [m], ``heading`` [rad, CCW from +x], world-frame velocity ``vx``, ``vy`` [m/s], all (A,)."""

    ids: tuple[str, ...]
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray


# ---------------------------------------------------------------------------------------------- engine
def sumo_binary() -> Path:
    """The ``sumo`` executable of the installed ``eclipse-sumo`` package (libsumo reads the command line only)."""
    return Path(sumo.SUMO_HOME) / "bin" / "sumo"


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

    def __enter__(self) -> SumoEngine:
        if SumoEngine._open:
            raise RuntimeError("a SumoEngine is already open in this process (libsumo is one global simulation)")
        import libsumo  # imported here: libsumo prints a pyarrow-version warning on import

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
            # No own lane changes: between moves SUMO must not re-plan the ego's lane.
            self._sumo.vehicle.setLaneChangeMode(EGO_ID, 0)
        self.place_ego(state, params)

    def place_ego(self, state: np.ndarray, params: VehicleParams) -> None:
        """Put the ego at rear-axle ``state`` (7,) in the next step (``moveToXY`` with ``MOVE_TO_XY_FREE``)."""
        heading = float(state[StateIndex.HEADING])
        x, y = front_from_rear_axle(float(state[StateIndex.X]), float(state[StateIndex.Y]), heading, params)
        self._sumo.vehicle.moveToXY(EGO_ID, "", -1, x, y, float(sumo_angle_from_heading(heading)), MOVE_TO_XY_FREE)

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
        return AgentBoxes(ids, dims[:, 0].copy(), dims[:, 1].copy(), fx - half * c, fy - half * s, heading,
                          speed * c, speed * s)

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

    def __init__(self, steps: int = HISTORY_STEPS):
        self.steps = steps
        self._row: dict[str, int] = {}
        self._data = np.zeros((0, steps, self._SERIES))
        self._time = np.full((0, steps), -1, dtype=np.int64)
        self._dims = np.zeros((0, 2))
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
            self._time = np.concatenate([self._time, np.full((grow, self.steps), -1, dtype=np.int64)])
            self._dims = np.concatenate([self._dims, np.zeros((grow, 2))])
        rows = np.array([self._row[v] for v in boxes.ids], dtype=np.int64)
        slot = self._t % self.steps
        self._data[rows, slot] = np.stack([boxes.x, boxes.y, boxes.heading, boxes.vx, boxes.vy], axis=-1)
        self._time[rows, slot] = self._t
        self._dims[rows] = np.stack([boxes.length, boxes.width], axis=-1)
        self._current, self._current_ids = rows, boxes.ids

    def agents(self) -> Agents:
        """The agents present at the latest step with their history, oldest column first."""
        times = np.arange(self._t - self.steps + 1, self._t + 1)
        order = times % self.steps
        rows = self._current
        data = self._data[rows][:, order]
        valid = self._time[rows][:, order] == times
        data = np.where(valid[..., None], data, 0.0)
        return Agents(self._current_ids, np.full(len(rows), int(AgentType.VEHICLE), np.int8),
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
        length, width = np.zeros(num), np.zeros(num)
        for t, frame in enumerate(self._frames):
            cols = np.array([column[v] for v in frame.ids], dtype=np.int64)
            for k, arr in series.items():
                arr[t, cols] = getattr(frame, k)
            valid[t, cols] = True
            length[cols], width[cols] = frame.length, frame.width
        return Tracks(tuple(column), np.full(num, int(AgentType.VEHICLE), np.int8), length, width, valid=valid,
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
    ids, a successor chain in the net's ``RoadMap``) and optional goal [m], the number of DT steps, the seed,
    the ego vehicle and SUMO options."""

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


def expert_run(run: ScenarioRun, road: RoadMap) -> np.ndarray:
    """The reference ego states (M+1, 7), M <= ``run.steps``: SUMO's own driver drives the ego from its start
    along the route's edges through the same traffic (it stops early if the ego leaves the network)."""
    start = state_from_ego(run.ego_start.state(road))
    modes = behaviour_modes(run.traffic)
    with SumoEngine(run.net_path, run.seed, run.sumo_options) as engine:
        for spec in run.traffic:
            engine.add_vehicle(spec)
        engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id), start, run.vehicle, external=False)
        boxes = engine.step()
        states = [engine.ego_state(run.vehicle)]
        for _ in range(run.steps):
            # The same behaviour modes as in closed loop: cautious agents yield to SUMO's ego too.
            apply_behaviours(engine.traci, states[-1], run.vehicle, boxes, modes, DT)
            boxes = engine.step()
            if not engine.has_ego():
                break
            states.append(engine.ego_state(run.vehicle, states[-1]))
    return np.array(states)


def closed_loop(run: ScenarioRun, planner: Planner, lqr: LQRConfig | None = None, expert: bool = True) -> RunLog:
    """Run ``planner`` in closed loop on ``run`` (reactive: SUMO's drivers react to the ego) -> ``RunLog``.

    Step 0 is the state after SUMO's insertion step. Each of the ``run.steps`` steps: scene (map, ego,
    ``HISTORY_STEPS`` of agent history, route) -> ``planner.plan`` -> one step of ``control.track`` with
    actuator lags on the planned poses -> ``place_ego`` -> SUMO step. The run ends early when the ego leaves
    the network. ``expert``: ``RunLog.expert`` is ``expert_run`` (else the ego's own states, for tests that do
    not need the progress ratio; ``metadata['expert']`` says which). ``lqr`` defaults to ``LQRConfig()``.
    ``metadata['overhead_ms']`` holds the per-step simulation overhead (SUMO step + scene building + tracking,
    planner excluded): p50 / p95 / max.
    """
    lqr = LQRConfig() if lqr is None else lqr
    road = road_map_from_net(run.net_path)
    route = Route(run.route_lanes, None if run.goal_xy is None else np.asarray(run.goal_xy, dtype=float))
    state = state_from_ego(run.ego_start.state(road))
    modes = behaviour_modes(run.traffic)  # agent id -> assertive / cautious, carried by the vehicle-type ids
    history, recorder = AgentHistory(), _TrackRecorder()
    ego_states, overhead, fell_back = [state], [], 0
    with SumoEngine(run.net_path, run.seed, run.sumo_options) as engine:
        for spec in run.traffic:
            engine.add_vehicle(spec)
        engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id), state, run.vehicle)
        boxes = engine.step()
        for t in range(run.steps):
            t0 = time.perf_counter()
            history.push(boxes)
            recorder.push(boxes)
            ego = EgoState(*(float(v) for v in state))
            scene = Scene(road, ego, history.agents(), route, run.vehicle, timestep=t)
            t1 = time.perf_counter()
            result = planner.plan(scene)
            t2 = time.perf_counter()
            fell_back += bool(result.fell_back)
            _, states = track(state, result.trajectory.poses[None], run.vehicle, lqr, num_steps=1, lags=True)
            state = states[0, 1].copy()
            engine.place_ego(state, run.vehicle)
            # Cautious agents yield to the ego's swept path before SUMO moves them (interPlan's behaviours).
            apply_behaviours(engine.traci, state, run.vehicle, boxes, modes, DT)
            boxes = engine.step()
            overhead.append((t1 - t0) + (time.perf_counter() - t2))
            ego_states.append(state)
            if not engine.has_ego():
                break
        history.push(boxes)
        recorder.push(boxes)
    ego_log = np.array(ego_states).reshape(-1, STATE_DIM)
    ms = 1e3 * np.array(overhead) if overhead else np.zeros(1)
    metadata = {
        "expert": "sumo_driver" if expert else "ego_states",
        "planner": getattr(planner, "name", type(planner).__name__),
        "fallbacks": fell_back,
        "overhead_ms": {"p50": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())},
    }
    return RunLog(road, route, ego_log, recorder.tracks(), expert_run(run, road) if expert else ego_log,
                  run.vehicle, run.scenario_id, run.seed, metadata)
