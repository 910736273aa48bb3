"""The ``interact`` command line.

Only the standard library (and ``interact.viz.names``, which is standard library too) is imported at module level:
building the parser answers ``--help``, ``--version`` and argument errors, and must do so in well under a second,
while the planner's modules pull in scipy and numba (~1.5 s) and the learned predictor torch. Each command imports
what it needs when it runs. The names that options accept are therefore listed here; tests/test_cli.py checks them
against the registries they mirror.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import textwrap
import time
from pathlib import Path

from interact import __version__
from interact.viz.names import term_header, term_legend

_SHARED_AV2 = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2"
"""The project's recorded Argoverse 2 scenes (../shared/data/av2 beside the repository), where present."""

PLANNERS = ("interact", "pdm-closed")
"""``interact.planning.registry.PLANNERS``: the planners that plan a scene (``plan``, ``latency``)."""
SUMO_DRIVER = "idm"
"""``interact.planning.registry.SUMO_DRIVER``: SUMO's own driver, a planner only in the closed-loop simulator."""
BENCH_PLANNERS = (SUMO_DRIVER, *PLANNERS)
"""``interact.planning.registry.BENCH_PLANNERS``: what ``bench --planner`` accepts."""
LOG_PLANNER = "log"
"""``interact.bench.runner.LOG_PLANNER``: ``bench --planner log`` scores a recorded suite's recorded ego itself."""
PREDICTORS = ("cv", "smart", "smart-uncond")
"""``interact.planning.registry.PREDICTORS``' names: constant velocity, the learned model conditioned on the
ego's anchor, and unconditioned."""
DEFAULT_TIMEOUT_S = 900.0
"""``interact.bench.runner.DEFAULT_TIMEOUT_S`` [s]."""
EXTRAS = {"torch": "smart", "imageio": "mp4", "imageio_ffmpeg": "mp4", "ray": "ray", "commonroad": "commonroad"}
"""Top-level module -> the optional extra of pyproject.toml that installs it."""
SCORE_TERMS = ("total", "no_collision", "drivable_area", "driving_direction", "progress", "ttc", "comfort",
               "speed_limit")
"""The per-candidate score terms of ``interact plan``'s table, in column order."""
SCORE_HEADERS = {"no_collision": "collision", "drivable_area": "drivable", "driving_direction": "direction",
                 "ttc": "TTC", "speed_limit": "speed-lim"}
"""Short headers of ``SCORE_TERMS`` (the rest are their own header)."""
SCORE_LEGEND = ("Per candidate plan (* = the one executed), PDM-score terms in [0, 1]: total: the score it is ranked "
                "by; collision: no collision; drivable: drivable-area compliance; direction: driving-direction "
                "compliance; progress: progress relative to the best candidate; TTC: time to collision within "
                "bound; comfort: comfortable; speed-lim: speed-limit compliance.")


def _wrapped(text: str, indent: str = "  ") -> str:
    return textwrap.fill(text, width=118, initial_indent=indent, subsequent_indent=indent, break_on_hyphens=False)


def _jsonable(value):
    import numpy as np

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


def result_to_json(result, planner, scene_path: str, seed: int, first_cycle_ms: dict | None = None) -> dict:
    """The JSON document of ``interact plan --json`` for ``result`` (a ``PlanResult``). ``timings_ms`` are those of
    a warm cycle; ``first_cycle_timings_ms`` (when given) those of the process's first, which loads (after
    installing: compiles) the numba kernels."""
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
        "first_cycle_timings_ms": _jsonable(first_cycle_ms),
        "anchor_labels": _jsonable(result.extras.get("anchor_labels")),
    }


