"""Road map: lanes with their graph, the drivable area, and rasters for fast batched queries.

The map is the scene's world frame. A lane's polygon is the ribbon of half-width ``width/2``
around its centreline. The drivable area is the union of all lane polygons and the extra
``areas`` polygons (junction interiors, shoulders, parking). Planning code queries the map
through rasters built once per map (and cached on the instance):

* ``lane_slots`` (H, W, 4) int16: indices of up to four lanes whose polygon contains the cell
  centre (-1 = empty slot) - point-in-lane-polygon in O(1) for PDM's area flags;
* ``drivable`` (H, W) bool and ``sdf`` (H, W) float32, the signed distance [m] to the drivable
  area boundary (positive outside, negative inside) - the continuous off-road term;
* ``speed_limit`` (H, W) float32, the highest limit of the lanes in the cell (nuPlan takes the
  maximum of the adjacent limits on connectors), NaN off-lane.

Cell membership is decided at cell centres with the lane locally linearised around densely
sampled centreline points, so it is exact up to the curvature error at the raster resolution
(default 0.2 m, well inside nuPlan's 0.3 m drivable-area tolerance). A lane end that joins a
successor / predecessor reaches one cell further: on a bend the two lanes' end cuts are normal to
different chords and would otherwise leave a thin wedge of non-drivable cells between them.
"""

from __future__ import annotations

import enum
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from scipy import ndimage

from interact.core.geometry import (
    interpolate_polyline,
    polyline_arclength,
    polyline_heading,
    project_to_polyline,
    wrap_angle,
)

MAX_LANES_PER_CELL = 4
MAX_RASTER_CELLS = 4_000_000
"""Cell budget of one map raster: a map (or its ``raster_window``) larger than this at its resolution gets coarser
cells. It bounds the build to ~1 s and ~0.4 GB on the 2-core reference machine (docs/scene-format.md, "Resource
bounds"); 4 M cells at 0.2 m are a 400 m x 400 m window, 200 m (about 7 s at highway speed) around the ego."""

MAX_RASTER_SIDE = 20_000
"""Cells along the raster's longer side: a long thin map within the cell budget would still be sampled along its
whole length at a fine step (the lane rasteriser's cost follows length / resolution)."""

TASK_RADIUS = 200.0
"""[m] the raster window of a map larger than the cell budget covers at least this far around the ego (and the
route, ``task_window``): beyond both horizons of one planning cycle (INTERACT 4 s, PDM-Closed's proposals 4 s)
at up to 50 m/s."""

_CHUNK = 1_000_000
"""Elements per batch of the rasterisers' temporaries (area rows x polygon edges, lane samples x lateral offsets):
bounds their memory to tens of MB whatever a polygon's or a lane's size."""


class LaneKind(enum.IntEnum):
    """What a lane is: a normal driving lane, a connector through a junction, or a crossing."""

    DRIVING = 0
    CONNECTOR = 1
    CROSSING = 2


