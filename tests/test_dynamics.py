"""Kinematic bicycle model (interact.core.dynamics): closed forms, saturation, lags and broadcasting."""

from __future__ import annotations

import numpy as np
import pytest

from interact.core.dynamics import StateIndex, _wrap, rollout, step
from interact.core.geometry import wrap_angle
from interact.core.timing import DT
from interact.core.types import VehicleParams

PARAMS = VehicleParams()


def stepwise(state0: np.ndarray, controls: np.ndarray, params: VehicleParams = PARAMS, **kwargs) -> np.ndarray:
    """The reference: ``step`` applied T times, states (..., T+1, 7)."""
    states = [state0]
    for t in range(controls.shape[-2]):
        states.append(step(states[-1], controls[..., t, :], params, **kwargs))
    return np.stack(states, axis=-2)


@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
def test_straight_motion_matches_closed_form(batch):
    rng = np.random.default_rng(0)
    steps, heading, v0, accel = 30, 0.7, 10.0, 1.5
    state0 = np.zeros(batch + (7,))
    state0[..., :2] = rng.normal(size=batch + (2,))
    state0[..., StateIndex.HEADING] = heading
    state0[..., StateIndex.SPEED] = v0

    states = rollout(state0, np.zeros(batch + (steps, 2)), PARAMS)
    dist = v0 * DT * np.arange(steps + 1)
    np.testing.assert_allclose(states[..., 0], state0[..., None, 0] + dist * np.cos(heading), atol=1e-10)
    np.testing.assert_allclose(states[..., 1], state0[..., None, 1] + dist * np.sin(heading), atol=1e-10)
    np.testing.assert_allclose(states[..., StateIndex.HEADING], heading, atol=1e-12)
    np.testing.assert_allclose(states[..., StateIndex.SPEED], v0, atol=1e-12)

    controls = np.zeros(batch + (steps, 2))
    controls[..., 0] = accel
    states = rollout(state0, controls, PARAMS)
    k = np.arange(steps + 1)
    # Forward Euler: v_k = v_0 + a k h, s_k = sum_{j<k} v_j h = v_0 k h + a h^2 k (k - 1) / 2.
    np.testing.assert_allclose(states[..., StateIndex.SPEED], np.broadcast_to(v0 + accel * DT * k, batch + k.shape),
                               atol=1e-12)
    dist = v0 * DT * k + accel * DT**2 * k * (k - 1) / 2
    np.testing.assert_allclose(states[..., 0], state0[..., None, 0] + dist * np.cos(heading), atol=1e-10)
    np.testing.assert_allclose(states[..., 1], state0[..., None, 1] + dist * np.sin(heading), atol=1e-10)
    np.testing.assert_allclose(states[..., 1:, StateIndex.ACCEL], accel, atol=1e-12)


@pytest.mark.parametrize("steer", [0.2, -0.45])
def test_constant_steering_drives_a_circle(steer):
    speed, steps = 5.0, 400
    state0 = np.array([0.0, 0.0, 0.0, speed, 0.0, steer, 0.0])
    states = rollout(state0, np.zeros((steps, 2)), PARAMS)
    xy = states[:, :2]
    # Kasa fit x^2 + y^2 = 2 a x + 2 b y + c of the rear-axle path.
    design = np.column_stack([2.0 * xy, np.ones(len(xy))])
    (a, b, c), *_ = np.linalg.lstsq(design, (xy**2).sum(axis=1), rcond=None)
    fitted = np.sqrt(c + a**2 + b**2)
    radius = PARAMS.wheel_base / np.tan(abs(steer))
    # Euler steps are equal chords turning by equal angles: the points lie exactly on a circle whose radius
    # is L / tan(delta) up to the chord factor (omega h / 2) / sin(omega h / 2) - 1 ~ 1e-4.
    np.testing.assert_allclose(np.hypot(xy[:, 0] - a, xy[:, 1] - b), fitted, atol=1e-8)
    np.testing.assert_allclose(fitted, radius, rtol=1e-3)
    # Centre beside the start, half a chord ahead (the first Euler chord runs straight along the heading).
    np.testing.assert_allclose([a, b], [0.5 * speed * DT, np.sign(steer) * radius], atol=radius * 1e-3)
    np.testing.assert_allclose(states[1:, StateIndex.YAW_RATE], speed * np.tan(steer) / PARAMS.wheel_base)
    assert np.ptp(xy[:, 0]) > 1.9 * radius  # the 400 steps go around at least half the circle


