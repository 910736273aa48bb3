"""nuPlan / interPlan metrics on constructed run logs, and the run-log files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from interact.core.dynamics import center_xy
from interact.core.geometry import interpolate_polyline
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.types import AgentType, Route, VehicleParams
from interact.scenes.synthetic import RoadSpec, build_road, lane_ids_along
from interact.sim import metrics as m
from interact.sim.log import InvalidRunLogError, RunLog, Tracks

DT = 0.1
SPEC = RoadSpec(num_lanes=2, length=300.0, speed_limit=15.0)
ROAD = build_road(SPEC)
D = VehicleParams().rear_axle_to_center


def ego_run(speed, steps=30, x0=20.0, y=0.0, heading=0.0, accel=None):
    """Rear-axle states (steps+1, 7) driving along ``heading`` at ``speed`` [m/s] (scalar or per step)."""
    v = np.broadcast_to(np.asarray(speed, float), (steps + 1,)).copy()
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    states = np.zeros((steps + 1, 7))
    states[:, 0] = x0 + s * np.cos(heading)
    states[:, 1] = y + s * np.sin(heading)
    states[:, 2] = heading
    states[:, 3] = v
    states[:, 4] = 0.0 if accel is None else accel
    return states


def tracks(*agents, steps=30):
    """Tracks from agents given as dicts: x0, y0 (box centre) and vx, vy [m/s], optional length, width, type."""
    t = np.arange(steps + 1)[:, None] * DT
    a = list(agents)
    vx = np.array([g.get("vx", 0.0) for g in a])[None]
    vy = np.array([g.get("vy", 0.0) for g in a])[None]
    x = np.array([g["x0"] for g in a])[None] + vx * t
    y = np.array([g["y0"] for g in a])[None] + vy * t
    heading = np.broadcast_to(np.array([g.get("heading", 0.0) for g in a])[None], x.shape)
    return Tracks(
        ids=tuple(f"a{i}" for i in range(len(a))),
        types=np.array([int(g.get("type", AgentType.VEHICLE)) for g in a], np.int8),
        length=np.array([g.get("length", 4.5) for g in a]),
        width=np.array([g.get("width", 2.0) for g in a]),
        x=x, y=y, heading=heading.copy(), vx=np.broadcast_to(vx, x.shape).copy(),
        vy=np.broadcast_to(vy, x.shape).copy(), valid=np.ones(x.shape, bool),
    )


def make_log(ego, agents=None, expert=None, road=ROAD, route_lane=0, route=None):
    route = route or Route(lane_ids_along(SPEC, road, route_lane))
    return RunLog(map=road, route=route, ego=ego, agents=agents or Tracks.empty(len(ego)),
                  expert=ego if expert is None else expert, scenario_id="test", seed=3)


# ---------------------------------------------------------------------------------------------- collisions
def test_rear_end_by_a_follower_is_not_at_fault():
    ego = ego_run(10.0)
    follower = tracks({"x0": 20.0 - 2.25 - 3.0, "y0": 0.0, "vx": 15.0})  # front 1.9 m behind the ego, 5 m/s faster
    result = m.no_ego_at_fault_collisions(make_log(ego, follower))
    assert result.details["collisions"][0]["type"] == "ACTIVE_REAR"
    assert result.score == 1.0


def test_ego_hitting_a_slower_leader_is_at_fault():
    ego = ego_run(15.0)
    leader = tracks({"x0": 20.0 + 4.049 + 3.0 + 2.25, "y0": 0.0, "vx": 5.0})
    result = m.no_ego_at_fault_collisions(make_log(ego, leader))
    assert result.details["collisions"][0]["type"] == "ACTIVE_FRONT"
    assert result.score == 0.0


def test_lateral_contact_while_straddling_two_lanes_is_at_fault():
    ego = ego_run(10.0, y=1.75)  # on the lane boundary: corners in lanes 0 and 1
    side = tracks({"x0": 20.0 + D, "y0": 5.5, "vx": 10.0, "vy": -1.5, "length": 4.0})
    result = m.no_ego_at_fault_collisions(make_log(ego, side))
    assert result.details["collisions"][0]["type"] == "ACTIVE_LATERAL"
    assert result.score == 0.0


def test_lateral_contact_inside_its_lane_is_not_at_fault():
    ego = ego_run(10.0, y=0.0)
    side = tracks({"x0": 20.0 + D, "y0": 3.5, "vx": 10.0, "vy": -1.5, "length": 4.0})
    result = m.no_ego_at_fault_collisions(make_log(ego, side))
    assert result.details["collisions"][0]["type"] == "ACTIVE_LATERAL"
    assert result.score == 1.0


def test_static_objects_score_half_for_one_and_zero_for_two():
    ego = ego_run(10.0)
    cone = {"x0": 35.0, "y0": 0.0, "length": 0.5, "width": 0.5, "type": AgentType.STATIC}
    one = m.no_ego_at_fault_collisions(make_log(ego, tracks(cone)))
    two = m.no_ego_at_fault_collisions(make_log(ego, tracks(cone, {**cone, "x0": 45.0})))
    assert one.details["collisions"][0]["type"] == "STOPPED_TRACK"
    assert (one.score, two.score) == (0.5, 0.0)
    assert two.details["at_fault_counts"] == {"vehicle": 0, "vru": 0, "object": 2}


def test_stopped_ego_hit_is_not_at_fault():
    ego = ego_run(0.0)
    follower = tracks({"x0": 10.0, "y0": 0.0, "vx": 8.0})
    result = m.no_ego_at_fault_collisions(make_log(ego, follower))
    assert result.details["collisions"][0]["type"] == "STOPPED_EGO"
    assert result.score == 1.0


# ---------------------------------------------------------------------------------------------- map compliance
@pytest.mark.parametrize(("outside", "expected"), [(0.2, 1.0), (0.5, 0.0)])
def test_drivable_area_tolerance(outside, expected):
    # The right corners lie ``outside`` metres beyond the road's right edge (y = -1.75).
    y = -1.75 - outside + 0.5 * VehicleParams().width
    result = m.drivable_area_compliance(make_log(ego_run(10.0, y=y)))
    assert result.score == expected
    assert result.details["max_distance_outside_m"] == pytest.approx(outside, abs=0.05)


def two_way_road():
    east = Lane("east", np.array([[0.0, 0.0], [200.0, 0.0]]), np.full(2, 3.5), 15.0, opposite="west")
    west = Lane("west", np.array([[200.0, 3.5], [0.0, 3.5]]), np.full(2, 3.5), 15.0, opposite="east")
    return RoadMap({"east": east, "west": west})


@pytest.mark.parametrize(("distance", "expected"), [(1.0, 1.0), (3.0, 0.5), (7.0, 0.0)])
def test_driving_direction_thresholds(distance, expected):
    # Wrong way on the west lane for ``distance`` metres within one second, then stopped.
    speed = np.where(np.arange(31) < 10, distance / 1.0, 0.0)
    road = two_way_road()
    log = make_log(ego_run(speed, y=3.5), road=road, route=Route(("east",)))
    result = m.driving_direction_compliance(log)
    assert result.details["max_negative_progress_m"] == pytest.approx(distance, abs=1e-6)
    assert result.score == expected
    # The same drive on the east lane goes with the traffic.
    assert m.driving_direction_compliance(make_log(ego_run(speed), road=road, route=Route(("east",)))).score == 1.0


def junction_road():
    """A four-way junction at the origin: approach ``w_in`` (y = -1.75, eastbound) and exit ``n_out``
    (x = 1.75, northbound) joined by the left-turn connector ``left`` (radius 13.25 m about (-11.5, 11.5)), plus
    the straight connectors it crosses at about 137 deg to their direction: ``e_straight`` (westbound, y = 1.75)
    and ``n_straight`` (southbound, x = -1.75). They come first, so a point lookup reports them before ``left``."""
    w, r = 3.5, 13.25
    theta = np.linspace(-np.pi / 2, 0.0, 40)
    arc = np.stack([-11.5 + r * np.cos(theta), 11.5 + r * np.sin(theta)], axis=-1)

    def lane(lane_id, pts, kind=LaneKind.DRIVING, succ=(), pred=()):
        return Lane(lane_id, np.asarray(pts, float), np.full(len(pts), w), 15.0, kind=kind, successors=succ,
                    predecessors=pred)

    lanes = [
        lane("e_straight", [[11.5, 1.75], [-11.5, 1.75]], LaneKind.CONNECTOR),
        lane("n_straight", [[-1.75, 11.5], [-1.75, -11.5]], LaneKind.CONNECTOR),
        lane("w_in", [[-80.0, -1.75], [-11.5, -1.75]], succ=("left",)),
        lane("left", arc, LaneKind.CONNECTOR, succ=("n_out",), pred=("w_in",)),
        lane("n_out", [[1.75, 11.5], [1.75, 80.0]], pred=("left",)),
    ]
    return RoadMap({lane.id: lane for lane in lanes})


def left_turn(road, speed=8.0):
    """Rear-axle states of an ego whose centre drives ``w_in`` -> ``left`` -> ``n_out`` at ``speed`` [m/s]."""
    xy, s = road.chain_polyline(("w_in", "left", "n_out"))
    s_centre = np.arange(40.0, 110.0, speed * DT)
    centre, heading = interpolate_polyline(xy, s, s_centre)
    heading = np.unwrap(heading)
    states = np.zeros((len(s_centre), 7))
    states[:, 0] = centre[:, 0] - D * np.cos(heading)
    states[:, 1] = centre[:, 1] - D * np.sin(heading)
    states[:, 2], states[:, 3] = heading, speed
    return states


def test_driving_direction_follows_the_driven_connector_through_a_junction():
    road = junction_road()
    ego = left_turn(road)
    log = make_log(ego, road=road, route=Route(("w_in", "left", "n_out")))
    here = road.lanes_at(center_xy(ego, log.vehicle))
    assert np.isin(here[:, 0], [road.lane_index["e_straight"], road.lane_index["n_straight"]]).sum() >= 8
    lanes = m.driven_lanes(log)
    names = [road.lane_ids[i] for i in lanes]
    assert set(names) == {"w_in", "left", "n_out"}
    assert names == sorted(names, key=("w_in", "left", "n_out").index)  # in driving order, never back
    result = m.driving_direction_compliance(log)
    assert result.score == 1.0 and result.details["max_negative_progress_m"] < 1e-6
    # The same turn driven backwards (reversing from n_out to w_in) is wrong-way driving on every lane.
    back = ego[::-1].copy()
    back[:, 3] = -back[:, 3]
    reverse = m.driving_direction_compliance(make_log(back, road=road, route=Route(("w_in", "left", "n_out"))))
    assert reverse.score == 0.0 and reverse.details["max_negative_progress_m"] > DIRECTION_BACKWARD_M


DIRECTION_BACKWARD_M = 7.0
"""[m] in 1 s at 8 m/s, beyond nuPlan's 6 m violation threshold."""


