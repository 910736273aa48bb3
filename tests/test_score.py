"""The PDM score, discrete and continuous, on constructed synthetic scenes (REFERENCE §1, paper Sec. III-C)."""

import dataclasses

import numpy as np
import pytest
from scipy.signal import savgol_filter

from interact.core.dynamics import StateIndex, rollout, state_from_ego
from interact.core.geometry import box_corners, box_overlap_depth, segment_intersects_box
from interact.core.roadmap import Lane, RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, VehicleParams
from interact.planning import score as score_module
from interact.planning import score_kernels
from interact.planning.score import ScoreConfig, build_context, score_continuous, score_discrete
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.scenes.synthetic import (
    RoadSpec,
    Vehicle,
    dense_traffic_scene,
    load_reference_scene,
    make_scene,
    pose_on_lane,
)

VEHICLE = VehicleParams()
# One segment per lane: no successor boundaries, whose straddling PDM counts as MULTIPLE_LANES.
SPEC = RoadSpec(num_lanes=3, length=300.0, segment_length=300.0, speed_limit=15.0)
EGO_S = 50.0
FRONT = EGO_S + VEHICLE.front_length  # the ego's front bumper at t = 0 [m]
HORIZON = 40
DEFAULT = ScoreConfig()


def straight(speed, accel=0.0, x0=EGO_S, y0=3.5, heading=0.0, steps=HORIZON):
    """Rear-axle states (1, 1, T+1, 7) driving straight at ``speed`` [m/s] with constant ``accel``."""
    t = np.arange(steps + 1) * DT
    v = speed + accel * t
    s = speed * t + 0.5 * accel * t**2
    states = np.zeros((steps + 1, 7))
    states[:, StateIndex.X] = x0 + s * np.cos(heading)
    states[:, StateIndex.Y] = y0 + s * np.sin(heading)
    states[:, StateIndex.HEADING] = heading
    states[:, StateIndex.SPEED] = v
    states[:, StateIndex.ACCEL] = accel
    return states[None, None]


def scene_with(vehicles=(), ego_lane=1, goal_lane=None, ego_speed=10.0, spec=SPEC):
    return make_scene(spec, ego_lane=ego_lane, ego_s=EGO_S, ego_speed=ego_speed, goal_lane=goal_lane,
                      vehicles=list(vehicles))


def context(scene, states, config=DEFAULT, horizon=50):
    prediction = ConstantVelocityPredictor().predict(scene, states[:, 0], horizon)
    return build_context(scene, prediction, config)


def both(scene, states, norm=40.0, config=DEFAULT):
    ctx = context(scene, states, config)
    return score_discrete(states, ctx, norm), score_continuous(states, ctx, norm)


# ---------------------------------------------------------------------------------------------- clear cases
def test_free_road_on_lane_scores_one_in_both_forms():
    states = straight(15.0)  # at the speed limit, 60 m
    discrete, continuous = both(scene_with(), states, norm=60.0)
    for terms in (discrete, continuous):
        for name in ("no_collision", "drivable_area", "driving_direction", "ttc", "comfort", "speed_limit"):
            np.testing.assert_allclose(getattr(terms, name), 1.0, err_msg=name)
        np.testing.assert_allclose(terms.progress_m, 60.0, atol=0.05)
        np.testing.assert_allclose(terms.total, 1.0, atol=2e-3)
        assert terms.time_to_collision_s[0, 0] == np.inf


def test_ego_hitting_a_slower_lead_is_at_fault():
    lead = Vehicle(k=1, s=FRONT + 8.3 + 2.4, speed=5.0)  # 8.3 m ahead, closing at 10 m/s
    discrete, continuous = both(scene_with([lead]), straight(15.0))
    assert discrete.no_collision[0, 0] == 0.0
    assert continuous.no_collision[0, 0] < 0.01  # a deep collision closes the gate in both
    assert continuous.total[0, 0] < 0.01
    np.testing.assert_allclose(discrete.time_to_collision_s, 0.8, atol=0.15)
    np.testing.assert_allclose(continuous.time_to_collision_s, discrete.time_to_collision_s)


def test_rear_end_by_a_faster_follower_is_not_at_fault():
    follower = Vehicle(k=1, s=EGO_S - VEHICLE.rear_length - 6.0 - 2.4, speed=20.0)  # 6 m behind, +10 m/s
    scene = scene_with([follower])
    states = straight(10.0)
    ctx = context(scene, states)
    ego_center = states[0, 0, :, :2] + [VEHICLE.rear_axle_to_center, 0.0]  # the follower does run into the ego
    depth = box_overlap_depth(ego_center, 0.0, VEHICLE.length, VEHICLE.width, ctx.agent_xy[0, :41, 0], 0.0, 4.8, 2.0)
    assert depth.max() > 1.0
    for terms in (score_discrete(states, ctx, 40.0), score_continuous(states, ctx, 40.0)):
        assert terms.no_collision[0, 0] == 1.0
        assert terms.time_to_collision_s[0, 0] == np.inf
    # only the continuous TTC is sure to ignore it: it is behind, then ahead and faster, never closing
    # (PDM's projected boxes may catch it ahead of the current rear axle once it drives through the ego)
    assert score_continuous(states, ctx, 40.0).ttc[0, 0] == 1.0