def _saturating_batch() -> tuple[np.ndarray, np.ndarray]:
    """States (5, 7) and controls (5, 40, 2): free driving, braking through 0, stop and go, steering into its
    bound and back, and both at once."""
    rng = np.random.default_rng(1)
    steps = 40
    state0 = np.zeros((5, 7))
    state0[:, StateIndex.HEADING] = rng.uniform(-np.pi, np.pi, 5)
    state0[:, StateIndex.SPEED] = [8.0, 3.0, 2.0, 6.0, 1.0]
    state0[:, StateIndex.STEER] = [0.1, 0.0, 0.0, 0.9, -0.8]
    controls = rng.normal(0.0, [0.5, 0.05], (5, steps, 2))
    controls[1, :, 0] = -3.0  # speed through 0 after 1 s
    controls[2, :10, 0], controls[2, 10:, 0] = -4.0, 2.0  # stops at 0.5 s, then accelerates again
    controls[3, :15, 1], controls[3, 15:, 1] = 0.5, -0.6  # steering to +pi/3, held there, then back
    controls[4, :, 0], controls[4, :, 1] = -2.0, -0.5  # both saturate
    return state0, controls


@pytest.mark.parametrize("allow_reverse", [False, True])
def test_rollout_equals_stepwise_loop(allow_reverse):
    state0, controls = _saturating_batch()
    states = rollout(state0, controls, PARAMS, allow_reverse=allow_reverse)
    np.testing.assert_allclose(states, stepwise(state0, controls, allow_reverse=allow_reverse), rtol=0.0, atol=1e-9)
    steer = states[..., StateIndex.STEER]
    assert np.abs(steer).max() <= PARAMS.max_steering_angle
    at_bound = np.abs(steer) == PARAMS.max_steering_angle
    assert at_bound[3].any() and at_bound[4].any()
    speed = states[..., StateIndex.SPEED]
    if allow_reverse:
        assert speed[1, -1] < 0.0
    else:
        assert speed.min() == 0.0 and speed[1, -1] == 0.0
        # The stored acceleration is the one applied: zero while held at standstill.
        assert np.all(states[1, 12:, StateIndex.ACCEL] == 0.0)


