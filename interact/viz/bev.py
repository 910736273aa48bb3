"""Bird's-eye view of one planning cycle: map, agents, their predicted futures and the planner's plans.

Rendering goes through ``matplotlib.figure.Figure`` + ``FigureCanvasAgg`` only: no pyplot, so no
global figure registry, no GUI backend, and it is safe in worker processes and without a display.
The axes are placed by hand (no layout engine, no ticks: a scale bar gives the size), which halves the
cost of a frame and makes the image size a function of the view alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.patheffects import Normal, Stroke

from interact.core.dynamics import StateIndex, center_xy
from interact.core.geometry import box_corners
from interact.core.types import Scene
from interact.planning.result import PlanResult
from interact.viz.draw import (
    PREDICTION_GREY,
    agent_key,
    anchor_colours,
    draw_agents,
    draw_ego,
    draw_map,
    draw_scale_bar,
)

_WIDTH_IN = 13.0
_DPI = 100
_TITLE_IN = 0.62  # two title lines (three when the planner fell back: the third overlaps the map's top edge)
_MIN_VIEW_M = 24.0  # shortest side of the view: a highway strip should still show some context
_PAD_M = 4.0
_FADE_CHUNKS = 5
_LABELLED_PLANS = 8
_KEY_ROW_IN = 0.19  # key row pitch [in]  # up to this many plans get their score written at their end on the map


def render_plan(
    scene: Scene,
    result: PlanResult | None = None,
    path: str | Path | None = None,
    *,
    radius: float = 60.0,
    show_predictions: bool = True,
    show_samples: bool = True,
    title: str | None = None,
) -> Figure:
    """Draw one planning cycle (or, with ``result`` None, the scene alone) and return the figure; write it as a
    PNG when ``path`` is given.

    Frame: the scene's world frame (1 m = 1 m on both axes), cropped to a window of ``radius`` [m]
    around the ego box centre and then tightened to what is in it (road, agents, plans), so a highway
    strip is not drawn as a mostly empty square. The pixel size depends only on that view and the
    number of anchors (13 in at 100 dpi wide).

    Shown: drivable area and lane polygons (light grey; route lanes light blue), dashed lane
    centrelines, crosswalks (hatched), the goal, agents as oriented boxes coloured by type with a dark
    front quarter, their id and a velocity arrow (length = 1 s of travel), the ego box (yellow), a scale
    bar. Per anchor k, in its own colour: the anchor (dashed), when ``show_samples`` the final CEM
    iteration's samples (faint) and elites (stronger) from ``result.extras['cem_samples_xy']``, the
    refined plan (solid) with its total score at its end, and, when ``show_predictions``, each agent's
    predicted centre path under that anchor (thin, fading with time; drawn once in grey when all
    anchors share one prediction, as for ego-independent predictors). The selected plan is thick with
    dots every second and its end footprint, the returned 8 s trajectory a thin black dotted line (the
    only plan there is when the planner fell back). Ego plans are drawn as box-centre paths so they
    compare directly with the agents' centre paths. The key lists each anchor's label and total score
    (selected marked with *), its progress and the multiplicative terms that zeroed it; ``title``
    (default: the scene's name) heads the title, followed by time, ego speed and stage timings.
    """
    vehicle = scene.vehicle
    ego_c = scene.ego.center_xy(vehicle)
    lo, hi = _view_bounds(scene, result, ego_c, radius)
    extent = hi - lo
    map_h = float(np.clip(_WIDTH_IN * extent[1] / extent[0], 2.5, 10.0))
    num_anchors = len(result.refined) if result is not None else 0
    key_h = 0.45 + _KEY_ROW_IN * max(num_anchors, 7)
    height = _TITLE_IN + map_h + key_h

    fig = Figure(figsize=(_WIDTH_IN, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.01, key_h / height, 0.98, map_h / height))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xticks([])
    ax.set_yticks([])

    colours = anchor_colours(num_anchors)
    draw_map(ax, scene.map, scene.route.lane_ids, scene.route.goal_xy, lo, hi)
    visible = _visible_agents(scene, lo, hi)
    if result is not None and show_predictions and result.predictions is not None and num_anchors > 0:
        _draw_predictions(ax, result, visible, colours)
    if result is not None and show_samples:
        _draw_samples(ax, result, colours)
    a = scene.agents
    draw_agents(ax, a.current_xy()[visible], a.heading[visible, -1], a.length[visible], a.width[visible],
                a.types[visible], [a.ids[i] for i in visible],
                np.stack([a.vx[visible, -1], a.vy[visible, -1]], axis=-1))
    if result is not None:
        _draw_plans(ax, scene, result, colours)
    draw_ego(ax, ego_c, scene.ego.heading, vehicle)
    draw_scale_bar(ax, lo, hi)

    _draw_key(fig, result, colours, key_h / height, a.types[visible])
    ax.set_title(_title(scene, result, title), fontsize=10, loc="left")
    if path is not None:
        fig.savefig(Path(path), format="png")
    return fig


def _view_bounds(scene: Scene, result: PlanResult | None, ego_c: np.ndarray, radius: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of the content inside the ``radius`` window around the ego, padded."""
    win_lo, win_hi = ego_c - radius, ego_c + radius
    boxes = [np.stack([ego_c, ego_c])]
    for poly in scene.map.drivable_polygons + tuple(scene.map.crosswalks):
        b_lo, b_hi = np.maximum(poly.min(axis=0), win_lo), np.minimum(poly.max(axis=0), win_hi)
        if np.all(b_lo <= b_hi):
            boxes.append(np.stack([b_lo, b_hi]))
    plans = [] if result is None else [result.trajectory.poses[:, :2]] + [
        states[..., :2].reshape(-1, 2) for states in (result.anchors, result.refined)]
    for pts in plans + [scene.agents.current_xy()]:
        inside = pts[np.all((pts >= win_lo) & (pts <= win_hi), axis=1)]
        if len(inside):
            boxes.append(np.stack([inside.min(axis=0), inside.max(axis=0)]))
    stacked = np.concatenate(boxes)
    lo, hi = stacked.min(axis=0) - _PAD_M, stacked.max(axis=0) + _PAD_M
    grow = np.maximum(_MIN_VIEW_M - (hi - lo), 0.0) / 2
    return lo - grow, hi + grow


def _visible_agents(scene: Scene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Indices of agents valid now whose centre is in view (predictions of others would only clutter)."""
    xy = scene.agents.current_xy()
    ok = scene.agents.valid[:, -1] & np.all((xy >= lo) & (xy <= hi), axis=1)
    return np.flatnonzero(ok)


def _draw_predictions(ax, result: PlanResult, idx: np.ndarray, colours: list) -> None:
    pred = result.predictions
    xy, valid = pred.xy[:, idx], pred.valid[:, idx]  # (K, A', F+1, 2)
    shared = xy.shape[0] == 1 or bool(np.allclose(xy, xy[:1]) and np.all(valid == valid[:1]))
    anchors = [(0, PREDICTION_GREY)] if shared else list(enumerate(colours))
    f = xy.shape[2] - 1
    if f < 1:
        return
    # The far future is less certain: each path fades in _FADE_CHUNKS pieces (one line per piece, not per
    # step: a tenth of the paths to render at 40 agents).
    bounds = np.linspace(0, f, min(_FADE_CHUNKS, f) + 1).round().astype(int)
    fade = np.linspace(0.7, 0.1, len(bounds) - 1)
    for k, colour in anchors:
        for a, b, alpha in zip(bounds[:-1], bounds[1:], fade, strict=True):
            ok = valid[k, :, a:b + 1].all(axis=1)
            if ok.any():
                ax.plot(*_joined(xy[k, ok, a:b + 1]).T, color=colour, alpha=alpha, linewidth=1.2, zorder=3)
    # Dots every second make speed readable where a path runs along a lane centreline.
    step = max(int(round(1.0 / pred.dt)), 1)
    t_dot = np.arange(step, f + 1, step)
    alpha = np.interp(t_dot, bounds[1:], fade)
    for k, colour in anchors:
        c = np.tile(np.array(to_rgba(colour)), (xy.shape[1], len(t_dot), 1))
        c[..., 3] = alpha
        ok = valid[k][:, t_dot]
        ax.scatter(*xy[k][:, t_dot][ok].T, s=6, c=c[ok], linewidths=0, zorder=3)


def _draw_samples(ax, result: PlanResult, colours: list) -> None:
    """The final CEM iteration's samples (K, P, T+1, 2) in their anchor's colour: elites stronger."""
    samples, elites = result.extras.get("cem_samples_xy"), result.extras.get("cem_elite_mask")
    if samples is None or elites is None or len(samples) != len(colours):
        return
    for k, colour in enumerate(colours):
        for mask, alpha, width in ((~elites[k], 0.3, 0.5), (elites[k], 0.7, 0.9)):
            if mask.any():
                ax.plot(*_joined(samples[k, mask]).T, color=colour, alpha=alpha, linewidth=width, zorder=3.5)


def _joined(paths: np.ndarray) -> np.ndarray:
    """Paths (M, L, 2) as one polyline (M (L+1), 2) broken by NaN rows: one artist and one Agg path per colour
    instead of one per path, which at 40 agents or 120 samples is most of a frame's cost."""
    gap = np.full((paths.shape[0], 1, 2), np.nan, dtype=paths.dtype)
    return np.concatenate([paths, gap], axis=1).reshape(-1, 2)


def _draw_plans(ax, scene: Scene, result: PlanResult, colours: list) -> None:
    vehicle = scene.vehicle
    same = result.anchors.shape == result.refined.shape and np.allclose(result.anchors, result.refined)
    reach = np.hypot(*(result.refined[:, -1, :2] - result.refined[:, 0, :2]).T) if len(colours) else np.zeros(0)
    total = result.scores.get("total")
    for k in np.argsort(-reach, kind="stable"):  # longest first, so plans sharing a path all stay visible
        colour = colours[k]
        if not same:  # anchors equal to their refined plans (PDM's proposals, or no CEM gain) would just overlap
            ax.plot(*center_xy(result.anchors[k], vehicle).T, color=colour, linestyle="--", linewidth=1.2, zorder=4)
        plan = center_xy(result.refined[k], vehicle)
        if k != result.selected:
            ax.plot(*plan.T, color=colour, linewidth=1.6, zorder=4)
        ax.plot(*plan[-1], "o", color=colour, markeredgecolor="black", markersize=5, zorder=5.7)
        if total is not None and k < len(total) and len(colours) <= _LABELLED_PLANS:
            ax.annotate(f"#{k} {total[k]:.2f}", plan[-1], xytext=(5, 3), textcoords="offset points", fontsize=7,
                        color=colour, fontweight="bold", zorder=9,
                        bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.6, "pad": 0.5})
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


def _draw_key(fig: Figure, result: PlanResult | None, colours: list, top: float, types: np.ndarray) -> None:
    """The anchor table (left) and the key of styles and of the agent ``types`` shown (right, two columns) below
    the map, whose bottom is at figure fraction ``top``. Rows are placed by hand (``_key_rows``): matplotlib's
    legends lay out every entry twice and cost a third of a frame."""
    scores = result.scores if result is not None else {}
    total = scores.get("total")
    zeroed = [t for t in ("no_collision", "drivable_area", "driving_direction") if t in scores]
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
        _key_rows(fig, rows, "anchors (* = selected)", 0.012, top, monospace=True)
    styles = []
    if result is not None:
        if not (result.anchors.shape == result.refined.shape and np.allclose(result.anchors, result.refined)):
            styles.append(Line2D([], [], color="black", linestyle="--", linewidth=1.2, label="anchor"))
        styles += [
            Line2D([], [], color="black", linewidth=1.6, label="refined plan (#k score at its end)"),
            Line2D([], [], color="black", linewidth=3.5, marker="o", markerfacecolor="white",
                   label="selected (dot = 1 s)"),
            Line2D([], [], color="black", linestyle=":", linewidth=1.2, label="output trajectory"),
        ]
        if result.extras.get("cem_samples_xy") is not None:
            styles += [Line2D([], [], color="black", linewidth=0.5, alpha=0.3, label="CEM samples (last iteration)"),
                       Line2D([], [], color="black", linewidth=0.9, alpha=0.7, label="CEM elites")]
        if result.predictions is not None:
            styles.append(Line2D([], [], color=PREDICTION_GREY, linewidth=1.2, marker=".",
                                 label="predicted agent path (dot = 1 s)"))
    styles += agent_key(types)
    image = _style_key_image(fig, styles)
    fig.figimage(image, xo=int(round(0.56 * fig.bbox.width)), yo=int(round(top * fig.bbox.height)) - image.shape[0],
                 origin="upper", zorder=3)


_STYLE_KEYS: dict[tuple, np.ndarray] = {}
"""Rendered style keys by (dpi, labels): the key is the same in most pictures and its ~20 labels would cost more
than all agent boxes to render each time; ``figimage`` pastes the pixels instead."""


def _style_key_image(fig: Figure, styles: list) -> np.ndarray:
    """The style key (two columns of ``_key_rows``) as an RGBA image (H, W, 4) uint8 with a transparent
    background, at ``fig``'s dpi. The labels determine the styles (each label has one style in this module)."""
    key = (fig.dpi, tuple(h.get_label() for h in styles))
    if key not in _STYLE_KEYS:
        half = (len(styles) + 1) // 2
        height = 0.35 + _KEY_ROW_IN * half
        key_fig = Figure(figsize=(0.43 * fig.get_figwidth(), height), dpi=fig.dpi)
        FigureCanvasAgg(key_fig)
        key_fig.patch.set_alpha(0.0)
        _key_rows(key_fig, styles[:half], "key", 0.0, 1.0)
        _key_rows(key_fig, styles[half:], "", 0.55, 1.0)
        key_fig.canvas.draw()
        _STYLE_KEYS[key] = np.asarray(key_fig.canvas.buffer_rgba()).copy()
    return _STYLE_KEYS[key]


def _key_rows(fig: Figure, handles: list, title: str, x: float, top: float, monospace: bool = False) -> None:
    """``handles`` (``Line2D`` / ``Patch`` prototypes carrying style and label) as rows of swatch + label, with
    ``title`` above, from figure fraction (``x``, ``top``) down, ``_KEY_ROW_IN`` apart."""
    inch_w, inch_h = 1.0 / fig.get_figwidth(), 1.0 / fig.get_figheight()
    width, row = 0.35 * inch_w, _KEY_ROW_IN * inch_h
    y = top - 0.22 * inch_h
    fig.text(x, y, title, fontsize=9, va="center", ha="left")
    for handle in handles:
        y -= row
        if isinstance(handle, Line2D):
            fig.add_artist(Line2D([x, x + width / 2, x + width], [y, y, y], transform=fig.transFigure,
                                  color=handle.get_color(), linestyle=handle.get_linestyle(),
                                  linewidth=handle.get_linewidth(), alpha=handle.get_alpha(),
                                  marker=handle.get_marker(),
                                  markevery=[1], markerfacecolor=handle.get_markerfacecolor(),
                                  markeredgecolor=handle.get_markeredgecolor(), markersize=5))
        else:
            fig.add_artist(Rectangle((x + 0.15 * width, y - 0.35 * row), 0.7 * width, 0.7 * row,
                                     transform=fig.transFigure, facecolor=handle.get_facecolor(),
                                     edgecolor=handle.get_edgecolor(), linewidth=0.8))
        fig.text(x + width + 0.08 * inch_w, y, handle.get_label(), fontsize=8, va="center", ha="left",
                 family="monospace" if monospace else None)


def _title(scene: Scene, result: PlanResult | None, title: str | None) -> str:
    """``title`` (default: the scene's name) with time and ego speed, then the stage timings."""
    name = title if title is not None else scene.metadata.get("name", "scene")
    head = f"{name}   t = {scene.time_s:.1f} s   ego {scene.ego.speed:.1f} m/s"
    if result is None:
        return f"{head}\nno plan"
    timings = "   ".join(f"{stage} {ms:.1f}" for stage, ms in result.timings_ms.items())
    lines = [head, f"timings [ms]: {timings}"]
    if result.fell_back:
        lines.append(f"FELL BACK to controlled braking: {result.error}")
    return "\n".join(lines)
