"""Waymo Open Motion Dataset ``Scenario`` (TFRecord) → ``ImportedScene``, without TensorFlow. Needs the extra
``[womd]`` (``protobuf``).

A ``.tfrecord`` file is a sequence of records, each: u64 little-endian payload length, u32 masked CRC-32C of the
length bytes, the payload, u32 masked CRC of the payload. Each payload is one serialized ``Scenario``, decoded with
the schema of ``interact.io.womd_schema``. WOMD conventions this converts from: 91 states per track at 10 Hz
(``current_time_index`` 10: 1.1 s of history, 8 s of future), box centres, ``heading`` of the box, world-frame
velocity; lanes are centrelines only (no width) with entry / exit lanes and same-direction neighbours, road lines
and road edges are separate polylines, traffic signals are per-step states of the lane they control.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from interact.core.errors import InvalidSceneError
from interact.core.geometry import wrap_angle
from interact.core.roadmap import Lane, LaneKind, RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, AgentType, EgoState, Route, Scene, SignalState, VehicleParams
from interact.io import (
    MIN_POINT_SPACING,
    EgoTrack,
    GoalRegion,
    ImportedScene,
    SceneImportError,
    check_file,
    check_points,
    crop_map,
    focus,
    history_window,
    route_to_goal,
)

DEFAULT_LANE_WIDTH = 3.6
"""[m] lanes without boundary features on either side (junction connectors): a typical US lane."""
LANE_WIDTH_RANGE = (2.5, 5.5)
"""[m] estimated widths are clipped to this: a boundary far off is a shoulder or a median's far side."""
SPEED_LIMITS = {1: 29.06, 2: 13.89}
"""[m/s] for lanes with ``speed_limit_mph`` 0: freeway 65 mph, surface street 50 km/h."""
MPH = 0.44704
"""[m/s] per mph."""
BIKE_LANE = 3
"""``LaneCenter.type`` of bike lanes: left out of the map (the ego never drives them)."""
STEP_TOLERANCE_S = 0.01
"""[s] how far a step of ``timestamps_seconds`` may be from 0.1 s (WOMD's are 0.1 s +- a few ms of logging jitter;
the steps are taken as nominal 0.1 s)."""
MAX_RECORD_BYTES = 64 * 2**20
"""Largest record a TFRecord may announce [bytes] (WOMD scenarios are ~1 MB)."""

_AGENT_TYPES = {1: AgentType.VEHICLE, 2: AgentType.PEDESTRIAN, 3: AgentType.CYCLIST}
"""``Track.ObjectType`` -> ``AgentType``; ``TYPE_OTHER`` (4) and unset (0) are static unless they move."""
STATIC_MOTION_M = 0.5
"""[m] an "other" object that moves less than this over the recording is static."""
_SIGNAL_STATES = {1: "red", 2: "amber", 3: "green", 4: "red", 5: "amber", 6: "green"}
"""``TrafficSignalLaneState.State`` -> scene state: arrows and round lights alike; unknown (0) and flashing (7, 8:
a stop sign or a warning, not a signal phase) are ``unknown``."""


