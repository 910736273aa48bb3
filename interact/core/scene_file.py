"""The scene file: one versioned JSON document (spec: docs/scene-format.md).

JSON keeps the file readable and diffable, and Python's float repr round-trips every float64
exactly, so ``Scene.load(Scene.save(s))`` reproduces ``s`` bit for bit. Arrays are nested lists.
Nothing here unpickles anything; every problem becomes one ``InvalidSceneError``.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.types import AGENT_TYPE_NAMES, Agents, AgentType, EgoState, Route, Scene, VehicleParams

FORMAT = "interact-scene"
VERSION = 1
_TYPE_CODES = {name: t for t, name in AGENT_TYPE_NAMES.items()}
_LANE_KINDS = {k.name.lower(): k for k in LaneKind}


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The JSON document of a scene (see docs/scene-format.md)."""
    m, a, e, v = scene.map, scene.agents, scene.ego, scene.vehicle
    return {
        "format": FORMAT,
        "version": VERSION,
        "timestep": int(scene.timestep),
        "metadata": scene.metadata,
        "vehicle": {
            "width": v.width,
            "front_length": v.front_length,
            "rear_length": v.rear_length,
            "wheel_base": v.wheel_base,
            "cog_position_from_rear_axle": v.cog_position_from_rear_axle,
            "max_steering_angle": v.max_steering_angle,
            "accel_time_constant": v.accel_time_constant,
            "steering_time_constant": v.steering_time_constant,
        },
        "ego": {
            "x": e.x,
            "y": e.y,
            "heading": e.heading,
            "speed": e.speed,
            "acceleration": e.acceleration,
            "steering_angle": e.steering_angle,
            "yaw_rate": e.yaw_rate,
        },
        "map": {
            "resolution": m.resolution,
            "metadata": m.metadata,
            "lanes": [
                {
                    "id": lane.id,
                    "kind": LaneKind(lane.kind).name.lower(),
                    "centerline": np.asarray(lane.centerline, float).tolist(),
                    "width": np.asarray(lane.width, float).tolist(),
                    "speed_limit": float(lane.speed_limit),
                    "left": lane.left,
                    "right": lane.right,
                    "opposite": lane.opposite,
                    "successors": list(lane.successors),
                    "predecessors": list(lane.predecessors),
                }
                for lane in m.lanes.values()
            ],
            "areas": [np.asarray(p, float).tolist() for p in m.areas],
            "crosswalks": [np.asarray(p, float).tolist() for p in m.crosswalks],
        },
        "agents": {
            "ids": list(a.ids),
            "types": [AGENT_TYPE_NAMES[AgentType(int(t))] for t in a.types],
            "length": np.asarray(a.length, float).tolist(),
            "width": np.asarray(a.width, float).tolist(),
            "x": np.asarray(a.x, float).tolist(),
            "y": np.asarray(a.y, float).tolist(),
            "heading": np.asarray(a.heading, float).tolist(),
            "vx": np.asarray(a.vx, float).tolist(),
            "vy": np.asarray(a.vy, float).tolist(),
            "valid": np.asarray(a.valid, bool).tolist(),
        },
        "route": {
            "lane_ids": list(scene.route.lane_ids),
            "goal_xy": None if scene.route.goal_xy is None else np.asarray(scene.route.goal_xy, float).tolist(),
        },
    }


def _get(doc: Any, key: str, field: str) -> Any:
    if not isinstance(doc, dict):
        raise InvalidSceneError(field.rsplit(".", 1)[0] if "." in field else field, type(doc).__name__, "must be an object")
    if key not in doc:
        raise InvalidSceneError(field, None, "missing")
    return doc[key]


def _array(value: Any, field: str, dtype: type = float) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise InvalidSceneError(field, value, f"not a rectangular {dtype.__name__} array ({exc})") from None
    if dtype is bool and not all(isinstance(b, bool) for b in np.asarray(value, dtype=object).ravel()):
        raise InvalidSceneError(field, value, "must hold only true/false")
    return arr


