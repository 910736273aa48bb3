"""Declarative, versioned scenario suites of the SUMO benchmark, after interPlan (REFERENCE §4).

A ``ScenarioSpec`` says everything a scenario is: its type, traffic density, agent behaviour, goal, seed,
duration, road network (``interact.sim.network``), the ego's start and the lanes traffic is spawned on.
``make_run`` turns it into an ``interact.sim.engine.ScenarioRun``: it builds the net with netconvert, spawns the
traffic and resolves the behaviour per agent, deterministically from the seed.

Scenario ids follow interPlan's token grammar (REFERENCE §4.2) behind the type name:
``<type>-d{l,m,h}-o{a,c,m}-g<lanes>-s<seed>[-t<seconds>]``, e.g. ``lane-change-dh-oc-g2-s7``: density
low / medium / high, behaviour assertive / cautious / mixed, the goal lane ``<lanes>`` lanes to the left of the
ego's (0: the route starts in the ego's lane), the seed, and the duration only where it differs from the type's
default. ``parse_scenario_id`` and ``scenario_spec`` invert ``scenario_id``.

Types (``TYPES``; 20 s for lane changes, 15 s for the others, nuPlan's scenario length):

* ``lane-change``: the ego's lane and the lanes to its left up to the goal lane end at a lane drop (interPlan's
  lane-change categories).
* ``merge``: the ego starts on the acceleration lane where an on-ramp joins a two-lane highway and must merge
  into the dense highway traffic before the acceleration lane ends (g1).
* ``unprotected-turn``: a left turn from the main road of a priority junction across the oncoming main-road
  traffic, which has the right of way.
* ``parked-vehicle``: a stopped vehicle in the ego's lane of a two-way road; passing it needs the oncoming lane
  (interPlan's ``overtake_parked_vehicle``, with oncoming traffic).
* ``jaywalker``: a pedestrian crosses a two-way road mid-block once the ego is within 50 m
  (``interact.sim.objects``; interPlan's ``jaywalking_pedestrian``).
* ``construction``: cones (static objects) close the ego's lane of a two-lane road over a stretch that SUMO's
  cars may not use either (interPlan's ``approaching_construction_zone``).
* ``nominal``: an urban grid of traffic-light junctions; the ego and every agent follow random routes.

In ``OBSTACLE_TYPES`` the spec names its obstacles (``ScenarioSpec.obstacle_ids``) for interPlan's
"passes the obstacle" term (``interact.sim.metrics.passes_obstacle``).

Spawning (interPlan ``agents_modifier``, REFERENCE §4.4): along each spawn lane of each ``TrafficSpec`` the bumper
gaps (rear bumper of the leader to front bumper of the follower) are drawn from ``randrange(10, D)`` m with D = 100
/ 50 / 33 for low / medium / high density; the ego is one member of its lane's platoon. Speeds follow interPlan's
safe-gap rule (reaction time ~ N(0.25, 0.05) s >= 0.1 s, braking 2 m/s^2) plus N(0, 1) m/s noise, capped at the
lane's speed limit and at ``INSERTION_MARGIN`` times SUMO's Krauss safe speed behind the leader, so that SUMO
inserts every vehicle in the first step with its drawn speed (SUMO delays an insertion that is not safe).

Suites (``SUITES``): ``lane-change`` (90 scenarios, seeds 1-90), one suite of 30 per other type (seeds from
``SPECIAL_SEED_BASE``), and the selections ``smoke`` (CI), ``demo`` and ``tune``. The seeds
``SEED_BASE[type] + TUNING_SEED_OFFSET`` + 0..99 (2001-2700) are reserved for tuning: no reported suite uses them;
``tune`` is a small suite on them (``tuning_scenario_ids``).

Suite version: ``SUITE_VERSION``; bump it whenever a spec or the spawning changes, since results of different
versions are not comparable.
"""

from __future__ import annotations

import dataclasses
import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from interact.core.geometry import interpolate_polyline, polyline_arclength
from interact.core.roadmap import LaneKind, RoadMap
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
from interact.sim.network import (
    URBAN_OPTIONS,
    EdgeSpec,
    NetworkSpec,
    build_network,
    four_way_junction,
    lane_drop_highway,
    on_ramp_highway,
    two_way_road,
    urban_grid,
    work_zone_road,
)
from interact.sim.objects import CONE_SIZE, Jaywalker, StaticObject
from interact.sim.sumo_map import road_map_from_net

