"""Log replay: the planner drives the ego in closed loop while the recorded agents replay (non-reactive).

nuPlan's CLS-NR setup (REFERENCE §3.1): the agents follow their recording whatever the ego does, the ego is
driven by the same loop as in ``interact.sim.engine.closed_loop`` (``PlannerDriver``: the scene with 2 s of agent
history from ``AgentHistory``, ``planner.plan``, one DT of ``control.track`` with actuator lags) and the result is
the same ``RunLog``, so the same metrics (``interact.sim.metrics``) score it. Two sources of recordings:

* real recorded scenes (``interact.io``: CommonRoad, Argoverse 2) through ``replay_from_import``: the ego starts
  from the planning problem's initial state (AV2: the AV at the current step) and the run lasts to the end of the
  recording. The progress reference (``RunLog.expert``) is the recorded ego where there is one (AV2), else the
  distance to the goal region along the route (``goal_reference``);
* a SUMO scenario in non-reactive mode (``nonreactive_loop``): the agents replay the tracks of the expert run
  (``interact.sim.engine.expert_log``, SUMO's own driver as the ego), which is also the progress reference.

Whether the ego reached the goal region is one extra reported term (``goal_reached``), not part of the CLS
product or weighted mean. Steps are ``DT`` apart; log step 0 is the ego's start.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from interact.core.control import LQRConfig
from interact.core.dynamics import STATE_DIM, StateIndex, center_xy, state_from_ego
from interact.core.geometry import interpolate_polyline, project_to_polyline, wrap_angle
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, Route, SignalState, VehicleParams
from interact.io import EgoTrack, GoalRegion, ImportedScene
from interact.planning.result import Planner
from interact.sim.engine import (
    HISTORY_STEPS,
    AgentBoxes,
    AgentHistory,
    PlannerDriver,
    ScenarioRun,
    expert_log,
    goal_metadata,
)
from interact.sim.goal import Goal
from interact.sim.log import RunLog, Tracks
from interact.sim.metrics import MetricResult

NONREACTIVE = "nonreactive"
"""``RunLog.metadata['mode']`` of a replayed run (``closed_loop`` writes ``reactive``)."""


@dataclass(frozen=True, eq=False)
class Replay:
    """A recording to drive through: the map ``road``, the ego's ``route`` and ``vehicle``, the ego's rear-axle
    state ``start`` (7,) at recording step ``start_step``, the recorded ``agents`` (row t = recording step t), the
    number of ``steps`` to run (rows ``start_step .. start_step + steps`` must exist), the progress reference
    ``expert`` (M+1, 7) rear-axle states from the start, the ``goal`` region in recording steps (None: none
    reported), the kind of reference (``expert_kind``, into ``RunLog.metadata['expert']``) and the run's ids.
    ``finish``: a SUMO scenario's goal, at which the run ends early as ``closed_loop`` does (None: no early end).
    ``signals``: the traffic-signal states of each recording row (``ImportedScene.signals``; empty: none)."""

    road: RoadMap
    route: Route
    vehicle: VehicleParams
    start: np.ndarray
    agents: Tracks
    start_step: int
    steps: int
    expert: np.ndarray
    expert_kind: str
    goal: GoalRegion | None = None
    scenario_id: str = ""
    seed: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)
    finish: Goal | None = None
    signals: tuple[tuple[SignalState, ...], ...] = ()

    def __post_init__(self):
        rows = self.agents.x.shape[0]
        if self.steps < 1 or not 0 <= self.start_step <= rows - 1 - self.steps:
            raise ValueError(f"Replay: {self.steps} steps from step {self.start_step} need recording rows up to "
                             f"{self.start_step + self.steps}, the recording has {rows}")


# ---------------------------------------------------------------------------------------------- recordings
def tracks_from_agents(agents: Agents) -> Tracks:
    """An importer's whole-recording ``Agents`` (A, T) as time-major ``Tracks`` (T, A)."""
    return Tracks(agents.ids, agents.types, agents.length, agents.width,
                  *(np.ascontiguousarray(getattr(agents, k).T) for k in ("x", "y", "heading", "vx", "vy", "valid")))


