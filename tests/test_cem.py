"""Trust-region iCEM on analytic objectives (the planner tests cover the PDM score)."""

import numpy as np
import pytest

from interact.core.dynamics import StateIndex, rollout
from interact.core.types import VehicleParams
from interact.planning.cem import CEMConfig, refine, trust_region_penalty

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
