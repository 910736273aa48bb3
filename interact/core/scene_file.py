"""The scene file: one versioned JSON document (spec: docs/scene-format.md).

JSON keeps the file readable and free of code execution, and Python's float repr round-trips every
float64 exactly, so ``Scene.load(Scene.save(s))`` reproduces ``s`` bit for bit. Arrays are nested
lists. The reader is strict: every field is required, unknown fields are rejected, every value is
type-checked, and every problem becomes one ``InvalidSceneError`` naming the field.

The writer writes ``VERSION`` (2: traffic signals). The reader also reads version 1, the same document without
``signals``, as a scene without signals.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.roadmap import Lane, LaneKind, RoadMap, task_window
from interact.core.types import (
    AGENT_TYPE_NAMES,
    SIGNAL_STATES,
    Agents,
    AgentType,
    EgoState,
    Route,
    Scene,
    SignalState,
    VehicleParams,
)

FORMAT = "interact-scene"
VERSION = 2
"""The version the writer writes (1: the first format; 2: ``signals`` added)."""
READ_VERSIONS = (1, 2)
"""The versions the reader reads; a version-1 document is a scene without signals."""
MAX_FILE_BYTES = 64 * 2**20
"""Largest scene file the reader opens [bytes]: parsing costs ~20x the file size in memory, so this bounds a load
to about 1 GB (docs/scene-format.md, "Resource bounds"). The largest real scene here (an imported CommonRoad
intersection) is ~0.5 MB; the 30-agent reference scene 0.2 MB."""
_TYPE_CODES = {name: t for t, name in AGENT_TYPE_NAMES.items()}
_LANE_KINDS = {k.name.lower(): k for k in LaneKind}

_TOP_KEYS_V1 = ("format", "version", "timestep", "metadata", "vehicle", "ego", "map", "agents", "route")
_TOP_KEYS = (*_TOP_KEYS_V1, "signals")
_VEHICLE_KEYS = tuple(VehicleParams.__dataclass_fields__)
_EGO_KEYS = tuple(EgoState.__dataclass_fields__)
_MAP_KEYS = ("resolution", "metadata", "lanes", "areas", "crosswalks")
_LANE_KEYS = (
    "id", "kind", "centerline", "width", "speed_limit", "left", "right", "opposite", "successors", "predecessors"
)
_HISTORY_KEYS = ("x", "y", "heading", "vx", "vy")
_AGENT_KEYS = ("ids", "types", "history_steps", "length", "width", *_HISTORY_KEYS, "valid")
_ROUTE_KEYS = ("lane_ids", "goal_xy")
_SIGNAL_KEYS = ("lane_id", "state", "stop_xy", "stop_heading")


def map_to_dict(road: RoadMap) -> dict[str, Any]:
    """The ``map`` object of the scene document (docs/scene-format.md); shared by every file that stores a map."""
    return {
        "resolution": float(road.resolution),
        "metadata": road.metadata,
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
            for lane in road.lanes.values()
        ],
        "areas": [np.asarray(p, float).tolist() for p in road.areas],
        "crosswalks": [np.asarray(p, float).tolist() for p in road.crosswalks],
    }


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The JSON document of a scene (see docs/scene-format.md); plain Python types only."""
    m, a, e, v = scene.map, scene.agents, scene.ego, scene.vehicle
    return {
        "format": FORMAT,
        "version": VERSION,
        "timestep": int(scene.timestep),
        "metadata": scene.metadata,
        "vehicle": {k: float(getattr(v, k)) for k in _VEHICLE_KEYS},
        "ego": {k: float(getattr(e, k)) for k in _EGO_KEYS},
        "map": map_to_dict(m),
        "agents": {
            "ids": list(a.ids),
            "types": [AGENT_TYPE_NAMES[AgentType(int(t))] for t in a.types],
            "history_steps": int(a.history_len),
            "length": np.asarray(a.length, float).tolist(),
            "width": np.asarray(a.width, float).tolist(),
            **{k: np.asarray(getattr(a, k), float).tolist() for k in _HISTORY_KEYS},
            "valid": np.asarray(a.valid, bool).tolist(),
        },
        "route": {
            "lane_ids": list(scene.route.lane_ids),
            "goal_xy": None if scene.route.goal_xy is None else np.asarray(scene.route.goal_xy, float).tolist(),
        },
        "signals": [
            {"lane_id": sig.lane_id, "state": sig.state, "stop_xy": [float(v) for v in sig.stop_xy],
             "stop_heading": float(sig.stop_heading)}
            for sig in scene.signals
        ],
    }


# ---------------------------------------------------------------------------------------------- reader
def _join(field: str, key: str) -> str:
    return f"{field}.{key}" if field else key


