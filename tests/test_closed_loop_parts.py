"""Units of INTERACT's closed-loop default: rear-gap check, braking-aware forecast, curvature cap, re-timed previous
plan, lanes gained toward the route, and nuPlan's comfort metric shared by the planner and the metrics."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.comfort import comfort_signals, comfortable
from interact.core.dynamics import StateIndex
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.types import Agents, AgentType, Trajectory, VehicleParams
from interact.planning.anchors import AnchorConfig, curvature_speed_cap
from interact.planning.interact_planner import (
    bonus_target,
    lanes_gained,
    selection_tiers,
    shifted,
    static_ahead_on_lane,
)
from interact.planning.safety import rear_gap_ok, stops_inside_junction
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.scenes.synthetic import RoadSpec, Vehicle, make_scene


def _states(y_end: float, speed: float = 10.0, steps: int = 40) -> np.ndarray:
    """Ego rear-axle states (T+1, 7) driving east at ``speed`` from (0, 0), moving sideways to ``y_end`` over 3 s."""
    t = np.arange(steps + 1) * 0.1
    out = np.zeros((steps + 1, 7))
    out[:, 0] = speed * t
    out[:, 1] = y_end * np.clip(t / 3.0, 0.0, 1.0)
    out[:, StateIndex.SPEED] = speed
    return out


def test_rear_gap_check_blocks_a_cut_in_and_ignores_own_lane_followers():
    scene = make_scene(RoadSpec(num_lanes=2, length=300.0), 0, 100.0, 10.0, goal_lane=1)
    vehicle = scene.vehicle

    def agents_at(x: float, y: float, speed: float) -> Agents:
        h = 21
        return Agents(("a",), np.zeros(1, np.int8), np.array([4.8]), np.array([2.0]),
                      np.full((1, h), x), np.full((1, h), y), np.zeros((1, h)), np.full((1, h), speed),
                      np.zeros((1, h)), np.ones((1, h), bool))

    change = _states(3.5)[None]  # into the left lane
    keep = _states(0.0)[None]
    rear = -vehicle.rear_length  # the ego's rear bumper x at t = 0 (rear axle at x = 0)
    for x, y, speed, ok_change, ok_keep in (
        (rear - 4.0 - 2.4, 3.5, 10.0, False, True),   # 4 m behind in the target lane: too close
        (rear - 30.0 - 2.4, 3.5, 10.0, True, True),   # 30 m behind at the same speed: fine
        (rear - 12.0 - 2.4, 3.5, 20.0, False, True),  # 12 m behind closing at 10 m/s: would have to brake hard
        (rear - 4.0 - 2.4, 0.0, 10.0, True, True),    # the ego's own follower: its business
    ):
        agents = agents_at(x, y, speed)
        s = replace(scene, ego=replace(scene.ego, x=0.0, y=0.0, heading=0.0, speed=10.0), agents=agents)
        prediction = ConstantVelocityPredictor().predict(s, change, 40)
        assert rear_gap_ok(change, np.array([0]), prediction, s, vehicle)[0] == ok_change, (x, y, speed)
        assert rear_gap_ok(keep, np.array([0]), prediction, s, vehicle)[0] == ok_keep, (x, y, speed)


def test_rear_gap_check_measures_across_the_lane_not_the_angled_ego():
    """An ego angled 5 deg to its lane while it straightens after a merge: its own-lane follower 85 m behind at
    21 m/s is 7 m to the side in the ego's own frame. Measured across the lane it is the ego's follower, and
    driving on along the lane is no lane change."""
    scene = make_scene(RoadSpec(num_lanes=2, length=300.0), 0, 100.0, 10.0)
    vehicle = scene.vehicle
    h = 21
    agents = Agents(("a",), np.zeros(1, np.int8), np.array([4.8]), np.array([2.0]),
                    np.full((1, h), -85.0), np.full((1, h), 0.0), np.zeros((1, h)), np.full((1, h), 21.0),
                    np.zeros((1, h)), np.ones((1, h), bool))
    psi = np.deg2rad(5.0)
    along = _states(0.0, speed=6.5)  # straight on along the lane (+x), from an ego whose heading is psi
    along[0, StateIndex.HEADING] = psi
    s = replace(scene, ego=replace(scene.ego, x=0.0, y=0.0, heading=psi, speed=6.5), agents=agents)
    prediction = ConstantVelocityPredictor().predict(s, along[None], 40)
    assert not rear_gap_ok(along[None], np.array([0]), prediction, s, vehicle)[0]  # the ego's frame: blocked
    assert rear_gap_ok(along[None], np.array([0]), prediction, s, vehicle, lane_heading=0.0)[0]


def test_braking_forecast_extrapolates_only_braking_leaders_or_cars_beside_and_only_for_a_while():
    spec = RoadSpec(num_lanes=2, length=300.0)
    scene = make_scene(spec, 0, 50.0, 10.0, vehicles=[Vehicle(0, 80.0, 10.0), Vehicle(1, 80.0, 10.0)])
    a = scene.agents
    # Both cars slowed from 12 to 10 m/s over the last 0.5 s (4 m/s^2): the leader in the ego's lane keeps braking.
    vx = a.vx.copy()
    vx[:, -6:] = np.linspace(12.0, 10.0, 6)
    braking = replace(scene, agents=replace(a, vx=vx))
    forecast = ConstantVelocityPredictor(keep_braking=True, brake_duration=2.0)
    decel = forecast.braking(braking)
    assert decel[0] == pytest.approx(-4.0) and decel[1] == 0.0  # the car beside the ego is not its leader
    pred = forecast.predict(braking, np.zeros((1, 41, 7)), 40)
    speed = np.hypot(*pred.velocity[0, 0].T)
    np.testing.assert_allclose(speed[[0, 10, 20, 30, 40]], [10.0, 6.0, 2.0, 2.0, 2.0], atol=1e-9)
    travelled = pred.xy[0, 0, -1, 0] - pred.xy[0, 0, 0, 0]
    assert travelled == pytest.approx(10.0 * 2.0 - 0.5 * 4.0 * 4.0 + 2.0 * 2.0)
    plain = ConstantVelocityPredictor().predict(braking, np.zeros((1, 41, 7)), 40)
    np.testing.assert_allclose(plain.velocity[0, 0, -1], [10.0, 0.0])
    # With the beside zone the car braking in the neighbour lane keeps braking too; an oncoming car never does.
    beside = ConstantVelocityPredictor(keep_braking=True, beside_half_width=5.5)
    np.testing.assert_allclose(beside.braking(braking), [-4.0, -4.0])
    flipped = braking.agents.heading + np.array([[0.0], [np.pi]])
    oncoming = replace(braking, agents=replace(braking.agents, heading=flipped))
    np.testing.assert_allclose(beside.braking(oncoming), [-4.0, 0.0])


def test_curvature_cap_slows_for_a_turn_ahead_in_time():
    # 50 m straight, then a quarter circle of radius 10 m.
    straight = np.stack([np.linspace(0.0, 50.0, 26), np.zeros(26)], axis=-1)
    angle = np.linspace(-0.5 * np.pi, 0.0, 31)[1:]
    arc = np.stack([50.0 + 10.0 * np.cos(angle), 10.0 + 10.0 * np.sin(angle)], axis=-1)
    xy = np.concatenate([straight, arc])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    cfg = AnchorConfig()
    cap = curvature_speed_cap(xy, s, cfg)
    v_turn = min(np.sqrt(cfg.max_lateral_accel * 10.0), cfg.max_yaw_rate * 10.0)
    grid = np.arange(len(cap)) * 0.5
    in_turn = (grid > 56.0) & (grid < 62.0)
    assert np.all(cap[in_turn] <= v_turn * 1.05)
    # 30 m before the turn the cap allows slowing at curve_decel: v^2 = v_turn^2 + 2 b d.
    assert cap[np.searchsorted(grid, 20.0)] == pytest.approx(np.sqrt(v_turn**2 + 2 * cfg.curve_decel * 30.0), rel=0.1)
    assert np.all(np.isinf(curvature_speed_cap(xy, s, AnchorConfig.paper())))


def test_previous_plan_is_retimed_to_the_ego():
    poses = np.stack([np.arange(81) * 1.0, np.zeros(81), np.zeros(81)], axis=-1)  # 10 m/s east
    plan = Trajectory(poses, np.full(81, 10.0), np.zeros(81))
    # The ego lagged: it is at x = 0.6 instead of 1.0 one step later.
    out = shifted(plan, np.array([0.6, 0.0, 0.0]))
    np.testing.assert_allclose(out.poses[0], [0.6, 0.0, 0.0])
    np.testing.assert_allclose(out.poses[20, 0], 20.6)  # its clock restarts where the ego is, not at 21 m
    assert out.poses.shape == (81, 3) and out.poses[-1, 0] == pytest.approx(80.6)


@pytest.mark.parametrize("blend_steps, converges", [(0, True), (10, False)])
def test_an_unblended_previous_plan_lets_the_tracker_remove_a_lateral_offset(blend_steps, converges):
    """Cycle by cycle (re-time the kept plan to the ego, execute one tracker step), an ego 0.5 m beside its plan's
    path returns to it only when the plan is not blended onto the ego's pose: blended, every reference starts at
    the ego and the one command executed per cycle sees no error."""
    from interact.core.control import LQRConfig, track

    poses = np.stack([np.arange(121) * 1.0, np.zeros(121), np.zeros(121)], axis=-1)  # 10 m/s east along y = 0
    plan = Trajectory(poses, np.full(121, 10.0), np.zeros(121))
    state = np.array([0.0, 0.5, 0.0, 10.0, 0.0, 0.0, 0.0])
    for _ in range(40):
        plan = shifted(plan, state[:3], blend_steps)
        _, states = track(state, plan.poses[None, :81], VehicleParams(), LQRConfig(), num_steps=1, lags=True)
        state = states[0, 1]
    assert (abs(state[1]) < 0.15) == converges, state[1]


def test_lanes_gained_toward_the_route():
    scene = make_scene(RoadSpec(num_lanes=3, length=300.0), 0, 60.0, 10.0, goal_lane=2)
    here = scene.map.nearest_lane(np.array([scene.ego.x, scene.ego.y]))[0]
    left = scene.map.lanes[here].left
    far = scene.map.lanes[left].left
    np.testing.assert_array_equal(lanes_gained(scene, here, [here, left, far, None]), [0.0, 1.0, 2.0, 0.0])


def test_cones_on_the_route_lane_suspend_the_goal_lane_pull_and_red_light_boxes_do_not():
    """A construction zone: the ego passes cones in lane 1 while its route lane 0 is closed ahead by them."""
    spec = RoadSpec(num_lanes=2, length=300.0)
    cone = lambda s: Vehicle(0, s, 0.0, length=0.5, width=0.5, type=AgentType.STATIC)  # noqa: E731
    scene = make_scene(spec, 1, 60.0, 10.0, goal_lane=0, vehicles=[cone(120.0), cone(125.0)])
    here = scene.map.nearest_lane(np.array([scene.ego.x, scene.ego.y]))[0]
    route = scene.map.lanes[here].right
    assert route in scene.route.lane_ids and here not in scene.route.lane_ids
    assert static_ahead_on_lane(scene, route, 8.0) and not static_ahead_on_lane(scene, here, 8.0)
    assert bonus_target(scene, here, route, 8.0) is None  # no pull toward the cones
    assert bonus_target(scene, here, route, None) == route  # the switch off: the old pull
    assert not static_ahead_on_lane(scene, route, 2.0)  # beyond 30 m and 2 s at the limit: not yet closed
    passed = make_scene(spec, 1, 140.0, 10.0, goal_lane=0, vehicles=[cone(120.0), cone(125.0)])
    assert bonus_target(passed, here, route, 8.0) == route  # behind the ego the cones close nothing
    clear = make_scene(spec, 1, 60.0, 10.0, goal_lane=0)
    assert bonus_target(clear, here, route, 8.0) == route
    light = make_scene(spec, 1, 60.0, 10.0, goal_lane=0, vehicles=[cone(120.0)])
    light = replace(light, agents=replace(light.agents, ids=("signal:" + route,)))
    assert bonus_target(light, here, route, 8.0) == route  # a red light's stop box closes no lane


def test_comfort_is_one_definition_for_planner_and_metric():
    states = np.zeros((2, 60, 7))
    states[:, :, StateIndex.SPEED] = 10.0
    states[1, 30:, StateIndex.ACCEL] = -5.0  # braking harder than nuPlan's -4.05 m/s^2 from 3 s on
    signals = comfort_signals(states, 0.1, 1.5)
    assert signals["lon_jerk"].shape == (2, 60)
    np.testing.assert_array_equal(comfortable(states, 0.1, 1.5), [True, False])
    assert comfortable(states[1], 0.1, 1.5, first=0, last=20)  # the braking lies outside this window


def test_a_stop_inside_a_junction_connector_is_flagged_only_before_the_ego_enters():
    """Gap acceptance: of two plans from 10 m before a connector, the one that stops 5 m into it is flagged and the
    one that stops 3 m before its entry is not; once the ego is inside, no plan is (it has to drive out)."""
    width = np.full(2, 3.5)
    road = RoadMap({
        "in": Lane("in", np.array([[0.0, 0.0], [30.0, 0.0]]), width, 10.0, successors=("x",)),
        "x": Lane("x", np.array([[30.0, 0.0], [50.0, 0.0]]), width, 10.0, kind=LaneKind.CONNECTOR,
                  predecessors=("in",)),
    })
    vehicle = VehicleParams()

    def plan(x_start: float, x_stop: float) -> np.ndarray:
        states = np.zeros((41, 7))
        travel = np.minimum(np.linspace(0.0, 1.0, 41) * 2.0, 1.0)  # stopped for the second half
        rear = x_start + travel * (x_stop - x_start) - vehicle.rear_axle_to_center  # centre at x_start .. x_stop
        states[:, StateIndex.X] = rear
        states[:, StateIndex.SPEED] = np.where(travel < 1.0, 3.0, 0.0)
        return states

    before = 20.0  # the ego's centre 10 m before the connector
    flagged = stops_inside_junction(np.stack([plan(before, 35.0), plan(before, 27.0)]), road, vehicle)
    np.testing.assert_array_equal(flagged, [True, False])
    assert not stops_inside_junction(np.stack([plan(32.0, 40.0)]), road, vehicle).any()


def test_a_ttc_kept_only_by_braking_past_the_limit_earns_no_ttc_tier():
    """Strict selection's tiers: admissible with TTC kept 3, admissible 2, a positive discrete score 1, else 0; with
    ``ttc_max_decel`` a hard stop that keeps the TTC ranks with the admissible plans that do not, while one loses it."""
    admissible = np.array([True, True, True, False, False])
    ttc_kept = np.array([True, True, False, True, False])
    positive = np.array([True, True, True, True, False])
    min_accel = np.array([-2.0, -6.0, -1.0, -1.0, 0.0])  # candidate 1 keeps its TTC by braking at 6 m/s^2
    np.testing.assert_array_equal(selection_tiers(admissible, ttc_kept, positive, min_accel), [3, 3, 2, 1, 0])
    np.testing.assert_array_equal(selection_tiers(admissible, ttc_kept, positive, min_accel, 4.05), [3, 2, 2, 1, 0])
    # No admissible candidate loses the TTC: nothing is at stake, and braking hard (for a turn) keeps its tier.
    kept = np.array([True, True, True, True, False])
    np.testing.assert_array_equal(selection_tiers(admissible, kept, positive, min_accel, 4.05), [3, 3, 3, 1, 0])
