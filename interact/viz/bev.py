"""Bird's-eye view of one planning cycle: map, agents, their predicted futures and the planner's plans.

Rendering goes through ``matplotlib.figure.Figure`` + ``FigureCanvasAgg`` only: no pyplot, so no
global figure registry, no GUI backend, and it is safe in worker processes and without a display.
The axes are placed by hand (no layout engine), which halves the cost of a frame and makes the image size a
function of the view alone; they carry the scene's world coordinates in metres (and a scale bar). Text on the
map (the plans' scores, the ego's name) is placed where it covers no vehicle and no other text.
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
_MIN_VIEW_M = 30.0  # shortest side of the view: a highway strip should still show some context
_PAD_M = 5.0
_CONTEXT_M = 20.0  # agents this close to the ego or a plan frame the view with them
_AXIS_IN = (0.55, 0.32)  # room for the y and x tick labels [in]
_FADE_CHUNKS = 5
_LABELLED_PLANS = 8  # up to this many plans get their score written at their end on the map
_KEY_ROW_IN = 0.19  # key row pitch [in]


def render_plan(
    scene: Scene,
    result: PlanResult | None = None,
    path: str | Path | None = None,
    *,
    radius: float = 60.0,
    show_predictions: bool = True,
    show_samples: bool = True,
    title: str | None = None,
    planner: str | None = None,
) -> Figure:
    """Draw one planning cycle (or, with ``result`` None, the scene alone) and return the figure; write it as a
    PNG when ``path`` is given.

    Frame: the scene's world frame (1 m = 1 m on both axes, ticks in metres), framed on the ego, its plans and
    the agents within 20 m of either (all inside a window of ``radius`` [m] around the ego box centre), so a
    stopped ego's short plans are not lost in a whole junction and a highway strip is not drawn as a mostly
    empty square. The pixel size depends only on that view and the number of anchors (13 in at 100 dpi wide).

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
    (default: the scene's name) heads the title, followed by time, ego speed and stage timings. ``planner``
    (default: inferred from ``result``) names the candidates in the key: INTERACT's anchors and refined plans,
    PDM-Closed's proposals.
    """
    vehicle = scene.vehicle
    ego_c = scene.ego.center_xy(vehicle)
    lo, hi = _view_bounds(scene, result, ego_c, radius)
    extent = hi - lo
    map_w = _WIDTH_IN - _AXIS_IN[0] - 0.15
    map_h = float(np.clip(map_w * extent[1] / extent[0], 2.5, 10.0))
    num_anchors = len(result.refined) if result is not None else 0
    key_h = 0.45 + _KEY_ROW_IN * max(num_anchors, 7)
    height = round((_TITLE_IN + map_h + _AXIS_IN[1] + key_h) * _DPI) / _DPI  # whole pixels: the PNG's size
    pdm = _is_pdm(result, planner)

    fig = Figure(figsize=(_WIDTH_IN, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((_AXIS_IN[0] / _WIDTH_IN, (key_h + _AXIS_IN[1]) / height, map_w / _WIDTH_IN, map_h / height))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.tick_params(labelsize=7, direction="in", pad=2, length=3)
    ax.set_xlabel("x [m]", fontsize=7, labelpad=1)
    ax.set_ylabel("y [m]", fontsize=7, labelpad=1)
    ax.apply_aspect()  # the final box, so that text can be placed in pixels below
    placer = _LabelPlacer(ax)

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
    placer.block(box_corners(a.current_xy()[visible], a.heading[visible, -1], a.length[visible], a.width[visible]))
    ego_box = box_corners(ego_c[None], np.array([scene.ego.heading]), np.array([vehicle.length]),
                          np.array([vehicle.width]))
    placer.block(ego_box)
    if result is not None:
        _draw_plans(ax, scene, result, colours, placer)
    draw_ego(ax, ego_c, scene.ego.heading, vehicle, label_xy=placer.place_text(ego_c, "ego", 8, around=ego_box[0]))
    draw_scale_bar(ax, lo, hi)

    _draw_key(fig, result, colours, key_h / height, a.types[visible], pdm)
    ax.set_title(_title(scene, result, title), fontsize=10, loc="left")
    if path is not None:
        fig.savefig(Path(path), format="png")
    return fig


def _view_bounds(scene: Scene, result: PlanResult | None, ego_c: np.ndarray, radius: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The view [lo, hi] (2,) [m]: the ego, its plans and the agents within ``_CONTEXT_M`` of either, inside the
    ``radius`` window around the ego, padded, its longer side grown to ``_MIN_VIEW_M`` and its shorter to half that
    or, where the road reaches further, up to 3/4 of the longer."""
    win_lo, win_hi = ego_c - radius, ego_c + radius
    plans = [] if result is None else [result.trajectory.poses[:, :2]] + [
        states[..., :2].reshape(-1, 2) for states in (result.anchors, result.refined)]
    focus = np.concatenate([ego_c[None], *plans])
    focus = focus[np.all((focus >= win_lo) & (focus <= win_hi), axis=1)]
    agents = scene.agents.current_xy()[scene.agents.valid[:, -1]]
    near = np.hypot(*(agents[:, None] - focus[None, ::5]).transpose(2, 0, 1)).min(axis=1) <= _CONTEXT_M
    pts = np.concatenate([focus, agents[near]])
    pts = pts[np.all((pts >= win_lo) & (pts <= win_hi), axis=1)]
    lo, hi = pts.min(axis=0) - _PAD_M, pts.max(axis=0) + _PAD_M
    # The longer side at least _MIN_VIEW_M; the shorter at least half that, and up to 3/4 of the longer where there
    # is road to show: a road strip stays a strip, a junction is not cut to a sliver.
    road = np.concatenate([poly for poly in scene.map.drivable_polygons]) if scene.map.drivable_polygons else pts
    road = np.clip(road, win_lo, win_hi)
    road_span = road.max(axis=0) - road.min(axis=0)
    longer = max(float((hi - lo).max()), _MIN_VIEW_M)
    short = np.minimum(0.75 * longer, road_span)
    least = np.where(hi - lo >= (hi - lo).max(), _MIN_VIEW_M, np.maximum(_MIN_VIEW_M / 2, short))
    grow = np.maximum(least - (hi - lo), 0.0) / 2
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


def _draw_plans(ax, scene: Scene, result: PlanResult, colours: list, placer: _LabelPlacer) -> None:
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
            text = f"#{k} {total[k]:.2f}"
            at = placer.place_text(plan[-1], text, 7)
            ax.annotate(text, plan[-1], xytext=at, textcoords="data", fontsize=7, color=colour, fontweight="bold",
                        ha="center", va="center", zorder=9,
                        arrowprops={"arrowstyle": "-", "color": colour, "linewidth": 0.6, "shrinkA": 0, "shrinkB": 2},
                        bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.75, "pad": 0.5})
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


