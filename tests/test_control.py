"""LQR tracker (interact.core.control): closed-loop behaviour, profile fit, and the rollout contract."""

from __future__ import annotations

import numpy as np
import pytest

from interact.core.control import LQRConfig, lqr_command, reference_profiles, track
from interact.core.dynamics import StateIndex, rollout, step
from interact.core.geometry import wrap_angle
from interact.core.timing import DT
from interact.core.types import VehicleParams

PARAMS = VehicleParams()


def arc_poses(s: np.ndarray, curvature: float) -> np.ndarray:
    """Rear-axle poses (len(s), 3) at arc lengths s [m] on a path from the origin along +x with constant
    curvature [1/m] (a straight line for 0, else a circle centred at (0, 1 / curvature))."""
    if curvature == 0.0:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=-1)
    phi = curvature * s
    return np.stack([np.sin(phi) / curvature, (1.0 - np.cos(phi)) / curvature, wrap_angle(phi)], axis=-1)


def arc_length(speed: np.ndarray) -> np.ndarray:
    """Arc lengths [m] of a speed profile [m/s] sampled at DT (Euler, as the bicycle model integrates)."""
    return np.concatenate([[0.0], np.cumsum(speed[:-1]) * DT])


def state(x=0.0, y=0.0, heading=0.0, speed=0.0, steer=0.0) -> np.ndarray:
    return np.array([x, y, heading, speed, 0.0, steer, 0.0])


@pytest.mark.parametrize(
    ("lags", "y_bound", "heading_bound"), [(False, 0.005, 0.002), (True, 0.05, 0.01)]
)
def test_converges_onto_straight_reference(lags, y_bound, heading_bound):
    # 1 m left of a straight 10 m/s reference, heading 0.1 rad away from it; 15 s of tracking.
    times = np.arange(151) * DT
    controls, states = track(state(y=1.0, heading=0.1, speed=10.0), arc_poses(10.0 * times, 0.0)[None], PARAMS,
                             lags=lags)
    final = states[0, -1]
    assert abs(final[StateIndex.Y]) < y_bound
    assert abs(final[StateIndex.HEADING]) < heading_bound
    assert abs(final[StateIndex.SPEED] - 10.0) < 1e-6
    assert np.abs(states[0, :, StateIndex.Y]).max() < 1.6  # the initial heading error carries it out to ~1.4-1.5 m
    assert np.all(np.isfinite(controls))


@pytest.mark.parametrize(("lags", "radius_bound"), [(False, 0.02), (True, 0.05)])
def test_tracks_constant_curvature_circle(lags, radius_bound):
    # R = 30 m at 8 m/s from the circle's start with the wheels straight; radius error over the last 10 s.
    radius, speed = 30.0, 8.0
    times = np.arange(201) * DT
    _, states = track(state(speed=speed), arc_poses(speed * times, 1.0 / radius)[None], PARAMS, lags=lags)
    xy = states[0, 100:, :2]
    radius_error = np.hypot(xy[:, 0], xy[:, 1] - radius) - radius
    assert np.abs(radius_error).max() < radius_bound
    assert abs(states[0, -1, StateIndex.SPEED] - speed) < 0.01
    assert abs(states[0, -1, StateIndex.STEER] - np.arctan(PARAMS.wheel_base / radius)) < 0.01


def test_tracks_speed_increase():
    times = np.arange(101) * DT
    speed = np.minimum(5.0 + times, 12.0)  # +1 m/s^2 up to 12 m/s
    _, states = track(state(speed=5.0), arc_poses(arc_length(speed), 0.0)[None], PARAMS)
    assert np.abs(states[0, :, StateIndex.SPEED] - speed).max() < 0.5
    assert abs(states[0, -1, StateIndex.SPEED] - 12.0) < 0.05


def test_comes_to_rest_in_stop_mode():
    # 10 m/s braking at 2 m/s^2 to a standstill at 5 s, then standing until 15 s; the ego starts 0.5 m off
    # the path so the lateral LQR has work to do until stop mode takes over.
    config = LQRConfig()
    times = np.arange(151) * DT
    speed = np.maximum(10.0 - 2.0 * times, 0.0)
    reference = arc_poses(arc_length(speed), 0.0)[None]
    controls, states = track(state(y=0.5, speed=10.0), reference, PARAMS, config)
    v = states[0, :-1, StateIndex.SPEED]
    assert np.abs(v[:51] - speed[:51]).max() < 1.0
    assert states[0, -1, StateIndex.SPEED] < 0.01

    velocity, _ = reference_profiles(reference)
    v_ref = velocity[0, np.minimum(np.arange(150) + config.tracking_horizon, 150)]
    stop = (v <= config.stopping_velocity) & (v_ref <= config.stopping_velocity)
    assert stop[-50:].all() and not stop[:40].any()
    # Stop mode: speed P-controller and no steering; before it the lateral error is still being corrected.
    np.testing.assert_allclose(controls[0, stop, 0], -config.stopping_proportional_gain * (v - v_ref)[stop],
                               atol=1e-12)
    assert np.all(controls[0, stop, 1] == 0.0)
    assert np.all(controls[0, :40, 1] != 0.0)


