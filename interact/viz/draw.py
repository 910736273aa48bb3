"""Drawing primitives shared by the single-cycle view (``bev.render_plan``) and the closed-loop video frames
(``video``): the map, agent boxes, the ego, paths and a scale bar, in the world frame (axes in map metres).

Every function adds artists to a matplotlib ``Axes`` and returns them, so a caller that redraws frames can
remove exactly what it added. Many objects of one kind go into one collection: Agg then renders them in one
call, which keeps a frame with 40 agents well inside the video budget.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from matplotlib import colormaps
from matplotlib.artist import Artist
from matplotlib.collections import LineCollection, PathCollection, PolyCollection
from matplotlib.font_manager import FontProperties
from matplotlib.patches import Patch
from matplotlib.path import Path
from matplotlib.textpath import TextPath
from matplotlib.transforms import Affine2D

from interact.core.geometry import box_corners
from interact.core.roadmap import RoadMap
from interact.core.types import AgentType, VehicleParams

MAP_FILL = "#ececec"
ROUTE_FILL = "#d6e6f5"
ROUTE_LINE = "#4a7fb5"
EGO_FILL = "#ffd23f"
AGENT_FILL = {
    AgentType.VEHICLE: "#9aa3ad",
    AgentType.PEDESTRIAN: "#e07a5f",
    AgentType.CYCLIST: "#81b29a",
    AgentType.STATIC: "#4a4a4a",
}
NOSE_FILL = "#3b3f45"
"""The front quarter of every box is drawn dark, so heading reads without an arrow (a stopped car too)."""
PREDICTION_GREY = "#555555"
ID_FONT_PT = 5.5
PLAN_COLOUR = "#d62728"
"""The executed plan in videos (one plan per frame, so no per-anchor colours)."""


def anchor_colours(k: int) -> list:
    """Distinct colours, the strong ones first; the greys are left out (they are the map's and agents')."""
    if k <= 9:
        tab = colormaps["tab10"].colors
        return [c for i, c in enumerate(tab) if i != 7][:k]
    tab = colormaps["tab20"].colors
    ordered = [tab[i] for i in range(0, 20, 2) if i != 14] + [tab[i] for i in range(1, 20, 2) if i != 15]
    return [ordered[i % len(ordered)] for i in range(k)]


def in_view(polys: list[np.ndarray] | tuple[np.ndarray, ...], lo: np.ndarray, hi: np.ndarray) -> list[bool]:
    """Per polygon (V, 2): whether its bounding box meets the view [lo, hi] (2,) [m]."""
    return [bool(np.all(p.min(axis=0) <= hi) and np.all(p.max(axis=0) >= lo)) for p in polys]


def draw_map(ax, road: RoadMap, route_ids: tuple[str, ...], goal_xy: np.ndarray | None, lo: np.ndarray,
             hi: np.ndarray) -> list[Artist]:
    """Drivable area, lane polygons (route lanes light blue), dashed centrelines, hatched crosswalks and the
    goal star, for what meets the view [lo, hi] (2,) [m]."""
    route = set(route_ids)
    lanes = [lane for lane in road.lanes.values() if in_view([lane.polygon], lo, hi)[0]]
    on_route = [lane.id in route for lane in lanes]
    areas = [a for a, ok in zip(road.areas, in_view(road.areas, lo, hi), strict=True) if ok]
    out: list[Artist] = [
        ax.add_collection(PolyCollection(areas, facecolors=MAP_FILL, edgecolors="none", zorder=0)),
        ax.add_collection(PolyCollection(
            [lane.polygon for lane in lanes], facecolors=[ROUTE_FILL if r else MAP_FILL for r in on_route],
            edgecolors="#b5b5b5", linewidths=0.6, zorder=1,
        )),
        ax.add_collection(LineCollection(
            [lane.centerline for lane in lanes], colors=[ROUTE_LINE if r else "#a0a0a0" for r in on_route],
            linestyles=(0, (4, 4)), linewidths=0.8, zorder=2,
        )),
    ]
    crosswalks = [c for c, ok in zip(road.crosswalks, in_view(road.crosswalks, lo, hi), strict=True) if ok]
    if crosswalks:
        out.append(ax.add_collection(PolyCollection(crosswalks, facecolors="none", edgecolors="#777777",
                                                    hatch="///", linewidths=0.6, zorder=2)))
    if goal_xy is not None and np.all(goal_xy >= lo) and np.all(goal_xy <= hi):
        out += ax.plot(*goal_xy, marker="*", markersize=14, color=ROUTE_LINE, markeredgecolor="black", zorder=8)
    return out


def box_with_nose(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Corners (A, 4, 2) of boxes centred at ``xy`` (A, 2) [m] and of their front quarters (A, 4, 2)."""
    ahead = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    nose_xy = xy + (0.375 * length)[:, None] * ahead
    return box_corners(xy, heading, length, width), box_corners(nose_xy, heading, 0.25 * length, width)


