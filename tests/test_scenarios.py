"""Scenario suites and behaviour modes: ids, suite spread, collision-free deterministic spawning that SUMO inserts
as drawn, smoke scenarios running in SUMO, cautious agents yielding to a merging ego."""

from collections import Counter

import libsumo
import numpy as np
import pytest

from interact.core.dynamics import state_from_ego
from interact.core.geometry import project_to_polyline
from interact.core.types import VehicleParams
from interact.sim.behaviours import (
    ASSERTIVE,
    CAUTIOUS,
    apply_behaviours,
    behaviour_modes,
    behaviour_vtype,
    rectangles_intersect,
)
from interact.sim.engine import SumoEngine, VehicleSpec, VehicleTypeSpec, route_edges
from interact.sim.network import build_network
from interact.sim.scenarios import (
    DENSITY_MAX_GAP,
    LANE_CHANGE_BEFORE,
    MIN_GAP,
    SEED_BASE,
    SELECTION_SUITES,
    SUITES,
    TUNING_SEED_OFFSET,
    TUNING_SEED_RANGE,
    make_run,
    parse_scenario_id,
    scenario_id,
    scenario_spec,
    spawn_traffic,
    tuning_scenario_id,
    tuning_scenario_ids,
)
from interact.sim.sumo_map import road_map_from_net

ALL_SPECS = SUITES["lane-change"] + SUITES["smoke"] + tuple(s for s in SUITES["tune"] if s.key.type == "lane-change")
VEHICLE = VehicleParams()


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    """The built nets by name (the suites share two networks)."""
    out = tmp_path_factory.mktemp("nets")
    return {s.network.name: build_network(s.network, out) for s in {s.network.name: s for s in ALL_SPECS}.values()}


def test_ids_round_trip():
    for spec in ALL_SPECS:
        assert parse_scenario_id(spec.id) == spec.key
        assert scenario_spec(spec.id) == spec
    assert SUITES["lane-change"][0].id == "lane-change-dl-oa-g1-s1"
    assert SUITES["smoke"][0].id == "lane-change-dl-oa-g1-s1001-t5"
    assert scenario_id(parse_scenario_id("lane-change-dh-oc-g2-s7")) == "lane-change-dh-oc-g2-s7"
    for bad in ("lane-change-dx-oa-g1-s1", "merge-dl-oa-g0-s1", "lane-change-dl-oa-g3-s1", "lane-change-dl-oa",
                "roundabout-dl-oa-g0-s1"):
        with pytest.raises(ValueError, match="scenario id"):
            parse_scenario_id(bad)


def test_lane_change_suite_spread():
    suite = SUITES["lane-change"]
    assert len(suite) == 90 and len({s.id for s in suite}) == 90
    assert [s.key.seed for s in suite] == list(range(1, 91))
    assert len({s.key.seed for s in ALL_SPECS}) == len(ALL_SPECS)
    assert Counter(s.key.density for s in suite) == {"l": 30, "m": 30, "h": 30}
    for d in "lmh":
        per = [s for s in suite if s.key.density == d]
        assert Counter(s.key.goal_lanes for s in per) == {1: 15, 2: 15}
        assert Counter(s.key.behaviour for s in per) == {"a": 10, "c": 10, "m": 10}
    # The suites-3 layouts stay the first 30 (the same ids; version 4 re-draws their traffic), and so the demo's.
    assert [s.id for s in suite[:30]] == [f"lane-change-d{'lmh'[n // 10]}-o{'acm'[n % 3]}-g{1 + n % 2}-s{n + 1}"
                                          for n in range(30)]
    assert [s.id for s in SUITES["demo"]] == [suite[i].id for i in (0, 1, 10, 11, 20, 21)]
    assert all(s.key.duration == 20.0 for s in suite)
    assert len(SUITES["smoke"]) == 3 and all(s.key.duration == 5.0 for s in SUITES["smoke"])
    for s in suite:
        # The goal lane continues past the drop; the ego's lane and those between end there.
        assert s.ego_start.lane_id == "before_0" and s.goal_lane == f"before_{s.key.goal_lanes}"
        assert {c.from_lane for c in s.network.connections} == set(range(s.key.goal_lanes, 2 + s.key.goal_lanes))


