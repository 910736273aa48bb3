"""Road map: lane-membership raster, drivable area and its signed distance, lane graph queries."""

from __future__ import annotations

import numpy as np
import pytest

from interact.core.geometry import points_in_polygon, polyline_arclength
from interact.core.roadmap import Lane, RoadMap
from interact.scenes.synthetic import RoadSpec, build_road

STRAIGHT = RoadSpec(num_lanes=3, length=150.0)
CURVED = RoadSpec(num_lanes=3, length=150.0, radius=60.0)
RIGHT_BEND = RoadSpec(num_lanes=2, length=120.0, radius=-80.0)
LANE_DROP = RoadSpec(num_lanes=3, length=200.0, drop_at=120.0)


@pytest.fixture(scope="module")
def roads() -> dict[str, RoadMap]:
    return {name: build_road(spec) for name, spec in [("straight", STRAIGHT), ("curved", CURVED),
                                                      ("right_bend", RIGHT_BEND), ("lane_drop", LANE_DROP)]}


def _distance_to_ring(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Distance (N,) from points (N, 2) to the closed ring's edges (V, 2)."""
    a, b = ring, np.roll(ring, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("nvd,vd->nv", points[:, None] - a, ab) / np.einsum("vd,vd->v", ab, ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


@pytest.mark.parametrize("name", ["straight", "curved", "right_bend", "lane_drop"])
def test_lanes_at_matches_point_in_polygon_away_from_boundaries(roads, name):
    road = roads[name]
    rng = np.random.default_rng(0)
    pts = np.concatenate([lane.polygon for lane in road.lanes.values()])
    lo, hi = pts.min(0) - 3.0, pts.max(0) + 3.0
    q = rng.uniform(lo, hi, (4000, 2))
    cell = road.raster.grid.resolution
    expected = np.zeros((len(q), len(road.lanes)), bool)
    near_edge = np.zeros(len(q), bool)
    for i, lane in enumerate(road.lanes.values()):
        expected[:, i] = points_in_polygon(q, lane.polygon)
        near_edge |= _distance_to_ring(q, lane.polygon) <= 1.5 * cell
    got = road.lanes_at(q)
    assert got.shape == (len(q), 4)
    keep = ~near_edge
    assert keep.sum() > 2000
    for j in np.flatnonzero(keep):
        assert set(got[j][got[j] >= 0].tolist()) == set(np.flatnonzero(expected[j]).tolist()), q[j]
    np.testing.assert_array_equal(road.is_drivable(q[keep]), expected[keep].any(axis=1))


@pytest.mark.parametrize("name", ["straight", "curved", "right_bend", "lane_drop"])
def test_no_holes_along_and_across_every_lane(roads, name):
    # Inside every lane, including at segment joints on bends, the area is drivable and the signed distance negative.
    road = roads[name]
    for lane in road.lanes.values():
        s = np.linspace(0.3, lane.length - 0.3, 200)
        centre = np.stack([np.interp(s, lane.arclength, lane.centerline[:, d]) for d in range(2)], axis=-1)
        h = np.interp(s, lane.arclength, np.unwrap(lane.heading))
        normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
        for off in np.linspace(-0.45, 0.45, 7) * lane.width[0]:
            p = centre + off * normal
            assert road.is_drivable(p).all(), (lane.id, off)
            assert (road.signed_distance(p) < 0).all(), (lane.id, off)
    # joints: the one-cell extension closes the wedge between consecutive lanes on the outer side of a bend
    for lane in road.lanes.values():
        for succ in lane.successors:
            h = lane.heading[-1]
            tangent, normal = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
            grid = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 9), np.linspace(-0.45, 0.45, 41) * lane.width[-1]), -1)
            p = lane.centerline[-1] + grid[..., :1] * tangent + grid[..., 1:] * normal
            assert road.is_drivable(p).all(), (lane.id, succ)


def test_signed_distance_sign_and_magnitude_on_a_straight_road(roads):
    road = roads["straight"]  # lanes at y = 0, 3.5, 7 (width 3.5): drivable y in [-1.75, 8.75], x in [0, 150]
    tol = road.raster.grid.resolution
    y = np.array([-6.0, -3.0, -1.75 - 0.5, 0.0, 3.5, 8.0, 9.75, 12.0, 25.0])
    true = np.where(y < -1.75, -1.75 - y, np.where(y > 8.75, y - 8.75, -np.minimum(y + 1.75, 8.75 - y)))
    got = road.signed_distance(np.stack([np.full_like(y, 75.0), y], axis=-1))
    np.testing.assert_allclose(got, true, atol=tol)
    assert np.all(np.sign(got) == np.sign(true))
    # across the road's end, along x
    x = np.array([148.0, 149.0, 151.0, 160.0, 200.0])
    got = road.signed_distance(np.stack([x, np.full_like(x, 3.5)], axis=-1))
    np.testing.assert_allclose(got, x - 150.0, atol=tol)
    # continuous: bilinear, so tiny steps give tiny changes
    yy = np.linspace(7.0, 10.5, 500)
    d = road.signed_distance(np.stack([np.full_like(yy, 75.0), yy], axis=-1))
    assert np.max(np.abs(np.diff(d))) < 2 * (yy[1] - yy[0])


def test_signed_distance_batched_shapes(roads):
    road = roads["straight"]
    for batch in [(), (3,), (2, 5)]:
        assert road.signed_distance(np.full(batch + (2,), 10.0)).shape == batch
        assert road.lanes_at(np.full(batch + (2,), 10.0)).shape == batch + (4,)