def test_wrong_way_connector_counts_when_no_lane_of_the_ego_holds_it():
    # Driving the southbound n_straight connector northwards: it is the only lane there, so it is the ego's.
    road = junction_road()
    ego = ego_run(8.0, steps=20, x0=-1.75 - D, y=-10.0 - D, heading=np.pi / 2)
    ego[:, 0] = -1.75
    ego[:, 1] = -11.0 - D + 8.0 * DT * np.arange(21)
    result = m.driving_direction_compliance(make_log(ego, road=road, route=Route(("w_in", "left", "n_out"))))
    assert result.score == 0.0


def test_speed_limit_compliance():
    assert m.speed_limit_compliance(make_log(ego_run(15.0))).score == 1.0
    assert m.speed_limit_compliance(make_log(ego_run(15.0 + 2.23))).score == 0.0
    assert m.speed_limit_compliance(make_log(ego_run(15.0 + 2.23 / 2))).score == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------- progress
def test_progress_ratio_and_making_progress():
    expert = ego_run(10.0, steps=100)  # 100 m
    half = m.ego_progress_along_expert_route(make_log(ego_run(5.0, steps=100), expert=expert))
    assert half.score == pytest.approx(0.5, abs=1e-9)
    assert half.details["expert_progress_m"] == pytest.approx(100.0)
    slow = make_log(ego_run(1.0, steps=100), expert=expert)  # 10 m: ratio 0.1
    assert m.ego_progress_along_expert_route(slow).score == pytest.approx(0.1)
    assert m.ego_is_making_progress(slow).score == 0.0
    assert m.ego_is_making_progress(make_log(ego_run(2.5, steps=100), expert=expert)).score == 1.0
    faster = m.ego_progress_along_expert_route(make_log(ego_run(15.0, steps=100), expert=expert))
    assert faster.score == 1.0
    # Both below the 2 m threshold: full marks; falling back more than 2 m: 0.
    assert m.ego_progress_along_expert_route(make_log(ego_run(0.1), expert=ego_run(0.5))).score == 1.0
    back = ego_run(10.0, heading=np.pi, x0=60.0)
    back[:, 2] = 0.0  # reversing
    assert m.ego_progress_along_expert_route(make_log(back, expert=expert)).score == 0.0


