"""Anchor generation (paper Sec. III-A): Bézier joins, speed profiles, feasibility, diversity."""

import numpy as np
import pytest

from interact.core.control import LQRConfig
from interact.core.dynamics import StateIndex, rollout, state_from_ego
from interact.planning.anchors import (
    AnchorConfig,
    bezier_join,
    candidate_paths,
    farthest_point_sampling,
    generate_anchors,
    offset_join,
    speed_profile,
)
from interact.planning.cem import CEMConfig
from interact.scenes.synthetic import load_reference_scene

U_MIN, U_MAX = np.array(CEMConfig().u_min), np.array(CEMConfig().u_max)


@pytest.fixture(scope="module")
def reference():
    return load_reference_scene()


@pytest.fixture(scope="module")
def anchors(reference):
    # Rank by progress along +x only: anchor selection itself is what is tested here.
    return generate_anchors(reference, lambda x: x[..., -1, 0] - x[..., 0, 0], AnchorConfig(), U_MIN, U_MAX,
                            reference.vehicle, LQRConfig())


def test_speed_profile_eq1():
    v, s = speed_profile(10.0, np.array([3.0, 10.0, 15.0]), 40, accel=1.5, decel=3.0)
    assert v.shape == (3, 41)
    np.testing.assert_allclose(np.diff(v[0, :8]), -0.3)  # constant deceleration ...
    assert v[0, -1] == pytest.approx(3.0)  # ... until the target, then hold
    np.testing.assert_allclose(v[1], 10.0)
    np.testing.assert_allclose(np.diff(v[2, :10]), 0.15)
    assert v[2].max() == pytest.approx(15.0)
    np.testing.assert_allclose(np.diff(s, axis=1), v[:, 1:] * 0.1)  # Eq. 2


def test_bezier_join_endpoints_and_tangents():
    start, end = np.array([0.0, 0.0, 0.0]), np.array([20.0, 3.5, 0.0])
    for num, tol in ((101, 1e-2), (1001, 1e-3)):  # secant directions converge to the end headings
        curve = bezier_join(start, end, num=num)
        np.testing.assert_allclose(curve[0], start[:2])
        np.testing.assert_allclose(curve[-1], end[:2])
        d0, d1 = curve[1] - curve[0], curve[-1] - curve[-2]
        assert abs(np.arctan2(d0[1], d0[0])) < tol and abs(np.arctan2(d1[1], d1[0])) < tol
        assert np.all(np.diff(curve[:, 0]) > 0)


def test_candidate_paths_cover_lanes_and_merges(reference):
    paths = candidate_paths(reference, AnchorConfig())
    lanes = {p[0] for p in paths}
    # Ego on the right lane (ends ahead): own lane and its left neighbour (= the route lane).
    assert len(lanes) == 2
    assert len(paths) == 2 * len(AnchorConfig().join_times) + len(AnchorConfig().join_delays)  # delays: neighbour
    for _, _, xy, s, _ in paths:
        np.testing.assert_allclose(xy[0], [reference.ego.x, reference.ego.y])
        assert np.all(np.diff(s) > 0)


def test_delayed_joins_keep_the_lane_first_then_reach_the_neighbour(reference):
    config = AnchorConfig(join_delays=(2.0,))
    paths = candidate_paths(reference, config)
    assert len(paths) == len(candidate_paths(reference, AnchorConfig(join_delays=()))) + 1  # one neighbour, one delay
    lane_id, delay, xy, s, _ = paths[-1]
    assert (lane_id, delay) == (reference.map.lanes["1_0"].left, -2.0)  # a delayed join: minus its delay
    np.testing.assert_allclose(xy[0], [reference.ego.x, reference.ego.y])
    assert np.all(np.diff(s) > 0)
    stay = reference.ego.speed * 2.0  # 20 m along the ego's lane (y = 0) before the lateral move starts
    first = xy[s < stay - 1.0]
    assert np.abs(first[:, 1] - reference.ego.y).max() < 0.05
    target = reference.map.lanes[lane_id]
    end = xy[s > stay + reference.ego.speed * config.join_times[1] + 1.0]
    assert end.size and np.abs(end[:, 1] - target.centerline[0, 1]).max() < 0.05


def test_anchors_feasible_reproducible_and_diverse(anchors, reference):
    n = AnchorConfig().num_anchors
    assert anchors.states.shape == (n, 41, 7) and anchors.controls.shape == (n, 40, 2)
    # The kept controls reproduce the anchors exactly (the CEM warm start relies on it).
    np.testing.assert_allclose(rollout(state_from_ego(reference.ego), anchors.controls, reference.vehicle),
                               anchors.states, atol=1e-9)
    assert np.all(anchors.controls >= U_MIN - 1e-12) and np.all(anchors.controls <= U_MAX + 1e-12)
    assert np.abs(anchors.states[..., StateIndex.STEER]).max() <= reference.vehicle.max_steering_angle
    assert np.abs(anchors.states[..., StateIndex.YAW_RATE]).max() < 0.95  # nuPlan's comfort bound
    assert anchors.states[..., StateIndex.SPEED].min() >= 0.0
    xy = anchors.states[:, 1:, :2]
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1).mean(axis=-1)
    # Distinct plans, except that a delayed join may match the lane keeping over the 4 s horizon: its 8 s reference
    # (the lane change after the delay) still differs.
    ref = anchors.references[:, 1:, :2]
    ref_dist = np.linalg.norm(ref[:, None] - ref[None], axis=-1).mean(axis=-1)
    off = ~np.eye(n, dtype=bool)
    assert np.all(dist[off] > 0.5) or np.all(ref_dist[off] > 0.5)
    assert np.sum(dist[off] <= 0.5) <= 2  # at most one such pair
    # Lane keeping and lane changing are both represented.
    lanes = {label.split()[0] for label in anchors.labels}
    assert len(lanes) == 2
    # The first anchor is the best-ranked candidate.
    assert anchors.indices[0] == int(np.argmax(anchors.candidate_scores))


def test_farthest_point_sampling_greedy_maxmin():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(30, 10, 2)) * 5
    chosen = farthest_point_sampling(xy, first=4, num=6)
    assert chosen[0] == 4 and len(set(chosen.tolist())) == 6
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1).mean(axis=-1)
    for i in range(1, 6):
        prev = chosen[:i]
        nearest = dist[:, prev].min(axis=1)
        assert nearest[chosen[i]] == pytest.approx(nearest.max())


def test_offset_join_follows_a_curving_lane_from_the_ego_offset_to_its_centreline():
    """On a quarter circle of radius 10 m, the offset join starts 0.6 m left of the centreline (where the ego is)
    and ends on it, each point at the faded offset from the curve, where a Bézier chord would cut inside."""
    angle = np.linspace(-0.5 * np.pi, 0.0, 200)
    xy = np.stack([10.0 * np.cos(angle), 10.0 + 10.0 * np.sin(angle)], axis=-1)  # from (0, 0) heading east, left turn
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    path = offset_join(xy, s, 0.0, 0.6, 12.0)
    radius = np.hypot(path[:, 0], path[:, 1] - 10.0)  # distance from the circle's centre
    u = np.linspace(0.0, 1.0, len(path))
    np.testing.assert_allclose(10.0 - radius, 0.6 * (1 - 3 * u**2 + 2 * u**3), atol=1e-3)
