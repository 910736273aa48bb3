"""Closed-loop ablation of INTERACT's default switches on SUMO scenarios, paired against the default.

    python tools/ablate_closed_loop.py --suite tune --limit-types lane-change,nominal --workers 1 --out abl.json

Each variant is the default ``InteractConfig()`` with one switch turned off (``paper`` is the literal algorithm,
``InteractConfig.paper()``); every variant drives the same scenarios with the constant-velocity predictor, and the
table gives each variant's mean CLS score, its mean paired difference to the default, runs with an at-fault
collision, comfort, lane changes to goal and the plan consistency at 2 s. Resumable: finished (scenario, variant)
pairs in ``--out`` are kept. Used for the ablation table of docs/planning.md; the tune suite's seeds are reserved
for tuning and never reported (``interact.sim.scenarios``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

VARIANTS = {
    "default": {},
    "paper": None,
    "no-strict-selection": {"strict_selection": False},
    "no-execution-consistency": {"execution_consistent": False},
    "no-safety-forecast": {"safety_forecast": False},
    "no-goal-lane-bonus": {"goal_lane_bonus": 0.0},
    "no-plan-consistency": {"plan_consistency": False},
    "constant-rate-anchors": {"anchors": {"speed_model": "constant-rate"}},
    "no-rear-gap": {"rear_gap": None},
    "no-brake-candidates": {"brake_candidate": False},
    "no-comfort-penalty": {"discomfort_penalty": 0.0, "comfort_history_steps": 0},
    "no-curvature-cap": {"anchors": {"max_lateral_accel": 0.0, "join_max_heading_change": float("inf")}},
    "no-join-delays": {"anchors": {"join_delays": ()}},
    "no-consistency-cost": {"consistency_weight": 0.0},
    "no-forecast-beside": {"safety_forecast_beside": 0.0},
    "no-closed-route-skip": {"skip_closed_route_lane": False},
    "no-own-lane-offset-join": {"anchors": {"own_lane_offset_join": False}},
    "default-2026-12-22": {"comfort_brake": None, "ttc_tier_max_decel": float("inf"), "discomfort_penalty": 0.1},
    "discomfort-0.1": {"discomfort_penalty": 0.1},
    "no-ttc-tier-decel": {"ttc_tier_max_decel": float("inf")},
    "no-comfort-brake": {"comfort_brake": None},
    "previous-unblended": {"previous_blend_steps": 0},
    "junction-stop": {"junction_stop_penalty": 0.1},
}
"""Variant name -> the ``InteractConfig`` fields it changes, ``anchors`` as the ``AnchorConfig`` fields it changes
(None: ``InteractConfig.paper()``; no-curvature-cap drops both the speed cap and the turn-capped joins;
previous-unblended and junction-stop move a value away from its default)."""


def make_config(variant: str):
    from interact.planning.anchors import AnchorConfig
    from interact.planning.interact_planner import InteractConfig

    changes = VARIANTS[variant]
    if changes is None:
        return InteractConfig.paper()
    if "anchors" in changes:
        changes = {**changes, "anchors": replace(AnchorConfig(), **changes["anchors"])}
    return replace(InteractConfig(), **changes)


def run(task: tuple[str, str]) -> dict:
    scenario_id, variant = task
    from interact.bench.runner import LANE_CHANGE_TYPES
    from interact.planning.interact_planner import InteractPlanner
    from interact.sim.engine import closed_loop
    from interact.sim.metrics import cls_score, plan_consistency
    from interact.sim.scenarios import make_run, scenario_spec

    spec = scenario_spec(scenario_id)
    with tempfile.TemporaryDirectory() as tmp:
        log = closed_loop(make_run(spec, tmp), InteractPlanner(make_config(variant)))
    scores = cls_score(log, lane_changes=spec.key.type in LANE_CHANGE_TYPES, obstacles=spec.obstacle_ids,
                       scenario_type=spec.key.type)
    consistency = plan_consistency(log)
    return {"scenario_id": scenario_id, "variant": variant, **scores,
            "plan_consistency_2s_m": float("nan") if consistency is None else consistency.mean_m}


def table(rows: list[dict]) -> str:
    by = {}
    for r in rows:
        by.setdefault(r["variant"], {})[r["scenario_id"]] = r
    base = by.get("default", {})
    lines = [f"{'variant':<26} {'n':>3} {'score':>6} {'diff':>7} {'at-fault':>8} {'comfort':>7} {'to goal':>7} "
             f"{'plan 2 s':>8}"]
    for variant in VARIANTS:
        runs = by.get(variant, {})
        ids = [i for i in runs if i in base]
        if not ids:
            continue
        mean = np.mean([runs[i]["score"] for i in ids])
        diff = np.mean([runs[i]["score"] - base[i]["score"] for i in ids])
        fault = sum(runs[i].get("no_ego_at_fault_collisions", 1.0) < 1.0 for i in ids)
        comfort = np.mean([runs[i].get("ego_is_comfortable", 1.0) for i in ids])
        goal = [runs[i]["lane_changes_to_goal"] for i in ids if "lane_changes_to_goal" in runs[i]]
        consistency = np.nanmean([runs[i]["plan_consistency_2s_m"] for i in ids])
        lines.append(f"{variant:<26} {len(ids):>3} {mean:6.3f} {diff:+7.3f} {fault:>8d} {comfort:7.2f} "
                     f"{np.mean(goal) if goal else float('nan'):7.2f} {consistency:8.2f}")
    return "\n".join(lines)


def main() -> None:
    from interact.sim.scenarios import SUITES, parse_scenario_id

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="tune")
    parser.add_argument("--limit-types", default=None, help="comma-separated scenario types to keep")
    parser.add_argument("--ids", default=None, help="comma-separated scenario ids (any tuning id) instead of --suite")
    parser.add_argument("--tune-per-type", type=int, default=None,
                        help="instead of --suite: tuning scenarios 0..N-1 of every type but parked-vehicle")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    types = None if args.limit_types is None else set(args.limit_types.split(","))
    ids = [s.id for s in SUITES[args.suite] if types is None or s.key.type in types]
    if args.tune_per_type is not None:
        from interact.sim.scenarios import SEED_BASE, tuning_scenario_id

        ids = [tuning_scenario_id(kind, n) for kind in SEED_BASE if kind != "parked-vehicle"
               for n in range(args.tune_per_type) if types is None or kind in types]
    if args.ids is not None:
        ids = [i for i in args.ids.split(",") if types is None or parse_scenario_id(i).type in types]
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown} (known: {', '.join(VARIANTS)})")
    rows = json.loads(args.out.read_text()) if args.out.exists() else []
    done = {(r["scenario_id"], r["variant"]) for r in rows}
    tasks = [(i, v) for i in ids for v in variants if (i, v) not in done]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for k, row in enumerate(pool.imap_unordered(run, tasks), 1):
            rows.append(row)
            args.out.write_text(json.dumps(rows))
            print(f"[{k}/{len(tasks)}] {row['scenario_id']} {row['variant']} {row['score']:.3f}", flush=True)
    print(table(rows))


if __name__ == "__main__":
    main()