def frame(tracks: Tracks, step: int) -> AgentBoxes:
    """The agents observed at row ``step`` of ``tracks``, as one ``AgentBoxes`` snapshot (for ``AgentHistory``)."""
    cols = np.flatnonzero(tracks.valid[step])
    return AgentBoxes(tuple(tracks.ids[c] for c in cols), tracks.length[cols], tracks.width[cols],
                      tracks.x[step, cols], tracks.y[step, cols], tracks.heading[step, cols], tracks.vx[step, cols],
                      tracks.vy[step, cols], types=tracks.types[cols])


def recorded_ego_states(track: EgoTrack, first: int, last: int) -> np.ndarray:
    """The recorded ego's observed steps ``first .. last`` as rear-axle states (M+1, 7): acceleration and yaw rate
    by central differences of the recorded speed and heading (the recording has neither), steering angle 0."""
    rows = np.arange(first, last + 1)
    rows = rows[track.valid[rows]]
    heading = np.unwrap(track.heading[rows])
    times = rows * DT
    many = len(rows) > 1
    accel = np.gradient(track.speed[rows], times) if many else np.zeros(len(rows))
    yaw_rate = np.gradient(heading, times) if many else np.zeros(len(rows))
    states = np.zeros((len(rows), STATE_DIM))
    states[:, StateIndex.X], states[:, StateIndex.Y] = track.x[rows], track.y[rows]
    states[:, StateIndex.HEADING] = wrap_angle(heading)
    states[:, StateIndex.SPEED], states[:, StateIndex.ACCEL], states[:, StateIndex.YAW_RATE] = (
        track.speed[rows], accel, yaw_rate)
    return states


def goal_reference(road: RoadMap, route: Route, vehicle: VehicleParams, start: np.ndarray, goal: GoalRegion,
                   steps: int) -> np.ndarray:
    """The progress reference (2, 7) of a recording without a recorded ego: the start and a state whose box centre
    lies on the route centreline where the goal region begins, so that ``ego_progress_along_expert_route``
    measures progress against the distance to the goal region.

    The goal region begins at the start of the first route lane among ``goal.lane_ids``, else at the projection
    of ``goal.xy``, else at the first projection of the first goal shape's vertices; a goal
    that is only a time interval is as far as the ego's start speed carries it in
    ``steps`` DT. A region already reached (behind the ego's centre) makes the reference distance 0.
    """
    xy, s = road.chain_polyline(route.lane_ids)
    s_ego = float(project_to_polyline(center_xy(start, vehicle)[None], xy, s)[0][0])
    on_route = [lane_id for lane_id in route.lane_ids if lane_id in goal.lane_ids]
    if on_route:
        s_goal = float(project_to_polyline(road.lanes[on_route[0]].centerline[:1], xy, s)[0][0])
    elif goal.xy is not None:
        s_goal = float(project_to_polyline(np.asarray(goal.xy, float)[None], xy, s)[0][0])
    elif goal.shapes:  # where the route comes nearest to the first shape's vertices
        s_goal = float(np.min(project_to_polyline(np.asarray(goal.shapes[0], float), xy, s)[0]))
    else:
        s_goal = min(s_ego + max(float(start[StateIndex.SPEED]), 0.0) * steps * DT, float(s[-1]))
    (cx, cy), heading = interpolate_polyline(xy, s, np.array(max(s_goal, s_ego)))
    d = vehicle.rear_axle_to_center
    target = np.zeros(STATE_DIM)
    target[StateIndex.X], target[StateIndex.Y] = cx - d * np.cos(heading), cy - d * np.sin(heading)
    target[StateIndex.HEADING] = heading
    return np.stack([np.asarray(start, float), target])


