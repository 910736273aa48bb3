"""Constant-velocity forecast as PDM uses it (REFERENCE §2.6)."""

from __future__ import annotations

import numpy as np

from interact.core.geometry import wrap_angle
from interact.core.timing import DT
from interact.core.types import AgentType, Scene
from interact.prediction.base import Prediction


class ConstantVelocityPredictor:
    """Every box moves along its own heading at its current speed, ``c_t = c_0 + |v| (cos psi',
    sin psi') t``, where ``psi'`` is the box heading flipped by pi when the velocity points backwards
    (|heading - atan2(vy, vx)| >= pi/2). No rotation, no map following; static objects stay.
    Ego-independent: one future, broadcast to all anchors.

    ``keep_braking`` (not PDM's; INTERACT's safety forecast): an agent ahead of the ego in its lane (centre
    ``0 < x`` and ``|y| < ahead_half_width`` in the ego's rear-axle frame) whose speed fell by more than
    ``min_decel`` [m/s^2] over the last ``decel_window`` history steps keeps that deceleration a < 0 until it
    stands or for ``brake_duration`` [s], whichever comes first, then keeps its speed:
    ``t' = min(t, t_b)``, ``t_b = min(-|v| / a, brake_duration)``,
    ``d(t) = |v| t' + a t'^2 / 2 + (|v| + a t_b)(t - t')``.
    With ``beside_half_width`` > 0, also the same-direction agents (heading within 45 deg of the ego's) beside the
    ego or ahead of it in the neighbour lanes (``x > beside_from``, ``|y| < beside_half_width``): a car in the
    target lane that brakes to a stop alongside the ego is a box the ego must not steer into, where constant
    velocity moves it on and out of the way (tune lane change s2011: the ego crept into the side of a car that
    had stopped to let it in). Only for a while, as a brief touch of the brakes is no stop (the next cycle sees
    a lasting one again); the first version, which extrapolated every braking agent to a stop, blocked merges
    behind cars that slowed to let the ego in."""

    name = "cv"

    def __init__(self, keep_braking: bool = False, decel_window: int = 5, min_decel: float = 0.5,
                 ahead_half_width: float = 2.0, brake_duration: float = 2.0, beside_half_width: float = 0.0,
                 beside_from: float = -5.0):
        self.keep_braking = keep_braking
        self.decel_window = decel_window
        self.min_decel = min_decel
        self.ahead_half_width = ahead_half_width
        self.brake_duration = brake_duration
        self.beside_half_width = beside_half_width
        self.beside_from = beside_from

    def braking(self, scene: Scene) -> np.ndarray:
        """(A,) the deceleration a <= 0 [m/s^2] each agent keeps (0 unless ``keep_braking`` and braking now)."""
        a = scene.agents
        k = min(self.decel_window, a.history_len - 1)
        if not self.keep_braking or k < 1 or a.num == 0:
            return np.zeros(a.num)
        speed = np.hypot(a.vx, a.vy)
        rate = (speed[:, -1] - speed[:, -1 - k]) / (k * DT)
        ego = scene.ego
        dx, dy = a.x[:, -1] - ego.x, a.y[:, -1] - ego.y
        lon = dx * np.cos(ego.heading) + dy * np.sin(ego.heading)
        lat = -dx * np.sin(ego.heading) + dy * np.cos(ego.heading)
        ok = a.valid[:, -1] & a.valid[:, -1 - k] & (a.types != AgentType.STATIC)
        leader = (lon > 0.0) & (np.abs(lat) < self.ahead_half_width)
        same_direction = np.cos(a.heading[:, -1] - ego.heading) > np.cos(0.25 * np.pi)
        beside = (lon > self.beside_from) & (np.abs(lat) < self.beside_half_width) & same_direction
        ok &= leader | beside
        return np.where(ok & (rate < -self.min_decel), rate, 0.0)

    def predict(
        self, scene: Scene, anchors: np.ndarray, horizon: int, rng: np.random.Generator | None = None
    ) -> Prediction:
        a = scene.agents
        num_anchors = anchors.shape[0]
        x0, y0, h0 = a.x[:, -1], a.y[:, -1], a.heading[:, -1]
        vx, vy = a.vx[:, -1], a.vy[:, -1]
        speed = np.hypot(vx, vy)
        speed = np.where(a.types == AgentType.STATIC, 0.0, speed)
        backwards = np.abs(wrap_angle(h0 - np.arctan2(vy, vx))) >= 0.5 * np.pi
        direction = np.where(backwards & (speed > 0), wrap_angle(h0 + np.pi), h0)
        t = np.arange(horizon + 1) * DT
        decel = self.braking(scene)[:, None]  # (A, 1), 0 for constant velocity
        t_brake = np.where(decel < 0.0, np.minimum(speed[:, None] / np.maximum(-decel, 1e-9), self.brake_duration),
                           0.0)
        braking = np.minimum(t[None, :], t_brake)
        after = speed[:, None] + decel * t_brake  # the speed it keeps once braking ends
        dist = speed[:, None] * braking + 0.5 * decel * braking**2 + after * (t[None, :] - braking)
        xy = np.stack(
            [x0[:, None] + dist * np.cos(direction)[:, None], y0[:, None] + dist * np.sin(direction)[:, None]], axis=-1
        )
        speed_t = speed[:, None] + decel * braking  # (A, F+1)
        vel = np.stack([speed_t * np.cos(direction)[:, None], speed_t * np.sin(direction)[:, None]], axis=-1)
        shape = (a.num, horizon + 1)
        valid = np.broadcast_to(a.valid[:, -1:], shape)
        return Prediction(
            xy=np.broadcast_to(xy, (num_anchors,) + xy.shape),
            heading=np.broadcast_to(h0[:, None], (num_anchors,) + shape),
            velocity=np.broadcast_to(vel, (num_anchors,) + shape + (2,)),
            valid=np.broadcast_to(valid, (num_anchors,) + shape),
        )