# ---------------------------------------------------------------------------------------------- TTC
def test_ttc_violation_vs_safe_following():
    front = 20.0 + 4.049
    closing = tracks({"x0": front + 3.0 + 2.25, "y0": 0.0, "vx": 10.0}, steps=5)  # 3 m gap closing at 5 m/s
    result = m.time_to_collision_within_bound(make_log(ego_run(15.0, steps=5), closing))
    assert result.score == 0.0
    # The last step's 0.5 m gap closes exactly at 0.1 s; touching boxes do not overlap, so 0.2 s.
    assert result.details["min_ttc_s"] == pytest.approx(0.2)
    safe = tracks({"x0": front + 20.0 + 2.25, "y0": 0.0, "vx": 10.0}, steps=5)
    assert m.time_to_collision_within_bound(make_log(ego_run(10.0, steps=5), safe)).score == 1.0
    # An oncoming car in the neighbour lane is not ahead of an ego inside its lane.
    oncoming = tracks({"x0": front + 20.0, "y0": 3.5, "vx": -10.0, "heading": np.pi}, steps=5)
    assert m.time_to_collision_within_bound(make_log(ego_run(10.0, steps=5), oncoming)).score == 1.0


# ---------------------------------------------------------------------------------------------- comfort
def test_comfort_bounds():
    assert m.ego_is_comfortable(make_log(ego_run(10.0))).score == 1.0
    speed = np.maximum(15.0 - 6.0 * DT * np.arange(31), 0.0)
    harsh = m.ego_is_comfortable(make_log(ego_run(speed, accel=-6.0)))
    assert harsh.score == 0.0
    assert not harsh.details["lon_accel"]["within_bound"]
    gentle = ego_run(np.maximum(15.0 - 2.0 * DT * np.arange(31), 0.0), accel=-2.0)
    assert m.ego_is_comfortable(make_log(gentle)).score == 1.0


