"""Argoverse 2 motion-forecasting scenario (``scenario_<id>.parquet`` + ``log_map_archive_<id>.json``) →
``ImportedScene``. Needs the extra ``[av2]`` (pyarrow); the map is plain JSON.

AV2 conventions this converts from: track positions are box centres in the city frame [m] at 10 Hz
(110 steps, the first 50 observed history), except the "AV" track, which is the ego pose - the
egovehicle frame's origin, the REAR AXLE, as in the scene format. Tracks carry no box sizes, so sizes
are per-type estimates. Lane segments have left/right boundaries in driving direction and neighbour ids
that may point at lanes of either direction.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.geometry import wrap_angle
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, VehicleParams
from interact.core.validation import MAX_SPEED
from interact.io import (
    EgoTrack,
    GoalRegion,
    ImportedScene,
    SceneImportError,
    check_file,
    check_points,
    focus,
    history_window,
    lane_geometry,
    route_to_goal,
    same_direction,
)

AV_TRACK_ID = "AV"

ACCEL_FIT_STEPS = 5
"""Recorded steps (0.5 s) over which the ego's current acceleration is fitted (``_recent_acceleration``)."""

DEFAULT_SPEED_LIMIT = 13.89
"""[m/s] (50 km/h) for every lane: AV2 maps carry no speed limits."""

_AGENT_TYPES = {
    "vehicle": AgentType.VEHICLE, "bus": AgentType.VEHICLE, "motorcyclist": AgentType.CYCLIST,
    "cyclist": AgentType.CYCLIST, "riderless_bicycle": AgentType.CYCLIST, "pedestrian": AgentType.PEDESTRIAN,
}
"""AV2 ``object_type`` → AgentType; the rest (static, background, construction, unknown) are STATIC."""

_SIZES = {"bus": (12.0, 2.5), "vehicle": (4.5, 2.0), "motorcyclist": (2.0, 0.8), "cyclist": (2.0, 0.7),
          "riderless_bicycle": (2.0, 0.7), "pedestrian": (0.6, 0.6)}
"""Estimated box length, width [m] per type (AV2 tracks have no sizes); other types get ``_STATIC_SIZE``."""
_STATIC_SIZE = (1.0, 1.0)

_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x",
            "velocity_y", "scenario_id", "city", "focal_track_id")
_EGO_LANE_TYPES = {"VEHICLE", "BUS"}
"""Lane types the AV's route may use (bike lanes are in the map for the cyclists)."""

MAX_STEPS = 1000
"""Recording steps (100 s at 10 Hz) a scenario may span: AV2 scenarios have 110; the per-track grids are
tracks x steps, so a huge timestep must not size them."""
MAX_GRID_CELLS = 4_000_000
"""Tracks x steps of the recorded grids (six float64 grids: ~200 MB): an AV2 scenario has ~60 x 110."""
MAX_TRACK_SPEED = 2.0 * MAX_SPEED
"""[m/s] |velocity| of a recorded track state: a glitch of a tracker may exceed a vehicle's speed, but not
this (``validation.MAX_SPEED`` bounds what the scene keeps)."""


