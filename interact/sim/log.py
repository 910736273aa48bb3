"""The run log of one closed-loop run, and its versioned files (JSON + NPZ, no pickles).

A ``RunLog`` holds everything the nuPlan / interPlan metrics (``interact.sim.metrics``) and rendering need:
the map, the route, the vehicle, the ego's rear-axle states, every agent's box at every step, and the
expert (reference) ego states that give the progress-ratio denominator. Steps are ``dt`` apart
(``interact.core.timing.DT`` = 0.1 s); step 0 is the initial state.

Files: ``save(target)`` writes ``NAME.json`` (format ``interact-runlog``, version, ids, metadata, vehicle,
route, the map in the scene file's encoding, agent ids and types, and the SHA-256 of the arrays file) and
``NAME.npz`` (the numeric arrays, loaded with ``allow_pickle=False``). The NPZ is written first and the JSON
last, each atomically, so a JSON that exists names a complete arrays file. ``load`` checks the format,
version, fields, digest, array names, dtypes and shapes; every problem raises one ``InvalidRunLogError``
naming the file and the problem.

Versions: 2 added the optional ``plan_xy`` array (the executed plan of every step, for videos); version 1
files still load, with ``plan_xy`` None.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from interact.core.dynamics import STATE_DIM
from interact.core.errors import InvalidSceneError
from interact.core.roadmap import RoadMap
from interact.core.scene_file import map_from_dict, map_to_dict
from interact.core.timing import DT
from interact.core.types import AGENT_TYPE_NAMES, AgentType, Route, VehicleParams

FORMAT = "interact-runlog"
VERSION = 2
READ_VERSIONS = (1, 2)
"""Versions ``load`` reads (module docstring)."""
DEFAULT_NAME = "run"
"""File stem used when ``save`` / ``load`` are given a directory."""

_TYPE_CODES = {name: t for t, name in AGENT_TYPE_NAMES.items()}
_TOP_KEYS = ("format", "version", "scenario_id", "seed", "dt", "metadata", "vehicle", "route", "map", "agents",
             "arrays")
_TRACK_SERIES = ("x", "y", "heading", "vx", "vy")
_ARRAY_KEYS = ("ego", "expert", "agent_length", "agent_width", *(f"agent_{k}" for k in _TRACK_SERIES),
               "agent_valid")


class InvalidRunLogError(ValueError):
    """A run-log file cannot be read: names the file and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"invalid run log {self.path}: {problem}")