def test_centre_acceleration_adds_the_yaw_terms():
    ego = ego_run(10.0)
    ego[:, 6] = 0.5  # constant yaw rate: a_x(centre) = d * omega^2
    assert m.comfort_signals(make_log(ego))["lon_accel"] == pytest.approx(np.full(31, D * 0.25))


# ---------------------------------------------------------------------------------------------- interPlan
SPEC3 = RoadSpec(num_lanes=3, length=300.0)
ROAD3 = build_road(SPEC3)


def lane_change_log(start_lane, end_lane, goal_lane):
    ego = ego_run(10.0, steps=40)
    ego[:, 1] = np.linspace(start_lane, end_lane, 41) * SPEC3.lane_width
    route = Route(lane_ids_along(SPEC3, ROAD3, goal_lane))
    return make_log(ego, road=ROAD3, route=route)


@pytest.mark.parametrize(("start", "end", "goal", "expected"), [
    (0, 2, 2, 1.0), (0, 1, 2, 0.5), (0, 0, 2, 0.0), (1, 1, 1, 1.0), (1, 2, 1, 0.5), (2, 0, 1, 0.0),
])
def test_lane_changes_to_goal(start, end, goal, expected):
    result = m.lane_changes_to_goal(lane_change_log(start, end, goal))
    assert result.score == expected
    assert result.details["initial_lane_changes"] == abs(goal - start)


