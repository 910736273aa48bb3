"""Red and amber traffic lights as stopped objects (nuPlan / PDM-Closed's rule), for every planner.

tuplan_garage's PDM-Closed puts every red on-route lane connector into its observation as a static object, and its
IDM policies stop behind it like behind a stopped car (REFERENCE §2.2, §2.6). ``with_signal_stops`` does the
same through the scene: it returns the scene with one ``AgentType.STATIC`` pseudo-agent (a thin box across the
lane, zero speed, valid over the whole history, id ``SIGNAL_AGENT_PREFIX + lane_id``) just beyond the stop line
of every signal the ego has to stop for. A planner calls it first thing in its cycle, so everything downstream
(leader search, forecast, score) sees the stop line as a stopped object; nothing else changes. The boxes exist
only in the planner's copy of the scene: the closed-loop metrics score the simulator's tracks.

Which signals (``SignalStopConfig``):

* on the ego's way: the controlled lane lies on the lane chain the planners follow from the ego's current lane
  (``paths.lane_chain``, towards the goal) or on a same-direction neighbour of it (a lane change's target),
  and its stop line is at most ``horizon_s`` of driving ahead of the front bumper;
* not passed: the front bumper has not crossed the line yet (once over it, braking would stop the ego inside the
  junction);
* red: always, unless even a stop at ``red_decel`` would end beyond the line (the light turned red while the ego
  cleared an amber it could not stop for: it is committed);
* amber: only if the ego can stop comfortably, ``v^2 / (2 amber_decel) < d`` with d the front bumper's distance
  to the line; otherwise it goes;
* green and unknown: never.

Where this differs from PDM: its red-light objects are the whole connector polygon and its score ignores them
(they only stop the IDM leader search); here the object is a thin box at the line, and a plan that runs a red
light is scored like one that hits a stopped object, which is what "red lights are stopped objects" means for a
planner that scores its candidates (INTERACT). PDM also stops for red only; amber is treated as red where
stopping is still comfortable, as a driver would.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from interact.core.types import Agents, AgentType, Scene, SignalState, VehicleParams
from interact.planning.paths import current_lane, lane_chain

SIGNAL_AGENT_PREFIX = "signal:"
"""Id prefix of the stop-line pseudo-agents: ``"signal:" + lane_id`` of the controlled lane."""


def is_signal_agent(ids: tuple[str, ...]) -> np.ndarray:
    """(A,) bool: which of the agent ``ids`` are stop-line boxes of ``with_signal_stops``."""
    return np.array([i.startswith(SIGNAL_AGENT_PREFIX) for i in ids], dtype=bool)


@dataclass(frozen=True)
class SignalStopConfig:
    """When a signal is a stop line (module docstring)."""

    amber_decel: float = 3.0
    """Comfortable deceleration [m/s^2] of the amber rule (= PDM-Closed's IDM ``decel_max``)."""
    red_decel: float = 4.05
    """Hardest deceleration [m/s^2] the red rule brakes at (= PDM's emergency brake, ``min_long_accel``)."""
    horizon_s: float = 8.0
    """Stop lines farther ahead than this much driving [s] (at the ego's speed or the lane's limit, whichever is
    higher) are not yet on the ego's way (PDM-Closed's and INTERACT's 8 s horizon)."""
    box_length: float = 0.5
    """Length [m] of the stop-line box along the lane; its near face lies on the line."""


def signals_to_stop_for(
    scene: Scene, vehicle: VehicleParams | None = None, config: SignalStopConfig = SignalStopConfig()
) -> tuple[SignalState, ...]:
    """The signals of ``scene`` whose stop line the ego must stop at now (module docstring), in scene order."""
    vehicle = vehicle or scene.vehicle
    active = [s for s in scene.signals if s.state in ("red", "amber")]
    if not active:
        return ()
    ego, road = scene.ego, scene.map
    start = current_lane(scene)
    speed = max(ego.speed, 0.0)
    reach = config.horizon_s * max(speed, road.lanes[start].speed_limit)
    way = road.roadblock(lane_chain(scene, start, road.lanes[start].length + reach))
    front = np.array([ego.x, ego.y]) + vehicle.front_length * np.array([np.cos(ego.heading), np.sin(ego.heading)])
    out = []
    for sig in active:
        if sig.lane_id not in way:
            continue
        # Distance [m] of the front bumper to the line, along the direction of travel across it.
        d = float(np.dot(np.asarray(sig.stop_xy) - front, [np.cos(sig.stop_heading), np.sin(sig.stop_heading)]))
        decel = config.red_decel if sig.state == "red" else config.amber_decel
        if 0.0 < d <= reach and speed**2 / (2.0 * decel) < d:
            out.append(sig)
    return tuple(out)


def with_signal_stops(
    scene: Scene, vehicle: VehicleParams | None = None, config: SignalStopConfig = SignalStopConfig()
) -> Scene:
    """``scene`` with a static stop-line box (id ``SIGNAL_AGENT_PREFIX + lane_id``) appended to its agents for
    every signal of ``signals_to_stop_for``; the scene itself where there is none. Boxes are ``box_length`` long,
    as wide as the controlled lane at its start, their near face on the stop line, still and valid at every
    history step."""
    stops = signals_to_stop_for(scene, vehicle, config)
    if not stops:
        return scene
    n, hist = len(stops), scene.agents.history_len
    heading = np.array([s.stop_heading for s in stops])
    centre = np.array([s.stop_xy for s in stops]) + 0.5 * config.box_length * np.stack(
        [np.cos(heading), np.sin(heading)], axis=-1)
    width = np.array([scene.map.lanes[s.lane_id].width[0] for s in stops], dtype=float)
    a = scene.agents

    def column(values: np.ndarray) -> np.ndarray:
        return np.repeat(values[:, None], hist, axis=1)

    def grow(old: np.ndarray, new: np.ndarray) -> np.ndarray:
        return np.concatenate([old, new.astype(old.dtype)])

    agents = Agents(
        ids=a.ids + tuple(SIGNAL_AGENT_PREFIX + s.lane_id for s in stops),
        types=grow(a.types, np.full(n, int(AgentType.STATIC))),
        length=grow(a.length, np.full(n, config.box_length)),
        width=grow(a.width, width),
        x=grow(a.x, column(centre[:, 0])),
        y=grow(a.y, column(centre[:, 1])),
        heading=grow(a.heading, column(heading)),
        vx=grow(a.vx, np.zeros((n, hist))),
        vy=grow(a.vy, np.zeros((n, hist))),
        valid=grow(a.valid, np.ones((n, hist), dtype=bool)),
    )
    return replace(scene, agents=agents)
