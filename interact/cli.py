"""The ``interact`` command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
from pathlib import Path

import numpy as np

from interact import __version__
from interact.core.errors import InvalidSceneError
from interact.core.types import Scene
from interact.io import SceneImportError
from interact.planning.registry import BENCH_PLANNERS, PREDICTORS, SUMO_DRIVER, make_planner
from interact.planning.result import PlanResult
from interact.scenes.synthetic import load_reference_scene

_SHARED_AV2 = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2"
"""The project's recorded Argoverse 2 scenes (../shared/data/av2 beside the repository), where present."""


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


def _usage_error(message: str) -> int:
    """Print one clear error line and return the exit code for bad input."""
    print(f"error: {message}", file=sys.stderr)
    return 2


def _sim_only(planner: str) -> str:
    return (f"--planner {planner}: {SUMO_DRIVER} is SUMO's own driver and exists only in the closed-loop "
            f"simulator (interact bench --planner {SUMO_DRIVER}), not for planning a scene")


def _cmd_plan(args) -> int:
    if args.planner == SUMO_DRIVER:
        return _usage_error(_sim_only(args.planner))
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
    from interact.viz.report import write_demo_outputs

    page, video = write_demo_outputs(args.out)
    print(f"report: {page}" + (f"\nvideo: {video}" if video is not None else ""))
    return 0


def _video_count(text: str) -> int:
    """``--videos``: a count >= 0, or ``all`` (-1)."""
    if text == "all":
        return -1
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a count or 'all', got {text!r}")
    return int(text)


def _cmd_render(args) -> int:
    if args.bench:
        from interact.viz.bench import frame_benchmark

        out = frame_benchmark(args.agents, args.repeat)
        print(f"bird's-eye view of one INTERACT cycle (5 anchors, predictions, CEM samples), {out['view_agents']} "
              f"agents in view: median {out['view_ms']:.0f} ms per frame (p95 {out['view_p95_ms']:.0f}, CPU "
              f"{out['view_cpu_ms']:.0f}); with PNG encoding {out['view_png_ms']:.0f} ms")
        print(f"closed-loop video frame, {out['video_agents']} agents in view: median {out['video_ms']:.0f} ms per "
              f"frame (p95 {out['video_p95_ms']:.0f}, CPU {out['video_cpu_ms']:.0f})   [{args.repeat} frames each]")
        return 0
    if args.run_dir is None:
        return _usage_error("render: name RUN_DIR (a benchmark output folder or a run log's folder), or pass --bench")
    from interact.sim.log import InvalidRunLogError, RunLog
    from interact.viz.runs import RunLookupError, find_run_log, video_path
    from interact.viz.video import FORMATS, VideoConfig, write_video

    fmt = args.format or (Path(args.output).suffix.lstrip(".").lower() if args.output else "mp4")
    if fmt not in FORMATS:
        return _usage_error(f"render: unknown video format {fmt!r} (known: {', '.join(FORMATS)})")
    try:
        path, planner = find_run_log(args.run_dir, args.scenario, args.planner)
        log = RunLog.load(path)
        out = Path(args.output) if args.output else (
            path.parent / f"video.{fmt}" if path.parent == Path(args.run_dir) else
            video_path(args.run_dir, planner, path.parent.name, fmt))
        frames = write_video(log, out, fmt, VideoConfig(stride=args.stride))
    except (RunLookupError, InvalidRunLogError) as exc:
        return _usage_error(str(exc))
    plans = "" if log.plan_xy is not None else " (a version-1 log: no plans recorded)"
    print(f"wrote {out}: {frames} frames of {log.scenario_id} driven by {planner}{plans}")
    return 0


def _cmd_report(args) -> int:
    from interact.sim.log import InvalidRunLogError
    from interact.viz.report import build_report
    from interact.viz.runs import RunLookupError

    try:
        page = build_report(args.results_dir, args.output, videos=args.videos, video_format=args.format)
    except (RunLookupError, InvalidRunLogError) as exc:
        return _usage_error(str(exc))
    print(f"wrote {page}")
    return 0