@dataclass(frozen=True, eq=False)
class Tracks:
    """Agent boxes at every step of a run, time-major.

    ``ids`` (A,) stable string ids; ``types`` (A,) ``AgentType`` codes (int8); ``length``, ``width`` (A,) [m];
    ``x``, ``y`` box centre [m], ``heading`` [rad], ``vx``, ``vy`` [m/s] world frame, and ``valid`` (bool), all
    (N+1, A): row t is step t. Values where ``valid`` is false are ignored (may be NaN).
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
    def speed(self) -> np.ndarray:
        """Speed magnitude (N+1, A) [m/s]."""
        return np.hypot(self.vx, self.vy)

    @staticmethod
    def empty(num_steps: int) -> Tracks:
        """No agents over ``num_steps`` = N+1 steps."""
        z = np.zeros((num_steps, 0))
        return Tracks((), np.zeros(0, np.int8), np.zeros(0), np.zeros(0), z, z, z, z, z, z.astype(bool))


@dataclass(frozen=True, eq=False)
class RunLog:
    """One closed-loop run at ``dt`` [s].

    ``ego`` (N+1, 7) rear-axle states in the ``interact.core.dynamics.StateIndex`` layout (x, y [m], heading
    [rad], speed [m/s], acceleration [m/s^2], steering angle [rad], yaw rate [rad/s]); ``agents`` the tracks
    over the same N+1 steps; ``expert`` (M+1, 7) the reference ego run in the same layout (the denominator of
    the progress ratio, REFERENCE §3.4). ``scenario_id``, ``seed`` and ``metadata`` (JSON values) identify the
    run. ``plan_xy`` (N+1, P, 2) [m, world frame], or None where not recorded, is the rear-axle path of the
    trajectory the planner returned at each step (its first P poses, DT apart); rows without a plan (the last
    step) are NaN. Construction checks the shapes (``ValueError``).
    """

    map: RoadMap
    route: Route
    ego: np.ndarray
    agents: Tracks
    expert: np.ndarray
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    scenario_id: str = ""
    seed: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)
    dt: float = DT
    plan_xy: np.ndarray | None = None

    def __post_init__(self):
        problem = _shape_problem(self)
        if problem:
            raise ValueError(f"RunLog: {problem}")

    @property
    def num_steps(self) -> int:
        """N + 1, the number of logged steps."""
        return self.ego.shape[0]

    def save(self, target: str | os.PathLike) -> Path:
        """Write ``NAME.json`` + ``NAME.npz``. ``target`` is a ``.json`` path, or a directory (created) that gets
        ``run.json`` / ``run.npz``. Returns the JSON path."""
        return save_run_log(self, target)

    @staticmethod
    def load(source: str | os.PathLike) -> RunLog:
        """Read a run log from its ``.json`` path or its directory; raises ``InvalidRunLogError``."""
        return load_run_log(source)


def _shape_problem(log: RunLog) -> str | None:
    """The first shape / dtype inconsistency of a run log, or None."""
    for name in ("ego", "expert"):
        arr = getattr(log, name)
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != STATE_DIM or arr.shape[0] < 1:
            return f"{name} must be a (steps >= 1, {STATE_DIM}) array, got {getattr(arr, 'shape', type(arr))}"
    tr, steps = log.agents, log.ego.shape[0]
    num = len(tr.ids)
    for name in ("types", "length", "width"):
        if np.shape(getattr(tr, name)) != (num,):
            return f"agents.{name} must have shape ({num},), got {np.shape(getattr(tr, name))}"
    for name in (*_TRACK_SERIES, "valid"):
        shape = np.shape(getattr(tr, name))
        if shape != (steps, num):
            return f"agents.{name} must have shape (ego steps = {steps}, agents = {num}), got {shape}"
    if np.asarray(tr.valid).dtype != bool:
        return "agents.valid must be a bool array"
    if not log.dt > 0:
        return f"dt must be positive, got {log.dt}"
    plan = log.plan_xy
    if plan is not None and (not isinstance(plan, np.ndarray) or plan.ndim != 3 or plan.shape[0] != steps
                             or plan.shape[2] != 2):
        return f"plan_xy must be a (ego steps = {steps}, poses, 2) array, got {getattr(plan, 'shape', type(plan))}"
    return None


# ---------------------------------------------------------------------------------------------- writing
def _paths(target: str | os.PathLike) -> tuple[Path, Path]:
    """(json, npz) paths of a ``.json`` path or a directory."""
    target = Path(target)
    json_path = target if target.suffix == ".json" else target / f"{DEFAULT_NAME}.json"
    return json_path, json_path.with_suffix(".npz")


def _atomic_write(path: Path, data: bytes) -> None:
    # Write next to the target and rename, so readers never see a half-written file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_run_log(log: RunLog, target: str | os.PathLike) -> Path:
    """Write ``log`` (see the module docstring); returns the JSON path."""
    json_path, npz_path = _paths(target)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    tr = log.agents
    arrays = {
        "ego": np.asarray(log.ego, float), "expert": np.asarray(log.expert, float),
        "agent_length": np.asarray(tr.length, float), "agent_width": np.asarray(tr.width, float),
        **{f"agent_{k}": np.asarray(getattr(tr, k), float) for k in _TRACK_SERIES},
        "agent_valid": np.asarray(tr.valid, bool),
    }
    if log.plan_xy is not None:
        arrays["plan_xy"] = np.asarray(log.plan_xy, np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    blob = buf.getvalue()
    goal = log.route.goal_xy
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "scenario_id": log.scenario_id,
        "seed": int(log.seed),
        "dt": float(log.dt),
        "metadata": log.metadata,
        "vehicle": {k: float(getattr(log.vehicle, k)) for k in VehicleParams.__dataclass_fields__},
        "route": {"lane_ids": list(log.route.lane_ids),
                  "goal_xy": None if goal is None else np.asarray(goal, float).tolist()},
        "map": map_to_dict(log.map),
        "agents": {"ids": list(tr.ids), "types": [AGENT_TYPE_NAMES[AgentType(int(t))] for t in tr.types]},
        "arrays": {"file": npz_path.name, "sha256": hashlib.sha256(blob).hexdigest()},
    }
    try:
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"RunLog metadata must hold only JSON values ({exc})") from None
    _atomic_write(npz_path, blob)
    _atomic_write(json_path, text.encode("utf-8"))
    return json_path


# ---------------------------------------------------------------------------------------------- reading
def _require(doc: Any, keys: tuple[str, ...], where: str, path: Path) -> dict[str, Any]:
    if not isinstance(doc, dict):
        raise InvalidRunLogError(path, f"{where} must be a JSON object")
    missing = [k for k in keys if k not in doc]
    if missing:
        raise InvalidRunLogError(path, f"{where} lacks field {missing[0]!r}")
    extra = [k for k in doc if k not in keys]
    if extra:
        raise InvalidRunLogError(path, f"{where} has unknown field {extra[0]!r} for version {VERSION}")
    return doc


def _read_document(json_path: Path) -> dict[str, Any]:
    try:
        text = json_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidRunLogError(json_path, "file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidRunLogError(json_path, f"cannot be read as UTF-8 text ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidRunLogError(
            json_path, f"not valid JSON (corrupt or truncated?): {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    # Format and version first: another version may have other fields.
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InvalidRunLogError(json_path, f"not an {FORMAT} document")
    if type(doc.get("version")) is not int or doc["version"] not in READ_VERSIONS:
        raise InvalidRunLogError(
            json_path, f"unsupported {FORMAT} version {doc.get('version')!r} (this build reads versions "
                       f"{', '.join(map(str, READ_VERSIONS))})"
        )
    return _require(doc, _TOP_KEYS, "the document", json_path)


def _read_arrays(npz_path: Path, digest: Any) -> dict[str, np.ndarray]:
    try:
        blob = npz_path.read_bytes()
    except FileNotFoundError:
        raise InvalidRunLogError(npz_path, "arrays file does not exist") from None
    except OSError as exc:
        raise InvalidRunLogError(npz_path, f"cannot be read ({exc})") from None
    if hashlib.sha256(blob).hexdigest() != digest:
        raise InvalidRunLogError(npz_path, "arrays file does not match the digest in its JSON (corrupt, truncated "
                                           "or from another run)")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
            missing = [k for k in _ARRAY_KEYS if k not in npz.files]
            if missing:
                raise InvalidRunLogError(npz_path, f"lacks array {missing[0]!r}")
            # plan_xy is optional (module docstring: version 2).
            return {k: npz[k] for k in (*_ARRAY_KEYS, "plan_xy") if k in npz.files}
    except InvalidRunLogError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidRunLogError(npz_path, f"not a readable NPZ archive ({type(exc).__name__}: {exc})") from None


def load_run_log(source: str | os.PathLike) -> RunLog:
    """Read and check a run log (module docstring); any problem raises ``InvalidRunLogError``."""
    json_path, _ = _paths(source)
    doc = _read_document(json_path)
    try:
        return _from_document(doc, json_path)
    except InvalidRunLogError:
        raise
    except InvalidSceneError as exc:  # the map reader names the field
        raise InvalidRunLogError(json_path, str(exc)) from None
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InvalidRunLogError(json_path, f"malformed ({type(exc).__name__}: {exc})") from None


def _from_document(doc: dict[str, Any], json_path: Path) -> RunLog:
    adoc = _require(doc["arrays"], ("file", "sha256"), "arrays", json_path)
    if not isinstance(adoc["file"], str) or Path(adoc["file"]).name != adoc["file"]:
        raise InvalidRunLogError(json_path, f"arrays.file must be a file name next to the JSON, got {adoc['file']!r}")
    npz_path = json_path.with_name(adoc["file"])
    arrays = _read_arrays(npz_path, adoc["sha256"])
    for key, arr in arrays.items():
        expected = {"agent_valid": np.bool_, "plan_xy": np.float32}.get(key, np.float64)
        if arr.dtype != expected:
            raise InvalidRunLogError(npz_path, f"array {key!r} has dtype {arr.dtype}, expected {np.dtype(expected)}")

    agents_doc = _require(doc["agents"], ("ids", "types"), "agents", json_path)
    ids, names = agents_doc["ids"], agents_doc["types"]
    if not (isinstance(ids, list) and all(isinstance(i, str) for i in ids)):
        raise InvalidRunLogError(json_path, "agents.ids must be a list of strings")
    if not isinstance(names, list) or any(n not in _TYPE_CODES for n in names):
        raise InvalidRunLogError(json_path, f"agents.types must list known agent types ({sorted(_TYPE_CODES)})")
    route_doc = _require(doc["route"], ("lane_ids", "goal_xy"), "route", json_path)
    vehicle_doc = _require(doc["vehicle"], tuple(VehicleParams.__dataclass_fields__), "vehicle", json_path)
    if not isinstance(doc["metadata"], dict):
        raise InvalidRunLogError(json_path, "metadata must be a JSON object")
    if not isinstance(doc["scenario_id"], str) or type(doc["seed"]) is not int:
        raise InvalidRunLogError(json_path, "scenario_id must be a string and seed an integer")
    goal = route_doc["goal_xy"]
    road = map_from_dict(doc["map"])  # raises InvalidSceneError naming the map field
    tracks = Tracks(
        ids=tuple(ids),
        types=np.array([int(_TYPE_CODES[n]) for n in names], dtype=np.int8),
        length=arrays["agent_length"],
        width=arrays["agent_width"],
        **{k: arrays[f"agent_{k}"] for k in _TRACK_SERIES},
        valid=arrays["agent_valid"],
    )
    try:
        return RunLog(
            map=road,
            route=Route(tuple(str(i) for i in route_doc["lane_ids"]),
                        None if goal is None else np.asarray(goal, dtype=float)),
            ego=arrays["ego"],
            agents=tracks,
            expert=arrays["expert"],
            vehicle=VehicleParams(**{k: float(v) for k, v in vehicle_doc.items()}),
            scenario_id=doc["scenario_id"],
            seed=doc["seed"],
            metadata=doc["metadata"],
            dt=float(doc["dt"]),
            plan_xy=arrays.get("plan_xy"),
        )
    except ValueError as exc:  # shape checks of RunLog / Tracks
        raise InvalidRunLogError(npz_path, str(exc)) from None