def lane_intervals(spec, spawned):
    """(rear, front) bumper intervals per lane index, the ego included."""
    lanes = {}
    for v in spawned.traffic:
        lanes.setdefault(v.depart_lane, []).append((v.depart_pos - v.vtype.length, v.depart_pos))
    p = spec.ego_start.position
    lanes.setdefault(int(spec.ego_start.lane_id.rsplit("_", 1)[1]), []).append(
        (p - VEHICLE.rear_length, p + VEHICLE.front_length))
    return {k: sorted(v) for k, v in lanes.items()}


@pytest.mark.parametrize("density", "lmh")
def test_spawning_is_collision_free_with_gaps_of_the_density(density):
    d = DENSITY_MAX_GAP[density]
    for seed in range(20):
        spec = scenario_spec(f"lane-change-d{density}-om-g{1 + seed % 2}-s{seed}")
        spawned = spawn_traffic(spec)
        assert len({v.id for v in spawned.traffic}) == len(spawned.traffic)
        for i, intervals in lane_intervals(spec, spawned).items():
            rear = np.array([r for r, _ in intervals])
            front = np.array([f for _, f in intervals])
            gaps = rear[1:] - front[:-1]
            assert np.all((gaps >= MIN_GAP) & (gaps < d)), (spec.id, i, gaps)
            assert rear.min() >= spec.traffic[0].start and front.max() <= spec.traffic[0].ends[i]
        speeds = np.array([v.depart_speed for v in spawned.traffic] + [spawned.ego_speed])
        assert np.all((speeds >= 0) & (speeds <= spec.ego_start.speed))
        assert spawn_traffic(spec) == spawned  # deterministic per seed
    modes = Counter(behaviour_modes(spawn_traffic(scenario_spec(f"lane-change-d{density}-om-g1-s3")).traffic).values())
    assert set(modes) <= {ASSERTIVE, CAUTIOUS}
    # Denser traffic, more agents.
    counts = [len(spawn_traffic(scenario_spec(f"lane-change-d{x}-oa-g1-s5")).traffic) for x in "lmh"]
    assert counts == sorted(counts) and counts[0] < counts[2]


def test_sumo_inserts_every_spawned_vehicle_as_drawn(nets):
    for spec in ALL_SPECS:
        spawned = spawn_traffic(spec)
        with SumoEngine(nets[spec.network.name], spec.key.seed) as engine:
            for v in spawned.traffic:
                engine.add_vehicle(v)
            boxes = engine.step()
            assert set(boxes.ids) == {v.id for v in spawned.traffic}, spec.id
            for v in spawned.traffic:
                assert engine.vehicle_speed(v.id) == pytest.approx(v.depart_speed, abs=1e-6)


def test_smoke_scenarios_build_and_run(tmp_path):
    for spec in SUITES["smoke"]:
        run = make_run(spec, tmp_path / spec.id)
        assert run.scenario_id == spec.id and run.steps == 50 and run.seed == spec.key.seed
        assert run.route_lanes[0] == spec.goal_lane and run.route_lanes[-1] == "after_0"
        assert run.goal_xy[0] > LANE_CHANGE_BEFORE
        modes = behaviour_modes(run.traffic)
        state = state_from_ego(run.ego_start.state(road_map_from_net(run.net_path)))
        with SumoEngine(run.net_path, run.seed) as engine:
            for v in run.traffic:
                engine.add_vehicle(v)
            engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id), state, run.vehicle)
            boxes = engine.step()
            for _ in range(10):
                state = state.copy()
                state[0] += 0.1 * state[3]
                engine.place_ego(state, run.vehicle)
                apply_behaviours(libsumo, state, run.vehicle, boxes, modes, 0.1)
                boxes = engine.step()
            assert engine.has_ego() and set(boxes.ids) == {v.id for v in run.traffic}
            assert np.all(np.hypot(boxes.vx, boxes.vy) >= 0.0) and np.all(boxes.x > 0.0)


