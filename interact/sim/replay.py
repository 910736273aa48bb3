"""Log replay: the planner drives the ego in closed loop while the recorded agents replay (non-reactive).

nuPlan's CLS-NR setup (REFERENCE §3.1): the agents follow their recording whatever the ego does, the ego is
driven by the same loop as in ``interact.sim.engine.closed_loop`` (``PlannerDriver``: the scene with 2 s of agent
history from ``AgentHistory``, ``planner.plan``, one DT of ``control.track`` with actuator lags) and the result is
the same ``RunLog``, so the same metrics (``interact.sim.metrics``) score it. Two sources of recordings:

* real recorded scenes (``interact.io``: CommonRoad, Argoverse 2, Waymo Open Motion) through ``replay_from_import``:
  the run lasts to the end of the recording. Where the ego was recorded (AV2, WOMD) the run starts from its logged
  state at the current step (``recorded_ego_states``: derivatives over the whole track, so the first state has the
  same central differences as every other) and the recorded ego is the progress reference (``RunLog.expert``);
  ``expert_replay`` scores that recorded ego itself as a run (the benchmark's planner ``log``). CommonRoad records
  only the planning problem's initial state: the run starts there and the reference is the distance to the goal
  region along the route (``goal_reference``);
* a SUMO scenario in non-reactive mode (``nonreactive_loop``): the agents replay the tracks of the expert run
  (``interact.sim.engine.expert_log``, SUMO's own driver as the ego), which is also the progress reference.

The agents replay blindly unless ``log_replay`` is given a ``ReactiveConfig`` (vehicles brake for the ego along
their logged paths, IDM's interaction term). ``blind_collisions`` marks the collisions nuPlan's non-reactive caveat
applies to: with an agent that replays its log while the ego is off its logged path.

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
from interact.core.types import Agents, AgentType, Route, SignalState, VehicleParams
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
REACTIVE = "reactive"
"""``RunLog.metadata['mode']`` of a replay whose vehicles react to the ego (``ReactiveConfig``)."""
LOG_PLANNER = "log"
"""The benchmark's planner name of the recorded ego itself (``expert_replay``)."""
STEERING_MIN_SPEED = 0.5
"""[m/s] below it a recorded ego's steering angle is taken as 0 (``recorded_ego_states``): the yaw rate of a
creeping car is mostly heading noise."""
OFF_LOG_M = 1.0
"""[m] the ego counts as off its logged path at a step where its rear axle is farther than this from the recorded
ego's at the same step (``blind_collisions``): a recorded agent reacted to where the logged ego was then, and
1 m is about the error of the recordings' own boxes."""


class NoRecordedEgo(ValueError):
    """A recording without a recorded ego (CommonRoad: only the planning problem's initial state) has no expert
    log to score (``expert_replay``)."""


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


def recorded_ego_states(track: EgoTrack, first: int, last: int, vehicle: VehicleParams | None = None) -> np.ndarray:
    """The recorded ego's observed steps ``first .. last`` as rear-axle states (M+1, 7): acceleration and yaw rate
    by central differences of the recorded speed and heading (the recording has neither), steering angle from the
    yaw rate through the kinematic bicycle, tan(delta) = L omega / v (``vehicle``'s wheel base; 0 without one or
    below 0.5 m/s, where the yaw rate says nothing about the steering).

    The differences are taken over the whole recorded track and then cut to ``first .. last``: cut first, the row
    at ``first`` would get a one-sided difference that ignores the ego's history before it (a jump in acceleration
    that nuPlan's comfort filters read as jerk at the run's start)."""
    rows = np.flatnonzero(track.valid)
    heading = np.unwrap(track.heading[rows])
    times = rows * DT
    many = len(rows) > 1
    accel = np.gradient(track.speed[rows], times) if many else np.zeros(len(rows))
    yaw_rate = np.gradient(heading, times) if many else np.zeros(len(rows))
    keep = (rows >= first) & (rows <= last)
    states = np.zeros((int(keep.sum()), STATE_DIM))
    states[:, StateIndex.X], states[:, StateIndex.Y] = track.x[rows[keep]], track.y[rows[keep]]
    states[:, StateIndex.HEADING] = wrap_angle(heading[keep])
    speed = track.speed[rows[keep]]
    states[:, StateIndex.SPEED], states[:, StateIndex.ACCEL], states[:, StateIndex.YAW_RATE] = (
        speed, accel[keep], yaw_rate[keep])
    if vehicle is not None:
        moving = np.abs(speed) >= STEERING_MIN_SPEED
        steer = np.arctan(vehicle.wheel_base * yaw_rate[keep] / np.where(moving, speed, 1.0))
        states[:, StateIndex.STEER] = np.where(moving, np.clip(steer, -vehicle.max_steering_angle,
                                                                  vehicle.max_steering_angle), 0.0)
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
    if imported.ego is not None:
        expert = recorded_ego_states(imported.ego, start_step, start_step + steps, scene.vehicle)
        # The run starts from the logged state itself, as its expert row does: the scene's ego has the importer's
        # acceleration (fitted over 0.5 s) and no yaw rate, a different state at the same instant whose jump to the
        # next tracked one the comfort filters would read as the planner's jerk.
        start, kind = expert[0].copy(), "recorded_ego"
    else:
        start = state_from_ego(scene.ego)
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


