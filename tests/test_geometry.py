"""Planar geometry: transforms, boxes, separating-axis overlap, segment/box test, polylines."""

from __future__ import annotations

import numpy as np
import pytest

from interact.core.geometry import (
    FRONT_LEFT,
    FRONT_RIGHT,
    REAR_LEFT,
    REAR_RIGHT,
    SE2,
    box_corners,
    box_overlap_depth,
    interpolate_polyline,
    points_in_polygon,
    polyline_arclength,
    polyline_heading,
    project_to_polyline,
    segment_intersects_box,
    wrap_angle,
)

BATCHES = [(), (3,), (2, 5)]


def _random_se2(rng: np.random.Generator, batch: tuple[int, ...]) -> SE2:
    return SE2(rng.uniform(-50, 50, batch), rng.uniform(-50, 50, batch), rng.uniform(-np.pi, np.pi, batch))


# ------------------------------------------------------------------------------------------- angles / SE2
def test_wrap_angle_range_and_branch():
    a = np.linspace(-20.0, 20.0, 4001)
    w = wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)


@pytest.mark.parametrize("batch", BATCHES)
def test_se2_inverse_and_compose_round_trip(batch):
    rng = np.random.default_rng(0)
    a_from_b, b_from_c = _random_se2(rng, batch), _random_se2(rng, batch)
    pts_c = rng.uniform(-10, 10, batch + (2,))
    # inverse undoes apply
    np.testing.assert_allclose(a_from_b.inverse().apply(a_from_b.apply(pts_c)), pts_c, atol=1e-9)
    # compose equals applying in sequence, for points and headings
    a_from_c = a_from_b.compose(b_from_c)
    np.testing.assert_allclose(a_from_c.apply(pts_c), a_from_b.apply(b_from_c.apply(pts_c)), atol=1e-9)
    h = rng.uniform(-np.pi, np.pi, batch)
    np.testing.assert_allclose(
        np.cos(a_from_c.apply_heading(h) - a_from_b.apply_heading(b_from_c.apply_heading(h))), 1.0, atol=1e-12
    )
    # T @ T^-1 is the identity, with a wrapped yaw
    ident = a_from_b.compose(a_from_b.inverse())
    np.testing.assert_allclose(ident.x, 0.0, atol=1e-9)
    np.testing.assert_allclose(ident.y, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.sin(ident.yaw), 0.0, atol=1e-12)
    for t in (a_from_c, a_from_b.inverse(), ident):
        assert np.all(np.asarray(t.yaw) >= -np.pi) and np.all(np.asarray(t.yaw) < np.pi)


def test_se2_inverse_of_minus_pi_stays_wrapped():
    inv = SE2(1.0, 2.0, -np.pi).inverse()
    assert -np.pi <= float(inv.yaw) < np.pi
    np.testing.assert_allclose(inv.apply(SE2(1.0, 2.0, -np.pi).apply(np.array([3.0, 4.0]))), [3.0, 4.0], atol=1e-12)


