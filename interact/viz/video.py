"""Closed-loop videos from stored run logs (``interact.sim.log.RunLog``): GIF or MP4, every frame the same size.

A frame has two parts. The map view shows the road, the agents' boxes at that step (with id, heading and a 1 s
velocity arrow), the ego, the path it drove so far, the plan the planner returned at that step
(``RunLog.plan_xy``: rear-axle path, 4 s, a dot per second), the goal and a scale bar; from the step of a
collision on, a red cross where it happened. The strip above it holds the caption (scenario, planner, time, ego
speed) and the complete key, so nothing covers the road (and a browser's player controls, at the bottom, cover
neither). The last frames (held ``VideoConfig.hold_s``) add the
outcome: goal reached or not, the end reason, collisions and, where known, the run's score.

The camera is framed on the action: it looks ahead of the ego in the world frame (no rotation, so the map's x / y
stay where they are), its width is what the ego's plans and the road band around the ego need (never more than
``VideoConfig.view_m``), and its vertical centre follows the middle of the road in view rather than the ego, so a
straight multi-lane road fills the frame instead of a tenth of it.

One figure is built per video and only the moving parts are replaced per frame: the map's collections and the
key are made once. MP4 is H.264 (yuv420p, plays in browsers) through the ``imageio-ffmpeg`` binary (extra
``[mp4]``); GIF frames share one palette (taken from the first frame), which keeps colours steady and the file
small.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

import numpy as np
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from interact.core.dynamics import StateIndex, center_xy
from interact.sim.log import RunLog
from interact.viz.draw import (
    PLAN_COLOUR,
    ROUTE_LINE,
    agent_key,
    draw_agents,
    draw_ego,
    draw_map,
    draw_scale_bar,
)

FORMATS = ("gif", "mp4")
COLLISION_COLOUR = "#c00000"
_STRIP_PX = 84  # the caption-and-key strip above the map [px at 100 dpi]
_PAD_M = 3.0  # road margin above and below the road band [m]
_MIN_VIEW_M = 40.0
_BEHIND_M = 12.0  # road shown behind the ego box centre [m]
_STOPPED_MPS = 0.3


def default_format() -> str:
    """``mp4`` where the ``imageio-ffmpeg`` package (extra ``[mp4]``) is installed, else ``gif``."""
    return "mp4" if find_spec("imageio_ffmpeg") is not None else "gif"


@dataclass(frozen=True)
class VideoConfig:
    """Frame width ``width_px`` and at most ``height_px`` high (even, for H.264's 4:2:0; a strip of caption and key
    takes the top 84 px, the map's height is what the road band needs), at most ``view_m`` [m] of road across the
    frame (less where the plans need less),
    every ``stride``-th logged step, at ``fps`` frames per second (10 with stride 1 = real time, the logs being at
    10 Hz), the last frame held ``hold_s`` [s] with the run's outcome."""

    width_px: int = 960
    height_px: int = 540
    view_m: float = 90.0
    stride: int = 1
    fps: float = 10.0
    hold_s: float = 2.0

    def __post_init__(self):
        if self.width_px < 64 or self.height_px < 2 * _STRIP_PX or self.width_px % 2 or self.height_px % 2:
            raise ValueError(f"frame size must be even, at least 64 px wide and {2 * _STRIP_PX} px high, got "
                             f"{self.width_px}x{self.height_px}")
        if not (self.view_m > 0 and self.fps > 0 and self.stride >= 1 and self.hold_s >= 0):
            raise ValueError("view_m and fps must be positive, stride at least 1 and hold_s not negative")


@dataclass(frozen=True)
class Outcome:
    """How a run ended, for the last frames: ``goal_step`` the first step at the goal (None: not reached),
    ``end_reason`` in words, ``collisions`` (step, track id, at fault) in order of step, ``score`` of the run
    (None where unknown)."""

    goal_step: int | None
    end_reason: str
    collisions: tuple[tuple[int, str, bool], ...]
    score: float | None = None


def run_outcome(log: RunLog, score: float | None = None) -> Outcome:
    """The ``Outcome`` of ``log``: the goal from ``metadata['goal_reached_step']``, collisions by nuPlan's
    classification (``interact.sim.metrics``), the end reason from the goal and the ego's final speed."""
    from interact.sim.metrics import no_ego_at_fault_collisions

    events = no_ego_at_fault_collisions(log).details["collisions"]
    collisions = tuple(sorted((int(e["step"]), str(e["track"]), bool(e["at_fault"])) for e in events))
    goal = log.metadata.get("goal_reached_step")
    last = log.num_steps - 1
    speed = float(log.ego[last, StateIndex.SPEED])
    if goal is not None:
        reason = f"goal reached at t = {goal * log.dt:.1f} s"
    elif abs(speed) < _STOPPED_MPS:
        reason = f"goal not reached: stopped ({speed:.1f} m/s) when the run ended at t = {last * log.dt:.1f} s"
    else:
        reason = f"goal not reached by the end of the run (t = {last * log.dt:.1f} s, {speed:.1f} m/s)"
    return Outcome(None if goal is None else int(goal), reason, collisions, score)


def _road_points(log: RunLog, spacing_m: float = 1.0) -> np.ndarray:
    """Points (P, 2) [m] every ``spacing_m`` along the edges of the drivable polygons: the road's outline, dense
    enough that any window that meets the road holds some of it."""
    out = []
    for poly in log.map.drivable_polygons:
        ring = np.concatenate([poly, poly[:1]])
        for a, b in zip(ring[:-1], ring[1:], strict=True):
            n = max(int(np.ceil(np.hypot(*(b - a)) / spacing_m)), 1)
            out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _camera(log: RunLog, cfg: VideoConfig) -> tuple[np.ndarray, float, int]:
    """View centres (N+1, 2) [m] per logged step, the view width [m] and the map area's height [px] of the whole
    video (see the module docstring): the width is what the plans ahead need, the height what the road band around
    the ego needs at that width, each within the config's bounds."""
    max_h_px = cfg.height_px - _STRIP_PX
    ego = center_xy(log.ego, log.vehicle)
    heading = log.ego[:, StateIndex.HEADING]
    ahead = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    # Width: what the plans ahead need (their 90th percentile, so one odd plan does not zoom out the whole video).
    reach = np.zeros(log.num_steps)
    if log.plan_xy is not None:
        rel = np.abs(log.plan_xy - ego[:, None])[..., 0]
        planned = np.isfinite(rel).any(axis=1)
        reach[planned] = np.nanmax(rel[planned], axis=1)
    width = float(np.clip(np.percentile(reach, 90) + _BEHIND_M + 8.0, _MIN_VIEW_M, cfg.view_m))
    # The road band around the ego over the run, inside the tallest view of that width.
    road = _road_points(log)
    half_max = 0.5 * np.array([width, width * max_h_px / cfg.width_px])
    band = np.zeros(log.num_steps)
    mid = ego[:, 1].copy()
    for t in range(log.num_steps):
        near = road[np.all(np.abs(road - ego[t]) <= half_max, axis=1)]
        if len(near):
            lo, hi = min(near[:, 1].min(), ego[t, 1]), max(near[:, 1].max(), ego[t, 1])
            band[t], mid[t] = hi - lo, 0.5 * (lo + hi)
    need_h = float(band.max()) + 2 * _PAD_M
    map_px = int(np.clip(cfg.width_px * need_h / width, 0.4 * max_h_px, max_h_px)) // 2 * 2
    height = width * map_px / cfg.width_px
    centre = ego + (0.5 * width - _BEHIND_M) * ahead
    # Vertically: the road band's middle, smoothed over 2 s, as far as the ego stays well inside the view.
    n = min(21, log.num_steps)
    smooth = np.convolve(np.pad(mid, (n // 2, n - 1 - n // 2), mode="edge"), np.ones(n) / n, mode="valid")
    margin = max(0.5 * height - 0.5 * log.vehicle.length - 2.0, 0.0)
    centre[:, 1] = np.clip(smooth, ego[:, 1] - margin, ego[:, 1] + margin)
    return centre, width, map_px


class RunFrames:
    """Frames (H, W, 3) uint8 of one run log, all ``height_px`` x ``config.width_px``; ``frame(t)`` for logged step
    ``t``; ``steps`` lists the steps a video shows (the last one repeated for ``hold_s``). ``title`` heads the
    caption (default: scenario id and planner from the log); ``score``: the run's score for the outcome (where
    known, e.g. from ``results.parquet``)."""

    _DPI = 100

    def __init__(self, log: RunLog, config: VideoConfig | None = None, title: str | None = None,
                 score: float | None = None):
        self.log = log
        self.config = config if config is not None else VideoConfig()
        cfg = self.config
        planner = log.metadata.get("planner", "")
        self.title = title if title is not None else f"{log.scenario_id}   {planner}".strip()
        self.outcome = run_outcome(log, score)
        self._centre, self._width, map_px = _camera(log, cfg)
        self.height_px = map_px + _STRIP_PX
        self.fig = Figure(figsize=(cfg.width_px / self._DPI, self.height_px / self._DPI), dpi=self._DPI)
        FigureCanvasAgg(self.fig)
        strip = _STRIP_PX / self.height_px
        self.ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0 - strip))
        self.ax.set_xticks([])
        self.ax.set_yticks([])
        self.ax.set_aspect("auto")  # the limits below keep 1 m = 1 m: the view has the map area's aspect
        road = log.map
        pts = np.concatenate([p.reshape(-1, 2) for p in road.drivable_polygons])
        draw_map(self.ax, road, log.route.lane_ids, log.route.goal_xy, pts.min(axis=0), pts.max(axis=0))
        self._draw_key()
        self._moving: list[Artist] = []

    def _draw_key(self) -> None:
        """The complete key in the strip's right part (drawn once)."""
        log = self.log
        plan_label = "plan at this step (4 s, dot = 1 s)" if log.plan_xy is not None else \
            "no plans in this log (version 1)"
        handles = [Line2D([], [], color=PLAN_COLOUR, linewidth=2.5, marker="o", markerfacecolor="white",
                          markersize=4, label=plan_label),
                   Line2D([], [], color="black", linewidth=1.0, alpha=0.6, label="ego path so far"),
                   Line2D([], [], color="black", linewidth=0.8, marker=">", markersize=4,
                          label="velocity (arrow = 1 s of travel)"),
                   Line2D([], [], linestyle="none", marker="*", markersize=10, color=ROUTE_LINE,
                          markeredgecolor="black", label="goal"),
                   Line2D([], [], linestyle="none", marker="X", markersize=8, color=COLLISION_COLOUR,
                          markeredgecolor="white", label="collision"),
                   *agent_key(np.unique(log.agents.types))]
        self.fig.legend(handles=handles, loc="upper right", bbox_to_anchor=(1.0, 1.0), ncol=4, fontsize=7,
                        frameon=False, handlelength=2.2, columnspacing=1.2, borderaxespad=0.4)

    @property
    def steps(self) -> list[int]:
        """The logged steps a video shows: every ``stride``-th, ending on the last, which is then held ``hold_s``."""
        last = self.log.num_steps - 1
        shown = list(range(0, last, self.config.stride)) + [last]
        return shown + [last] * int(round(self.config.hold_s * self.config.fps))

    def frame(self, t: int) -> np.ndarray:
        """The frame of logged step ``t`` (H, W, 3) uint8."""
        self.draw(t)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def outcome_text(self, t: int) -> str | None:
        """The outcome written over the map at step ``t``: only on the last step, None before."""
        if t < self.log.num_steps - 1:
            return None
        o = self.outcome
        hits = [f"{'AT-FAULT ' if fault else ''}collision with {track} at t = {step * self.log.dt:.1f} s"
                for step, track, fault in o.collisions]
        score = "" if o.score is None else f"   score {o.score:.3f}"
        return f"END: {o.end_reason}{score}\n" + ("; ".join(hits) if hits else "no collision")

    def draw(self, t: int) -> None:
        """Replace the moving artists by those of step ``t`` (without rendering)."""
        log, ax = self.log, self.ax
        for artist in self._moving:
            artist.remove()
        state = log.ego[t]
        heading = float(state[StateIndex.HEADING])
        ego_c = center_xy(state, log.vehicle)
        half = 0.5 * np.array([self._width, self._width * ax.bbox.height / ax.bbox.width])
        lo, hi = self._centre[t] - half, self._centre[t] + half
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])

        tr = log.agents
        xy = np.stack([tr.x[t], tr.y[t]], axis=-1)
        margin = float(tr.length.max()) if tr.num else 0.0
        show = tr.valid[t] & np.all((xy >= lo - margin) & (xy <= hi + margin), axis=1)
        idx = np.flatnonzero(show)
        moving = draw_agents(ax, xy[idx], tr.heading[t, idx], tr.length[idx], tr.width[idx], tr.types[idx],
                             [tr.ids[i] for i in idx], np.stack([tr.vx[t, idx], tr.vy[t, idx]], axis=-1))
        moving += ax.plot(*log.ego[: t + 1, :2].T, color="black", linewidth=1.0, alpha=0.6, zorder=4)
        if log.plan_xy is not None:
            plan = log.plan_xy[t]
            plan = plan[np.all(np.isfinite(plan), axis=1)]
            if len(plan):
                moving += ax.plot(*plan.T, color=PLAN_COLOUR, linewidth=2.5, zorder=4.6, solid_capstyle="round")
                moving += ax.plot(*plan[::10].T, "o", color="white", markeredgecolor=PLAN_COLOUR, markersize=4,
                                  zorder=4.7)  # under the agents' boxes, so their ids stay readable
        moving += draw_ego(ax, ego_c, heading, log.vehicle, label=False)
        hit = [step for step, _, _ in self.outcome.collisions if step <= t]
        if hit:
            where = center_xy(log.ego[np.array(hit)], log.vehicle)
            moving += ax.plot(*where.T, "X", color=COLLISION_COLOUR, markeredgecolor="white", markersize=14,
                              zorder=10)
        moving += draw_scale_bar(ax, lo, hi)
        caption = (f"{self.title}\nt = {t * log.dt:5.1f} s   ego {state[StateIndex.SPEED]:4.1f} m/s   "
                   f"step {t}/{log.num_steps - 1}")
        moving.append(self.fig.text(0.008, 1.0 - 0.5 * _STRIP_PX / self.height_px, caption, ha="left",
                                    va="center", fontsize=9, family="monospace"))
        outcome = self.outcome_text(t)
        if outcome is not None:
            bad = bool(self.outcome.collisions) or self.outcome.goal_step is None
            moving.append(ax.text(0.5, 0.97, outcome, transform=ax.transAxes, ha="center", va="top", fontsize=11,
                                  fontweight="bold", color=COLLISION_COLOUR if bad else "black", zorder=12,
                                  bbox={"facecolor": "white", "edgecolor": "#444444", "alpha": 0.92, "pad": 5.0}))
        self._moving = moving

    def frames(self) -> Iterator[np.ndarray]:
        """The frames of ``steps``, one at a time (a held step is rendered once)."""
        image, shown = None, None
        for t in self.steps:
            if t != shown:
                image, shown = self.frame(t), t
            yield image


