"""Importers of recorded scenes (CommonRoad XML, Argoverse 2 parquet + map JSON) into the planner's ``Scene``.

``interact.io.commonroad.import_commonroad`` and ``interact.io.av2.import_av2`` each return an
``ImportedScene``: the ``Scene`` at the chosen current step plus every recorded trajectory for log
replay. The heavy readers (``commonroad-io``, ``pyarrow``; extras ``[commonroad]`` and ``[av2]``) are
imported only inside those functions, so importing this package needs neither.

This module holds what both importers share: the result types, lanes from boundary polylines,
history windows and the route search. Frames and units are the scene's (docs/scene-format.md):
world-frame metres, radians CCW from +x, integer steps at ``DT`` = 0.1 s.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from interact.core.errors import UserError
from interact.core.geometry import polyline_arclength, wrap_angle
from interact.core.roadmap import MAX_RASTER_CELLS, RoadMap, map_bounds, task_window
from interact.core.types import Agents, Scene, SignalState
from interact.core.validation import MAX_ABS_COORDINATE

HISTORY_STEPS = 21
"""History columns of the imported scene (2 s at DT plus the current step) where the recording has them."""

MIN_POINT_SPACING = 1e-3
"""Centreline points closer than this [m] are merged: the scene format forbids repeated vertices."""


MAX_FILE_BYTES = 64 * 2**20
"""Largest recording file an importer opens [bytes] (a CommonRoad XML, an AV2 parquet or map JSON): the readers
hold several times a file's size in memory, so this bounds an import to about 1 GB (docs/scene-format.md,
"Resource bounds"). The real files here are 0.2-0.3 MB; CommonRoad's largest maps are a few MB."""


class SceneImportError(UserError):
    """Base of the importers' errors; each importer raises its own subclass naming the file and problem."""


def check_file(path, error: type[SceneImportError]) -> None:
    """Raise ``error(path, problem)`` unless ``path`` is a regular file of at most ``MAX_FILE_BYTES``."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise error(path, "no such file" if not path.exists() else "is not a regular file")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise error(path, f"is {size} bytes, larger than the importers' limit of {MAX_FILE_BYTES} bytes "
                          "(docs/scene-format.md, Resource bounds)")


def check_points(xy: np.ndarray, what: str) -> str | None:
    """The problem of a point array (..., 2) [m] (non-finite, or beyond ``MAX_ABS_COORDINATE``), else None."""
    xy = np.asarray(xy, dtype=float)
    if not np.isfinite(xy).all():
        return f"{what} has a non-finite coordinate"
    if xy.size and np.abs(xy).max() > MAX_ABS_COORDINATE:
        return f"{what} has a coordinate beyond {MAX_ABS_COORDINATE:g} m ({np.abs(xy).max():g})"
    return None


def focus(scene: Scene, *tracks: np.ndarray) -> Scene:
    """``scene`` with its map's rasters limited to the task (``roadmap.task_window``): the ego, its route's lanes
    and the recorded ``tracks`` (N, 2) [m] a log replay drives through, when the map exceeds the raster budget."""
    road = scene.map
    points = [np.array([[scene.ego.x, scene.ego.y]])] + [road.lanes[i].centerline for i in scene.route.lane_ids
                                                        if i in road.lanes]
    points += [np.asarray(t, dtype=float).reshape(-1, 2) for t in tracks]
    focused = task_window(road, np.concatenate(points))
    return scene if focused is road else replace(scene, map=focused)


CROP_MARGIN = 100.0
"""[m] a large map keeps the lanes within this distance of the task's bounding box (``crop_map``): 8 s at 45 km/h
beyond the route, more than the planner's 4 s horizon and the agents it reacts to."""


def crop_map(road: RoadMap, points: np.ndarray, margin: float = CROP_MARGIN, keep: Sequence[str] = ()) -> RoadMap:
    """``road`` without the lanes, areas and crosswalks that lie wholly outside the bounding box of ``points``
    (N, 2) [m] (the ego, its route, a recorded ego track) grown by ``margin`` [m], when the whole map exceeds the
    raster budget (``MAX_RASTER_CELLS`` at its resolution); otherwise ``road`` itself. Lanes in ``keep`` (the route)
    always stay; references to dropped lanes are removed; ``metadata['cropped']`` records the window and how many
    lanes were dropped. A city-sized CommonRoad or Waymo map then costs what the task needs, not what the map holds.
    """
    lo, hi = map_bounds(road)
    extent = hi - lo
    if extent[0] * extent[1] / road.resolution**2 <= MAX_RASTER_CELLS:
        return road
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return road
    w_lo, w_hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin

    def inside(xy: np.ndarray) -> bool:
        return bool(np.any(np.all((xy >= w_lo) & (xy <= w_hi), axis=1)))

    kept = {k for k, lane in road.lanes.items() if k in set(keep) or inside(lane.centerline)}
    if len(kept) == len(road.lanes):
        return road

    def ref(lane_id: str | None) -> str | None:
        return lane_id if lane_id in kept else None

    lanes = {
        k: replace(lane, left=ref(lane.left), right=ref(lane.right), opposite=ref(lane.opposite),
                   successors=tuple(s for s in lane.successors if s in kept),
                   predecessors=tuple(s for s in lane.predecessors if s in kept))
        for k, lane in road.lanes.items() if k in kept
    }
    meta = {**road.metadata, "cropped": {"window_m": [*map(float, w_lo), *map(float, w_hi)],
                                         "lanes_dropped": len(road.lanes) - len(kept)}}
    return replace(road, lanes=lanes, areas=tuple(a for a in road.areas if inside(a)),
                   crosswalks=tuple(c for c in road.crosswalks if inside(c)), metadata=meta)