def test_collision_while_the_ego_stands_still_is_not_at_fault():
    oncoming = Vehicle(k=1, s=FRONT + 6.0 + 2.4, speed=-5.0)  # drives backwards into the standing ego
    discrete, continuous = both(scene_with([oncoming], ego_speed=0.0), straight(0.0))
    assert discrete.no_collision[0, 0] == 1.0 and continuous.no_collision[0, 0] == 1.0


def test_static_object_scores_half_and_a_parked_vehicle_zero():
    cone = Vehicle(k=1, s=FRONT + 5.0 + 0.25, speed=0.0, length=0.5, width=0.5, type=AgentType.STATIC)
    discrete, continuous = both(scene_with([cone]), straight(10.0))
    assert discrete.no_collision[0, 0] == 0.5
    assert 0.5 <= continuous.no_collision[0, 0] < 0.51
    parked = Vehicle(k=1, s=FRONT + 5.0 + 2.4, speed=0.0)
    discrete, _ = both(scene_with([parked]), straight(10.0))
    assert discrete.no_collision[0, 0] == 0.0  # stopped track: at fault, and an agent


def test_tracks_overlapping_the_ego_now_are_ignored():
    overlapping = Vehicle(k=1, s=EGO_S + 2.0, speed=15.0)  # overlaps the ego box at t = 0
    ctx = context(scene_with([overlapping]), straight(10.0))
    assert ctx.ignored.tolist() == [True]
    assert score_discrete(straight(10.0), ctx, 40.0).no_collision[0, 0] == 1.0


@pytest.mark.parametrize("ego_y, at_fault", [(3.5, False), (4.5, True)])
def test_lateral_collision_is_at_fault_only_between_lanes(ego_y, at_fault):
    """An agent drifting in from the left lane hits the ego's side: not at fault while the ego keeps
    its lane, at fault while it straddles two lanes (MULTIPLE_LANES)."""
    scene = scene_with()
    y_agent = ego_y + VEHICLE.width / 2 + 1.0 + 0.9  # 0.9 m of clearance at t = 0
    centre_x = EGO_S + VEHICLE.rear_axle_to_center - 0.5
    agents = Agents(
        ids=("drifter",), types=np.array([AgentType.VEHICLE], np.int8), length=np.array([4.8]),
        width=np.array([2.0]), x=np.array([[centre_x]]), y=np.array([[y_agent]]), heading=np.array([[-0.15]]),
        vx=np.array([[10.0 * np.cos(-0.15)]]), vy=np.array([[10.0 * np.sin(-0.15)]]), valid=np.ones((1, 1), bool),
    )
    scene = Scene(scene.map, EgoState(EGO_S, ego_y, 0.0, 10.0), agents, scene.route)
    states = straight(10.0, y0=ego_y)
    ctx = context(scene, states)
    discrete = score_discrete(states, ctx, 40.0)
    assert np.isfinite(discrete.time_to_collision_s[0, 0]) == at_fault
    assert discrete.no_collision[0, 0] == (0.0 if at_fault else 1.0)
    assert (score_continuous(states, ctx, 40.0).no_collision[0, 0] < 0.5) == at_fault


def test_continuous_collision_is_monotone_in_penetration_depth():
    depths = np.array([0.05, 0.2, 0.5, 1.0, 2.0])  # final overlap with a parked car ahead
    ends = FRONT + 40.0 - depths
    values = []
    for end in ends:
        discrete, continuous = both(scene_with([Vehicle(k=1, s=end + 2.4, speed=0.0)]), straight(10.0))
        assert discrete.no_collision[0, 0] == 0.0
        values.append(continuous.no_collision[0, 0])
    assert np.all(np.diff(values) < 0)
    np.testing.assert_allclose(values, np.exp(-depths / DEFAULT.collision_depth_scale), rtol=0.05)


# ---------------------------------------------------------------------------------------------- map terms
def test_off_road_corner_and_monotone_drivable_term():
    scene = scene_with(ego_lane=0, goal_lane=0)
    offsets = np.array([0.0, 0.8, 1.0, 1.5, 2.5, 4.0])  # to the right of lane 0's centre
    discrete, continuous = [], []
    for offset in offsets:
        d, c = both(scene, straight(10.0, y0=-offset))
        discrete.append(d.drivable_area[0, 0])
        continuous.append(c.drivable_area[0, 0])
    assert discrete == [1.0] + [0.0] * 5  # 0.8 m: a corner 0.2 m off the road
    assert continuous[0] == 1.0 and 0.8 < continuous[1] < 1.0
    assert np.all(np.diff(continuous) < 0) and continuous[-1] < 1e-6


def two_way_scene():
    """A forward lane (the route) and the oncoming lane 3.5 m to its left."""
    x = np.linspace(0.0, 200.0, 101)
    width = np.full(101, 3.5)
    forward = Lane("fwd", np.stack([x, np.zeros_like(x)], -1), width, 15.0, opposite="back")
    back = Lane("back", np.stack([x[::-1], np.full_like(x, 3.5)], -1), width, 15.0, opposite="fwd")
    road = RoadMap({"fwd": forward, "back": back})
    return Scene(road, EgoState(50.0, 3.5, 0.0, 1.0), Agents.empty(), Route(("fwd",)))