def write_video(log: RunLog, path: str | os.PathLike, fmt: str | None = None, config: VideoConfig | None = None,
                title: str | None = None, score: float | None = None, progress: bool = False) -> int:
    """Write the video of ``log`` to ``path`` as ``fmt`` (``gif`` / ``mp4``; default: the path's suffix) and return
    the number of frames. The parent folder is created. ``score``: the run's score, shown with the outcome;
    ``progress``: a progress bar on stderr (rendering takes tens of seconds)."""
    from tqdm import tqdm

    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown video format {fmt!r} (known: {', '.join(FORMATS)})")
    if fmt == "mp4" and default_format() != "mp4":  # before any frame is drawn: name the extra that is missing
        raise ModuleNotFoundError("No module named 'imageio_ffmpeg'", name="imageio_ffmpeg")
    frames = RunFrames(log, config, title, score)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(frames.steps), desc=f"video {path.name}", unit="frame", disable=not progress,
              leave=False) as bar:

        def counted() -> Iterator[np.ndarray]:
            for image in frames.frames():
                bar.update(1)
                yield image

        return _write_mp4(counted(), frames.config.fps, path) if fmt == "mp4" else \
            _write_gif(counted(), frames.config.fps, path)


def _write_mp4(images: Iterator[np.ndarray], fps: float, path: Path) -> int:
    import imageio.v2 as imageio

    count = 0
    # macro_block_size 2: keep the exact frame size (only 4:2:0's even sizes are needed), never rescale.
    with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=2, ffmpeg_log_level="error",
                            output_params=["-movflags", "+faststart"]) as writer:
        for image in images:
            writer.append_data(image)
            count += 1
    return count


def _write_gif(images: Iterator[np.ndarray], fps: float, path: Path) -> int:
    from PIL import Image

    palette = None
    out = []
    for image in images:
        rgb = Image.fromarray(image)
        if palette is None:
            palette = rgb.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        out.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))  # 1 byte per pixel held
    duration_ms = int(round(1000.0 / fps))
    out[0].save(path, format="GIF", save_all=True, append_images=out[1:], duration=duration_ms, loop=0)
    return len(out)