def draw_agents(ax, xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray,
                types: np.ndarray, ids: list[str], velocity: np.ndarray | None = None) -> list[Artist]:
    """Agents as boxes (centre ``xy`` (A, 2) [m], ``heading`` (A,) [rad], ``length`` / ``width`` (A,) [m]) coloured
    by ``types`` (A,) ``AgentType`` codes, with a dark front quarter (heading) and their id; ``velocity`` (A, 2)
    [m/s] adds an arrow from the front of the box to where the front is in 1 s."""
    if len(ids) == 0:
        return []
    boxes, noses = box_with_nose(xy, heading, length, width)
    ahead = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    fills = [AGENT_FILL[AgentType(int(t))] for t in types]
    out: list[Artist] = [
        ax.add_collection(PolyCollection(list(boxes), facecolors=fills, edgecolors="black", linewidths=0.8,
                                         zorder=5)),
        ax.add_collection(PolyCollection(list(noses), facecolors=NOSE_FILL, edgecolors="none", zorder=5.1)),
    ]
    if velocity is not None:
        moving = np.hypot(*velocity.T) > 0.1
        if moving.any():
            front = xy + (0.5 * length)[:, None] * ahead
            out.append(ax.quiver(*front[moving].T, *velocity[moving].T, angles="xy", scale_units="xy", scale=1.0,
                                 width=0.0015, color="black", zorder=7))
    # Ids sit on the rear half of the box, clear of the dark nose.
    labels = draw_labels(ax, xy - (0.15 * length)[:, None] * ahead, ids, ID_FONT_PT)
    labels.set_gid("agent-ids")
    return [*out, labels]


def draw_labels(ax, xy: np.ndarray, texts: list[str], size_pt: float) -> Artist:
    """Short ``texts`` centred at ``xy`` (N, 2) [m] as one collection of glyph outlines (cached per text): one Agg
    call for all of them, where N ``Text`` artists would each be laid out and rasterised on every draw (40 agent
    ids cost more than the rest of a frame)."""
    paths = [_label_path(t, size_pt) for t in texts]
    labels = PathCollection(paths, offsets=xy, offset_transform=ax.transData, facecolors="black",
                            edgecolors="none", zorder=8)
    labels.set_transform(Affine2D().scale(ax.figure.dpi / 72.0))  # glyph outlines are in points
    return ax.add_collection(labels, autolim=False)


@lru_cache(maxsize=4096)
def _label_path(text: str, size_pt: float) -> Path:
    """Outline of ``text`` at ``size_pt`` [pt] in the default sans-serif font, centred on (0, 0)."""
    path = TextPath((0.0, 0.0), text, size=size_pt, prop=FontProperties(family=["sans-serif"]))
    box = path.get_extents()
    return Path(path.vertices - (box.min + box.max) / 2, path.codes)


def draw_ego(ax, center_xy: np.ndarray, heading: float, vehicle: VehicleParams,
             label_xy: np.ndarray | None = None, label: bool = True) -> list[Artist]:
    """The ego's box (yellow, dark front quarter) at box centre ``center_xy`` (2,) [m], labelled "ego" at
    ``label_xy`` (2,) [m] (default: just below the box; a caller that knows where the agents are picks a free
    spot), or not at all without ``label`` (the videos' key names the yellow box)."""
    box, nose = box_with_nose(center_xy[None], np.array([heading]), np.array([vehicle.length]),
                              np.array([vehicle.width]))
    out = [
        ax.add_collection(PolyCollection(list(box), facecolors=EGO_FILL, edgecolors="black", linewidths=1.5,
                                         zorder=6)),
        ax.add_collection(PolyCollection(list(nose), facecolors=NOSE_FILL, edgecolors="none", zorder=6.1)),
    ]
    if label:
        at = label_xy if label_xy is not None else np.array([center_xy[0], box[0, :, 1].min() - 0.4])
        out.append(ax.text(*at, "ego", ha="center", va="top" if label_xy is None else "center", fontsize=8,
                           fontweight="bold", zorder=9,
                           bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.7, "pad": 0.5}))
    return out


def draw_scale_bar(ax, lo: np.ndarray, hi: np.ndarray) -> list[Artist]:
    """A bar of a round length (about a fifth of the view width) in the lower right corner of the view."""
    width = float(hi[0] - lo[0])
    target = width / 5
    magnitude = 10 ** np.floor(np.log10(target))
    length = float(max(m for m in (1, 2, 5, 10) if m * magnitude <= target) * magnitude)
    pad = 0.03 * np.array([width, hi[1] - lo[1]])
    x1, y = hi[0] - pad[0], lo[1] + pad[1]
    x0 = x1 - length
    tick = 0.012 * (hi[1] - lo[1])
    bar = LineCollection([[(x0, y), (x1, y)], [(x0, y - tick), (x0, y + tick)], [(x1, y - tick), (x1, y + tick)]],
                         colors="black", linewidths=2.0, zorder=10)
    label = f"{length:g} m"
    return [ax.add_collection(bar),
            ax.text((x0 + x1) / 2, y + 1.5 * tick, label, ha="center", va="bottom", fontsize=8, zorder=10,
                    bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.7, "pad": 1.0})]


def agent_key(present=None) -> list[Patch]:
    """Legend handles of the ego, of the agent types in ``present`` (``AgentType`` codes; None: all) and of the
    route lanes."""
    shown = set(AGENT_FILL) if present is None else {AgentType(int(t)) for t in present}
    return [Patch(facecolor=EGO_FILL, edgecolor="black", label="ego (dark = front)"),
            *[Patch(facecolor=c, edgecolor="black", label=t.name.lower()) for t, c in AGENT_FILL.items() if t in shown],
            Patch(facecolor=ROUTE_FILL, edgecolor="#b5b5b5", label="route lanes")]
