"""Planners and predictors by name: explicit dictionaries, checked when a name is resolved."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.planning.result import Planner
from interact.prediction.base import Predictor
from interact.prediction.constant_velocity import ConstantVelocityPredictor

PREDICTORS: dict[str, Callable[[], Predictor]] = {
    "cv": ConstantVelocityPredictor,
}

PLANNERS = ("interact", "pdm-closed")


def make_predictor(name: str) -> Predictor:
    if name not in PREDICTORS:
        raise ValueError(f"unknown predictor {name!r} (known: {', '.join(PREDICTORS)})")
    return PREDICTORS[name]()


def make_planner(name: str, predictor: str = "cv", seed: int = 0, config: InteractConfig | None = None) -> Planner:
    """A planner by name. ``predictor`` and ``seed`` apply to INTERACT (PDM-Closed is deterministic
    and always uses its constant-velocity forecast)."""
    if name == "interact":
        cfg = replace(config or InteractConfig(), seed=seed)
        return InteractPlanner(cfg, predictor=make_predictor(predictor))
    if name == "pdm-closed":
        return PDMClosedPlanner()
    raise ValueError(f"unknown planner {name!r} (known: {', '.join(PLANNERS)})")
