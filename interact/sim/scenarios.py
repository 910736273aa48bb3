"""Declarative, versioned scenario suites of the SUMO benchmark, after interPlan (REFERENCE §4).

A ``ScenarioSpec`` says everything a scenario is: its type, traffic density, agent behaviour, goal, seed,
duration, road network (``interact.sim.network``), the ego's start and the lanes traffic is spawned on.
``make_run`` turns it into an ``interact.sim.engine.ScenarioRun``: it builds the net with netconvert, spawns the
traffic and resolves the behaviour per agent, deterministically from the seed.

Scenario ids follow interPlan's token grammar (REFERENCE §4.2) behind the type name:
``<type>-d{l,m,h}-o{a,c,m}-g<lanes>-s<seed>[-t<seconds>]``, e.g. ``lane-change-dh-oc-g2-s7``: density
low / medium / high, behaviour assertive / cautious / mixed, the goal lane ``<lanes>`` lanes to the left of the
ego's, the seed, and the duration only where it differs from the type's default. ``parse_scenario_id`` and
``scenario_spec`` invert ``scenario_id``.

Spawning (interPlan ``agents_modifier``, REFERENCE §4.4): along each spawn lane the bumper gaps (rear bumper of
the leader to front bumper of the follower) are drawn from ``randrange(10, D)`` m with D = 100 / 50 / 33 for
low / medium / high density; the ego is one member of its lane's platoon. Speeds follow interPlan's safe-gap
rule (reaction time ~ N(0.25, 0.05) s >= 0.1 s, braking 2 m/s^2) plus N(0, 1) m/s noise, capped at the lane's
speed limit and at ``INSERTION_MARGIN`` times SUMO's Krauss safe speed behind the leader, so that SUMO inserts
every vehicle in the first step with its drawn speed (SUMO delays an insertion that is not safe).

Suite version: ``SUITE_VERSION``; bump it whenever a spec or the spawning changes, since results of different
versions are not comparable.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from interact.core.geometry import interpolate_polyline, polyline_arclength
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import VehicleParams
from interact.sim.behaviours import (
    ASSERTIVE,
    BEHAVIOUR_CODES,
    CAUTIOUS,
    MIXED,
    MIXED_CAUTIOUS_PROBABILITY,
    behaviour_vtype,
)
from interact.sim.engine import EgoStart, ScenarioRun, VehicleSpec, VehicleTypeSpec
from interact.sim.network import NetworkSpec, build_network, lane_drop_highway
from interact.sim.sumo_map import road_map_from_net

SUITE_VERSION = 1
"""Version of the suites and the spawning rule."""

DENSITY_MAX_GAP = {"l": 100, "m": 50, "h": 33}
"""interPlan's upper bound D [m] of the bumper gaps ``randrange(10, D)`` per density (REFERENCE §4.4)."""
MIN_GAP = 10
"""interPlan's lower bound of the bumper gaps [m]."""
DENSITY_NAMES = {"l": "low", "m": "medium", "h": "high"}

SAFE_GAP_DECEL = 2.0
"""Braking deceleration b [m/s^2] of interPlan's safe-gap speed rule."""
REACTION_TIME = (0.25, 0.05, 0.1)
"""Mean, standard deviation and lower bound [s] of the reaction time of interPlan's safe-gap speed rule."""
SPEED_NOISE = 1.0
"""Standard deviation [m/s] of the noise interPlan adds to the safe-gap speed."""

SUMO_TAU = 1.0
"""Reaction time [s] of SUMO's DEFAULT_VEHTYPE, which ``SumoEngine`` copies for every vehicle type."""
INSERTION_MARGIN = 0.9
"""Fraction of SUMO's Krauss safe speed a spawned vehicle may drive, so that SUMO's insertion check passes."""

TYPE_DEFAULT_DURATION = {"lane-change": 20.0}
"""Default duration [s] per scenario type (ids name the duration only where it differs)."""

