"""nuPlan's ``ego_is_comfortable`` signals of an executed ego trajectory (REFERENCE §3.4, §1.8 notes), batched.

One definition for the closed-loop metric (``interact.sim.metrics``, over a whole run) and for INTERACT's selection
(over the ego's recent past joined to an executed candidate), so the planner judges comfort exactly as it is scored.

From rear-axle states (..., N, 7) at dt (``interact.core.dynamics.StateIndex``):

* centre longitudinal acceleration a_x = a + d (ω² + α), d = rear axle -> centre, ω the yaw rate, α = dω/dt
  (nuPlan's ``center_acceleration_2d`` shifts the x component only); the lateral one is the rear axle's, 0 in the
  kinematic state layout;
* accelerations SG(poly 2, window 8); jerks SG'(poly 2, window 15) of the smoothed |a| (jerk magnitude) and of the
  smoothed a_x (longitudinal jerk); yaw rate / acceleration SG' (poly 2) / SG'' (poly 3) of the unwrapped heading,
  window 5; every stage rounded to 8 decimals; windows capped at the signal length (Savitzky-Golay, mode 'interp').

Comfortable iff every signal stays strictly within ``COMFORT_BOUNDS``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from interact.core.dynamics import StateIndex

COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "jerk_magnitude": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
}
"""Strict bounds [m/s^2, m/s^3, rad/s, rad/s^2] of ego_is_comfortable (§3.4, §1.8)."""
ACCEL_WINDOW, JERK_WINDOW, YAW_WINDOW, COMFORT_DECIMALS = 8, 15, 5, 8
"""Savitzky-Golay windows [steps] of nuPlan's state extractors and their rounding (§1.8 notes)."""


@lru_cache(maxsize=256)
def _savgol_matrix(length: int, window: int, polyorder: int, deriv: int, dt: float) -> np.ndarray:
    """(N, N) the Savitzky-Golay filter of signals of length N as one matrix M, applied as ``signal @ M`` (row j of
    M is the response to a unit impulse at sample j): the filter (interior convolution and 'interp' edge fits) is
    linear in the signal, so filtering the identity gives it. Cached: the selection filters
    the same lengths every cycle, and one matrix product is ~20x faster than ``savgol_filter``'s edge fits."""
    matrix = savgol_filter(np.eye(length), window, polyorder, deriv=deriv, delta=dt, axis=-1)
    matrix.setflags(write=False)
    return matrix


def _savgol(signal: np.ndarray, window: int, polyorder: int, deriv: int, dt: float) -> np.ndarray:
    # nuPlan caps the window at the signal length; a window must exceed the polynomial order.
    window = min(window, signal.shape[-1])
    if window <= polyorder:
        return np.zeros_like(signal) if deriv else signal
    matrix = _savgol_matrix(signal.shape[-1], window, polyorder, deriv, float(dt))
    return np.round(signal @ matrix, COMFORT_DECIMALS)


def comfort_signals(states: np.ndarray, dt: float, rear_axle_to_center: float) -> dict[str, np.ndarray]:
    """The six signals (..., N) of rear-axle states (..., N, 7) at ``dt`` [s] (module docstring)."""
    accel = states[..., StateIndex.ACCEL]
    omega = states[..., StateIndex.YAW_RATE]
    alpha = np.gradient(omega, dt, axis=-1) if omega.shape[-1] > 1 else np.zeros_like(omega)
    ax_centre = accel + rear_axle_to_center * (omega**2 + alpha)
    lon = _savgol(ax_centre, ACCEL_WINDOW, 2, 0, dt)
    magnitude = _savgol(np.abs(accel), ACCEL_WINDOW, 2, 0, dt)
    heading = np.unwrap(states[..., StateIndex.HEADING], axis=-1)
    return {
        "lon_accel": lon,
        "lat_accel": np.zeros_like(lon),
        "jerk_magnitude": _savgol(magnitude, JERK_WINDOW, 2, 1, dt),
        "lon_jerk": _savgol(lon, JERK_WINDOW, 2, 1, dt),
        "yaw_rate": _savgol(heading, YAW_WINDOW, 2, 1, dt),
        "yaw_accel": _savgol(heading, YAW_WINDOW, 3, 2, dt),
    }


def comfortable(states: np.ndarray, dt: float, rear_axle_to_center: float, first: int = 0,
                last: int | None = None) -> np.ndarray:
    """(...) bool: every signal of ``states`` (..., N, 7) strictly within its bound at samples ``first:last``
    (a caller judging a window of a longer trajectory leaves out the samples the filters see only one side of)."""
    ok = np.ones(states.shape[:-2], dtype=bool)
    for name, signal in comfort_signals(states, dt, rear_axle_to_center).items():
        lo, hi = COMFORT_BOUNDS[name]
        window = signal[..., first:last]
        ok &= (window.min(axis=-1) > lo) & (window.max(axis=-1) < hi)
    return ok
