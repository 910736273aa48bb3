"""Batched LQR trajectory tracker, after nuPlan's ``LQRTracker`` (REFERENCE §2.3, §3.5).

Together with ``interact.core.dynamics`` this is nuPlan's two-stage controller: every step the
tracker turns a reference trajectory into (acceleration, steering-rate) commands and the kinematic
bicycle model propagates the state. Reference poses are rear-axle (x, y, heading) at ``dt``; index 0
is the reference's time 0. With ``h = dt``, ``H`` the tracking horizon and ``L`` the wheel base:

Reference profiles (nuPlan ``tracker_utils``), from the ``M = N - 1`` pose displacements
``d_k = p_{k+1} - p_k`` (heading part wrapped) and ``u_k = (cos psi_k, sin psi_k)``:

    v_k = v_0 + h sum_{j<k} a_j,     min  sum_k |h v_k u_k - d_k^xy|^2 + jerk_penalty sum_j (a_{j+1} - a_j)^2
    kappa_k = kappa_0 + h sum_{j<k} r_j,
                                     min  sum_k (h v_k kappa_k - d_k^psi)^2 + curvature_rate_penalty sum_j r_j^2
                                          + 1e-10 kappa_0^2

nuPlan solves these in the unknowns (v_0, a) and (kappa_0, r) with dense pseudo-inverses. The maps to the
profile values are invertible (a_j = (v_{j+1} - v_j) / h, r_j likewise), so solving for the profiles
directly gives the same minimisers with banded normal matrices: one pentadiagonal matrix shared by all
rows (|u_k| = 1) for the velocities and one tridiagonal matrix per row for the curvatures, both symmetric
positive definite and solved by banded elimination without pivoting.

The profiles have M samples (times 0 .. M-1); they are padded to N with the last sample, which is
exactly nuPlan's ``np.interp`` clamping beyond the last profile time.

Control law at reference index t (indices clamp to N - 1):

    stop mode, if v_ref <= stopping_velocity and v_0 <= stopping_velocity, v_ref = v_profile[t + H]:
        a = -k_p (v_0 - v_ref),  delta_dot = 0
    longitudinal one-step LQR on v_H = v_0 + (H h) a:
        a = -(H h) q_lon (v_0 - v_ref) / ((H h)^2 q_lon + r_lon)
    lateral, state z = [e_lat, e_psi, delta] relative to reference pose t, with v_k = v_0 + k h a and
    kappa_k = kappa_profile[t + k] for k = 0 .. H-1 (Euler, time varying):
        z_{k+1} = A_k z_k + g_k + b u,   A_k = I + v_k h E_01 + (v_k h / L) E_12,
        g_k = -v_k kappa_k h e_1,        b = h e_2
    composed over the horizon (nuPlan's recursion A <- A_k A, B <- A_k B + b, g <- A_k g + g_k) into
        z_H = A z_0 + g + B u,  err = A z_0 + g with err_1, err_2 wrapped,
        u = -(B^T Q_lat err) / (B^T Q_lat B + r_lat).

The unit upper-triangular A_k compose in closed form (E_01 E_12 = E_02, E_12 E_01 = 0), so the horizon
is a few running sums over k.

The planners track small batches (1-30 references, 1-80 steps), where numpy would spend its time in call
overhead, so the fit, the control law and the closed loop are numba kernels working row by row on scalars
(``@njit(cache=True)``, serial: the planner shares a 2-core machine with the simulator); the public functions
check and convert their inputs and call them. The closed loop steps the bicycle kernel of
``interact.core.dynamics``, the one ``step`` runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from interact.core.dynamics import STATE_DIM, StateIndex, _Bicycle, _bicycle, _bicycle_step, _kernel_array, _wrap
from interact.core.timing import DT
from interact.core.types import VehicleParams

INITIAL_CURVATURE_PENALTY = 1e-10
"""Weight on kappa_0^2 in the curvature fit (nuPlan ``tracker_utils``): keeps the normal matrix positive
definite when the reference stands still (the kappa_0 column of the design matrix is then zero)."""


@dataclass(frozen=True)
class LQRConfig:
    """Tracker parameters; defaults are nuPlan's ``lqr_tracker.yaml`` (REFERENCE §2.3)."""

    q_longitudinal: float = 10.0
    """Weight on the speed error at the horizon (nuPlan ``q_longitudinal: [10.0]``)."""
    r_longitudinal: float = 1.0
    """Weight on the acceleration command (nuPlan ``r_longitudinal: [1.0]``)."""
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    """Weights on (lateral error, heading error, steering angle) at the horizon (nuPlan ``q_lateral``)."""
    r_lateral: float = 1.0
    """Weight on the steering-rate command (nuPlan ``r_lateral: [1.0]``)."""
    tracking_horizon: int = 10
    """H: steps of the one-step LQR look-ahead (nuPlan ``tracking_horizon: 10``)."""
    jerk_penalty: float = 1e-4
    """Regulariser on acceleration differences in the velocity fit (nuPlan ``jerk_penalty``)."""
    curvature_rate_penalty: float = 1e-2
    """Regulariser on curvature rate in the curvature fit (nuPlan ``curvature_rate_penalty``)."""
    stopping_proportional_gain: float = 0.5
    """k_p of the stop-mode speed P-controller [1/s] (nuPlan ``stopping_proportional_gain``)."""
    stopping_velocity: float = 0.2
    """Speed [m/s] at or below which (reference and ego) stop mode engages (nuPlan ``stopping_velocity``)."""

    def __post_init__(self) -> None:
        if self.tracking_horizon < 2:
            raise ValueError(f"tracking_horizon must be > 1, got {self.tracking_horizon}")
        if self.jerk_penalty <= 0.0 or self.curvature_rate_penalty <= 0.0:
            raise ValueError(
                f"jerk_penalty and curvature_rate_penalty must be > 0, got {self.jerk_penalty}, "
                f"{self.curvature_rate_penalty}"
            )
        if self.r_longitudinal <= 0.0 or self.r_lateral <= 0.0:
            raise ValueError(f"r weights must be > 0, got {self.r_longitudinal}, {self.r_lateral}")