@dataclass(frozen=True)
class ReactiveConfig:
    """The reactive replay's agents (``log_replay(..., reactive=...)``): each vehicle and cyclist drives along its
    own logged path (box centres of its recorded steps) and keeps to its logged progress, except that IDM's
    interaction term brakes it for the ego when the ego's box is ahead on that path (within ``lookahead`` along it,
    within half the two widths + ``lateral_margin`` across it):

        a = a_max (1 - (s* / g)^2),  s* = s0 + v T + v (v - v_ego) / (2 sqrt(a_max b)),
        v' = max(0, min(v_log', v + a DT)),

    g the bumper-to-bumper gap along the path, v_ego the ego's speed along the agent's heading, v_log' the speed
    that puts the agent back on its logged progress at the next step (held back, it catches up at most at
    ``catch_up_accel``). An agent the ego never holds back replays its log exactly. Pedestrians, static objects and
    agents that move less than ``min_path_m`` replay. IDM's parameters are Treiber's city values."""

    max_accel: float = 1.5
    """a_max [m/s^2]."""
    comfortable_decel: float = 2.0
    """b [m/s^2]."""
    min_gap: float = 2.0
    """s0 [m]."""
    time_headway: float = 1.5
    """T [s]."""
    max_decel: float = 8.0
    """[m/s^2] the hardest braking (a dry road's grip)."""
    catch_up_accel: float = 3.0
    """[m/s^2] an agent held back regains its logged progress at most this hard."""
    lookahead: float = 60.0
    """[m] along the agent's path."""
    lateral_margin: float = 0.5
    """[m]."""
    min_path_m: float = 1.0
    """[m] agents whose logged path is shorter replay."""