def test_rollout_equals_stepwise_loop_with_lags():
    # Includes a stop-and-go row: the lag filter restarts from the applied (clamped) acceleration.
    state0, controls = _saturating_batch()
    np.testing.assert_allclose(rollout(state0, controls, PARAMS, lags=True), stepwise(state0, controls, lags=True),
                               rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("time_constant", [0.2, 0.5])
def test_acceleration_lag_is_first_order(time_constant):
    params = VehicleParams(accel_time_constant=time_constant)
    steps, a0, a_cmd = 30, -1.0, 2.0
    state0 = np.array([0.0, 0.0, 0.0, 10.0, a0, 0.0, 0.0])
    controls = np.tile([a_cmd, 0.0], (steps, 1))
    states = rollout(state0, controls, params, lags=True)
    # Backward-Euler first-order lag a' = a' + h / (h + tau) (a_cmd - a'): a'_k = a_cmd + (a0 - a_cmd)(1 - alpha)^k.
    alpha = DT / (DT + time_constant)
    k = np.arange(steps + 1)
    expected = a_cmd + (a0 - a_cmd) * (1.0 - alpha) ** k
    np.testing.assert_allclose(states[:, StateIndex.ACCEL], expected, atol=1e-12)
    np.testing.assert_allclose(states[:, StateIndex.SPEED], 10.0 + DT * np.r_[0.0, np.cumsum(expected[1:])], atol=1e-12)
    np.testing.assert_allclose(stepwise(state0, controls, params, lags=True), states, atol=1e-12)
    # Without lags the command is applied at once.
    np.testing.assert_allclose(rollout(state0, controls, params)[1:, StateIndex.ACCEL], a_cmd)


def test_steering_lag_scales_the_rate():
    state0 = np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    controls = np.tile([0.0, 0.2], (10, 1))
    beta = DT / (DT + PARAMS.steering_time_constant)
    states = rollout(state0, controls, PARAMS, lags=True)
    np.testing.assert_allclose(states[:, StateIndex.STEER], beta * 0.2 * DT * np.arange(11), atol=1e-12)


def test_batch_broadcasting_of_state0_and_controls():
    rng = np.random.default_rng(2)
    controls = rng.normal(0.0, [1.0, 0.1], (3, 4, 20, 2))
    state0 = np.array([1.0, -2.0, 0.3, 6.0, 0.5, 0.05, 0.0])
    for lags in (False, True):
        states = rollout(state0, controls, PARAMS, lags=lags)  # (7,) against (3, 4)
        assert states.shape == (3, 4, 21, 7)
        np.testing.assert_allclose(states[2, 1], rollout(state0, controls[2, 1], PARAMS, lags=lags), atol=1e-12)
        per_column = np.stack([state0 + i for i in range(4)])  # (4, 7) against (3, 4)
        states = rollout(per_column, controls, PARAMS, lags=lags)
        np.testing.assert_allclose(states[1, 3], rollout(per_column[3], controls[1, 3], PARAMS, lags=lags),
                                   atol=1e-12)
        # One control sequence (T, 2) for a batch of states (5, 7).
        many = state0 + rng.normal(0.0, 0.1, (5, 7))
        states = rollout(many, controls[0, 0], PARAMS, lags=lags)
        assert states.shape == (5, 21, 7)
        np.testing.assert_allclose(states[4], rollout(many[4], controls[0, 0], PARAMS, lags=lags), atol=1e-12)


def test_step_takes_any_array_layout():
    # Read-only broadcast views, strided and Fortran-ordered arrays, float32 and integers: the same numbers as
    # C-contiguous float64 input.
    state0, controls = _saturating_batch()
    expected = step(state0, controls[:, 0], PARAMS)
    np.testing.assert_array_equal(step(np.asfortranarray(state0), np.asfortranarray(controls[:, 0]), PARAMS),
                                  expected)
    np.testing.assert_array_equal(step(state0, controls.transpose(1, 0, 2)[0], PARAMS), expected)
    np.testing.assert_array_equal(step(np.broadcast_to(state0[0], (3, 7)), controls[0, 0], PARAMS),
                                  np.tile(step(state0[0], controls[0, 0], PARAMS), (3, 1)))
    np.testing.assert_array_equal(step(state0.astype(np.float32), controls[:, 0].astype(np.float32), PARAMS),
                                  step(state0.astype(np.float32).astype(float), controls[:, 0].astype(np.float32)
                                       .astype(float), PARAMS))
    np.testing.assert_array_equal(step(np.array([0, 0, 0, 5, 0, 0, 0]), np.array([1, 0]), PARAMS),
                                  step(np.array([0.0, 0, 0, 5, 0, 0, 0]), np.array([1.0, 0]), PARAMS))


def test_stored_acceleration_is_the_command_unless_clamped():
    # Without lags the applied acceleration is the command itself (as in rollout's cumulative sums); only a
    # stop at speed 0 replaces it by the deceleration that reaches 0.
    state0 = np.array([[0.0, 0.0, 0.0, 3.0, 0.7, 0.0, 0.0], [0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0]])
    command = np.array([[0.3, 0.0], [-2.0, 0.0]])
    nxt = step(state0, command, PARAMS)
    assert nxt[0, StateIndex.ACCEL] == 0.3 and nxt[0, StateIndex.SPEED] == 3.0 + 0.3 * DT
    assert nxt[1, StateIndex.SPEED] == 0.0 and nxt[1, StateIndex.ACCEL] == -0.1 / DT


def test_nan_commands_propagate():
    # A NaN command must show, not be clipped onto the steering bound or held at speed 0.
    nxt = step(np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.1, 0.0]), np.array([np.nan, np.nan]), PARAMS)
    assert np.isnan(nxt[[StateIndex.SPEED, StateIndex.ACCEL, StateIndex.STEER, StateIndex.YAW_RATE]]).all()
    assert np.isfinite(nxt[[StateIndex.X, StateIndex.Y, StateIndex.HEADING]]).all()


def test_wrap_kernel_equals_wrap_angle():
    # The kernels' scalar wrap and geometry.wrap_angle are the same expression; keep them bit for bit equal.
    angles = np.concatenate([
        np.linspace(-50.0, 50.0, 4001), np.pi * np.arange(-9, 10), np.nextafter(np.pi * np.arange(-9, 10), 0.0),
        [0.0, -0.0, 1e-300, -1e-300, 1e6 + 0.5, -1e6 - 0.5],
    ])
    np.testing.assert_array_equal([_wrap(a) for a in angles], wrap_angle(angles))
