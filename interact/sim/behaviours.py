"""Agent behaviour modes of the SUMO benchmark, after interPlan (REFERENCE §4.4).

interPlan puts the ego's box swept 3 s ahead at constant velocity into the agents' occupancy map. An agent
whose path intersects that swept box and that is not ahead of the ego then reacts according to its mode:

* ``assertive``: ignores it. SUMO's own car following still treats the ego as a leader once the ego's front
  bumper is in the agent's lane (``engine`` module docstring), so an assertive agent reacts to the ego only
  when it is in its own lane ahead.
* ``cautious``: treats the ego as its leader before the ego has entered its lane, i.e. yields to a merging
  ego. Here: the agent's speed is capped each step at Krauss' safe speed behind the ego (SUMO's default car
  following model, the same rule SUMO applies to a real leader) through ``vehicle.setSpeed``, with the
  deceleration per step bounded by ``YIELD_DECEL``.
* ``mixed``: each agent is cautious with probability 0.5, drawn once per agent from the scenario seed (the
  scenario builder resolves it; interPlan redraws per step, which makes an agent flicker between modes).

The mode of an agent is carried by its SUMO vehicle type id (``behaviour_vtype``), so a ``ScenarioRun``'s
traffic alone says how each agent behaves (``behaviour_modes``).

TraCI facts relied on (SUMO 1.28 TraCI docs, ``vehicle`` domain):

* ``setSpeed(id, v)`` makes the vehicle drive at ``v`` until ``setSpeed(id, -1)`` returns it to its car
  following model. With the default speed mode (31) SUMO still applies its safe speed to real leaders and
  the vehicle type's maximum acceleration / deceleration, so ``v`` acts as an upper bound reached within the
  type's limits.
* ``getTau``, ``getDecel``, ``getMinGap`` give the driver's reaction time [s], comfortable deceleration
  [m/s^2] and standstill gap [m] that enter Krauss' safe speed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from interact.core.dynamics import StateIndex
from interact.core.types import VehicleParams

if TYPE_CHECKING:  # engine imports this module for its per-step hook; the types are only annotations here
    from interact.sim.engine import AgentBoxes, VehicleSpec, VehicleTypeSpec

ASSERTIVE, CAUTIOUS, MIXED = "assertive", "cautious", "mixed"
BEHAVIOURS = (ASSERTIVE, CAUTIOUS, MIXED)
BEHAVIOUR_CODES = {"a": ASSERTIVE, "c": CAUTIOUS, "m": MIXED}
"""interPlan's token letters ``o{a,c,m}`` (REFERENCE §4.2)."""

MIXED_CAUTIOUS_PROBABILITY = 0.5
"""Probability that an agent of a ``mixed`` scenario is cautious (interPlan, REFERENCE §4.4)."""

SWEEP_HORIZON = 3.0
"""Horizon [s] of the ego's constant-velocity swept box (interPlan ``ego_expanded``)."""

MIN_PATH_LENGTH = 20.0
"""Shortest look-ahead [m] of an agent's path ahead of its front bumper (nuPlan IDM agents' minimum path
length, REFERENCE §4.4); longer paths cover ``SWEEP_HORIZON`` at the agent's speed."""

YIELD_DECEL = 4.0
"""Largest deceleration [m/s^2] a yielding agent is commanded (below SUMO's default decel of 4.5 m/s^2, so
yielding is comfortable braking, not an emergency stop)."""


def behaviour_vtype(mode: str, base: VehicleTypeSpec) -> VehicleTypeSpec:
    """``base`` with the id ``f"{base.id}_{mode}"`` for an agent of ``mode`` (assertive or cautious)."""
    if mode not in (ASSERTIVE, CAUTIOUS):
        raise ValueError(f"mode: {mode!r} must be {ASSERTIVE!r} or {CAUTIOUS!r} (resolve {MIXED!r} per agent first)")
    return dataclasses.replace(base, id=f"{base.id}_{mode}")