class _ReactiveAgents:
    """The reactive replay's agents over one run (``ReactiveConfig``). Mutable: ``tracks`` holds rows
    ``start_step ..`` of the recording, overwritten step by step (``advance``) for the agents that react."""

    def __init__(self, recorded: Tracks, start_step: int, vehicle: VehicleParams, config: ReactiveConfig):
        self.config, self.vehicle, self.start_step = config, vehicle, start_step
        arrays = {k: getattr(recorded, k).copy() for k in ("x", "y", "heading", "vx", "vy", "valid")}
        self.tracks = Tracks(recorded.ids, recorded.types, recorded.length, recorded.width, **arrays)
        self.paths: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        for a in range(recorded.num):
            if recorded.types[a] not in (AgentType.VEHICLE, AgentType.CYCLIST):
                continue
            rows = np.flatnonzero(recorded.valid[:, a])
            xy = np.stack([recorded.x[rows, a], recorded.y[rows, a]], axis=-1)
            along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]) if len(rows) else xy[:, 0]
            if len(rows) < 2 or along[-1] < config.min_path_m:
                continue
            # s_log per recording row (NaN where not recorded); the path's vertices where it moves on.
            s_log = np.full(recorded.x.shape[0], np.nan)
            s_log[rows] = along
            vertex = np.concatenate([[True], np.diff(along) > 1e-6])
            heading = np.unwrap(recorded.heading[rows, a])[vertex]
            self.paths[a] = (xy[vertex], along[vertex], heading, s_log)
        self.s = {a: float(path[3][start_step]) for a, path in self.paths.items()
                  if np.isfinite(path[3][start_step])}
        self.v = {a: float(recorded.speed[start_step, a]) for a in self.s}
        self.held: set[str] = set()
        """Ids of the agents that left their log at some step (braked for the ego)."""

    def advance(self, row: int, ego: np.ndarray) -> None:
        """Move the reacting agents from recording row ``row`` to ``row + 1``, the ego at rear-axle ``ego`` (7,)."""
        cfg, tr = self.config, self.tracks
        centre = center_xy(ego, self.vehicle)
        for a, (xy, along, heading, s_log) in self.paths.items():
            if not np.isfinite(s_log[row + 1]):
                self.s.pop(a, None)  # the agent leaves the recording
                continue
            if a not in self.s or not np.isfinite(s_log[row]):  # (re-)appears: where its log has it
                self.s[a], self.v[a] = float(s_log[row + 1]), float(tr.speed[row + 1, a])
                continue
            s, v = self.s[a], self.v[a]
            v_log = (s_log[row + 1] - s) / DT
            if s < s_log[row] - 1e-6:
                v_log = min(v_log, v + cfg.catch_up_accel * DT)
            v_next = v_log
            s_ego, lateral = project_to_polyline(centre[None], xy, along)
            ahead = float(s_ego[0]) - s
            if 0.0 < ahead <= cfg.lookahead and abs(float(lateral[0])) <= (
                    tr.width[a] + self.vehicle.width) / 2.0 + cfg.lateral_margin:
                _, h = interpolate_polyline(xy, along, np.array(s))
                v_ego = float(ego[StateIndex.SPEED]) * np.cos(float(ego[StateIndex.HEADING]) - float(h))
                gap = max(ahead - (tr.length[a] + self.vehicle.length) / 2.0, 0.1)
                s_star = cfg.min_gap + max(0.0, v * cfg.time_headway + v * (v - v_ego) / (
                    2.0 * np.sqrt(cfg.max_accel * cfg.comfortable_decel)))
                accel = max(cfg.max_accel * (1.0 - (s_star / gap) ** 2), -cfg.max_decel)
                v_next = min(v_log, v + accel * DT)
            v_next = max(0.0, v_next)
            self.s[a], self.v[a] = s + v_next * DT, v_next
            if abs(self.s[a] - s_log[row + 1]) > 1e-6:  # off its log: placed on its path (else the log's row)
                self.held.add(tr.ids[a])
                (x, y), h = interpolate_polyline(xy, along, np.array(self.s[a]))
                h = float(np.interp(self.s[a], along, heading))
                tr.x[row + 1, a], tr.y[row + 1, a], tr.heading[row + 1, a] = x, y, wrap_angle(h)
                tr.vx[row + 1, a], tr.vy[row + 1, a] = v_next * np.cos(h), v_next * np.sin(h)


def log_replay(replay: Replay, planner: Planner, lqr: LQRConfig | None = None,
               reactive: ReactiveConfig | None = None) -> RunLog:
    """Drive ``planner`` through ``replay`` (module docstring) -> ``RunLog`` of ``replay.steps + 1`` steps.

    The agents' history before the start is the recording's (up to ``HISTORY_STEPS``); the run ends early at
    ``replay.finish``. ``reactive``: the vehicles brake for the ego (``ReactiveConfig``; mode ``reactive``), else
    they replay blindly (mode ``nonreactive``). The planner's scene has timestep ``t``, the run's step (as in
    ``closed_loop``): a planner that judges comfort over its own past (INTERACT) takes timestep 0 as the start of
    the run, which is where the comfort metric's filters start. ``metadata``: the ``PlannerDriver`` fields, the
    recording's own metadata, ``start_step``, where the replay has a goal region ``goal`` (``goal_reached`` reads
    it), where it has a ``finish`` the steps at which ego and expert reach it (``goal_metadata``, as
    ``closed_loop``), and in a reactive run ``reacted``: the ids of the agents that left their log.
    """
    driver = PlannerDriver(planner, replay.road, replay.route, replay.vehicle, lqr)
    agents = None if reactive is None else _ReactiveAgents(replay.agents, replay.start_step, replay.vehicle, reactive)
    recorded = replay.agents if agents is None else agents.tracks
    history = AgentHistory()
    for row in range(max(0, replay.start_step - HISTORY_STEPS + 1), replay.start_step):
        history.push(frame(recorded, row))
    state = np.asarray(replay.start, float).copy()
    states = [state]
    for t in range(replay.steps):
        t0 = time.perf_counter()
        step = replay.start_step + t
        history.push(frame(recorded, step))
        signals = replay.signals[step] if replay.signals else ()
        if agents is not None:  # they react to the ego now, which the planner has seen
            agents.advance(step, state)
        state = driver.step(state, history.agents(), t, signals)
        driver.lap(t0)
        states.append(state)
        if replay.finish is not None and replay.finish.reached(state, replay.vehicle):
            break
    metadata = {**driver.metadata(replay.expert_kind, mode=NONREACTIVE if agents is None else REACTIVE),
                **replay.metadata, "start_step": replay.start_step}
    if agents is not None:
        metadata["reacted"] = sorted(agents.held)
    return _run_log(replay, np.array(states), recorded, metadata, driver.plan_xy(len(states)))