def _cmd_latency(args) -> int:
    from interact.bench.latency import measure_latency

    if args.planner == SUMO_DRIVER:
        return _usage_error(_sim_only(args.planner))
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
    print(f"  crowded scene ({out['crowded_num_agents']} agents): {args.planner} median "
          f"{out['crowded_total_ms']:.1f} ms (p95 {out['crowded_total_p95_ms']:.1f}), pdm-closed "
          f"{out['crowded_pdm_closed_ms']:.1f} ms")
    for prefix in ("", "crowded_"):
        if f"{prefix}prediction_ms_per_token" in out:
            print(f"  learned prediction, {out[prefix + 'prediction_num_anchors']} anchors x "
                  f"{out[prefix + 'prediction_num_agents']} agents: {out[prefix + 'prediction_ms_per_token']:.2f} ms "
                  f"per token step (with model step {out[prefix + 'prediction_step_ms']:.2f} ms), prefill "
                  f"{out[prefix + 'prediction_prefill_ms']:.1f} ms, whole call "
                  f"{out[prefix + 'prediction_call_ms']:.1f} ms")
    print(f"  ratio {args.planner} / pdm-closed (wall medians): {out['ratio_to_pdm_closed']:.2f}")
    return 0


def _cmd_bench(args) -> int:
    from interact.bench.runner import run_benchmark

    planners = args.planner.split(",")
    unknown = [p for p in planners if p not in BENCH_PLANNERS]
    if unknown:
        return _usage_error(f"--planner: unknown {', '.join(unknown)} (known: {', '.join(BENCH_PLANNERS)})")
    try:
        summary = run_benchmark(args.suite.split(","), planners, args.out, predictor=args.predictor,
                                workers=args.workers, limit=args.limit, resume=args.resume, timeout=args.timeout,
                                ray_address=args.ray, mode=args.mode)
    except ValueError as exc:  # a bad request (suite, workers, timeout, Ray missing): nothing was run
        return _usage_error(str(exc))
    _print_summary(summary, args.out)
    return 0


def _cmd_compare(args) -> int:
    from interact.bench.compare import CompareError, compare, format_comparison

    try:
        result = compare(args.results_dirs, args.baseline, args.planner)
    except CompareError as exc:
        return _usage_error(str(exc))
    print(json.dumps(_jsonable(result.to_json())) if args.json else format_comparison(result))
    return 0


def _cmd_scenarios_list(args) -> int:
    from interact.bench.scenario_tools import scenario_rows

    try:
        rows = scenario_rows(args.suite)
    except ValueError as exc:
        return _usage_error(f"--suite: {exc}")
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'suite':<12} {'id':<34} {'type':<12} {'density':<7} {'behaviour':<9} {'seed':>5} {'duration':>8}")
    for r in rows:
        print(f"{r['suite']:<12} {r['id']:<34} {r['type']:<12} {r['density']:<7} {r['behaviour']:<9} {r['seed']:>5} "
              f"{r['duration_s']:>7g}s")
    return 0


def _cmd_scenarios_export(args) -> int:
    from interact.bench.scenario_tools import export_scene

    try:
        path = export_scene(args.id, args.out)
    except ValueError as exc:  # an id that is no scenario
        return _usage_error(str(exc))
    print(f"wrote {path} (first frame of {args.id}; plan it with: interact plan {path})")
    return 0


def _cmd_import(args) -> int:
    """``interact import commonroad|av2 PATH -o SCENE``: the recording's scene at its current step, as a scene
    file; a bad recording raises ``SceneImportError`` (exit 2)."""
    if args.source == "commonroad":
        from interact.io.commonroad import import_commonroad

        imported = import_commonroad(args.path, **({} if args.step is None else {"ego_time_step": args.step}))
    else:
        from interact.io.av2 import import_av2

        imported = import_av2(args.path, **({} if args.step is None else {"current_step": args.step}))
    scene = imported.scene
    path = scene.save(args.out)
    print(f"wrote {path}: {len(scene.map.lanes)} lanes, {scene.agents.num} agents at step {scene.timestep} "
          f"({imported.recorded.num} recorded over {imported.recorded.history_len} steps), route of "
          f"{len(scene.route.lane_ids)} lanes; plan it with: interact plan {path}")
    return 0


