"""PDM-Closed baseline: IDM policy, proposals, selection, emergency brake, fallback, plan contract."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.dynamics import StateIndex, rollout, state_from_ego
from interact.core.geometry import box_corners, points_in_polygon, project_to_polyline
from interact.planning import pdm_closed
from interact.planning.paths import current_lane
from interact.planning.pdm_closed import (
    PDMClosedConfig,
    PDMClosedPlanner,
    box_distance,
    braking_fallback,
    forecast,
    generate_proposals,
    idm_acceleration,
    obstacles_from,
    proposal_paths,
)
from interact.scenes.synthetic import RoadSpec, Vehicle, make_scene

CFG = PDMClosedConfig()
EGO_FRONT = 4.049  # Pacifica rear axle -> front bumper [m]


def _proposals(scene, config=CFG):
    vehicle = scene.vehicle
    lane = current_lane(scene)
    targets = np.asarray(config.speed_limit_fractions) * scene.map.lanes[lane].speed_limit
    obstacles = obstacles_from(scene, forecast(scene, config, vehicle), vehicle)
    return generate_proposals(scene, proposal_paths(scene, lane, config), targets, obstacles, config, vehicle)


def _check_feasible(result, scene, max_accel=4.05 + 1e-9):
    traj = result.trajectory
    assert traj.poses.shape == (81, 3) and traj.speed.shape == (81,) and traj.acceleration.shape == (81,)
    assert traj.dt == pytest.approx(0.1) and traj.duration_s == pytest.approx(8.0)
    np.testing.assert_allclose(traj.poses[0], [scene.ego.x, scene.ego.y, scene.ego.heading], atol=1e-12)
    assert traj.speed.min() >= 0.0
    assert np.abs(traj.acceleration).max() <= max_accel
    # The controls reproduce the trajectory through the bicycle model, steering within its bound.
    states = rollout(state_from_ego(scene.ego), traj.controls, scene.vehicle)
    np.testing.assert_allclose(states[:, :3], traj.poses, atol=1e-9)
    assert np.abs(states[:, StateIndex.STEER]).max() <= np.pi / 3 + 1e-12


def _check_reference(result, scene):
    """A non-emergency plan is the selected proposal's IDM reference (tuplan_garage's output), tracked once by the
    closed-loop controller: path poses from the ego's projection, IDM speeds within the IDM's bounds."""
    traj = result.trajectory
    assert traj.poses.shape == (81, 3) and traj.speed.shape == (81,) and traj.acceleration.shape == (81,)
    assert traj.dt == pytest.approx(0.1) and traj.controls is None
    np.testing.assert_array_equal(traj.poses, result.extras["reference_poses"])
    np.testing.assert_array_equal(traj.speed, result.extras["idm_speed"][result.selected])
    assert traj.speed[0] == pytest.approx(scene.ego.speed) and traj.speed.min() >= 0.0
    assert -CFG.decel_max - 1e-9 <= traj.acceleration[1:].min() and traj.acceleration[1:].max() <= CFG.accel_max
    np.testing.assert_allclose(traj.speed[1:], traj.speed[:-1] + 0.1 * traj.acceleration[1:], atol=1e-9)


# ------------------------------------------------------------------------------------------------ IDM
def test_idm_free_road_converges_to_target_speed():
    v, v_target = np.array([0.0, 5.0, 14.0]), 10.0
    for _ in range(400):  # 40 s of forward Euler at dt = 0.1
        v = v + 0.1 * idm_acceleration(v, np.full(3, 1e9), np.zeros(3), v_target, CFG)
    np.testing.assert_allclose(v, v_target, atol=0.05)


def test_idm_uses_exponent_ten_and_clips():
    a = idm_acceleration(np.array(9.0), np.array(1e9), np.array(0.0), 10.0, CFG)
    assert float(a) == pytest.approx(CFG.accel_max * (1.0 - 0.9**10), rel=1e-6)
    assert float(idm_acceleration(np.array(20.0), np.array(1e9), np.array(0.0), 10.0, CFG)) == -CFG.decel_max
    assert float(idm_acceleration(np.array(0.0), np.array(1e9), np.array(0.0), 10.0, CFG)) == CFG.accel_max


def test_idm_stops_behind_a_stopped_vehicle_with_min_gap():
    scene = make_scene(ego_s=50.0, ego_speed=10.0, vehicles=[Vehicle(1, 90.0, 0.0)])
    props = _proposals(scene)
    assert props.poses.shape == (15, 81, 3) and props.speed.shape == (15, 81)
    veh = scene.agents
    rear_of_vehicle = veh.x[0, -1] - 0.5 * veh.length[0]
    for k in range(15):
        front = props.progress[k, -1] + 50.0 + EGO_FRONT  # paths start at x = 50 (segment 1)
        gap = rear_of_vehicle - front
        assert gap >= CFG.min_gap_to_lead_agent - 1e-6, (k, gap)
        assert props.speed[k].min() >= 0.0
        if props.target_speed[k] > 3.0:  # the slowest policy has not arrived after 8 s
            assert props.speed[k, -1] < 0.5
    assert np.abs(props.acceleration).max() <= CFG.decel_max + 1e-9


def test_proposals_are_paths_times_policies():
    props = _proposals(make_scene())
    np.testing.assert_array_equal(props.path_index, np.repeat([0, 1, 2], 5))
    np.testing.assert_allclose(props.target_speed, np.tile([3.0, 6.0, 9.0, 12.0, 15.0], 3))
    # Offset paths lie 1 m right / left of the centreline (ego lane y = 3.5).
    np.testing.assert_allclose(props.poses[[0, 5, 10], 1:, 1], [[3.5] * 80, [2.5] * 80, [4.5] * 80], atol=1e-9)
    # Free road: every policy approaches its own target.
    assert np.all(np.abs(props.speed[:, -1] - props.target_speed) < 1.0)


def test_box_distance_matches_geometry():
    # Two axis-aligned unit squares 3 m apart along x, then rotated copies, then overlapping / containing.
    d = box_distance(np.array([0.0, 0.0]), 0.0, 1.0, 1.0, np.array([4.0, 0.0]), 0.0, 1.0, 1.0)
    assert float(d) == pytest.approx(3.0)
    d = box_distance(np.array([0.0, 0.0]), 0.0, 1.0, 1.0, np.array([3.0, 3.0]), 0.0, 1.0, 1.0)
    assert float(d) == pytest.approx(np.hypot(2.0, 2.0))
    d = box_distance(np.array([0.0, 0.0]), 0.0, 2.0, 2.0, np.array([1.0 + np.sqrt(0.5), 0.0]), np.pi / 4, 1.0, 1.0)
    assert float(d) == pytest.approx(0.0, abs=1e-12)  # the diamond's vertex touches the square's face
    crossing = box_distance(np.array([0.0, 0.0]), 0.0, 10.0, 1.0, np.array([0.0, 0.0]), np.pi / 2, 10.0, 1.0)
    inside = box_distance(np.array([0.0, 0.0]), 0.3, 10.0, 5.0, np.array([0.5, 0.2]), 1.0, 1.0, 1.0)
    assert float(crossing) == 0.0 and float(inside) == 0.0


# ------------------------------------------------------------------------------------------------ planner
@pytest.fixture(scope="module")
def free_result():
    scene = make_scene(ego_speed=10.0)
    return scene, PDMClosedPlanner().plan(scene)


def test_plan_contract(free_result):
    scene, result = free_result
    assert not result.fell_back and result.error is None
    assert result.anchors.shape == (15, 41, 7) and result.refined.shape == (15, 41, 7)
    assert result.predictions is not None and result.predictions.horizon >= 80
    for name in ("no_collision", "drivable_area", "driving_direction", "progress", "ttc", "comfort", "total",
                 "time_to_collision_s"):
        assert result.scores[name].shape == (15,)
    assert result.selected == int(np.argmax(result.scores["total"]))
    assert set(result.timings_ms) == {"proposals", "prediction", "simulation", "scoring", "total"}
    _check_reference(result, scene)


def test_free_road_picks_the_fastest_centreline_proposal(free_result):
    _, result = free_result
    assert result.selected == 4  # centreline (path 0) x fraction 1.0
    assert result.extras["lateral_offsets"][result.selected] == 0.0
    assert result.extras["target_speeds"][result.selected] == pytest.approx(15.0)
    assert not result.extras["emergency_brake"]
    assert result.trajectory.speed[-1] > 14.0


def test_stopped_vehicle_ahead_brakes_without_collision():
    scene = make_scene(ego_s=50.0, ego_speed=10.0, vehicles=[Vehicle(1, 95.0, 0.0)])
    result = PDMClosedPlanner().plan(scene)
    assert not result.fell_back and not result.extras["emergency_brake"]
    _check_reference(result, scene)
    traj, a = result.trajectory, scene.agents
    assert traj.speed[-1] < 0.5
    heading = traj.poses[:, 2]
    centre = traj.poses[:, :2] + scene.vehicle.rear_axle_to_center * np.stack([np.cos(heading), np.sin(heading)], -1)
    gap = box_distance(centre, heading, scene.vehicle.length, scene.vehicle.width,
                       a.current_xy()[0], a.heading[0, -1], a.length[0], a.width[0])
    assert gap.min() >= CFG.min_gap_to_lead_agent - 0.05  # the IDM stops s_0 behind it
    assert result.scores["no_collision"][result.selected] == 1.0


@pytest.mark.parametrize("ego_speed, expected", [(4.0, True), (10.0, False)])
def test_emergency_brake_only_at_low_speed(ego_speed, expected):
    # A stopped vehicle 0.5 m ahead of the front bumper: every proposal hits it within 2 s.
    scene = make_scene(ego_s=50.0, ego_speed=ego_speed, vehicles=[Vehicle(1, 50.0 + EGO_FRONT + 0.5 + 2.4, 0.0)])
    result = PDMClosedPlanner().plan(scene)
    assert not result.fell_back
    assert result.scores["time_to_collision_s"][result.selected] <= 2.0
    assert result.extras["emergency_brake"] is expected
    if expected:
        _check_feasible(result, scene)
        traj = result.trajectory
        assert traj.acceleration[1:].min() == pytest.approx(-CFG.emergency_decel)
        assert traj.speed[10:].max() == 0.0  # standstill after 4 / 4.05 s < 1 s


def test_oncoming_vehicle_at_low_speed_triggers_emergency_brake():
    scene = make_scene(ego_s=50.0, ego_speed=3.0, vehicles=[Vehicle(1, 70.0, -8.0)])
    result = PDMClosedPlanner().plan(scene)
    assert result.extras["emergency_brake"] and not result.fell_back


def test_same_scene_same_plan(free_result):
    scene, first = free_result
    second = PDMClosedPlanner().plan(scene)
    np.testing.assert_array_equal(first.trajectory.poses, second.trajectory.poses)
    np.testing.assert_array_equal(first.anchors, second.anchors)
    for name, values in first.scores.items():
        np.testing.assert_array_equal(values, second.scores[name])


@pytest.mark.parametrize("ego_s", [150.0, 161.0])
def test_lane_drop_where_the_ego_lane_ends_never_raises(ego_s):
    # Lane 0 ends at 160 m; at 161 m the rear axle is already past its end.
    scene = make_scene(RoadSpec(drop_at=160.0), ego_lane=0, ego_s=ego_s, ego_speed=10.0, goal_lane=1)
    result = PDMClosedPlanner().plan(scene)
    assert not result.fell_back, result.error
    # The path ends with the lane (the free-road leader at its end), so the IDM stops there.
    _check_reference(result, scene)
    assert result.trajectory.speed[-1] < 0.5


def test_internal_error_falls_back_to_braking(monkeypatch):
    scene = make_scene(ego_speed=10.0)

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(pdm_closed, "generate_proposals", broken)
    result = PDMClosedPlanner().plan(scene)
    assert result.fell_back and "boom" in result.error
    _check_feasible(result, scene)
    assert np.all(np.diff(result.trajectory.speed) <= 1e-9)


def test_braking_fallback_follows_the_lane_with_bounded_deceleration():
    scene = make_scene(RoadSpec(radius=150.0), ego_lane=1, ego_s=30.0, ego_speed=12.0)
    traj = braking_fallback(scene, scene.vehicle, steps=80, decel=3.0)
    assert traj.poses.shape == (81, 3)
    assert traj.speed.min() >= 0.0 and traj.speed[-1] < 0.2
    assert traj.acceleration.min() >= -1.05 * 3.0 and traj.acceleration.max() <= 1e-9  # LQR overshoot
    lane = scene.map.lanes[current_lane(scene)]
    xy, s = scene.map.chain_polyline([lane.id, *lane.successors])
    _, lateral = project_to_polyline(traj.poses[:, :2], xy, s)
    assert np.abs(lateral).max() < 0.3  # the ego starts with zero steering on the bend
    corners = box_corners(traj.poses[-1, :2], traj.poses[-1, 2], 1.0, 1.0)
    assert points_in_polygon(corners, lane.polygon).all() or points_in_polygon(
        corners, scene.map.lanes[lane.successors[0]].polygon).all()


@pytest.mark.parametrize("speed, accel", [(12.0, 0.0), (15.0, 1.0)])
def test_a_jerk_limited_stop_executes_within_the_comfort_bounds_where_the_step_does_not(speed, accel):
    """The tracker's actuator lags make a 4.05 m/s^2 step overshoot nuPlan's -4.05 bound; the same stop ramped in at
    6 m/s^3 from the current acceleration to 3.8 m/s^2 stays within every comfort bound, and stops."""
    from interact.core.comfort import comfortable
    from interact.core.control import LQRConfig, track

    scene = make_scene(RoadSpec(length=400.0), ego_lane=1, ego_s=30.0, ego_speed=speed)
    scene = replace(scene, ego=replace(scene.ego, acceleration=accel))
    step, ramp = pdm_closed.braking_fallbacks(scene, scene.vehicle, 80, (4.05, 3.8), jerks=(np.inf, 6.0))
    reference = pdm_closed._braking_speeds(speed, 3.8, 80, accel, 6.0)
    np.testing.assert_allclose(np.diff(reference[:8]) / 0.1, [-0.6, -1.2, -1.8, -2.4, -3.0, -3.6, -3.8])
    state0 = state_from_ego(scene.ego)
    past = np.tile(state0, (20, 1))  # 2 s at this speed and acceleration before the stop
    past[:, 0] -= scene.ego.speed * 0.1 * np.arange(20, 0, -1)
    executed = {}
    for name, traj in (("step", step), ("ramp", ramp)):
        _, states = track(state0, traj.poses[None], scene.vehicle, LQRConfig(), num_steps=80, lags=True)
        executed[name] = np.concatenate([past, states[0]])
    ok = {name: bool(comfortable(x, 0.1, scene.vehicle.rear_axle_to_center, 7, -7)) for name, x in executed.items()}
    assert ok == {"step": False, "ramp": True}
    assert executed["ramp"][-1, StateIndex.SPEED] < 0.3


def test_scene_without_agents_and_speed_limit_switch():
    scene = make_scene(vehicles=[])
    assert scene.agents.num == 0
    config = replace(CFG, score=replace(CFG.score, use_speed_limit=True))
    for planner in (PDMClosedPlanner(), PDMClosedPlanner(config)):
        result = planner.plan(scene)
        assert not result.fell_back, result.error
        assert result.selected == 4
        _check_reference(result, scene)


def test_braking_fallback_without_a_lane_brakes_straight(monkeypatch):
    scene = make_scene(ego_speed=8.0)

    def no_lane(_scene):
        raise KeyError("no lane")

    monkeypatch.setattr(pdm_closed, "current_lane", no_lane)
    traj = braking_fallback(scene, scene.vehicle, steps=80, decel=3.0)
    np.testing.assert_allclose(traj.speed, np.maximum(8.0 - 0.3 * np.arange(81), 0.0), atol=1e-12)
    np.testing.assert_allclose(traj.poses[:, 1:], [[scene.ego.y, 0.0]] * 81)  # straight along the heading


def test_forecast_ignores_objects_beyond_the_map_radius():
    scene = make_scene(ego_s=50.0, vehicles=[Vehicle(1, 80.0, 5.0), Vehicle(1, 120.0, 5.0), Vehicle(0, 40.0, 5.0)])
    prediction = forecast(scene, CFG, scene.vehicle)
    assert prediction.horizon == 80 and prediction.num_anchors == 1
    np.testing.assert_array_equal(prediction.valid[0, :, 0], [True, False, True])


def test_closed_loop_stops_behind_a_parked_car_and_stays_stopped():
    # nuPlan's two-stage controller (PlannerDriver: LQR + bicycle with actuator lags) tracks each plan one step.
    # Tracking a tracked rollout lagged the IDM twice and ran into the car from 35 m at 8.4 m/s.
    from interact.core.dynamics import center_xy
    from interact.core.types import Agents, AgentType, Route
    from interact.scenes.synthetic import build_road, lane_ids_along
    from interact.sim.engine import PlannerDriver

    spec = RoadSpec(num_lanes=1, length=300.0, speed_limit=15.0)
    road, vehicle = build_road(spec), make_scene().vehicle
    x_car = 20.0 + EGO_FRONT + 35.0 + 2.25
    full = np.ones((1, 10))
    parked = Agents(("parked",), np.array([AgentType.VEHICLE], np.int8), np.array([4.5]), np.array([2.0]),
                    x_car * full, 0 * full, 0 * full, 0 * full, 0 * full, full.astype(bool))
    driver = PlannerDriver(PDMClosedPlanner(), road, Route(lane_ids_along(spec, road, 0)), vehicle)
    state, gaps, speeds = np.array([20.0, 0.0, 0.0, 8.4, 0.0, 0.0, 0.0]), [], []
    for t in range(150):
        state = driver.step(state, parked, t)
        gaps.append(float(box_distance(center_xy(state, vehicle), state[2], vehicle.length, vehicle.width,
                                       np.array([x_car, 0.0]), 0.0, 4.5, 2.0)))
        speeds.append(state[StateIndex.SPEED])
    assert min(gaps) > 0.5  # s_0 = 1 m less the tracker's stopping tail (nuPlan's 0.5 / s stop controller)
    assert max(speeds[-30:]) <= 0.05  # at a standstill (nuPlan's stopped speed) for the last 3 s
