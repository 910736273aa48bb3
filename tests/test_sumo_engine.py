"""The closed-loop SUMO engine: conversions, SUMO placement, a closed-loop smoke run, reactivity, determinism."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from interact.core.types import VehicleParams
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.sim.engine import (
    EGO_ID,
    AgentBoxes,
    AgentHistory,
    EgoStart,
    ScenarioRun,
    SumoEngine,
    VehicleSpec,
    closed_loop,
    front_from_rear_axle,
    heading_from_sumo_angle,
    rear_axle_from_front,
    route_edges,
    sumo_angle_from_heading,
)
from interact.sim.log import RunLog
from interact.sim.metrics import cls_score
from interact.sim.network import build_network, lane_drop_highway
from interact.sim.sumo_map import road_map_from_net

LANE_WIDTH = 3.5
ROUTE = ("before", "after")


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    return build_network(lane_drop_highway(), tmp_path_factory.mktemp("net"))


def lane_chain(net_path, start: str) -> tuple[str, ...]:
    road = road_map_from_net(net_path)
    chain = [start]
    while road.lanes[chain[-1]].successors:
        chain.append(road.lanes[chain[-1]].successors[0])
    return tuple(chain)


def lane_y(index: int) -> float:
    """Centreline y [m] of lane ``index`` of the 3-lane edge ``before`` (lanes lie right of the x axis)."""
    return -(2 - index + 0.5) * LANE_WIDTH


def test_angle_conversion_round_trips():
    heading = np.linspace(-np.pi, np.pi, 37, endpoint=False)
    angle = sumo_angle_from_heading(heading)
    assert np.all((angle >= 0) & (angle < 360))
    np.testing.assert_allclose(heading_from_sumo_angle(angle), heading, atol=1e-12)
    # SUMO: 0 deg = north (+y), 90 deg = east (+x), clockwise.
    np.testing.assert_allclose(sumo_angle_from_heading(np.array([0.0, np.pi / 2, -np.pi / 2])), [90.0, 0.0, 180.0])


def test_position_conversion_round_trips():
    params = VehicleParams()
    for heading in (0.0, 1.0, -2.5):
        fx, fy = front_from_rear_axle(3.0, -4.0, heading, params)
        assert np.hypot(fx - 3.0, fy + 4.0) == pytest.approx(params.front_length)
        np.testing.assert_allclose(rear_axle_from_front(fx, fy, heading, params), (3.0, -4.0), atol=1e-12)


def test_route_edges_skip_internal_lanes():
    assert route_edges(("before_1", ":drop_0_0", "after_0"), "before_2") == ("before", "after")


def test_sumo_places_the_ego_and_reports_boxes(net):
    params = VehicleParams()
    state = np.array([50.0, lane_y(1) + 0.4, 0.05, 15.0, 0.0, 0.0, 0.0])
    with SumoEngine(net, seed=0) as engine:
        engine.add_vehicle(VehicleSpec("car", ROUTE, depart_lane=2, depart_pos=30.0, depart_speed=10.0))
        engine.add_ego(ROUTE, state, params)
        boxes = engine.step()
        # The ego is where it was put (rear axle, heading) and is not among the agents.
        np.testing.assert_allclose(engine.ego_state(params)[:3], state[:3], atol=1e-6)
        assert boxes.ids == ("car",)
        # Front bumper at depart_pos -> the centre half a length behind it, heading along +x, speed as vx.
        np.testing.assert_allclose([boxes.x[0], boxes.y[0], boxes.heading[0]], [30.0 - 2.25, lane_y(2), 0.0],
                                   atol=1e-6)
        np.testing.assert_allclose([boxes.vx[0], boxes.vy[0], boxes.length[0], boxes.width[0]], [10.0, 0, 4.5, 1.8])
        with pytest.raises(RuntimeError, match="already open"), SumoEngine(net):
            pass


def test_history_marks_steps_before_an_agent_existed_invalid():
    history = AgentHistory(steps=3)

    def frame(ids, x):
        n = len(ids)
        return AgentBoxes(tuple(ids), np.full(n, 4.0), np.full(n, 2.0), np.asarray(x, float), np.zeros(n),
                          np.zeros(n), np.ones(n), np.zeros(n))

    for t in range(4):
        history.push(frame(["a", "b"] if t >= 2 else ["a"], [t, 10 + t] if t >= 2 else [t]))
    agents = history.agents()
    assert agents.ids == ("a", "b")
    np.testing.assert_array_equal(agents.x, [[1, 2, 3], [0, 12, 13]])
    np.testing.assert_array_equal(agents.valid, [[True, True, True], [False, True, True]])


def smoke_run(net, seed=1, steps=50, expert=True) -> RunLog:
    traffic = (
        VehicleSpec("lead", ROUTE, depart_lane=1, depart_pos=80.0, depart_speed=18.0),
        VehicleSpec("left_back", ROUTE, depart_lane=2, depart_pos=30.0, depart_speed=20.0),
        VehicleSpec("left_front", ROUTE, depart_lane=2, depart_pos=70.0, depart_speed=20.0),
    )
    run = ScenarioRun(net, traffic, EgoStart("before_1", 40.0, 20.0), lane_chain(net, "before_1"), steps, seed=seed)
    return closed_loop(run, PDMClosedPlanner(), expert=expert)


def test_closed_loop_smoke_run(net, tmp_path):
    log = smoke_run(net)
    assert log.num_steps == 51
    assert log.agents.ids == ("lead", "left_back", "left_front")
    assert log.agents.valid.all()
    assert log.ego[-1, 0] - log.ego[0, 0] > 50.0  # ~5 s at ~20 m/s
    assert log.metadata["expert"] == "sumo_driver" and log.expert.shape == (51, 7)
    assert log.expert[-1, 0] > log.expert[0, 0] + 50.0
    assert log.metadata["fallbacks"] == 0
    loaded = RunLog.load(log.save(tmp_path / "run"))
    np.testing.assert_array_equal(loaded.ego, log.ego)
    score = cls_score(loaded)
    assert 0.0 <= score["score"] <= 1.0
    assert score["no_ego_at_fault_collisions"] == 1.0


def test_same_seed_same_log(net):
    a, b = smoke_run(net, seed=3, steps=30), smoke_run(net, seed=3, steps=30)
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.expert, b.expert)
    for name in ("x", "y", "heading", "vx", "vy", "valid"):
        np.testing.assert_array_equal(getattr(a.agents, name), getattr(b.agents, name))
    # The seed matters: SUMO draws each driver's speed factor from it.
    assert not np.array_equal(a.agents.vx, smoke_run(net, seed=4, steps=30).agents.vx)


def follower_speeds(net, cut_in: bool, steps: int = 40) -> np.ndarray:
    """Speeds of a SUMO follower in lane 1 while the externally placed ego drives at 15 m/s in lane 0 ahead of it
    (cutting into lane 1 over 2 s when ``cut_in``). The ego is on the right: SUMO's drivers do not overtake on the
    right at highway speed, so an ego ahead on the left would slow the follower without any cut-in."""
    params = VehicleParams()
    y0, y1 = lane_y(0), lane_y(1)
    state = np.array([45.0, y0, 0.0, 15.0, 0.0, 0.0, 0.0])
    speeds = []
    with SumoEngine(net, seed=0) as engine:
        engine.add_vehicle(VehicleSpec("follower", ROUTE, depart_lane=1, depart_pos=30.0, depart_speed=20.0))
        engine.add_ego(ROUTE, state, params)
        engine.step()
        for t in range(steps):
            state = state.copy()
            state[0] += 15.0 * 0.1
            state[1] = y0 + (y1 - y0) * min(1.0, (t + 1) / 20) if cut_in else y0
            engine.place_ego(state, params)
            engine.step()
            assert engine.has_ego()
            speeds.append(engine.vehicle_speed("follower"))
            assert EGO_ID not in engine.boxes().ids
    return np.array(speeds)


def test_follower_reacts_to_the_placed_ego_cutting_in(net):
    free, cut = follower_speeds(net, cut_in=False), follower_speeds(net, cut_in=True)
    assert np.diff(free).min() > -0.1  # nothing ahead in its lane: it never brakes
    assert np.diff(cut).min() < -0.5  # it brakes for the ego (> 5 m/s^2 at DT = 0.1 s) ...
    assert (free - cut).max() > 3.0  # ... and is clearly slower than without the cut-in


# ---------------------------------------------------------------------------------------------- scripted objects, goal
class RecordingConstantSpeed:
    """Drives straight on at the start speed; keeps every scene it is given."""

    name = "recording-constant-speed"

    def __init__(self):
        from interact.bench.sim_overhead import ConstantSpeedPlanner

        self.inner, self.scenes = ConstantSpeedPlanner(), []

    def plan(self, scene):
        self.scenes.append(scene)
        return self.inner.plan(scene)


@pytest.fixture(scope="module")
def road_net(tmp_path_factory):
    from interact.sim.network import two_way_road

    return build_network(two_way_road(), tmp_path_factory.mktemp("two_way"))


def test_jaywalker_is_released_within_50_m_and_is_a_pedestrian(road_net):
    from interact.core.types import AgentType
    from interact.sim.objects import Jaywalker, StaticObject

    walker = Jaywalker("walker", (120.0, -5.0), (120.0, 5.0))
    cone = StaticObject("cone", 60.0, 1.75)
    run = ScenarioRun(road_net, (), EgoStart("east_0", 20.0, 10.0), ("east_0",), 80, statics=(cone,),
                      pedestrians=(walker,))
    planner = RecordingConstantSpeed()
    log = closed_loop(run, planner, expert=False)
    params = VehicleParams()
    centre_x = log.ego[:, 0] + params.rear_axle_to_center
    col = log.agents.ids.index("walker")
    moved = np.flatnonzero(log.agents.y[:, col] > -5.0 + 1e-9)
    released = int(moved[0]) - 1  # released at step t, it has walked one step at t + 1
    assert 120.0 - centre_x[released] <= 50.0 < 120.0 - centre_x[released - 1]
    assert log.agents.y[-1, col] == pytest.approx(-5.0 + 1.3 * 0.1 * (len(log.ego) - 1 - released), abs=1e-6)
    assert log.agents.types[col] == AgentType.PEDESTRIAN and log.agents.types[log.agents.ids.index("cone")] == \
        AgentType.STATIC
    scene = planner.scenes[-1].validate()
    types = dict(zip(scene.agents.ids, scene.agents.types.tolist(), strict=True))
    assert types == {"walker": AgentType.PEDESTRIAN, "cone": AgentType.STATIC}
    assert scene.agents.vy[scene.agents.ids.index("walker"), -1] == pytest.approx(1.3)
    # SUMO has the pedestrian where the script put it.
    with SumoEngine(road_net) as engine:
        from interact.sim.objects import SceneObjects

        objects = SceneObjects(pedestrians=(walker,))
        engine.add_objects(objects)
        engine.step()
        for t in range(5):
            objects.update(engine.traci, np.array([100.0, -1.75]), t)
            engine.step()
        x, y = engine.traci.person.getPosition("walker")
        assert (x, y) == pytest.approx((120.0, -5.0 + 1.3 * 0.1 * 5), abs=1e-6)


def test_sumo_driver_brakes_for_the_crossing_jaywalker(road_net):
    """The expert run: SUMO's driver as the ego stops for the pedestrian on its lane."""
    from interact.sim.engine import expert_run
    from interact.sim.objects import Jaywalker

    walker = Jaywalker("walker", (80.0, -5.0), (80.0, 5.0))
    run = ScenarioRun(road_net, (), EgoStart("east_0", 20.0, 13.0), ("east_0",), 80, pedestrians=(walker,))
    states = expert_run(run, road_map_from_net(road_net))
    assert states[:, 3].min() < 5.0  # it brakes hard for the walker in front of it


