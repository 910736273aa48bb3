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

The step-by-step model is one numba kernel, ``_bicycle_step``: ``step``, ``rollout``'s saturated rows and
the closed loop of ``interact.core.control.track`` all run it. Numba's on-disk cache does not notice edits
in another file, so after changing a kernel here delete ``interact/core/__pycache__/*.nb[ic]`` (the test
``test_track_steps_the_dynamics_kernel`` fails on a stale ``track``).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.signal import lfilter

from interact.core.geometry import wrap_angle
from interact.core.timing import DT
from interact.core.types import EgoState, Trajectory, VehicleParams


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


def trajectory_from_states(states: np.ndarray, controls: np.ndarray | None = None) -> Trajectory:
    """The ``Trajectory`` of rear-axle states (T+1, 7) and the controls (T, 2) that produced them."""
    return Trajectory(
        poses=states[:, : StateIndex.HEADING + 1].copy(),
        speed=states[:, StateIndex.SPEED].copy(),
        acceleration=states[:, StateIndex.ACCEL].copy(),
        controls=None if controls is None else np.array(controls),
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


class _Bicycle(NamedTuple):
    """Scalars of the bicycle kernel (a numba-friendly record of ``VehicleParams`` and the step options)."""

    dt: float
    """Time step [s]."""
    wheel_base: float
    """L [m]."""
    max_steering_angle: float
    """|delta| bound [rad]."""
    lags: bool
    """Whether the first-order actuator lags act."""
    alpha: float
    """dt / (dt + tau_a), the acceleration lag's gain (used only with lags)."""
    beta: float
    """dt / (dt + tau_d), the steering-rate scale (used only with lags)."""
    allow_reverse: bool
    """False: the speed stops at 0."""


def _bicycle(params: VehicleParams, dt: float, lags: bool, allow_reverse: bool) -> _Bicycle:
    """The kernel record of ``params`` with time step ``dt`` [s] and the step options."""
    return _Bicycle(
        float(dt), params.wheel_base, params.max_steering_angle, bool(lags),
        dt / (dt + params.accel_time_constant), dt / (dt + params.steering_time_constant), bool(allow_reverse),
    )


def _kernel_array(a: np.ndarray) -> np.ndarray:
    """``a`` as the one array type the kernels are compiled for: float64, C-contiguous and writable (numba
    types read-only arrays, e.g. ``np.broadcast_to`` views, separately and would compile every kernel again)."""
    return np.require(a, dtype=float, requirements=("C", "W"))


@njit(cache=True)
def _wrap(angle: float) -> float:
    """Scalar ``geometry.wrap_angle`` (same expression; the array version would allocate under numba)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def _bicycle_step(s: np.ndarray, accel_cmd: float, steer_rate_cmd: float, nxt: np.ndarray, bike: _Bicycle) -> None:
    """One Euler step of the module docstring's model: writes the state after ``s`` (7,) into ``nxt`` (7,).

    The acceleration lag restarts from the stored (applied) acceleration ``s[ACCEL]``, so a speed held at 0
    also resets the filter state - which a filter run over the whole sequence would not.
    """
    v, a_prev, delta = s[StateIndex.SPEED], s[StateIndex.ACCEL], s[StateIndex.STEER]
    accel, steer_rate = accel_cmd, steer_rate_cmd
    if bike.lags:
        accel = a_prev + bike.alpha * (accel_cmd - a_prev)
        steer_rate = bike.beta * steer_rate_cmd
    v_next = v + accel * bike.dt
    if not bike.allow_reverse and v_next < 0.0:
        v_next = 0.0
        accel = (v_next - v) / bike.dt  # the deceleration that stops exactly at 0
    delta_next = delta + steer_rate * bike.dt
    if delta_next > bike.max_steering_angle:  # (a clip that, like np.clip, lets a NaN through)
        delta_next = bike.max_steering_angle
    elif delta_next < -bike.max_steering_angle:
        delta_next = -bike.max_steering_angle
    heading = s[StateIndex.HEADING]
    nxt[StateIndex.X] = s[StateIndex.X] + v * np.cos(heading) * bike.dt
    nxt[StateIndex.Y] = s[StateIndex.Y] + v * np.sin(heading) * bike.dt
    nxt[StateIndex.HEADING] = _wrap(heading + v * np.tan(delta) / bike.wheel_base * bike.dt)
    nxt[StateIndex.SPEED] = v_next
    nxt[StateIndex.ACCEL] = accel
    nxt[StateIndex.STEER] = delta_next
    nxt[StateIndex.YAW_RATE] = v_next * np.tan(delta_next) / bike.wheel_base


@njit(cache=True)
def _integrate_rows(state0: np.ndarray, controls: np.ndarray, bike: _Bicycle) -> np.ndarray:
    """``_bicycle_step`` T times per row: states (R, T+1, 7) from state0 (R, 7) and controls (R, T, 2)."""
    rows, n_steps = controls.shape[:2]
    out = np.empty((rows, n_steps + 1, STATE_DIM))
    for r in range(rows):
        out[r, 0] = state0[r]
        for t in range(n_steps):
            _bicycle_step(out[r, t], controls[r, t, ACCEL_CMD], controls[r, t, STEER_RATE_CMD], out[r, t + 1], bike)
    return out


def _integrate_sequential(
    state0: np.ndarray, controls: np.ndarray, params: VehicleParams, dt: float, lags: bool, allow_reverse: bool
) -> np.ndarray:
    """Step-by-step integration with speed / steering saturation: states (..., T+1, 7) from state0 (..., 7)
    and controls (..., T, 2) with the same batch axes."""
    batch, n_steps = state0.shape[:-1], controls.shape[-2]
    rows = state0.reshape(-1, STATE_DIM)
    out = _integrate_rows(_kernel_array(rows), _kernel_array(controls.reshape(len(rows), n_steps, 2)),
                          _bicycle(params, dt, lags, allow_reverse))
    return out.reshape(batch + (n_steps + 1, STATE_DIM))
