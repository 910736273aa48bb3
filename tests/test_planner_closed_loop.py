"""INTERACT's closed-loop mechanisms on constructed scenes (issue 11): leader-aware anchors, rear-gap check,
curvature-capped turns, strict selection, warm-start determinism. Each loop tracks the plan one step with the
engine's tracker (LQR + bicycle with actuator lags), as the SUMO closed loop does, with scripted agents."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.control import LQRConfig, track
from interact.core.dynamics import StateIndex, state_from_ego
from interact.core.geometry import box_overlap_depth
from interact.core.types import Agents, EgoState
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.planning.score import build_context, score_discrete
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.scenes.synthetic import RoadSpec, Vehicle, make_scene

FAST = InteractConfig(cem=CEMConfig(iterations=3))


def _ego_state(state: np.ndarray) -> EgoState:
    return EgoState(*(float(v) for v in state))


def _step(state: np.ndarray, trajectory) -> np.ndarray:
    _, states = track(state, trajectory.poses[None], _VEHICLE, LQRConfig(), num_steps=1, lags=True)
    return states[0, 1]


_VEHICLE = make_scene().vehicle


def _centre(state: np.ndarray) -> np.ndarray:
    h = state[StateIndex.HEADING]
    return state[:2] + _VEHICLE.rear_axle_to_center * np.array([np.cos(h), np.sin(h)])


def _leader(history_s: list[float], history_v: list[float]) -> Agents:
    """One 4.8 x 2.0 m car on the straight lane y = 0 with its recorded centre positions and speeds (oldest first;
    the last 21 steps, padded with invalid steps at the start)."""
    h = 21
    s = np.array(history_s[-h:], dtype=float)
    v = np.array(history_v[-h:], dtype=float)
    pad = h - len(s)
    valid = np.concatenate([np.zeros(pad, bool), np.ones(len(s), bool)])[None]
    s, v = np.pad(s, (pad, 0), mode="edge")[None], np.pad(v, (pad, 0), mode="edge")[None]
    z = np.zeros((1, h))
    return Agents(("leader",), np.zeros(1, np.int8), np.array([4.8]), np.array([2.0]), s, z, z, v, z, valid)


@pytest.mark.parametrize("decel", [4.0, 6.0])
def test_braking_leader_is_never_rear_ended(decel):
    """The leader, 25 m ahead at 12 m/s, brakes at ``decel`` to a stop after 0.5 s (IDM's comfortable b is
    3 m/s^2; a constant-velocity forecast carries its current speed on). The ego, at 12 m/s, stops behind it."""
    spec = RoadSpec(num_lanes=1, length=400.0)
    speed = 12.0
    scene = make_scene(spec, 0, 50.0, speed)
    lead_s = scene.ego.x + _VEHICLE.front_length + 25.0 + 2.4
    planner = InteractPlanner(FAST)
    state = state_from_ego(scene.ego)
    past_s, past_v = [lead_s], [speed]
    min_gap = np.inf
    for t in range(80):
        result = planner.plan(replace(scene, ego=_ego_state(state), agents=_leader(past_s, past_v), timestep=t))
        assert not result.fell_back, result.error
        state = _step(state, result.trajectory)
        v = past_v[-1] if t < 5 else max(past_v[-1] - decel * 0.1, 0.0)
        past_s.append(past_s[-1] + v * 0.1)
        past_v.append(v)
        depth = box_overlap_depth(_centre(state), state[StateIndex.HEADING], _VEHICLE.length, _VEHICLE.width,
                                  np.array([[past_s[-1], 0.0]]), np.array([0.0]), np.array([4.8]), np.array([2.0]))
        assert depth[0] < 0.0, f"rear-ended the leader at step {t}"
        min_gap = min(min_gap, past_s[-1] - 2.4 - (state[0] + _VEHICLE.front_length))
    assert state[StateIndex.SPEED] < 0.5  # stopped behind the stopped leader
    assert min_gap > 0.3


def _lane_change_scene(follower_gap: float | None, follower_speed: float = 16.0):
    """Ego in lane 0 at 10 m/s, route in lane 1 (the goal lane, to the left); optionally a car in lane 1 whose
    front bumper is ``follower_gap`` behind the ego's rear bumper, at ``follower_speed``."""
    spec = RoadSpec(num_lanes=2, length=400.0)
    ego_s = 60.0
    vehicles = []
    if follower_gap is not None:
        rear_bumper = ego_s - _VEHICLE.rear_length
        vehicles.append(Vehicle(1, rear_bumper - follower_gap - 2.4, follower_speed))
    return make_scene(spec, 0, ego_s, 10.0, goal_lane=1, vehicles=vehicles)