LANE_CHANGE_SPEED = 16.67
"""Speed limit [m/s] (60 km/h) of the lane-change networks."""
LANE_CHANGE_BEFORE = 200.0
"""Length [m] of the lane-change networks' edge ``before``, whose rightmost lanes end at the drop."""
LANE_CHANGE_AFTER = 300.0
"""Length [m] of the edge ``after`` behind the drop (2 lanes)."""
LANE_CHANGE_EGO_POSITION = 50.0
"""The ego's start [m along its lane, rear axle]: the lane change must happen within the next ~150 m."""
SPAWN_END_MARGIN = 40.0
"""On lanes that continue, no agent is spawned within this distance [m] of the lane drop."""
DROP_JUNCTION_MARGIN = 10.0
"""netconvert's junction at the drop shortens the lanes of ``before`` by a few metres [m]."""
LANE_CHANGE_ROOM = 50.0
"""Road [m] an agent on an ending lane gets per lane change it still needs (~3 s at the speed limit): SUMO refuses
to insert a vehicle that has too little road left for its required lane changes at its speed ("too many lane
changes required"; observed with SUMO 1.28 below ~2.5 s per change)."""
GOAL_AFTER_DROP = 50.0
"""The goal point lies this far [m] along the goal lane behind the drop."""


@dataclass(frozen=True)
class TrafficSpec:
    """Where traffic is spawned: on SUMO lane ``lanes[i]`` between ``start`` and ``ends[i]`` [m along the lane,
    bumper positions]; every agent follows the edge ``route`` with vehicle type ``vtype`` (its id gets the
    behaviour suffix, ``behaviours.behaviour_vtype``)."""

    lanes: tuple[str, ...]
    start: float
    ends: tuple[float, ...]
    route: tuple[str, ...]
    vtype: VehicleTypeSpec = VehicleTypeSpec()

    def __post_init__(self) -> None:
        if len(self.ends) != len(self.lanes):
            raise ValueError(f"ends: {len(self.ends)} values for {len(self.lanes)} lanes")


