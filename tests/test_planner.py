"""INTERACT planner end to end on synthetic scenes: contract, determinism, equivariance, ablations."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.dynamics import StateIndex
from interact.core.errors import InvalidSceneError
from interact.core.geometry import SE2, wrap_angle
from interact.core.roadmap import RoadMap
from interact.core.types import Agents, EgoState, Route, Scene
from interact.planning.anchors import AnchorConfig
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.scenes.synthetic import RoadSpec, dense_traffic_scene, load_reference_scene

FAST = InteractConfig(cem=CEMConfig(iterations=4))


@pytest.fixture(scope="module")
def reference():
    return load_reference_scene()


def _feasible(traj, scene):
    assert traj.poses.shape == (81, 3) and traj.dt == pytest.approx(0.1)
    assert np.all(np.isfinite(traj.poses))
    np.testing.assert_allclose(traj.poses[0], [scene.ego.x, scene.ego.y, scene.ego.heading], atol=1e-9)
    assert traj.speed.min() >= 0.0
    assert np.abs(traj.acceleration).max() <= 6.0 + 1e-9
    step = np.hypot(*np.diff(traj.poses[:, :2], axis=0).T)
    np.testing.assert_allclose(step, traj.speed[:-1] * 0.1, atol=1e-6)  # bicycle: ds = v dt


@pytest.mark.parametrize("paper", [False, True], ids=["default", "paper"])
def test_reference_scene_plan_contract(reference, paper):
    cfg = replace(InteractConfig.paper(), cem=FAST.cem) if paper else FAST
    result = InteractPlanner(cfg).plan(reference)
    assert not result.fell_back, result.error
    _feasible(result.trajectory, reference)
    n = FAST.anchors.num_anchors
    assert result.anchors.shape == (n, 41, 7) and result.refined.shape == (n, 41, 7)
    assert result.predictions.xy.shape[:3] == (n, reference.agents.num, 51)
    for key in ("total", "no_collision", "drivable_area", "driving_direction", "progress", "ttc", "comfort"):
        assert result.scores[key].shape == (n,)
    assert set(result.timings_ms) >= {"anchors", "prediction", "refinement", "selection", "total"}
    if paper:  # Eq. 11; the default selects by tiers of the executed candidates (test_planner_closed_loop.py)
        assert result.selected == int(np.argmax(result.scores["total"]))
    else:
        kinds = [kind for kind, *_ in result.extras["candidates"]]
        assert result.extras["selected_candidate"] in kinds and 0 <= result.selected < n
    # Refinement never makes an anchor worse under its own prediction.
    assert np.all(result.scores["total"] >= result.scores["anchor_total"] - 1e-9)


def test_same_seed_same_plan_other_seed_differs(reference):
    a = InteractPlanner(FAST).plan(reference)
    b = InteractPlanner(FAST).plan(reference)
    np.testing.assert_array_equal(a.trajectory.poses, b.trajectory.poses)
    np.testing.assert_array_equal(a.refined, b.refined)
    # Without the trust region every slower anchor can gain progress, so the seed shows in the refined plans.
    free = replace(FAST, cem=CEMConfig(iterations=4, trust_region_weight=0.0))
    c = InteractPlanner(free).plan(reference)
    d = InteractPlanner(replace(free, seed=1)).plan(reference)
    assert not np.array_equal(c.refined, d.refined)
    assert np.any(c.scores["total"] > c.scores["anchor_total"] + 1e-6)


def transform_scene(scene: Scene, tf: SE2) -> Scene:
    """The whole scene moved by ``tf`` (new_world_from_world)."""
    lanes = {
        k: replace(lane, centerline=tf.apply(lane.centerline)) for k, lane in scene.map.lanes.items()
    }
    a = scene.agents
    xy = tf.apply(np.stack([a.x, a.y], axis=-1))
    vel = SE2(0.0, 0.0, tf.yaw).apply(np.stack([a.vx, a.vy], axis=-1))
    agents = Agents(a.ids, a.types, a.length, a.width, xy[..., 0], xy[..., 1], tf.apply_heading(a.heading),
                    vel[..., 0], vel[..., 1], a.valid)
    e = scene.ego
    exy = tf.apply(np.array([e.x, e.y]))
    ego = EgoState(float(exy[0]), float(exy[1]), float(tf.apply_heading(e.heading)), e.speed, e.acceleration,
                   e.steering_angle, e.yaw_rate)
    route = Route(scene.route.lane_ids, None if scene.route.goal_xy is None else tf.apply(scene.route.goal_xy))
    return Scene(RoadMap(lanes, resolution=scene.map.resolution), ego, agents, route, scene.vehicle, scene.timestep)


def test_equivariant_to_rotating_and_translating_the_scene():
    scene = dense_traffic_scene(seed=3, spec=RoadSpec(num_lanes=3, length=300.0), ego_lane=1, ego_s=80.0)
    tf = SE2(123.4, -56.7, 0.7)
    cfg = replace(FAST, anchors=AnchorConfig(num_anchors=3))
    base = InteractPlanner(cfg).plan(scene)
    moved = InteractPlanner(cfg).plan(transform_scene(scene, tf))
    assert base.selected == moved.selected
    expect_xy = tf.apply(base.trajectory.poses[:, :2])
    np.testing.assert_allclose(moved.trajectory.poses[:, :2], expect_xy, atol=0.05)
    np.testing.assert_allclose(wrap_angle(moved.trajectory.poses[:, 2] - base.trajectory.poses[:, 2] - 0.7), 0.0,
                               atol=1e-3)
    sel = base.selected
    assert moved.scores["total"][sel] == pytest.approx(base.scores["total"][sel], abs=1e-3)
    # The map rasters (0.2 m, axis-aligned) are not exactly rotation-invariant, so CEM samples near a
    # road edge can rank differently; other anchors' refined scores agree only approximately.
    np.testing.assert_allclose(moved.scores["total"], base.scores["total"], atol=0.05)


@pytest.mark.parametrize(
    "changes",
    [
        {"use_anchors": False},
        {"use_refinement": False},
        {"continuous_score": False},
        {"cem": CEMConfig(iterations=3, trust_region_weight=0.0)},
        {"anchors": AnchorConfig(num_anchors=1)},
    ],
    ids=["no-anchors", "no-refinement", "discrete-score", "lambda0", "N1"],
)
def test_ablations_plan_feasibly(reference, changes):
    cfg = replace(FAST, **changes)
    result = InteractPlanner(cfg).plan(reference)
    assert not result.fell_back, result.error
    _feasible(result.trajectory, reference)
    if changes.get("use_refinement") is False:
        np.testing.assert_array_equal(result.refined, result.anchors)


def test_invalid_scene_raises_named_error(reference):
    bad = replace(reference, ego=replace(reference.ego, speed=float("nan")))
    with pytest.raises(InvalidSceneError, match="ego.speed"):
        InteractPlanner(FAST).plan(bad)


class _BrokenPredictor:
    name = "broken"

    def predict(self, scene, anchors, horizon, rng):
        raise RuntimeError("predictor exploded")


def test_internal_failure_falls_back_to_feasible_braking(reference):
    result = InteractPlanner(FAST, predictor=_BrokenPredictor()).plan(reference)
    assert result.fell_back and "predictor exploded" in result.error
    _feasible(result.trajectory, reference)
    assert result.trajectory.speed[-1] < reference.ego.speed


def test_scene_without_agents():
    scene = dense_traffic_scene(seed=0)
    empty = replace(scene, agents=Agents.empty(21))
    result = InteractPlanner(FAST).plan(empty)
    assert not result.fell_back, result.error
    # Free road: the plan keeps moving forward along its lane.
    assert result.trajectory.poses[40, 0] > scene.ego.x + 30.0
    assert abs(result.refined[result.selected, -1, StateIndex.HEADING]) < 0.2


def test_reference_scene_lane_change_into_the_route_lane(reference):
    """The ego's lane ends 100 m ahead: INTERACT merges into the route lane within the 4 s plan, with
    no predicted collision, while PDM-Closed (no lane-change proposals) keeps its lane."""
    from interact.planning.pdm_closed import PDMClosedPlanner

    result = InteractPlanner(FAST).plan(reference)
    y_at_4s = result.trajectory.poses[40, 1]
    assert abs(y_at_4s - 3.5) < 0.5  # the middle lane's centreline is y = 3.5 m
    assert result.scores["no_collision"][result.selected] == 1.0
    pdm = PDMClosedPlanner().plan(reference)
    assert abs(pdm.trajectory.poses[40, 1]) < 0.5


def test_brakes_when_every_plan_is_inadmissible():
    """Stopped cars across all three lanes 4 m ahead at 10 m/s: no plan can stop in time and leaving the road
    scores 0 as well, so every plan scores 0 and INTERACT stops instead of taking an arbitrary plan; with the
    switch off it does not."""
    scene = dense_traffic_scene(seed=0)
    ego = replace(scene.ego, speed=10.0)
    ys = np.array([0.0, 3.5, 7.0])
    n, h = len(ys), 21
    cx = ego.x + scene.vehicle.front_length + 4.0 + 2.25
    wall = Agents(tuple(f"stopped_{i}" for i in range(n)), np.zeros(n, np.int8), np.full(n, 4.5), np.full(n, 1.8),
                  np.full((n, h), cx), np.repeat(ys[:, None], h, 1), np.zeros((n, h)), np.zeros((n, h)),
                  np.zeros((n, h)), np.ones((n, h), bool))
    blocked = replace(scene, ego=ego, agents=wall)
    result = InteractPlanner(FAST).plan(blocked)
    assert not result.fell_back, result.error
    assert result.extras["emergency_brake"]
    speed = result.trajectory.speed
    # Braking at ~4 m/s^2 (the LQR-tracked stop lags the 4.05 m/s^2 profile a little), then standing.
    assert np.all(np.diff(speed) <= 1e-9) and speed[30] < 0.2 * ego.speed and speed[-1] < 0.1
    free = InteractPlanner(replace(FAST, brake_when_inadmissible=False)).plan(blocked)
    assert not free.extras["emergency_brake"]
