"""Synthetic roads and traffic, and the committed reference scene."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import interact.scenes.synthetic as syn
from interact.core.geometry import box_corners, box_overlap_depth, points_in_polygon, project_to_polyline
from interact.core.scene_file import scene_to_dict
from interact.core.timing import DT
from interact.core.types import Scene
from interact.scenes.synthetic import (
    REFERENCE_SCENE_PATH,
    RoadSpec,
    build_road,
    dense_traffic_scene,
    load_reference_scene,
    reference_scene,
)

REPO = Path(__file__).resolve().parents[1]
REGENERATE = "regenerate it with `python -m interact.scenes.synthetic --write-reference`"

SPECS = {
    "straight": RoadSpec(num_lanes=3, length=300.0),
    "curved_left": RoadSpec(num_lanes=3, length=200.0, radius=80.0),
    "curved_right": RoadSpec(num_lanes=2, length=200.0, radius=-120.0),
    "lane_drop": RoadSpec(num_lanes=3, length=300.0, drop_at=140.0),
    "four_lanes": RoadSpec(num_lanes=4, length=250.0, lane_width=3.2, speed_limit=25.0),
}


def _ego_box(scene: Scene) -> tuple[np.ndarray, float, float, float]:
    v = scene.vehicle
    return scene.ego.center_xy(v), scene.ego.heading, v.length, v.width


def _assert_boxes_on_road_and_apart(scene: Scene) -> None:
    a = scene.agents
    xy, heading = a.current_xy(), a.heading[:, -1]
    corners = box_corners(xy, heading, a.length, a.width)  # (A, 4, 2)
    # exact: every corner lies in some lane polygon; and the raster agrees
    in_lane = np.zeros(corners.shape[:2], bool)
    for lane in scene.map.lanes.values():
        in_lane |= points_in_polygon(corners, lane.polygon)
    assert in_lane.all(), np.asarray(a.ids)[~in_lane.all(axis=1)]
    assert scene.map.is_drivable(corners).all()
    ego_c, ego_h, ego_l, ego_w = _ego_box(scene)
    ego_corners = box_corners(ego_c, ego_h, ego_l, ego_w)
    assert np.any([points_in_polygon(ego_corners, lane.polygon) for lane in scene.map.lanes.values()], axis=0).all()
    # no two boxes overlap, and none overlaps the ego
    depth = box_overlap_depth(xy[:, None], heading[:, None], a.length[:, None], a.width[:, None],
                              xy[None], heading[None], a.length[None], a.width[None])
    np.fill_diagonal(depth, -np.inf)
    assert depth.max() < 0.0
    assert box_overlap_depth(ego_c, ego_h, ego_l, ego_w, xy, heading, a.length, a.width).max() < 0.0


# ---------------------------------------------------------------------------------------------- the builder
@pytest.mark.parametrize("name", sorted(SPECS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dense_traffic_is_on_the_road_and_does_not_overlap(name, seed):
    spec = SPECS[name]
    scene = dense_traffic_scene(seed, spec=spec, ego_lane=1).validate()
    assert scene.agents.num >= 4 * spec.num_lanes  # dense: gaps of 10-33 m
    _assert_boxes_on_road_and_apart(scene)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_gaps_are_bumper_gaps_along_each_lane(name):
    spec = SPECS[name]
    gap_range = (10.0, 33.0)
    vehicles = syn.traffic(spec, np.random.default_rng(5), gap_range=gap_range)
    road = build_road(spec)
    for k in range(spec.num_lanes):
        mine = sorted((v for v in vehicles if v.k == k), key=lambda v: v.s)
        xy, s = road.chain_polyline(syn.lane_ids_along(spec, road, k))
        centres = np.array([syn.pose_on_lane(spec, k, v.s)[:2] for v in mine])
        s_lane, lateral = project_to_polyline(centres, xy, s)
        np.testing.assert_allclose(lateral, 0.0, atol=0.02)
        half = np.array([v.length for v in mine]) / 2
        gaps = (s_lane[1:] - half[1:]) - (s_lane[:-1] + half[:-1])
        # exact up to the chord error of the sampled centreline on bends
        assert gaps.min() >= gap_range[0] - 0.05 and gaps.max() <= gap_range[1] + 0.05, (k, gaps)
        assert s_lane[0] - half[0] >= 0.0 and s_lane[-1] + half[-1] <= s[-1] + 1e-9


@pytest.mark.parametrize("name", sorted(SPECS))
def test_agent_histories_follow_the_lane_at_constant_speed(name):
    spec = SPECS[name]
    scene = dense_traffic_scene(3, spec=spec)
    a = scene.agents
    assert a.history_len == syn.HISTORY_STEPS and a.types.dtype == np.int8
    speed = np.hypot(a.vx, a.vy)
    np.testing.assert_allclose(speed, np.broadcast_to(speed[:, -1:], speed.shape), atol=1e-12)
    step = np.hypot(np.diff(a.x, axis=1), np.diff(a.y, axis=1))
    np.testing.assert_allclose(step, speed[:, 1:] * DT, rtol=1e-3)  # chord vs arc on bends
    np.testing.assert_allclose(np.cos(a.heading - np.arctan2(a.vy, a.vx)), 1.0, atol=1e-12)
    for i in range(a.num):  # heading is the lane's
        lane_id, dist = scene.map.nearest_lane(a.current_xy()[i], heading=float(a.heading[i, -1]))
        lane = scene.map.lanes[lane_id]
        s, _ = project_to_polyline(a.current_xy()[i], lane.centerline, lane.arclength)
        lane_h = np.interp(s, lane.arclength, np.unwrap(lane.heading))
        assert dist == 0.0 and abs(np.sin(lane_h - a.heading[i, -1])) < 0.02


def test_history_before_the_road_start_is_invalid():
    spec = SPECS["straight"]
    agents = syn.agents_from_vehicles(spec, [syn.Vehicle(0, 5.0, 10.0), syn.Vehicle(1, 100.0, 10.0)])
    # 5 m at 10 m/s: on the road for the last 0.5 s (steps -5..0) only
    np.testing.assert_array_equal(agents.valid[0], np.arange(-20, 1) >= -5)
    assert agents.valid[1].all()


@pytest.mark.parametrize("name", sorted(SPECS))
def test_lane_graph_is_consistent(name):
    spec = SPECS[name]
    road = build_road(spec)
    for lane in road.lanes.values():
        for succ in lane.successors:
            assert lane.id in road.lanes[succ].predecessors
            np.testing.assert_allclose(lane.centerline[-1], road.lanes[succ].centerline[0], atol=1e-9)
        if lane.left is not None:
            assert road.lanes[lane.left].right == lane.id
        assert lane.kind == 0 and lane.opposite is None
    assert road.metadata["spec"] == dataclasses.asdict(spec)
    assert json.loads(json.dumps(road.metadata)) == road.metadata


def test_curved_road_is_concentric_and_turns_the_right_way():
    left, right = build_road(SPECS["curved_left"]), build_road(SPECS["curved_right"])
    end_left = left.lanes["3_0"].heading[-1]
    end_right = right.lanes["3_0"].heading[-1]
    assert end_left == pytest.approx(200.0 / 80.0, abs=0.03) and end_right == pytest.approx(-200.0 / 120.0, abs=0.03)
    # lanes are parallel: every point of lane 1 is one lane width left of lane 0's centreline
    for road, spec in ((left, SPECS["curved_left"]), (right, SPECS["curved_right"])):
        xy0, s0 = road.chain_polyline(syn.lane_ids_along(spec, road, 0))
        xy1, _ = road.chain_polyline(syn.lane_ids_along(spec, road, 1))
        _, lateral = project_to_polyline(xy1, xy0, s0)
        np.testing.assert_allclose(lateral, spec.lane_width, atol=1e-2)


def test_lane_drop_forces_a_lane_change():
    spec = SPECS["lane_drop"]
    road = build_road(spec)
    last = road.lanes["2_0"]  # 100..140 m
    assert last.successors == () and last.centerline[-1].tolist() == [140.0, 0.0]
    assert "3_0" not in road.lanes and road.lanes["3_1"].right is None and road.lanes["2_1"].right == "2_0"
    scene = syn.make_scene(spec, ego_lane=0, ego_s=60.0, goal_lane=1)
    assert scene.route.lane_ids[0] == road.lanes["1_0"].left
    assert scene.route.lane_ids[-1] == "5_1"
    np.testing.assert_allclose(scene.route.goal_xy, [300.0, 3.5])


def test_same_seed_same_scene_and_different_seed_different_scene():
    a, b, c = (scene_to_dict(dense_traffic_scene(seed)) for seed in (4, 4, 5))
    assert a == b and a != c


@pytest.mark.parametrize(
    "kwargs",
    [dict(num_lanes=0), dict(length=-1.0), dict(radius=5.0), dict(radius=-1.0), dict(drop_at=400.0),
     dict(num_lanes=1, drop_at=50.0), dict(point_spacing=0.0)],
)
def test_road_spec_rejects_impossible_roads(kwargs):
    with pytest.raises(ValueError, match="RoadSpec"):
        RoadSpec(**kwargs)


# ---------------------------------------------------------------------------------------------- reference
@pytest.fixture(scope="module")
def reference() -> Scene:
    return load_reference_scene()


def test_committed_reference_equals_the_recipe(reference):
    committed = json.loads(REFERENCE_SCENE_PATH.read_text())
    generated = json.loads(json.dumps(scene_to_dict(reference_scene())))
    assert committed == generated, f"{REFERENCE_SCENE_PATH} drifted from reference_scene(); {REGENERATE}"
    assert scene_to_dict(reference) == generated


def test_entry_point_writes_the_committed_bytes(tmp_path, monkeypatch, capsys):
    target = tmp_path / "reference.json"
    monkeypatch.setattr(syn, "REFERENCE_SCENE_PATH", target)
    syn._main(["--write-reference"])
    assert target.read_bytes() == REFERENCE_SCENE_PATH.read_bytes(), REGENERATE
    assert str(target) in capsys.readouterr().out
    with pytest.raises(SystemExit):
        syn._main([])


def test_reference_is_shipped_as_package_data():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    assert REFERENCE_SCENE_PATH == REPO / "interact" / "scenes" / "data" / "reference.json"
    package_data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert any(REFERENCE_SCENE_PATH.match(f"interact/scenes/{pattern}") for pattern in package_data["interact.scenes"])


def test_reference_scene_content(reference):
    a, ego = reference.agents, reference.ego
    ego_c, ego_h, ego_l, ego_w = _ego_box(reference)
    dist = np.hypot(*(a.current_xy() - ego_c).T)
    assert 28 <= int((dist <= 150.0).sum()) <= 34 and a.num <= 34
    _assert_boxes_on_road_and_apart(reference)

    road, route = reference.map, reference.route
    ego_lane, d = road.nearest_lane(np.array([ego.x, ego.y]), heading=ego.heading)
    assert d == 0.0 and ego_lane not in route.lane_ids
    # a lane change is needed: the ego's lane ends ~100 m ahead, the route starts on its left neighbour
    assert road.lanes[ego_lane].left == route.lane_ids[0]
    chain = road.follow(ego_lane, 1e4)
    end_xy, end_s = road.chain_polyline(chain)
    ahead = end_s[-1] - float(project_to_polyline(np.array([ego.x, ego.y]), end_xy, end_s)[0])
    assert 90.0 <= ahead <= 110.0 and road.lanes[chain[-1]].successors == ()
    route_xy, route_s = road.chain_polyline(route.lane_ids)
    np.testing.assert_allclose(route.goal_xy, route_xy[-1])

    # a feasible gap on the target lane beside the ego: >= 20 m free, the ego's extent inside it with room
    target = list(route.lane_ids)
    while road.lanes[target[0]].predecessors:  # the route starts at the ego's segment; traffic extends behind
        target.insert(0, road.lanes[target[0]].predecessors[0])
    target_xy, target_s = road.chain_polyline(target)
    index = {road.lane_index[t] for t in target}
    on_target = np.array([bool(index & set(road.lanes_at(p).tolist())) for p in a.current_xy()])
    s_agents, _ = project_to_polyline(a.current_xy()[on_target], target_xy, target_s)
    rear, front = s_agents - a.length[on_target] / 2, s_agents + a.length[on_target] / 2
    s_ego = float(project_to_polyline(ego_c, target_xy, target_s)[0])
    behind, ahead_ = front[front < s_ego].max(), rear[rear > s_ego].min()
    assert ahead_ - behind >= 20.0
    assert s_ego - ego_l / 2 - behind >= 5.0 and ahead_ - (s_ego + ego_l / 2) >= 5.0
    assert reference.metadata["name"] == "reference-lane-drop"
