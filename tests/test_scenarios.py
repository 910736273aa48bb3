"""Scenario suites and behaviour modes: ids, suite spread, collision-free deterministic spawning that SUMO inserts
as drawn, smoke scenarios running in SUMO, cautious agents yielding to a merging ego."""

from collections import Counter

import libsumo
import numpy as np
import pytest

from interact.core.dynamics import state_from_ego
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
    SUITES,
    make_run,
    parse_scenario_id,
    scenario_id,
    scenario_spec,
    spawn_traffic,
)
from interact.sim.sumo_map import road_map_from_net

ALL_SPECS = SUITES["lane-change"] + SUITES["smoke"]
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
    for bad in ("lane-change-dx-oa-g1-s1", "merge-dl-oa-g1-s1", "lane-change-dl-oa-g3-s1", "lane-change-dl-oa"):
        with pytest.raises(ValueError, match="scenario id"):
            parse_scenario_id(bad)


def test_lane_change_suite_spread():
    suite = SUITES["lane-change"]
    assert len(suite) == 30 and len({s.id for s in suite}) == 30
    assert len({s.key.seed for s in ALL_SPECS}) == len(ALL_SPECS)
    assert Counter(s.key.density for s in suite) == {"l": 10, "m": 10, "h": 10}
    assert Counter(s.key.behaviour for s in suite) == {"a": 10, "c": 10, "m": 10}
    for d in "lmh":
        per = [s for s in suite if s.key.density == d]
        assert Counter(s.key.goal_lanes for s in per) == {1: 5, 2: 5}
        assert set(Counter(s.key.behaviour for s in per).values()) <= {3, 4}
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
            assert rear.min() >= spec.traffic.start and front.max() <= spec.traffic.ends[i]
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
