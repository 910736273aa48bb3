"""SUMO network -> planner ``RoadMap``.

``road_map_from_net`` reads a ``.net.xml`` with sumolib (internal lanes included) and keeps SUMO's
lane ids, so the simulator can map planner lanes back to SUMO (``traci.vehicle.moveToXY`` takes an
edge id: everything before the last ``_`` of the lane id).

SUMO facts relied on:

* Lane index 0 is the rightmost lane of its edge; index + 1 is its left neighbour.
* Internal (junction) edges have ids starting with ``:`` and function ``internal``; their lanes are the
  paths through a junction and become ``LaneKind.CONNECTOR`` lanes. A connection ``from -> to``
  with a ``via`` lane runs through that internal lane; the internal lane's own connection (``from``
  the internal edge) continues to the target lane or to a further internal lane (a left turn split at
  an internal junction). sumolib attaches both kinds to ``Lane.getOutgoing()``.
* Lane shapes are the centrelines in driving direction, written with 0.01 m precision; a lane starts
  where its predecessor ends.
* A lane's ``<neigh>`` (netconvert ``--opposites.guess``) is the adjacent lane of the opposite
  direction.
* Junction shapes (``<junction shape=...>``) cover the junction interior; at road ends (dead ends)
  they are degenerate two-point lines.
* Permissions: a lane with ``disallow="all"`` allows no class (a closed lane); sidewalks allow
  pedestrians only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import sumolib

from interact.core.roadmap import Lane, LaneKind, RoadMap

MIN_POINT_DISTANCE = 1e-3
"""Consecutive shape points closer than this [m] are one point (net files have 0.01 m precision)."""

MIN_AREA = 1e-2
"""Junction polygons with a smaller area [m^2] are degenerate (road ends) and not drivable areas."""

NON_DRIVING = frozenset({"pedestrian"})
"""Lanes allowing only these classes (sidewalks) are not part of the road map."""


def _clean(shape: list[tuple[float, float]]) -> np.ndarray:
    """Shape points (N, 2) [m] without repeated consecutive points."""
    pts = np.asarray(shape, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return pts
    keep = [0]
    for i in range(1, len(pts)):
        if np.hypot(*(pts[i] - pts[keep[-1]])) >= MIN_POINT_DISTANCE:
            keep.append(i)
    return pts[keep]


def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _kept(lane: sumolib.net.lane.Lane) -> bool:
    function = lane.getEdge().getFunction()
    if function not in ("", "normal", "internal"):  # crossings and walking areas are pedestrian space
        return False
    allowed = lane.getPermissions()
    return not (allowed and set(allowed) <= NON_DRIVING)


def _shares_class(a: sumolib.net.lane.Lane, b: sumolib.net.lane.Lane) -> bool:
    """SUMO lets a vehicle change only onto a lane that allows its class."""
    return bool(set(a.getPermissions()) & set(b.getPermissions()))


def road_map_from_net(net_path: str | Path, resolution: float = 0.2) -> RoadMap:
    """The ``RoadMap`` of a SUMO network (ids = SUMO lane ids, internal lanes as connectors).

    ``areas`` are the junction polygons; ``metadata`` records the source file, the junction id of
    each area (``area_junctions``) and the closed lanes (``closed_lanes``: in the map as drivable
    area, but without neighbours or connections). Lanes whose shape collapses to one point (a
    zero-length internal lane) are left out and their predecessors joined to their successors.
    """
    net_path = Path(net_path)
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    sumo_lanes = {
        lane.getID(): lane for edge in net.getEdges(withInternal=True) for lane in edge.getLanes() if _kept(lane)
    }
    shapes = {lane_id: _clean(lane.getShape()) for lane_id, lane in sumo_lanes.items()}
    degenerate = {lane_id for lane_id, pts in shapes.items() if len(pts) < 2}

    direct: dict[str, list[str]] = {}
    for lane_id, lane in sumo_lanes.items():
        targets = []
        for conn in lane.getOutgoing():
            target = conn.getViaLaneID() or conn.getToLane().getID()
            if target in sumo_lanes and target not in targets:
                targets.append(target)
        direct[lane_id] = targets

    def successors_of(lane_id: str, seen: frozenset[str] = frozenset()) -> list[str]:
        out: list[str] = []
        for target in direct[lane_id]:
            if target in degenerate and target not in seen:
                chained = successors_of(target, seen | {lane_id})
            else:
                chained = [target]
            out.extend(t for t in chained if t not in out and t not in degenerate)
        return out

    kept = [lane_id for lane_id in sumo_lanes if lane_id not in degenerate]
    kept_ids = set(kept)
    successors = {lane_id: successors_of(lane_id) for lane_id in kept}
    predecessors: dict[str, list[str]] = {lane_id: [] for lane_id in kept}
    for lane_id in kept:
        for target in successors[lane_id]:
            predecessors[target].append(lane_id)

    def neighbour(lane: sumolib.net.lane.Lane, offset: int) -> str | None:
        index = lane.getIndex() + offset
        lanes = lane.getEdge().getLanes()
        if not 0 <= index < len(lanes):
            return None
        other = lanes[index]
        ok = other.getID() in kept_ids and _shares_class(lane, other)
        return other.getID() if ok else None

    lanes: dict[str, Lane] = {}
    for lane_id in kept:
        lane = sumo_lanes[lane_id]
        pts = shapes[lane_id]
        lanes[lane_id] = Lane(
            id=lane_id,
            centerline=pts,
            width=np.full(len(pts), float(lane.getWidth())),
            speed_limit=float(lane.getSpeed()),
            kind=LaneKind.CONNECTOR if lane.getEdge().getFunction() == "internal" else LaneKind.DRIVING,
            left=neighbour(lane, +1),
            right=neighbour(lane, -1),
            opposite=_opposite(lane, kept_ids),
            successors=tuple(successors[lane_id]),
            predecessors=tuple(predecessors[lane_id]),
        )

    areas, area_junctions = [], []
    for node in net.getNodes():
        poly = _clean(node.getShape())
        if len(poly) > 1 and np.hypot(*(poly[0] - poly[-1])) < MIN_POINT_DISTANCE:
            poly = poly[:-1]  # an explicitly closed ring; RoadMap accepts open rings
        if len(poly) >= 3 and _polygon_area(poly) >= MIN_AREA:
            areas.append(poly)
            area_junctions.append(node.getID())

    closed = [lane_id for lane_id in kept if not sumo_lanes[lane_id].getPermissions()]
    metadata = {"source": "sumo", "net_file": net_path.name, "area_junctions": area_junctions, "closed_lanes": closed}
    return RoadMap(lanes, areas=tuple(areas), resolution=resolution, metadata=metadata)


def _opposite(lane: sumolib.net.lane.Lane, kept: set[str]) -> str | None:
    """SUMO's ``<neigh>`` lane, else for the leftmost lane of a normal edge the leftmost lane of the
    edge running between the same nodes the other way."""
    neigh = lane.getNeigh()
    if neigh is not None:
        return neigh if neigh in kept else None
    edge = lane.getEdge()
    if edge.getFunction() == "internal" or lane.getIndex() != len(edge.getLanes()) - 1:
        return None
    for other in edge.getToNode().getOutgoing():
        if other.getToNode() is edge.getFromNode() and other.getFunction() != "internal":
            candidate = other.getLanes()[-1].getID()
            return candidate if candidate in kept else None
    return None