# ---------------------------------------------------------------------------------------------- aggregation
def test_aggregation_weights():
    ones = {name: 1.0 for name in (*m.MULTIPLICATIVE, "ego_progress_along_expert_route",
                                   "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable")}
    assert m.aggregate({**ones, "time_to_collision_within_bound": 0.0})["score"] == pytest.approx(11 / 16)
    assert m.aggregate({**ones, "speed_limit_compliance": 0.0})["score"] == pytest.approx(12 / 16)
    assert m.aggregate({**ones, "ego_is_comfortable": 0.0})["score"] == pytest.approx(14 / 16)
    gated = m.aggregate({**ones, "no_ego_at_fault_collisions": 0.5, "ego_is_comfortable": 0.0})
    assert (gated["multiplicative"], gated["score"]) == (0.5, pytest.approx(0.5 * 14 / 16))
    lane = m.aggregate({**ones, "lane_changes_to_goal": 0.0})
    assert lane["score"] == pytest.approx(16 / 20)


def test_cls_score_of_a_clean_run_and_of_a_crash():
    clean = m.cls_score(make_log(ego_run(10.0)))
    assert clean["score"] == 1.0
    assert set(m.MULTIPLICATIVE) <= set(clean) and "lane_changes_to_goal" not in clean
    ego = ego_run(15.0)
    leader = tracks({"x0": 20.0 + 4.049 + 3.0 + 2.25, "y0": 0.0, "vx": 5.0})
    crash = m.cls_score(make_log(ego, leader, expert=ego_run(10.0)), lane_changes=True)
    assert crash["no_ego_at_fault_collisions"] == 0.0 and crash["score"] == 0.0
    assert crash["time_to_collision_within_bound"] == 0.0 and "lane_changes_to_goal" in crash


# ---------------------------------------------------------------------------------------------- files
def rich_log():
    rng = np.random.default_rng(0)
    ego = ego_run(10.0)
    ego[:, 4:] = rng.normal(size=(31, 3))
    agents = tracks({"x0": 60.0, "y0": 3.5, "vx": 9.0}, {"x0": 90.0, "y0": 0.0, "type": AgentType.STATIC})
    agents.valid[:5, 0] = False
    route = Route(lane_ids_along(SPEC, ROAD, 1), goal_xy=np.array([299.0, 3.5]))
    return RunLog(map=ROAD, route=route, ego=ego, agents=agents, expert=ego_run(11.0, steps=35),
                  vehicle=VehicleParams(width=2.0), scenario_id="lane-change-high-cautious-7", seed=7,
                  metadata={"suite": "lane-change", "density": "high"})