def resample_recording(agents: Agents, src_dt: float, dt: float) -> Agents:
    """``agents`` (A, T) recorded every ``src_dt`` [s] resampled to every ``dt`` [s] from the same time 0: column ``j``
    is time ``j * dt``. Positions and velocities are interpolated linearly, headings along the shorter arc (across
    +-pi), between the two recorded samples around each time; a time is valid where both are (or where it coincides
    with a valid sample, whose values it then takes exactly). Columns run to the last recorded time."""
    if abs(src_dt - dt) <= 1e-12:
        return agents
    last_time = (agents.x.shape[1] - 1) * src_dt
    num = int(np.floor(last_time / dt + 1e-9)) + 1
    pos = np.arange(num) * dt / src_dt  # fractional source column of each new column
    i = np.floor(pos + 1e-9).astype(int)
    f = pos - i
    f[f < 1e-9] = 0.0  # a shared time stamp takes the recorded value exactly
    j = np.minimum(i + 1, agents.x.shape[1] - 1)
    exact = f == 0.0
    valid = agents.valid[:, i] & (agents.valid[:, j] | exact)

    def lerp(v: np.ndarray) -> np.ndarray:
        return np.where(exact, v[:, i], v[:, i] + f * (v[:, j] - v[:, i]))

    dh = wrap_angle(agents.heading[:, j] - agents.heading[:, i])
    heading = np.where(exact, agents.heading[:, i], wrap_angle(agents.heading[:, i] + f * dh))
    return Agents(agents.ids, agents.types, agents.length, agents.width, lerp(agents.x), lerp(agents.y),
                  heading, lerp(agents.vx), lerp(agents.vy), valid)


@dataclass(frozen=True)
class EgoTrack:
    """A recorded ego trajectory (AV2's "AV" track). Arrays (T,): column ``j`` is recording step ``j``.

    ``x, y`` are the REAR AXLE [m] in the world frame, ``heading`` [rad], ``speed`` [m/s] along the
    heading; ``valid`` marks the observed steps.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray


GOAL_RADIUS_M = 2.0
"""[m] a goal given as a point (AV2: the AV's last position) is reached within this distance of the ego's rear
axle: nuPlan's 2 m progress threshold (``score_progress_threshold``)."""


@dataclass(frozen=True)
class GoalRegion:
    """Where, when and how the ego should arrive; every condition that is set must hold at one step.

    ``lane_ids``: the ego's box centre lies in one of these lanes (their polygons; empty: no lane condition).
    ``xy`` (2,) [m]: the ego's rear axle within ``radius`` [m] of this point (None: no point condition).
    ``shapes``: polygons (V, 2) [m]; the ego's box centre lies in one of them (empty: no shape condition;
    CommonRoad's rectangles, circles, polygons and shape groups).
    ``steps``: (first, last) recording steps, inclusive (None: any time). ``speed`` (lo, hi) [m/s] and
    ``heading`` (lo, hi) [rad, the interval from lo counter-clockwise to hi]: bounds on the ego's state
    (None: unbounded). With neither lanes, a point nor shapes the goal is only a time / speed / heading condition.
    ``alternatives``: where non-empty, the goal is reached when any one of these regions is (CommonRoad's goal
    states are alternatives); the fields above are then their union / hull, which the route and the progress
    reference use.
    """

    lane_ids: tuple[str, ...] = ()
    xy: np.ndarray | None = None
    radius: float = GOAL_RADIUS_M
    steps: tuple[int, int] | None = None
    speed: tuple[float, float] | None = None
    heading: tuple[float, float] | None = None
    shapes: tuple[np.ndarray, ...] = ()
    alternatives: tuple[GoalRegion, ...] = ()


@dataclass(frozen=True)
class ImportedScene:
    """An imported recording.

    ``scene``: the planner's view at recording step ``scene.timestep`` (up to ``HISTORY_STEPS`` of history).
    ``recorded``: every recorded agent except the ego over the whole recording, as ``Agents`` whose
    column ``j`` is recording step ``j`` (so ``recorded.x[:, scene.timestep]`` is the current step);
    ``valid`` is False where an agent was not observed. ``ego``: the recorded ego, or None where the
    source has none (CommonRoad planning problems only give the initial state). ``goal``: the mission's
    goal region (CommonRoad: the planning problem's goal; AV2: the AV's last recorded position). ``signals``: the
    traffic-signal states of every recording step (``signals[j]`` at step ``j``, so ``signals[scene.timestep]`` is
    ``scene.signals``); empty where the source has no signals.
    """

    scene: Scene
    recorded: Agents
    ego: EgoTrack | None
    goal: GoalRegion
    signals: tuple[tuple[SignalState, ...], ...] = ()


def resample_polyline(xy: np.ndarray, num: int) -> np.ndarray:
    """``num`` points (num, 2) at equal arc-length fractions along polyline ``xy`` (P, 2)."""
    s = polyline_arclength(xy)
    q = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=-1)