@dataclass(frozen=True)
class Lane:
    """One lane. ``centerline`` (P, 2) [m] in driving direction, ``width`` (P,) [m].

    ``left`` / ``right`` are same-direction neighbours a lane change can reach; ``opposite`` is the
    adjacent lane of the opposite direction (to the left in right-hand traffic).
    """

    id: str
    centerline: np.ndarray
    width: np.ndarray
    speed_limit: float
    """[m/s]."""
    kind: LaneKind = LaneKind.DRIVING
    left: str | None = None
    right: str | None = None
    opposite: str | None = None
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()

    @cached_property
    def arclength(self) -> np.ndarray:
        """Cumulative arc length (P,) [m]."""
        return polyline_arclength(self.centerline)

    @cached_property
    def heading(self) -> np.ndarray:
        """Per-point heading (P,) [rad]."""
        return polyline_heading(self.centerline)

    @property
    def length(self) -> float:
        return float(self.arclength[-1])

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary polylines (P, 2) from the vertex normals."""
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=-1)
        half = 0.5 * self.width[:, None]
        return self.centerline + half * normal, self.centerline - half * normal

    @cached_property
    def polygon(self) -> np.ndarray:
        """Lane polygon ring (2P, 2): left boundary forward, right boundary backward."""
        left, right = self.boundaries()
        return np.concatenate([left, right[::-1]], axis=0)


@dataclass(frozen=True)
class Grid:
    """Axis-aligned raster: cell (i, j) has its centre at ``(x0 + (j + .5) res, y0 + (i + .5) res)``."""

    x0: float
    y0: float
    resolution: float
    shape: tuple[int, int]

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column (clipped) and an in-bounds mask for points (..., 2)."""
        col = np.floor((xy[..., 0] - self.x0) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.y0) / self.resolution).astype(np.int64)
        inside = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        return np.clip(row, 0, self.shape[0] - 1), np.clip(col, 0, self.shape[1] - 1), inside

    def centers(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return np.stack(
            [self.x0 + (cols + 0.5) * self.resolution, self.y0 + (rows + 0.5) * self.resolution], axis=-1
        )


@dataclass(frozen=True)
class MapRaster:
    """Rasterised map layers (see the module docstring)."""

    grid: Grid
    lane_slots: np.ndarray
    drivable: np.ndarray
    sdf: np.ndarray
    speed_limit: np.ndarray


@dataclass(frozen=True)
class RoadMap:
    """Lanes keyed by id (insertion order is the lane index), extra drivable ``areas`` (polygons
    (V, 2)), and ``crosswalks`` (polygons) where the source has them."""

    lanes: Mapping[str, Lane]
    areas: tuple[np.ndarray, ...] = ()
    crosswalks: tuple[np.ndarray, ...] = ()
    resolution: float = 0.2
    """Raster cell size [m] for lane membership, drivable area and its signed distance."""
    metadata: dict = field(default_factory=dict)
    raster_window: tuple[float, float, float, float] | None = None
    """(x_min, y_min, x_max, y_max) [m]: the region the rasters cover, None for the whole map. Queries outside it
    read as off the drivable area. Set by ``task_window`` for maps larger than the cell budget; not stored in a
    scene file (a loader derives it again)."""

    # ------------------------------------------------------------------ graph
    @cached_property
    def lane_ids(self) -> tuple[str, ...]:
        return tuple(self.lanes)

    @cached_property
    def lane_index(self) -> dict[str, int]:
        return {lane_id: i for i, lane_id in enumerate(self.lanes)}

    @property
    def drivable_polygons(self) -> tuple[np.ndarray, ...]:
        """All polygons whose union is the drivable area: lane polygons then extra areas."""
        return tuple(lane.polygon for lane in self.lanes.values()) + tuple(self.areas)

    def roadblock(self, lane_ids: Iterable[str]) -> set[str]:
        """The lanes reachable from ``lane_ids`` through same-direction neighbours (PDM's
        "on-route" roadblock lanes)."""
        out: set[str] = set()
        stack = [i for i in lane_ids if i in self.lanes]
        while stack:
            lane_id = stack.pop()
            if lane_id in out:
                continue
            out.add(lane_id)
            lane = self.lanes[lane_id]
            stack.extend(n for n in (lane.left, lane.right) if n is not None and n in self.lanes)
        return out

    def follow(self, lane_id: str, distance: float, prefer: Iterable[str] = ()) -> list[str]:
        """Lane ids from ``lane_id`` forward along successors until ``distance`` [m] is covered.

        At a fork the successor in ``prefer`` (e.g. the route) wins, else the straightest one.
        """
        prefer = set(prefer)
        chain = [lane_id]
        covered = self.lanes[lane_id].length
        while covered < distance:
            lane = self.lanes[chain[-1]]
            options = [s for s in lane.successors if s in self.lanes and s not in chain]
            if not options:
                break
            preferred = [s for s in options if s in prefer]
            if preferred:
                nxt = preferred[0]
            else:
                end_heading = lane.heading[-1]
                nxt = min(options, key=lambda s: abs(float(wrap_angle(self.lanes[s].heading[0] - end_heading))))
            chain.append(nxt)
            covered += self.lanes[nxt].length
        return chain

    def chain_polyline(self, lane_ids: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
        """Concatenated centreline (P, 2) and its arc length (P,) of consecutive lanes."""
        parts: list[np.ndarray] = []
        for lane_id in lane_ids:
            pts = self.lanes[lane_id].centerline
            if parts and np.hypot(*(parts[-1][-1] - pts[0])) < 1e-3:
                pts = pts[1:]
            parts.append(pts)
        xy = np.concatenate(parts, axis=0)
        keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-6])
        xy = xy[keep]
        return xy, polyline_arclength(xy)

    def nearest_lane(
        self, xy: np.ndarray, heading: float | None = None, candidates: Iterable[str] | None = None
    ) -> tuple[str, float]:
        """Lane closest to a point (2,) [m], preferring lanes that contain it and match ``heading`` [rad].

        Returns ``(lane_id, distance)`` where distance [m] is to the lane polygon (0 inside). Raises
        ``KeyError`` when no lane (of ``candidates``) is in the map.
        """
        xy = np.asarray(xy, dtype=float)
        ids = list(self.lanes) if candidates is None else [c for c in candidates if c in self.lanes]
        best, best_key, best_dist = None, None, np.inf
        for lane_id in ids:
            lane = self.lanes[lane_id]
            s, lat = project_to_polyline(xy[None], lane.centerline, lane.arclength)
            s, lat = float(s[0]), float(lat[0])
            s_clamped = min(max(s, 0.0), lane.length)
            half_w = 0.5 * float(np.interp(s_clamped, lane.arclength, lane.width))
            pos, _ = interpolate_polyline(lane.centerline, lane.arclength, np.array([s_clamped]))
            dist = max(float(np.hypot(*(pos[0] - xy))) - half_w, 0.0) if s != s_clamped else max(abs(lat) - half_w, 0.0)
            err = 0.0
            if heading is not None:
                lane_heading = float(np.interp(s_clamped, lane.arclength, np.unwrap(lane.heading)))
                err = abs(float(wrap_angle(heading - lane_heading)))
            key = (round(dist, 1), err if heading is not None else abs(lat), abs(lat))
            if best_key is None or key < best_key:
                best, best_key, best_dist = lane_id, key, dist
        if best is None:
            raise KeyError("the map has no lanes")
        return best, best_dist

    # ------------------------------------------------------------------ rasters
    @cached_property
    def raster(self) -> MapRaster:
        """Lane-membership, drivable-area, signed-distance and speed-limit rasters (built once)."""
        return _build_raster(self)

    def lanes_at(self, xy: np.ndarray) -> np.ndarray:
        """Indices (..., 4) of the lanes whose polygon contains each point (-1 = none)."""
        r = self.raster
        row, col, inside = r.grid.cell_of(xy)
        slots = r.lane_slots[row, col]
        return np.where(inside[..., None], slots, -1)

    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie in the drivable area."""
        r = self.raster
        row, col, inside = r.grid.cell_of(xy)
        return r.drivable[row, col] & inside

    def signed_distance(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear signed distance [m] to the drivable-area boundary (positive outside)."""
        r = self.raster
        g = r.grid
        fx = (xy[..., 0] - g.x0) / g.resolution - 0.5
        fy = (xy[..., 1] - g.y0) / g.resolution - 0.5
        cx = np.clip(fx, 0.0, g.shape[1] - 1.0)
        cy = np.clip(fy, 0.0, g.shape[0] - 1.0)
        j0 = np.minimum(np.floor(cx).astype(np.int64), g.shape[1] - 2)
        i0 = np.minimum(np.floor(cy).astype(np.int64), g.shape[0] - 2)
        wx, wy = cx - j0, cy - i0
        s = r.sdf
        val = (
            s[i0, j0] * (1 - wx) * (1 - wy)
            + s[i0, j0 + 1] * wx * (1 - wy)
            + s[i0 + 1, j0] * (1 - wx) * wy
            + s[i0 + 1, j0 + 1] * wx * wy
        )
        # Beyond the raster (which has a margin of non-drivable cells) add the distance outside.
        outside = np.hypot(fx - cx, fy - cy) * g.resolution
        return val + outside

    def speed_limit_at(self, xy: np.ndarray, default: float) -> np.ndarray:
        """Speed limit [m/s] at points (...): highest limit of the lanes there, else ``default``."""
        r = self.raster
        row, col, inside = r.grid.cell_of(xy)
        v = r.speed_limit[row, col]
        return np.where(inside & np.isfinite(v), v, default)


