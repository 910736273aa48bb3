"""Planner latency on the reference scene, with PDM-Closed measured in the same process.

Runs of the planner under test and of PDM-Closed are interleaved, so both see the same machine
load; medians and 95th percentiles are reported per stage, plus the ratio of the medians, on the scene
and on a crowded one (``crowded_scene``: the 40 agents in range of the cycle and predictor budgets,
keys ``crowded_*``). With the learned predictor, its per-token cost (``prediction_latency``) too.
"""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from interact.core.types import Scene
from interact.planning.registry import make_planner
from interact.scenes.synthetic import RoadSpec, dense_traffic_scene


def crowded_scene() -> Scene:
    """45 agents on a 4-lane road with 7-12 m gaps, 39 of them within the learned predictor's 80 m agent
    radius: with the ego, the 40 rolled agents of the predictor's latency budget."""
    return dense_traffic_scene(seed=2, spec=RoadSpec(num_lanes=4, length=180.0), ego_s=90.0, gap_range=(7.0, 12.0))


def learned_prediction_latency(planner, scene: Scene, repeat: int, prefix: str = "") -> dict:
    """The learned predictor's ``prediction_latency`` figures on ``scene`` for the anchors the planner generates
    there (medians over ``repeat`` calls): per token step, the model-step tokens, prefill, scene-to-tokens, the
    whole call, and the rolled agent and anchor counts."""
    from interact.prediction.smart.predictor import prediction_latency

    anchors = planner.plan(scene).anchors
    out = prediction_latency(planner.predictor, scene, anchors, repeat=repeat)
    return {f"{prefix}prediction_ms_per_token": out["prediction_ms_per_token"],
            f"{prefix}prediction_step_ms": out["step_ms"], f"{prefix}prediction_prefill_ms": out["prefill_ms"],
            f"{prefix}prediction_context_ms": out["context_ms"], f"{prefix}prediction_call_ms": out["prediction_ms"],
            f"{prefix}prediction_num_agents": out["num_agents"], f"{prefix}prediction_num_anchors": out["num_anchors"]}


def measure_latency(
    scene: Scene, planner: str = "interact", predictor: str = "cv", repeat: int = 30, warmup: int = 3,
    seed: int = 0, progress: bool = True,
) -> dict:
    """Per-stage median / p95 [ms] of ``planner`` and PDM-Closed's median on ``scene``; the same cycle on the
    crowded 40-agent scene (``crowded_*``: the cycle budget's agent count); with the learned predictor its
    per-token figures on both."""
    under_test = make_planner(planner, predictor=predictor, seed=seed)
    baseline = make_planner("pdm-closed")
    out: dict = {"planner": planner, "predictor": predictor, "repeat": repeat, "num_agents": scene.agents.num}
    crowded = crowded_scene()
    out.update(_cycle_latency(under_test, baseline, scene, repeat, warmup, progress))
    out["crowded_num_agents"] = crowded.agents.num
    out.update({f"crowded_{k}": v for k, v in
                _cycle_latency(under_test, baseline, crowded, repeat, warmup, progress).items()})
    if predictor.startswith("smart"):
        out.update(learned_prediction_latency(under_test, scene, repeat))
        out.update(learned_prediction_latency(under_test, crowded, repeat, prefix="crowded_"))
    return out


def _cycle_latency(under_test, baseline, scene: Scene, repeat: int, warmup: int, progress: bool) -> dict:
    """Stage medians / p95 of ``under_test`` and wall medians of both planners, runs interleaved."""
    for _ in range(warmup):
        under_test.plan(scene)
        baseline.plan(scene)
    stages: dict[str, list[float]] = {}
    wall, base_wall = [], []
    fallbacks = 0
    for _ in tqdm(range(repeat), desc=f"latency ({scene.agents.num} agents)", disable=not progress, leave=False):
        t = time.perf_counter()
        result = under_test.plan(scene)
        wall.append(1e3 * (time.perf_counter() - t))
        fallbacks += int(result.fell_back)
        for name, value in result.timings_ms.items():
            stages.setdefault(name, []).append(value)
        t = time.perf_counter()
        baseline.plan(scene)
        base_wall.append(1e3 * (time.perf_counter() - t))
    out: dict = {}
    for name, values in stages.items():
        out[f"{name}_ms"] = float(np.median(values))
        out[f"{name}_p95_ms"] = float(np.percentile(values, 95))
    out["wall_ms"] = float(np.median(wall))
    out["pdm_closed_ms"] = float(np.median(base_wall))
    out["pdm_closed_p95_ms"] = float(np.percentile(base_wall, 95))
    out["ratio_to_pdm_closed"] = out["wall_ms"] / out["pdm_closed_ms"]
    out["fallbacks"] = fallbacks
    return out
