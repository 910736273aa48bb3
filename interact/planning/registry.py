"""Planners and predictors by name: explicit dictionaries, checked when a name is resolved."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.planning.result import Planner
from interact.prediction.base import Predictor
from interact.prediction.constant_velocity import ConstantVelocityPredictor


def _smart(conditioned: bool) -> Callable[[], Predictor]:
    def make() -> Predictor:
        # Imported on use: torch and the checkpoint load only when a learned predictor is asked for.
        from interact.prediction.smart.predictor import SmartPredictor

        return SmartPredictor(conditioned=conditioned)

    return make


PREDICTORS: dict[str, Callable[[], Predictor]] = {
    "cv": ConstantVelocityPredictor,
    "smart": _smart(conditioned=True),
    "smart-uncond": _smart(conditioned=False),
}

PLANNERS = ("interact", "pdm-closed")
"""Planners that plan any scene (``make_planner``)."""

SUMO_DRIVER = "idm"
"""SUMO's own driver as the ego (the reference run of ``interact.sim.engine.expert_run``), under nuPlan's name of
its rule-based baseline; SUMO's default car following is Krauss, not IDM. It exists only in the closed-loop
simulator: the benchmark runs it instead of a planner, so ``make_planner`` refuses it."""

BENCH_PLANNERS = (SUMO_DRIVER, *PLANNERS)
"""The names ``interact bench --planner`` accepts."""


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
    if name == SUMO_DRIVER:
        raise ValueError(f"planner {name!r} is SUMO's own driver: it exists only in the closed-loop simulator "
                         f"(interact bench --planner {name}), not as a scene planner (known: {', '.join(PLANNERS)})")
    raise ValueError(f"unknown planner {name!r} (known: {', '.join(PLANNERS)})")