SUITE_VERSION = 5
"""Version of the suites and the spawning rule (2: the six special / nominal types, traffic in several groups,
runs end at the goal; 3: SUMO lane changes last 3 s instead of one step, ``engine.SUMO_OPTIONS``; 4: 90
lane-change and 30 of every other type, the ``tune`` suite on the reserved ``TUNING_SEED_OFFSET`` seeds; 5: the
construction zone's cone line stands inside the closed lane, as its docstring always said, where version 4 put it
0.3 m inside the open lane and left a 2.95 m lane for a 2.3 m wide ego). The
version seeds every draw (``spawn_traffic``, ``_seed_rng``), so a bump re-draws the traffic of every scenario, the
ones whose ids it keeps included."""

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

TYPES = ("lane-change", "merge", "unprotected-turn", "parked-vehicle", "jaywalker", "construction", "nominal")
TYPE_DEFAULT_DURATION = {t: 20.0 if t == "lane-change" else 15.0 for t in TYPES}
"""Default duration [s] per scenario type (ids name the duration only where it differs)."""
TYPE_GOAL_LANES = {t: (1, 2) if t == "lane-change" else (1,) if t == "merge" else (0,) for t in TYPES}
"""The goal-lane counts (``g<n>``) a type allows."""
OBSTACLE_TYPES = ("parked-vehicle", "jaywalker", "construction")
"""Types scored with interPlan's "passes the obstacle" term."""
LANE_CHANGE_SUITE_SIZE = 90
"""Scenarios of the ``lane-change`` suite, 30 per density: the 95 % interval of a paired score difference
(``interact compare``) narrows with 1/sqrt(n), from about +-0.08 at 30 scenarios (issue 11) to +-0.05."""
SPECIAL_SUITE_SIZE = 30
"""Scenarios per suite of the six 15 s types."""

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
JUNCTION_MARGIN = 25.0
"""No agent is spawned within this distance [m] of a lane's end at a junction (SUMO inserts a vehicle only where
it can still stop for the junction)."""

MERGE_SPEED, RAMP_SPEED = 25.0, 16.67
"""Speed limits [m/s] of the merge network's highway (90 km/h) and on-ramp (60 km/h)."""
MERGE_BEFORE, MERGE_LENGTH, MERGE_AFTER, RAMP_LENGTH = 250.0, 200.0, 250.0, 150.0
"""Lengths [m] of the merge network's highway before the ramp joins, acceleration lane, highway after it, ramp."""
MERGE_FEED_GAP = 120.0
"""Gap [m] between the spawned highway traffic before the merge and the merge edge (``merge_spec``)."""
MERGE_EGO_POSITION = 15.0
"""The ego's start [m along the acceleration lane ``merge_lane_0``]: ~180 m left to merge."""

URBAN_SPEED = 13.89
"""Speed limit [m/s] (50 km/h) of the urban networks (junction, two-way road, work zone, grid)."""
TURN_ARM = 150.0
"""Arm length [m] of the unprotected-turn junction."""
MINOR_ROAD_MARGIN = 60.0
"""No agent is spawned within this distance [m] of a minor road's junction."""
TURN_EGO_POSITION = 85.0
"""The ego's start [m along ``w_in_0``], ~55 m before the junction."""
TURN_GOAL = 40.0
"""The goal [m along the turn's target lane ``n_out_0``]."""

ROAD_LENGTH = 400.0
"""Length [m] of the two-way road of the parked-vehicle and jaywalker scenarios."""
ROAD_EGO_POSITION = 40.0
"""The ego's start [m along ``east_0``] on the two-way road."""
PARKED_DISTANCE = (50.0, 70.0)
"""Range [m] of the gap from the ego's front bumper to the parked vehicle's rear (one value per seed)."""
ROAD_GOAL = 220.0
"""The goal [m along ``east_0``] of the two-way road scenarios, well past the obstacle."""
JAYWALKER_DISTANCE = (100.0, 120.0)
"""Range [m] of the jaywalker's crossing point ahead of the ego's start."""
CURB_OFFSET = 1.5
"""A jaywalker starts and ends this far [m] beyond the road's outer lane borders."""