def map_bounds(road: RoadMap) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners (2,) [m] of the drivable polygons' bounding box (no allocation beyond the
    polygons themselves)."""
    polys = road.drivable_polygons
    if not polys:
        raise ValueError("the map has no lanes or areas")
    lo = np.min([p.min(axis=0) for p in polys], axis=0)
    hi = np.max([p.max(axis=0) for p in polys], axis=0)
    return lo, hi


def task_window(road: RoadMap, points: np.ndarray, radius: float = TASK_RADIUS) -> RoadMap:
    """``road`` with its rasters limited to the bounding box of ``points`` (N, 2) [m] (the ego, its route's
    centrelines, a recorded ego track) grown by ``radius`` [m], when the whole map exceeds ``MAX_RASTER_CELLS`` at
    its resolution; otherwise ``road`` itself (a map that fits keeps its whole-map raster). The raster's cost then
    follows the task, not the map: a window larger than the budget is coarsened like a large map."""
    if not (np.isfinite(road.resolution) and road.resolution > 0):  # invalid: validation names it
        return road
    lo, hi = map_bounds(road)
    extent = hi - lo + 10.0  # _build_raster's margin
    cells = extent / road.resolution
    if cells[0] * cells[1] <= MAX_RASTER_CELLS and cells.max() <= MAX_RASTER_SIDE:
        return road
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return road
    w_lo = np.maximum(pts.min(axis=0) - radius, lo)
    w_hi = np.minimum(pts.max(axis=0) + radius, hi)
    if (w_hi <= w_lo).any():  # the task lies off the map: any window of it is empty, keep the (coarse) whole map
        return road
    return replace(road, raster_window=(float(w_lo[0]), float(w_lo[1]), float(w_hi[0]), float(w_hi[1])))


def _build_raster(road: RoadMap) -> MapRaster:
    margin = 5.0
    lo, hi = map_bounds(road)
    if road.raster_window is not None:
        w = np.asarray(road.raster_window, dtype=float)
        lo, hi = np.maximum(lo, w[:2]), np.minimum(hi, w[2:])
        hi = np.maximum(hi, lo)  # an empty window: a raster of the margin only
    lo, hi = lo - margin, hi + margin
    res = road.resolution
    extent = hi - lo
    if extent[0] * extent[1] / res**2 > MAX_RASTER_CELLS or extent.max() / res > MAX_RASTER_SIDE:
        res = max(float(np.sqrt(extent[0] * extent[1] / MAX_RASTER_CELLS)), float(extent.max()) / MAX_RASTER_SIDE)
        warnings.warn(
            f"map extent {extent[0]:.0f} x {extent[1]:.0f} m exceeds {MAX_RASTER_CELLS} cells at "
            f"{road.resolution} m: rasters use {res:.2f} m cells (crop the map around the ego to keep "
            f"{road.resolution} m)",
            stacklevel=3,
        )
    # At least 2 x 2 cells: the bilinear signed distance reads a cell and its neighbour.
    shape = (max(2, int(np.ceil(extent[1] / res))), max(2, int(np.ceil(extent[0] / res))))
    grid = Grid(float(lo[0]), float(lo[1]), res, shape)

    slots = np.full(shape + (MAX_LANES_PER_CELL,), -1, dtype=np.int16)
    speed = np.full(shape, np.nan, dtype=np.float32)
    for index, lane in enumerate(road.lanes.values()):
        rows, cols = _lane_cells(lane, grid)
        if rows.size == 0:
            continue
        cell_slots = slots[rows, cols]
        free = np.argmax(cell_slots == -1, axis=1)
        has_free = cell_slots[np.arange(len(rows)), free] == -1
        slots[rows[has_free], cols[has_free], free[has_free]] = index
        speed[rows, cols] = np.fmax(speed[rows, cols], lane.speed_limit)
    drivable = slots[..., 0] >= 0
    for poly in road.areas:
        _fill_polygon(drivable, grid, poly)
    inside_dist = ndimage.distance_transform_edt(drivable) * res
    outside_dist = ndimage.distance_transform_edt(~drivable) * res
    sdf = np.where(drivable, -(inside_dist - 0.5 * res), outside_dist - 0.5 * res).astype(np.float32)
    return MapRaster(grid, slots, drivable, sdf, speed)


def _fill_polygon(mask: np.ndarray, grid: Grid, poly: np.ndarray) -> None:
    """Set the cells of ``mask`` (H, W) whose centre lies in ``poly`` (V, 2) (even-odd rule, as
    ``points_in_polygon``): per raster row the edge crossings at the row's centre line, sorted, bound the runs of
    inside cells, so the cost is O(rows x edges + cells) instead of O(cells x edges)."""
    res = grid.resolution
    r0 = max(0, int(np.floor((poly[:, 1].min() - grid.y0) / res - 0.5)))
    r1 = min(grid.shape[0] - 1, int(np.ceil((poly[:, 1].max() - grid.y0) / res - 0.5)))
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    band = max(1, _CHUNK // len(poly))
    for start in range(r0, r1 + 1, band):
        rows = np.arange(start, min(start + band, r1 + 1))
        py = (grid.y0 + (rows + 0.5) * res)[:, None]
        crosses = (y0 > py) != (y1 > py)  # (R, V)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = np.where(crosses, x0 + (py - y0) * (x1 - x0) / (y1 - y0), np.inf)
        x_at.sort(axis=1)
        # A centre x is inside where an odd number of crossings lies to its right, i.e. in [c1, c2), [c3, c4), ...
        cols = np.ceil((x_at - grid.x0) / res - 0.5)
        for i, row in enumerate(rows):
            c = cols[i][np.isfinite(cols[i])].astype(np.int64)
            for a, b in zip(c[0::2], c[1::2], strict=False):
                mask[row, max(a, 0) : min(b, grid.shape[1])] = True


def _clipped_spans(lane: Lane, lo: np.ndarray, hi: np.ndarray) -> list[tuple[float, float]]:
    """Arc-length intervals [m] of the lane's centreline segments inside the box ``lo``..``hi`` (2,) [m]
    (Liang-Barsky clipping per segment; touching intervals merged)."""
    c, s = lane.centerline, lane.arclength
    p0, d = c[:-1], np.diff(c, axis=0)
    t0, t1 = np.zeros(len(d)), np.ones(len(d))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(2):
            for bound, sign in ((lo[k], -1.0), (hi[k], 1.0)):
                q = sign * (bound - p0[:, k])  # inside where sign * d * t <= q
                den = sign * d[:, k]
                t = q / den
                parallel = den == 0
                t1 = np.where(~parallel & (den > 0), np.minimum(t1, t), t1)
                t0 = np.where(~parallel & (den < 0), np.maximum(t0, t), t0)
                t1 = np.where(parallel & (q < 0), -1.0, t1)  # parallel and outside: empty
    seg_len = np.diff(s)
    spans: list[tuple[float, float]] = []
    for i in np.flatnonzero(t0 <= t1):
        a, b = s[i] + t0[i] * seg_len[i], s[i] + t1[i] * seg_len[i]
        if spans and a <= spans[-1][1] + 1e-9:
            spans[-1] = (spans[-1][0], max(spans[-1][1], b))
        else:
            spans.append((a, b))
    return spans


def _vertex_fans(lane: Lane, max_half: float, step: float, spans: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths and headings of the fan samples at the interior vertices of ``lane``'s centreline that lie in one
    of the sampled ``spans`` (arrays of arc lengths): per vertex with heading change dh between its segments,
    ceil(|dh| max_half / step) headings strictly between the two (so the fan's outer edge, ``max_half`` from the
    vertex, is sampled every ``step``)."""
    c, arc = lane.centerline, lane.arclength
    if len(c) < 3:
        return np.zeros(0), np.zeros(0)
    d = np.diff(c, axis=0)
    seg = np.arctan2(d[:, 1], d[:, 0])
    turn = wrap_angle(seg[1:] - seg[:-1])
    out_s, out_h = [np.zeros(0)], [np.zeros(0)]
    for i, dh in enumerate(turn):
        vertex_s = float(arc[i + 1])
        if abs(dh) < 1e-6 or not any(span[0] <= vertex_s <= span[-1] for span in spans):
            continue
        n = int(np.ceil(abs(dh) * max_half / step))
        out_s.append(np.full(n, vertex_s))
        out_h.append(seg[i] + dh * np.arange(1, n + 1) / (n + 1))
    return np.concatenate(out_s), np.concatenate(out_h)


