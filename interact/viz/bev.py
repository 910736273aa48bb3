"""Bird's-eye view of one planning cycle: map, agents, their predicted futures and the planner's plans.

Rendering goes through ``matplotlib.figure.Figure`` + ``FigureCanvasAgg`` only: no pyplot, so no
global figure registry, no GUI backend, and it is safe in worker processes and without a display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.patheffects import Normal, Stroke

from interact.core.dynamics import StateIndex, center_xy
from interact.core.geometry import box_corners
from interact.core.types import AgentType, Scene
from interact.planning.result import PlanResult

_MAP_FILL = "#ececec"
_ROUTE_FILL = "#d6e6f5"
_ROUTE_LINE = "#4a7fb5"
_EGO_FILL = "#ffd23f"
_AGENT_FILL = {
    AgentType.VEHICLE: "#9aa3ad",
    AgentType.PEDESTRIAN: "#e07a5f",
    AgentType.CYCLIST: "#81b29a",
    AgentType.STATIC: "#4a4a4a",
}
_PREDICTION_GREY = "#555555"
_WIDTH_IN = 13.0
_MIN_VIEW_M = 24.0  # shortest side of the view: a highway strip should still show some context
_PAD_M = 4.0


def render_plan(
    scene: Scene,
    result: PlanResult,
    path: str | Path | None = None,
    *,
    radius: float = 60.0,
    show_predictions: bool = True,
    title: str | None = None,
) -> Figure:
    """Draw one planning cycle and return the figure; write it as a PNG when ``path`` is given.

    Frame: the scene's world frame (axes in map metres, 1 m = 1 m), cropped to a window of
    ``radius`` [m] around the ego box centre and then tightened to what is in it (road, agents,
    plans), so a highway strip is not drawn as a mostly empty square.

    Shown: drivable area and lane polygons (light grey; route lanes light blue), dashed lane
    centrelines, crosswalks (hatched), the goal, agents as oriented boxes coloured by type with
    their id and a velocity arrow (length = 1 s of travel), the ego box (yellow). Per anchor k, in
    its own colour: the anchor (dashed), the refined plan (solid) and, when ``show_predictions``,
    each agent's predicted centre path under that anchor (thin, fading with time; drawn once in
    grey when all anchors share one prediction, as for ego-independent predictors). The selected
    plan is thick with dots every second, and the returned 8 s trajectory a thin black dotted line
    (the only plan there is when the planner fell back). Ego plans are drawn as box-centre paths so
    they compare directly with the agents' centre paths. The key lists each anchor's label and
    total score (selected marked with *), its progress and the multiplicative terms that zeroed it;
    ``title`` (default: the scene's name) heads the title, followed by time, ego speed and stage timings.
    """
    vehicle = scene.vehicle
    ego_c = scene.ego.center_xy(vehicle)
    lo, hi = _view_bounds(scene, result, ego_c, radius)
    extent = hi - lo
    map_h = float(np.clip(_WIDTH_IN * extent[1] / extent[0], 2.5, 10.0))
    num_anchors = len(result.refined)
    key_h = 0.4 + 0.19 * max(num_anchors, 6)

    fig = Figure(figsize=(_WIDTH_IN, map_h + key_h + 0.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax, key_ax = fig.subplots(2, 1, height_ratios=[map_h, key_h])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.tick_params(labelsize=8)

    colours = _anchor_colours(num_anchors)
    _draw_map(ax, scene, lo, hi)
    visible = _visible_agents(scene, lo, hi)
    if show_predictions and result.predictions is not None and num_anchors > 0:
        _draw_predictions(ax, result, visible, colours)
    _draw_agents(ax, scene, visible)
    _draw_plans(ax, scene, result, colours)
    ego_box = box_corners(ego_c, scene.ego.heading, vehicle.length, vehicle.width)
    ax.add_collection(PolyCollection([ego_box], facecolors=_EGO_FILL, edgecolors="black", linewidths=1.5, zorder=6))
    ax.text(ego_c[0], ego_box[:, 1].min() - 0.4, "ego", ha="center", va="top", fontsize=8, fontweight="bold", zorder=9)

    _draw_key(key_ax, result, colours)
    ax.set_title(_title(scene, result, title), fontsize=10, loc="left")
    if path is not None:
        fig.savefig(Path(path), format="png")
    return fig


def _view_bounds(scene: Scene, result: PlanResult, ego_c: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the content inside the ``radius`` window around the ego, padded."""
    win_lo, win_hi = ego_c - radius, ego_c + radius
    boxes = [np.stack([ego_c, ego_c])]
    for poly in scene.map.drivable_polygons + tuple(scene.map.crosswalks):
        b_lo, b_hi = np.maximum(poly.min(axis=0), win_lo), np.minimum(poly.max(axis=0), win_hi)
        if np.all(b_lo <= b_hi):
            boxes.append(np.stack([b_lo, b_hi]))
    plans = [result.trajectory.poses[:, :2]] + [states[..., :2].reshape(-1, 2) for states in (result.anchors,
                                                                                            result.refined)]
    for pts in plans + [scene.agents.current_xy()]:
        inside = pts[np.all((pts >= win_lo) & (pts <= win_hi), axis=1)]
        if len(inside):
            boxes.append(np.stack([inside.min(axis=0), inside.max(axis=0)]))
    stacked = np.concatenate(boxes)
    lo, hi = stacked.min(axis=0) - _PAD_M, stacked.max(axis=0) + _PAD_M
    grow = np.maximum(_MIN_VIEW_M - (hi - lo), 0.0) / 2
    return lo - grow, hi + grow


def _anchor_colours(k: int) -> list:
    """Distinct colours, the strong ones first; the greys are left out (they are the map's and agents')."""
    if k <= 9:
        tab = colormaps["tab10"].colors
        return [c for i, c in enumerate(tab) if i != 7][:k]
    tab = colormaps["tab20"].colors
    ordered = [tab[i] for i in range(0, 20, 2) if i != 14] + [tab[i] for i in range(1, 20, 2) if i != 15]
    return [ordered[i % len(ordered)] for i in range(k)]


def _in_view(polys: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> list[bool]:
    return [bool(np.all(p.min(axis=0) <= hi) and np.all(p.max(axis=0) >= lo)) for p in polys]


def _draw_map(ax, scene: Scene, lo: np.ndarray, hi: np.ndarray) -> None:
    road = scene.map
    route = set(scene.route.lane_ids)
    lanes = [lane for lane in road.lanes.values() if _in_view([lane.polygon], lo, hi)[0]]
    areas = [a for a, ok in zip(road.areas, _in_view(list(road.areas), lo, hi), strict=True) if ok]
    ax.add_collection(PolyCollection(areas, facecolors=_MAP_FILL, edgecolors="none", zorder=0))
    ax.add_collection(PolyCollection(
        [lane.polygon for lane in lanes], facecolors=[_ROUTE_FILL if lane.id in route else _MAP_FILL for lane in lanes],
        edgecolors="#b5b5b5", linewidths=0.6, zorder=1,
    ))
    ax.add_collection(LineCollection(
        [lane.centerline for lane in lanes], colors=[_ROUTE_LINE if lane.id in route else "#a0a0a0" for lane in lanes],
        linestyles=(0, (4, 4)), linewidths=0.8, zorder=2,
    ))
    crosswalks = [c for c, ok in zip(road.crosswalks, _in_view(list(road.crosswalks), lo, hi), strict=True) if ok]
    ax.add_collection(PolyCollection(crosswalks, facecolors="none", edgecolors="#777777", hatch="///",
                                     linewidths=0.6, zorder=2))
    goal = scene.route.goal_xy
    if goal is not None and np.all(goal >= lo) and np.all(goal <= hi):
        ax.plot(*goal, marker="*", markersize=14, color=_ROUTE_LINE, markeredgecolor="black", zorder=8)


def _visible_agents(scene: Scene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Indices of agents valid now whose centre is in view (predictions of others would only clutter)."""
    xy = scene.agents.current_xy()
    ok = scene.agents.valid[:, -1] & np.all((xy >= lo) & (xy <= hi), axis=1)
    return np.flatnonzero(ok)


def _draw_agents(ax, scene: Scene, idx: np.ndarray) -> None:
    a = scene.agents
    xy = a.current_xy()[idx]
    corners = box_corners(xy, a.heading[idx, -1], a.length[idx], a.width[idx])
    fills = [_AGENT_FILL[AgentType(t)] for t in a.types[idx]]
    ax.add_collection(PolyCollection(list(corners), facecolors=fills, edgecolors="black", linewidths=0.8, zorder=5))
    vel = np.stack([a.vx[idx, -1], a.vy[idx, -1]], axis=-1)
    moving = np.hypot(*vel.T) > 0.1 if len(idx) else np.zeros(0, bool)
    if moving.any():  # arrow = where the agent is in 1 s at its current velocity
        ax.quiver(*xy[moving].T, *vel[moving].T, angles="xy", scale_units="xy", scale=1.0, width=0.0015,
                  color="black", zorder=7)
    for i, centre in zip(idx, xy, strict=True):
        ax.text(*centre, a.ids[i], fontsize=5.5, ha="center", va="center", zorder=8, clip_on=True)


def _draw_predictions(ax, result: PlanResult, idx: np.ndarray, colours: list) -> None:
    pred = result.predictions
    xy, valid = pred.xy[:, idx], pred.valid[:, idx]  # (K, A', F+1, 2)
    shared = xy.shape[0] == 1 or bool(np.allclose(xy, xy[:1]) and np.all(valid == valid[:1]))
    anchors = [(0, _PREDICTION_GREY)] if shared else list(enumerate(colours))
    f = xy.shape[2] - 1
    fade = np.linspace(0.7, 0.05, f) if f > 0 else np.zeros(0)  # far future is less certain: fainter
    segments, rgba = [], []
    for k, colour in anchors:
        seg = np.stack([xy[k, :, :-1], xy[k, :, 1:]], axis=-2)  # (A', F, 2, 2)
        ok = valid[k, :, :-1] & valid[k, :, 1:]
        segments.append(seg[ok])
        c = np.tile(np.array(to_rgba(colour)), (*ok.shape, 1))
        c[..., 3] = fade
        rgba.append(c[ok])
    if segments:
        ax.add_collection(LineCollection(np.concatenate(segments), colors=np.concatenate(rgba), linewidths=1.2,
                                         zorder=3))
    # Dots every second make speed readable where a path runs along a lane centreline.
    step = max(int(round(1.0 / pred.dt)), 1)
    for k, colour in anchors:
        ticks = xy[k, :, step::step]
        alpha = np.interp(np.arange(step, f + 1, step), np.arange(1, f + 1), fade) if f > 0 else np.zeros(0)
        c = np.tile(np.array(to_rgba(colour)), (*ticks.shape[:2], 1))
        c[..., 3] = alpha
        ok = valid[k, :, step::step]
        ax.scatter(*ticks[ok].T, s=6, c=c[ok], linewidths=0, zorder=3)


def _draw_plans(ax, scene: Scene, result: PlanResult, colours: list) -> None:
    vehicle = scene.vehicle
    same = result.anchors.shape == result.refined.shape and np.allclose(result.anchors, result.refined)
    reach = np.hypot(*(result.refined[:, -1, :2] - result.refined[:, 0, :2]).T) if len(colours) else np.zeros(0)
    for k in np.argsort(-reach, kind="stable"):  # longest first, so plans sharing a path all stay visible
        colour = colours[k]
        if not same:  # anchors equal to their refined plans (PDM's proposals, or no CEM gain) would just overlap
            ax.plot(*center_xy(result.anchors[k], vehicle).T, color=colour, linestyle="--", linewidth=1.2, zorder=4)
        plan = center_xy(result.refined[k], vehicle)
        if k != result.selected:
            ax.plot(*plan.T, color=colour, linewidth=1.6, zorder=4)
        ax.plot(*plan[-1], "o", color=colour, markeredgecolor="black", markersize=5, zorder=5.7)
    traj = result.trajectory
    heading = traj.poses[:, 2]
    d = vehicle.rear_axle_to_center
    out = traj.poses[:, :2] + d * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    ax.plot(*out.T, color="black", linestyle=":", linewidth=1.2, zorder=4)
    if 0 <= result.selected < len(colours):
        colour, final = colours[result.selected], result.refined[result.selected]
        sel = center_xy(final, vehicle)
        halo = [Stroke(linewidth=5.5, foreground="black"), Normal()]
        ax.plot(*sel.T, color=colour, linewidth=3.5, path_effects=halo, zorder=5.5, solid_capstyle="round")
        ax.plot(*sel[::10].T, "o", color="white", markeredgecolor="black", markersize=4, zorder=5.6)
        # The footprint where the selected plan ends shows its reach and lateral intent.
        end = final[-1]
        corners = box_corners(center_xy(end, vehicle), end[StateIndex.HEADING], vehicle.length, vehicle.width)
        ax.add_collection(PolyCollection([corners], facecolors="none", edgecolors=colour, linewidths=1.5,
                                         linestyles="--", zorder=5))


def _anchor_label(result: PlanResult, k: int) -> str:
    labels = result.extras.get("anchor_labels")
    if labels is not None and k < len(labels):
        return str(labels[k])
    offsets, speeds = result.extras.get("lateral_offsets"), result.extras.get("target_speeds")
    if offsets is not None and speeds is not None and k < len(offsets):  # PDM-Closed's proposals
        return f"offset {offsets[k]:+.1f} m, target {speeds[k]:.1f} m/s"
    return f"anchor {k}"


def _draw_key(ax, result: PlanResult, colours: list) -> None:
    ax.axis("off")
    total = result.scores.get("total")
    zeroed = [t for t in ("no_collision", "drivable_area", "driving_direction") if t in result.scores]
    rows = []
    for k, colour in enumerate(colours):
        score = f"{total[k]:.3f}" if total is not None and k < len(total) else "  -  "
        why = [t for t in zeroed if result.scores[t][k] < 1.0]
        mark = "*" if k == result.selected else " "
        progress = result.scores.get("progress_m")
        reach = f"  progress {progress[k]:5.1f} m" if progress is not None and k < len(progress) else ""
        flags = f"  [{', '.join(why)} < 1]" if why else ""
        text = f"{mark} #{k:<2d} total {score}{reach}  {_anchor_label(result, k)}{flags}"
        rows.append(Line2D([], [], color=colour, linewidth=3.5 if k == result.selected else 1.6))
        rows[-1].set_label(text)
    if rows:
        table = ax.legend(handles=rows, loc="upper left", fontsize=8, frameon=False,
                          prop={"family": "monospace", "size": 8}, title="anchors (* = selected)",
                          title_fontsize=9, alignment="left")
        ax.add_artist(table)
    styles = [
        Line2D([], [], color="black", linestyle="--", linewidth=1.2, label="anchor"),
        Line2D([], [], color="black", linewidth=1.6, label="refined plan"),
        Line2D([], [], color="black", linewidth=3.5, marker="o", markerfacecolor="white", label="selected (dot = 1 s)"),
        Line2D([], [], color="black", linestyle=":", linewidth=1.2, label="output trajectory"),
        Line2D([], [], color=_PREDICTION_GREY, linewidth=1.2, marker=".", label="predicted agent path (dot = 1 s)"),
        Line2D([], [], color="none", marker="o", markerfacecolor="white", markeredgecolor="black",
               label="plan end"),
        Patch(facecolor=_EGO_FILL, edgecolor="black", label="ego"),
        *[Patch(facecolor=c, edgecolor="black", label=t.name.lower()) for t, c in _AGENT_FILL.items()],
        Patch(facecolor=_ROUTE_FILL, edgecolor="#b5b5b5", label="route lanes"),
    ]
    ax.legend(handles=styles, loc="upper right", ncol=2, fontsize=8, frameon=False, title="key", title_fontsize=9)


def _title(scene: Scene, result: PlanResult, title: str | None) -> str:
    """``title`` (default: the scene's name) with time and ego speed, then the stage timings."""
    name = title if title is not None else scene.metadata.get("name", "scene")
    head = f"{name}   t = {scene.time_s:.1f} s   ego {scene.ego.speed:.1f} m/s"
    timings = "   ".join(f"{stage} {ms:.1f}" for stage, ms in result.timings_ms.items())
    lines = [head, f"timings [ms]: {timings}"]
    if result.fell_back:
        lines.append(f"FELL BACK to controlled braking: {result.error}")
    return "\n".join(lines)