@dataclass(frozen=True)
class ScenarioKey:
    """The parts of a scenario id: ``type``, ``density`` (l/m/h), ``behaviour`` (a/c/m), ``goal_lanes`` (lanes
    to the left from the ego's lane to the goal lane), ``seed`` and ``duration`` [s]."""

    type: str
    density: str
    behaviour: str
    goal_lanes: int
    seed: int
    duration: float

    def __post_init__(self) -> None:
        if self.type not in TYPE_DEFAULT_DURATION:
            raise ValueError(f"type: {self.type!r} is not one of {tuple(TYPE_DEFAULT_DURATION)}")
        if self.density not in DENSITY_MAX_GAP:
            raise ValueError(f"density: {self.density!r} is not one of {tuple(DENSITY_MAX_GAP)}")
        if self.behaviour not in BEHAVIOUR_CODES:
            raise ValueError(f"behaviour: {self.behaviour!r} is not one of {tuple(BEHAVIOUR_CODES)}")
        if self.goal_lanes not in (1, 2):
            raise ValueError(f"goal_lanes: {self.goal_lanes} must be 1 or 2")
        if self.seed < 0 or not self.duration > 0:
            raise ValueError(f"seed {self.seed} must be >= 0 and duration {self.duration} > 0 [s]")


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario, declaratively: ``key`` (id parts), ``network``, the ego's ``ego_start`` (its speed is the
    upper bound; ``make_run`` lowers it to fit the platoon), the first lane of the goal route ``goal_lane`` (the
    route follows its successors), the ``traffic`` and the suite ``version``."""

    key: ScenarioKey
    network: NetworkSpec
    ego_start: EgoStart
    goal_lane: str
    traffic: TrafficSpec
    version: int = SUITE_VERSION

    @property
    def id(self) -> str:
        return scenario_id(self.key)

    @property
    def steps(self) -> int:
        """Number of DT steps of the run."""
        return int(round(self.key.duration / DT))


# ---------------------------------------------------------------------------------------------- ids
_ID = re.compile(r"(?P<type>[a-z]+(?:-[a-z]+)*)-d(?P<density>[a-z])-o(?P<behaviour>[a-z])-g(?P<goal>\d+)"
                 r"-s(?P<seed>\d+)(?:-t(?P<duration>\d+(?:\.\d+)?))?")


def _seconds(value: float) -> str:
    return f"{value:g}"


def scenario_id(key: ScenarioKey | ScenarioSpec) -> str:
    """The interPlan-style id of a scenario (module docstring)."""
    key = key.key if isinstance(key, ScenarioSpec) else key
    sid = f"{key.type}-d{key.density}-o{key.behaviour}-g{key.goal_lanes}-s{key.seed}"
    if key.duration != TYPE_DEFAULT_DURATION[key.type]:
        sid += f"-t{_seconds(key.duration)}"
    return sid


def parse_scenario_id(sid: str) -> ScenarioKey:
    """The ``ScenarioKey`` of an id; raises ``ValueError`` naming the id when it does not follow the grammar."""
    m = _ID.fullmatch(sid)
    if m is None:
        raise ValueError(f"scenario id {sid!r} does not match <type>-d<l|m|h>-o<a|c|m>-g<n>-s<seed>[-t<s>]")
    kind = m["type"]
    if kind not in TYPE_DEFAULT_DURATION:
        raise ValueError(f"scenario id {sid!r}: unknown type {kind!r}")
    duration = float(m["duration"]) if m["duration"] else TYPE_DEFAULT_DURATION[kind]
    try:
        return ScenarioKey(kind, m["density"], m["behaviour"], int(m["goal"]), int(m["seed"]), duration)
    except ValueError as err:
        raise ValueError(f"scenario id {sid!r}: {err}") from None


# ---------------------------------------------------------------------------------------------- specs
def lane_change_spec(key: ScenarioKey) -> ScenarioSpec:
    """A lane-change scenario: a straight highway whose ``goal_lanes`` rightmost lanes end at a lane drop
    ``LANE_CHANGE_BEFORE`` m from the start (3 -> 2 lanes for one lane, 4 -> 2 for two). The ego starts in the
    rightmost lane at ``LANE_CHANGE_EGO_POSITION``; the goal lane is the first one that continues, so the goal
    is reachable only by changing ``goal_lanes`` lanes to the left before the drop. Traffic on every lane of
    ``before``, on the ending lanes only as far as SUMO can insert it (``LANE_CHANGE_ROOM``)."""
    lanes_before = 2 + key.goal_lanes
    net = lane_drop_highway(lanes_before, 2, LANE_CHANGE_BEFORE, LANE_CHANGE_AFTER, speed=LANE_CHANGE_SPEED,
                            name=f"lane_drop_{lanes_before}_2")
    ends = tuple(LANE_CHANGE_BEFORE - DROP_JUNCTION_MARGIN - (key.goal_lanes - i) * LANE_CHANGE_ROOM
                 if i < key.goal_lanes else LANE_CHANGE_BEFORE - SPAWN_END_MARGIN for i in range(lanes_before))
    traffic = TrafficSpec(tuple(f"before_{i}" for i in range(lanes_before)), 0.0, ends, ("before", "after"))
    return ScenarioSpec(key, net, EgoStart("before_0", LANE_CHANGE_EGO_POSITION, LANE_CHANGE_SPEED),
                        f"before_{key.goal_lanes}", traffic)


_BUILDERS = {"lane-change": lane_change_spec}


def scenario_spec(key: ScenarioKey | str) -> ScenarioSpec:
    """The spec of a key or id (``parse_scenario_id``)."""
    key = parse_scenario_id(key) if isinstance(key, str) else key
    return _BUILDERS[key.type](key)


def _lane_change_suite() -> tuple[ScenarioSpec, ...]:
    """10 scenarios per density; goal one / two lanes away alternating; behaviours cycle a, c, m over the whole
    suite (10 each, 3-4 per density); seeds 1..30."""
    specs = []
    for n in range(30):
        density = "lmh"[n // 10]
        key = ScenarioKey("lane-change", density, "acm"[n % 3], 1 + n % 2, n + 1, TYPE_DEFAULT_DURATION["lane-change"])
        specs.append(lane_change_spec(key))
    return tuple(specs)


def _smoke_suite() -> tuple[ScenarioSpec, ...]:
    """3 short (5 s) lane changes for CI: one per density and behaviour; seeds distinct from ``lane-change``."""
    combos = (("l", "a", 1), ("m", "c", 2), ("h", "m", 1))
    return tuple(lane_change_spec(ScenarioKey("lane-change", d, b, g, 1001 + i, 5.0))
                 for i, (d, b, g) in enumerate(combos))


_LANE_CHANGE = _lane_change_suite()
SUITES: dict[str, tuple[ScenarioSpec, ...]] = {
    "lane-change": _LANE_CHANGE,
    "smoke": _smoke_suite(),
    # `interact demo`: two lane-change scenarios per density (one and two lanes to the goal), a few minutes.
    "demo": tuple(_LANE_CHANGE[i] for i in (0, 1, 10, 11, 20, 21)),
}
"""Suite name -> its scenarios (``SUITE_VERSION``)."""


# ---------------------------------------------------------------------------------------------- spawning
def interplan_speed(gap: float, rng: np.random.Generator) -> float:
    """interPlan's safe-gap speed [m/s] for a bumper ``gap`` [m]: the speed that stops within the gap after a
    reaction time tau ~ N(0.25, 0.05) s (>= 0.1 s) braking at b = 2 m/s^2, ``-b tau + sqrt((b tau)^2 + 2 b gap)``,
    plus N(0, 1) m/s noise (REFERENCE §4.4); not clipped."""
    mean, std, low = REACTION_TIME
    tau = max(low, rng.normal(mean, std))
    b = SAFE_GAP_DECEL
    return -b * tau + float(np.sqrt((b * tau) ** 2 + 2.0 * b * gap)) + rng.normal(0.0, SPEED_NOISE)


def sumo_insertion_speed(gap: float, leader_speed: float, vtype: VehicleTypeSpec) -> float:
    """``INSERTION_MARGIN`` times SUMO's Krauss safe speed [m/s] behind a leader at ``leader_speed`` with bumper
    ``gap`` [m] (``vtype.min_gap`` subtracted, reaction time ``SUMO_TAU``, ``vtype.decel``)."""
    g = gap - vtype.min_gap
    if g <= 0.0:
        return 0.0
    tb = SUMO_TAU * vtype.decel
    return INSERTION_MARGIN * (-tb + float(np.sqrt(tb * tb + leader_speed**2 + 2.0 * vtype.decel * g)))


@dataclass(frozen=True)
class Spawned:
    """The spawned traffic and the ego's fitted start speed [m/s]."""

    traffic: tuple[VehicleSpec, ...]
    ego_speed: float


