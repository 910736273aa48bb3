"""Kinematic bicycle model (rear-axle reference), batched over any leading axes.

State arrays have a last axis of size 7 indexed by ``StateIndex``; controls have a last axis
of size 2: commanded longitudinal acceleration [m/s^2] and steering rate [rad/s].

One step, with ``L`` the wheel base (nuPlan ``KinematicBicycleModel``, REFERENCE §2.3)::

    a'_t     = a'_{t-1} + dt/(dt + tau_a) (a_cmd_t - a'_{t-1})       (lags on; else a'_t = a_cmd_t)
    ddelta_t = dt/(dt + tau_d) * ddelta_cmd_t                         (lags on; else the command)
    x_{t+1}  = x_t + v_t cos(psi_t) dt,   y_{t+1} = y_t + v_t sin(psi_t) dt
    psi_{t+1} = psi_t + v_t tan(delta_t) / L dt
    v_{t+1}  = v_t + a'_t dt,             delta_{t+1} = clip(delta_t + ddelta_t dt, +-delta_max)

The stored acceleration of state t+1 is a'_t and the yaw rate ``v tan(delta) / L``. Planning
rollouts forbid reversing (``allow_reverse=False``): the speed stops at 0 and the stored
acceleration is the one actually applied. An open-loop rollout is a chain of (filtered) cumulative
sums; the rows where a saturation (speed at 0, steering at its bound) occurs are re-integrated
step by step, so the result is exactly the sequential model.
"""

from __future__ import annotations

import enum

import numpy as np
from scipy.signal import lfilter

from interact.core.geometry import wrap_angle
from interact.core.timing import DT
from interact.core.types import EgoState, VehicleParams


class StateIndex(enum.IntEnum):
    X = 0
    Y = 1
    HEADING = 2
    SPEED = 3
    ACCEL = 4
    STEER = 5
    YAW_RATE = 6


STATE_DIM = len(StateIndex)
ACCEL_CMD, STEER_RATE_CMD = 0, 1


def state_from_ego(ego: EgoState) -> np.ndarray:
    """The (7,) state array of an ``EgoState``."""
    return np.array(
        [ego.x, ego.y, ego.heading, ego.speed, ego.acceleration, ego.steering_angle, ego.yaw_rate], dtype=float
    )