@pytest.mark.parametrize("distance, discrete_value", [(1.0, 1.0), (3.0, 0.5), (7.0, 0.0)])
def test_driving_direction_thresholds(distance, discrete_value):
    scene = two_way_scene()
    states = straight(distance / (HORIZON * DT))  # the whole horizon in the oncoming lane
    discrete, continuous = both(scene, states)
    assert discrete.driving_direction[0, 0] == discrete_value
    np.testing.assert_allclose(continuous.driving_direction[0, 0], max(0.0, 1.0 - distance / 6.0), atol=0.02)
    assert discrete.drivable_area[0, 0] == 1.0


def test_oncoming_stretch_takes_the_longest_run():
    step = np.full(12, 0.5)
    step[0] = 0.0
    oncoming = np.array([0, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0], bool)
    assert score_module._oncoming_stretch(step, oncoming) == 2.5  # not the 4.0 m in total


def test_speed_limit_term():
    scene = scene_with()
    for speed, expected in [(15.0, 1.0), (15.0 + 1.115, 0.5), (15.0 + 2.23, 0.0)]:
        discrete, continuous = both(scene, straight(speed))
        np.testing.assert_allclose(discrete.speed_limit[0, 0], expected, atol=1e-9)
        np.testing.assert_allclose(continuous.speed_limit[0, 0], expected, atol=1e-9)
    terms = score_discrete(straight(17.23), context(scene, straight(17.23)), 40.0)
    np.testing.assert_allclose(terms.weighted, (5 * 1 + 5 + 2) / 16)  # the speed term weighs 4 of 16


# ---------------------------------------------------------------------------------------------- comfort, TTC
def test_comfort_bounds():
    scene = scene_with()
    state0 = np.array([EGO_S, 3.5, 0.0, 5.0, 0.0, 0.0, 0.0])
    cases = {
        "gentle": (straight(10.0, accel=-2.0), 1.0),
        "harsh brake": (straight(25.0, accel=-5.0), 0.0),
        "yaw rate 0.5": (rollout(state0 + [0, 0, 0, 0, 0, np.arctan(0.5 * VEHICLE.wheel_base / 5.0), 0],
                                 np.zeros((1, 1, HORIZON, 2)), VEHICLE), 1.0),
        "yaw rate 1.0": (rollout(state0 + [0, 0, 0, 0, 0, np.arctan(1.0 * VEHICLE.wheel_base / 5.0), 0],
                                 np.zeros((1, 1, HORIZON, 2)), VEHICLE), 0.0),
    }
    for name, (states, expected) in cases.items():
        discrete, continuous = both(scene, states)
        assert discrete.comfort[0, 0] == expected, name
        if expected == 1.0:
            assert continuous.comfort[0, 0] == 1.0, name
        else:
            assert continuous.comfort[0, 0] < 0.8, name


def test_comfort_signals_match_pdm_savitzky_golay():
    rng = np.random.default_rng(0)
    states = np.zeros((2, 3, HORIZON + 1, 7))
    states[..., StateIndex.ACCEL] = rng.normal(0.0, 2.0, states.shape[:-1])
    states[..., StateIndex.HEADING] = np.cumsum(rng.normal(0.0, 0.3, states.shape[:-1]), axis=-1)
    ctx = context(scene_with(), straight(10.0))
    signals, _, _ = score_module._comfort_signals(states, ctx, rounded=True)
    a, n = states[..., StateIndex.ACCEL], HORIZON + 1
    heading = np.unwrap(states[..., StateIndex.HEADING], axis=-1)

    def sg(y, window, poly, deriv=0):
        return np.round(savgol_filter(y, min(window, n), poly, deriv=deriv, delta=DT, axis=-1), 8)

    expected = [sg(a, n, 2), sg(sg(np.abs(a), 8, 2), n, 2, 1), sg(sg(a, 8, 2), n, 2, 1),
                sg(heading, 5, 2, 1), sg(heading, 5, 3, 2)]
    for got, want in zip(signals, expected, strict=True):
        np.testing.assert_allclose(got, want, atol=2e-8)


def test_ttc_closing_on_a_slow_lead_without_colliding():
    lead = Vehicle(k=1, s=FRONT + 5.0 + 2.4, speed=10.0)
    states = straight(15.0, accel=-3.0)  # the gap shrinks to 0.83 m, then opens again
    discrete, continuous = both(scene_with([lead]), states)
    assert discrete.no_collision[0, 0] == 1.0
    assert discrete.ttc[0, 0] == 0.0
    assert continuous.ttc[0, 0] < 0.5
    free_d, free_c = both(scene_with(), states)
    assert free_d.ttc[0, 0] == 1.0 and free_c.ttc[0, 0] == 1.0
    pulling_away = Vehicle(k=1, s=FRONT + 5.0 + 2.4, speed=16.0)
    away_d, away_c = both(scene_with([pulling_away]), states)
    assert away_d.ttc[0, 0] == 1.0 and away_c.ttc[0, 0] == 1.0