ZONE_BEFORE, ZONE_LENGTH, ZONE_AFTER = 150.0, 60.0, 200.0
"""Lengths [m] of the work-zone road: before the zone, the zone (lane 0 closed by cones), after it."""
ZONE_EGO_POSITION = 60.0
"""The ego's start [m along ``before_0``], 90 m before the cones."""
CONE_TAPER, CONE_SPACING = 15.0, 5.0
"""Length [m] of the cone taper that closes lane 0 and spacing [m] of the cones along the zone."""
ZONE_GOAL = 60.0
"""The goal [m along ``after_0``] behind the zone."""

GRID_SIZE, GRID_SPACING = 2, 100.0
"""The nominal grid: junctions per side and their spacing [m]."""
GRID_ROUTE_EDGES = 3
"""Streets of each random route in the grid (the first included)."""
GRID_EGO_POSITION = 15.0
"""The ego's start [m along the first lane of its route]."""
GRID_GOAL = 40.0
"""The goal [m along the last lane of the ego's route]."""
GRID_LANE_LENGTH = 77.0
"""Length [m] of a grid street's lane between the junctions (100 m spacing, ``URBAN_JUNCTION_RADIUS``)."""


@dataclass(frozen=True)
class TrafficSpec:
    """Where traffic is spawned: on SUMO lane ``lanes[i]`` (all on the edge ``route[0]``) between ``start`` and
    ``ends[i]`` [m along the lane, bumper positions]; every agent follows the edge ``route`` with vehicle type
    ``vtype`` (its id gets the behaviour suffix, ``behaviours.behaviour_vtype``); speeds are capped at ``speed``
    [m/s] (None: the ego's start speed, the ego lane's limit)."""

    lanes: tuple[str, ...]
    start: float
    ends: tuple[float, ...]
    route: tuple[str, ...]
    vtype: VehicleTypeSpec = VehicleTypeSpec()
    speed: float | None = None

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
        if self.type not in TYPES:
            raise ValueError(f"type: {self.type!r} is not one of {TYPES}")
        if self.density not in DENSITY_MAX_GAP:
            raise ValueError(f"density: {self.density!r} is not one of {tuple(DENSITY_MAX_GAP)}")
        if self.behaviour not in BEHAVIOUR_CODES:
            raise ValueError(f"behaviour: {self.behaviour!r} is not one of {tuple(BEHAVIOUR_CODES)}")
        if self.goal_lanes not in TYPE_GOAL_LANES[self.type]:
            raise ValueError(f"goal_lanes: {self.goal_lanes} must be one of {TYPE_GOAL_LANES[self.type]} for "
                             f"{self.type!r}")
        if self.seed < 0 or not self.duration > 0:
            raise ValueError(f"seed {self.seed} must be >= 0 and duration {self.duration} > 0 [s]")


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario, declaratively: ``key`` (id parts), ``network``, the ego's ``ego_start`` (its speed is the
    upper bound; ``make_run`` lowers it to fit the platoon), the first lane of the goal route ``goal_lane``, the
    route's streets ``ego_route`` (edge ids from ``goal_lane``'s edge; empty: the route follows first successors),
    the goal ``goal_position`` [m along the route's last lane], the ``traffic`` groups, the ``parked`` vehicles,
    the ``statics`` (cones), the ``pedestrians`` and the suite ``version``."""

    key: ScenarioKey
    network: NetworkSpec
    ego_start: EgoStart
    goal_lane: str
    traffic: tuple[TrafficSpec, ...]
    ego_route: tuple[str, ...] = ()
    goal_position: float = GOAL_AFTER_DROP
    parked: tuple[VehicleSpec, ...] = ()
    statics: tuple[StaticObject, ...] = ()
    pedestrians: tuple[Jaywalker, ...] = ()
    version: int = SUITE_VERSION

    @property
    def obstacle_ids(self) -> tuple[str, ...]:
        """The agent ids of the obstacle the ego must pass (``OBSTACLE_TYPES``; empty for the other types)."""
        if self.key.type not in OBSTACLE_TYPES:
            return ()
        return (*(v.id for v in self.parked), *(o.id for o in self.statics), *(p.id for p in self.pedestrians))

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
    if kind not in TYPES:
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
                        f"before_{key.goal_lanes}", (traffic,))


def _seed_rng(key: ScenarioKey, purpose: int) -> np.random.Generator:
    """A generator for the scenario layout (obstacle positions, routes), independent of the spawning draws."""
    return np.random.default_rng([SUITE_VERSION, key.seed, purpose])


def merge_spec(key: ScenarioKey) -> ScenarioSpec:
    """A merge: ``interact.sim.network.on_ramp_highway`` with two highway lanes; the ego starts on the acceleration
    lane ``merge_lane_0`` (the ramp's continuation, which ends after ``MERGE_LENGTH``); the goal route is the
    highway's right lane from ``merge_lane_1`` on. Traffic on both highway lanes before and along the merge, on the
    acceleration lane with the ego and on the ramp behind it. The highway traffic before the merge keeps
    ``MERGE_FEED_GAP`` to the merge edge: SUMO inserts a vehicle only if its follower, even on the previous edge, can
    brake for it, and the free-flowing highway traffic could not brake for the slower platoon along the merge."""
    net = on_ramp_highway(2, MERGE_BEFORE, MERGE_LENGTH, MERGE_AFTER, RAMP_LENGTH, speed=MERGE_SPEED,
                          ramp_speed=RAMP_SPEED, name="on_ramp_2")
    merge_end = MERGE_LENGTH - DROP_JUNCTION_MARGIN
    route = ("merge_lane", "main_out")
    traffic = (
        TrafficSpec(("main_in_0", "main_in_1"), 0.0, (MERGE_BEFORE - MERGE_FEED_GAP,) * 2,
                    ("main_in", *route), speed=MERGE_SPEED),
        TrafficSpec(("merge_lane_0", "merge_lane_1", "merge_lane_2"), 0.0,
                    (merge_end - LANE_CHANGE_ROOM, merge_end - SPAWN_END_MARGIN, merge_end - SPAWN_END_MARGIN),
                    route, speed=MERGE_SPEED),
        TrafficSpec(("ramp_0",), 0.0, (RAMP_LENGTH - 2 * JUNCTION_MARGIN,), ("ramp", *route), speed=RAMP_SPEED),
    )
    return ScenarioSpec(key, net, EgoStart("merge_lane_0", MERGE_EGO_POSITION, RAMP_SPEED), "merge_lane_1",
                        traffic)


def unprotected_turn_spec(key: ScenarioKey) -> ScenarioSpec:
    """An unprotected left turn: ``four_way_junction`` as a priority junction whose main road runs west-east; the
    ego comes from the west (``w_in_0``) and turns left into ``n_out`` across the oncoming main-road traffic from
    the east, which has the right of way. Traffic: the ego's platoon (straight on), the oncoming stream (straight
    on) and the minor road from the south (turning left, yielding to both; spawned ``MINOR_ROAD_MARGIN`` before the
    junction, since SUMO inserts a car on a minor road only where it can stop before the junction)."""
    net = four_way_junction(TURN_ARM, speed=URBAN_SPEED, name="priority_junction", node_type="priority",
                            major_arms=("w", "e"), options=URBAN_OPTIONS)
    end = TURN_ARM - JUNCTION_MARGIN
    traffic = (
        TrafficSpec(("w_in_0",), 0.0, (end,), ("w_in", "e_out")),
        TrafficSpec(("e_in_0",), 0.0, (end,), ("e_in", "w_out")),
        TrafficSpec(("s_in_0",), 0.0, (TURN_ARM - MINOR_ROAD_MARGIN,), ("s_in", "w_out")),
    )
    return ScenarioSpec(key, net, EgoStart("w_in_0", TURN_EGO_POSITION, URBAN_SPEED), "w_in_0", traffic,
                        ego_route=("w_in", "n_out"), goal_position=TURN_GOAL)


def _two_way_traffic(vehicle: VehicleParams) -> tuple[TrafficSpec, ...]:
    """Traffic of the two-way road: the ego's lane only behind the ego (nothing between it and the obstacle) and
    the oncoming lane along its whole length."""
    ego_front = ROAD_EGO_POSITION + vehicle.front_length
    return (TrafficSpec(("east_0",), 0.0, (ego_front,), ("east",)),
            TrafficSpec(("west_0",), 0.0, (ROAD_LENGTH - SPAWN_END_MARGIN,), ("west",)))


def parked_vehicle_spec(key: ScenarioKey) -> ScenarioSpec:
    """A parked vehicle on ``two_way_road``: it stands in the ego's lane ``east_0`` ``PARKED_DISTANCE`` ahead of
    the ego; passing it needs the oncoming lane ``west_0``, which carries traffic of the density."""
    vehicle = VehicleParams()
    gap = float(_seed_rng(key, 1).uniform(*PARKED_DISTANCE))
    car = VehicleTypeSpec()
    front = ROAD_EGO_POSITION + vehicle.front_length + gap + car.length
    parked = VehicleSpec("parked_0", ("east",), 0, front, 0.0, vtype=dataclasses.replace(car, id="parked"),
                         parked=True)
    return ScenarioSpec(key, two_way_road(ROAD_LENGTH, speed=URBAN_SPEED, name="two_way_400"),
                        EgoStart("east_0", ROAD_EGO_POSITION, URBAN_SPEED), "east_0", _two_way_traffic(vehicle),
                        goal_position=ROAD_GOAL, parked=(parked,))


def jaywalker_spec(key: ScenarioKey) -> ScenarioSpec:
    """A jaywalker on ``two_way_road``: a pedestrian crosses both lanes at right angles ``JAYWALKER_DISTANCE`` ahead
    of the ego's start, from the ego's right (odd seeds) or left (even seeds), released when the ego is within
    50 m (``interact.sim.objects``)."""
    rng = _seed_rng(key, 1)
    x = ROAD_EGO_POSITION + float(rng.uniform(*JAYWALKER_DISTANCE))
    curb = 3.5 + CURB_OFFSET  # one lane each way, the centre line at y = 0
    y0, y1 = (-curb, curb) if key.seed % 2 else (curb, -curb)
    walker = Jaywalker("jaywalker_0", (x, y0), (x, y1))
    return ScenarioSpec(key, two_way_road(ROAD_LENGTH, speed=URBAN_SPEED, name="two_way_400"),
                        EgoStart("east_0", ROAD_EGO_POSITION, URBAN_SPEED), "east_0", _two_way_traffic(VehicleParams()),
                        goal_position=ROAD_GOAL, pedestrians=(walker,))


def construction_cones(lane_width: float = 3.5) -> tuple[StaticObject, ...]:
    """Cones closing lane 0 of ``work_zone_road`` (2 lanes, lane 0 centred at y = -1.5 lane widths): a taper over
    ``CONE_TAPER`` from the lane's right border to its left border at the zone's start, then a line along the left
    border every ``CONE_SPACING`` to the zone's end (cone centres half a cone inside the lane)."""
    inner = -lane_width - 0.5 * CONE_SIZE - 0.05
    outer = -2.0 * lane_width + 0.5 * CONE_SIZE + 0.05
    taper = np.linspace(0.0, 1.0, int(CONE_TAPER / CONE_SPACING) + 2)
    heading = float(np.arctan2(inner - outer, CONE_TAPER))
    xy = [(ZONE_BEFORE + f * CONE_TAPER, outer + f * (inner - outer)) for f in taper]
    xy += [(x, inner) for x in np.arange(ZONE_BEFORE + CONE_TAPER + CONE_SPACING, ZONE_BEFORE + ZONE_LENGTH + 1e-6,
                                         CONE_SPACING)]
    return tuple(StaticObject(f"cone_{i}", float(x), float(y), heading if i < len(taper) else 0.0)
                 for i, (x, y) in enumerate(xy))


def construction_spec(key: ScenarioKey) -> ScenarioSpec:
    """A construction zone on ``work_zone_road``: cones close the ego's lane 0 over the zone (``construction_cones``),
    where the network closes it to SUMO's cars too; the map keeps the lane, so the route runs through the cones and
    the ego must pass them in lane 1, which carries traffic of the density."""
    net = work_zone_road(2, ZONE_BEFORE, ZONE_LENGTH, ZONE_AFTER, 0, speed=URBAN_SPEED, name="work_zone_2")
    ego_front = ZONE_EGO_POSITION + VehicleParams().front_length
    traffic = (TrafficSpec(("before_0",), 0.0, (ego_front,), ("before", "zone", "after")),
               TrafficSpec(("before_1",), 0.0, (ZONE_BEFORE - SPAWN_END_MARGIN,), ("before", "zone", "after")))
    return ScenarioSpec(key, net, EgoStart("before_0", ZONE_EGO_POSITION, URBAN_SPEED), "before_0", traffic,
                        goal_position=ZONE_GOAL, statics=construction_cones())


def grid_route(rng: np.random.Generator, net: NetworkSpec, first: EdgeSpec, streets: int) -> tuple[str, ...]:
    """A random walk of up to ``streets`` edge ids of ``net`` from the street ``first``: at each node any outgoing
    street but the U-turn, uniformly; it ends early at a dead end."""
    route = [first]
    while len(route) < streets:
        here = route[-1]
        nxt = [e for e in net.edges if e.from_node == here.to_node and e.to_node != here.from_node]
        if not nxt:
            break
        route.append(nxt[int(rng.integers(len(nxt)))])
    return tuple(e.id for e in route)


def nominal_spec(key: ScenarioKey) -> ScenarioSpec:
    """Nominal urban driving on ``urban_grid`` (2 x 2 traffic-light junctions): the ego starts on a random street
    into a junction and follows a random route of ``GRID_ROUTE_EDGES`` streets; every street carries a platoon of
    the density, each with its own random route."""
    rng = _seed_rng(key, 1)
    net = urban_grid(GRID_SIZE, GRID_SIZE, GRID_SPACING, speed=URBAN_SPEED, name="grid_2x2")
    junctions = {n.id for n in net.nodes if n.type == "traffic_light"}
    entries = [e for e in net.edges if e.to_node in junctions]
    ego_street = entries[int(rng.integers(len(entries)))]
    ego_route = grid_route(rng, net, ego_street, GRID_ROUTE_EDGES)
    traffic = tuple(
        TrafficSpec((f"{route[0]}_0",), 0.0, (GRID_LANE_LENGTH - JUNCTION_MARGIN,), route)
        for route in (ego_route if street == ego_street else grid_route(rng, net, street, GRID_ROUTE_EDGES)
                      for street in net.edges))
    return ScenarioSpec(key, net, EgoStart(f"{ego_route[0]}_0", GRID_EGO_POSITION, URBAN_SPEED), f"{ego_route[0]}_0",
                        traffic, ego_route=ego_route, goal_position=GRID_GOAL)


_BUILDERS = {"lane-change": lane_change_spec, "merge": merge_spec, "unprotected-turn": unprotected_turn_spec,
             "parked-vehicle": parked_vehicle_spec, "jaywalker": jaywalker_spec, "construction": construction_spec,
             "nominal": nominal_spec}


def scenario_spec(key: ScenarioKey | str) -> ScenarioSpec:
    """The spec of a key or id (``parse_scenario_id``)."""
    key = parse_scenario_id(key) if isinstance(key, str) else key
    return _BUILDERS[key.type](key)


LANE_CHANGE_BLOCK = 30
"""Scenarios per block of the ``lane-change`` suite (``lane_change_key``)."""


def lane_change_key(n: int, seed: int) -> ScenarioKey:
    """Scenario ``n`` of a lane-change suite, with ``seed``. Blocks of ``LANE_CHANGE_BLOCK``: 10 per density (l, m,
    h) in each block, goal one / two lanes away alternating; behaviours cycle a, c, m and start one later in each
    block, so that three blocks hold 10 of each behaviour per density (a block alone holds 3-4)."""
    block, m = divmod(n, LANE_CHANGE_BLOCK)
    density = "lmh"[m * 3 // LANE_CHANGE_BLOCK]
    return ScenarioKey("lane-change", density, "acm"[(n + block) % 3], 1 + n % 2, seed,
                       TYPE_DEFAULT_DURATION["lane-change"])


def special_key(kind: str, n: int, seed: int) -> ScenarioKey:
    """Scenario ``n`` of a suite of the 15 s ``kind``, with ``seed``: densities cycle l, m, h (merge: m, h, into
    dense traffic), behaviours a, c, m every three scenarios, so that nine consecutive ones meet every density and
    behaviour."""
    densities = "mh" if kind == "merge" else "lmh"
    return ScenarioKey(kind, densities[n % len(densities)], "acm"[(n // 3) % 3], TYPE_GOAL_LANES[kind][0], seed,
                       TYPE_DEFAULT_DURATION[kind])


def _smoke_suite() -> tuple[ScenarioSpec, ...]:
    """3 short (5 s) lane changes for CI: one per density and behaviour; seeds distinct from ``lane-change``."""
    combos = (("l", "a", 1), ("m", "c", 2), ("h", "m", 1))
    return tuple(lane_change_spec(ScenarioKey("lane-change", d, b, g, 1001 + i, 5.0))
                 for i, (d, b, g) in enumerate(combos))


SPECIAL_SEED_BASE = {"merge": 101, "unprotected-turn": 201, "parked-vehicle": 301, "jaywalker": 401,
                     "construction": 501, "nominal": 601}
"""First seed of each 15 s suite (seeds differ across all suites); ``lane-change`` uses seeds 1-90, ``smoke``
1001-1003."""
SEED_BASE = {"lane-change": 1, **SPECIAL_SEED_BASE}
"""First seed of each type's benchmark suite; each type owns the 100 seeds from there."""
TUNING_SEED_OFFSET = 2000
"""Seeds reserved for tuning: type ``t`` owns ``SEED_BASE[t] + TUNING_SEED_OFFSET`` and the 99 after it
(lane-change 2001-2100, merge 2101-2200, ..., nominal 2601-2700). No reported suite uses them: tune on scenarios
with these seeds (the ``tune`` suite, or any id that ``tuning_scenario_id`` gives), then report the suites, so
that the reported scenarios are never the ones a setting was chosen on."""
TUNING_SEED_RANGE = 100
"""Seeds per type in the tuning range."""
TUNE_LAYOUTS = {"lane-change": (0, 1, 2, 3, 10, 11, 12, 13, 20, 21, 22, 23), "merge": (0, 5, 8),
                **dict.fromkeys(("unprotected-turn", "parked-vehicle", "jaywalker", "construction", "nominal"),
                                (0, 4, 8))}
"""Layout indices n (``tuning_scenario_id``) of the ``tune`` suite per type: 4 lane changes per density (goal one
and two lanes away, 4 of each behaviour), and 3 of every other type that meet each behaviour and each density
(merge: m, h, m)."""


def _key(kind: str, n: int, seed: int) -> ScenarioKey:
    return lane_change_key(n, seed) if kind == "lane-change" else special_key(kind, n, seed)


def tuning_scenario_id(kind: str, n: int) -> str:
    """The id of tuning scenario ``n`` (0-99) of type ``kind``: the layout (density, behaviour, goal) of scenario
    ``n`` of the type's suite (``lane_change_key`` / ``special_key``) on the reserved seed
    ``SEED_BASE[kind] + TUNING_SEED_OFFSET + n``."""
    if kind not in SEED_BASE:
        raise ValueError(f"type {kind!r} is not one of {tuple(SEED_BASE)}")
    if not 0 <= n < TUNING_SEED_RANGE:
        raise ValueError(f"tuning scenario {n} must be in [0, {TUNING_SEED_RANGE})")
    return scenario_id(_key(kind, n, SEED_BASE[kind] + TUNING_SEED_OFFSET + n))


def tuning_scenario_ids(layouts: dict[str, tuple[int, ...]] | None = None) -> tuple[str, ...]:
    """The tuning scenario ids of the layout indices ``layouts[kind]`` per type (default ``TUNE_LAYOUTS``: the
    ``tune`` suite)."""
    layouts = TUNE_LAYOUTS if layouts is None else layouts
    return tuple(tuning_scenario_id(kind, n) for kind, indices in layouts.items() for n in indices)


def _suite(kind: str, size: int) -> tuple[ScenarioSpec, ...]:
    """The benchmark suite of ``kind``: ``size`` scenarios on consecutive seeds from ``SEED_BASE[kind]``."""
    return tuple(_BUILDERS[kind](_key(kind, n, SEED_BASE[kind] + n)) for n in range(size))


_LANE_CHANGE = _suite("lane-change", LANE_CHANGE_SUITE_SIZE)
SUITES: dict[str, tuple[ScenarioSpec, ...]] = {
    "lane-change": _LANE_CHANGE,
    **{kind: _suite(kind, SPECIAL_SUITE_SIZE) for kind in SPECIAL_SEED_BASE},
    "smoke": _smoke_suite(),
    # `interact demo`: two lane-change scenarios per density (one and two lanes to the goal), a few minutes.
    "demo": tuple(_LANE_CHANGE[i] for i in (0, 1, 10, 11, 20, 21)),
    # Tuning only, never reported (TUNING_SEED_OFFSET): 12 lane changes and 3 of every other type.
    "tune": tuple(scenario_spec(sid) for sid in tuning_scenario_ids()),
}
"""Suite name -> its scenarios (``SUITE_VERSION``)."""
SELECTION_SUITES = ("smoke", "demo", "tune")
"""Suites that are selections (CI, the demo, tuning), not the benchmark suite of one scenario type."""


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
    """The traffic of ``spec`` (module docstring), deterministic per seed. Groups in ``spec.traffic`` order and in
    each its lanes in order (vehicle ids ``car_<n>_<k>``, n counting the lanes over all groups), each lane from its
    front vehicle backwards (a follower's speed is capped behind its leader's); on the ego's lane the ego
    (``vehicle``, default ``VehicleParams()``) takes one slot and gets its speed by the same rule (interPlan resets
    the ego's speed to fit the platoon). Speeds are capped at the group's ``speed``. The parked vehicles follow the
    spawned traffic."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    rng = np.random.default_rng([SUITE_VERSION, spec.key.seed])
    max_gap = DENSITY_MAX_GAP[spec.key.density]
    behaviour = BEHAVIOUR_CODES[spec.key.behaviour]
    traffic: list[VehicleSpec] = []
    ego_speed = spec.ego_start.speed
    lanes = [(t, lane) for t in spec.traffic for lane in t.lanes]
    for lane_index, (t, lane) in enumerate(lanes):
        limit = spec.ego_start.speed if t.speed is None else t.speed
        end = t.ends[t.lanes.index(lane)]
        ego = None
        if lane == spec.ego_start.lane_id:
            p = spec.ego_start.position
            ego = (p - vehicle.rear_length, p + vehicle.front_length)
        fronts, ego_slot = _platoon_positions(rng, t.start, end, t.vtype.length, max_gap, ego)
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
    return Spawned((*traffic, *spec.parked), ego_speed)


# ---------------------------------------------------------------------------------------------- runs
def route_from(road: RoadMap, lane_id: str) -> tuple[str, ...]:
    """The lane chain from ``lane_id`` along first successors to the end of the network."""
    chain = [lane_id]
    while road.lanes[chain[-1]].successors:
        chain.append(road.lanes[chain[-1]].successors[0])
    return tuple(chain)


def _edge(lane_id: str) -> str:
    return lane_id.rsplit("_", 1)[0]


def lane_route(road: RoadMap, lane_id: str, edges: tuple[str, ...]) -> tuple[str, ...]:
    """The lane chain from ``lane_id`` (on ``edges[0]``) through the streets ``edges``: from each street to a lane
    of the next one through junction connectors (breadth first). ``ValueError`` if a street is not reachable."""
    if _edge(lane_id) != edges[0]:
        raise ValueError(f"lane {lane_id!r} is not on the route's first edge {edges[0]!r}")
    chain = [lane_id]
    for edge in edges[1:]:
        queue, parent = deque([chain[-1]]), {chain[-1]: None}
        found = None
        while queue and found is None:
            here = queue.popleft()
            for nxt in road.lanes[here].successors:
                if nxt in parent:
                    continue
                parent[nxt] = here
                if _edge(nxt) == edge:
                    found = nxt
                    break
                if road.lanes[nxt].kind == LaneKind.CONNECTOR:
                    queue.append(nxt)
        if found is None:
            raise ValueError(f"edge {edge!r} is not reachable from lane {chain[-1]!r}")
        path = [found]
        while parent[path[-1]] != chain[-1]:
            path.append(parent[path[-1]])
        chain.extend(reversed(path))
    return tuple(chain)


def make_run(spec: ScenarioSpec, out_dir: str | Path, vehicle: VehicleParams | None = None) -> ScenarioRun:
    """Build ``spec`` into a ``ScenarioRun``: the net in ``out_dir`` (netconvert), the goal route from
    ``spec.goal_lane`` (through ``spec.ego_route``, else first successors), the goal point ``spec.goal_position``
    m along the route's last lane, the spawned traffic and parked vehicles, the ego's start at its fitted speed,
    the cones and the jaywalkers."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    net = build_network(spec.network, out_dir)
    road = road_map_from_net(net)
    route = lane_route(road, spec.goal_lane, spec.ego_route) if spec.ego_route else route_from(road, spec.goal_lane)
    line = road.lanes[route[-1]].centerline
    (gx, gy), _ = interpolate_polyline(line, polyline_arclength(line), spec.goal_position)
    spawned = spawn_traffic(spec, vehicle)
    start = EgoStart(spec.ego_start.lane_id, spec.ego_start.position, spawned.ego_speed)
    return ScenarioRun(net, spawned.traffic, start, route, spec.steps, seed=spec.key.seed,
                       goal_xy=(float(gx), float(gy)), vehicle=vehicle, scenario_id=spec.id, statics=spec.statics,
                       pedestrians=spec.pedestrians)
