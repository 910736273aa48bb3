"""The core vocabulary: vehicle parameters, ego state, agents, route, traffic signals, scene, trajectory.

Frames: everything is in the scene's single world frame (the map's). The ego pose is its rear
axle (nuPlan / PDM convention); agent boxes are centred on their geometric centre. Time is an
integer step index at ``interact.core.timing.DT``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interact.core.geometry import SE2
from interact.core.roadmap import RoadMap
from interact.core.timing import DT


@dataclass(frozen=True)
class VehicleParams:
    """Ego vehicle geometry and actuator limits. Defaults: nuPlan's Chrysler Pacifica
    (nuplan-devkit ``get_pacifica_parameters``; REFERENCE §1.0, §2.3)."""

    width: float = 2.297
    """Overall width [m]."""
    front_length: float = 4.049
    """Rear axle to front bumper [m]."""
    rear_length: float = 1.127
    """Rear axle to rear bumper [m]."""
    wheel_base: float = 3.089
    """Rear to front axle [m]; the L of the kinematic bicycle model."""
    cog_position_from_rear_axle: float = 1.67
    """Centre of gravity ahead of the rear axle [m] (reported only)."""
    max_steering_angle: float = float(np.pi / 3)
    """|delta| bound of nuPlan's kinematic bicycle model [rad]."""
    accel_time_constant: float = 0.2
    """First-order lag of the acceleration actuator in nuPlan's bicycle model [s]."""
    steering_time_constant: float = 0.05
    """First-order lag of the steering actuator in nuPlan's bicycle model [s]."""

    @property
    def length(self) -> float:
        """Overall length [m] (5.176 m for the Pacifica)."""
        return self.front_length + self.rear_length

    @property
    def rear_axle_to_center(self) -> float:
        """Distance from the rear axle forward to the box centre [m] (1.461 m)."""
        return 0.5 * self.length - self.rear_length


@dataclass(frozen=True)
class EgoState:
    """Ego state at the current step. Pose is the rear axle in the world frame."""

    x: float
    """Rear-axle x [m]."""
    y: float
    """Rear-axle y [m]."""
    heading: float
    """[rad], CCW from +x."""
    speed: float
    """Longitudinal rear-axle speed [m/s]."""
    acceleration: float = 0.0
    """Longitudinal acceleration [m/s^2]."""
    steering_angle: float = 0.0
    """Front-wheel steering angle [rad]."""
    yaw_rate: float = 0.0
    """[rad/s]."""

    def center_xy(self, params: VehicleParams) -> np.ndarray:
        """Geometric centre of the ego box (2,) [m]."""
        d = params.rear_axle_to_center
        return np.array([self.x + d * np.cos(self.heading), self.y + d * np.sin(self.heading)])

    def world_from_ego(self) -> SE2:
        """Transform from the ego (rear-axle) frame into the world frame."""
        return SE2(self.x, self.y, self.heading)