def expert_replay(replay: Replay) -> RunLog:
    """The recorded ego itself as a run (``LOG_PLANNER``): its logged states, not tracked by any controller, among
    the recorded agents; what a planner's run on the same recording is measured against. ``NoRecordedEgo`` for a
    recording without one (``expert_kind`` other than ``recorded_ego``) and ``ValueError`` where the recorded ego
    has gaps in the run."""
    if replay.expert_kind != "recorded_ego":
        raise NoRecordedEgo(f"no recorded ego to score (its progress reference is {replay.expert_kind!r}; a "
                            "CommonRoad planning problem records only the ego's initial state)")
    if len(replay.expert) != replay.steps + 1:
        raise ValueError(f"the recorded ego has {len(replay.expert)} of the run's {replay.steps + 1} steps")
    metadata = {"expert": replay.expert_kind, "mode": NONREACTIVE, "planner": LOG_PLANNER, "fallbacks": 0,
                "emergency_brakes": 0, **replay.metadata, "start_step": replay.start_step}
    return _run_log(replay, np.array(replay.expert, float), replay.agents, metadata, None)


def _run_log(replay: Replay, ego: np.ndarray, recorded: Tracks, metadata: dict[str, Any],
             plan_xy: np.ndarray | None) -> RunLog:
    """The ``RunLog`` of a replay whose ego took the states ``ego`` (N+1, 7) among the recording rows ``recorded``
    from ``replay.start_step``."""
    rows = slice(replay.start_step, replay.start_step + len(ego))
    tracks = Tracks(recorded.ids, recorded.types, recorded.length, recorded.width,
                    *(getattr(recorded, k)[rows] for k in ("x", "y", "heading", "vx", "vy", "valid")))
    if replay.goal is not None:
        metadata["goal"] = _goal_document(replay.goal, replay.start_step)
    if replay.finish is not None:
        metadata.update(goal_metadata(replay.finish, ego, replay.expert, replay.vehicle))
    return RunLog(replay.road, replay.route, ego, tracks, replay.expert, replay.vehicle, replay.scenario_id,
                  replay.seed, metadata, plan_xy=plan_xy)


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


# ---------------------------------------------------------------------------------------------- caveat
@dataclass(frozen=True)
class BlindCollisions:
    """nuPlan's non-reactive caveat on one run's collisions (``blind_collisions``): ``collisions`` agents the ego
    touched; ``blind`` of them at a step where the agent replayed its log blindly while the ego was off its logged
    path, ``blind_at_fault`` of those counted at fault; ``events`` each such collision (track id, step, type, at
    fault, the ego's distance from its logged position [m], None without a logged ego)."""

    collisions: int
    blind: int
    blind_at_fault: int
    events: tuple[dict[str, Any], ...]


def blind_collisions(log: RunLog) -> BlindCollisions | None:
    """Which of ``log``'s collisions (``no_ego_at_fault_collisions``) the replay's blindness may have made: the
    agent replays its recording (every agent of a non-reactive run; in a reactive replay those that do not react,
    ``ReactiveConfig``) while the ego is more than ``OFF_LOG_M`` from where the recorded ego was at that step, so
    the recorded agent reacted to an ego that was elsewhere. Without a recorded ego (CommonRoad: progress
    reference ``goal_region``) nothing in the recording reacted to this ego: every collision is blind. An ego on
    its logged path meets what the recording met. None for SUMO's reactive closed loop (its agents react)."""
    from interact.sim.metrics import no_ego_at_fault_collisions

    mode = log.metadata.get("mode")
    replayed_reactively = mode == REACTIVE and "reacted" in log.metadata
    if mode != NONREACTIVE and not replayed_reactively:
        return None
    logged = log.metadata.get("expert") in ("recorded_ego", "sumo_driver")
    index = {track: a for a, track in enumerate(log.agents.ids)}
    events, all_events = [], no_ego_at_fault_collisions(log).details["collisions"]
    for event in all_events:
        t, kind = event["step"], int(log.agents.types[index[event["track"]]])
        if replayed_reactively and kind in (AgentType.VEHICLE, AgentType.CYCLIST):
            continue
        off = None
        if logged:
            off = float(np.hypot(*(log.ego[t, :2] - log.expert[min(t, len(log.expert) - 1), :2])))
            if off <= OFF_LOG_M:
                continue
        events.append({**event, "off_log_m": off})
    return BlindCollisions(len(all_events), len(events), sum(e["at_fault"] for e in events), tuple(events))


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