def _lane_cells(lane: Lane, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Unique raster cells whose centre lies in the lane polygon (joined ends one cell longer)."""
    res = grid.resolution
    start = -res if lane.predecessors else 0.0
    stop = lane.length + res if lane.successors else lane.length
    step = 0.5 * res
    reach = 0.5 * float(np.max(lane.width)) + 2.0 * res
    lo = np.array([grid.x0, grid.y0]) - reach
    hi = lo + 2.0 * reach + np.array([grid.shape[1], grid.shape[0]]) * res
    c = lane.centerline
    if (c.min(axis=0) >= lo).all() and (c.max(axis=0) <= hi).all():
        spans = [(start, stop)]
    else:
        # A lane that leaves the raster (a windowed or coarsened map) is sampled only where it crosses it, so the
        # samples follow the raster's size, not the lane's length.
        spans = [(start if a <= 0.0 else a, stop if b >= lane.length else b) for a, b in _clipped_spans(lane, lo, hi)]
        if not spans:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # interpolate_polyline extends the end segments straight, which covers the one-cell extensions.
    parts = []
    for a, b in spans:
        part = np.arange(a, b + step, step)
        part[-1] = min(part[-1], b)
        parts.append(part)
    s = np.concatenate(parts)
    centre, heading = interpolate_polyline(lane.centerline, lane.arclength, s)
    half_w = 0.5 * np.interp(s, lane.arclength, lane.width)
    max_half = float(half_w.max()) + res
    # The samples take their segment's heading, so at an interior vertex where the centreline turns, the normals
    # jump and leave a wedge uncovered on the outer side (1.4 m of arc at 1.75 m for a 45 deg kink of a junction
    # connector). A fan of samples at the vertex, headings stepping between the two segments', fills it.
    fan_s, fan_h = _vertex_fans(lane, max_half, step, parts)
    if fan_s.size:
        s = np.concatenate([s, fan_s])
        centre = np.concatenate([centre, interpolate_polyline(lane.centerline, lane.arclength, fan_s)[0]])
        heading = np.concatenate([heading, fan_h])
        half_w = np.concatenate([half_w, 0.5 * np.interp(fan_s, lane.arclength, lane.width)])
    offsets = np.arange(-max_half, max_half + step, step)
    tangent = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    flat = []
    batch = max(1, _CHUNK // len(offsets))
    for i in range(0, len(s), batch):
        sl = slice(i, i + batch)
        samples = centre[sl, None, :] + offsets[None, :, None] * normal[sl, None, :]  # (S, O, 2)
        rows, cols, ok = grid.cell_of(samples)
        cell_centre = grid.centers(rows, cols)
        rel = cell_centre - centre[sl, None, :]
        along = s[sl, None] + np.einsum("sod,sd->so", rel, tangent[sl])
        lateral = np.einsum("sod,sd->so", rel, normal[sl])
        # Centre is in the lane if it projects inside the lane's span and within the local half-width,
        # judged from the sample whose tangent it was linearised around (only near-perpendicular ones).
        near = np.abs(np.einsum("sod,sd->so", rel, tangent[sl])) <= 0.75 * res
        inside = ok & near & (along >= start) & (along <= stop) & (np.abs(lateral) <= half_w[sl, None])
        flat.append(rows[inside] * grid.shape[1] + cols[inside])
    flat = np.unique(np.concatenate(flat))
    return flat // grid.shape[1], flat % grid.shape[1]