def _is_pdm(result: PlanResult | None, planner: str | None) -> bool:
    """Whether the candidates are PDM-Closed's proposals: named by ``planner``, else recognised by their lateral
    offsets in ``result.extras``."""
    if planner is not None:
        return planner == "pdm-closed"
    return result is not None and result.extras.get("lateral_offsets") is not None


class _LabelPlacer:
    """Places short texts on the map where they cover no blocked area (vehicle boxes) and no text placed before:
    the first free spot of a ring of candidates around the anchor point, the least covered one where none is
    free. Works in the axes' pixels (``ax.apply_aspect`` done)."""

    _PT = 1.0 / 72.0

    def __init__(self, ax):
        self.ax = ax
        self.taken: list[np.ndarray] = []  # (4,) x0, y0, x1, y1 [px]

    _MARGIN_PX = 5.0  # clearance around a blocked box: text touching a box's border reads as on it

    def block(self, corners: np.ndarray) -> None:
        """Block the boxes ``corners`` (N, 4, 2) [m]."""
        for box in corners:
            px = self.ax.transData.transform(box)
            self.taken.append(np.concatenate([px.min(axis=0) - self._MARGIN_PX, px.max(axis=0) + self._MARGIN_PX]))

    def place_text(self, xy: np.ndarray, text: str, size_pt: float, around: np.ndarray | None = None) -> np.ndarray:
        """The centre [m] (2,) for ``text`` at ``size_pt`` next to ``xy`` (or next to the box ``around`` (4, 2) [m]),
        now taken."""
        ax = self.ax
        dpi = ax.figure.dpi
        w, h = (0.7 * len(text) + 1.0) * size_pt * self._PT * dpi, 1.6 * size_pt * self._PT * dpi
        if around is not None:
            px = ax.transData.transform(around)
            b_lo, b_hi = px.min(axis=0), px.max(axis=0)
            mid = 0.5 * (b_lo + b_hi)
            half = 0.5 * (b_hi - b_lo)
            ring = [(0.0, -(half[1] + 0.7 * h)), (0.0, half[1] + 0.7 * h), (-(half[0] + 0.6 * w), 0.0),
                    (half[0] + 0.6 * w, 0.0)]
        else:
            mid = ax.transData.transform(np.asarray(xy, dtype=float)[None])[0]
            ring = [(s * (0.5 * w + 6.0 * k), v * (0.5 * h + 4.0 * k + 2.0)) for k in (1, 2, 4, 8, 12)
                    for s, v in ((1, 1), (1, -1), (-1, 1), (-1, -1), (0, 2), (0, -2))]
        view = ax.bbox
        best, best_cost = None, np.inf
        for dx, dy in ring:
            c = mid + (dx, dy)
            box = np.array([c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2])
            outside = box[0] < view.x0 or box[1] < view.y0 or box[2] > view.x1 or box[3] > view.y1
            cost = sum(_overlap(box, t) for t in self.taken) + (1e6 if outside else 0.0)
            if cost < best_cost:
                best, best_cost = box, cost
            if cost == 0.0:
                break
        self.taken.append(best)
        centre = 0.5 * (best[:2] + best[2:])
        return ax.transData.inverted().transform(centre[None])[0]


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Overlap area [px^2] of two boxes (4,) x0, y0, x1, y1."""
    return float(max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1])))


def _anchor_label(result: PlanResult, k: int) -> str:
    labels = result.extras.get("anchor_labels")
    if labels is not None and k < len(labels):
        return str(labels[k])
    offsets, speeds = result.extras.get("lateral_offsets"), result.extras.get("target_speeds")
    if offsets is not None and speeds is not None and k < len(offsets):  # PDM-Closed's proposals
        return f"offset {offsets[k]:+.1f} m, target {speeds[k]:.1f} m/s"
    return f"anchor {k}"


def _draw_key(fig: Figure, result: PlanResult | None, colours: list, top: float, types: np.ndarray,
              pdm: bool = False) -> None:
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
        title = "PDM-Closed's proposals: IDM at a target speed along a lateral offset (* = selected)" if pdm else \
            "INTERACT's anchors, each refined by CEM (* = selected)"
        _key_rows(fig, rows, title, 0.012, top, monospace=True)
    styles = []
    if result is not None:
        if not (result.anchors.shape == result.refined.shape and np.allclose(result.anchors, result.refined)):
            styles.append(Line2D([], [], color="black", linestyle="--", linewidth=1.2, label="anchor"))
        plan_label = "proposal (#k score at its end)" if pdm else "refined plan (#k score at its end)"
        styles += [
            Line2D([], [], color="black", linewidth=1.6, label=plan_label),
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