class _Gains(NamedTuple):
    """Scalars of the control-law kernel: ``LQRConfig``, the wheel base and dt as a numba-friendly record."""

    q_longitudinal: float
    r_longitudinal: float
    q_lateral_0: float
    """q_lateral = (q_lateral_0, q_lateral_1, q_lateral_2): lateral error, heading error, steering angle."""
    q_lateral_1: float
    q_lateral_2: float
    r_lateral: float
    tracking_horizon: int
    stopping_proportional_gain: float
    stopping_velocity: float
    wheel_base: float
    """L [m]."""
    dt: float
    """h [s]."""


def _gains(config: LQRConfig, params: VehicleParams, dt: float) -> _Gains:
    """The kernel record of ``config`` with the wheel base of ``params`` and time step ``dt`` [s]."""
    q0, q1, q2 = (float(q) for q in config.q_lateral)
    return _Gains(
        float(config.q_longitudinal), float(config.r_longitudinal), q0, q1, q2, float(config.r_lateral),
        int(config.tracking_horizon), float(config.stopping_proportional_gain), float(config.stopping_velocity),
        float(params.wheel_base), float(dt),
    )


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 2:
        raise ValueError(f"reference poses must have shape (B, N >= 2, 3), got {poses.shape}")
    return _kernel_array(poses)