def replay_from_import(imported: ImportedScene, scenario_id: str = "", max_steps: int | None = None) -> Replay:
    """The ``Replay`` of an imported recording (module docstring): from the scene's current step to the end of the
    recording (at most ``max_steps`` steps; AV2: also no further than the recorded ego)."""
    scene = imported.scene
    start_step = int(scene.timestep)
    last = imported.recorded.x.shape[1] - 1
    if imported.ego is not None:
        last = min(last, int(np.flatnonzero(imported.ego.valid)[-1]))
    steps = last - start_step if max_steps is None else min(last - start_step, max_steps)
    start = state_from_ego(scene.ego)
    if imported.ego is not None:
        expert, kind = recorded_ego_states(imported.ego, start_step, start_step + steps), "recorded_ego"
    else:
        expert = goal_reference(scene.map, scene.route, scene.vehicle, start, imported.goal, steps)
        kind = "goal_region"
    return Replay(scene.map, scene.route, scene.vehicle, start, tracks_from_agents(imported.recorded), start_step,
                  steps, expert, kind, imported.goal, scenario_id or str(scene.metadata.get("name", "")),
                  metadata={k: scene.metadata[k] for k in ("source", "name", "file") if k in scene.metadata},
                  signals=imported.signals)


# ---------------------------------------------------------------------------------------------- runs
def _goal_document(goal: GoalRegion, start_step: int) -> dict[str, Any]:
    """``RunLog.metadata['goal']``: the goal region with its steps counted from the log's step 0; ``any_of``: its
    alternatives (each such a document, the goal is reached when one is), empty for a single region."""
    return {
        "lane_ids": list(goal.lane_ids),
        "xy": None if goal.xy is None else np.asarray(goal.xy, float).tolist(),
        "radius_m": float(goal.radius),
        "shapes": [np.asarray(p, float).tolist() for p in goal.shapes],
        "steps": None if goal.steps is None else [goal.steps[0] - start_step, goal.steps[1] - start_step],
        "speed": None if goal.speed is None else list(goal.speed),
        "heading": None if goal.heading is None else list(goal.heading),
        "any_of": [_goal_document(g, start_step) for g in goal.alternatives],
    }


def log_replay(replay: Replay, planner: Planner, lqr: LQRConfig | None = None) -> RunLog:
    """Drive ``planner`` through ``replay`` (module docstring) -> ``RunLog`` of ``replay.steps + 1`` steps.

    The agents' history before the start is the recording's (up to ``HISTORY_STEPS``); the run ends early at
    ``replay.finish``. ``metadata``: the ``PlannerDriver`` fields (mode ``nonreactive``), the recording's own
    metadata, ``start_step``, where the replay has a goal region ``goal`` (``goal_reached`` reads it) and where it
    has a ``finish`` the steps at which ego and expert reach it (``goal_metadata``, as ``closed_loop``).
    """
    driver = PlannerDriver(planner, replay.road, replay.route, replay.vehicle, lqr)
    history = AgentHistory()
    for row in range(max(0, replay.start_step - HISTORY_STEPS + 1), replay.start_step):
        history.push(frame(replay.agents, row))
    state = np.asarray(replay.start, float).copy()
    states = [state]
    for t in range(replay.steps):
        t0 = time.perf_counter()
        step = replay.start_step + t
        history.push(frame(replay.agents, step))
        state = driver.step(state, history.agents(), step, replay.signals[step] if replay.signals else ())
        driver.lap(t0)
        states.append(state)
        if replay.finish is not None and replay.finish.reached(state, replay.vehicle):
            break
    rows = slice(replay.start_step, replay.start_step + len(states))
    tr = replay.agents
    tracks = Tracks(tr.ids, tr.types, tr.length, tr.width,
                    *(getattr(tr, k)[rows] for k in ("x", "y", "heading", "vx", "vy", "valid")))
    metadata = {**driver.metadata(replay.expert_kind, mode=NONREACTIVE), **replay.metadata,
                "start_step": replay.start_step}
    ego = np.array(states)
    if replay.goal is not None:
        metadata["goal"] = _goal_document(replay.goal, replay.start_step)
    if replay.finish is not None:
        metadata.update(goal_metadata(replay.finish, ego, replay.expert, replay.vehicle))
    return RunLog(replay.road, replay.route, ego, tracks, replay.expert, replay.vehicle, replay.scenario_id,
                  replay.seed, metadata, plan_xy=driver.plan_xy(len(ego)))