def scene_from_dict(doc: Any) -> Scene:
    """Build (and validate) a scene from its JSON document."""
    fmt = _get(doc, "format", "format")
    if fmt != FORMAT:
        raise InvalidSceneError("format", fmt, f"not an {FORMAT} file")
    version = _get(doc, "version", "version")
    if version != VERSION:
        raise InvalidSceneError("version", version, f"unsupported scene format version (this build reads {VERSION})")

    vdoc = _get(doc, "vehicle", "vehicle")
    vehicle = VehicleParams(**{k: float(_get(vdoc, k, f"vehicle.{k}")) for k in VehicleParams.__dataclass_fields__})
    edoc = _get(doc, "ego", "ego")
    ego = EgoState(**{k: float(_get(edoc, k, f"ego.{k}")) for k in EgoState.__dataclass_fields__})

    mdoc = _get(doc, "map", "map")
    lanes: dict[str, Lane] = {}
    for i, ldoc in enumerate(_get(mdoc, "lanes", "map.lanes")):
        f = f"map.lanes[{i}]"
        lane_id = str(_get(ldoc, "id", f"{f}.id"))
        kind = _get(ldoc, "kind", f"{f}.kind")
        if kind not in _LANE_KINDS:
            raise InvalidSceneError(f"{f}.kind", kind, f"unknown lane kind (known: {sorted(_LANE_KINDS)})")
        if lane_id in lanes:
            raise InvalidSceneError(f"{f}.id", lane_id, "duplicate lane id")
        lanes[lane_id] = Lane(
            id=lane_id,
            centerline=_array(_get(ldoc, "centerline", f"{f}.centerline"), f"{f}.centerline"),
            width=_array(_get(ldoc, "width", f"{f}.width"), f"{f}.width"),
            speed_limit=float(_get(ldoc, "speed_limit", f"{f}.speed_limit")),
            kind=_LANE_KINDS[kind],
            left=_get(ldoc, "left", f"{f}.left"),
            right=_get(ldoc, "right", f"{f}.right"),
            opposite=_get(ldoc, "opposite", f"{f}.opposite"),
            successors=tuple(_get(ldoc, "successors", f"{f}.successors")),
            predecessors=tuple(_get(ldoc, "predecessors", f"{f}.predecessors")),
        )
    road = RoadMap(
        lanes=lanes,
        areas=tuple(_array(p, f"map.areas[{i}]") for i, p in enumerate(_get(mdoc, "areas", "map.areas"))),
        crosswalks=tuple(
            _array(p, f"map.crosswalks[{i}]") for i, p in enumerate(_get(mdoc, "crosswalks", "map.crosswalks"))
        ),
        resolution=float(_get(mdoc, "resolution", "map.resolution")),
        metadata=dict(_get(mdoc, "metadata", "map.metadata")),
    )

    adoc = _get(doc, "agents", "agents")
    type_names = _get(adoc, "types", "agents.types")
    codes = []
    for i, name in enumerate(type_names):
        if name not in _TYPE_CODES:
            raise InvalidSceneError(f"agents.types[{i}]", name, f"unknown agent type (known: {sorted(_TYPE_CODES)})")
        codes.append(int(_TYPE_CODES[name]))
    ids = tuple(str(i) for i in _get(adoc, "ids", "agents.ids"))
    hist = {k: _array(_get(adoc, k, f"agents.{k}"), f"agents.{k}") for k in ("x", "y", "heading", "vx", "vy")}
    valid = _array(_get(adoc, "valid", "agents.valid"), "agents.valid", bool)
    if len(ids) == 0:  # empty lists carry no history length; keep the documented (0, H) shape
        hist = {k: v.reshape(0, max(v.shape[-1] if v.ndim == 2 else 1, 1)) for k, v in hist.items()}
        valid = valid.reshape(hist["x"].shape)
    agents = Agents(
        ids=ids,
        types=np.asarray(codes, dtype=np.int8),
        length=_array(_get(adoc, "length", "agents.length"), "agents.length"),
        width=_array(_get(adoc, "width", "agents.width"), "agents.width"),
        valid=valid,
        **hist,
    )

    rdoc = _get(doc, "route", "route")
    goal = _get(rdoc, "goal_xy", "route.goal_xy")
    route = Route(
        lane_ids=tuple(str(i) for i in _get(rdoc, "lane_ids", "route.lane_ids")),
        goal_xy=None if goal is None else _array(goal, "route.goal_xy"),
    )
    scene = Scene(
        map=road,
        ego=ego,
        agents=agents,
        route=route,
        vehicle=vehicle,
        timestep=int(_get(doc, "timestep", "timestep")),
        metadata=dict(_get(doc, "metadata", "metadata")),
    )
    return scene.validate()


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Validate and write ``scene`` atomically to ``path`` (JSON)."""
    scene.validate()
    path = Path(path)
    doc = scene_to_dict(scene)
    text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)
    return path


def load_scene(path: str | os.PathLike) -> Scene:
    """Read, parse and validate a scene file; any problem raises ``InvalidSceneError``."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InvalidSceneError("file", str(path), "does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidSceneError("file", str(path), f"cannot be read ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidSceneError(
            "file", str(path), f"is not valid JSON (corrupt or truncated?): {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    try:
        return scene_from_dict(doc)
    except InvalidSceneError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InvalidSceneError("file", str(path), f"malformed scene document ({type(exc).__name__}: {exc})") from None
