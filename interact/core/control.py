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
rows (|u_k| = 1) for the velocities and one tridiagonal matrix per row for the curvatures.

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
is a few cumulative sums over a (B, H) array; the only Python loop in ``track`` is over time steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_banded

from interact.core.dynamics import STATE_DIM, StateIndex, step
from interact.core.geometry import wrap_angle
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


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 2:
        raise ValueError(f"reference poses must have shape (B, N >= 2, 3), got {poses.shape}")
    return poses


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
    poses = _check_poses(poses)
    disp = np.diff(poses, axis=1)  # (B, M, 3)
    batch, m = disp.shape[:2]
    heading = poses[:, :-1, 2]

    # Velocity: normal equations (h^2 I + jerk_penalty / h^2 D2^T D2) v = h (u_k . d_k), one matrix for all
    # rows (|u_k| = 1); D2 is the (M-2, M) second difference, a_{j+1} - a_j = (D2 v)_j / h.
    along = disp[..., 0] * np.cos(heading) + disp[..., 1] * np.sin(heading)  # (B, M)
    second = np.diff(np.eye(m), n=2, axis=0)
    normal_v = dt**2 * np.eye(m) + config.jerk_penalty / dt**2 * second.T @ second
    velocity = np.linalg.solve(normal_v, dt * along.T).T  # (B, M)

    # Curvature: (diag(h^2 v^2) + curvature_rate_penalty / h^2 D1^T D1 + 1e-10 e_0 e_0^T) kappa = h v psi
    # with D1 the first difference, r_j = (D1 kappa)_j / h. Tridiagonal per row; the B systems are stacked
    # into one block-diagonal band so that a single banded solve handles the whole batch.
    rate_weight = config.curvature_rate_penalty / dt**2
    links = np.zeros(m)  # how many difference terms each kappa_k takes part in
    links[:-1] += 1.0
    links[1:] += 1.0
    diag = dt**2 * velocity**2 + rate_weight * links
    diag[:, 0] += INITIAL_CURVATURE_PENALTY
    off = np.full((batch, m), -rate_weight)
    off[:, -1] = 0.0  # no coupling between consecutive rows' systems
    band = np.zeros((3, batch * m))
    band[0, 1:] = off.ravel()[:-1]
    band[1] = diag.ravel()
    band[2, :-1] = off.ravel()[:-1]
    rhs_k = dt * velocity * wrap_angle(disp[..., 2])
    curvature = solve_banded((1, 1), band, rhs_k.ravel()).reshape(batch, m)

    return np.concatenate([velocity, velocity[:, -1:]], 1), np.concatenate([curvature, curvature[:, -1:]], 1)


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
    n = velocity_profile.shape[-1]
    horizon = config.tracking_horizon
    k = np.arange(horizon)
    ref = reference_poses[:, min(t, n - 1)]  # (B, 3)
    v0 = state[:, StateIndex.SPEED]
    v_ref = velocity_profile[:, min(t + horizon, n - 1)]
    kappa = curvature_profile[:, np.minimum(t + k, n - 1)]  # (B, H)

    # Longitudinal: one-step LQR on v_H = v_0 + (H h) a.
    b_lon = horizon * dt
    accel = -b_lon * config.q_longitudinal * (v0 - v_ref) / (b_lon**2 * config.q_longitudinal + config.r_longitudinal)

    # Lateral error state in the frame of the reference pose.
    dx, dy = state[:, StateIndex.X] - ref[:, 0], state[:, StateIndex.Y] - ref[:, 1]
    cos_r, sin_r = np.cos(ref[:, 2]), np.sin(ref[:, 2])
    e_lat = -dx * sin_r + dy * cos_r
    e_psi = wrap_angle(state[:, StateIndex.HEADING] - ref[:, 2])
    delta = state[:, StateIndex.STEER]

    # Horizon composition. With a_k = v_k h (so A_k[0, 1] = a_k, A_k[1, 2] = a_k / L) and c_k = g_k[1]:
    #   A = [[1, sum_k a_k, sum_{i<j} a_j a_i / L], [0, 1, sum_k a_k / L], [0, 0, 1]],
    #   g = [sum_{i<j} a_j c_i, sum_k c_k, 0],   B = h [sum_{i<j} a_j i a_i / L, sum_k k a_k / L, H].
    a = dt * (v0[:, None] + (dt * k) * accel[:, None])  # (B, H)
    c = -a * kappa
    ka = k * a
    inv_l = 1.0 / params.wheel_base
    sum_a = a.sum(axis=1)
    # Exclusive prefix sums (sum over i < j) make the double sums single ones.
    pair_aa = (a * (np.cumsum(a, axis=1) - a)).sum(axis=1)
    pair_ac = (a * (np.cumsum(c, axis=1) - c)).sum(axis=1)
    pair_aka = (a * (np.cumsum(ka, axis=1) - ka)).sum(axis=1)
    err0 = e_lat + sum_a * e_psi + inv_l * pair_aa * delta + pair_ac
    err1 = wrap_angle(e_psi + inv_l * sum_a * delta + c.sum(axis=1))
    err2 = wrap_angle(delta)
    b0 = dt * inv_l * pair_aka
    b1 = dt * inv_l * ka.sum(axis=1)
    b2 = dt * horizon
    q0, q1, q2 = config.q_lateral
    steer_rate = -(b0 * q0 * err0 + b1 * q1 * err1 + b2 * q2 * err2) / (
        b0**2 * q0 + b1**2 * q1 + b2**2 * q2 + config.r_lateral
    )

    stop = (v_ref <= config.stopping_velocity) & (v0 <= config.stopping_velocity)
    accel = np.where(stop, -config.stopping_proportional_gain * (v0 - v_ref), accel)
    steer_rate = np.where(stop, 0.0, steer_rate)
    return np.stack([accel, steer_rate], axis=-1)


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
    index 0 is the current time, for num_steps (default N-1) steps, propagating with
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
    controls = np.empty((batch, num_steps, 2))
    states = np.empty((batch, num_steps + 1, STATE_DIM))
    states[:, 0] = state
    for t in range(num_steps):
        controls[:, t] = lqr_command(state, velocity, curvature, reference_poses, t, params, config, dt)
        state = step(state, controls[:, t], params, dt, lags=lags, allow_reverse=allow_reverse)
        states[:, t + 1] = state
    return controls, states