def test_continuous_ttc_decays_with_the_gap():
    values = []
    for gap in (12.0, 8.0, 7.0, 6.0, 5.0, 4.0):
        lead = Vehicle(k=1, s=FRONT + gap + 2.4, speed=10.0)
        values.append(both(scene_with([lead]), straight(15.0, accel=-3.0))[1].ttc[0, 0])
    assert values[0] == 1.0
    assert np.all(np.diff(values[1:]) < 0) and values[-1] < 0.1


# ---------------------------------------------------------------------------------------------- progress
def test_fixed_progress_norm_does_not_depend_on_the_batch():
    scene = scene_with()
    batch = np.concatenate([straight(v, accel=a) for v, a in [(10, 0), (12, -1), (8, 1), (14, 0.5), (3, 0)]],
                           axis=1)
    ctx = context(scene, batch[:, :1])
    for score in (score_discrete, score_continuous):
        small, large = score(batch[:, :2], ctx, 45.0), score(batch, ctx, 45.0)
        for name, values in small.as_dict().items():
            np.testing.assert_array_equal(values, large.as_dict()[name][:, :2], err_msg=name)


def test_batch_relative_progress_matches_pdm_max_rule():
    lead = Vehicle(k=1, s=FRONT + 8.3 + 2.4, speed=5.0)  # the fastest candidates collide
    batch = np.concatenate([straight(v) for v in (2.0, 6.0, 10.0, 15.0)], axis=1)
    ctx = context(scene_with([lead]), batch[:, :1])
    terms = score_discrete(batch, ctx, None)
    gated = terms.progress_m * terms.multiplicative
    assert terms.multiplicative[0, -1] == 0.0
    np.testing.assert_allclose(terms.progress, gated / gated.max())
    standing = score_discrete(np.concatenate([straight(0.0)] * 3, axis=1), ctx, None)
    np.testing.assert_array_equal(standing.progress, 1.0)  # nobody passes 0.1 m: all score 1


def test_continuous_progress_backs_up_and_pulls_to_the_goal_lane():
    scene = scene_with(ego_lane=0, goal_lane=1)
    backwards = straight(0.0)
    backwards[..., StateIndex.X] -= np.linspace(0.0, 4.0, HORIZON + 1)  # 4 m backwards
    discrete, continuous = both(scene, backwards, norm=40.0)
    assert discrete.progress_m[0, 0] == 0.0
    np.testing.assert_allclose(continuous.progress[0, 0], -0.1, atol=0.01)

    keep = straight(10.0, y0=0.0)
    change = keep.copy()
    u = np.linspace(0.0, 1.0, HORIZON + 1)
    change[..., StateIndex.Y] = 3.5 * u**2 * (3 - 2 * u)  # into the goal lane
    batch = np.concatenate([keep, change], axis=1)
    discrete, continuous = both(scene, batch, norm=60.0)
    np.testing.assert_allclose(discrete.progress[0, 0], discrete.progress[0, 1], atol=0.01)
    assert continuous.progress[0, 1] > continuous.progress[0, 0] + 0.05


# ---------------------------------------------------------------------------------------------- shapes
def test_shapes_and_single_anchor_broadcast():
    scene = dense_traffic_scene(seed=1)
    rng = np.random.default_rng(1)
    controls = np.stack([rng.normal(0.0, 1.0, (3, 4, HORIZON)), rng.normal(0.0, 0.05, (3, 4, HORIZON))], -1)
    states = rollout(state_from_ego(scene.ego), controls, VEHICLE)  # (3, 4, T+1, 7)
    single = ConstantVelocityPredictor().predict(scene, states[:1, 0], 50)
    per_anchor = ConstantVelocityPredictor().predict(scene, states[:, 0], 50)
    ctx_single, ctx_per_anchor = build_context(scene, single), build_context(scene, per_anchor)
    norm = np.array([30.0, 40.0, 50.0])
    for score in (score_discrete, score_continuous):
        broadcast, stacked = score(states, ctx_single, norm), score(states, ctx_per_anchor, norm)
        for name, values in broadcast.as_dict().items():
            assert values.shape == (3, 4), name
            np.testing.assert_array_equal(values, stacked.as_dict()[name], err_msg=name)
        row = score(states[1:2], ctx_single, norm[1])
        np.testing.assert_array_equal(row.total, broadcast.total[1:2])
    with pytest.raises(ValueError):
        score_continuous(states[:2], ctx_per_anchor, 40.0)
    with pytest.raises(ValueError):
        score_continuous(states, ctx_single, 0.0)


def test_progress_follows_the_route_around_a_bend():
    spec = RoadSpec(num_lanes=2, length=200.0, segment_length=200.0, radius=120.0)
    scene = make_scene(spec, ego_lane=1, ego_s=EGO_S, ego_speed=10.0)
    s_ref = EGO_S + np.linspace(0.0, 40.0, HORIZON + 1)
    poses = np.array([pose_on_lane(spec, 1, s) for s in s_ref])
    states = np.zeros((1, 1, HORIZON + 1, 7))
    states[..., :3] = poses
    states[..., StateIndex.SPEED] = 10.0 / spec.lane_scale(1)
    discrete, continuous = both(scene, states)
    lane_distance = 40.0 * spec.lane_scale(1)
    np.testing.assert_allclose(discrete.progress_m, lane_distance, atol=0.05)
    np.testing.assert_allclose(continuous.progress_m, lane_distance, atol=0.05)
    assert discrete.drivable_area[0, 0] == 1.0 and discrete.driving_direction[0, 0] == 1.0