def test_rectangles_intersect():
    unit = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    rotated = unit @ np.array([[np.cos(0.7), np.sin(0.7)], [-np.sin(0.7), np.cos(0.7)]])
    # The last one's bounding box overlaps the unit square; only its own edge normals separate them.
    others = np.stack([unit + [1.5, 0.0], unit + [2.5, 0.0], rotated + [2.3, 0.0], rotated + [2.2, 2.2]])
    np.testing.assert_array_equal(rectangles_intersect(unit, others), [True, False, True, False])


LANE_Y = {i: -(3 - i - 0.5) * 3.5 for i in range(3)}  # centrelines of edge ``before`` of the 3 -> 2 lane drop


def follower_speeds(net, mode: str, merging: bool, steps: int = 20) -> np.ndarray:
    """Speeds of a follower of ``mode`` in lane 1 while the ego in lane 0, 6 m ahead of its front bumper, drives at
    its speed heading 3 deg to the left (``merging``: its 3 s swept box reaches lane 1) or straight. The ego stays
    in lane 0 for these ``steps``, so SUMO's own car following never sees it as a leader."""
    v0 = 12.0
    heading = np.radians(3.0) if merging else 0.0
    state = np.array([40.0, LANE_Y[0], heading, v0, 0.0, 0.0, 0.0])
    follower = VehicleSpec("follower", ("before", "after"), 1, 40.0 - VEHICLE.rear_length - 6.0, v0,
                           vtype=behaviour_vtype(mode, VehicleTypeSpec(sigma=0.0, speed_dev=0.0)))
    modes = behaviour_modes([follower])
    speeds = []
    with SumoEngine(net, seed=0) as engine:
        engine.add_vehicle(follower)
        engine.add_ego(("before", "after"), state, VEHICLE)
        boxes = engine.step()
        for _ in range(steps):
            state = state.copy()
            state[0] += v0 * 0.1 * np.cos(heading)
            state[1] = min(state[1] + v0 * 0.1 * np.sin(heading), LANE_Y[0] + 0.4)  # drifts, stays in lane 0
            engine.place_ego(state, VEHICLE)
            apply_behaviours(libsumo, state, VEHICLE, boxes, modes, 0.1)
            boxes = engine.step()
            assert libsumo.vehicle.getLaneID("ego") == "before_0"
            speeds.append(engine.vehicle_speed("follower"))
    return np.array(speeds)


def test_cautious_follower_yields_to_a_merging_ego(nets):
    net = nets["lane_drop_3_2"]
    cautious = follower_speeds(net, CAUTIOUS, merging=True)
    assertive = follower_speeds(net, ASSERTIVE, merging=True)
    straight = follower_speeds(net, CAUTIOUS, merging=False)
    assert assertive.min() > 11.5  # it ignores the ego in the neighbour lane
    assert cautious.min() < assertive.min() - 2.0  # it brakes for the merging ego ...
    assert np.diff(cautious).min() >= -0.4 - 1e-6  # ... within YIELD_DECEL = 4 m/s^2
    assert straight.min() > 11.5  # an ego keeping its lane does not make it yield


def test_smoke_scenario_in_closed_loop_with_behaviours(tmp_path):
    """A whole smoke scenario (mixed behaviours: the per-step yield hook runs) in closed loop with PDM-Closed,
    including the SUMO-driver expert run, scored with the CLS metrics."""
    from interact.planning.pdm_closed import PDMClosedPlanner
    from interact.sim.engine import closed_loop
    from interact.sim.metrics import cls_score

    spec = next(s for s in SUITES["smoke"] if s.key.behaviour == "m")
    log = closed_loop(make_run(spec, tmp_path), PDMClosedPlanner())
    assert log.metadata["fallbacks"] == 0 and log.metadata["expert"] == "sumo_driver"
    assert len(log.ego) == spec.steps + 1
    terms = cls_score(log)
    assert 0.0 <= terms["score"] <= 1.0