def _object(doc: Any, field: str, keys: tuple[str, ...], version: int = VERSION) -> dict[str, Any]:
    """``doc`` as a JSON object with exactly ``keys`` (all required, nothing else) of document ``version``."""
    if not isinstance(doc, dict):
        raise InvalidSceneError(field or "document", type(doc).__name__, "must be a JSON object")
    for key in keys:
        if key not in doc:
            raise InvalidSceneError(_join(field, key), None, "missing")
    extra = [k for k in doc if k not in keys]
    if extra:
        raise InvalidSceneError(_join(field, str(extra[0])), doc[extra[0]], f"unknown field in version {version}")
    return doc


def _number(value: Any, field: str) -> float:
    # bool is an int subclass in Python; true/false is never a number in this format.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidSceneError(field, value, "must be a number")
    try:
        return float(value)
    except OverflowError:
        raise InvalidSceneError(field, value, "out of float64 range") from None


def _integer(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidSceneError(field, value, "must be an integer")
    return value


def _string(value: Any, field: str, nullable: bool = False) -> str | None:
    if value is None and nullable:
        return None
    if not isinstance(value, str):
        raise InvalidSceneError(field, value, "must be a string or null" if nullable else "must be a string")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:  # JSON's \ud800 escapes can carry lone surrogates: unprintable, unsavable
        raise InvalidSceneError(field, value, "is not valid Unicode text (a lone surrogate)") from None
    return value


def _list(value: Any, field: str) -> list:
    if not isinstance(value, list):
        raise InvalidSceneError(field, value, "must be a JSON array")
    return value


def _strings(value: Any, field: str) -> tuple[str, ...]:
    return tuple(_string(v, f"{field}[{i}]") for i, v in enumerate(_list(value, field)))


def _nested(value: Any, field: str, ndim: int, leaf: Callable[[Any], bool], what: str) -> list:
    """The leaves of ``value``, nested lists exactly ``ndim`` deep and rectangular, each passing ``leaf``;
    anything else raises ``InvalidSceneError``. Walked level by level, so no depth of nesting recurses or reaches
    numpy (which fails on arrays nested over 32 deep)."""
    level = [value]
    for _ in range(ndim):
        if not all(type(v) is list for v in level):
            raise InvalidSceneError(field, value, f"must be a rectangular {ndim}-d array of {what}")
        if len({len(v) for v in level}) > 1:
            raise InvalidSceneError(field, value, f"must be a rectangular {ndim}-d array of {what} (ragged)")
        level = [x for v in level for x in v]
    if not all(leaf(v) for v in level):
        raise InvalidSceneError(field, value, f"must be a rectangular {ndim}-d array of {what}")
    return level


def _array(value: Any, field: str, ndim: int) -> np.ndarray:
    """A float64 array of ``ndim`` dimensions from nested lists of numbers (shape checked by validation)."""
    _nested(value, field, ndim, lambda v: type(v) in (int, float), "numbers")
    try:
        return np.array(value, dtype=float)
    except OverflowError:
        raise InvalidSceneError(field, value, "out of float64 range") from None


def _bool_array(value: Any, field: str) -> np.ndarray:
    _nested(value, field, 2, lambda v: type(v) is bool, "true/false")
    return np.array(value, dtype=bool)


def _json_values(value: Any, field: str) -> None:
    """Metadata must be what a save can write back: JSON without NaN / Infinity, text without lone surrogates
    (loading what cannot be saved broke every later save)."""
    try:
        json.dumps(value, allow_nan=False, ensure_ascii=False).encode("utf-8")
    except (TypeError, ValueError) as exc:  # UnicodeEncodeError is a ValueError
        raise InvalidSceneError(field, value, f"must hold only JSON values ({type(exc).__name__}: {exc})") from None


def _metadata(value: Any, field: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InvalidSceneError(field, value, "must be a JSON object")
    _json_values(value, field)
    return dict(value)


def _lane(ldoc: Any, index: int) -> Lane:
    f = f"map.lanes[{index}]"
    if isinstance(ldoc, dict) and isinstance(ldoc.get("id"), str):
        f = f"map.lanes[{ldoc['id']!r}]"  # named by id where it has one, as validation does
    ldoc = _object(ldoc, f, _LANE_KEYS)
    lane_id = _string(ldoc["id"], f"map.lanes[{index}].id")
    kind = ldoc["kind"]
    if not isinstance(kind, str) or kind not in _LANE_KINDS:
        raise InvalidSceneError(f"{f}.kind", kind, f"unknown lane kind (known: {sorted(_LANE_KINDS)})")
    return Lane(
        id=lane_id,
        centerline=_array(ldoc["centerline"], f"{f}.centerline", 2),
        width=_array(ldoc["width"], f"{f}.width", 1),
        speed_limit=_number(ldoc["speed_limit"], f"{f}.speed_limit"),
        kind=_LANE_KINDS[kind],
        left=_string(ldoc["left"], f"{f}.left", nullable=True),
        right=_string(ldoc["right"], f"{f}.right", nullable=True),
        opposite=_string(ldoc["opposite"], f"{f}.opposite", nullable=True),
        successors=_strings(ldoc["successors"], f"{f}.successors"),
        predecessors=_strings(ldoc["predecessors"], f"{f}.predecessors"),
    )


def map_from_dict(mdoc: Any) -> RoadMap:
    """Read a ``map`` object (``map_to_dict``); any problem raises ``InvalidSceneError`` naming the map field."""
    mdoc = _object(mdoc, "map", _MAP_KEYS)
    lanes: dict[str, Lane] = {}
    for i, ldoc in enumerate(_list(mdoc["lanes"], "map.lanes")):
        lane = _lane(ldoc, i)
        if lane.id in lanes:
            raise InvalidSceneError(f"map.lanes[{i}].id", lane.id, "duplicate lane id")
        lanes[lane.id] = lane
    polygons = {
        key: tuple(_array(p, f"map.{key}[{i}]", 2) for i, p in enumerate(_list(mdoc[key], f"map.{key}")))
        for key in ("areas", "crosswalks")
    }
    return RoadMap(
        lanes=lanes,
        resolution=_number(mdoc["resolution"], "map.resolution"),
        metadata=_metadata(mdoc["metadata"], "map.metadata"),
        **polygons,
    )


def _agents(adoc: Any) -> Agents:
    adoc = _object(adoc, "agents", _AGENT_KEYS)
    ids = _strings(adoc["ids"], "agents.ids")
    codes = []
    for i, name in enumerate(_list(adoc["types"], "agents.types")):
        if not isinstance(name, str) or name not in _TYPE_CODES:
            raise InvalidSceneError(f"agents.types[{i}]", name, f"unknown agent type (known: {sorted(_TYPE_CODES)})")
        codes.append(int(_TYPE_CODES[name]))
    steps = _integer(adoc["history_steps"], "agents.history_steps")
    if steps < 1:
        raise InvalidSceneError("agents.history_steps", steps, "must be at least 1 (the current step)")
    hist = {k: _array(adoc[k], f"agents.{k}", 2) for k in _HISTORY_KEYS}
    hist["valid"] = _bool_array(adoc["valid"], "agents.valid")
    # An empty list carries no second axis; the documented shape of no agents is (0, history_steps).
    hist = {k: v.reshape(0, steps) if v.size == 0 and len(ids) == 0 else v for k, v in hist.items()}
    if hist["x"].ndim != 2 or hist["x"].shape[1] != steps:
        raise InvalidSceneError("agents.x", hist["x"].shape, f"must have shape ({len(ids)}, history_steps = {steps})")
    return Agents(
        ids=ids,
        types=np.asarray(codes, dtype=np.int8),
        length=_array(adoc["length"], "agents.length", 1),
        width=_array(adoc["width"], "agents.width", 1),
        **hist,
    )


def _signals(value: Any) -> tuple[SignalState, ...]:
    out = []
    for i, sdoc in enumerate(_list(value, "signals")):
        f = f"signals[{i}]"
        sdoc = _object(sdoc, f, _SIGNAL_KEYS)
        state = sdoc["state"]
        if not isinstance(state, str) or state not in SIGNAL_STATES:
            raise InvalidSceneError(f"{f}.state", state, f"unknown signal state (known: {list(SIGNAL_STATES)})")
        xy = _array(sdoc["stop_xy"], f"{f}.stop_xy", 1)
        if xy.shape != (2,):
            raise InvalidSceneError(f"{f}.stop_xy", sdoc["stop_xy"], "must be [x, y]")
        out.append(SignalState(lane_id=_string(sdoc["lane_id"], f"{f}.lane_id"), state=state,
                               stop_xy=(float(xy[0]), float(xy[1])),
                               stop_heading=_number(sdoc["stop_heading"], f"{f}.stop_heading")))
    return tuple(out)


def scene_from_dict(doc: Any) -> Scene:
    """Build and validate a scene from its JSON document; any problem raises ``InvalidSceneError``."""
    try:
        return _scene_from_dict(doc)
    except InvalidSceneError:
        raise
    except (TypeError, ValueError, KeyError, OverflowError, AttributeError, IndexError, RecursionError) as exc:
        # Every known problem is named by the checks; this only keeps the one-error-type promise.
        raise InvalidSceneError("document", type(doc).__name__, f"malformed ({type(exc).__name__}: {exc})") from None


def focus_map(road: RoadMap, ego: EgoState, route: Route) -> RoadMap:
    """``road`` with its rasters limited to the task (``roadmap.task_window``: the ego and its route's lanes) when
    the map is larger than the raster's cell budget, so planning cost follows the task, not the map's extent.
    Unknown route lanes and non-finite positions are left to validation, which names them."""
    points = [np.array([[ego.x, ego.y]], dtype=float)]
    points += [road.lanes[i].centerline for i in route.lane_ids if i in road.lanes]
    try:
        return task_window(road, np.concatenate([np.asarray(p, dtype=float).reshape(-1, 2) for p in points]))
    except (ValueError, TypeError):  # a map without lanes or with malformed geometry: validation names it
        return road


def _scene_from_dict(doc: Any) -> Scene:
    if not isinstance(doc, dict):
        raise InvalidSceneError("document", type(doc).__name__, "must be a JSON object")
    # Format and version first: a document of another version may have other fields.
    if "format" not in doc:
        raise InvalidSceneError("format", None, f"missing (expected {FORMAT!r})")
    if doc["format"] != FORMAT:
        raise InvalidSceneError("format", doc["format"], f"not an {FORMAT} document")
    if "version" not in doc:
        raise InvalidSceneError("version", None, "missing")
    version = doc["version"]
    if type(version) is not int or version not in READ_VERSIONS:
        readable = " or ".join(map(str, READ_VERSIONS))
        reason = f"unsupported {FORMAT} version (this build reads version {readable})"
        raise InvalidSceneError("version", version, reason)
    doc = _object(doc, "", _TOP_KEYS if version >= 2 else _TOP_KEYS_V1, version)
    vdoc = _object(doc["vehicle"], "vehicle", _VEHICLE_KEYS)
    edoc = _object(doc["ego"], "ego", _EGO_KEYS)
    rdoc = _object(doc["route"], "route", _ROUTE_KEYS)
    goal = rdoc["goal_xy"]
    ego = EgoState(**{k: _number(edoc[k], f"ego.{k}") for k in _EGO_KEYS})
    route = Route(
        lane_ids=_strings(rdoc["lane_ids"], "route.lane_ids"),
        goal_xy=None if goal is None else _array(goal, "route.goal_xy", 1),
    )
    scene = Scene(
        map=focus_map(map_from_dict(doc["map"]), ego, route),
        ego=ego,
        agents=_agents(doc["agents"]),
        route=route,
        vehicle=VehicleParams(**{k: _number(vdoc[k], f"vehicle.{k}") for k in _VEHICLE_KEYS}),
        timestep=_integer(doc["timestep"], "timestep"),
        metadata=_metadata(doc["metadata"], "metadata"),
        signals=_signals(doc["signals"]) if version >= 2 else (),
    )
    return scene.validate()


# ---------------------------------------------------------------------------------------------- files
def _check_json(value: Any, field: str) -> None:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InvalidSceneError(field, value, f"must hold only JSON values ({exc})") from None


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Validate and write ``scene`` atomically to ``path`` (JSON). Returns the path written."""
    scene.validate()
    _check_json(scene.metadata, "metadata")
    _check_json(scene.map.metadata, "map.metadata")
    path = Path(path)
    text = json.dumps(scene_to_dict(scene), allow_nan=False, separators=(",", ":"))
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write next to the target and rename, so readers never see a half-written file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a scene file is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_scene(path: str | os.PathLike) -> Scene:
    """Read, parse and validate a scene file; any problem raises ``InvalidSceneError``."""
    path = Path(path)
    try:
        if not path.exists():
            raise InvalidSceneError("file", str(path), "does not exist")
        if not path.is_file():  # a folder, a FIFO or a device would block or never end
            raise InvalidSceneError("file", str(path), "is not a regular file")
        with path.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)  # read no more than the cap, even from a file that grows
        if len(raw) > MAX_FILE_BYTES:
            raise InvalidSceneError("file", str(path), f"is larger than the scene-file limit of {MAX_FILE_BYTES} "
                                                       "bytes (docs/scene-format.md, Resource bounds)")
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidSceneError("file", str(path), f"cannot be read as UTF-8 text ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        reason = f"is not valid JSON (corrupt or truncated?): {exc.msg} at line {exc.lineno} column {exc.colno}"
        raise InvalidSceneError("file", str(path), reason) from None
    except RecursionError:
        raise InvalidSceneError("file", str(path), "is not a scene document (JSON nested too deeply)") from None
    return scene_from_dict(doc)
