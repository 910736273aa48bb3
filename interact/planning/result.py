"""What a planner returns, and the ``Planner`` seam."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from interact.core.types import Scene, Trajectory
from interact.prediction.base import Prediction


@dataclass(frozen=True)
class PlanResult:
    """One planning cycle's output and everything it considered.

    ``trajectory``: the plan to execute, rear-axle poses at DT including t = 0, 8 s long (80 steps)
    so a tracker always has a reference. ``anchors`` (K, T+1, 7) and ``refined`` (K, T+1, 7) are
    ego state arrays (``interact.core.dynamics.StateIndex``); ``predictions`` the per-anchor agent
    futures; ``scores`` maps each score term name to its per-anchor values (K,) for the plans
    that were compared in the final selection; ``selected`` indexes the chosen anchor.
    ``timings_ms`` per stage; ``fell_back`` is True when the planner failed internally and the
    trajectory is the controlled-braking fallback (``error`` then says why). ``extras`` holds what a planner
    adds for inspection and pictures; INTERACT's include ``cem_samples_xy`` (K, P, T+1, 2) float32, the final
    CEM iteration's samples as box-centre paths [m, world frame], and ``cem_elite_mask`` (K, P) bool (None
    without refinement).
    """

    trajectory: Trajectory
    selected: int
    anchors: np.ndarray
    refined: np.ndarray
    predictions: Prediction | None
    scores: dict[str, np.ndarray]
    timings_ms: dict[str, float]
    fell_back: bool = False
    error: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)


class Planner(Protocol):
    """A planner maps a validated scene to a plan; for a valid scene it never raises."""

    name: str

    def plan(self, scene: Scene) -> PlanResult: ...