# ---------------------------------------------------------------------------------------------- the 15 s suites
SPECIAL = ("merge", "unprotected-turn", "parked-vehicle", "jaywalker", "construction", "nominal")


@pytest.mark.parametrize("suite", SPECIAL)
def test_special_suites_have_thirty_scenarios_with_parseable_ids(suite):
    specs = SUITES[suite]
    assert len(specs) == 30 and len({s.id for s in specs}) == 30
    for spec in specs:
        assert spec.key.type == suite and spec.key.duration == 15.0 and spec.steps == 150
        assert parse_scenario_id(spec.id) == spec.key and scenario_spec(spec.id) == spec
        assert spec.id.endswith(f"-s{spec.key.seed}")  # the type's default duration is not written
    assert set(Counter(s.key.behaviour for s in specs)) == {"a", "c", "m"}
    assert set(Counter(s.key.density for s in specs)) == ({"m", "h"} if suite == "merge" else {"l", "m", "h"})
    others = {s.key.seed for name, group in SUITES.items() if name not in (suite, "demo") for s in group}
    assert not {s.key.seed for s in specs} & others  # every suite has its own seeds
    assert (len(specs[0].obstacle_ids) > 0) == (suite in ("parked-vehicle", "jaywalker", "construction"))
    with pytest.raises(ValueError, match="goal_lanes"):
        parse_scenario_id(f"{suite}-dl-oa-g{3}-s1")


def test_tuning_seeds_are_reserved_and_the_tune_suite_lives_on_them():
    tuning = {t: range(base + TUNING_SEED_OFFSET, base + TUNING_SEED_OFFSET + TUNING_SEED_RANGE)
              for t, base in SEED_BASE.items()}
    assert tuning["lane-change"] == range(2001, 2101) and tuning["nominal"] == range(2601, 2701)
    reported = {s.key.seed for name, specs in SUITES.items() if name != "tune" for s in specs}
    reserved = {seed for r in tuning.values() for seed in r}
    assert len(reserved) == 700 and not reported & reserved
    tune = SUITES["tune"]
    assert "tune" in SELECTION_SUITES and [s.id for s in tune] == list(tuning_scenario_ids())
    assert Counter(s.key.type for s in tune) == {"lane-change": 12, **dict.fromkeys(SPECIAL, 3)}
    assert all(s.key.seed in tuning[s.key.type] for s in tune) and len({s.key.seed for s in tune}) == len(tune)
    lanes = [s.key for s in tune if s.key.type == "lane-change"]
    assert Counter(k.density for k in lanes) == {"l": 4, "m": 4, "h": 4}
    assert Counter(k.behaviour for k in lanes) == {"a": 4, "c": 4, "m": 4}
    assert Counter(k.goal_lanes for k in lanes) == {1: 6, 2: 6}
    for kind in SPECIAL:
        keys = [s.key for s in tune if s.key.type == kind]
        assert {k.behaviour for k in keys} == {"a", "c", "m"}
        assert {k.density for k in keys} == ({"m", "h"} if kind == "merge" else {"l", "m", "h"})
    # A tuning scenario has the layout of the suite's scenario n, on its own seed.
    assert tuning_scenario_id("lane-change", 4) == SUITES["lane-change"][4].id.replace("-s5", "-s2005")
    assert scenario_spec(tuning_scenario_id("nominal", 99)).key.seed == 2700
    for bad in (("lane-change", 100), ("lane-change", -1), ("smoke", 0)):
        with pytest.raises(ValueError):
            tuning_scenario_id(*bad)