def test_save_load_round_trip_is_exact(tmp_path):
    log = rich_log()
    path = log.save(tmp_path / "out")
    assert path == tmp_path / "out" / "run.json" and (tmp_path / "out" / "run.npz").exists()
    back = RunLog.load(tmp_path / "out")
    for name in ("ego", "expert"):
        assert np.array_equal(getattr(back, name), getattr(log, name))
    for name in ("types", "length", "width", "x", "y", "heading", "vx", "vy", "valid"):
        a, b = getattr(back.agents, name), getattr(log.agents, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert back.agents.ids == log.agents.ids
    assert (back.scenario_id, back.seed, back.metadata, back.dt, back.vehicle) == (
        log.scenario_id, log.seed, log.metadata, log.dt, log.vehicle)
    assert back.route.lane_ids == log.route.lane_ids and np.array_equal(back.route.goal_xy, log.route.goal_xy)
    assert list(back.map.lanes) == list(log.map.lanes)
    for lane_id, lane in log.map.lanes.items():
        other = back.map.lanes[lane_id]
        assert np.array_equal(other.centerline, lane.centerline) and other.successors == lane.successors
    assert m.cls_score(back) == m.cls_score(log)
    assert RunLog.load(path).scenario_id == log.scenario_id  # the JSON path works too


def test_corrupt_files_raise_one_clear_error(tmp_path):
    path = rich_log().save(tmp_path / "a.json")
    npz = tmp_path / "a.npz"
    blob = npz.read_bytes()
    npz.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(InvalidRunLogError, match=r"a\.npz.*digest"):
        RunLog.load(path)
    npz.write_bytes(blob)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(InvalidRunLogError, match=r"a\.json.*not valid JSON"):
        RunLog.load(path)
    doc = json.loads(text)
    path.write_text(json.dumps({**doc, "version": 99}))
    with pytest.raises(InvalidRunLogError, match="unsupported interact-runlog version 99"):
        RunLog.load(path)
    path.write_text(json.dumps({**doc, "format": "interact-scene"}))
    with pytest.raises(InvalidRunLogError, match="not an interact-runlog document"):
        RunLog.load(path)
    with pytest.raises(InvalidRunLogError, match="does not exist"):
        RunLog.load(tmp_path / "missing")


def test_run_log_checks_shapes():
    with pytest.raises(ValueError, match="agents.x"):
        RunLog(map=ROAD, route=Route(()), ego=ego_run(10.0), agents=tracks({"x0": 1.0, "y0": 0.0}, steps=5),
               expert=ego_run(10.0))


# ---------------------------------------------------------------------------------------------- plan consistency
def test_plan_consistency_compares_the_executed_position_2s_after_each_plan():
    ego = ego_run(10.0, steps=60)
    k = 20
    plan = np.full((61, 41, 2), np.nan, np.float32)
    offset = np.linspace(0.0, 1.0, 61 - k)  # plan t's 2 s pose lies offset[t] m beside where the ego got to
    for t in range(61 - k):
        plan[t, :, 0] = ego[t, 0] + 10.0 * DT * np.arange(41)
        plan[t, :, 1] = ego[t, 1]
        plan[t, k, 1] += offset[t]
    plan[5] = np.nan  # a step without a plan is left out
    log = RunLog(map=ROAD, route=Route(lane_ids_along(SPEC, ROAD, 0)), ego=ego, agents=Tracks.empty(61),
                 expert=ego, plan_xy=plan)
    result = m.plan_consistency(log)
    kept = np.delete(offset, 5)
    assert result.steps == len(kept) == 40
    assert result.mean_m == pytest.approx(kept.mean(), abs=1e-5)
    assert result.p95_m == pytest.approx(np.percentile(kept, 95), abs=1e-5)
    assert m.plan_consistency(log, horizon_s=1.0).mean_m == pytest.approx(0.0, abs=1e-5)
    # Nothing to compare: no plans (an expert run), a run shorter than 2 s, plans shorter than 2 s.
    assert m.plan_consistency(make_log(ego)) is None
    short = ego_run(10.0, steps=15)
    assert m.plan_consistency(RunLog(map=ROAD, route=log.route, ego=short, agents=Tracks.empty(16), expert=short,
                                     plan_xy=plan[:16])) is None
    assert m.plan_consistency(RunLog(map=ROAD, route=log.route, ego=ego, agents=Tracks.empty(61), expert=ego,
                                     plan_xy=plan[:, :10])) is None
    # A diagnostic only: the score of the run does not depend on the plans.
    assert m.cls_score(log) == m.cls_score(make_log(ego))