def _cmd_train(args) -> int:
    from dataclasses import replace

    from interact.prediction.smart.train import TrainConfig, train

    cfg = TrainConfig(max_minutes=args.minutes, steps=args.steps, threads=args.threads)
    if args.epochs is not None:
        cfg = replace(cfg, epochs=args.epochs)
    if args.batch_size is not None:
        cfg = replace(cfg, batch_size=args.batch_size)
    metrics = train(args.data, args.out, cfg, seed=args.seed, device=args.device)
    print(json.dumps({"checkpoint": args.out, **metrics}))
    return 0


def _cmd_bench_sim(args) -> int:
    from interact.bench.sim_overhead import measure_sim_overhead

    if args.vehicles < 1 or args.steps < 1:
        return _usage_error(f"--vehicles ({args.vehicles}) and --steps ({args.steps}) must be >= 1")
    out = measure_sim_overhead(args.vehicles, args.steps, seed=args.seed)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"simulation overhead per closed-loop step (SUMO step + scene building + tracking, planner excluded), "
          f"{out['agents_mean']:.0f} vehicles, {out['steps']} steps:")
    print(f"  p50 {out['overhead_p50_ms']:.2f} ms   p95 {out['overhead_p95_ms']:.2f} ms   "
          f"max {out['overhead_max_ms']:.2f} ms   (budget {out['budget_ms']:g} ms at 100 vehicles)")
    print(f"  peak memory of the process {out['peak_rss_mb']:.0f} MB")
    return 0


def _cmd_datagen(args) -> int:
    from interact.bench.datagen import DatagenConfig, generate

    suites = {} if args.suites is None else {"suites": tuple(args.suites.split(","))}
    config = DatagenConfig(scenarios=args.scenarios, seed=args.seed, start=args.start, **suites)
    manifest = generate(args.out, config, workers=args.workers)
    print(f"{len(manifest['shards'])} shards in {args.out} (manifest.json), {len(manifest['failed'])} failed")
    for failure in manifest["failed"]:
        print(f"FAILED scenario {failure['index']}: {failure['error'].strip().splitlines()[-1]}")
    return 0


def _cmd_predict_eval(args) -> int:
    from interact.bench.datagen import DatagenConfig, generate
    from interact.bench.predict_eval import EVAL_START, format_report, run_predict_eval
    from interact.planning.registry import make_predictor

    data = Path(args.data)
    if not (data / "manifest.json").exists():
        # Held-out by construction: scenario indices (and so seeds) far above any training batch's.
        print(f"generating {args.scenarios} held-out scenarios in {data} ...", file=sys.stderr)
        suites = {} if args.suites is None else {"suites": tuple(args.suites.split(","))}
        generate(data, DatagenConfig(scenarios=args.scenarios, validation_fraction=1.0, start=EVAL_START, **suites),
                 workers=args.workers)
    predictors = {name: make_predictor(name) for name in args.predictors.split(",")}
    report = run_predict_eval(data, predictors, args.max_logs, args.samples, args.seed,
                              None if args.av2 == "" else args.av2)
    print(json.dumps(report, indent=1) if args.json else format_report(report))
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
    if summary.get("worker_peak_rss_mb") is not None:
        print(f"peak memory of one worker: {summary['worker_peak_rss_mb']:.0f} MB")
    print(f"outputs in {out}: results.parquet, summary.json, config.json, logs/<planner>/<scenario>/")