def test_roadblock_follow_and_chain_polyline(roads):
    road = roads["lane_drop"]  # segments of 50 m; lane 0 ends at 120 m, inside segment 2
    assert road.roadblock(["1_0"]) == {"1_0", "1_1", "1_2"}
    assert road.roadblock(["3_2"]) == {"3_1", "3_2"}
    assert road.roadblock(["nope"]) == set()
    assert road.follow("0_1", 120.0) == ["0_1", "1_1", "2_1"]
    assert road.follow("0_0", 1000.0) == ["0_0", "1_0", "2_0"]  # the dropped lane ends
    xy, s = road.chain_polyline(["0_1", "1_1", "2_1"])
    assert np.all(np.diff(s) > 0)
    np.testing.assert_allclose(s, polyline_arclength(xy))
    assert s[-1] == pytest.approx(150.0)
    np.testing.assert_allclose(xy[[0, -1]], [[0.0, 3.5], [150.0, 3.5]])


def _lane(lane_id: str, pts, successors=(), predecessors=()) -> Lane:
    pts = np.asarray(pts, float)
    width = np.full(len(pts), 3.5)
    return Lane(lane_id, pts, width, 10.0, successors=tuple(successors), predecessors=tuple(predecessors))


def test_a_kinked_centreline_covers_the_outer_side_of_its_vertex():
    """A junction connector with a 45 deg kink (SUMO's internal lanes have a few vertices): the lane holds every
    point within its half-width of the centreline, including the wedge outside the vertex, which per-segment
    normals left out (an ego driving there read as in another lane, and its direction as wrong-way)."""
    road = RoadMap({"kink": _lane("kink", [[0, 0], [10, 0], [10 + 10 * np.sqrt(0.5), 10 * np.sqrt(0.5)]])})
    outer = np.radians(-90.0 + 22.5)  # the bisector on the outer (right) side of the left kink at (10, 0)
    for radius in (0.5, 1.0, 1.4):
        p = np.array([[10.0, 0.0]]) + radius * np.array([[np.cos(outer), np.sin(outer)]])
        assert road.lanes_at(p)[0, 0] == 0, radius
        assert road.is_drivable(p).all() and road.signed_distance(p)[0] < 0.0, radius
    assert road.lanes_at(np.array([[10.0 + 2.0 * np.cos(outer), 2.0 * np.sin(outer)]]))[0, 0] == -1  # beyond 1.75 m


def test_follow_at_a_fork_prefers_the_route_else_the_straightest():
    road = RoadMap({
        "a": _lane("a", [[0, 0], [20, 0]], successors=("left", "straight")),
        "left": _lane("left", [[20, 0], [30, 5], [35, 15]], predecessors=("a",)),
        "straight": _lane("straight", [[20, 0], [40, 0]], predecessors=("a",)),
    })
    assert road.follow("a", 30.0) == ["a", "straight"]
    assert road.follow("a", 30.0, prefer=["left"]) == ["a", "left"]
    assert road.follow("a", 10.0) == ["a"]


def test_nearest_lane_distance_heading_and_candidates(roads):
    road = roads["straight"]
    assert road.nearest_lane(np.array([60.0, 3.4])) == ("1_1", 0.0)
    lane_id, dist = road.nearest_lane(np.array([60.0, 11.0]))
    assert lane_id == "1_2" and dist == pytest.approx(11.0 - 8.75)
    lane_id, dist = road.nearest_lane(np.array([-4.0, 0.0]))  # behind the road's start
    assert lane_id == "0_0" and dist == pytest.approx(4.0 - 1.75)
    assert road.nearest_lane(np.array([60.0, 3.4]), candidates=["1_0"])[0] == "1_0"
    with pytest.raises(KeyError):
        road.nearest_lane(np.array([0.0, 0.0]), candidates=["missing"])
    # two overlapping lanes of opposite direction: the heading decides
    two_way = RoadMap({"east": _lane("east", [[0, 0], [50, 0]]), "west": _lane("west", [[50, 0.5], [0, 0.5]])})
    assert two_way.nearest_lane(np.array([25.0, 0.3]), heading=0.0)[0] == "east"
    assert two_way.nearest_lane(np.array([25.0, 0.3]), heading=np.pi)[0] == "west"


def test_curved_road_geometry(roads):
    road = roads["curved"]  # left bend, radius 60 m for lane 0; lane k has radius 60 - 3.5 k
    for k in range(3):
        xy, s = road.chain_polyline([f"{seg}_{k}" for seg in range(3)])
        radius = np.hypot(xy[:, 0], xy[:, 1] - 60.0)
        np.testing.assert_allclose(radius, 60.0 - 3.5 * k, atol=1e-9)
        assert s[-1] == pytest.approx(150.0 * (60.0 - 3.5 * k) / 60.0, rel=1e-3)
    # the centre of the bend is well outside (beyond the inner edge at radius 60 - 7 - 1.75 m)
    assert float(road.signed_distance(np.array([0.0, 60.0]))) == pytest.approx(60.0 - 8.75, abs=0.3)
    lane_index = road.lane_index
    # a point on lane 1 halfway round: membership and speed limit
    p = np.array([56.5 * np.sin(1.0), 60.0 - 56.5 * np.cos(1.0)])
    assert lane_index["1_1"] in road.lanes_at(p).tolist()
    assert float(road.speed_limit_at(p, default=-1.0)) == pytest.approx(15.0)
    assert float(road.speed_limit_at(np.array([0.0, 60.0]), default=-1.0)) == -1.0