def nonreactive_loop(run: ScenarioRun, planner: Planner, lqr: LQRConfig | None = None) -> RunLog:
    """``run`` in non-reactive mode: SUMO's own driver drives the ego once (``expert_log``), then ``planner`` drives
    the ego from the same start while every agent replays that expert run's tracks exactly (``log_replay``); the
    expert run is the progress reference. It ends where ``closed_loop`` would, when the ego reaches the goal, and
    at the latest where the expert run ended (at ``run.steps``, its own goal, or where SUMO's ego left the network):
    beyond it there are no agent tracks to replay."""
    expert = expert_log(run)
    start = state_from_ego(run.ego_start.state(expert.map))
    replay = Replay(expert.map, expert.route, run.vehicle, start, expert.agents, 0,
                    min(run.steps, expert.num_steps - 1), expert.ego, "sumo_driver", scenario_id=run.scenario_id,
                    seed=run.seed, finish=run.goal(expert.map))
    return log_replay(replay, planner, lqr)


# ---------------------------------------------------------------------------------------------- goal
def goal_reached(log: RunLog) -> MetricResult | None:
    """Whether the ego reached the goal region in ``log.metadata['goal']`` (``log_replay``), None without one.

    Reached at a step where every condition the goal sets holds (``interact.io.GoalRegion``): the ego's box centre
    in a goal lane, its rear axle within the radius of the goal point, the step in the goal's interval, its speed
    and heading in their intervals. A goal that is only a time interval is reached by lasting into it. Score 1 or
    0; details: the first such step (None if never).
    """
    doc = log.metadata.get("goal")
    if doc is None:
        return None
    ok = _goal_steps(log, doc)
    first = int(np.argmax(ok)) if ok.any() else None
    return MetricResult(float(ok.any()), {"first_step": first})


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: whether each point (N, 2) lies inside the polygon (V, 2) (even-odd rule, one crossing test per
    edge)."""
    x, y = points[:, :1], points[:, 1:]
    a, b = polygon, np.roll(polygon, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.count_nonzero(crosses & (x < x_cross), axis=1) % 2 == 1


def _goal_steps(log: RunLog, doc: dict[str, Any]) -> np.ndarray:
    """(N+1,) bool: the steps of ``log`` at which the goal document ``doc`` (``_goal_document``) holds."""
    ego = log.ego
    if doc.get("any_of"):
        return np.any([_goal_steps(log, alternative) for alternative in doc["any_of"]], axis=0)
    ok = np.ones(len(ego), dtype=bool)
    if doc["lane_ids"]:
        index = [log.map.lane_index[i] for i in doc["lane_ids"] if i in log.map.lane_index]
        ok &= np.isin(log.map.lanes_at(center_xy(ego, log.vehicle)), index).any(axis=-1)
    if doc["xy"] is not None:
        ok &= np.hypot(*(ego[:, :2] - np.asarray(doc["xy"], float)).T) <= doc["radius_m"]
    if doc.get("shapes"):
        centre = center_xy(ego, log.vehicle)
        ok &= np.any([_inside(centre, np.asarray(p, float)) for p in doc["shapes"]], axis=0)
    if doc["steps"] is not None:
        t = np.arange(len(ego))
        ok &= (t >= doc["steps"][0]) & (t <= doc["steps"][1])
    if doc["speed"] is not None:
        v = ego[:, StateIndex.SPEED]
        ok &= (v >= doc["speed"][0]) & (v <= doc["speed"][1])
    if doc["heading"] is not None:
        lo, hi = doc["heading"]
        if hi - lo < 2.0 * np.pi:  # an interval of a full turn or more holds every heading
            ok &= np.mod(ego[:, StateIndex.HEADING] - lo, 2.0 * np.pi) <= np.mod(hi - lo, 2.0 * np.pi)
    return ok
