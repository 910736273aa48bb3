"""Lane paths for the planners: the current lane, the centreline ahead, parallel offsets, pose sampling.

These follow PDM-Closed (tuplan_garage ``abstract_pdm_planner.py``, ``utils/graph_search/dijkstra.py``,
``utils/pdm_geometry_utils.py``, ``utils/pdm_path.py``; REFERENCE §2.1):

* the *on-route* lanes are the route lanes and their same-direction neighbours (PDM's route roadblocks,
  ``RoadMap.roadblock``);
* the *current lane* is the on-route lane whose polygon contains the rear axle with the smallest heading
  error at the rear axle's projection, else the nearest lane by position and heading;
* the *centreline* is a Dijkstra search over successor edges only (no lane changes; edge cost = lane
  length) restricted to on-route lanes, towards the roadblock of the last route lane; if that is not
  reachable within the requested length, the farthest-reaching expanded chain is used;
* offsets shift each vertex along its normal (heading + pi/2, left positive) with the heading unchanged;
* poses along a path interpolate x, y and the unwrapped vertex heading linearly in arc length.

All positions are rear-axle / centreline points in the scene's world frame [m]; arc lengths [m];
headings [rad].
"""

from __future__ import annotations

import heapq

import numpy as np

from interact.core.geometry import points_in_polygon, polyline_heading, project_to_polyline, wrap_angle
from interact.core.roadmap import LaneKind
from interact.core.types import Scene


def on_route_lanes(scene: Scene) -> set[str]:
    """Route lanes and their same-direction neighbours (PDM's lanes of the route roadblocks)."""
    return scene.map.roadblock(scene.route.lane_ids)


def current_lane(scene: Scene) -> str:
    """The lane the ego drives in (PDM's starting lane).

    Among on-route driving lanes whose polygon contains the rear axle, the one with minimal
    ``|wrap(psi_ego - psi_lane(s*))|`` where ``s*`` is the rear axle's projection on the lane's
    centreline (pedestrian crossings excluded). If none contains it, the nearest on-route lane by
    distance to its polygon, then heading error (``RoadMap.nearest_lane``; PDM takes the on-route lane
    closest to the ego footprint).
    """
    road, ego = scene.map, scene.ego
    xy = np.array([ego.x, ego.y])
    route = on_route_lanes(scene)
    best, best_err = None, np.inf
    for lane_id in (i for i in road.lanes if i in route):
        lane = road.lanes[lane_id]
        if lane.kind == LaneKind.CROSSING or not points_in_polygon(xy, lane.polygon):
            continue
        s, _ = project_to_polyline(xy[None], lane.centerline, lane.arclength)
        lane_heading = np.interp(np.clip(s[0], 0.0, lane.length), lane.arclength, np.unwrap(lane.heading))
        err = abs(float(wrap_angle(ego.heading - lane_heading)))
        if err < best_err:
            best, best_err = lane_id, err
    if best is not None:
        return best
    driving = [i for i, lane in road.lanes.items() if lane.kind != LaneKind.CROSSING]
    return road.nearest_lane(xy, ego.heading, candidates=[i for i in driving if i in route] or driving)[0]


def lane_chain(scene: Scene, start_lane: str, length: float) -> list[str]:
    """Lane ids from ``start_lane`` along successors covering at least ``length`` [m] where possible.

    Dijkstra over outgoing edges with cost = accumulated lane length, restricted to on-route lanes
    (all lanes when the start lane itself is off-route). The search stops at the first popped chain
    that reaches the roadblock of the last route lane or covers ``length``; if neither happens the
    chain covering the most distance is returned (PDM: the deepest expanded path).
    """
    road = scene.map
    route = on_route_lanes(scene)
    allowed = route if start_lane in route else set(road.lanes)
    target = road.roadblock(scene.route.lane_ids[-1:]) & allowed
    parent: dict[str, str | None] = {start_lane: None}
    heap = [(road.lanes[start_lane].length, start_lane)]
    done: set[str] = set()
    best_id, best_cost = start_lane, -np.inf
    while heap:
        cost, lane_id = heapq.heappop(heap)
        if lane_id in done:
            continue
        done.add(lane_id)
        if cost > best_cost:
            best_id, best_cost = lane_id, cost
        if cost >= length or lane_id in target:
            best_id = lane_id
            break
        for nxt in road.lanes[lane_id].successors:
            if nxt in allowed and nxt not in done and nxt not in parent:
                parent[nxt] = lane_id
                heapq.heappush(heap, (cost + road.lanes[nxt].length, nxt))
    chain = [best_id]
    while parent[chain[-1]] is not None:
        chain.append(parent[chain[-1]])
    return chain[::-1]


def centerline_path(scene: Scene, start_lane: str, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Centreline ``xy`` (P, 2) [m] and its arc length ``s`` (P,) [m] of ``lane_chain(...)``.

    The path starts at the beginning of ``start_lane`` and consists of whole lanes.
    """
    return scene.map.chain_polyline(lane_chain(scene, start_lane, length))


def offset_path(xy: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Parallel path (PDM ``parallel_discrete_path``): vertices (P', 2) [m] moved by ``offset`` [m] along
    ``(-sin psi, cos psi)`` (left positive) and their headings (P',) [rad], unwrapped and unchanged from the
    input path's vertex headings ``psi`` (``path_headings``). Vertices that collapse onto their predecessor
    (inner side of a tight bend) are dropped so that arc length keeps increasing."""
    heading = path_headings(xy)
    out = xy + offset * np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    keep = np.concatenate([[True], np.hypot(*np.diff(out, axis=0).T) > 1e-6])
    return out[keep], heading[keep]


def path_headings(xy: np.ndarray) -> np.ndarray:
    """Unwrapped per-vertex headings (P,) [rad] of a path (central differences)."""
    return np.unwrap(polyline_heading(xy))


def sample_path(xy: np.ndarray, s: np.ndarray, s_query: np.ndarray, heading: np.ndarray | None = None) -> np.ndarray:
    """Poses (..., 3) x, y [m], heading [rad] at arc lengths ``s_query`` (...) along a path.

    Linear interpolation of x, y and the unwrapped vertex heading in arc length (PDM ``PDMPath``);
    queries are clamped to ``[0, s[-1]]``. ``heading`` (P,) may pass precomputed ``path_headings(xy)``.
    """
    heading = path_headings(xy) if heading is None else heading
    q = np.clip(np.asarray(s_query, dtype=float), 0.0, s[-1])
    out = np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1]), np.interp(q, s, heading)], axis=-1)
    out[..., 2] = wrap_angle(out[..., 2])
    return out