def test_se2_frame_semantics():
    world_from_ego = SE2(10.0, 5.0, np.pi / 2)
    # a point 2 m ahead of the ego, which faces +y, is 2 m along +y in the world
    np.testing.assert_allclose(world_from_ego.apply(np.array([2.0, 0.0])), [10.0, 7.0], atol=1e-12)
    np.testing.assert_allclose(world_from_ego.inverse().apply(np.array([10.0, 7.0])), [2.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------------------------------- boxes
def _shoelace(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_box_corner_order_axis_aligned_and_rotated():
    c = box_corners(np.zeros(2), 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c[FRONT_LEFT], [2.0, 1.0])
    np.testing.assert_allclose(c[REAR_LEFT], [-2.0, 1.0])
    np.testing.assert_allclose(c[REAR_RIGHT], [-2.0, -1.0])
    np.testing.assert_allclose(c[FRONT_RIGHT], [2.0, -1.0])
    r = box_corners(np.array([1.0, 1.0]), np.pi / 2, 4.0, 2.0)
    np.testing.assert_allclose(r[FRONT_LEFT], [0.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(r[FRONT_RIGHT], [2.0, 3.0], atol=1e-12)
    # counter-clockwise ring with area length * width
    assert _shoelace(r) == pytest.approx(8.0)


@pytest.mark.parametrize("batch", BATCHES)
def test_box_corners_batched(batch):
    rng = np.random.default_rng(1)
    centre = rng.normal(size=batch + (2,))
    heading, length, width = rng.uniform(-3, 3, batch), rng.uniform(1, 5, batch), rng.uniform(1, 3, batch)
    c = box_corners(centre, heading, length, width)
    assert c.shape == batch + (4, 2)
    np.testing.assert_allclose(c.mean(axis=-2), centre, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[..., FRONT_LEFT, :] - c[..., REAR_LEFT, :], axis=-1), length)
    np.testing.assert_allclose(np.linalg.norm(c[..., FRONT_LEFT, :] - c[..., FRONT_RIGHT, :], axis=-1), width)


def _clip(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: subject polygon clipped by a convex CCW polygon."""
    out = list(subject)
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break

        def side(p, a=a, b=b):
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if sp * sq < 0:
                out.append(p + (q - p) * (sp / (sp - sq)))
    return np.array(out).reshape(-1, 2)


def _projection_overlap_min(ca: np.ndarray, cb: np.ndarray, n_dirs: int = 3600) -> float:
    """Brute-force minimum over many directions of the overlap of the two projections."""
    theta = np.linspace(0.0, np.pi, n_dirs, endpoint=False)
    n = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    pa, pb = ca @ n.T, cb @ n.T  # (4, D)
    return float(np.min(np.minimum(pa.max(0) - pb.min(0), pb.max(0) - pa.min(0))))


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _polygon_distance(ca: np.ndarray, cb: np.ndarray) -> float:
    d = [_point_segment_distance(p, q[i], q[(i + 1) % 4]) for p, q in ((x, cb) for x in ca) for i in range(4)]
    d += [_point_segment_distance(p, q[i], q[(i + 1) % 4]) for p, q in ((x, ca) for x in cb) for i in range(4)]
    return min(d)


def test_overlap_depth_sign_and_magnitude_match_brute_force_on_random_rotated_boxes():
    rng = np.random.default_rng(2)
    n = 400
    ctr_a, ctr_b = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    la, lb, wa, wb = rng.uniform(1, 6, n), rng.uniform(1, 6, n), rng.uniform(0.5, 3, n), rng.uniform(0.5, 3, n)
    depth = box_overlap_depth(ctr_a, ha, la, wa, ctr_b, hb, lb, wb)
    ca, cb = box_corners(ctr_a, ha, la, wa), box_corners(ctr_b, hb, lb, wb)
    checked = {"hit": 0, "miss": 0}
    for i in range(n):
        if abs(depth[i]) < 1e-6:  # touching: the sign is a matter of rounding
            continue
        area = abs(_shoelace(_clip(ca[i], cb[i]))) if len(_clip(ca[i], cb[i])) >= 3 else 0.0
        assert (depth[i] > 0) == (area > 1e-9), (i, depth[i], area)
        if depth[i] > 0:
            # exact minimum translation distance: attained on a face normal, so no direction does better
            brute = _projection_overlap_min(ca[i], cb[i])
            assert depth[i] <= brute + 1e-9
            assert brute - depth[i] < 0.02  # the direction grid's resolution
            checked["hit"] += 1
        else:
            # a separating distance along one axis never exceeds the true distance
            assert -depth[i] <= _polygon_distance(ca[i], cb[i]) + 1e-9
            checked["miss"] += 1
    assert checked["hit"] > 50 and checked["miss"] > 50


@pytest.mark.parametrize(
    ("centre_b", "size_b", "expected"),
    [
        ((3.0, 0.5), (4.0, 2.0), 1.0),  # x overlap 1, y overlap 1.5
        ((0.0, 1.5), (4.0, 2.0), 0.5),  # stacked sideways
        ((0.0, 0.0), (2.0, 1.0), 1.5),  # contained, centred: push out along y (1 + 0.5)
        ((5.0, 0.0), (4.0, 2.0), -1.0),  # 1 m apart along x
        ((0.0, -4.0), (4.0, 2.0), -2.0),  # 2 m apart along y
        ((4.0, 0.0), (4.0, 2.0), 0.0),  # touching
    ],
)
def test_overlap_depth_exact_on_axis_aligned_boxes(centre_b, size_b, expected):
    d = box_overlap_depth(np.zeros(2), 0.0, 4.0, 2.0, np.array(centre_b), 0.0, *size_b)
    assert float(d) == pytest.approx(expected, abs=1e-12)
    # symmetric in A and B, invariant to a common rigid motion and to a half-turn of either box
    t = SE2(3.0, -7.0, 0.7)
    d2 = box_overlap_depth(t.apply(np.array(centre_b)), 0.7 + np.pi, *size_b, t.apply(np.zeros(2)), 0.7, 4.0, 2.0)
    assert float(d2) == pytest.approx(expected, abs=1e-9)


def test_overlap_depth_broadcasts_agents_against_time():
    ego = np.zeros((1, 5, 2))
    agents = np.stack([np.linspace(0, 10, 5)] * 3, 0)[..., None] * np.array([1.0, 0.0])  # (3, 5, 2)
    d = box_overlap_depth(ego, 0.0, 4.0, 2.0, agents, 0.0, 4.0, 2.0)
    assert d.shape == (3, 5)
    np.testing.assert_allclose(d[0], [2.0, 1.5, -1.0, -3.5, -6.0])  # min(4 - |dx|, 2): y caps it at 2


# ------------------------------------------------------------------------------------------- segment / box
def _segments_cross(p, q, a, b) -> bool:
    def orient(u, v, w):
        return np.sign((v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0]))

    o1, o2, o3, o4 = orient(p, q, a), orient(p, q, b), orient(a, b, p), orient(a, b, q)
    return o1 != o2 and o3 != o4


@pytest.mark.parametrize(
    ("p0", "p1", "expected"),
    [
        ((-5.0, 0.0), (5.0, 0.0), True),  # straight through
        ((-0.5, 0.2), (0.5, -0.2), True),  # wholly inside
        ((-5.0, 3.0), (5.0, 3.0), False),  # parallel, above
        ((-5.0, 1.0), (5.0, 1.0), True),  # along the left side (touching counts)
        ((3.0, -3.0), (3.0, 3.0), False),  # parallel to y, beyond the front
        ((-5.0, -5.0), (-2.5, -0.5), False),  # stops short
        ((1.0, 2.0), (3.0, -0.5), True),  # cuts off the front-left corner
        ((0.5, 0.5), (0.5, 0.5), True),  # a point inside
        ((5.0, 5.0), (5.0, 5.0), False),  # a point outside
    ],
)
def test_segment_intersects_box_cases(p0, p1, expected):
    assert bool(segment_intersects_box(np.array(p0), np.array(p1), np.zeros(2), 0.0, 4.0, 2.0)) is expected


def test_segment_intersects_box_matches_brute_force_on_rotated_boxes():
    rng = np.random.default_rng(3)
    n = 500
    p0, p1 = rng.uniform(-6, 6, (n, 2)), rng.uniform(-6, 6, (n, 2))
    centre, heading = rng.uniform(-2, 2, (n, 2)), rng.uniform(-np.pi, np.pi, n)
    length, width = rng.uniform(1, 5, n), rng.uniform(0.5, 3, n)
    got = segment_intersects_box(p0, p1, centre, heading, length, width)
    corners = box_corners(centre, heading, length, width)
    for i in range(n):
        inside = points_in_polygon(np.stack([p0[i], p1[i]]), corners[i]).any()
        cross = any(_segments_cross(p0[i], p1[i], corners[i][j], corners[i][(j + 1) % 4]) for j in range(4))
        assert got[i] == (inside or cross), i
    assert 50 < got.sum() < n - 50


# ------------------------------------------------------------------------------------------- polylines
L_SHAPE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])


def test_arclength_and_heading():
    np.testing.assert_allclose(polyline_arclength(L_SHAPE), [0.0, 10.0, 20.0])
    np.testing.assert_allclose(polyline_heading(L_SHAPE), [0.0, np.pi / 4, np.pi / 2])
    np.testing.assert_allclose(polyline_heading(L_SHAPE[:2]), [0.0, 0.0])


@pytest.mark.parametrize(
    ("point", "s", "lateral"),
    [
        ((5.0, 1.0), 5.0, 1.0),  # left of the first leg
        ((5.0, -2.0), 5.0, -2.0),  # right of it
        ((11.0, 4.0), 14.0, -1.0),  # right of the second leg (which heads +y)
        ((-3.0, 0.5), -3.0, 0.5),  # behind the start: first leg extended, negative arc length
        ((10.0, 14.0), 24.0, 0.0),  # beyond the end: last leg extended
        ((9.0, 13.0), 23.0, 1.0),
    ],
)
def test_project_to_polyline(point, s, lateral):
    s_proj, lat = project_to_polyline(np.array(point), L_SHAPE)
    assert float(s_proj) == pytest.approx(s)
    assert float(lat) == pytest.approx(lateral)


@pytest.mark.parametrize("batch", BATCHES)
def test_project_to_polyline_batched_round_trip_with_interpolate(batch):
    rng = np.random.default_rng(4)
    theta = np.linspace(0, np.pi / 2, 40)
    arc = np.stack([30 * np.sin(theta), 30 * (1 - np.cos(theta))], axis=-1)
    s = polyline_arclength(arc)
    s_query = rng.uniform(-5.0, s[-1] + 5.0, batch)
    pos, heading = interpolate_polyline(arc, s, s_query)
    assert pos.shape == batch + (2,) and heading.shape == batch
    s_back, lat = project_to_polyline(pos, arc, s)
    np.testing.assert_allclose(s_back, s_query, atol=1e-9)
    np.testing.assert_allclose(lat, 0.0, atol=1e-9)
    # a point offset to the left along the local normal has that positive lateral offset
    left = pos + 0.5 * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    np.testing.assert_allclose(project_to_polyline(left, arc, s)[1], 0.5, atol=1e-9)


def test_project_to_polyline_ignores_repeated_vertices():
    # A stopped trajectory repeats points; a zero-length segment must not swallow every query.
    pl = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 0.0]])
    s_proj, lat = project_to_polyline(np.array([[0.5, 3.0], [-1.0, -1.0], [4.0, 1.0]]), pl)
    np.testing.assert_allclose(s_proj, [0.5, -1.0, 4.0])
    np.testing.assert_allclose(lat, [3.0, -1.0, 1.0])
    s_one, _ = project_to_polyline(np.array([3.0, 4.0]), np.array([[0.0, 0.0], [0.0, 0.0]]))
    assert float(s_one) == 0.0


def test_interpolate_polyline_vertices_midpoints_and_extension():
    s = polyline_arclength(L_SHAPE)
    pos, heading = interpolate_polyline(L_SHAPE, s, np.array([0.0, 5.0, 10.0, 15.0, 20.0, -2.0, 23.0]))
    np.testing.assert_allclose(pos, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10], [-2, 0], [10, 13]], atol=1e-12)
    np.testing.assert_allclose(heading, [0, 0, np.pi / 2, np.pi / 2, np.pi / 2, 0, np.pi / 2])
    p, h = interpolate_polyline(L_SHAPE, s, 7.5)  # scalar query
    assert p.shape == (2,) and np.ndim(h) == 0
    np.testing.assert_allclose(p, [7.5, 0.0])


def test_points_in_polygon_open_and_closed_ring():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    pts = np.array([[1.0, 1.0], [3.0, 1.0], [1.0, -0.5], [1.9, 1.9]])
    expected = [True, False, False, True]
    np.testing.assert_array_equal(points_in_polygon(pts, square), expected)
    np.testing.assert_array_equal(points_in_polygon(pts, np.vstack([square, square[:1]])), expected)
    assert points_in_polygon(np.array([1.0, 1.0]), square).shape == ()