@pytest.mark.parametrize("suite", SPECIAL)
def test_special_scenarios_spawn_collision_free_and_sumo_inserts_them(suite, tmp_path):
    """Per lane: gaps of the density and inside the spawn range; parked vehicles clear of every platoon; SUMO
    inserts every vehicle in the first step with its drawn speed; the goal route is a successor chain from the goal
    lane to the goal point; the first scene validates strictly with the cones / pedestrians typed."""
    from interact.core.types import AgentType

    specs = SUITES[suite]
    for spec in specs[:3]:  # one per density
        spawned = spawn_traffic(spec)
        assert spawn_traffic(spec) == spawned and len({v.id for v in spawned.traffic}) == len(spawned.traffic)
        d = DENSITY_MAX_GAP[spec.key.density]
        lanes: dict[str, list[tuple[float, float, bool]]] = {}
        for v in spawned.traffic:
            lane = f"{v.route[0]}_{v.depart_lane}"
            lanes.setdefault(lane, []).append((v.depart_pos - v.vtype.length, v.depart_pos, v.parked))
        p = spec.ego_start.position
        lanes.setdefault(spec.ego_start.lane_id, []).append((p - VEHICLE.rear_length, p + VEHICLE.front_length, False))
        for lane, intervals in lanes.items():
            intervals.sort()
            gaps = np.array([b[0] - a[1] for a, b in zip(intervals[:-1], intervals[1:], strict=True)])
            assert np.all(gaps >= MIN_GAP), (spec.id, lane, gaps)
            platoon = [i for i, (_, _, parked) in enumerate(intervals) if not parked]
            inner = np.array([intervals[b][0] - intervals[a][1] for a, b in zip(platoon[:-1], platoon[1:], strict=True)
                              if b == a + 1])
            assert np.all(inner < d), (spec.id, lane, inner)
        run = make_run(spec, tmp_path / spec.id)
        road = road_map_from_net(run.net_path)
        for a, b in zip(run.route_lanes[:-1], run.route_lanes[1:], strict=True):
            assert b in road.lanes[a].successors
        assert run.route_lanes[0] == spec.goal_lane
        xy, arc = road.chain_polyline(run.route_lanes)
        s_goal, lateral = project_to_polyline(np.asarray(run.goal_xy)[None], xy, arc)
        assert abs(lateral[0]) < 0.05 and 0.0 < s_goal[0] < arc[-1]  # the goal lies on the route
        with SumoEngine(run.net_path, run.seed) as engine:
            for v in run.traffic:
                engine.add_vehicle(v)
            engine.add_ego(route_edges(run.route_lanes, run.ego_start.lane_id),
                           state_from_ego(run.ego_start.state(road)), run.vehicle)
            boxes = engine.step()
            assert set(boxes.ids) == {v.id for v in run.traffic}, spec.id
            for v in run.traffic:
                assert engine.vehicle_speed(v.id) == pytest.approx(v.depart_speed, abs=1e-6)
    from interact.bench.scenario_tools import first_scene

    scene = first_scene(specs[0]).validate()
    types = dict(zip(scene.agents.ids, scene.agents.types.tolist(), strict=True))
    for o in specs[0].statics:
        assert types[o.id] == AgentType.STATIC
    for p in specs[0].pedestrians:
        assert types[p.id] == AgentType.PEDESTRIAN
    for v in specs[0].parked:
        assert types[v.id] == AgentType.VEHICLE


def test_construction_cones_stand_inside_the_closed_lane_only():
    """The cones close lane 0 of ``work_zone_road`` (y in [-7, -3.5] for 3.5 m lanes) and leave lane 1 its full
    width: every cone's footprint lies inside lane 0 (suites version 4 put the zone's line 0.3 m into lane 1)."""
    from interact.sim.objects import CONE_SIZE
    from interact.sim.scenarios import construction_cones

    cones = construction_cones(3.5)
    y = np.array([c.y for c in cones])
    assert np.all(y - 0.5 * CONE_SIZE > -7.0) and np.all(y + 0.5 * CONE_SIZE < -3.5)
    assert y[0] < -6.0 and np.all(y[-5:] > -4.0)  # a taper from the right border to a line along the left one