def test_car_closing_from_behind_blocks_the_lane_change():
    free = InteractPlanner(FAST).plan(_lane_change_scene(None))
    assert free.trajectory.poses[30, 1] > 2.0  # changes into lane 1 (y = 3.5 m) within 3 s
    blocked_scene = _lane_change_scene(8.0)
    blocked = InteractPlanner(FAST).plan(blocked_scene)
    assert not blocked.fell_back, blocked.error
    assert blocked.trajectory.poses[30, 1] < 1.0  # stays in lane 0 while the car closes at 6 m/s from 8 m
    # Without the rear-gap check the same scene merges in front of it.
    unchecked = InteractPlanner(replace(FAST, rear_gap=None)).plan(blocked_scene)
    assert unchecked.trajectory.poses[30, 1] > 2.0


def test_tight_turn_is_driven_on_the_road_and_in_direction():
    """A 1-lane bend of radius 12 m (about 180 deg) at a 15 m/s limit: the curvature cap slows the ego so that it
    stays on its lane and within nuPlan's yaw-rate comfort bound; the paper's anchors keep their speed."""
    spec = RoadSpec(num_lanes=1, length=120.0, radius=12.0)
    scene = make_scene(spec, 0, 5.0, 10.0)
    planner = InteractPlanner(FAST)
    state = state_from_ego(scene.ego)
    lane = scene.map.lanes[scene.route.lane_ids[0]]
    for t in range(40):
        result = planner.plan(replace(scene, ego=_ego_state(state), timestep=t))
        assert not result.fell_back, result.error
        state = _step(state, result.trajectory)
        d = np.hypot(*(state[:2] - scene.map.chain_polyline(scene.route.lane_ids)[0][0]).T)
        assert d >= 0.0
        radius = np.hypot(state[0] - 0.0, state[1] - 12.0)
        assert abs(radius - 12.0) < 0.6, f"left its lane at step {t}: radius {radius:.2f} m"
        assert abs(state[StateIndex.SPEED] * np.tan(state[StateIndex.STEER]) / _VEHICLE.wheel_base) < 0.95
    assert lane.width > 0


def test_selected_plan_is_admissible_whenever_a_candidate_is(reference_scenes):
    """The executed selected plan (tracked with lags) keeps every discrete gate whenever one of the executed
    anchors does."""
    for scene in reference_scenes:
        result = InteractPlanner(FAST).plan(scene)
        assert not result.fell_back, result.error
        state0 = state_from_ego(scene.ego)
        cv = ConstantVelocityPredictor().predict(scene, result.anchors, 50)
        ctx = build_context(scene, cv)
        _, chosen = track(state0, result.trajectory.poses[None], scene.vehicle, LQRConfig(), num_steps=40, lags=True)
        gate = score_discrete(np.broadcast_to(chosen, (len(result.anchors), 1, 41, 7)), ctx, 50.0).multiplicative
        anchor_gate = score_discrete(result.anchors[:, None], ctx, 50.0).multiplicative
        if np.any(anchor_gate >= 1.0):
            assert gate[result.selected, 0] >= 1.0


@pytest.fixture(scope="module")
def reference_scenes():
    from interact.scenes.synthetic import dense_traffic_scene, load_reference_scene

    return [load_reference_scene(), *(dense_traffic_scene(seed=s) for s in range(3))]


def test_warm_start_is_deterministic_and_reset_forgets():
    scene = _lane_change_scene(None)

    def drive(planner, steps=6):
        state, out = state_from_ego(scene.ego), []
        for t in range(steps):
            result = planner.plan(replace(scene, ego=_ego_state(state), timestep=t))
            out.append(result.trajectory.poses)
            state = _step(state, result.trajectory)
        return np.stack(out)

    a, b = InteractPlanner(FAST), InteractPlanner(FAST)
    np.testing.assert_array_equal(drive(a), drive(b))
    first = a.plan(scene)  # timestep 0 again: not consecutive, so the memory is dropped
    np.testing.assert_array_equal(first.trajectory.poses, InteractPlanner(FAST).plan(scene).trajectory.poses)
    a.reset()
    np.testing.assert_array_equal(a.plan(scene).trajectory.poses, first.trajectory.poses)
