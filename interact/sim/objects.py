"""Scripted scene objects of the SUMO benchmark: static objects (traffic cones) and jaywalking pedestrians.

Static objects (``StaticObject``) are not SUMO objects: they enter the planner's scene and the run log as
``AgentType.STATIC`` boxes that never move. SUMO's drivers do not see them, so a scenario that places cones on a
lane also closes that stretch of lane to SUMO's traffic in the network (``scenarios.construction_spec``).

A jaywalker (``Jaywalker``) is a SUMO person: its drivers brake for it while it is on their lane. It stands at
``start`` until the ego's centre comes within ``release_distance`` [m] (Euclidean) of it, then crosses on the
straight line to ``end`` at ``speed`` and stands there (interPlan's scripted pedestrians, REFERENCE §4.4: they
activate when the ego is within 50 m). Its box, heading and velocity are the scripted ones; SUMO is given the same
position every step.

SUMO facts relied on (checked against libsumo 1.28):

* ``simulation.convertRoad(x, y, False, "pedestrian")`` gives the nearest edge and position allowing pedestrians;
  ``person.add(id, edge, pos)`` + ``person.appendWaitingStage(id, duration)`` puts a standing person on an edge
  that allows pedestrians (by default every road lane does).
* ``person.moveToXY(id, "", x, y, angle, keepRoute=2)`` places the person at exactly (x, y) in the next
  ``simulation.step`` (any edge, also beside the road), turning its stage into a walking stage; it must be
  repeated every step, or SUMO's pedestrian model walks the person on from there along its edge.
* Vehicles brake for a person that is on their lane within their lateral extent (striping pedestrian model, the
  default) and ignore one beside the road; SUMO reports a moved person's speed as 0, so the scripted velocity is
  used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from interact.core.timing import DT
from interact.core.types import AgentType

CONE_SIZE = 0.5
"""Footprint side [m] of a traffic cone (square)."""
PEDESTRIAN_LENGTH, PEDESTRIAN_WIDTH = 0.5, 0.7
"""Box [m] of a pedestrian (along / across its walking direction)."""
RELEASE_DISTANCE = 50.0
"""interPlan's activation distance [m] of a scripted pedestrian (REFERENCE §4.4)."""
WALKING_SPEED = 1.3
"""Crossing speed [m/s] of a jaywalker."""
STANDING_FOREVER = 1e6
"""Duration [s] of a jaywalker's SUMO waiting stage (it is moved by script, never by its plan)."""


@dataclass(frozen=True)
class StaticObject:
    """A static object (e.g. a cone): box centre ``x``, ``y`` [m], ``heading`` [rad, CCW from +x], ``length`` /
    ``width`` [m]."""

    id: str
    x: float
    y: float
    heading: float = 0.0
    length: float = CONE_SIZE
    width: float = CONE_SIZE


@dataclass(frozen=True)
class Jaywalker:
    """A pedestrian crossing from ``start`` to ``end`` (x, y) [m] at ``speed`` [m/s] once the ego's centre is within
    ``release_distance`` [m] of ``start``; in SUMO it stands on the road edge nearest to ``start`` that allows
    pedestrians."""

    id: str
    start: tuple[float, float]
    end: tuple[float, float]
    speed: float = WALKING_SPEED
    release_distance: float = RELEASE_DISTANCE

    @property
    def heading(self) -> float:
        """Walking direction [rad, CCW from +x]."""
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])

    @property
    def crossing_length(self) -> float:
        """Length [m] of the crossing."""
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])


class SceneObjects:
    """The static objects and jaywalkers of one run (mutable: the jaywalkers' release steps).

    ``add(traci)`` puts the jaywalkers into SUMO; each step ``update(traci, ego_centre, step)`` releases and moves
    them for the coming SUMO step; ``boxes()`` gives every object's box as ``AgentBoxes`` fields (arrays (O,)).
    """

    def __init__(self, statics: Sequence[StaticObject] = (), pedestrians: Sequence[Jaywalker] = ()):
        self.statics = tuple(statics)
        self.pedestrians = tuple(pedestrians)
        self.released_at: dict[str, int] = {}
        """Jaywalker id -> step at which it was released."""
        self._step = 0

    def add(self, traci) -> None:
        """Add the jaywalkers to the SUMO simulation ``traci`` (libsumo), standing on their edges."""
        for p in self.pedestrians:
            edge, pos, _ = traci.simulation.convertRoad(p.start[0], p.start[1], False, "pedestrian")
            traci.person.add(p.id, edge, pos)
            traci.person.appendWaitingStage(p.id, STANDING_FOREVER)

    def _progress(self, p: Jaywalker, step: int) -> float:
        """Distance [m] walked by ``p`` at ``step``."""
        released = self.released_at.get(p.id)
        if released is None:
            return 0.0
        return min(p.speed * (step - released) * DT, p.crossing_length)

    def update(self, traci, ego_centre: np.ndarray, step: int) -> None:
        """Release the jaywalkers the ego's centre ``ego_centre`` (2,) [m] has come within reach of and place every
        jaywalker where it is at ``step`` + 1, the step SUMO computes next."""
        self._step = step + 1
        for p in self.pedestrians:
            if p.id not in self.released_at:
                if math.hypot(ego_centre[0] - p.start[0], ego_centre[1] - p.start[1]) <= p.release_distance:
                    self.released_at[p.id] = step
            x, y = self._position(p, self._step)
            angle = (90.0 - math.degrees(p.heading)) % 360.0  # SUMO: degrees clockwise from north
            traci.person.moveToXY(p.id, "", x, y, angle, 2)

    def _position(self, p: Jaywalker, step: int) -> tuple[float, float]:
        d = self._progress(p, step)
        c, s = math.cos(p.heading), math.sin(p.heading)
        return p.start[0] + d * c, p.start[1] + d * s

    def boxes(self) -> dict[str, object]:
        """The ``AgentBoxes`` fields (``ids``, ``types``, ``length``, ``width``, ``x``, ``y``, ``heading``, ``vx``,
        ``vy``) of the statics, then the jaywalkers, at the current step."""
        ids, rows = [], []
        for o in self.statics:
            ids.append(o.id)
            rows.append((AgentType.STATIC, o.length, o.width, o.x, o.y, o.heading, 0.0, 0.0))
        for p in self.pedestrians:
            x, y = self._position(p, self._step)
            walking = p.id in self.released_at and self._progress(p, self._step) < p.crossing_length
            v = p.speed if walking else 0.0
            rows.append((AgentType.PEDESTRIAN, PEDESTRIAN_LENGTH, PEDESTRIAN_WIDTH, x, y, p.heading,
                         v * math.cos(p.heading), v * math.sin(p.heading)))
            ids.append(p.id)
        table = np.array(rows, dtype=float).reshape(len(rows), 8)
        out: dict[str, object] = {"ids": tuple(ids), "types": table[:, 0].astype(np.int8)}
        for k, name in enumerate(("length", "width", "x", "y", "heading", "vx", "vy"), start=1):
            out[name] = table[:, k].copy()
        return out