def behaviour_modes(traffic: Iterable[VehicleSpec]) -> dict[str, str]:
    """Vehicle id -> mode of every agent whose vehicle type came from ``behaviour_vtype`` (others: none)."""
    modes = {}
    for spec in traffic:
        mode = spec.vtype.id.rsplit("_", 1)[-1]
        if mode in (ASSERTIVE, CAUTIOUS):
            modes[spec.id] = mode
    return modes


def _boxes(cx, cy, heading, back, front, half_width) -> np.ndarray:
    """Corners (N, 4, 2) [m] of rectangles along ``heading`` from ``back`` behind to ``front`` ahead of the
    points (cx, cy), ``half_width`` to each side; all arguments broadcast to (N,)."""
    cx, cy, heading, back, front, half_width = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=float)) for v in (cx, cy, heading, back, front, half_width)))
    c, s = np.cos(heading), np.sin(heading)
    lon = np.stack([front, front, -back, -back], axis=-1)
    lat = np.stack([half_width, -half_width, -half_width, half_width], axis=-1)
    x = cx[:, None] + lon * c[:, None] - lat * s[:, None]
    y = cy[:, None] + lon * s[:, None] + lat * c[:, None]
    return np.stack([x, y], axis=-1)


def rectangles_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangle ``a`` (4, 2) overlaps each rectangle of ``b`` (N, 4, 2) [m] (separating-axis test:
    two convex polygons are disjoint iff their projections onto some edge normal of either are disjoint)."""
    a = np.broadcast_to(a, b.shape)
    hit = np.ones(len(b), dtype=bool)
    for poly in (a, b):
        for k in (0, 1):  # a rectangle has two edge directions
            edge = poly[:, k + 1] - poly[:, k]
            axis = np.stack([-edge[:, 1], edge[:, 0]], axis=-1)
            pa = np.einsum("nij,nj->ni", a, axis)
            pb = np.einsum("nij,nj->ni", b, axis)
            hit &= (pa.max(1) >= pb.min(1)) & (pb.max(1) >= pa.min(1))
    return hit


def ego_swept_box(ego_state: np.ndarray, vehicle: VehicleParams, horizon: float = SWEEP_HORIZON) -> np.ndarray:
    """Corners (4, 2) [m] of the ego's box swept ``horizon`` [s] ahead at constant velocity along its heading,
    from the rear-axle ``ego_state`` (7,)."""
    x, y, heading = (float(ego_state[i]) for i in (StateIndex.X, StateIndex.Y, StateIndex.HEADING))
    ahead = vehicle.front_length + max(float(ego_state[StateIndex.SPEED]), 0.0) * horizon
    return _boxes(x, y, heading, vehicle.rear_length, ahead, 0.5 * vehicle.width)[0]


def agent_paths(agents: AgentBoxes, horizon: float = SWEEP_HORIZON) -> np.ndarray:
    """Corners (A, 4, 2) [m] of each agent's path: its box extended ahead by ``max(MIN_PATH_LENGTH, speed *
    horizon)`` along its heading (a straight-road approximation of its lane ahead)."""
    speed = np.hypot(agents.vx, agents.vy)
    half = 0.5 * agents.length
    return _boxes(agents.x, agents.y, agents.heading, half, half + np.maximum(MIN_PATH_LENGTH, speed * horizon),
                  0.5 * agents.width)


def krauss_safe_speed(gap: np.ndarray, leader_speed: np.ndarray, tau: np.ndarray, decel: np.ndarray) -> np.ndarray:
    """Krauss' safe speed [m/s]: the largest speed from which a driver with reaction time ``tau`` [s] and
    deceleration ``decel`` [m/s^2] can stop behind a leader at ``leader_speed`` [m/s] braking equally, with
    ``gap`` [m] (minimum gap already subtracted; <= 0 gives 0): ``-tau b + sqrt((tau b)^2 + v_l^2 + 2 b gap)``
    (Krauss 1998; SUMO ``MSCFModel_Krauss``)."""
    tb = tau * decel
    disc = tb * tb + np.square(np.maximum(leader_speed, 0.0)) + 2.0 * decel * np.maximum(gap, 0.0)
    return np.where(gap > 0.0, np.maximum(-tb + np.sqrt(disc), 0.0), 0.0)


def apply_behaviours(traci: Any, ego_state: np.ndarray, vehicle: VehicleParams, agents: AgentBoxes,
                     modes: Mapping[str, str], dt: float) -> tuple[str, ...]:
    """Apply the behaviour modes for the coming SUMO step; returns the ids of the agents yielding to the ego.

    ``traci``: the libsumo module (or a TraCI connection) of the running simulation; ``ego_state`` (7,): the
    rear-axle state the ego has just been placed at; ``agents``: the current boxes of the other vehicles;
    ``modes``: vehicle id -> mode (``behaviour_modes``; absent ids are left to SUMO); ``dt`` [s]: the step.

    A cautious agent yields when the ego's swept box intersects its path and the ego's centre is ahead of the
    agent's centre: its speed is capped at Krauss' safe speed behind the ego's nearest corner (the ego's speed
    along the agent's heading as the leader speed), lowered by at most ``YIELD_DECEL * dt`` per step and never
    raised while it yields. Every other cautious agent is returned to SUMO's car following
    (``setSpeed(id, -1)``). Assertive agents are left to SUMO.
    """
    rows = [i for i, v in enumerate(agents.ids) if modes.get(v) == CAUTIOUS]
    if not rows:
        return ()
    idx = np.asarray(rows)
    ids = [agents.ids[i] for i in rows]
    paths = agent_paths(agents)[idx]
    swept = ego_swept_box(ego_state, vehicle)
    heading = agents.heading[idx]
    ux, uy = np.cos(heading), np.sin(heading)
    ex, ey, eh, ev = (float(ego_state[i]) for i in (StateIndex.X, StateIndex.Y, StateIndex.HEADING,
                                                    StateIndex.SPEED))
    cx, cy = ex + vehicle.rear_axle_to_center * np.cos(eh), ey + vehicle.rear_axle_to_center * np.sin(eh)
    ahead = (cx - agents.x[idx]) * ux + (cy - agents.y[idx]) * uy > 0.0
    active = rectangles_intersect(swept, paths) & ahead

    yielding: list[str] = []
    ego_box = _boxes(ex, ey, eh, vehicle.rear_length, vehicle.front_length, 0.5 * vehicle.width)[0]
    for k, vid in enumerate(ids):
        if active[k]:
            i = rows[k]
            # Nearest ego corner along the agent's heading, measured from the agent's front bumper.
            lon = (ego_box[:, 0] - agents.x[i]) * ux[k] + (ego_box[:, 1] - agents.y[i]) * uy[k]
            gap = float(lon.min()) - 0.5 * float(agents.length[i]) - traci.vehicle.getMinGap(vid)
            leader_speed = ev * float(np.cos(eh - heading[k]))
            safe = float(krauss_safe_speed(np.float64(gap), np.float64(leader_speed),
                                           np.float64(traci.vehicle.getTau(vid)),
                                           np.float64(traci.vehicle.getDecel(vid))))
            speed = float(np.hypot(agents.vx[i], agents.vy[i]))
            # Capped at the current speed: a yielding driver does not accelerate into the gap the ego merges
            # into (releasing it whenever its speed is below the safe one makes it chatter by +-0.2 m/s).
            traci.vehicle.setSpeed(vid, float(np.clip(safe, max(speed - YIELD_DECEL * dt, 0.0), speed)))
            yielding.append(vid)
            continue
        traci.vehicle.setSpeed(vid, -1.0)
    return tuple(yielding)
