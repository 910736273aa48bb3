"""The ``Predictor`` seam: futures of the surrounding agents, one per ego anchor."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from interact.core.timing import DT
from interact.core.types import Scene


@dataclass(frozen=True)
class Prediction:
    """Predicted agent futures per anchor, box centres in the world frame.

    ``xy`` (K, A, F+1, 2) [m], ``heading`` (K, A, F+1) [rad], ``velocity`` (K, A, F+1, 2) [m/s],
    ``valid`` (K, A, F+1) bool; time index 0 is the current step, then F future steps at ``dt``.
    Agent order, sizes and types are those of ``scene.agents``. Arrays may be broadcast views
    (an ego-independent predictor returns one future for all K anchors).
    """

    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    dt: float = DT

    @property
    def num_anchors(self) -> int:
        return self.xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.xy.shape[1]

    @property
    def horizon(self) -> int:
        """Number of future steps F."""
        return self.xy.shape[2] - 1

    def anchor(self, k: int) -> Prediction:
        """The prediction of anchor ``k`` with a leading axis of size 1."""
        sl = slice(k, k + 1)
        return Prediction(self.xy[sl], self.heading[sl], self.velocity[sl], self.valid[sl], self.dt)


class Predictor(Protocol):
    """Given a scene and K ego anchors, return the future of every agent of ``scene.agents`` under
    each anchor. ``anchors`` are rear-axle ego states (K, T+1, 7) (``interact.core.dynamics``),
    ``horizon`` the number of future steps F at DT. Conditioned predictors make agents react to
    each anchor; ego-independent ones return the same future for every anchor."""

    name: str

    def predict(self, scene: Scene, anchors: np.ndarray, horizon: int, rng: np.random.Generator) -> Prediction: ...