def test_occupancy_grid_of_pdm():
    ctx = context(scene_with(), straight(10.0), ScoreConfig(occupancy_sample_steps=2), horizon=10)
    np.testing.assert_array_equal(score_module._time_index(ctx, 6, np.array([0, 3])),
                                  [[0, 2], [0, 4], [2, 4], [2, 6], [4, 6], [4, 8]])
    np.testing.assert_array_equal(score_module._time_index(ctx, 12, np.array([9]))[-1], [10])  # clamped to F


def test_short_prediction_and_short_horizon():
    lead = Vehicle(k=1, s=FRONT + 5.0 + 2.4, speed=10.0)
    scene = scene_with([lead])
    states = straight(15.0, accel=-3.0)
    ctx_short = context(scene, states, horizon=40)  # F = T: TTC look-ahead clamped to the last step
    for score in (score_discrete, score_continuous):
        assert score(states, ctx_short, 40.0).total.shape == (1, 1)
        assert score(states[:, :, :21], ctx_short, 20.0).total.shape == (1, 1)


# ---------------------------------------------------------------------------------------------- reference
def _reference_discrete(states, ctx):
    """PDM's sequential loops (pdm_scorer.py) over steps, look-ahead offsets and agents, with the ignore
    lists; the vectorised scorer must reproduce them exactly."""
    cfg, veh = ctx.config, ctx.vehicle
    num_anchors, num_samples, num_times, _ = states.shape
    d = veh.rear_axle_to_center
    center = states[..., :2] + d * np.stack([np.cos(states[..., 2]), np.sin(states[..., 2])], -1)
    multiple, off_road = score_module._area_flags(ctx, center, states[..., 2])
    junction = ctx.junction[ctx.road.lanes_at(states[..., :2])].any(-1)
    no_collision, ttc = np.ones((num_anchors, num_samples)), np.ones((num_anchors, num_samples))
    cos150, cos30 = np.cos(np.deg2rad(150.0)), np.cos(np.deg2rad(30.0))
    kp = lambda k: k if ctx.num_anchors > 1 else 0  # noqa: E731
    for k in range(num_anchors):
        for s in range(num_samples):
            ignored_collision, ignored_ttc = set(np.flatnonzero(ctx.ignored)), set(np.flatnonzero(ctx.ignored))
            for t in range(num_times):
                x, y, h, v = states[k, s, t, :4]
                fwd = np.array([np.cos(h), np.sin(h)])
                for j, offset in enumerate(cfg.ttc_offsets_steps):
                    ti = min(t + offset, ctx.horizon)
                    for a in range(len(ctx.agent_radius)):
                        if not ctx.active[kp(k), ti, a]:
                            continue
                        xy, ha = ctx.agent_xy[kp(k), ti, a], ctx.agent_heading[kp(k), ti, a]
                        la, wa = ctx.agent_length[a], ctx.agent_width[a]
                        c = center[k, s, t] + fwd * v * offset * DT
                        if box_overlap_depth(c, h, veh.length, veh.width, xy, ha, la, wa) < 0:
                            continue
                        rel = xy - [x, y]
                        along, dist = rel @ fwd, np.hypot(*rel)
                        exposed = multiple[k, s, t] or off_road[k, s, t]
                        if j == 0 and a not in ignored_collision:
                            if v <= 0.05:
                                fault = False
                            elif ctx.agent_static[a] or ctx.agent_speed[kp(k), ti, a] <= 0.05:
                                fault = True
                            elif along < cos150 * dist:
                                fault = False
                            else:
                                bumper = c + fwd * veh.length / 2
                                left = np.array([-fwd[1], fwd[0]]) * veh.width / 2
                                fault = bool(segment_intersects_box(bumper + left, bumper - left, xy, ha, la, wa))
                                fault = fault or exposed
                            if fault:
                                no_collision[k, s] = min(no_collision[k, s], ctx.agent_floor[a])
                            else:
                                ignored_collision.add(a)
                        if a in ignored_ttc or v < cfg.ttc_stopped_speed:
                            continue
                        if along > cos30 * dist or ((exposed or junction[k, s, t]) and not along < cos150 * dist):
                            ttc[k, s] = 0.0
                        else:
                            ignored_ttc.add(a)
    return no_collision, ttc