class AV2ImportError(SceneImportError):
    """An Argoverse 2 scenario cannot be imported; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def import_av2(
    scenario_dir: str | Path, current_step: int = 49, vehicle: VehicleParams | None = None,
    speed_limit: float = DEFAULT_SPEED_LIMIT,
) -> ImportedScene:
    """Import the AV2 scenario in ``scenario_dir`` with recording step ``current_step`` as the current one
    (49: the last observed step of the forecasting split), 2 s of history, the AV as the ego and the route
    along the lanes the AV drives after ``current_step`` (goal: its last recorded position).

    ``speed_limit`` [m/s] is given to every lane. Raises ``AV2ImportError`` for missing or malformed files,
    a scenario without the AV track or the AV unobserved at ``current_step``, and an AV route no lane chain joins.
    """
    scenario_dir = Path(scenario_dir)
    try:
        return _import_av2(scenario_dir, current_step, vehicle, speed_limit)
    except SceneImportError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
        # Every known problem is named by the checks; this keeps the one-error-type promise for the rest.
        raise AV2ImportError(scenario_dir, f"malformed scenario ({type(exc).__name__}: {exc})") from None


def _import_av2(scenario_dir: Path, current_step: int, vehicle: VehicleParams | None,
                speed_limit: float) -> ImportedScene:
    vehicle = vehicle if vehicle is not None else VehicleParams()
    if isinstance(current_step, bool) or not isinstance(current_step, int):
        raise AV2ImportError(scenario_dir, f"current_step must be an integer, got {current_step!r}")
    parquet_path = _one(scenario_dir, "scenario_*.parquet")
    map_path = _one(scenario_dir, "log_map_archive_*.json")
    columns = _read_parquet(parquet_path)
    road, lane_types = _road_map(map_path, speed_limit)

    track_ids = list(dict.fromkeys(columns["track_id"]))
    if AV_TRACK_ID not in track_ids:
        raise AV2ImportError(parquet_path, f"has no {AV_TRACK_ID!r} track (the ego)")
    steps = np.asarray(columns["timestep"], np.int64)
    num_steps = int(steps.max()) + 1
    if not 0 <= current_step < num_steps:
        raise AV2ImportError(parquet_path, f"current_step {current_step} outside the recording (0..{num_steps - 1})")
    row_of = {tid: i for i, tid in enumerate(track_ids)}
    rows = np.array([row_of[t] for t in columns["track_id"]])
    a = len(track_ids)
    if a * num_steps > MAX_GRID_CELLS:
        raise AV2ImportError(parquet_path, f"{a} tracks x {num_steps} steps exceed the importer's limit of "
                                           f"{MAX_GRID_CELLS} track states")
    if len(np.unique(rows * num_steps + steps)) != len(rows):  # a second state would overwrite the first
        dup = np.flatnonzero(np.bincount(rows * num_steps + steps) > 1)[0]
        raise AV2ImportError(parquet_path, f"track {track_ids[dup // num_steps]!r} has two states at timestep "
                                           f"{dup % num_steps}")
    grids = {}
    for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
        grid = np.zeros((a, num_steps))
        grid[rows, steps] = np.asarray(columns[name], float)
        grids[name] = grid
    grids["heading"] = wrap_angle(grids["heading"])
    valid = np.zeros((a, num_steps), bool)
    valid[rows, steps] = True
    object_type = {t: o for t, o in zip(columns["track_id"], columns["object_type"], strict=True)}

    av = row_of[AV_TRACK_ID]
    if not valid[av, current_step]:
        raise AV2ImportError(parquet_path, f"the AV is not observed at current_step {current_step}")
    speed = np.hypot(grids["velocity_x"][av], grids["velocity_y"][av])
    ego_track = EgoTrack(grids["position_x"][av], grids["position_y"][av], grids["heading"][av], speed, valid[av])
    others = [i for i in range(a) if i != av]
    sizes = np.array([_SIZES.get(object_type[track_ids[i]], _STATIC_SIZE) for i in others])
    recorded = Agents(
        ids=tuple(track_ids[i] for i in others),
        types=np.array([_AGENT_TYPES.get(object_type[track_ids[i]], AgentType.STATIC) for i in others], np.int8),
        length=sizes[:, 0], width=sizes[:, 1], x=grids["position_x"][others], y=grids["position_y"][others],
        heading=grids["heading"][others], vx=grids["velocity_x"][others], vy=grids["velocity_y"][others],
        valid=valid[others],
    )

    t = current_step
    accel = _recent_acceleration(speed, valid[av], t)
    ego = EgoState(x=float(ego_track.x[t]), y=float(ego_track.y[t]), heading=float(ego_track.heading[t]),
                   speed=float(speed[t]), acceleration=float(accel))
    route = _route(road, lane_types, ego_track, t, parquet_path)
    meta = {
        "source": "av2", "name": str(columns["scenario_id"][0]), "scenario_id": str(columns["scenario_id"][0]),
        "city": str(columns["city"][0]), "focal_track_id": str(columns["focal_track_id"][0]),
        "lane_types": lane_types,
    }
    scene = Scene(map=road, ego=ego, agents=history_window(recorded, t), route=route, vehicle=vehicle,
                  timestep=t, metadata=meta)
    # The replay drives the AV's recorded track: the raster window covers it too.
    scene = focus(scene, np.stack([ego_track.x, ego_track.y], -1)[ego_track.valid])
    try:
        scene.validate()
    except InvalidSceneError as exc:
        raise AV2ImportError(scenario_dir, f"imports to an invalid scene ({exc})") from exc
    return ImportedScene(scene=scene, recorded=recorded, ego=ego_track, goal=GoalRegion(xy=route.goal_xy))


def _recent_acceleration(speed: np.ndarray, valid: np.ndarray, step: int) -> float:
    """Acceleration [m/s^2] at ``step`` (AV2 gives none): the least-squares slope of the speed (T,) [m/s] over the
    observed steps of the last ``ACCEL_FIT_STEPS`` up to ``step``. A one-step difference of AV2's speeds is too
    noisy (in the test scenario 3.0 m/s^2 where the fit gives 1.8), and an over-estimate starts a closed loop
    beyond the comfort bounds; only past steps are used, as a planner at ``step`` would have them."""
    steps = np.arange(max(0, step - ACCEL_FIT_STEPS + 1), step + 1)
    steps = steps[valid[steps]]
    if len(steps) < 2:
        return 0.0
    return float(np.polyfit(steps * DT, speed[steps], 1)[0])


def _one(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        raise AV2ImportError(folder, f"needs exactly one {pattern} file, found {len(found)}")
    return found[0]


_FLOAT_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
_STRING_COLUMNS = ("track_id", "object_type", "scenario_id", "city", "focal_track_id")


def _read_parquet(path: Path) -> dict[str, list]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ModuleNotFoundError as exc:
        raise AV2ImportError(path, "needs pyarrow: pip install 'interact[av2]'") from exc
    check_file(path, AV2ImportError)
    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises ArrowInvalid, OSError, ... for bad files
        raise AV2ImportError(path, f"malformed parquet ({type(exc).__name__}: {exc})") from exc
    missing = [c for c in _COLUMNS if c not in table.column_names]
    if missing:
        raise AV2ImportError(path, f"missing columns {missing} (not an AV2 scenario)")
    if table.num_rows == 0:
        raise AV2ImportError(path, "has no track states")
    # Column types first: a string or float timestep used to be parsed silently (truncated, or "1.0" as a
    # number), and a negative one indexed the grids from their end.
    schema = table.schema
    if not pa.types.is_integer(schema.field("timestep").type):
        raise AV2ImportError(path, f"column timestep has type {schema.field('timestep').type}, not an integer")
    for c in _FLOAT_COLUMNS:
        kind = schema.field(c).type
        if not (pa.types.is_floating(kind) or pa.types.is_integer(kind)):
            raise AV2ImportError(path, f"column {c} has type {kind}, not a number")
    for c in _STRING_COLUMNS:
        kind = schema.field(c).type
        if not (pa.types.is_string(kind) or pa.types.is_large_string(kind)):
            raise AV2ImportError(path, f"column {c} has type {kind}, not a string")
    columns = table.select(list(_COLUMNS)).to_pydict()
    for c in ("timestep", *_FLOAT_COLUMNS, *_STRING_COLUMNS):
        if any(v is None for v in columns[c]):
            raise AV2ImportError(path, f"column {c} has missing values")
    steps = np.asarray(columns["timestep"], dtype=np.int64)
    if steps.min() < 0 or steps.max() >= MAX_STEPS:
        bad = int(steps.min()) if steps.min() < 0 else int(steps.max())
        raise AV2ImportError(path, f"timestep {bad} outside 0..{MAX_STEPS - 1} (the importer's recording limit)")
    values = {c: np.asarray(columns[c], dtype=float) for c in _FLOAT_COLUMNS}
    for c, v in values.items():
        if not np.isfinite(v).all():
            raise AV2ImportError(path, f"column {c} has non-finite values")
    problem = check_points(np.stack([values["position_x"], values["position_y"]], -1), "a track position")
    if problem:
        raise AV2ImportError(path, problem)
    speed = np.hypot(values["velocity_x"], values["velocity_y"])
    if speed.max() > MAX_TRACK_SPEED:
        raise AV2ImportError(path, f"a track state moves at {speed.max():g} m/s (limit {MAX_TRACK_SPEED:g})")
    for text in ("track_id", "object_type"):
        for v in columns[text]:
            try:
                v.encode("utf-8")
            except UnicodeEncodeError:
                raise AV2ImportError(path, f"column {text} has a value that is not valid Unicode text") from None
    return columns


def _xy(points: object, where: str, path: Path, min_points: int = 1) -> np.ndarray:
    """Points (P, 2) [m] of a list of ``{"x": .., "y": .., ...}`` objects; anything else raises ``AV2ImportError``
    naming ``where`` (a string coordinate was silently converted, and cost minutes)."""
    if not isinstance(points, list) or len(points) < min_points:
        raise AV2ImportError(path, f"{where} must be a list of at least {min_points} points")
    out = np.empty((len(points), 2))
    for i, p in enumerate(points):
        if not isinstance(p, dict) or any(isinstance(p.get(k), bool) or not isinstance(p.get(k), (int, float))
                                          for k in ("x", "y")):
            raise AV2ImportError(path, f"{where}[{i}] must be an object with numbers x and y, got {str(p)[:80]}")
        try:
            out[i] = float(p["x"]), float(p["y"])
        except OverflowError:
            raise AV2ImportError(path, f"{where}[{i}] is out of float64 range") from None
    problem = check_points(out, where)
    if problem:
        raise AV2ImportError(path, problem)
    return out


def _objects(doc: dict, key: str, path: Path, required: bool) -> dict:
    """``doc[key]``: a JSON object of JSON objects (AV2 keys its map elements by id)."""
    if key not in doc:
        if required:
            raise AV2ImportError(path, f"map JSON has no {key!r}")
        return {}
    value = doc[key]
    if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
        raise AV2ImportError(path, f"{key} must be an object of objects keyed by id")
    return value


def _lane_ref(value: object, where: str, path: Path) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise AV2ImportError(path, f"{where} must be a lane id (integer or string) or null, got {str(value)[:80]}")
    return str(value)


def _lane_refs(seg: dict, key: str, where: str, path: Path) -> list[str]:
    value = seg.get(key, [])
    if not isinstance(value, list):
        raise AV2ImportError(path, f"{where}.{key} must be a list of lane ids")
    return [_lane_ref(v, f"{where}.{key}[{i}]", path) for i, v in enumerate(value)]


def _road_map(path: Path, speed_limit: float) -> tuple[RoadMap, dict[str, str]]:
    """Lane segments → lanes, drivable areas → ``areas``, pedestrian crossings → crosswalks; also the lane types."""
    check_file(path, AV2ImportError)
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise AV2ImportError(path, f"malformed map JSON ({type(exc).__name__}: {exc})") from exc
    except RecursionError:
        raise AV2ImportError(path, "malformed map JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise AV2ImportError(path, f"map JSON must be an object, got {type(doc).__name__}")
    segments = _objects(doc, "lane_segments", path, required=True)
    drivable = _objects(doc, "drivable_areas", path, required=False)
    crossings = _objects(doc, "pedestrian_crossings", path, required=False)
    centre_width = {}
    for k, seg in segments.items():
        where = f"lane_segments[{k!r}]"
        left = _xy(seg.get("left_lane_boundary"), f"{where}.left_lane_boundary", path)
        right = _xy(seg.get("right_lane_boundary"), f"{where}.right_lane_boundary", path)
        centre, width = lane_geometry(left, right)
        if len(centre) < 2:
            raise AV2ImportError(path, f"{where} has zero length")
        centre_width[str(k)] = centre, width
    known = set(centre_width)

    def ref(lane_id) -> str | None:
        return str(lane_id) if lane_id is not None and str(lane_id) in known else None

    lanes: dict[str, Lane] = {}
    for key, seg in segments.items():
        key = str(key)
        centre, width = centre_width[key]
        # AV2 neighbour ids name the adjacent segment whatever its direction: same-direction ones are lane
        # change targets, an opposite-direction one on the left is the oncoming lane.
        where = f"lane_segments[{key!r}]"
        left = ref(_lane_ref(seg.get("left_neighbor_id"), f"{where}.left_neighbor_id", path))
        right = ref(_lane_ref(seg.get("right_neighbor_id"), f"{where}.right_neighbor_id", path))
        left_same = left is not None and same_direction(centre, centre_width[left][0])
        right_same = right is not None and same_direction(centre, centre_width[right][0])
        lanes[key] = Lane(
            id=key, centerline=centre, width=width, speed_limit=speed_limit,
            kind=LaneKind.CONNECTOR if seg.get("is_intersection") else LaneKind.DRIVING,
            left=left if left_same else None, right=right if right_same else None,
            opposite=left if left is not None and not left_same else None,
            successors=tuple(r for r in map(ref, _lane_refs(seg, "successors", where, path)) if r is not None),
            predecessors=tuple(r for r in map(ref, _lane_refs(seg, "predecessors", where, path)) if r is not None),
        )
    areas = tuple(_xy(a.get("area_boundary"), f"drivable_areas[{k!r}].area_boundary", path, 3)
                  for k, a in drivable.items())
    crosswalks = tuple(np.concatenate([_xy(c.get("edge1"), f"pedestrian_crossings[{k!r}].edge1", path, 2),
                                       _xy(c.get("edge2"), f"pedestrian_crossings[{k!r}].edge2", path, 2)[::-1]])
                       for k, c in crossings.items())
    lane_types = {}
    for k, seg in segments.items():
        kind = seg.get("lane_type", "VEHICLE")
        if not isinstance(kind, str):
            raise AV2ImportError(path, f"lane_segments[{k!r}].lane_type must be a string, got {str(kind)[:80]}")
        lane_types[str(k)] = kind
    return RoadMap(lanes=lanes, areas=areas, crosswalks=crosswalks, metadata={"source": "av2"}), lane_types


def _route(road: RoadMap, lane_types: dict[str, str], ego: EgoTrack, step: int, path: Path) -> Route:
    """Successor chain from the AV's lane at ``step`` to its lane at its last observed step (the goal)."""
    candidates = [k for k in road.lanes if lane_types[k] in _EGO_LANE_TYPES]
    last = int(np.flatnonzero(ego.valid)[-1])

    def lane_at(t: int) -> str:
        return road.nearest_lane(np.array([ego.x[t], ego.y[t]]), heading=float(ego.heading[t]),
                                 candidates=candidates)[0]

    start, goal = lane_at(step), lane_at(last)
    lane_ids = route_to_goal(road, start, [goal])
    if lane_ids is None:
        raise AV2ImportError(path, f"no successor chain joins the AV's lane {start} at step {step} to its final "
                                   f"lane {goal}")
    return Route(lane_ids=lane_ids, goal_xy=np.array([ego.x[last], ego.y[last]]))
