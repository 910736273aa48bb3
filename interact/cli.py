"""The ``interact`` command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys

import numpy as np

from interact import __version__
from interact.core.errors import InvalidSceneError
from interact.core.types import Scene
from interact.planning.registry import PLANNERS, PREDICTORS, make_planner
from interact.planning.result import PlanResult
from interact.scenes.synthetic import load_reference_scene


def _jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if np.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def result_to_json(result: PlanResult, planner, scene_path: str, seed: int) -> dict:
    """The JSON document of ``interact plan --json``."""
    traj = result.trajectory
    return {
        "interact_version": __version__,
        "scene": scene_path,
        "planner": planner.name,
        "predictor": getattr(getattr(planner, "predictor", None), "name", "cv"),
        "seed": seed,
        "config": _jsonable(getattr(planner, "config", None)),
        "selected": result.selected,
        "fell_back": result.fell_back,
        "error": result.error,
        "trajectory": {
            "dt": traj.dt,
            "poses": _jsonable(traj.poses),
            "speed": _jsonable(traj.speed),
            "acceleration": _jsonable(traj.acceleration),
            "controls": _jsonable(traj.controls),
        },
        "scores": _jsonable(result.scores),
        "timings_ms": _jsonable(result.timings_ms),
        "anchor_labels": _jsonable(result.extras.get("anchor_labels")),
    }


def summary(result: PlanResult, scene: Scene, planner_name: str) -> str:
    """Human-readable summary of one planning cycle."""
    lines = [
        f"planner {planner_name}: {scene.agents.num} agents, ego at ({scene.ego.x:.1f}, {scene.ego.y:.1f}) m, "
        f"{scene.ego.speed:.1f} m/s",
    ]
    if result.fell_back:
        lines.append(f"FELL BACK to controlled braking: {result.error}")
    labels = result.extras.get("anchor_labels")
    terms = ["total", "no_collision", "drivable_area", "driving_direction", "progress", "ttc", "comfort", "speed_limit"]
    terms = [t for t in terms if t in result.scores]
    if terms:
        lines.append("  candidate  " + " ".join(f"{t[:11]:>11}" for t in terms) + "  label")
        for k in range(len(result.scores[terms[0]])):
            mark = "*" if k == result.selected else " "
            label = labels[k] if labels is not None and k < len(labels) else ""
            row = " ".join(f"{float(result.scores[t][k]):11.3f}" for t in terms)
            lines.append(f"  {mark}{k:8d}  {row}  {label}")
    traj = result.trajectory
    end = traj.poses[40] if len(traj.poses) > 40 else traj.poses[-1]
    lines.append(
        f"plan: {traj.duration_s:.1f} s; at 4 s x={end[0]:.1f} y={end[1]:.1f} m heading={end[2]:.3f} rad, "
        f"speed {traj.speed[min(40, len(traj.speed) - 1)]:.1f} m/s; accel range [{traj.acceleration.min():.2f}, "
        f"{traj.acceleration.max():.2f}] m/s^2"
    )
    lines.append("timings: " + ", ".join(f"{k} {v:.1f} ms" for k, v in result.timings_ms.items()))
    return "\n".join(lines)


def _cmd_plan(args) -> int:
    scene = Scene.load(args.scene)
    planner = make_planner(args.planner, predictor=args.predictor, seed=args.seed)
    result = planner.plan(scene)
    if args.png:
        from interact.viz import render_plan  # matplotlib only when a picture is asked for

        render_plan(scene, result, args.png, title=f"{args.scene} - {planner.name}")
        print(f"wrote {args.png}", file=sys.stderr)
    if args.json:
        print(json.dumps(result_to_json(result, planner, str(args.scene), args.seed)))
    else:
        print(f"scene {args.scene}")
        print(summary(result, scene, planner.name))
    return 0


def _cmd_demo(args) -> int:
    from interact.bench.runner import run_benchmark

    print("INTERACT and PDM-Closed in closed loop on SUMO: six lane-change scenarios (the ego's lane ends; "
          "its goal lane is one or two lanes away), 20 s each, reactive traffic.\n")
    summary = run_benchmark(["demo"], ["interact", "pdm-closed"], args.out, predictor="cv", workers=args.workers)
    _print_summary(summary, args.out)
    return 0


def _cmd_latency(args) -> int:
    from interact.bench.latency import measure_latency

    scene = Scene.load(args.scene) if args.scene else load_reference_scene()
    out = measure_latency(scene, args.planner, args.predictor, repeat=args.repeat, seed=args.seed,
                          progress=not args.json)
    out["machine"] = {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{args.planner} ({args.predictor}) on {out['num_agents']} agents, {args.repeat} runs:")
    for key in ("total", "anchors", "prediction", "refinement", "selection"):
        if f"{key}_ms" in out:
            print(f"  {key:<11} median {out[key + '_ms']:7.1f} ms   p95 {out[key + '_p95_ms']:7.1f} ms")
    print(f"  pdm-closed  median {out['pdm_closed_ms']:7.1f} ms   p95 {out['pdm_closed_p95_ms']:7.1f} ms")
    print(f"  ratio {args.planner} / pdm-closed (wall medians): {out['ratio_to_pdm_closed']:.2f}")
    return 0


def _cmd_bench(args) -> int:
    from interact.bench.runner import run_benchmark

    summary = run_benchmark(args.suite.split(","), args.planner.split(","), args.out, predictor=args.predictor,
                            workers=args.workers, limit=args.limit, resume=args.resume)
    _print_summary(summary, args.out)
    return 0


def _print_summary(summary: dict, out: str) -> None:
    """The benchmark's score table per planner and suite, its failures and where the outputs are."""
    terms = sorted({t for doc in summary["planners"].values() for t in doc["terms"]})
    print(f"{'planner':<12} {'runs':>4} {'failed':>6} {'score':>6}  " + " ".join(f"{t[:12]:>12}" for t in terms))
    for name, doc in summary["planners"].items():
        values = " ".join(f"{doc['terms'].get(t, float('nan')):12.3f}" for t in terms)
        print(f"{name:<12} {doc['scenarios']:>4} {doc['failed']:>6} {doc['score']:6.3f}  {values}")
        for suite, sub in doc["by_suite"].items():
            print(f"  {suite:<10} {sub['scenarios']:>4} {sub['failed']:>6} {sub['score']:6.3f}")
    for failure in summary["failures"]:
        print(f"FAILED {failure['planner']} on {failure['scenario_id']}: {failure['error'].strip().splitlines()[-1]}")
    print(f"outputs in {out}: results.parquet, summary.json, config.json, logs/<planner>/<scenario>/")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="interact", description="INTERACT interactive motion planner")
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plan", help="plan one scene file and print the result")
    p.add_argument("scene", help="scene file (docs/scene-format.md)")
    p.add_argument("--planner", choices=PLANNERS, default="interact")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument("--png", default=None, help="also draw a bird's-eye view of the cycle to this PNG file")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("demo", help="INTERACT vs PDM-Closed in closed loop on six SUMO lane-change scenarios")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    p.add_argument("--workers", type=int, default=None, help="parallel scenarios (default: CPU count)")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("latency", help="per-stage planning latency on the reference scene")
    p.add_argument("--planner", choices=PLANNERS, default="interact")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", default=None, help="scene file (default: the reference scene)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_latency)

    p = sub.add_parser("bench", help="closed-loop SUMO benchmark of planners on scenario suites")
    p.add_argument("--suite", required=True, help="suite name(s), comma separated (lane-change, smoke, ...)")
    p.add_argument("--planner", required=True, help="planner name(s), comma separated")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPUs; 0: sequential)")
    p.add_argument("--limit", type=int, default=None, help="run only the first N scenarios of each suite")
    p.add_argument("--resume", action="store_true", help="skip the scenarios already finished in --out")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InvalidSceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