def test_vectorised_discrete_matches_pdm_loops():
    scene = dense_traffic_scene(seed=3, ego_speed=12.0)
    # a car parked in the right lane and a cone in the ego's lane
    extra = Agents(
        ids=("parked", "cone"), types=np.array([AgentType.VEHICLE, AgentType.STATIC], np.int8),
        length=np.array([4.5, 0.5]), width=np.array([1.9, 0.5]),
        x=np.array([[scene.ego.x + 28.0], [scene.ego.x + 36.0]]), y=np.array([[scene.ego.y - 3.5], [scene.ego.y]]),
        heading=np.zeros((2, 1)), vx=np.zeros((2, 1)), vy=np.zeros((2, 1)), valid=np.ones((2, 1), bool),
    )
    a = scene.agents
    cat = lambda u, w: np.concatenate([u[:, -1:], w])  # noqa: E731
    agents = Agents(a.ids + extra.ids, np.concatenate([a.types, extra.types]), np.concatenate([a.length, extra.length]),
                    np.concatenate([a.width, extra.width]), cat(a.x, extra.x), cat(a.y, extra.y),
                    cat(a.heading, extra.heading), cat(a.vx, extra.vx), cat(a.vy, extra.vy), cat(a.valid, extra.valid))
    scene = Scene(scene.map, scene.ego, agents, scene.route)
    rng = np.random.default_rng(3)
    controls = np.stack([rng.normal(0.0, 1.5, (2, 8, HORIZON)), rng.normal(0.0, 0.05, (2, 8, HORIZON))], -1)
    states = rollout(state_from_ego(scene.ego), controls, VEHICLE)
    prediction = ConstantVelocityPredictor().predict(scene, states[:, 0], 50)
    ctx = build_context(scene, prediction)
    terms = score_discrete(states, ctx, None)
    no_collision, ttc = _reference_discrete(states, ctx)
    np.testing.assert_array_equal(terms.no_collision, no_collision)
    np.testing.assert_array_equal(terms.ttc, ttc)
    # the case mix is meaningful: agents and objects hit, TTC violations without collisions, clean runs
    assert {0.0, 0.5, 1.0} <= set(np.unique(no_collision))
    assert ((ttc == 0.0) & (no_collision == 1.0)).any() and ((ttc == 1.0) & (no_collision == 1.0)).any()


def test_broad_phases_are_conservative():
    """The continuous collision and TTC terms over the broad-phase triples equal those over all triples,
    for wide sample clouds (first CEM iterations) in dense traffic."""
    scene = load_reference_scene()  # a lane drop into medium-dense traffic
    rng = np.random.default_rng(2)
    controls = np.stack([rng.normal(0.0, 2.0, (3, 24, HORIZON)), rng.normal(0.0, 0.1, (3, 24, HORIZON))], -1)
    states = rollout(state_from_ego(scene.ego), controls, VEHICLE)
    ctx = build_context(scene, ConstantVelocityPredictor().predict(scene, states[:, 0], 50))
    ego = score_module._ego(states, ctx)
    tidx = score_module._time_index(ctx, HORIZON + 1, np.zeros(1, dtype=int))[:, 0]
    every = np.nonzero(np.broadcast_to(ctx.active[:, tidx], (3,) + ctx.active[:, tidx].shape[1:]))
    collision, closing = score_module._pair_candidates(ego, ctx, tidx)
    assert collision[0].size < every[0].size / 5 and closing[0].size < every[0].size / 3  # it does prune
    for graded in (False, True):
        np.testing.assert_array_equal(score_module._collisions(ego, ctx, tidx, collision, graded),
                                      score_module._collisions(ego, ctx, tidx, every, graded))
    np.testing.assert_array_equal(score_module._ttc_continuous(ego, ctx, tidx, closing),
                                  score_module._ttc_continuous(ego, ctx, tidx, every))
    boxed = score_module._broad_phase(ctx, ego.center, tidx, 0.0)
    np.testing.assert_array_equal(score_module._collisions(ego, ctx, tidx, boxed, False),
                                  score_module._collisions(ego, ctx, tidx, every, False))
    terms = score_continuous(states, ctx, 40.0)
    assert (terms.ttc < 1.0).any() and (terms.no_collision < 1.0).any()


# ---------------------------------------------------------------------------------------------- compiled kernels
def integrate(state0, accel, yaw_rate):
    """Unicycle states (..., T+1, 7) from ``state0`` under acceleration / yaw-rate profiles (..., T), explicit
    Euler at DT (independent of ``interact.core.dynamics``, so recorded scores stay valid when it changes)."""
    states = np.zeros(accel.shape[:-1] + (accel.shape[-1] + 1, 7))
    states[..., 0, :] = state0
    for t in range(accel.shape[-1]):
        prev, nxt = states[..., t, :], states[..., t + 1, :]
        speed, heading = prev[..., StateIndex.SPEED], prev[..., StateIndex.HEADING]
        nxt[..., StateIndex.X] = prev[..., StateIndex.X] + speed * np.cos(heading) * DT
        nxt[..., StateIndex.Y] = prev[..., StateIndex.Y] + speed * np.sin(heading) * DT
        nxt[..., StateIndex.HEADING] = heading + yaw_rate[..., t] * DT
        nxt[..., StateIndex.SPEED] = speed + accel[..., t] * DT
        nxt[..., StateIndex.ACCEL] = accel[..., t]
        nxt[..., StateIndex.YAW_RATE] = yaw_rate[..., t]
    return states