def test_stop_mode_command():
    config = LQRConfig()
    times = np.arange(21) * DT
    reference = np.stack([arc_poses(np.zeros(21), 0.0), arc_poses(5.0 * times, 0.0)])  # standing, 5 m/s
    velocity, curvature = reference_profiles(reference)
    states = np.stack([state(y=0.3, heading=0.1, speed=0.15), state(y=0.3, heading=0.1, speed=0.15)])
    command = lqr_command(states, velocity, curvature, reference, 0, PARAMS, config)
    np.testing.assert_allclose(command[0], [-config.stopping_proportional_gain * (0.15 - velocity[0, 10]), 0.0])
    assert command[1, 0] > 0.0 and command[1, 1] != 0.0  # a moving reference: LQR, not stop mode


def _reference_batch() -> tuple[np.ndarray, np.ndarray]:
    """Five references (B, 41, 3) and matching start states (B, 7): curves, speed changes, a stop, a stop-and-go."""
    times = np.arange(41) * DT
    speeds = [
        np.full(41, 10.0),
        np.minimum(4.0 + 2.0 * times, 9.0),
        np.maximum(8.0 - 3.0 * times, 0.0),
        np.where(times < 1.0, np.maximum(2.0 - 3.0 * times, 0.0), np.clip(1.5 * (times - 2.5), 0.0, 4.0)),
        np.full(41, 6.0),
    ]
    curvatures = [0.0, 1.0 / 40.0, -1.0 / 25.0, 0.0, 1.0 / 12.0]
    reference = np.stack([arc_poses(arc_length(v), k) for v, k in zip(speeds, curvatures, strict=True)])
    states0 = np.stack([
        state(y=-0.8, heading=0.05, speed=9.0),
        state(x=0.3, y=0.4, speed=4.5, steer=0.05),
        state(y=0.2, heading=-0.1, speed=8.0),
        state(speed=2.0),
        state(y=0.5, speed=5.0, steer=0.1),
    ])
    return reference, states0


@pytest.mark.parametrize("lags", [False, True])
def test_rollout_reproduces_track(lags):
    reference, states0 = _reference_batch()
    controls, states = track(states0, reference, PARAMS, lags=lags)
    assert controls.shape == (5, 40, 2) and states.shape == (5, 41, 7)
    np.testing.assert_allclose(rollout(states0, controls, PARAMS, lags=lags), states, rtol=0.0, atol=1e-9)


def test_batch_equals_single_calls():
    reference, states0 = _reference_batch()
    # num_steps past the reference's end: the reference clamps to its last sample.
    controls, states = track(states0, reference[:, :31], PARAMS, num_steps=35)
    for b in range(len(reference)):
        single_controls, single_states = track(states0[b], reference[b : b + 1, :31], PARAMS, num_steps=35)
        np.testing.assert_allclose(controls[b], single_controls[0], rtol=0.0, atol=1e-10)
        np.testing.assert_allclose(states[b], single_states[0], rtol=0.0, atol=1e-10)
    # state0 (7,) broadcasts over the batch.
    np.testing.assert_array_equal(track(states0[0], reference, PARAMS)[1], track(np.tile(states0[0], (5, 1)),
                                                                                 reference, PARAMS)[1])


def test_reference_profiles_of_constant_speed_circle():
    radius, speed = 25.0, 7.0
    times = np.arange(41) * DT
    poses = np.stack([arc_poses(speed * times, 1.0 / radius), arc_poses(speed * times, -1.0 / radius)])
    velocity, curvature = reference_profiles(poses)
    assert velocity.shape == curvature.shape == (2, 41)
    # The fit sees chords: |v - speed| ~ speed (v dt / R)^2 / 6 ~ 1e-3.
    np.testing.assert_allclose(velocity, speed, atol=2e-3)
    np.testing.assert_allclose(curvature[0], 1.0 / radius, atol=1e-4)
    np.testing.assert_allclose(curvature[1], -1.0 / radius, atol=1e-4)