def center_xy(states: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Box centres (..., 2) of rear-axle states (..., 7)."""
    d = params.rear_axle_to_center
    h = states[..., StateIndex.HEADING]
    return np.stack([states[..., 0] + d * np.cos(h), states[..., 1] + d * np.sin(h)], axis=-1)


def step(
    state: np.ndarray,
    control: np.ndarray,
    params: VehicleParams,
    dt: float = DT,
    lags: bool = False,
    allow_reverse: bool = False,
) -> np.ndarray:
    """Propagate states (..., 7) by one step under controls (..., 2); batch axes broadcast."""
    control = np.asarray(control, dtype=float)
    batch = np.broadcast_shapes(state.shape[:-1], control.shape[:-1])
    state = np.broadcast_to(state, batch + (STATE_DIM,))
    control = np.broadcast_to(control, batch + (2,))
    return _integrate_sequential(state, control[..., None, :], params, dt, lags, allow_reverse)[..., 1, :]


def rollout(
    state0: np.ndarray,
    controls: np.ndarray,
    params: VehicleParams,
    dt: float = DT,
    lags: bool = False,
    allow_reverse: bool = False,
) -> np.ndarray:
    """Open-loop rollout: states (..., T+1, 7) including ``state0`` (..., 7) from controls (..., T, 2).

    ``state0`` broadcasts against the batch axes of ``controls``.
    """
    controls = np.asarray(controls, dtype=float)
    batch = np.broadcast_shapes(state0.shape[:-1], controls.shape[:-2])
    state0 = np.broadcast_to(state0, batch + (STATE_DIM,))
    controls = np.broadcast_to(controls, batch + controls.shape[-2:])
    accel, steer_rate = _effective_commands(state0[..., StateIndex.ACCEL][..., None], controls, params, dt, lags)

    v = state0[..., 3:4] + np.cumsum(accel, axis=-1) * dt
    delta = state0[..., 5:6] + np.cumsum(steer_rate, axis=-1) * dt
    saturated = np.abs(delta) > params.max_steering_angle
    if not allow_reverse:
        saturated |= v < 0.0
    bad = saturated.any(axis=-1)
    v_all = np.concatenate([state0[..., 3:4], v], axis=-1)  # (..., T+1)
    d_all = np.concatenate([state0[..., 5:6], delta], axis=-1)
    yaw_rate = v_all * np.tan(d_all) / params.wheel_base
    heading = state0[..., 2:3] + np.concatenate(
        [np.zeros(batch + (1,)), np.cumsum(yaw_rate[..., :-1], axis=-1) * dt], axis=-1
    )
    zeros = np.zeros(batch + (1,))
    vx = v_all[..., :-1] * np.cos(heading[..., :-1])
    vy = v_all[..., :-1] * np.sin(heading[..., :-1])
    x = state0[..., 0:1] + np.concatenate([zeros, np.cumsum(vx, axis=-1) * dt], axis=-1)
    y = state0[..., 1:2] + np.concatenate([zeros, np.cumsum(vy, axis=-1) * dt], axis=-1)
    a_all = np.concatenate([state0[..., 4:5], accel], axis=-1)
    out = np.stack([x, y, wrap_angle(heading), v_all, a_all, d_all, yaw_rate], axis=-1)
    out[..., 0, StateIndex.YAW_RATE] = state0[..., StateIndex.YAW_RATE]  # the given state, not recomputed
    if bad.any():
        out[bad] = _integrate_sequential(state0[bad], controls[bad], params, dt, lags, allow_reverse)
    return out


def _effective_commands(
    accel0: np.ndarray, controls: np.ndarray, params: VehicleParams, dt: float, lags: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Applied acceleration and steering rate (..., T) after the optional first-order actuator lags.

    ``accel0`` (..., 1) is the current (filtered) acceleration, the lag filter's initial state.
    """
    a_cmd, rate_cmd = controls[..., 0], controls[..., 1]
    if not lags:
        return np.broadcast_to(a_cmd, np.broadcast_shapes(a_cmd.shape, accel0.shape)).copy(), rate_cmd.copy()
    alpha = dt / (dt + params.accel_time_constant)
    # a'_t = (1 - alpha) a'_{t-1} + alpha a_cmd_t, with a'_{-1} = accel0: an IIR filter along time.
    a0 = np.broadcast_to(accel0, np.broadcast_shapes(a_cmd.shape[:-1] + (1,), accel0.shape))
    zi = (1.0 - alpha) * a0
    a_cmd = np.broadcast_to(a_cmd, a0.shape[:-1] + a_cmd.shape[-1:])
    accel, _ = lfilter([alpha], [1.0, -(1.0 - alpha)], a_cmd, axis=-1, zi=zi)
    beta = dt / (dt + params.steering_time_constant)
    return accel, beta * rate_cmd


def _integrate_sequential(
    state0: np.ndarray, controls: np.ndarray, params: VehicleParams, dt: float, lags: bool, allow_reverse: bool
) -> np.ndarray:
    """Step-by-step Euler integration with speed / steering saturation: (..., T+1, 7).

    The acceleration lag restarts every step from the stored (applied) acceleration, so a speed
    held at 0 also resets the filter state - which a filter run over the whole sequence would not.
    """
    n_steps = controls.shape[-2]
    alpha = dt / (dt + params.accel_time_constant) if lags else 1.0
    beta = dt / (dt + params.steering_time_constant) if lags else 1.0
    out = np.empty(state0.shape[:-1] + (n_steps + 1, STATE_DIM))
    out[..., 0, :] = state0
    s = np.array(state0, dtype=float)
    for t in range(n_steps):
        x, y, h, v, a_prev, d, _ = (s[..., i] for i in range(STATE_DIM))
        a = a_prev + alpha * (controls[..., t, ACCEL_CMD] - a_prev)
        v_next = v + a * dt
        if not allow_reverse:
            v_next = np.maximum(v_next, 0.0)
            a = (v_next - v) / dt
        d_next = np.clip(d + beta * controls[..., t, STEER_RATE_CMD] * dt, -params.max_steering_angle,
                         params.max_steering_angle)
        nxt = np.empty_like(s)
        nxt[..., 0] = x + v * np.cos(h) * dt
        nxt[..., 1] = y + v * np.sin(h) * dt
        nxt[..., 2] = wrap_angle(h + v * np.tan(d) / params.wheel_base * dt)
        nxt[..., 3] = v_next
        nxt[..., 4] = a
        nxt[..., 5] = d_next
        nxt[..., 6] = v_next * np.tan(d_next) / params.wheel_base
        out[..., t + 1, :] = nxt
        s = nxt
    return out