INF = np.inf
# Scored by the numpy implementation that the compiled kernels replaced (K = 2 x S = 2 candidates below):
# a lane change with a TTC violation, a faster one into traffic, full throttle into the lead, a drift off the road.
RECORDED = {
    "discrete": {
        "no_collision": [1.0, 0.0, 0.0, 1.0],
        "drivable_area": [1.0, 1.0, 1.0, 0.0],
        "driving_direction": [1.0, 1.0, 1.0, 1.0],
        "progress": [0.9885581044100438, 0.0, 0.0, 0.0],
        "ttc": [0.0, 0.0, 0.0, 1.0],
        "comfort": [1.0, 1.0, 0.0, 1.0],
        "speed_limit": [1.0, 1.0, 0.41143497757847536, 1.0],
        "total": [0.6839244076281387, 0.0, 0.0, 0.0],
        "progress_m": [39.54232417640175, 47.27138442374397, 59.499999999999986, 36.07278199366377],
        "time_to_collision_s": [INF, 2.3000000000000003, 3.9000000000000004, INF],
    },
    "continuous": {
        "no_collision": [1.0, 0.42470137106920186, 0.0014300337178384049, 1.0],
        "drivable_area": [1.0, 1.0, 1.0, 0.276437543697365],
        "driving_direction": [1.0, 1.0, 1.0, 1.0],
        "progress": [1.0, 1.0, 1.0, 0.8733220320488494],
        "ttc": [0.23645403758778671, 0.6063555980725723, 0.0, 1.0],
        "comfort": [1.0, 1.0, 0.6599755471667487, 1.0],
        "speed_limit": [1.0, 1.0, 0.41143497757847536, 1.0],
        "total": [0.7613918867461833, 0.3724572094403598, 0.0007119504201579911, 0.26549424797830573],
        "progress_m": [39.54232417640175, 47.27138442374397, 59.499999999999986, 36.07278199366377],
        "time_to_collision_s": [INF, 2.3000000000000003, 3.9000000000000004, INF],
    },
}


def test_scores_match_the_recorded_numpy_implementation():
    scene = load_reference_scene()
    t = np.arange(HORIZON) * DT
    lane_change = 0.3 * np.sin(2.0 * np.pi * t / 3.0) * (t < 3.0)  # [rad/s], left and straight again in 3 s
    accel = np.array([0.0, 1.0, 2.5, -0.5])[:, None] * np.ones(HORIZON)
    yaw_rate = np.stack([lane_change, lane_change, np.zeros(HORIZON), -0.05 * np.sin(2.0 * np.pi * t / 4.0)])
    states = integrate(state_from_ego(scene.ego), accel, yaw_rate).reshape(2, 2, HORIZON + 1, 7)
    ctx = build_context(scene, ConstantVelocityPredictor().predict(scene, states[:, 0], 50))
    for form, score in (("discrete", score_discrete), ("continuous", score_continuous)):
        terms = score(states, ctx, 40.0)
        # float noise only (the discrete form is exact on the machine that recorded it)
        tolerance = dict(rtol=1e-12, atol=0.0) if form == "discrete" else dict(rtol=1e-9, atol=1e-12)
        for name, want in RECORDED[form].items():
            np.testing.assert_allclose(getattr(terms, name).ravel(), want, err_msg=f"{form} {name}", **tolerance)