def test_reference_profiles_equal_the_least_squares_in_rates():
    # The docstring's problems in nuPlan's unknowns (v_0, a) and (kappa_0, r), solved densely.
    config = LQRConfig()
    rng = np.random.default_rng(3)
    times = np.arange(16) * DT
    poses = arc_poses(arc_length(np.maximum(6.0 - 2.0 * times, 0.5)), 1.0 / 15.0) + rng.normal(0.0, 0.02, (16, 3))
    velocity, curvature = reference_profiles(poses[None], DT, config)
    disp = np.diff(poses, axis=0)
    m = len(disp)
    lower = np.tri(m, m - 1, k=-1) * DT  # profile_k = x_0 + h sum_{j<k} x_{j+1}
    to_profile = np.column_stack([np.ones(m), lower])
    heading = poses[:-1, 2]
    design = np.concatenate([DT * np.cos(heading)[:, None] * to_profile, DT * np.sin(heading)[:, None] * to_profile])
    jerk = np.sqrt(config.jerk_penalty) * np.diff(np.eye(m)[1:], axis=0)
    sol = np.linalg.lstsq(np.vstack([design, jerk]), np.concatenate([disp[:, 0], disp[:, 1], np.zeros(m - 2)]),
                          rcond=None)[0]
    v = to_profile @ sol
    np.testing.assert_allclose(velocity[0, :-1], v, atol=1e-9)
    design_k = DT * v[:, None] * to_profile
    reg = np.diag(np.sqrt(np.r_[1e-10, np.full(m - 1, config.curvature_rate_penalty)]))
    sol_k = np.linalg.lstsq(np.vstack([design_k, reg]), np.r_[wrap_angle(disp[:, 2]), np.zeros(m)], rcond=None)[0]
    np.testing.assert_allclose(curvature[0, :-1], to_profile @ sol_k, atol=1e-8)
    assert velocity[0, -1] == velocity[0, -2] and curvature[0, -1] == curvature[0, -2]


