"""INTERACT's closed-loop mechanisms on constructed scenes (issue 11): leader-aware anchors, rear-gap check,
curvature-capped turns, strict selection, warm-start determinism. Each loop tracks the plan one step with the
engine's tracker (LQR + bicycle with actuator lags), as the SUMO closed loop does, with scripted agents."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.control import LQRConfig, track
from interact.core.dynamics import StateIndex, state_from_ego
from interact.core.geometry import box_overlap_depth, project_to_polyline
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.types import Agents, EgoState, Route, Scene
from interact.planning.anchors import AnchorConfig, generate_anchors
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
    assert free.trajectory.poses[40, 1] > 2.0  # changes into lane 1 (y = 3.5 m) within 4 s
    closing = InteractPlanner(FAST).plan(_lane_change_scene(8.0, follower_speed=16.0))
    assert not closing.fell_back, closing.error
    assert closing.trajectory.poses[30, 1] < 1.0  # stays in lane 0 while the car closes at 6 m/s from 8 m


def test_rear_gap_check_keeps_a_follower_its_gap():
    """A car 4 m behind in the target lane at the ego's speed: no collision follows under constant velocity, but
    the gap is below 2 m + 0.4 s x 10 m/s, so the rear-gap check holds the lane change back; without it the ego
    cuts in."""
    scene = _lane_change_scene(4.0, follower_speed=10.0)
    assert InteractPlanner(FAST).plan(scene).trajectory.poses[30, 1] < 1.0
    assert InteractPlanner(replace(FAST, rear_gap=None)).plan(scene).trajectory.poses[40, 1] > 2.0


TURN_RADIUS = 10.0


def _turn_scene(speed: float) -> Scene:
    """One 3.5 m lane: 80 m straight east to (0, 0), a 90 deg left junction turn of radius 10 m (a connector) to
    (10, 10), then 80 m north; 13.9 m/s limit. The ego drives east at ``speed`` 30 m before the turn."""
    approach = np.stack([np.linspace(-80.0, 0.0, 41), np.zeros(41)], axis=-1)
    angle = np.linspace(-0.5 * np.pi, 0.0, 16)
    arc = np.stack([TURN_RADIUS * np.cos(angle), TURN_RADIUS + TURN_RADIUS * np.sin(angle)], axis=-1)
    exit_ = np.stack([np.full(41, TURN_RADIUS), np.linspace(TURN_RADIUS, TURN_RADIUS + 80.0, 41)], axis=-1)
    lanes = {
        "in": Lane("in", approach, np.full(41, 3.5), 13.9, successors=("turn",)),
        "turn": Lane("turn", arc, np.full(16, 3.5), 13.9, kind=LaneKind.CONNECTOR, successors=("out",),
                     predecessors=("in",)),
        "out": Lane("out", exit_, np.full(41, 3.5), 13.9, predecessors=("turn",)),
    }
    road = RoadMap(lanes)
    route = Route(("in", "turn", "out"), exit_[-1])
    return Scene(road, EgoState(-30.0, 0.0, 0.0, speed), Agents.empty(21), route, _VEHICLE)


def test_junction_turn_stays_on_the_road_and_in_direction():
    """Approaching a 10 m-radius 90 deg junction turn at 13.9 m/s: the curvature cap slows the ego so that it
    keeps its lane through the turn (centre within 0.6 m of the centreline), never drives against the lane and
    keeps nuPlan's yaw-rate comfort bound; within 8 s it ends up heading north on the exit lane (with the own lane's
    Frenet-frame join, ``own_lane_offset_join``, it takes the turn at 4-5 m/s, below the 6.3 m/s cap, and after 7 s
    was 1.2 m short of that check)."""
    scene = _turn_scene(13.9)
    planner = InteractPlanner(FAST)
    state = state_from_ego(scene.ego)
    centreline = scene.map.chain_polyline(scene.route.lane_ids)[0]
    for t in range(80):
        result = planner.plan(replace(scene, ego=_ego_state(state), timestep=t))
        assert not result.fell_back, result.error
        state = _step(state, result.trajectory)
        offset = abs(float(project_to_polyline(_centre(state)[None], centreline)[1][0]))
        assert offset < 0.6, f"left its lane at step {t}: {offset:.2f} m from the centreline"
        yaw_rate = state[StateIndex.SPEED] * np.tan(state[StateIndex.STEER]) / _VEHICLE.wheel_base
        assert abs(yaw_rate) < 0.95, f"yaw rate {yaw_rate:.2f} rad/s at step {t}"
        assert state[StateIndex.SPEED] >= 0.0
    assert state[1] > TURN_RADIUS + 5.0 and abs(state[StateIndex.HEADING] - 0.5 * np.pi) < 0.15


def test_paper_anchors_take_the_turn_too_fast():
    """The literal anchors (Eq. 1 at the limit) keep their speed into the same turn; the curvature cap does not."""
    scene = _turn_scene(13.9)
    paper = AnchorConfig.paper()
    capped = AnchorConfig()
    limits = np.array(CEMConfig().u_min), np.array(CEMConfig().u_max)
    fast = generate_anchors(scene, lambda x: x[..., -1, 0], paper, *limits, _VEHICLE)
    slow = generate_anchors(scene, lambda x: x[..., -1, 0], capped, *limits, _VEHICLE)
    # Speed [m/s] at the turn's start (x = 0) of the fastest anchor of each.
    at_turn = [float(np.max([np.interp(0.0, s[:, 0], s[:, 3]) for s in a.states])) for a in (fast, slow)]
    assert at_turn[0] > 12.0 and at_turn[1] < 9.5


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


def test_consistency_weight_keeps_the_plan_being_executed():
    """With a dominant consistency cost every cycle after the first keeps the previous plan (the only candidate at
    zero deviation from it) while that plan stays in the best tier; without it the lane change behind a follower
    4 m back re-plans to other candidates of that tier."""

    def kinds(weight: float) -> list[str]:
        scene = _lane_change_scene(4.0, follower_speed=10.0)
        state, out = state_from_ego(scene.ego), []
        planner = InteractPlanner(replace(FAST, consistency_weight=weight))
        for t in range(20):
            result = planner.plan(replace(scene, ego=_ego_state(state), timestep=t))
            table = result.extras["candidates"]
            best = max(tier for _, _, tier, _ in table)
            keep = t > 0 and next(tier for kind, _, tier, _ in table if kind == "previous") == best
            out.append(result.extras["selected_candidate"] if keep or t == 0 else "previous")
            state = _step(state, result.trajectory)
        return out

    assert set(kinds(100.0)[1:]) == {"previous"}
    assert set(kinds(0.0)[1:]) != {"previous"}


def test_closed_loop_driver_counts_emergency_brakes_and_resets_the_planner():
    """Stopped cars across both lanes 4 m ahead at 10 m/s: every candidate collides, so the step's plan is the
    emergency stop, and the run's metadata counts it; a new driver resets the planner's memory."""
    from interact.sim.engine import PlannerDriver

    scene = _lane_change_scene(None)
    ego = replace(scene.ego, speed=10.0)
    n, h = 2, 21
    cx = ego.x + _VEHICLE.front_length + 4.0 + 2.25
    wall = Agents(("stopped_0", "stopped_1"), np.zeros(n, np.int8), np.full(n, 4.5), np.full(n, 1.8),
                  np.full((n, h), cx), np.repeat(np.array([[0.0], [3.5]]), h, 1), np.zeros((n, h)),
                  np.zeros((n, h)), np.zeros((n, h)), np.ones((n, h), bool))
    planner = InteractPlanner(FAST)
    driver = PlannerDriver(planner, scene.map, scene.route, scene.vehicle)
    driver.step(state_from_ego(ego), wall, 0)
    assert driver.metadata("ego_states", "reactive")["emergency_brakes"] == 1
    assert planner._memory is not None
    PlannerDriver(planner, scene.map, scene.route, scene.vehicle)
    assert planner._memory is None