def build_parser() -> argparse.ArgumentParser:
    from interact.bench.runner import DEFAULT_TIMEOUT_S

    parser = argparse.ArgumentParser(prog="interact", description="INTERACT interactive motion planner")
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plan", help="plan one scene file and print the result")
    p.add_argument("scene", help="scene file (docs/scene-format.md)")
    p.add_argument("--planner", choices=BENCH_PLANNERS, default="interact")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument("--png", default=None, help="also draw a bird's-eye view of the cycle to this PNG file")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("demo", help="INTERACT vs PDM-Closed in closed loop on six SUMO lane-change scenarios")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    p.add_argument("--workers", type=int, default=None, help="parallel scenarios (default: CPU count)")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("render", help="closed-loop video (GIF / MP4) of one scenario from stored run logs")
    p.add_argument("run_dir", nargs="?", default=None,
                   help="benchmark output folder (logs/<planner>/<scenario>/) or one run log's folder")
    p.add_argument("--scenario", default=None, help="scenario id (required for a benchmark folder)")
    p.add_argument("--planner", default=None, help="planner whose run to show (default: the first that ran it)")
    p.add_argument("--format", choices=("gif", "mp4"), default=None, help="default: from -o, else mp4")
    p.add_argument("-o", "--output", default=None,
                   help="video file (default: RUN_DIR/videos/<planner>/<scenario>.<format>, where the report looks)")
    p.add_argument("--stride", type=int, default=1, help="show every N-th step (default 1: real time at 10 fps)")
    p.add_argument("--bench", action="store_true", help="print the median ms per frame of the view and of a video "
                   "frame at --agents agents instead")
    p.add_argument("--agents", type=int, default=40, help="agents in view for --bench (default 40)")
    p.add_argument("--repeat", type=int, default=20, help="frames timed per picture for --bench (default 20)")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("report", help="self-contained HTML report of a benchmark output folder")
    p.add_argument("results_dir", help="benchmark output folder (results.parquet, config.json, logs/, videos/)")
    p.add_argument("-o", "--output", default=None, help="HTML file (default: RESULTS_DIR/report.html); its videos "
                   "go to <stem>_files/ beside it")
    p.add_argument("--videos", type=_video_count, default=0,
                   help="render this many missing videos from the run logs first, or 'all' (default 0)")
    p.add_argument("--format", choices=("gif", "mp4"), default="mp4", help="format of rendered videos (default mp4)")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("latency", help="per-stage planning latency on the reference scene")
    p.add_argument("--planner", choices=BENCH_PLANNERS, default="interact")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", default=None, help="scene file (default: the reference scene)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_latency)

    p = sub.add_parser("bench", help="closed-loop SUMO benchmark of planners on scenario suites")
    p.add_argument("--suite", required=True, help="suite name(s), comma separated (lane-change, smoke, ...)")
    p.add_argument("--planner", required=True,
                   help=f"planner name(s), comma separated ({', '.join(BENCH_PLANNERS)}; {SUMO_DRIVER}: SUMO's driver)")
    p.add_argument("--predictor", choices=sorted(PREDICTORS), default="cv")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPUs; 0: sequential)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray (extra [ray]): a local instance with --workers CPUs, or connect to ADDRESS")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                   help=f"seconds a task may run before it is killed, a failed row (default {DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--mode", choices=("reactive", "nonreactive"), default="reactive",
                   help="SUMO agents react to the ego, or replay the expert run (recorded suites always replay)")
    p.add_argument("--limit", type=int, default=None, help="run only the first N scenarios of each suite")
    p.add_argument("--resume", action="store_true", help="skip the scenarios already finished in --out")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("compare", help="paired per-scenario score difference of a planner and a baseline, with "
                       "a 95 % bootstrap interval, per suite")
    p.add_argument("results_dirs", nargs="+", metavar="RESULTS_DIR",
                   help="interact bench output folder(s); each planner's rows come from the first one that has it")
    p.add_argument("--baseline", required=True, help="the planner compared against (e.g. pdm-closed)")
    p.add_argument("--planner", default="interact", help="the planner compared (default: interact)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("import", help="import a recorded scene (CommonRoad XML, Argoverse 2) to a scene file")
    p.add_argument("source", choices=("commonroad", "av2"), help="the recording's format")
    p.add_argument("path", help="CommonRoad: the .xml file; av2: the scenario folder (scenario_*.parquet + map JSON)")
    p.add_argument("-o", "--out", required=True, help="scene file to write (.json; docs/scene-format.md)")
    p.add_argument("--step", type=int, default=None,
                   help="the scene's current recording step (default: the planning problem's / AV2's step 49)")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("scenarios", help="list the benchmark's scenarios or export one's first frame as a scene")
    scen = p.add_subparsers(dest="action", required=True)
    q = scen.add_parser("list", help="id, type, density, behaviour, seed and duration of each scenario")
    q.add_argument("--suite", default=None, help="only this suite (default: all)")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_cmd_scenarios_list)
    q = scen.add_parser("export", help="write a scenario's first frame (what the planner sees at step 0) as a scene")
    q.add_argument("id", help="scenario id (interact scenarios list)")
    q.add_argument("-o", "--out", required=True, help="scene file to write (docs/scene-format.md)")
    q.set_defaults(func=_cmd_scenarios_export)

    p = sub.add_parser("bench-sim", help="closed-loop simulation overhead per step at N vehicles (planner excluded)")
    p.add_argument("--vehicles", type=int, default=100)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench_sim)

    p = sub.add_parser("datagen", help="multi-agent SUMO logs for training the learned predictor")
    p.add_argument("--out", required=True, help="output directory (train/, validation/, manifest.json)")
    p.add_argument("--scenarios", type=int, default=400, help="number of scenarios (one shard each)")
    p.add_argument("--suites", default=None, help="suites whose scenario types are re-seeded (default: all types)")
    p.add_argument("--start", type=int, default=0, help="first scenario index (a later batch continues)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.set_defaults(func=_cmd_datagen)

    p = sub.add_parser("train", help="train the SMART-style predictor on `interact datagen` shards")
    p.add_argument("--data", required=True, help="datagen output directory (train/, val/ or validation/)")
    p.add_argument("--out", required=True, help="checkpoint path (writes PATH, PATH.sha256, PATH.json)")
    p.add_argument("--minutes", type=float, default=None, help="time budget of the training loop")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default 32 unless --steps/--minutes)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (exact reproduction of a card)")
    p.add_argument("--batch-size", type=int, default=None, help="windows per step (default 16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1; 2 on an idle machine)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("predict-eval", help="held-out accuracy, collisions and conditioning effect of predictors")
    p.add_argument("--data", default="out/predict-eval-data",
                   help="datagen folder whose validation/ shards are evaluated (generated when missing)")
    p.add_argument("--predictors", default="cv", help="predictor names, comma separated")
    p.add_argument("--scenarios", type=int, default=150, help="held-out scenarios to generate when --data is missing")
    p.add_argument("--suites", default=None, help="suites of the generated held-out scenarios (default: all types)")
    p.add_argument("--max-logs", type=int, default=None, help="evaluate only the first N shards")
    p.add_argument("--workers", type=int, default=2, help="worker processes generating the held-out scenarios")
    p.add_argument("--samples", type=int, default=6, help="samples per situation for min-over-samples figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--av2", default=str(_SHARED_AV2), help="folder of Argoverse 2 scenes for the zero-shot ADE "
                   "('' to skip)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_predict_eval)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (InvalidSceneError, SceneImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        # A missing or invalid learned-predictor checkpoint (its message names the file). Looked up in
        # sys.modules: only a command that loaded the predictor can raise it, and the CLI must not import torch.
        checkpoint = sys.modules.get("interact.prediction.smart.checkpoint")
        if checkpoint is None or not isinstance(exc, checkpoint.CheckpointError):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