@njit(cache=True)
def _add_difference_gram(band: np.ndarray, stencil: np.ndarray, weight: float) -> None:
    """band += weight * D^T D for the difference operator D whose rows are ``stencil`` at columns j .. j + p.

    ``band`` (p + 1, M) stores a symmetric banded matrix by its upper diagonals: band[k, i] = A[i, i + k].
    """
    p, m = len(stencil) - 1, band.shape[1]
    for j in range(m - p):
        for i in range(p + 1):
            for k in range(p + 1 - i):
                band[k, j + i] += weight * stencil[i] * stencil[i + k]


@njit(cache=True)
def _solve_spd_banded(band: np.ndarray, rhs: np.ndarray) -> None:
    """Solve A x = rhs in place (rhs becomes x, band is overwritten) for a symmetric positive definite A in the
    upper band storage of ``_add_difference_gram``, by Gaussian elimination without pivoting (stable for SPD).

    On the tridiagonal curvature systems (diagonally dominant) this is operation for operation LAPACK's gtsv,
    which never pivots there.
    """
    p, m = band.shape[0] - 1, band.shape[1]
    for i in range(m):
        for k in range(1, min(p, m - 1 - i) + 1):
            factor = band[k, i] / band[0, i]  # L[i + k, i], the lower entry being the upper one by symmetry
            for j in range(k, min(p, m - 1 - i) + 1):
                band[j - k, i + k] -= factor * band[j, i]
            rhs[i + k] -= factor * rhs[i]
    for i in range(m - 1, -1, -1):
        x = rhs[i]
        for k in range(1, min(p, m - 1 - i) + 1):
            x -= band[k, i] * rhs[i + k]
        rhs[i] = x / band[0, i]


@njit(cache=True)
def _fit_profiles(
    poses: np.ndarray, dt: float, jerk_penalty: float, curvature_rate_penalty: float
) -> tuple[np.ndarray, np.ndarray]:
    """``reference_profiles`` for C-contiguous poses (B, N, 3): velocity (B, N), curvature (B, N)."""
    batch, n = poses.shape[:2]
    m = n - 1
    velocity = np.empty((batch, n))
    curvature = np.empty((batch, n))
    # Velocity: (h^2 I + jerk_penalty / h^2 D2^T D2) v = h (u_k . d_k), one matrix for all rows (|u_k| = 1);
    # D2 is the (M-2, M) second difference, a_{j+1} - a_j = (D2 v)_j / h.
    normal_v = np.zeros((3, m))
    _add_difference_gram(normal_v, np.array([1.0, -2.0, 1.0]), jerk_penalty / dt**2)
    normal_v[0] += dt**2
    # Curvature: (diag(h^2 v^2) + curvature_rate_penalty / h^2 D1^T D1 + 1e-10 e_0 e_0^T) kappa = h v psi with
    # D1 the first difference, r_j = (D1 kappa)_j / h; tridiagonal, one per row.
    rate_gram = np.zeros((2, m))
    _add_difference_gram(rate_gram, np.array([-1.0, 1.0]), curvature_rate_penalty / dt**2)
    band_v, band_k = np.empty((3, m)), np.empty((2, m))
    v, psi = np.empty(m), np.empty(m)
    for b in range(batch):
        for k in range(m):
            heading = poses[b, k, 2]
            dx, dy = poses[b, k + 1, 0] - poses[b, k, 0], poses[b, k + 1, 1] - poses[b, k, 1]
            v[k] = dt * (dx * np.cos(heading) + dy * np.sin(heading))
            psi[k] = _wrap(poses[b, k + 1, 2] - heading)
        band_v[:] = normal_v  # factorised again per row: O(M), no dearer than applying a stored factor
        _solve_spd_banded(band_v, v)
        band_k[:] = rate_gram
        for k in range(m):
            band_k[0, k] += dt**2 * v[k] ** 2
            psi[k] *= dt * v[k]
        band_k[0, 0] += INITIAL_CURVATURE_PENALTY
        _solve_spd_banded(band_k, psi)
        velocity[b, :m], curvature[b, :m] = v, psi
        velocity[b, m], curvature[b, m] = v[m - 1], psi[m - 1]
    return velocity, curvature


