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
    Ego-independent: one future, broadcast to all anchors."""

    name = "cv"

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
        dist = speed[:, None] * t[None, :]
        xy = np.stack(
            [x0[:, None] + dist * np.cos(direction)[:, None], y0[:, None] + dist * np.sin(direction)[:, None]], axis=-1
        )
        vel = np.stack([speed * np.cos(direction), speed * np.sin(direction)], axis=-1)
        shape = (a.num, horizon + 1)
        valid = np.broadcast_to(a.valid[:, -1:], shape)
        return Prediction(
            xy=np.broadcast_to(xy, (num_anchors,) + xy.shape),
            heading=np.broadcast_to(h0[:, None], (num_anchors,) + shape),
            velocity=np.broadcast_to(vel[:, None, :], (num_anchors,) + shape + (2,)),
            valid=np.broadcast_to(valid, (num_anchors,) + shape),
        )