class WOMDImportError(SceneImportError):
    """A WOMD file cannot be imported; the message names the file, the field and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def split_index(spec: str | Path) -> tuple[Path, int]:
    """``FILE.tfrecord[:INDEX]`` -> (path, record index; 0 without one)."""
    text = str(spec)
    head, sep, tail = text.rpartition(":")
    if sep and tail.isdigit() and not Path(text).exists():
        return Path(head), int(tail)
    return Path(text), 0


def read_records(path: Path) -> list[bytes]:
    """The payloads of a TFRecord file; ``WOMDImportError`` naming the record and field for bad framing (a length
    beyond the file, a length CRC that does not match)."""
    check_file(path, WOMDImportError)
    data = path.read_bytes()
    records, pos = [], 0
    while pos < len(data):
        if pos + 12 > len(data):
            raise WOMDImportError(path, f"record {len(records)}: truncated header at byte {pos}")
        (length,) = struct.unpack_from("<Q", data, pos)
        (length_crc,) = struct.unpack_from("<I", data, pos + 8)
        if _masked_crc(data[pos:pos + 8]) != length_crc:
            raise WOMDImportError(path, f"record {len(records)}: length CRC {length_crc:#010x} does not match "
                                        "(not a TFRecord file, or corrupt)")
        if length > MAX_RECORD_BYTES or pos + 16 + length > len(data):
            raise WOMDImportError(path, f"record {len(records)}: length {length} runs past the end of the file "
                                        f"({len(data)} bytes; truncated?)")
        records.append(data[pos + 12:pos + 12 + length])
        pos += 16 + length
    if not records:
        raise WOMDImportError(path, "holds no records")
    return records


def _crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``, bitwise: used only on the 8 length bytes of each record header (a payload
    CRC in pure Python would cost about a second per scenario; the protobuf decoder checks the payload's structure)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    crc = _crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def import_womd(path: str | Path, index: int = 0, current_step: int | None = None,
                vehicle: VehicleParams | None = None) -> ImportedScene:
    """Import record ``index`` of a WOMD ``.tfrecord`` (``path`` may also be ``FILE.tfrecord:INDEX``).

    ``current_step``: the scene's current step (default the scenario's ``current_time_index``). The self-driving
    car is the ego (its box centre moved to ``vehicle``'s rear axle) and its logged future the expert; the route runs
    from its lane now to its lane at its last valid step. Raises ``WOMDImportError`` (one line: file, field, value).
    """
    path, from_spec = split_index(path)
    index = from_spec if index == 0 else index
    try:
        return _import_womd(path, index, current_step, vehicle if vehicle is not None else VehicleParams())
    except SceneImportError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
        raise WOMDImportError(path, f"malformed scenario ({type(exc).__name__}: {exc})") from None


def _import_womd(path: Path, index: int, current_step: int | None, vehicle: VehicleParams) -> ImportedScene:
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise WOMDImportError(path, f"record index must be a non-negative integer, got {index!r}")
    records = read_records(path)
    if index >= len(records):
        raise WOMDImportError(path, f"record index {index} outside the file's {len(records)} records")
    try:
        from google.protobuf.message import DecodeError

        from interact.io.womd_schema import scenario_class
    except ImportError as exc:
        raise WOMDImportError(path, "needs the protobuf package: pip install 'interact[womd]'") from exc
    try:
        scenario = scenario_class().FromString(records[index])
    except DecodeError as exc:
        raise WOMDImportError(path, f"record {index}: not a Scenario message ({exc})") from exc

    stamps = np.asarray(scenario.timestamps_seconds, float)
    num_steps = len(stamps)
    if num_steps < 2:
        raise WOMDImportError(path, f"timestamps_seconds has {num_steps} entries (needs >= 2)")
    steps = np.diff(stamps)
    if np.any(np.abs(steps - DT) > STEP_TOLERANCE_S):
        bad = int(np.argmax(np.abs(steps - DT) > STEP_TOLERANCE_S))
        raise WOMDImportError(path, f"timestamps_seconds[{bad + 1}] - [{bad}] = {steps[bad]:.4f} s is not 0.1 s")
    t = int(scenario.current_time_index) if current_step is None else current_step
    if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < num_steps:
        raise WOMDImportError(path, f"current step {t!r} outside the recording (0..{num_steps - 1})")
    sdc = int(scenario.sdc_track_index)
    if not 0 <= sdc < len(scenario.tracks):
        raise WOMDImportError(path, f"sdc_track_index {sdc} outside the {len(scenario.tracks)} tracks")

    grids, ids, types, length, width = _tracks(scenario, num_steps, path)
    x, y, heading, vx, vy, valid = grids
    if not valid[sdc, t]:
        raise WOMDImportError(path, f"the self-driving car (track {ids[sdc]}) is not valid at step {t}")
    d = vehicle.rear_axle_to_center
    speed = vx[sdc] * np.cos(heading[sdc]) + vy[sdc] * np.sin(heading[sdc])
    ego_track = EgoTrack(x[sdc] - d * np.cos(heading[sdc]), y[sdc] - d * np.sin(heading[sdc]), heading[sdc].copy(),
                         speed, valid[sdc].copy())
    others = np.array([i for i in range(len(ids)) if i != sdc], dtype=int)
    recorded = Agents(tuple(ids[i] for i in others), types[others], length[others], width[others], x[others],
                      y[others], heading[others], vx[others], vy[others], valid[others])

    road, stop_signs = _road_map(scenario, path)
    route = _route(road, ego_track, t, path)
    track_xy = np.stack([ego_track.x, ego_track.y], -1)[ego_track.valid]
    road = crop_map(road, np.concatenate([track_xy, *(road.lanes[i].centerline for i in route.lane_ids)]),
                    keep=route.lane_ids)
    signals = _signals(scenario, road)
    accel = _acceleration(speed, valid[sdc], t)
    ego = EgoState(x=float(ego_track.x[t]), y=float(ego_track.y[t]), heading=float(ego_track.heading[t]),
                   speed=float(speed[t]), acceleration=accel)
    meta = {
        "source": "womd", "name": str(scenario.scenario_id), "scenario_id": str(scenario.scenario_id),
        "file": path.name, "record": index, "sdc_track_id": ids[sdc],
        "stop_signs": [s for s in stop_signs if any(lane in road.lanes for lane in s["lanes"])],
    }
    scene = Scene(map=road, ego=ego, agents=history_window(recorded, t), route=route, vehicle=vehicle, timestep=t,
                  metadata=meta, signals=signals[t])
    scene = focus(scene, track_xy)
    try:
        scene.validate()
    except InvalidSceneError as exc:
        raise WOMDImportError(path, f"imports to an invalid scene ({exc})") from exc
    return ImportedScene(scene=scene, recorded=recorded, ego=ego_track, goal=GoalRegion(xy=route.goal_xy),
                         signals=signals)


def _tracks(scenario, num_steps: int, path: Path):
    """The tracks as grids (A, T): centre x, y [m], heading [rad], vx, vy [m/s], valid; ids, types, box sizes."""
    a = len(scenario.tracks)
    x, y, heading, vx, vy = (np.zeros((a, num_steps)) for _ in range(5))
    valid = np.zeros((a, num_steps), bool)
    length, width = np.zeros(a), np.zeros(a)
    ids, types = [], np.zeros(a, np.int8)
    for i, track in enumerate(scenario.tracks):
        if len(track.states) != num_steps:
            raise WOMDImportError(path, f"tracks[{i}].states has {len(track.states)} states, timestamps_seconds "
                                        f"{num_steps}")
        ids.append(str(track.id))
        values = np.array([(s.center_x, s.center_y, s.heading, s.velocity_x, s.velocity_y, s.length, s.width,
                            s.valid) for s in track.states], float)
        ok = values[:, 7] > 0
        if not np.isfinite(values[ok]).all():
            raise WOMDImportError(path, f"tracks[{i}] (id {track.id}) has a non-finite state")
        bad = check_points(values[ok, :2], f"tracks[{i}] (id {track.id})")
        if bad:
            raise WOMDImportError(path, bad)
        values[~ok] = 0.0
        x[i], y[i], vx[i], vy[i] = values[:, 0], values[:, 1], values[:, 3], values[:, 4]
        heading[i] = wrap_angle(values[:, 2])
        valid[i] = ok
        length[i] = float(np.median(values[ok, 5])) if ok.any() else 0.0
        width[i] = float(np.median(values[ok, 6])) if ok.any() else 0.0
        kind = _AGENT_TYPES.get(int(track.object_type))
        if kind is None:
            span = values[ok, :2].max(axis=0) - values[ok, :2].min(axis=0) if ok.any() else np.zeros(2)
            kind = AgentType.VEHICLE if np.hypot(*span) > STATIC_MOTION_M else AgentType.STATIC
        types[i] = kind
    # A box without a size (never valid, or logged as 0) gets a pedestrian's, so that validation's "> 0" holds.
    length[length <= 0.0], width[width <= 0.0] = 0.5, 0.5
    return (x, y, heading, vx, vy, valid), ids, types, length, width


def _polyline(points) -> np.ndarray:
    """(P, 2) [m] of repeated ``MapPoint``s, points closer than ``MIN_POINT_SPACING`` to the last kept one dropped."""
    xy = np.array([(p.x, p.y) for p in points], float).reshape(-1, 2)
    if len(xy) < 2:
        return xy
    step = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], np.cumsum(step) > 0])  # fast path: WOMD polylines are 0.5 m apart
    keep[1:] &= step >= MIN_POINT_SPACING
    return xy[keep]


def _road_map(scenario, path: Path) -> tuple[RoadMap, list[dict]]:
    """Lanes (centrelines; width from the boundary features on each side, clipped to ``LANE_WIDTH_RANGE``, else
    ``DEFAULT_LANE_WIDTH``), crosswalks, and the stop signs (for metadata). The drivable area is the union of the lane
    ribbons, which reach the road lines and edges where a lane has them."""
    from scipy.spatial import cKDTree

    features = {f.id: f for f in scenario.map_features}
    boundaries = {}
    for f in scenario.map_features:
        kind = f.WhichOneof("feature_data")
        if kind in ("road_line", "road_edge"):
            xy = _polyline(getattr(f, kind).polyline)
            if len(xy):
                boundaries[f.id] = cKDTree(xy)
    lane_features = [f for f in scenario.map_features if f.WhichOneof("feature_data") == "lane"
                     and f.lane.type != BIKE_LANE]
    known = {str(f.id) for f in lane_features if len(_polyline(f.lane.polyline)) >= 2}
    if not known:
        raise WOMDImportError(path, "map_features has no lane with a polyline (a map is needed to plan)")

    def ref(ids) -> tuple[str, ...]:
        return tuple(dict.fromkeys(str(i) for i in ids if str(i) in known))

    lanes: dict[str, Lane] = {}
    for f in lane_features:
        if str(f.id) not in known:
            continue
        lane = f.lane
        centre = _polyline(lane.polyline)
        bad = check_points(centre, f"map_features id {f.id} (lane) polyline")
        if bad:
            raise WOMDImportError(path, bad)
        half = []
        for side in (lane.left_boundaries, lane.right_boundaries):
            dist = np.full(len(centre), np.nan)
            for segment in side:
                tree = boundaries.get(segment.boundary_feature_id)
                if tree is None:
                    continue
                lo, hi = max(0, segment.lane_start_index), min(len(centre) - 1, segment.lane_end_index)
                if hi >= lo:
                    dist[lo:hi + 1] = tree.query(centre[lo:hi + 1])[0]
            half.append(dist)
        left, right = half
        width = np.where(np.isnan(left), 2.0 * right, np.where(np.isnan(right), 2.0 * left, left + right))
        width = np.clip(np.where(np.isnan(width), DEFAULT_LANE_WIDTH, width), *LANE_WIDTH_RANGE)
        limit = float(lane.speed_limit_mph) * MPH or SPEED_LIMITS.get(int(lane.type), SPEED_LIMITS[2])
        left_ids = ref(n.feature_id for n in lane.left_neighbors)
        right_ids = ref(n.feature_id for n in lane.right_neighbors)
        lanes[str(f.id)] = Lane(
            id=str(f.id), centerline=centre, width=width, speed_limit=limit,
            kind=LaneKind.CONNECTOR if lane.interpolating else LaneKind.DRIVING,
            left=left_ids[0] if left_ids else None, right=right_ids[0] if right_ids else None,
            successors=ref(lane.exit_lanes), predecessors=ref(lane.entry_lanes),
        )
    crosswalks = []
    stop_signs = []
    for f in features.values():
        kind = f.WhichOneof("feature_data")
        if kind == "crosswalk":
            polygon = np.array([(p.x, p.y) for p in f.crosswalk.polygon], float).reshape(-1, 2)
            if len(polygon) >= 3 and check_points(polygon, "crosswalk") is None:
                crosswalks.append(polygon)
        elif kind == "stop_sign":
            p = f.stop_sign.position
            stop_signs.append({"id": str(f.id), "lanes": [str(i) for i in f.stop_sign.lane], "xy": [p.x, p.y]})
    return RoadMap(lanes=lanes, crosswalks=tuple(crosswalks), metadata={"source": "womd"}), stop_signs


def _signals(scenario, road: RoadMap) -> tuple[tuple[SignalState, ...], ...]:
    """Per step the states of the signalled lanes in ``road``: the controlled lane, its stop point and the lane's
    heading there."""
    out = []
    for step in scenario.dynamic_map_states:
        states = {}
        for ls in step.lane_states:
            lane = road.lanes.get(str(ls.lane))
            if lane is None:
                continue
            stop = np.array([ls.stop_point.x, ls.stop_point.y]) if ls.HasField("stop_point") else lane.centerline[0]
            k = int(np.argmin(np.hypot(*(lane.centerline - stop).T)))
            k = min(k, len(lane.centerline) - 2)
            tangent = lane.centerline[k + 1] - lane.centerline[k]
            states[lane.id] = SignalState(lane.id, _SIGNAL_STATES.get(int(ls.state), "unknown"),
                                          (float(stop[0]), float(stop[1])),
                                          float(wrap_angle(np.arctan2(tangent[1], tangent[0]))))
        out.append(tuple(states[k] for k in sorted(states)))
    n = len(scenario.timestamps_seconds)
    return tuple(out[:n]) + ((),) * max(0, n - len(out))


def _route(road: RoadMap, ego: EgoTrack, step: int, path: Path) -> Route:
    """Successor chain from the SDC's lane at ``step`` to its lane at its last valid step (the goal)."""
    last = int(np.flatnonzero(ego.valid)[-1])
    start = road.nearest_lane(np.array([ego.x[step], ego.y[step]]), heading=float(ego.heading[step]))[0]
    goal = road.nearest_lane(np.array([ego.x[last], ego.y[last]]), heading=float(ego.heading[last]))[0]
    lane_ids = route_to_goal(road, start, [goal])
    if lane_ids is None:
        raise WOMDImportError(path, f"no successor chain joins the self-driving car's lane {start} at step {step} to "
                                    f"its final lane {goal}")
    return Route(lane_ids=lane_ids, goal_xy=np.array([ego.x[last], ego.y[last]]))


def _acceleration(speed: np.ndarray, valid: np.ndarray, step: int, window: int = 5) -> float:
    """[m/s^2] at ``step``: the least-squares slope of the speed over the valid steps of the last ``window``
    (a one-step difference of logged speeds is too noisy; as ``interact.io.av2``)."""
    steps = np.arange(max(0, step - window + 1), step + 1)
    steps = steps[valid[steps]]
    if len(steps) < 2:
        return 0.0
    return float(np.polyfit(steps * DT, speed[steps], 1)[0])