def test_compiled_box_tests_match_the_geometry_module():
    rng = np.random.default_rng(4)
    n = 3000
    center_a, center_b = rng.uniform(-4.0, 4.0, (2, n, 2))
    heading_a, heading_b = rng.uniform(-np.pi, np.pi, (2, n))
    heading_b[: n // 4] = 0.0  # axis-aligned boxes: segments parallel to a slab below
    length_a, length_b = rng.uniform(0.5, 5.0, (2, n))
    width_a, width_b = rng.uniform(0.5, 2.5, (2, n))
    depth = box_overlap_depth(center_a, heading_a, length_a, width_a, center_b, heading_b, length_b, width_b)
    cos_a, sin_a, cos_b, sin_b = np.cos(heading_a), np.sin(heading_a), np.cos(heading_b), np.sin(heading_b)
    compiled = [score_kernels.overlap_depth(*center_a[i], cos_a[i], sin_a[i], 0.5 * length_a[i], 0.5 * width_a[i],
                                            *center_b[i], cos_b[i], sin_b[i], 0.5 * length_b[i], 0.5 * width_b[i])
                for i in range(n)]
    np.testing.assert_array_equal(compiled, depth)
    assert (depth >= 0).any() and (depth < 0).any()

    p0, p1 = center_a, center_a + rng.uniform(-3.0, 3.0, (n, 2))
    p1[: n // 8, 1] = p0[: n // 8, 1]  # parallel to the x slab of the axis-aligned boxes
    p1[n // 8 : n // 4, 0] = p0[n // 8 : n // 4, 0]  # parallel to the y slab
    p1[-n // 8 :] = p0[-n // 8 :]  # degenerate: a point-in-box test
    touches = segment_intersects_box(p0, p1, center_b, heading_b, length_b, width_b)
    compiled = [score_kernels.segment_touches_box(*p0[i], *p1[i], *center_b[i], cos_b[i], sin_b[i], 0.5 * length_b[i],
                                                  0.5 * width_b[i]) for i in range(n)]
    np.testing.assert_array_equal(compiled, touches)
    for part in (slice(0, n // 4), slice(-n // 8, None), slice(None)):
        assert touches[part].any() and not touches[part].all()
    # touching counts: segments ending on the edge / corner of the box [-1, 3] x [1, 3] (exact in binary)
    for x0, y0, x1, y1 in ((3.0, 2.0, 4.0, 2.0), (3.0, 3.0, 4.0, 4.0), (0.0, 3.0, 0.0, 5.0), (3.0, 3.0, 3.0, 3.0)):
        assert segment_intersects_box(np.array([x0, y0]), np.array([x1, y1]), np.array([1.0, 2.0]), 0.0, 4.0, 2.0)
        assert score_kernels.segment_touches_box(x0, y0, x1, y1, 1.0, 2.0, 1.0, 0.0, 2.0, 1.0)


def _area_flags_reference(ctx, center, heading):
    """MULTIPLE_LANES / NON_DRIVABLE from the map's own look-ups of the four corners, as sets of polygons."""
    corners = box_corners(center, heading, ctx.vehicle.length, ctx.vehicle.width)  # (N, 4, 2)
    polygons = ctx.road.lanes_at(corners).astype(int)  # (N, 4 corners, 4 slots)
    drivable = ctx.road.is_drivable(corners)
    extra = len(ctx.on_route) - 1  # the drivable area outside the lanes, one more polygon
    polygons[..., 0] = np.where((polygons[..., 0] < 0) & drivable, extra, polygons[..., 0])
    multiple = []
    for box in polygons:
        held = {p for p in box.ravel() if p >= 0}
        holds_all = any(all(p in corner for corner in box) for p in box[0] if p >= 0)
        multiple.append(len(held) > 1 and not holds_all)
    return np.array(multiple), ~drivable.all(axis=-1)


def test_area_flags_match_the_corner_lookups():
    scene = scene_with(spec=RoadSpec(num_lanes=3, length=300.0, speed_limit=15.0))  # lanes joined every 50 m
    parking = np.array([[40.0, -1.75], [90.0, -1.75], [90.0, -7.0], [40.0, -7.0]])  # beside lane 0, in no lane
    scene = dataclasses.replace(scene, map=dataclasses.replace(scene.map, areas=(parking,)))
    ctx = context(scene, straight(10.0))
    rng = np.random.default_rng(6)
    center = np.stack([rng.uniform(30.0, 110.0, 4000), rng.uniform(-9.0, 11.0, 4000)], axis=-1)
    heading = rng.uniform(-0.6, 0.6, 4000)
    multiple, off_road = score_module._area_flags(ctx, center, heading)
    want_multiple, want_off_road = _area_flags_reference(ctx, center, heading)
    np.testing.assert_array_equal(multiple, want_multiple)
    np.testing.assert_array_equal(off_road, want_off_road)
    assert multiple.any() and not multiple.all() and off_road.any() and not off_road.all()
    in_parking = (center[:, 0] > 45.0) & (center[:, 0] < 85.0) & (center[:, 1] < -4.0) & (center[:, 1] > -5.0)
    assert in_parking.any() and not off_road[in_parking & (np.abs(heading) < 0.2)].any()


def test_offroad_excursion_is_the_deepest_corner_everywhere():
    """The compiled term interpolates only the corners near the boundary: it must equal the bilinear signed
    distance of every corner, maximised, also where the raster's boundary turns corners (a bend)."""
    spec = RoadSpec(num_lanes=3, length=300.0, radius=60.0)  # lanes about the centre (0, 60) [m]
    ctx = context(make_scene(spec, ego_lane=1, ego_s=EGO_S), straight(10.0))
    rng = np.random.default_rng(8)
    shape = (2, 300, 5)
    angle = rng.uniform(0.0, 300.0 / 60.0, shape[:-1])[..., None] + rng.normal(0.0, 0.005, shape)
    radius = rng.uniform(60.0 - 2.5 * 3.5 - 3.0, 60.0 + 0.5 * 3.5 + 3.0, shape[:-1])[..., None]
    radius[:, :20] = 75.0  # beyond the raster's 5 m margin around the road: the distance outside is added
    states = np.zeros(shape + (7,))
    states[..., StateIndex.X] = radius * np.sin(angle)
    states[..., StateIndex.Y] = 60.0 - radius * np.cos(angle)
    states[..., StateIndex.HEADING] = angle + rng.uniform(-0.8, 0.8, shape[:-1])[..., None]
    ego = score_module._ego(states, ctx)
    corners = box_corners(ego.center, ego.heading, ctx.vehicle.length, ctx.vehicle.width)
    deepest = np.maximum(ctx.road.signed_distance(corners).max(axis=(-2, -1)), 0.0)
    excursion = score_module._offroad_excursion(ego, ctx)
    np.testing.assert_array_equal(excursion, deepest)
    assert (excursion == 0.0).any() and ((excursion > 0.0) & (excursion < 0.1)).any()
    assert not ctx.road.raster.grid.cell_of(corners[:, :20])[2].all()  # corners beyond the raster