def summary(result, scene, planner_name: str, first_cycle_ms: dict | None = None) -> str:
    """Human-readable summary of one planning cycle (``result``: a ``PlanResult`` of ``scene``): the candidates'
    score table with its legend, the plan, and the timings of this (warm) cycle and, when given, of the process's
    first cycle ``first_cycle_ms``."""
    lines = [
        f"planner {planner_name}: {scene.agents.num} agents, ego at ({scene.ego.x:.1f}, {scene.ego.y:.1f}) m, "
        f"{scene.ego.speed:.1f} m/s",
    ]
    if result.fell_back:
        lines.append(f"FELL BACK to controlled braking: {result.error}")
    labels = result.extras.get("anchor_labels")
    terms = [t for t in SCORE_TERMS if t in result.scores]
    if terms:
        heads = [SCORE_HEADERS.get(t, t) for t in terms]
        lines.append("  candidate " + " ".join(f"{h:>9}" for h in heads) + "  label")
        for k in range(len(result.scores[terms[0]])):
            mark = "*" if k == result.selected else " "
            label = labels[k] if labels is not None and k < len(labels) else ""
            row = " ".join(f"{float(result.scores[t][k]):9.3f}" for t in terms)
            lines.append(f"  {mark}{k:8d} {row}  {label}")
        lines.append(_wrapped(SCORE_LEGEND))
    traj = result.trajectory
    end = traj.poses[40] if len(traj.poses) > 40 else traj.poses[-1]
    lines.append(
        f"plan: {traj.duration_s:.1f} s; at 4 s x={end[0]:.1f} y={end[1]:.1f} m heading={end[2]:.3f} rad, "
        f"speed {traj.speed[min(40, len(traj.speed) - 1)]:.1f} m/s; accel range [{traj.acceleration.min():.2f}, "
        f"{traj.acceleration.max():.2f}] m/s^2"
    )
    lines.append("timings (warm cycle): " + ", ".join(f"{k} {v:.1f} ms" for k, v in result.timings_ms.items()))
    if first_cycle_ms is not None:
        lines.append(f"first cycle of this process: total {first_cycle_ms.get('total', float('nan')):.1f} ms (it "
                     f"loads the compiled kernels, and compiles them once after installing; `interact latency` "
                     f"measures warm cycles)")
    return "\n".join(lines)


def _usage_error(message: str) -> int:
    """Print one clear error line and return the exit code for bad input."""
    print(f"error: {message}", file=sys.stderr)
    return 2


def _scene_planner(text: str) -> str:
    """``--planner`` of ``plan`` / ``latency``: a planner that plans a scene; SUMO's driver is named as the
    simulator's only."""
    if text == SUMO_DRIVER:
        raise argparse.ArgumentTypeError(
            f"{SUMO_DRIVER} is SUMO's own driver and exists only in the closed-loop simulator "
            f"(interact bench --planner {SUMO_DRIVER}), not for planning a scene (choose from {', '.join(PLANNERS)})")
    return text


def _load_scene(path: str):
    """The scene file at ``path``; a recording (CommonRoad XML, an AV2 folder) is named as one, with the command
    that converts it. Raises ``InvalidSceneError``."""
    from interact.core.errors import InvalidSceneError
    from interact.core.types import Scene

    try:
        return Scene.load(path)
    except InvalidSceneError as exc:
        p = Path(path)
        if p.is_dir() or p.suffix.lower() == ".xml":
            source, what = ("av2", "DIR") if p.is_dir() else ("commonroad", "FILE.xml")
            raise InvalidSceneError("file", path, f"is a recording, not a scene file: convert it first with "
                                    f"`interact import {source} {what} -o scene.json`, then "
                                    f"`interact plan scene.json`") from exc
        raise


def _cmd_plan(args) -> int:
    from interact.planning.registry import make_planner

    scene = _load_scene(args.scene)
    # The first cycle of a process loads (after installing: compiles) the numba kernels; a second, fresh planner
    # with the same seed plans the same result warm, and its timings are the ones reported.
    first = make_planner(args.planner, predictor=args.predictor, seed=args.seed).plan(scene)
    planner = make_planner(args.planner, predictor=args.predictor, seed=args.seed)
    result = planner.plan(scene)
    if args.png:
        from interact.viz import render_plan  # matplotlib only when a picture is asked for

        render_plan(scene, result, args.png, title=f"{args.scene} - {planner.name}", planner=planner.name)
        print(f"wrote {args.png}", file=sys.stderr)
    if args.json:
        print(json.dumps(result_to_json(result, planner, str(args.scene), args.seed, first.timings_ms)))
    else:
        print(f"scene {args.scene}")
        print(summary(result, scene, planner.name, first.timings_ms))
    from interact.cli_errors import plan_exit_code

    return plan_exit_code(result.fell_back, result.error, args.strict)


