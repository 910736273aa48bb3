"""Multi-agent traffic logs for the learned predictor: the in-memory form and its versioned NPZ shard.

A ``TrafficLog`` is one recorded scenario at ``DT`` = 0.1 s: every agent's box centre, heading and velocity
at every step (the ego is one of the agents, column ``ego``, as a centred box like the others), the agent
types and sizes, and the map as polylines. It is what ``interact datagen`` writes (one shard per scenario),
what ``interact train`` reads, and what the predictor builds from a planning ``Scene`` at run time
(``log_from_scene``), so training and inference see the same representation.

Shard file ``NAME.npz`` (format ``interact-traffic``, ``VERSION``), loaded with ``allow_pickle=False``:

============== =========== ======= ==============================================================
key            shape       dtype   meaning
============== =========== ======= ==============================================================
``meta``       ()          str     JSON: format, version, scenario_id, seed, dt, ego, metadata
``x``, ``y``   (T, A)      float32 box centre, world frame [m]
``heading``    (T, A)      float32 [rad], CCW from +x
``vx``, ``vy`` (T, A)      float32 world-frame velocity [m/s]
``valid``      (T, A)      bool    the agent exists at that step
``types``      (A,)        int8    ``interact.core.types.AgentType`` codes
``length``     (A,)        float32 box length [m]
``width``      (A,)        float32 box width [m]
``map_points`` (P, 2)      float32 all polyline vertices, world frame [m]
``map_offsets``(L+1,)      int64   polyline l is ``map_points[map_offsets[l]:map_offsets[l+1]]``
``map_kinds``  (L,)        int8    ``PolylineKind`` codes
============== =========== ======= ==============================================================
"""

from __future__ import annotations

import enum
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interact.core.dynamics import center_xy
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import AgentType, Scene

FORMAT = "interact-traffic"
VERSION = 1

_SERIES = ("x", "y", "heading", "vx", "vy")
_KEYS = ("meta", *_SERIES, "valid", "types", "length", "width", "map_points", "map_offsets", "map_kinds")