def _platoon_positions(rng: np.random.Generator, start: float, end: float, length: float, max_gap: int,
                       ego: tuple[float, float] | None) -> tuple[list[float], int | None]:
    """Front-bumper positions [m], rear to front, of a platoon in [start, end] (rear bumpers >= ``start``) with
    bumper gaps from ``randrange(MIN_GAP, max_gap)`` and vehicles of ``length``. With ``ego`` (its rear and front
    bumper [m]) the ego is a member: the list holds its front bumper at the returned index (else ``None``)."""
    if ego is None:
        # A random phase so that the lanes' platoons do not line up.
        fronts, front = [], start + length + float(rng.integers(0, max_gap))
        while front <= end:
            fronts.append(front)
            front += float(rng.integers(MIN_GAP, max_gap)) + length
        return fronts, None
    rear, front = ego
    behind, pos = [], rear - float(rng.integers(MIN_GAP, max_gap))
    while pos - length >= start:
        behind.append(pos)
        pos -= length + float(rng.integers(MIN_GAP, max_gap))
    ahead, pos = [], front + float(rng.integers(MIN_GAP, max_gap)) + length
    while pos <= end:
        ahead.append(pos)
        pos += float(rng.integers(MIN_GAP, max_gap)) + length
    return [*reversed(behind), front, *ahead], len(behind)


