"""Trust-region iCEM refinement of all anchors in one batch (paper Sec. III-C, Eq. 6-10).

For anchor i with controls u_i^anc and states (x_t^i, y_t^i), maximise

    J_i(u) = S(BM(u), Y_i) - lambda_i / T * sum_{t=1..T} ||(x_t, y_t) - (x_t^i, y_t^i)||        (Eq. 6)

over control sequences u in R^{T x 2} (acceleration, steering rate) with a diagonal Gaussian:

    mu^(0) = u_i^anc,   sigma^(0) = rho (u_max - u_min) / 2                                    (Eq. 7)
    u^(k,j) = clip(mu^(k) + sigma^(k) * eps^(k,j)),  eps ~ unit-variance 1/f^beta noise          (Eq. 8)
    mu^(k+1) = mean(elites),  sigma^(k+1) = std(elites)                                        (Eq. 9)

and return the best sample seen over all iterations, ``tau_i* = BM(u_i*)`` (Eq. 10). The anchor
itself is evaluated first and seeds "best seen", so the refined plan never scores below its anchor.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from interact.core.dynamics import center_xy, rollout
from interact.core.types import VehicleParams
from interact.planning.noise import colored_noise


@dataclass(frozen=True)
class CEMConfig:
    """iCEM settings; defaults are the paper's (Sec. III-C, IV-B)."""

    iterations: int = 10
    """K, CEM iterations per anchor (Sec. IV-B)."""
    population: int = 24
    """P, sampled control sequences per anchor and iteration (Sec. IV-B)."""
    elites: int = 6
    """E, elite set size for the refit, Eq. 9 (Sec. IV-B)."""
    rho: float = 0.15
    """Initial exploration range, sigma0 = rho (u_max - u_min) / 2, Eq. 7 (Sec. III-C)."""
    beta: float = 2.0
    """Colored-noise exponent, PSD ~ 1/f^beta along the horizon (Sec. III-C, following iCEM)."""
    trust_region_weight: float = 0.1
    """lambda of Eq. 6; anchors that collide under their own prediction use 0 (Sec. IV-B)."""
    u_min: tuple[float, float] = (-6.0, -0.8)
    """Lower control bounds: acceleration [m/s^2], steering rate [rad/s] (our choice: the paper
    fixes bounds but not their values; -6 m/s^2 leaves room for emergency braking beyond the
    -4.05 comfort limit, 0.8 rad/s covers urban turns)."""
    u_max: tuple[float, float] = (3.0, 0.8)
    """Upper control bounds: acceleration [m/s^2], steering rate [rad/s] (our choice, see u_min)."""


@dataclass(frozen=True)
class CEMResult:
    """Per anchor (N, ...): best controls (N, T, 2), their states (N, T+1, 7), objective J (N,),
    the anchors' own objective (N,), and the best objective after each iteration (K, N).

    For pictures, the final iteration's samples as box-centre paths ``samples_xy`` (N, P, T+1, 2)
    float32 [m, world frame] and ``elite_mask`` (N, P) bool (its elites); None when K = 0. Kept
    always: one float32 copy of arrays the last iteration computed anyway (~40 kB at the defaults).
    """

    controls: np.ndarray
    states: np.ndarray
    objective: np.ndarray
    anchor_objective: np.ndarray
    history: np.ndarray = field(repr=False)
    samples_xy: np.ndarray | None = field(default=None, repr=False)
    elite_mask: np.ndarray | None = field(default=None, repr=False)


def trust_region_penalty(states: np.ndarray, anchor_states: np.ndarray) -> np.ndarray:
    """(1/T) sum_{t=1..T} ||(x_t, y_t) - (x_t^i, y_t^i)|| for states (N, S, T+1, 7) against
    anchors (N, T+1, 7): (N, S) [m]."""
    diff = states[..., 1:, :2] - anchor_states[:, None, 1:, :2]
    return np.linalg.norm(diff, axis=-1).mean(axis=-1)


def refine(
    state0: np.ndarray,
    anchor_controls: np.ndarray,
    anchor_states: np.ndarray,
    anchor_score: np.ndarray,
    score_fn: Callable[[np.ndarray], np.ndarray],
    trust_weights: np.ndarray,
    vehicle: VehicleParams,
    config: CEMConfig,
    rng: np.random.Generator,
    initial_mean: np.ndarray | None = None,
) -> CEMResult:
    """Run trust-region iCEM for all N anchors at once.

    ``score_fn`` maps states (N, S, T+1, 7) to the score S (N, S), sample row n judged against
    anchor n's prediction; ``anchor_score`` (N,) is S of the anchors themselves (already computed by
    the caller; an anchor's objective is its score, its trust-region penalty being 0).
    ``trust_weights`` (N,) are the lambda_i. ``initial_mean`` (N, T, 2) replaces mu^(0) = u^anc (iCEM's warm
    start from the previous cycle's solution); the trust region and "best seen" still start at the anchor.
    """
    u_min, u_max = np.asarray(config.u_min), np.asarray(config.u_max)
    n_anchor, horizon, _ = anchor_controls.shape
    lam = np.asarray(trust_weights, dtype=float)[:, None]

    def objective(states: np.ndarray) -> np.ndarray:
        return score_fn(states) - lam * trust_region_penalty(states, anchor_states)

    best_u = anchor_controls.copy()
    best_x = anchor_states.copy()
    best_j = np.asarray(anchor_score, dtype=float).copy()
    anchor_j = best_j.copy()
    mean = (anchor_controls if initial_mean is None else np.asarray(initial_mean, dtype=float)).copy()
    std = np.broadcast_to(config.rho * (u_max - u_min) / 2.0, mean.shape).copy()
    history = np.empty((config.iterations, n_anchor))
    rows = np.arange(n_anchor)
    for k in range(config.iterations):
        # Noise is drawn per control dimension along the horizon (time is the last axis).
        eps = colored_noise(config.beta, (n_anchor, config.population, 2, horizon), rng).transpose(0, 1, 3, 2)
        samples = np.clip(mean[:, None] + std[:, None] * eps, u_min, u_max)  # (N, P, T, 2)
        states = rollout(state0, samples, vehicle)
        j = objective(states)
        elite_idx = np.argsort(-j, axis=1)[:, : config.elites]
        elites = np.take_along_axis(samples, elite_idx[:, :, None, None], axis=1)
        mean = elites.mean(axis=1)
        std = elites.std(axis=1)
        top = elite_idx[:, 0]
        improved = j[rows, top] > best_j
        best_j = np.where(improved, j[rows, top], best_j)
        best_u[improved] = samples[rows, top][improved]
        best_x[improved] = states[rows, top][improved]
        history[k] = best_j
    samples_xy = elite_mask = None
    if config.iterations > 0:
        samples_xy = center_xy(states, vehicle).astype(np.float32)
        elite_mask = np.zeros(j.shape, dtype=bool)
        np.put_along_axis(elite_mask, elite_idx, True, axis=1)
    return CEMResult(best_u, best_x, best_j, anchor_j, history, samples_xy, elite_mask)