def test_run_ends_early_at_the_goal(road_net):
    from interact.sim.engine import expert_run

    run = ScenarioRun(road_net, (), EgoStart("east_0", 20.0, 10.0), ("east_0",), 100, goal_xy=(100.0, -1.75))
    log = closed_loop(run, RecordingConstantSpeed())
    centre_x = log.ego[:, 0] + VehicleParams().rear_axle_to_center
    step = log.metadata["goal_reached_step"]
    assert step == len(log.ego) - 1 < 100  # the last logged step is the first at the goal
    assert centre_x[-1] >= 100.0 - 0.1 > centre_x[-2]
    expert = expert_run(run, road_map_from_net(road_net))
    assert log.metadata["expert_goal_reached_step"] == len(expert) - 1 < 100
    assert len(log.agents.valid) == len(log.ego)
    # Without a goal it runs the whole duration.
    free = closed_loop(dataclasses.replace(run, goal_xy=None, steps=30), RecordingConstantSpeed(), expert=False)
    assert len(free.ego) == 31 and free.metadata["goal_reached_step"] is None


def test_parked_vehicle_stays_and_sumo_overtakes_it_through_the_oncoming_lane(road_net):
    from interact.sim.engine import expert_run

    parked = VehicleSpec("parked", ("east",), 0, 80.0, 0.0, parked=True)
    run = ScenarioRun(road_net, (parked,), EgoStart("east_0", 20.0, 10.0), ("east_0",), 150)
    road = road_map_from_net(road_net)
    states = expert_run(run, road)
    assert states[-1, 0] > 100.0  # the expert got past it ...
    assert states[:, 1].max() > 0.5  # ... through the oncoming lane (y > 0)
    log = closed_loop(dataclasses.replace(run, steps=20), RecordingConstantSpeed(), expert=False)
    col = log.agents.ids.index("parked")
    assert np.ptp(log.agents.x[:, col]) == 0.0 and np.all(log.agents.speed[:, col] == 0.0)



