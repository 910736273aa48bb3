"""Lane paths shared by PDM-Closed and INTERACT: current lane, successor centreline, offsets, pose sampling."""

import numpy as np
import pytest

from interact.core.geometry import polyline_arclength, project_to_polyline, wrap_angle
from interact.core.roadmap import Lane, RoadMap
from interact.core.types import Agents, EgoState, Route, Scene
from interact.planning.paths import centerline_path, current_lane, lane_chain, offset_path, path_headings, sample_path
from interact.scenes.synthetic import RoadSpec, make_scene


def _lane(lane_id, points, successors=(), width=3.5, **kw):
    xy = np.asarray(points, dtype=float)
    return Lane(lane_id, xy, np.full(len(xy), width), 15.0, successors=tuple(successors), **kw)


def _scene(lanes, route, x, y, heading):
    road = RoadMap({lane.id: lane for lane in lanes})
    return Scene(road, EgoState(x, y, heading, 5.0), Agents.empty(), Route(tuple(route)))


def _line(x0, y0, x1, y1, n=11):
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=-1)


def test_current_lane_contains_rear_axle():
    for k in range(3):
        assert current_lane(make_scene(ego_lane=k, ego_s=60.0)) == f"1_{k}"


def test_current_lane_breaks_ties_by_heading():
    # Two on-route lanes crossing at the ego's rear axle: the one aligned with the ego wins.
    lanes = [_lane("east", _line(-20, 0, 20, 0)), _lane("north", _line(0, -20, 0, 20))]
    assert current_lane(_scene(lanes, ["east", "north"], 0.0, 0.0, np.pi / 2)) == "north"
    assert current_lane(_scene(lanes, ["east", "north"], 0.0, 0.0, 0.1)) == "east"


def test_current_lane_prefers_on_route_and_falls_back_to_nearest():
    lanes = [_lane("a", _line(0, 0, 50, 0)), _lane("b", _line(0, 0, 50, 0))]
    # Both contain the ego; only "b" is on the route.
    assert current_lane(_scene(lanes, ["b"], 10.0, 0.0, 0.0)) == "b"
    # Off every lane (3 m beside a 3.5 m wide lane): the nearest on-route lane.
    lanes = [_lane("a", _line(0, 0, 50, 0)), _lane("c", _line(0, 10, 50, 10))]
    assert current_lane(_scene(lanes, ["a", "c"], 10.0, 4.5, 0.0)) == "a"


def test_centerline_follows_successors_until_length():
    scene = make_scene(RoadSpec(), ego_lane=1, ego_s=60.0)
    assert lane_chain(scene, "1_1", 120.0) == ["1_1", "2_1", "3_1"]
    xy, s = centerline_path(scene, "1_1", 120.0)
    assert s[0] == 0.0 and s[-1] == pytest.approx(150.0)
    np.testing.assert_allclose(xy[[0, -1]], [[50.0, 3.5], [200.0, 3.5]], atol=1e-9)
    assert np.all(np.diff(s) > 0)


def test_centerline_stops_where_the_lane_ends():
    scene = make_scene(RoadSpec(drop_at=160.0), ego_lane=0, ego_s=60.0, goal_lane=1)
    assert lane_chain(scene, "1_0", 300.0) == ["1_0", "2_0", "3_0"]  # no lane change onto the route lane
    _, s = centerline_path(scene, "1_0", 300.0)
    assert s[-1] == pytest.approx(110.0)


def test_centerline_restricted_to_on_route_lanes_at_a_fork():
    # "a" forks into a short straight off-route "off" and a longer on-route "on".
    lanes = [
        _lane("a", _line(0, 0, 50, 0), successors=("off", "on")),
        _lane("off", _line(50, 0, 60, 0)),
        _lane("on", _line(50, 0, 80, 20)),
    ]
    assert lane_chain(_scene(lanes, ["a", "on"], 10.0, 0.0, 0.0), "a", 200.0) == ["a", "on"]
    # A start lane off the route follows any successor (here the shorter one, Dijkstra's choice).
    assert lane_chain(_scene(lanes, ["on"], 10.0, 0.0, 0.0), "a", 55.0) == ["a", "off"]


@pytest.mark.parametrize("offset", [-1.0, 1.0, 2.5])
def test_offset_paths_are_parallel_at_the_offset(offset):
    scene = make_scene(RoadSpec(radius=120.0, num_lanes=2), ego_lane=0, ego_s=20.0)
    xy, s = centerline_path(scene, "0_0", 150.0)
    off, heading = offset_path(xy, offset)
    _, lateral = project_to_polyline(off, xy, s)
    np.testing.assert_allclose(lateral, offset, atol=2e-3)  # left positive
    np.testing.assert_allclose(heading, path_headings(xy))  # headings unchanged, vertex by vertex
    # Its chords follow the centreline's (up to the end vertices' one-sided headings).
    s_off = polyline_arclength(off)
    assert s_off[-1] == pytest.approx(s[-1] * (1.0 - offset / 120.0), rel=1e-3)  # concentric arc on the bend
    chord = np.arctan2(*np.diff(off, axis=0).T[::-1])
    np.testing.assert_allclose(wrap_angle(chord - np.arctan2(*np.diff(xy, axis=0).T[::-1])), 0.0, atol=1e-4)


def test_sample_path_interpolates_and_clamps():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s = polyline_arclength(xy)
    poses = sample_path(xy, s, np.array([-5.0, 0.0, 5.0, 20.0, 30.0]))
    np.testing.assert_allclose(poses[:, :2], [[0, 0], [0, 0], [5, 0], [10, 10], [10, 10]], atol=1e-12)
    assert poses[2, 2] == pytest.approx(np.pi / 8)  # halfway between vertex headings 0 and pi/4
    # Headings interpolate across the +-pi seam and come back wrapped.
    west = np.array([[0.0, 0.0], [-10.0, 0.1], [-20.0, -0.1]])
    h = sample_path(west, polyline_arclength(west), np.linspace(0.0, 20.0, 9))[:, 2]
    assert np.all((h >= -np.pi) & (h < np.pi))
    assert np.all(np.abs(wrap_angle(h - np.pi)) < 0.05)