def spawn_traffic(spec: ScenarioSpec, vehicle: VehicleParams | None = None) -> Spawned:
    """The traffic of ``spec`` (module docstring), deterministic per seed. Lanes in ``spec.traffic.lanes`` order,
    each from its front vehicle backwards (a follower's speed is capped behind its leader's); on the ego's lane
    the ego (``vehicle``, default ``VehicleParams()``) takes one slot and gets its speed by the same rule (interPlan
    resets the ego's speed to fit the platoon). Every speed is capped at ``spec.ego_start.speed``, the lane's
    limit."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    rng = np.random.default_rng([SUITE_VERSION, spec.key.seed])
    t = spec.traffic
    max_gap = DENSITY_MAX_GAP[spec.key.density]
    behaviour = BEHAVIOUR_CODES[spec.key.behaviour]
    limit = spec.ego_start.speed
    traffic: list[VehicleSpec] = []
    ego_speed = limit
    for lane_index, lane in enumerate(t.lanes):
        ego = None
        if lane == spec.ego_start.lane_id:
            p = spec.ego_start.position
            ego = (p - vehicle.rear_length, p + vehicle.front_length)
        fronts, ego_slot = _platoon_positions(rng, t.start, t.ends[lane_index], t.vtype.length, max_gap, ego)
        speeds = [0.0] * len(fronts)
        for k in range(len(fronts) - 1, -1, -1):
            if k == len(fronts) - 1:
                gap, leader = float(max_gap), None  # free road: the typical spacing ahead
            else:
                lead_len = vehicle.length if k + 1 == ego_slot else t.vtype.length
                gap, leader = fronts[k + 1] - lead_len - fronts[k], speeds[k + 1]
            v = interplan_speed(gap, rng)
            cap = limit if leader is None else min(limit, sumo_insertion_speed(gap, leader, t.vtype))
            speeds[k] = float(np.clip(v, 0.0, cap))
        for k, (front, speed) in enumerate(zip(fronts, speeds, strict=True)):
            if k == ego_slot:
                ego_speed = speed
                continue
            mode = behaviour
            if mode == MIXED:
                mode = CAUTIOUS if rng.random() < MIXED_CAUTIOUS_PROBABILITY else ASSERTIVE
            traffic.append(VehicleSpec(f"car_{lane_index}_{k}", t.route, int(lane.rsplit("_", 1)[1]), front, speed,
                                       vtype=behaviour_vtype(mode, t.vtype)))
    return Spawned(tuple(traffic), ego_speed)


# ---------------------------------------------------------------------------------------------- runs
def route_from(road: RoadMap, lane_id: str) -> tuple[str, ...]:
    """The lane chain from ``lane_id`` along first successors to the end of the network."""
    chain = [lane_id]
    while road.lanes[chain[-1]].successors:
        chain.append(road.lanes[chain[-1]].successors[0])
    return tuple(chain)


def make_run(spec: ScenarioSpec, out_dir: str | Path, vehicle: VehicleParams | None = None) -> ScenarioRun:
    """Build ``spec`` into a ``ScenarioRun``: the net in ``out_dir`` (netconvert), the goal route from
    ``spec.goal_lane`` (first successors), the goal point ``GOAL_AFTER_DROP`` m along the route's last lane, the
    spawned traffic and the ego's start at its fitted speed."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    net = build_network(spec.network, out_dir)
    road = road_map_from_net(net)
    route = route_from(road, spec.goal_lane)
    line = road.lanes[route[-1]].centerline
    (gx, gy), _ = interpolate_polyline(line, polyline_arclength(line), GOAL_AFTER_DROP)
    spawned = spawn_traffic(spec, vehicle)
    start = EgoStart(spec.ego_start.lane_id, spec.ego_start.position, spawned.ego_speed)
    return ScenarioRun(net, spawned.traffic, start, route, spec.steps, seed=spec.key.seed,
                       goal_xy=(float(gx), float(gy)), vehicle=vehicle, scenario_id=spec.id)