def _prepare_kernels() -> None:
    """Compile (the first run after installing) or load the numba kernels in this process, announced with how long
    each takes, before benchmark workers start: they then load the cache instead of each compiling it at once."""
    from interact.planning.registry import make_planner
    from interact.scenes.synthetic import load_reference_scene

    print("preparing the planners' compiled kernels (the first run after installing compiles them, about 20 s on a "
          "2-core machine; later runs load them in about 2 s) ...", end=" ", file=sys.stderr, flush=True)
    start = time.perf_counter()
    scene = load_reference_scene()
    for name in PLANNERS:
        make_planner(name).plan(scene)
    print(f"ready in {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)


def _cmd_demo(args) -> int:
    from interact.bench.runner import run_benchmark

    print("INTERACT and PDM-Closed in closed loop on SUMO: six lane-change scenarios (the ego's lane ends; "
          "its goal lane is one or two lanes away), 20 s each, reactive traffic.", flush=True)
    _prepare_kernels()
    summary = run_benchmark(["demo"], ["interact", "pdm-closed"], args.out, predictor="cv", workers=args.workers,
                            overwrite=True)  # the demo's folder is its own: a re-run replaces it
    _print_summary(summary, args.out)
    from interact.viz.report import write_demo_outputs

    page, video = write_demo_outputs(args.out, progress=True)
    print(f"report: {page}" + (f"\nvideo: {video}" if video is not None else ""))
    return 0


def _video_count(text: str) -> int:
    """``--videos``: a count >= 0, or ``all`` (-1)."""
    if text == "all":
        return -1
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a count or 'all', got {text!r}")
    return int(text)


def _positive(text: str) -> int:
    """An integer >= 1 (``--stride``, ``--repeat``)."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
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
    from interact.viz.video import FORMATS, VideoConfig, default_format, write_video

    fmt = args.format or (Path(args.output).suffix.lstrip(".").lower() if args.output else default_format())
    if fmt not in FORMATS:
        return _usage_error(f"render: unknown video format {fmt!r} (known: {', '.join(FORMATS)})")
    try:
        path, planner = find_run_log(args.run_dir, args.scenario, args.planner)
        log = RunLog.load(path)
        if (Path(args.run_dir) / "run.json").is_file() and args.scenario not in (None, log.scenario_id):
            return _usage_error(f"render: {path.parent} is the run log of {log.scenario_id!r}, not of "
                                f"{args.scenario!r}")
        out = Path(args.output) if args.output else (
            path.parent / f"video.{fmt}" if path.parent == Path(args.run_dir) else
            video_path(args.run_dir, planner, path.parent.name, fmt))
        frames = write_video(log, out, fmt, VideoConfig(stride=args.stride), score=_run_score(args.run_dir, planner,
                             log.scenario_id), progress=True)
    except (RunLookupError, InvalidRunLogError) as exc:
        return _usage_error(str(exc))
    plans = "" if log.plan_xy is not None else " (a version-1 log: no plans recorded)"
    print(f"wrote {out}: {frames} frames of {log.scenario_id} driven by {planner}{plans}")
    return 0


def _run_score(run_dir: str, planner: str, scenario_id: str) -> float | None:
    """The score of that run in ``run_dir/results.parquet``, for the video's outcome (None where there is none)."""
    results = Path(run_dir) / "results.parquet"
    if not results.is_file():
        return None
    from interact.bench.runner import read_results

    return next((r["score"] for r in read_results(results) if (r["planner"], r["scenario_id"]) ==
                 (planner, scenario_id)), None)


def _cmd_report(args) -> int:
    from interact.sim.log import InvalidRunLogError
    from interact.viz.report import build_report
    from interact.viz.runs import RunLookupError

    try:
        page = build_report(args.results_dir, args.output, videos=args.videos, video_format=args.format,
                            progress=True)
    except (RunLookupError, InvalidRunLogError) as exc:
        return _usage_error(str(exc))
    assets = page.with_name(f"{page.stem}_files")
    side = (f" and its videos in {assets}/ (keep the folder beside the page)" if assets.is_dir() else
            " (no videos: pass --videos N to render some)")
    print(f"wrote {page}{side}")
    return 0


def _cmd_latency(args) -> int:
    from interact.bench.latency import measure_latency
    from interact.scenes.synthetic import load_reference_scene

    scene = _load_scene(args.scene) if args.scene else load_reference_scene()
    out = measure_latency(scene, args.planner, args.predictor, repeat=args.repeat, seed=args.seed,
                          progress=not args.json)
    out["machine"] = {"python": platform.python_version(), "processor": platform.processor() or platform.machine()}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{args.planner} ({args.predictor}) on {out['num_agents']} agents, {args.repeat} warm runs:")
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
    from interact.bench.runner import read_results, run_benchmark

    planners = args.planner.split(",")
    known = (*BENCH_PLANNERS, LOG_PLANNER)
    unknown = [p for p in planners if p not in known]
    if unknown:
        return _usage_error(f"--planner: unknown {', '.join(unknown)} (known: {', '.join(known)})")
    results = Path(args.out) / "results.parquet"
    earlier = {}
    if args.resume and results.is_file():
        earlier = {(r["scenario_id"], r["planner"]): r for r in read_results(results)}
        print(f"--resume: {len(earlier)} earlier runs in {results} (the finished ones of this request are kept)",
              file=sys.stderr)
    try:
        summary = run_benchmark(args.suite.split(","), planners, args.out, predictor=args.predictor,
                                workers=args.workers, limit=args.limit, resume=args.resume, timeout=args.timeout,
                                ray_address=args.ray, mode=args.mode, overwrite=args.overwrite,
                                reactive=args.reactive)
    except ValueError as exc:  # a bad request (suite, workers, timeout, Ray missing): nothing was run
        return _usage_error(str(exc))
    _print_summary(summary, args.out)
    if args.resume:
        rows = read_results(results) if results.is_file() else []
        # A row kept from the earlier results is the same row; a re-run one differs at least in its timings.
        kept = sum(earlier.get((r["scenario_id"], r["planner"])) == r for r in rows)
        print(f"--resume: {kept} finished runs kept, {len(rows) - kept} run now ({len(rows)} in all)")
    from interact.cli_errors import bench_exit_code

    return bench_exit_code(summary)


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
    """``interact import commonroad|av2|womd PATH -o SCENE``: the recording's scene at its current step, as a scene
    file; a bad recording raises ``SceneImportError`` (exit 2)."""
    path = Path(args.path)
    if args.source == "womd":  # FILE.tfrecord[:INDEX]
        from interact.io.womd import split_index

        path, index = split_index(args.path)
    if not path.exists():
        return _usage_error(f"import {args.source}: {path} does not exist")
    if args.source == "womd":
        from interact.io.womd import import_womd

        imported = import_womd(path, index, current_step=args.step)
    elif args.source == "commonroad":
        if path.is_dir() and not any(path.glob("*-SC.pb")):  # a 2024 protobuf scenario's folder imports as one
            found = sorted(p.name for p in path.glob("*.xml"))
            shown = ", ".join(found[:5]) + (", ..." if len(found) > 5 else "")
            return _usage_error(f"import commonroad: {path} is a folder; name one CommonRoad .xml file in it"
                                + (f" ({shown})" if found else " (it holds none)")
                                + ", or the folder of one 2024 protobuf scenario (with its -SC.pb file)")
        from interact.io.commonroad import import_commonroad

        imported = import_commonroad(path, **({} if args.step is None else {"ego_time_step": args.step}))
    else:
        if not path.is_dir():
            return _usage_error(f"import av2: {path} is a file; name the scenario's folder (scenario_*.parquet + "
                                f"log_map_archive_*.json)")
        from interact.io.av2 import import_av2

        imported = import_av2(path, **({} if args.step is None else {"current_step": args.step}))
    scene = imported.scene
    written = scene.save(args.out)
    print(f"wrote {written}: {len(scene.map.lanes)} lanes, {scene.agents.num} agents at step {scene.timestep} "
          f"({imported.recorded.num} recorded over {imported.recorded.history_len} steps), route of "
          f"{len(scene.route.lane_ids)} lanes; plan it with: interact plan {written}")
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
    """The benchmark's score table per planner and suite with the legend of its columns, its failures and where
    the outputs are."""
    terms = list(dict.fromkeys(t for doc in summary["planners"].values() for t in doc["terms"]))
    heads = [term_header(t) for t in terms]
    print(f"{'planner':<12} {'runs':>4} {'failed':>6} {'score':>6}  " + " ".join(f"{h:>9}" for h in heads))
    for name, doc in summary["planners"].items():
        values = " ".join(f"{doc['terms'].get(t, float('nan')):9.3f}" for t in terms)
        print(f"{name:<12} {doc['scenarios']:>4} {doc['failed']:>6} {doc['score']:6.3f}  {values}")
        for suite, sub in doc["by_suite"].items():
            print(f"  {suite:<10} {sub['scenarios']:>4} {sub['failed']:>6} {sub['score']:6.3f}")
    if terms:
        print(_wrapped(f"Columns: means over each planner's runs (indented rows: per suite). {term_legend(terms)}"))
    for failure in summary["failures"]:
        print(f"FAILED {failure['planner']} on {failure['scenario_id']}: {failure['error'].strip().splitlines()[-1]}")
    for skipped in summary.get("skipped", []):
        print(f"SKIPPED {skipped['planner']} on {skipped['scenario_id']}: {skipped['reason']}")
    if summary.get("worker_peak_rss_mb") is not None:
        print(f"peak memory of one worker: {summary['worker_peak_rss_mb']:.0f} MB")
    print(f"outputs in {out}: results.parquet, summary.json, config.json, logs/<planner>/<scenario>/")


def _versions() -> str:
    """``--version``: interact's and Python's, and those of the simulator and compute packages, read from the
    installed packages' metadata (no import: it answers as fast as ``--help``)."""
    from importlib.metadata import PackageNotFoundError, version

    def of(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    torch = of("torch")
    return (f"interact {__version__} (Python {platform.python_version()})\n"
            f"SUMO {of('eclipse-sumo')} (eclipse-sumo; libsumo {of('libsumo')})\n"
            f"numba {of('numba')}, numpy {of('numpy')}\n"
            f"torch {torch}" + (" (only the learned predictor needs it: pip install 'interact[smart]')"
                                if torch == "not installed" else ""))


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(_versions())
        parser.exit()


class _HelpFormatter(argparse.HelpFormatter):
    """Appends each option's default to its help, unless the help states it already or there is none to state."""

    def _get_help_string(self, action):
        text = action.help or ""
        # Identity, not equality: a default of 0 is stated (0 == False).
        unstated = action.default is None or action.default is False or action.default is argparse.SUPPRESS
        if unstated or action.required or "default" in text or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command; it imports nothing beyond the standard library."""
    parser = argparse.ArgumentParser(
        prog="interact", formatter_class=_HelpFormatter,
        description="INTERACT interactive motion planner: plan scenes, run closed-loop SUMO benchmarks against "
                    "PDM-Closed, and draw what the planner saw. Start with `interact demo`.",
        epilog="`interact COMMAND --help` describes each command's options.")
    parser.add_argument("--version", action=_VersionAction, help="print the versions of interact, SUMO, numba and "
                        "torch, then exit")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (anywhere on the line)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, help: str, description: str | None = None) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, description=description or help, formatter_class=_HelpFormatter)

    p = command("plan", "plan one scene file and print the candidates' scores, the plan and its timings",
                "Plan one scene file (docs/scene-format.md; a recording first goes through `interact import`). "
                "Prints the candidates' score terms, the plan and the timings of a warm cycle and of the process's "
                "first (which loads, and after installing compiles, the numba kernels).")
    p.add_argument("scene", help="scene file (.json; e.g. interact/scenes/data/reference.json)")
    p.add_argument("--planner", type=_scene_planner, choices=PLANNERS, default="interact", help="the planner")
    p.add_argument("--predictor", choices=PREDICTORS, default="cv",
                   help="INTERACT's predictor: constant velocity, or the learned model conditioned on each anchor "
                        "(smart) or not (smart-uncond; both need torch)")
    p.add_argument("--seed", type=int, default=0, help="seed of INTERACT's CEM sampling")
    p.add_argument("--json", action="store_true", help="print JSON (trajectory, scores, timings, config) instead "
                   "of the summary")
    p.add_argument("--png", default=None, metavar="FILE", help="also draw a bird's-eye view of the cycle to this PNG")
    p.add_argument("--strict", action="store_true", help="exit 3 when the plan is the planner's fallback (a "
                   "controlled stop); without it a warning line says so")
    p.set_defaults(func=_cmd_plan)

    p = command("demo", "INTERACT vs PDM-Closed in closed loop on six SUMO lane-change scenarios, with a report and "
                "a video", "The README's main job: INTERACT and PDM-Closed on six lane-change scenarios in SUMO "
                "(several minutes on 2 cores; the first run after installing also compiles the kernels, ~20 s). "
                "Writes results, a report.html and one video to --out.")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--workers", type=int, default=None, help="parallel scenarios (default: the CPU count)")
    p.set_defaults(func=_cmd_demo)

    p = command("render", "closed-loop video (GIF / MP4) of one scenario from stored run logs")
    p.add_argument("run_dir", nargs="?", default=None,
                   help="benchmark output folder (logs/<planner>/<scenario>/) or one run log's folder")
    p.add_argument("--scenario", default=None, help="scenario id (required for a benchmark folder)")
    p.add_argument("--planner", default=None, help="planner whose run to show (default: the first that ran it)")
    p.add_argument("--format", choices=("gif", "mp4"), default=None,
                   help="video format (default: from -o's suffix, else mp4 where the [mp4] extra is installed, "
                        "else gif)")
    p.add_argument("-o", "--output", default=None,
                   help="video file (default: RUN_DIR/videos/<planner>/<scenario>.<format>, where the report looks)")
    p.add_argument("--stride", type=_positive, default=1, help="show every N-th logged step (1: real time at "
                   "10 fps)")
    p.add_argument("--bench", action="store_true", help="instead of a video, print the median ms per frame of the "
                   "bird's-eye view and of a video frame at --agents agents")
    p.add_argument("--agents", type=int, default=40, help="agents in view for --bench")
    p.add_argument("--repeat", type=_positive, default=20, help="frames timed per picture for --bench")
    p.set_defaults(func=_cmd_render)

    p = command("report", "HTML report of a benchmark output folder (tables, videos, failures, timings, plots)")
    p.add_argument("results_dir", help="benchmark output folder (results.parquet, config.json, logs/, videos/)")
    p.add_argument("-o", "--output", default=None, help="HTML file (default: RESULTS_DIR/report.html); its videos "
                   "are copied to <stem>_files/ beside it")
    p.add_argument("--videos", type=_video_count, default=0, metavar="N|all",
                   help="render this many missing videos from the run logs first, or 'all' (default 0)")
    p.add_argument("--format", choices=("gif", "mp4"), default=None,
                   help="format of the videos rendered (default: mp4 where the [mp4] extra is installed, else gif)")
    p.set_defaults(func=_cmd_report)

    p = command("latency", "per-stage planning latency (median, p95) on the reference scene, with PDM-Closed's "
                "in the same process")
    p.add_argument("--planner", type=_scene_planner, choices=PLANNERS, default="interact", help="the planner timed")
    p.add_argument("--predictor", choices=PREDICTORS, default="cv", help="INTERACT's predictor (see `plan`)")
    p.add_argument("--repeat", type=_positive, default=30, help="timed warm cycles per planner")
    p.add_argument("--seed", type=int, default=0, help="seed of INTERACT's CEM sampling")
    p.add_argument("--scene", default=None, help="scene file (default: the reference scene)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=_cmd_latency)

    p = command("bench", "benchmark of planners: closed loop on the SUMO suites, log replay on recorded scenes "
                         "(commonroad:, av2:, womd:)")
    p.add_argument("--suite", required=True, help="suite name(s), comma separated (`interact scenarios list`; "
                   "commonroad:DIR / av2:DIR / womd:DIR replay recordings)")
    p.add_argument("--planner", required=True,
                   help=f"planner name(s), comma separated ({', '.join(BENCH_PLANNERS)}, {LOG_PLANNER}; {SUMO_DRIVER}: "
                        f"SUMO's driver; {LOG_PLANNER}: a recording's own ego)")
    p.add_argument("--predictor", choices=PREDICTORS, default="cv", help="INTERACT's predictor (see `plan`)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: the CPU count; 0: "
                   "sequential, in this process)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray (extra [ray]): a local instance with --workers CPUs, or the cluster at ADDRESS")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                   help="seconds a task may run before it is killed and recorded as failed")
    p.add_argument("--mode", choices=("reactive", "nonreactive"), default="reactive",
                   help="SUMO agents react to the ego, or replay the expert run (recorded suites: see --reactive)")
    p.add_argument("--reactive", action="store_true", help="recorded suites: agents follow their logged paths and "
                   "brake for the ego (IDM), instead of replaying blindly")
    p.add_argument("--limit", type=int, default=None, help="run only the first N scenarios of each suite "
                   "(default: all)")
    p.add_argument("--resume", action="store_true", help="keep the finished runs in --out and run the rest; says "
                   "how many were kept")
    p.add_argument("--out", default="out/bench", help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in --out "
                   "(without it, or --resume, such an --out is refused)")
    p.set_defaults(func=_cmd_bench)

    p = command("compare", "paired per-scenario score difference of a planner and a baseline, with a 95 %% "
                "bootstrap interval, per suite")
    p.add_argument("results_dirs", nargs="+", metavar="RESULTS_DIR",
                   help="interact bench output folder(s); each planner's rows come from the first one that has it")
    p.add_argument("--baseline", required=True, help="the planner compared against (e.g. pdm-closed)")
    p.add_argument("--planner", default="interact", help="the planner compared")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=_cmd_compare)

    p = command("import", "import a recorded scene (CommonRoad, Argoverse 2, Waymo Open Motion) to a scene file")
    p.add_argument("source", choices=("commonroad", "av2", "womd"), help="the recording's format")
    p.add_argument("path", help="CommonRoad: the .xml / .pb file; av2: the scenario folder (scenario_*.parquet + map "
                                "JSON); womd: FILE.tfrecord[:INDEX] (record INDEX, default 0)")
    p.add_argument("-o", "--out", required=True, help="scene file to write (.json; docs/scene-format.md)")
    p.add_argument("--step", type=int, default=None,
                   help="the scene's current recording step (default: the planning problem's / AV2's step 49 / "
                        "WOMD's current_time_index)")
    p.set_defaults(func=_cmd_import)

    p = command("scenarios", "list the benchmark's scenarios or export one's first frame as a scene")
    scen = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    q = scen.add_parser("list", help="id, type, density, behaviour, seed and duration of each scenario",
                        formatter_class=_HelpFormatter)
    q.add_argument("--suite", default=None, help="only this suite (default: all)")
    q.add_argument("--json", action="store_true", help="print JSON instead of the table")
    q.set_defaults(func=_cmd_scenarios_list)
    q = scen.add_parser("export", help="write a scenario's first frame (what the planner sees at step 0) as a scene",
                        formatter_class=_HelpFormatter)
    q.add_argument("id", help="scenario id (interact scenarios list)")
    q.add_argument("-o", "--out", required=True, help="scene file to write (docs/scene-format.md)")
    q.set_defaults(func=_cmd_scenarios_export)

    p = command("bench-sim", "closed-loop simulation overhead per step at N vehicles (planner excluded)")
    p.add_argument("--vehicles", type=int, default=100, help="vehicles in the simulation")
    p.add_argument("--steps", type=int, default=200, help="simulation steps timed (0.1 s each)")
    p.add_argument("--seed", type=int, default=0, help="SUMO's seed")
    p.add_argument("--json", action="store_true", help="print JSON instead of the summary")
    p.set_defaults(func=_cmd_bench_sim)

    p = command("datagen", "multi-agent SUMO logs for training the learned predictor")
    p.add_argument("--out", required=True, help="output folder (train/, validation/, manifest.json)")
    p.add_argument("--scenarios", type=int, default=400, help="number of scenarios (one shard each)")
    p.add_argument("--suites", default=None, help="suites whose scenario types are re-seeded (default: all types)")
    p.add_argument("--start", type=int, default=0, help="first scenario index (a later batch continues)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario and ego-driver draws")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.set_defaults(func=_cmd_datagen)

    p = command("train", "train the SMART-style predictor on `interact datagen` shards (needs torch)")
    p.add_argument("--data", required=True, help="datagen output folder (train/, val/ or validation/)")
    p.add_argument("--out", required=True, help="checkpoint path (writes PATH, PATH.sha256, PATH.json)")
    p.add_argument("--minutes", type=float, default=None, help="time budget of the training loop (default: none)")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default 32 unless --steps/--minutes)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (exact reproduction of a model card; "
                   "default: from --epochs)")
    p.add_argument("--batch-size", type=int, default=None, help="windows per step (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and batching")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="auto: cuda where available")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (2 on an idle 2-core machine)")
    p.set_defaults(func=_cmd_train)

    p = command("predict-eval", "held-out accuracy, collisions and conditioning effect of predictors")
    p.add_argument("--data", default="out/predict-eval-data",
                   help="datagen folder whose validation/ shards are evaluated (generated when missing)")
    p.add_argument("--predictors", default="cv", help=f"predictor names, comma separated ({', '.join(PREDICTORS)})")
    p.add_argument("--scenarios", type=int, default=150, help="held-out scenarios to generate when --data is missing")
    p.add_argument("--suites", default=None, help="suites of the generated held-out scenarios (default: all types)")
    p.add_argument("--max-logs", type=int, default=None, help="evaluate only the first N shards (default: all)")
    p.add_argument("--workers", type=int, default=2, help="worker processes generating the held-out scenarios")
    p.add_argument("--samples", type=int, default=6, help="samples per situation for min-over-samples figures")
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument("--av2", default=str(_SHARED_AV2), help="folder of Argoverse 2 scenes for the zero-shot ADE "
                   "('' to skip)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the report")
    p.set_defaults(func=_cmd_predict_eval)
    return parser


def _input_error(exc: Exception) -> bool:
    """Whether ``exc`` is bad input that the user can fix (one line, exit 2): an invalid scene, a bad recording, a
    missing or invalid checkpoint. Looked up in ``sys.modules``: only a command that loaded a module can raise its
    errors, and importing them here would cost every command their imports."""
    kinds = [getattr(sys.modules.get(module), name, None) for module, name in (
        ("interact.core.errors", "InvalidSceneError"), ("interact.io", "SceneImportError"),
        ("interact.prediction.smart.checkpoint", "CheckpointError"))]
    return any(kind is not None and isinstance(exc, kind) for kind in kinds)


def _missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The install hint for an optional package that is not installed, or None when ``exc`` is about another."""
    top = (exc.name or "").split(".")[0]
    if top not in EXTRAS:
        return None
    hint = f"pip install -e '.[{EXTRAS[top]}]'"
    if top == "torch":
        hint += " (CPU-only build: pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu)"
    return f"this needs the optional package {top}: {hint}"


def main(argv: list[str] | None = None) -> int:
    from interact.cli_errors import check_arguments, guarded, take_debug  # the error boundary (exit codes)

    argv, debug = take_debug(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    return guarded(lambda: check_arguments(args) or _run(args), argv, debug)


def _run(args) -> int:
    try:
        return args.func(args)
    except ModuleNotFoundError as exc:
        hint = _missing_extra(exc)
        if hint is None:
            raise
        return _usage_error(hint)
    except Exception as exc:
        if not _input_error(exc):
            raise
        return _usage_error(str(exc))


if __name__ == "__main__":
    sys.exit(main())