class AgentType(enum.IntEnum):
    """Agent categories. Static objects (cones, barriers, parked debris) never move."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    STATIC = 3


AGENT_TYPE_NAMES = {t: t.name.lower() for t in AgentType}


@dataclass(frozen=True)
class Agents:
    """Observed agents with H history steps; the last column (index -1) is the current step.

    Arrays: ``x, y, heading, vx, vy`` and ``valid`` have shape (A, H) (box centre, world frame,
    [m], [rad], [m/s]); ``length, width`` (A,) [m]; ``types`` (A,) ``AgentType`` codes; ``ids``
    stable string ids, one per agent.
    """

    ids: tuple[str, ...]
    types: np.ndarray
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray

    @property
    def num(self) -> int:
        return len(self.ids)

    @property
    def history_len(self) -> int:
        return self.x.shape[1]

    @staticmethod
    def empty(history: int = 1) -> Agents:
        z = np.zeros((0, history))
        return Agents((), np.zeros(0, np.int8), np.zeros(0), np.zeros(0), z, z, z, z, z, z.astype(bool))

    def current_xy(self) -> np.ndarray:
        """Box centres at the current step (A, 2)."""
        return np.stack([self.x[:, -1], self.y[:, -1]], axis=-1)

    def select(self, index: np.ndarray) -> Agents:
        """Subset of agents by index or boolean mask along A."""
        index = np.asarray(index)
        ids = tuple(np.asarray(self.ids, dtype=object)[index].tolist())
        return Agents(
            ids, self.types[index], self.length[index], self.width[index], self.x[index], self.y[index],
            self.heading[index], self.vx[index], self.vy[index], self.valid[index],
        )


@dataclass(frozen=True)
class Route:
    """Mission: ordered lane ids (a successor chain) ending in the goal lane, and optionally
    the goal position [m]. The ego may start on a neighbour of the first route lane (a lane
    change is then part of the mission)."""

    lane_ids: tuple[str, ...]
    goal_xy: np.ndarray | None = None


SIGNAL_STATES = ("red", "amber", "green", "unknown")
"""Traffic-signal states: ``"red"`` (stop), ``"amber"`` (stop if still possible), ``"green"`` (go; yielding, as
for a permissive left turn, is not encoded), ``"unknown"`` (no usable signal: off, blinking, not observed)."""


@dataclass(frozen=True)
class SignalState:
    """The traffic signal of one controlled lane at the current step.

    ``lane_id`` is the map lane whose entry the signal controls: in SUMO (and nuPlan) a junction connector, one
    per link, so that each (incoming, outgoing) lane pair has its own state (a turn may be green while the
    straight on is red). ``stop_xy`` [m] is the stop line's centre, where a vehicle waiting at the signal puts its
    front bumper (the end of the incoming lane); ``stop_heading`` [rad] the direction of travel across it.
    """

    lane_id: str
    state: str
    """One of ``SIGNAL_STATES``."""
    stop_xy: tuple[float, float]
    """Stop-line centre x, y [m], world frame."""
    stop_heading: float
    """Driving direction at the stop line [rad], CCW from +x."""


@dataclass(frozen=True)
class Scene:
    """Everything a planner sees at one step: map, ego, agents, route, traffic signals, time and metadata."""

    map: RoadMap
    ego: EgoState
    agents: Agents
    route: Route
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    timestep: int = 0
    """Integer step index of the current time (time = timestep * DT)."""
    metadata: dict[str, Any] = field(default_factory=dict)
    signals: tuple[SignalState, ...] = ()
    """Traffic signals of the controlled lanes, at most one per lane (none: the source has no signals)."""

    @property
    def time_s(self) -> float:
        return self.timestep * DT

    def save(self, path: str | Path) -> Path:
        """Write the versioned scene file (JSON + NPZ; docs/scene-format.md). Returns the JSON path."""
        from interact.core.scene_file import save_scene

        return save_scene(self, path)

    @staticmethod
    def load(path: str | Path) -> Scene:
        """Read and validate a scene file; raises ``InvalidSceneError`` on any problem."""
        from interact.core.scene_file import load_scene

        return load_scene(path)

    def validate(self) -> Scene:
        """Raise ``InvalidSceneError`` naming the first bad field; return self when valid."""
        from interact.core.validation import validate_scene

        validate_scene(self)
        return self


@dataclass(frozen=True)
class Trajectory:
    """A planned ego trajectory at DT including t = 0.

    ``poses`` (T+1, 3) rear-axle x, y [m], heading [rad]; ``speed`` and ``acceleration`` (T+1,);
    ``controls`` (T, 2) acceleration [m/s^2] and steering rate [rad/s] where known.
    """

    poses: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    controls: np.ndarray | None = None
    dt: float = DT

    @property
    def num_steps(self) -> int:
        return len(self.poses) - 1

    @property
    def duration_s(self) -> float:
        return self.num_steps * self.dt
