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
from interact.io import (
    EgoTrack,
    GoalRegion,
    ImportedScene,
    SceneImportError,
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
    vehicle = vehicle if vehicle is not None else VehicleParams()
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


def _read_parquet(path: Path) -> dict[str, list]:
    try:
        import pyarrow.parquet as pq
    except ModuleNotFoundError as exc:
        raise AV2ImportError(path, "needs pyarrow: pip install 'interact[av2]'") from exc
    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises ArrowInvalid, OSError, ... for bad files
        raise AV2ImportError(path, f"malformed parquet ({type(exc).__name__}: {exc})") from exc
    missing = [c for c in _COLUMNS if c not in table.column_names]
    if missing:
        raise AV2ImportError(path, f"missing columns {missing} (not an AV2 scenario)")
    if table.num_rows == 0:
        raise AV2ImportError(path, "has no track states")
    columns = table.select(list(_COLUMNS)).to_pydict()
    numeric = ("timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y")
    if any(v is None or not np.isfinite(v) for c in numeric for v in columns[c]):
        raise AV2ImportError(path, "has missing or non-finite track states")
    return columns


def _xy(points: list[dict]) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points], float)


def _road_map(path: Path, speed_limit: float) -> tuple[RoadMap, dict[str, str]]:
    """Lane segments → lanes, drivable areas → ``areas``, pedestrian crossings → crosswalks; also the lane types."""
    try:
        doc = json.loads(path.read_text())
        segments = doc["lane_segments"]
        drivable = doc.get("drivable_areas", {})
        crossings = doc.get("pedestrian_crossings", {})
        centre_width = {
            str(k): lane_geometry(_xy(s["left_lane_boundary"]), _xy(s["right_lane_boundary"]))
            for k, s in segments.items()
        }
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise AV2ImportError(path, f"malformed map JSON ({type(exc).__name__}: {exc})") from exc
    known = set(centre_width)

    def ref(lane_id) -> str | None:
        return str(lane_id) if lane_id is not None and str(lane_id) in known else None

    lanes: dict[str, Lane] = {}
    for key, seg in segments.items():
        key = str(key)
        centre, width = centre_width[key]
        # AV2 neighbour ids name the adjacent segment whatever its direction: same-direction ones are lane
        # change targets, an opposite-direction one on the left is the oncoming lane.
        left, right = ref(seg.get("left_neighbor_id")), ref(seg.get("right_neighbor_id"))
        left_same = left is not None and same_direction(centre, centre_width[left][0])
        right_same = right is not None and same_direction(centre, centre_width[right][0])
        lanes[key] = Lane(
            id=key, centerline=centre, width=width, speed_limit=speed_limit,
            kind=LaneKind.CONNECTOR if seg.get("is_intersection") else LaneKind.DRIVING,
            left=left if left_same else None, right=right if right_same else None,
            opposite=left if left is not None and not left_same else None,
            successors=tuple(r for r in map(ref, seg.get("successors", [])) if r is not None),
            predecessors=tuple(r for r in map(ref, seg.get("predecessors", [])) if r is not None),
        )
    areas = tuple(_xy(a["area_boundary"]) for a in drivable.values())
    crosswalks = tuple(np.concatenate([_xy(c["edge1"]), _xy(c["edge2"])[::-1]]) for c in crossings.values())
    lane_types = {str(k): str(s.get("lane_type", "VEHICLE")) for k, s in segments.items()}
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