def test_lqr_command_equals_stepwise_composition():
    # The closed-form horizon composition against the explicit product of the per-step 3x3 maps.
    config = LQRConfig()
    reference, _ = _reference_batch()
    velocity, curvature = reference_profiles(reference)
    rng = np.random.default_rng(0)
    states = np.zeros((5, 7))
    states[:, :3] = reference[:, 7] + rng.normal(0.0, [0.5, 0.5, 0.2], (5, 3))
    states[:, StateIndex.SPEED] = rng.uniform(1.0, 10.0, 5)
    states[:, StateIndex.STEER] = rng.normal(0.0, 0.1, 5)
    command = lqr_command(states, velocity, curvature, reference, 7, PARAMS, config)

    h, horizon, big_b = DT, config.tracking_horizon, config.tracking_horizon * DT
    for b in range(5):
        v0, v_ref = states[b, StateIndex.SPEED], velocity[b, 7 + horizon]
        accel = -big_b * config.q_longitudinal * (v0 - v_ref) / (big_b**2 * config.q_longitudinal + 1.0)
        ref = reference[b, 7]
        dx, dy = states[b, :2] - ref[:2]
        z0 = np.array([-dx * np.sin(ref[2]) + dy * np.cos(ref[2]), wrap_angle(states[b, 2] - ref[2]),
                       states[b, StateIndex.STEER]])
        a_mat, b_vec, g_vec = np.eye(3), np.zeros(3), np.zeros(3)
        for k in range(horizon):
            v_k = v0 + k * h * accel
            step_mat = np.eye(3)
            step_mat[0, 1], step_mat[1, 2] = v_k * h, v_k * h / PARAMS.wheel_base
            a_mat = step_mat @ a_mat
            b_vec = step_mat @ b_vec + np.array([0.0, 0.0, h])
            g_vec = step_mat @ g_vec + np.array([0.0, -v_k * curvature[b, 7 + k] * h, 0.0])
        err = a_mat @ z0 + g_vec
        err[1:] = wrap_angle(err[1:])
        q = np.diag(config.q_lateral)
        steer_rate = -(b_vec @ q @ err) / (b_vec @ q @ b_vec + config.r_lateral)
        np.testing.assert_allclose(command[b], [accel, steer_rate], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("lags", [False, True])
def test_reversing_reference(lags):
    # A reference backing up at 2 m/s: without reverse the speed is held at 0, with it the ego follows.
    times = np.arange(31) * DT
    reference = arc_poses(-2.0 * times, 0.0)[None]
    s0 = state(speed=1.0)
    controls, states = track(s0, reference, PARAMS, lags=lags)
    assert states[0, :, StateIndex.SPEED].min() == 0.0 and states[0, -1, StateIndex.SPEED] == 0.0
    np.testing.assert_allclose(rollout(s0, controls, PARAMS, lags=lags), states, rtol=0.0, atol=1e-9)
    controls, states = track(s0, reference, PARAMS, lags=lags, allow_reverse=True)
    assert states[0, -1, StateIndex.SPEED] < -1.0
    np.testing.assert_allclose(rollout(s0, controls, PARAMS, lags=lags, allow_reverse=True), states, rtol=0.0,
                               atol=1e-9)


@pytest.mark.parametrize(("lags", "allow_reverse"), [(False, False), (True, False), (False, True), (True, True)])
def test_track_steps_the_dynamics_kernel(lags, allow_reverse):
    # The closed loop runs dynamics' bicycle kernel, so its states are exactly step() applied to its controls.
    # Numba's on-disk cache misses edits in another file: a track compiled against an older kernel fails here.
    reference, states0 = _reference_batch()
    reference = np.concatenate([reference, arc_poses(-2.0 * np.arange(41) * DT, 0.0)[None]])  # and one backing up
    states0 = np.concatenate([states0, state(speed=1.0)[None]])
    controls, states = track(states0, reference, PARAMS, lags=lags, allow_reverse=allow_reverse)
    s = states0
    for t in range(controls.shape[1]):
        s = step(s, controls[:, t], PARAMS, lags=lags, allow_reverse=allow_reverse)
        np.testing.assert_array_equal(states[:, t + 1], s)


@pytest.mark.parametrize("batch", [1, 15, 30, 150])
def test_rows_are_tracked_independently(batch):
    # Any batch size: each row equals that row tracked alone, bit for bit; readonly / strided inputs are fine.
    reference, states0 = _reference_batch()
    rng = np.random.default_rng(batch)
    rows = np.arange(batch) % len(reference)
    reference = reference[rows] + rng.normal(0.0, 0.01, (batch, 41, 3))
    states0 = states0[rows] + rng.normal(0.0, [0.2, 0.2, 0.02, 0.3, 0.1, 0.01, 0.0], (batch, 7))
    controls, states = track(states0, reference[:, ::2], PARAMS, num_steps=30, lags=True)
    assert controls.shape == (batch, 30, 2) and states.shape == (batch, 31, 7)
    for b in {0, batch // 2, batch - 1}:
        single = track(np.broadcast_to(states0[b], (7,)), reference[b : b + 1, ::2], PARAMS, num_steps=30, lags=True)
        np.testing.assert_array_equal(controls[b], single[0][0])
        np.testing.assert_array_equal(states[b], single[1][0])


def test_reference_profiles_equal_dense_normal_equations():
    # The banded solves against the normal equations of the module docstring assembled and solved densely, on
    # noisy references that stop, stand and start again (where the curvature system is nearly singular).
    config = LQRConfig()
    reference, _ = _reference_batch()
    rng = np.random.default_rng(5)
    reference = np.concatenate([reference, reference + rng.normal(0.0, 0.02, reference.shape)])
    velocity, curvature = reference_profiles(reference, DT, config)
    disp = np.diff(reference, axis=1)
    m = disp.shape[1]
    second, first = np.diff(np.eye(m), n=2, axis=0), np.diff(np.eye(m), axis=0)
    normal_v = DT**2 * np.eye(m) + config.jerk_penalty / DT**2 * second.T @ second
    heading = reference[:, :-1, 2]
    along = disp[..., 0] * np.cos(heading) + disp[..., 1] * np.sin(heading)
    for b in range(len(reference)):
        v = np.linalg.solve(normal_v, DT * along[b])
        np.testing.assert_allclose(velocity[b, :-1], v, rtol=0.0, atol=1e-12)
        normal_k = np.diag(DT**2 * v**2) + config.curvature_rate_penalty / DT**2 * first.T @ first
        normal_k[0, 0] += 1e-10
        kappa = np.linalg.solve(normal_k, DT * v * wrap_angle(disp[b, :, 2]))
        np.testing.assert_allclose(curvature[b, :-1], kappa, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(velocity[:, -1], velocity[:, -2])
    np.testing.assert_array_equal(curvature[:, -1], curvature[:, -2])


def test_short_references_and_single_steps():
    # N = 2 (one displacement: 1x1 systems) and num_steps 0 / 1, as the simulator's per-step controller calls it.
    reference, states0 = _reference_batch()
    controls, states = track(states0[0], reference[:1, :2], PARAMS, num_steps=1)
    assert controls.shape == (1, 1, 2) and states.shape == (1, 2, 7) and np.all(np.isfinite(states))
    velocity, _ = reference_profiles(reference[:, :2])
    (dx, dy), heading = (reference[:, 1, :2] - reference[:, 0, :2]).T, reference[:, 0, 2]
    # One sample: the displacement along the heading over dt (the jerk term needs three).
    np.testing.assert_allclose(velocity[:, 0], (dx * np.cos(heading) + dy * np.sin(heading)) / DT, rtol=1e-12)
    controls, states = track(states0, reference, PARAMS, num_steps=0)
    assert controls.shape == (5, 0, 2)
    np.testing.assert_array_equal(states[:, 0], states0)
