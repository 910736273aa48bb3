"""Rendering speed: median milliseconds per frame of the single-cycle view and of a video frame at a given number
of agents, all of them in view (``interact render --bench``). A benchmark command, never a timed unit test."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from interact.core.dynamics import state_from_ego
from interact.core.types import Agents, Scene
from interact.planning.interact_planner import InteractPlanner
from interact.scenes.synthetic import RoadSpec, dense_traffic_scene
from interact.sim.log import RunLog, Tracks
from interact.viz.bev import render_plan
from interact.viz.video import RunFrames, VideoConfig

_BENCH_ROAD = RoadSpec(num_lanes=6, length=300.0)


def crowded_scene(num_agents: int = 40, seed: int = 0) -> Scene:
    """A six-lane road in dense traffic (gaps 4-8 m) keeping the ``num_agents`` agents nearest to the ego."""
    scene = dense_traffic_scene(seed, _BENCH_ROAD, ego_lane=2, ego_s=120.0, gap_range=(4.0, 8.0))
    a = scene.agents
    if a.num < num_agents:
        raise ValueError(f"the benchmark road holds {a.num} agents, fewer than {num_agents}")
    dist = np.hypot(*(a.current_xy() - scene.ego.center_xy(scene.vehicle)).T)
    keep = np.sort(np.argsort(dist, kind="stable")[:num_agents])
    agents = Agents(tuple(a.ids[i] for i in keep), a.types[keep], a.length[keep], a.width[keep], a.x[keep],
                    a.y[keep], a.heading[keep], a.vx[keep], a.vy[keep], a.valid[keep])
    return replace(scene, agents=agents)


def scene_run_log(scene: Scene, plan_xy: np.ndarray) -> RunLog:
    """A run log of the scene's agent history (H steps) with the ego holding its speed and one plan per step."""
    a = scene.agents
    steps = a.history_len
    state = state_from_ego(scene.ego)
    ego = np.repeat(state[None], steps, axis=0)
    travelled = (np.arange(steps) - (steps - 1)) * 0.1 * scene.ego.speed  # back in time to the scene's ego
    ego[:, 0] += travelled * np.cos(scene.ego.heading)
    ego[:, 1] += travelled * np.sin(scene.ego.heading)
    tracks = Tracks(a.ids, a.types, a.length, a.width, a.x.T, a.y.T, a.heading.T, a.vx.T, a.vy.T, a.valid.T)
    plans = np.repeat(plan_xy[None].astype(np.float32), steps, axis=0) + (ego[:, None, :2] - ego[-1, :2])
    return RunLog(scene.map, scene.route, ego, tracks, ego, scene.vehicle, "bench", 0, {"planner": "interact"},
                  plan_xy=plans.astype(np.float32))


def _median_ms(fn, repeat: int, warmup: int = 2) -> tuple[float, float, float]:
    """Median and p95 wall time and median CPU time of this process [ms] of ``fn()``: on a shared machine the CPU
    time is the cost of the frame itself, the wall time adds the waits for a core."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return float(np.median(wall)), float(np.percentile(wall, 95)), float(np.median(cpu))


def frame_benchmark(num_agents: int = 40, repeat: int = 20) -> dict[str, float]:
    """Median and p95 wall time and median CPU time [ms] (``<name>_ms``, ``<name>_p95_ms``, ``<name>_cpu_ms``) of:
    ``render_plan`` of an INTERACT cycle (5 anchors, predictions, CEM samples) drawn to pixels (``view``) and also
    written as PNG (``view_png``); a video frame (``video``); and the number of agents in each picture
    (``view_agents``, ``video_agents``)."""
    scene = crowded_scene(num_agents)
    result = InteractPlanner().plan(scene)
    xy = scene.agents.current_xy()
    radius = float(np.abs(xy - scene.ego.center_xy(scene.vehicle)).max()) + 6.0

    def view():
        render_plan(scene, result, radius=radius).canvas.draw()

    def view_png():
        import io

        render_plan(scene, result, radius=radius).savefig(io.BytesIO(), format="png")

    log = scene_run_log(scene, result.trajectory.poses[:41, :2])
    span = np.ptp(np.concatenate([xy, log.ego[:, :2]]), axis=0)
    cfg = VideoConfig(view_m=float(max(span[0] + 12.0, (span[1] + 12.0) * 960 / 540)), lookahead_m=0.0)
    frames = RunFrames(log, cfg)
    last = log.num_steps - 1
    counter = iter(range(10**9))

    def video():
        frames.frame(next(counter) % log.num_steps)

    out = {}
    for name, fn in (("view", view), ("view_png", view_png), ("video", video)):
        out[f"{name}_ms"], out[f"{name}_p95_ms"], out[f"{name}_cpu_ms"] = _median_ms(fn, repeat)
    out["view_agents"] = int(len(xy))
    frames.draw(last)
    (x0, x1), (y0, y1) = frames.ax.get_xlim(), frames.ax.get_ylim()
    x, y = log.agents.x[last], log.agents.y[last]
    inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    out["video_agents"] = int(inside.sum())
    return out
