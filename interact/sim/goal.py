"""When the ego has reached its goal, which ends a closed-loop (and an expert) run early.

interPlan ends a simulation when the projection of the ego's centre onto the expert path passes the projection of
the mission goal minus 0.1 m (REFERENCE §4.4, ``goal_reached``). Here the path is the route's lane-chain
centreline, and the ego must also be within ``GOAL_LATERAL_DISTANCE`` of it: on a grid a car on another street can
project past the goal onto the route's last segment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from interact.core.dynamics import center_xy
from interact.core.geometry import project_to_polyline
from interact.core.roadmap import RoadMap
from interact.core.types import VehicleParams

GOAL_TOLERANCE = 0.1
"""interPlan's margin [m]: the goal counts as reached this far before its projection."""
GOAL_LATERAL_DISTANCE = 5.0
"""Largest distance [m] of the ego's centre from the route centreline at which the goal can be reached (an
overtaking ego one lane beside the route reaches it)."""


@dataclass(frozen=True, eq=False)
class Goal:
    """A goal point projected onto a route: the route centreline ``xy`` (P, 2) [m] with arc lengths ``s`` (P,) [m]
    and the goal's arc length ``s_goal`` [m]."""

    xy: np.ndarray
    s: np.ndarray
    s_goal: float

    @staticmethod
    def on_route(road: RoadMap, route_lanes: Sequence[str], goal_xy: Sequence[float]) -> Goal:
        """The goal ``goal_xy`` (2,) [m] on the centreline of the lane chain ``route_lanes``."""
        xy, s = road.chain_polyline(tuple(route_lanes))
        s_goal, _ = project_to_polyline(np.asarray(goal_xy, dtype=float)[None], xy, s)
        return Goal(xy, s, float(s_goal[0]))

    def reached(self, states: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
        """Whether rear-axle states (..., 7) have their centre at or past the goal (module docstring), (...,)."""
        centre = center_xy(states, vehicle).reshape(-1, 2)
        s, dist = project_to_polyline(centre, self.xy, self.s)
        hit = (s >= self.s_goal - GOAL_TOLERANCE) & (np.abs(dist) <= GOAL_LATERAL_DISTANCE)
        return hit.reshape(np.shape(states)[:-1])

    def first_reached(self, states: np.ndarray, vehicle: VehicleParams) -> int | None:
        """The first step of ``states`` (M, 7) at the goal, or None."""
        hit = self.reached(states, vehicle)
        return int(np.argmax(hit)) if hit.any() else None
