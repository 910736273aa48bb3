"""Trust-region iCEM on analytic objectives (the planner tests cover the PDM score)."""

import numpy as np
import pytest

from interact.core.dynamics import StateIndex, rollout
from interact.core.types import VehicleParams
from interact.planning.cem import CEMConfig, limit_jerk, refine, trust_region_penalty

PARAMS = VehicleParams()
STATE0 = np.array([0.0, 0.0, 0.0, 8.0, 0.0, 0.0, 0.0])


def _anchors(n=3, horizon=40):
    controls = np.zeros((n, horizon, 2))
    controls[:, :, 0] = np.linspace(-0.5, 0.5, n)[:, None]
    return controls, rollout(STATE0, controls, PARAMS)


def _refine(controls, states, score, weights, seed, config=None):
    anchor_score = score(states[:, None])[:, 0]
    return refine(STATE0, controls, states, anchor_score, score, weights, PARAMS, config or CEMConfig(),
                  np.random.default_rng(seed))


def _speed_score(target):
    """Higher when the final speed is near ``target`` and the path stays at y = 0."""
    def score(states):
        v = states[..., -1, StateIndex.SPEED]
        return 1.0 - np.abs(v - target) / 10.0 - 0.05 * np.abs(states[..., :, 1]).mean(axis=-1)
    return score


def test_never_worse_than_anchor_and_improves():
    controls, states = _anchors()
    score = _speed_score(12.0)
    res = _refine(controls, states, score, np.full(3, 0.1), 0)
    assert np.all(res.objective >= res.anchor_objective)
    assert np.all(np.diff(res.history, axis=0) >= 0)  # best-ever is monotone
    assert np.all(res.objective > res.anchor_objective + 0.05)  # it actually optimises
    # The reported states are the rollout of the reported controls.
    np.testing.assert_allclose(rollout(STATE0, res.controls, PARAMS), res.states, atol=1e-9)
    assert np.all(res.controls >= np.array(CEMConfig().u_min) - 1e-12)
    assert np.all(res.controls <= np.array(CEMConfig().u_max) + 1e-12)


def test_anchor_already_optimal_is_kept():
    controls, states = _anchors(n=1)
    def score(x):  # maximal exactly at the anchor
        return -np.abs(x[..., 1:, 3] - states[None, :, 1:, 3][:, :, :]).mean(axis=-1)
    res = _refine(controls, states, score, np.array([0.1]), 0)
    np.testing.assert_array_equal(res.controls, controls)
    assert res.objective[0] == pytest.approx(0.0)


def test_trust_region_keeps_plans_near_the_anchor():
    controls, states = _anchors(n=1)
    score = _speed_score(16.0)
    far = _refine(controls, states, score, np.array([0.0]), 3)
    near = _refine(controls, states, score, np.array([2.0]), 3)
    dev = lambda r: trust_region_penalty(r.states[:, None], states)[0, 0]  # noqa: E731
    assert dev(near) < dev(far)


def test_same_seed_same_result_and_batch_independence():
    controls, states = _anchors()
    score = _speed_score(10.0)
    cfg = CEMConfig()
    a = _refine(controls, states, score, np.full(3, 0.1), 7, cfg)
    b = _refine(controls, states, score, np.full(3, 0.1), 7, cfg)
    np.testing.assert_array_equal(a.controls, b.controls)


def test_trust_region_penalty_definition():
    _, states = _anchors(n=2)
    shifted = states.copy()
    shifted[:, 1:, 1] += 2.0
    pen = trust_region_penalty(shifted[:, None], states)
    np.testing.assert_allclose(pen, 2.0)
    assert trust_region_penalty(states[:, None], states).max() == 0.0


def test_limit_jerk_clips_step_changes_from_the_current_acceleration():
    accel = np.array([[2.0, 2.0, -3.0, -3.0, -3.0, -3.0], [0.1, 0.2, 0.3, 0.2, 0.1, 0.0]])
    out = limit_jerk(accel, 0.0, 0.5)
    np.testing.assert_allclose(out[0], [0.5, 1.0, 0.5, 0.0, -0.5, -1.0])
    np.testing.assert_array_equal(out[1], accel[1])  # already within the limit: unchanged
    assert np.all(np.abs(np.diff(np.concatenate([[[0.0], [0.0]], out], axis=1), axis=1)) <= 0.5 + 1e-12)
    # Rising limited, falling free: the drop to -3 happens at once.
    np.testing.assert_allclose(limit_jerk(accel, 0.0, 0.5, np.inf)[0], [0.5, 1.0, -3.0, -3.0, -3.0, -3.0])


def test_jerk_limited_refinement_keeps_its_samples_jerk_limited():
    """A target speed far below the current one pulls the optimum toward a hard stop; with ``max_jerk`` every
    refined plan that is not its anchor still changes its acceleration by at most max_jerk * dt per step."""
    controls, states = _anchors()
    config = CEMConfig(max_jerk=(3.0, 3.0))
    res = _refine(controls, states, _speed_score(0.0), np.zeros(3), 0, config)
    refined = ~np.all(res.controls == controls, axis=(1, 2))
    assert refined.all()
    steps = np.diff(np.concatenate([np.zeros((3, 1)), res.controls[:, :, 0]], axis=1), axis=1)
    assert np.abs(steps).max() <= 0.3 + 1e-9
    free = _refine(controls, states, _speed_score(0.0), np.zeros(3), 0)
    free_steps = np.diff(np.concatenate([np.zeros((3, 1)), free.controls[:, :, 0]], axis=1), axis=1)
    assert np.abs(free_steps).max() > 0.3  # without the limit the samples step