def reference_profiles(
    poses: np.ndarray, dt: float = DT, config: LQRConfig = LQRConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (B, N) and curvature (B, N) profiles of reference rear-axle poses (B, N, 3) by nuPlan's
    regularised least squares (jerk / curvature-rate penalties). Batched over B.

    Args:
        poses: (B, N, 3) rear-axle x [m], y [m], heading [rad] at ``dt`` [s], N >= 2.
    Returns:
        velocity [m/s] and curvature [1/m], each (B, N); sample k belongs to time k * dt, the last
        sample repeats the one before it (nuPlan clamps beyond its N - 1 fitted samples).
    """
    return _fit_profiles(_check_poses(poses), float(dt), float(config.jerk_penalty),
                         float(config.curvature_rate_penalty))


@njit(cache=True)
def _command(
    state: np.ndarray, velocity: np.ndarray, curvature: np.ndarray, poses: np.ndarray, t: int, g: _Gains
) -> tuple[float, float]:
    """The module docstring's control law for one row: (acceleration [m/s^2], steering rate [rad/s]) of state
    (7,) at reference index t, with the row's profiles (N,) and poses (N, 3)."""
    n, horizon, h = velocity.shape[0], g.tracking_horizon, g.dt
    v0 = state[StateIndex.SPEED]
    v_ref = velocity[min(t + horizon, n - 1)]
    if v_ref <= g.stopping_velocity and v0 <= g.stopping_velocity:
        return -g.stopping_proportional_gain * (v0 - v_ref), 0.0

    # Longitudinal: one-step LQR on v_H = v_0 + (H h) a.
    b_lon = horizon * h
    accel = -b_lon * g.q_longitudinal * (v0 - v_ref) / (b_lon**2 * g.q_longitudinal + g.r_longitudinal)

    # Lateral error state in the frame of the reference pose.
    ref = poses[min(t, n - 1)]
    dx, dy = state[StateIndex.X] - ref[0], state[StateIndex.Y] - ref[1]
    e_lat = -dx * np.sin(ref[2]) + dy * np.cos(ref[2])
    e_psi = _wrap(state[StateIndex.HEADING] - ref[2])
    delta = state[StateIndex.STEER]

    # Horizon composition. With a_k = v_k h (so A_k[0, 1] = a_k, A_k[1, 2] = a_k / L) and c_k = g_k[1]:
    #   A = [[1, sum_k a_k, sum_{i<j} a_j a_i / L], [0, 1, sum_k a_k / L], [0, 0, 1]],
    #   g = [sum_{i<j} a_j c_i, sum_k c_k, 0],   B = h [sum_{i<j} a_j i a_i / L, sum_k k a_k / L, H].
    # The double sums take the running (exclusive) sums before step k is added.
    sum_a = sum_c = sum_ka = pair_aa = pair_ac = pair_aka = 0.0
    for k in range(horizon):
        a = h * (v0 + (h * k) * accel)
        c = -a * curvature[min(t + k, n - 1)]
        pair_aa += a * sum_a
        pair_ac += a * sum_c
        pair_aka += a * sum_ka
        sum_a += a
        sum_c += c
        sum_ka += k * a
    inv_l = 1.0 / g.wheel_base
    err0 = e_lat + sum_a * e_psi + inv_l * pair_aa * delta + pair_ac
    err1 = _wrap(e_psi + inv_l * sum_a * delta + sum_c)
    err2 = _wrap(delta)
    b0 = h * inv_l * pair_aka
    b1 = h * inv_l * sum_ka
    b2 = h * horizon
    steer_rate = -(b0 * g.q_lateral_0 * err0 + b1 * g.q_lateral_1 * err1 + b2 * g.q_lateral_2 * err2) / (
        b0**2 * g.q_lateral_0 + b1**2 * g.q_lateral_1 + b2**2 * g.q_lateral_2 + g.r_lateral
    )
    return accel, steer_rate


@njit(cache=True)
def _commands(
    state: np.ndarray, velocity: np.ndarray, curvature: np.ndarray, poses: np.ndarray, t: int, g: _Gains
) -> np.ndarray:
    """``_command`` for every row: (B, 2)."""
    out = np.empty((state.shape[0], 2))
    for b in range(state.shape[0]):
        out[b, 0], out[b, 1] = _command(state[b], velocity[b], curvature[b], poses[b], t, g)
    return out


def lqr_command(
    state: np.ndarray,
    velocity_profile: np.ndarray,
    curvature_profile: np.ndarray,
    reference_poses: np.ndarray,
    t: int,
    params: VehicleParams,
    config: LQRConfig = LQRConfig(),
    dt: float = DT,
) -> np.ndarray:
    """Control commands (B, 2) = (acceleration, steering rate) for states (B, 7) at reference time index t
    (profiles/poses (B, N, ...) indexed from the reference's time 0; indices beyond N-1 clamp to the last sample).

    Args:
        state: (B, 7) rear-axle states (``StateIndex`` layout).
        velocity_profile, curvature_profile: (B, N) [m/s], [1/m] from ``reference_profiles``.
        reference_poses: (B, N, 3) rear-axle x [m], y [m], heading [rad].
        t: reference index of the current time.
    Returns:
        (B, 2) acceleration [m/s^2] and steering rate [rad/s] commands.
    """
    arrays = (state, velocity_profile, curvature_profile, reference_poses)
    return _commands(*(_kernel_array(a) for a in arrays), int(t), _gains(config, params, dt))


@njit(cache=True)
def _track_rows(
    state0: np.ndarray, poses: np.ndarray, velocity: np.ndarray, curvature: np.ndarray, num_steps: int,
    g: _Gains, bike: _Bicycle,
) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop, row by row: controls (B, T, 2) and states (B, T+1, 7) from state0 (B, 7)."""
    batch = state0.shape[0]
    controls = np.empty((batch, num_steps, 2))
    states = np.empty((batch, num_steps + 1, STATE_DIM))
    for b in range(batch):
        states[b, 0] = state0[b]
        for t in range(num_steps):
            accel, steer_rate = _command(states[b, t], velocity[b], curvature[b], poses[b], t, g)
            controls[b, t, 0], controls[b, t, 1] = accel, steer_rate
            _bicycle_step(states[b, t], accel, steer_rate, states[b, t + 1], bike)
    return controls, states


def track(
    state0: np.ndarray,
    reference_poses: np.ndarray,
    params: VehicleParams,
    config: LQRConfig = LQRConfig(),
    num_steps: int | None = None,
    dt: float = DT,
    lags: bool = False,
    allow_reverse: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop tracking: from state0 (7,) or (B, 7), follow reference rear-axle poses (B, N, 3) at dt whose
    index 0 is the current time, for num_steps (default N-1) steps, propagating with the bicycle model of
    interact.core.dynamics.step(..., lags=lags, allow_reverse=allow_reverse).
    Returns (controls (B, num_steps, 2), states (B, num_steps+1, 7)).

    The profiles are fitted once; step t uses reference index t, so ``dynamics.rollout(state0, controls, params,
    lags=lags, allow_reverse=allow_reverse)`` reproduces ``states``.
    """
    reference_poses = _check_poses(reference_poses)
    batch, n = reference_poses.shape[:2]
    num_steps = n - 1 if num_steps is None else num_steps
    state = np.broadcast_to(np.asarray(state0, dtype=float), (batch, STATE_DIM)).copy()
    velocity, curvature = reference_profiles(reference_poses, dt, config)
    return _track_rows(state, reference_poses, velocity, curvature, int(num_steps), _gains(config, params, dt),
                       _bicycle(params, dt, lags, allow_reverse))