class InvalidTrafficLogError(ValueError):
    """A traffic shard cannot be read: names the file and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"invalid traffic log {self.path}: {problem}")


class PolylineKind(enum.IntEnum):
    """What a map polyline is."""

    LANE_CENTERLINE = 0
    CROSSWALK = 1
    AREA_BOUNDARY = 2


@dataclass(frozen=True, eq=False)
class MapPolylines:
    """Map polylines, flattened: ``points`` (P, 2) [m] world frame, ``offsets`` (L+1,), ``kinds`` (L,)."""

    points: np.ndarray
    offsets: np.ndarray
    kinds: np.ndarray

    @property
    def num(self) -> int:
        return len(self.kinds)

    def polyline(self, index: int) -> np.ndarray:
        return self.points[self.offsets[index]:self.offsets[index + 1]]

    @staticmethod
    def from_list(polylines: list[np.ndarray], kinds: list[int]) -> MapPolylines:
        lengths = [len(p) for p in polylines]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate(polylines).astype(np.float32) if polylines else np.zeros((0, 2), np.float32)
        return MapPolylines(points, offsets, np.asarray(kinds, dtype=np.int8))


def map_polylines(road: RoadMap) -> MapPolylines:
    """The map as polylines: every lane centreline (driving direction), every crosswalk ring and every
    drivable-area ring (junction shapes), closed rings repeating their first vertex."""
    polys: list[np.ndarray] = []
    kinds: list[int] = []
    for lane in road.lanes.values():
        polys.append(np.asarray(lane.centerline, dtype=np.float64))
        kinds.append(PolylineKind.LANE_CENTERLINE)
    for rings, kind in ((road.crosswalks, PolylineKind.CROSSWALK), (road.areas, PolylineKind.AREA_BOUNDARY)):
        for ring in rings:
            ring = np.asarray(ring, dtype=np.float64)
            if len(ring) >= 3:
                polys.append(np.concatenate([ring, ring[:1]]))
                kinds.append(kind)
    return MapPolylines.from_list(polys, kinds)


@dataclass(frozen=True, eq=False)
class TrafficLog:
    """One multi-agent log at ``dt`` [s]. Series ``x, y, heading, vx, vy`` and ``valid`` are (T, A), time-major;
    ``types``, ``length``, ``width`` are (A,); ``ego`` is the ego's column (-1: no ego); ``polylines`` the map.
    Values where ``valid`` is false are ignored."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    types: np.ndarray
    length: np.ndarray
    width: np.ndarray
    polylines: MapPolylines
    ego: int = 0
    scenario_id: str = ""
    seed: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)
    dt: float = DT

    @property
    def num_steps(self) -> int:
        return self.x.shape[0]

    @property
    def num_agents(self) -> int:
        return self.x.shape[1]

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (``.npz`` appended when missing) atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        meta = {"format": FORMAT, "version": VERSION, "scenario_id": self.scenario_id, "seed": int(self.seed),
                "dt": float(self.dt), "ego": int(self.ego), "metadata": self.metadata}
        arrays = {k: np.asarray(getattr(self, k), dtype=np.float32) for k in _SERIES}
        arrays.update(valid=np.asarray(self.valid, dtype=bool), types=np.asarray(self.types, dtype=np.int8),
                      length=np.asarray(self.length, dtype=np.float32), width=np.asarray(self.width, dtype=np.float32),
                      map_points=self.polylines.points.astype(np.float32),
                      map_offsets=self.polylines.offsets.astype(np.int64),
                      map_kinds=self.polylines.kinds.astype(np.int8), meta=np.array(json.dumps(meta)))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @staticmethod
    def load(path: str | os.PathLike) -> TrafficLog:
        """Read a shard written by ``save``; any problem raises ``InvalidTrafficLogError`` naming it."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in _KEYS if k not in z.files]
                if missing:
                    raise InvalidTrafficLogError(path, f"missing arrays {missing}")
                data = {k: z[k] for k in _KEYS}
        except InvalidTrafficLogError:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            raise InvalidTrafficLogError(path, f"not a readable NPZ file ({exc})") from exc
        try:
            meta = json.loads(str(data["meta"]))
        except json.JSONDecodeError as exc:
            raise InvalidTrafficLogError(path, f"meta is not JSON ({exc})") from exc
        if meta.get("format") != FORMAT:
            raise InvalidTrafficLogError(path, f"format is {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise InvalidTrafficLogError(path, f"unsupported version {meta.get('version')!r} (reader: {VERSION})")
        shape = data["x"].shape
        if len(shape) != 2:
            raise InvalidTrafficLogError(path, f"x has shape {shape}, expected (T, A)")
        for k in (*_SERIES, "valid"):
            if data[k].shape != shape:
                raise InvalidTrafficLogError(path, f"{k} has shape {data[k].shape}, expected {shape}")
        for k in ("types", "length", "width"):
            if data[k].shape != (shape[1],):
                raise InvalidTrafficLogError(path, f"{k} has shape {data[k].shape}, expected ({shape[1]},)")
        offsets, kinds, points = data["map_offsets"], data["map_kinds"], data["map_points"]
        if (offsets.shape != (len(kinds) + 1,) or offsets[0] != 0 or offsets[-1] != len(points)
                or np.any(np.diff(offsets) < 0)):
            raise InvalidTrafficLogError(path, "map_offsets do not index map_points")
        if not np.all(np.isfinite(np.where(data["valid"], data["x"], 0.0))):
            raise InvalidTrafficLogError(path, "non-finite positions at valid steps")
        return TrafficLog(*(data[k] for k in _SERIES), valid=data["valid"], types=data["types"],
                          length=data["length"], width=data["width"],
                          polylines=MapPolylines(points, offsets, kinds), ego=int(meta["ego"]),
                          scenario_id=str(meta["scenario_id"]), seed=int(meta["seed"]),
                          metadata=meta.get("metadata", {}), dt=float(meta["dt"]))


def log_from_scene(scene: Scene, polylines: MapPolylines | None = None, min_history: int = 0) -> TrafficLog:
    """The scene's history as a ``TrafficLog`` (H steps): the ego in column 0 (its box centre and heading at
    every history step are reconstructed backwards from the current state at constant speed and heading,
    the scene holds no ego history), then ``scene.agents`` in their order. An agent valid now but not observed
    at some of the ``min_history`` steps before now gets those steps the same way, from its current velocity
    (the predictor passes one token's length: without a past token the model cannot see an agent's speed, and
    a car first seen parked was rolled like one entering at traffic speed). ``polylines`` defaults to
    ``map_polylines(scene.map)`` (pass a cached one: it depends only on the map)."""
    agents = scene.agents
    h = agents.history_len
    x, y, heading, valid = agents.x.copy(), agents.y.copy(), agents.heading.copy(), agents.valid.copy()
    for t in range(max(h - 1 - min_history, 0), h - 1):  # the steps to fill, t < now
        steps_back = h - 1 - t
        fill = valid[:, -1] & ~valid[:, t]
        x[fill, t] = agents.x[fill, -1] - steps_back * DT * agents.vx[fill, -1]
        y[fill, t] = agents.y[fill, -1] - steps_back * DT * agents.vy[fill, -1]
        heading[fill, t] = agents.heading[fill, -1]
        valid[fill, t] = True
    ego, params = scene.ego, scene.vehicle
    back = (np.arange(h) - (h - 1)) * DT  # (H,) seconds relative to now, <= 0
    rear = np.array([ego.x, ego.y]) + back[:, None] * ego.speed * np.array([np.cos(ego.heading), np.sin(ego.heading)])
    states = np.zeros((h, 7))
    states[:, 0:2], states[:, 2], states[:, 3] = rear, ego.heading, ego.speed
    centre = center_xy(states, params)
    vel = ego.speed * np.array([np.cos(ego.heading), np.sin(ego.heading)])

    def col(ego_value, agent_values):
        return np.concatenate([np.asarray(ego_value, dtype=np.float64)[:, None], agent_values.T], axis=1)

    return TrafficLog(
        col(centre[:, 0], x), col(centre[:, 1], y), col(np.full(h, ego.heading), heading),
        col(np.full(h, vel[0]), agents.vx), col(np.full(h, vel[1]), agents.vy),
        np.concatenate([np.ones((h, 1), bool), valid.T], axis=1),
        np.concatenate([[int(AgentType.VEHICLE)], agents.types]).astype(np.int8),
        np.concatenate([[params.length], agents.length]), np.concatenate([[params.width], agents.width]),
        map_polylines(scene.map) if polylines is None else polylines, ego=0, scenario_id=str(scene.timestep),
    )