def lane_geometry(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline (P, 2) and width (P,) [m] of a lane from its left and right boundaries (in driving direction).

    Both boundaries are resampled to the same number of points at equal arc-length fractions (the
    sources give them with different vertex counts), the centreline is their mean and the width the
    distance between matching points; points closer than ``MIN_POINT_SPACING`` are dropped.
    """
    left = _dedupe(np.asarray(left, float))
    right = _dedupe(np.asarray(right, float))
    num = max(len(left), len(right), 2)
    lb, rb = resample_polyline(left, num), resample_polyline(right, num)
    centre = 0.5 * (lb + rb)
    width = np.hypot(*(lb - rb).T)
    keep = _keep_mask(centre)
    return centre[keep], width[keep]


def _keep_mask(xy: np.ndarray) -> np.ndarray:
    """Drop each point closer than MIN_POINT_SPACING to the previous kept one (the last point is always kept)."""
    keep = np.ones(len(xy), bool)
    last = xy[0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - last)) < MIN_POINT_SPACING:
            keep[i] = False
        else:
            last = xy[i]
    if not keep[-1]:  # end on the true end point: it replaces the kept point just before it
        last_kept = np.flatnonzero(keep)[-1]
        keep[last_kept] = last_kept == 0
        keep[-1] = True
    return keep


def _dedupe(xy: np.ndarray) -> np.ndarray:
    return xy[_keep_mask(xy)] if len(xy) > 1 else xy


def history_window(recorded: Agents, step: int, history: int = HISTORY_STEPS) -> Agents:
    """The scene's agents at recording step ``step``: columns ``step - H + 1 .. step`` (H = min(history, step + 1)),
    keeping the agents observed at least once in that window."""
    lo = max(0, step - history + 1)
    cols = slice(lo, step + 1)
    window = Agents(
        recorded.ids, recorded.types, recorded.length, recorded.width, recorded.x[:, cols], recorded.y[:, cols],
        recorded.heading[:, cols], recorded.vx[:, cols], recorded.vy[:, cols], recorded.valid[:, cols],
    )
    return window.select(window.valid.any(axis=1))


def route_to_goal(road: RoadMap, start_lane: str, goal_lanes: Sequence[str]) -> tuple[str, ...] | None:
    """Shortest successor chain (fewest lanes) from ``start_lane`` or one of its same-direction neighbours to a
    goal lane, extended through further goal lanes that succeed it; None when no goal lane is reachable.

    Starting from the neighbours too covers goals in an adjacent lane: the route then begins on the
    neighbour and the lane change is part of the mission (``Route`` allows that).
    """
    goals = set(goal_lanes)
    block = road.roadblock([start_lane])
    # The ego's own lane first, so a goal reachable without a lane change is preferred at equal length.
    starts = [start_lane] + sorted(block - {start_lane})
    parent: dict[str, str | None] = {s: None for s in starts}
    queue = deque(starts)
    while queue:
        lane_id = queue.popleft()
        if lane_id in goals:
            chain = [lane_id]
            while parent[chain[-1]] is not None:
                chain.append(parent[chain[-1]])
            chain.reverse()
            while True:  # run on through goal lanes that follow (a goal region spanning a lane sequence)
                nxt = [s for s in road.lanes[chain[-1]].successors if s in goals and s not in chain]
                if not nxt:
                    return tuple(chain)
                chain.append(nxt[0])
        for succ in road.lanes[lane_id].successors:
            if succ in road.lanes and succ not in parent:
                parent[succ] = lane_id
                queue.append(succ)
    return None


def same_direction(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two centrelines (P, 2) run the same way: their start-to-end chords make an angle under 90 deg."""
    return float(np.dot(a[-1] - a[0], b[-1] - b[0])) > 0.0