# A segfault in libsumo kills the interpreter, so these cases run in a subprocess. Each moves the ego off its lane along
# the path of a scenario that crashed libsumo 1.28 (engine module docstring: the ego taken off the network while it
# overhangs a lane border and still reaches back onto the previous lane), with one SUMO car on the road, and prints
# the ego's SUMO lane after every step. "work-zone" segfaults without the fix; "lane-drop" then leaves the network
# (the crash of its scenario also needed that run's traffic history). Case: network, the car's (route, lane,
# position), the ego's route, its first rear-axle pose (x, y, heading), its heading change per step down to
# -0.65 rad and its step length [m].
_OFF_NET_CASE = """
import sys
import numpy as np
from interact.core.types import VehicleParams
from interact.sim.engine import EGO_ID, SumoEngine, VehicleSpec
from interact.sim.network import build_network, lane_drop_highway, work_zone_road

CASES = {
    # From the right lane of "before" into the start of the zone, whose right lane is closed to SUMO's cars.
    "work-zone": (work_zone_road(name="work_zone"), (("before", "zone", "after"), 1, 40.0), ("before", "zone", "after"),
                  (146.36, -2.73, -0.40), -0.015, 0.6),
    # From lane 2 of "before" across the lane drop, off the road's right edge.
    "lane-drop": (lane_drop_highway(4, 2, 200.0, 300.0, name="lane_drop"), (("before", "after"), 3, 100.0),
                  ("before", "after"), (193.92, -3.76, -0.29), -0.03, 0.37),
}
spec, (car_route, car_lane, car_pos), route, (x, y, heading), turn, step = CASES[sys.argv[1]]
vehicle = VehicleParams()
with SumoEngine(build_network(spec, sys.argv[2])) as engine:
    engine.add_vehicle(VehicleSpec("car", car_route, car_lane, car_pos, 5.0))
    engine.add_ego(route, np.array([x, y, heading, 6.0, 0.0, 0.0, 0.0]), vehicle)
    engine.step()
    for _ in range(30):
        heading = max(heading + turn, -0.65)
        x, y = x + step * np.cos(heading), y + step * np.sin(heading)
        engine.place_ego(np.array([x, y, heading, 6.0, 0.0, 0.0, 0.0]), vehicle)
        engine.step()
        print(engine.traci.vehicle.getLaneID(EGO_ID), flush=True)
"""


@pytest.mark.parametrize("case", ["work-zone", "lane-drop"])
def test_moving_the_ego_off_its_lane_does_not_crash_sumo(case, tmp_path):
    proc = subprocess.run([sys.executable, "-c", _OFF_NET_CASE, case, str(tmp_path)], capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 0, f"exit {proc.returncode} (-11: SUMO segfaulted)\n{proc.stdout}\n{proc.stderr}"
    lanes = proc.stdout.split()
    assert len(lanes) == 30
    assert all(lanes), f"the ego left SUMO's network: {lanes}"
    if case == "work-zone":  # SUMO has the ego in the closed lane it drives in (EGO_CLASS)
        assert "zone_0" in lanes, lanes
