"""Closed-loop videos from stored run logs (``interact.sim.log.RunLog``): GIF or MP4, every frame the same size.

A frame shows the map, the agents' boxes at that step (with id, heading and a 1 s velocity arrow), the ego,
the path it drove so far, the plan the planner returned at that step (``RunLog.plan_xy``: rear-axle path,
4 s, a dot per second), a scale bar, and a caption with the scenario, the planner, time and ego speed. The
drawing is ``interact.viz.draw``'s, the same as the single-cycle view's. The camera follows the ego in the
world frame (no rotation, so the map's x / y stay where they are), looking ahead of it.

One figure is built per video and only the moving parts are replaced per frame: the map's collections are
made once. MP4 is H.264 (yuv420p, plays in browsers) through the ``imageio-ffmpeg`` binary; GIF frames share
one palette (taken from the first frame), which keeps colours steady and the file small.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from interact.core.dynamics import StateIndex, center_xy
from interact.sim.log import RunLog
from interact.viz.draw import PLAN_COLOUR, agent_key, draw_agents, draw_ego, draw_map, draw_scale_bar

FORMATS = ("gif", "mp4")


@dataclass(frozen=True)
class VideoConfig:
    """Frame size ``width_px`` x ``height_px`` (even, for H.264's 4:2:0), ``view_m`` [m] of road across the frame,
    the view centre ``lookahead_m`` [m] ahead of the ego box centre, every ``stride``-th logged step, at ``fps``
    frames per second (10 with stride 1 = real time, the logs being at 10 Hz)."""

    width_px: int = 960
    height_px: int = 540
    view_m: float = 90.0
    lookahead_m: float = 20.0
    stride: int = 1
    fps: float = 10.0

    def __post_init__(self):
        if self.width_px < 64 or self.height_px < 64 or self.width_px % 2 or self.height_px % 2:
            raise ValueError(f"frame size must be even and at least 64 px, got {self.width_px}x{self.height_px}")
        if not (self.view_m > 0 and self.fps > 0 and self.stride >= 1):
            raise ValueError("view_m and fps must be positive and stride at least 1")


class RunFrames:
    """Frames (H, W, 3) uint8 of one run log; ``frame(t)`` for logged step ``t``, ``steps`` lists the steps a
    video shows. ``title`` heads the caption (default: scenario id and planner from the log)."""

    _DPI = 100

    def __init__(self, log: RunLog, config: VideoConfig | None = None, title: str | None = None):
        self.log = log
        self.config = config if config is not None else VideoConfig()
        cfg = self.config
        planner = log.metadata.get("planner", "")
        self.title = title if title is not None else f"{log.scenario_id}   {planner}".strip()
        self.fig = Figure(figsize=(cfg.width_px / self._DPI, cfg.height_px / self._DPI), dpi=self._DPI)
        FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0))
        self.ax.set_xticks([])
        self.ax.set_yticks([])
        self.ax.set_aspect("auto")  # the limits below keep 1 m = 1 m: the view has the frame's aspect
        road = log.map
        pts = np.concatenate([p.reshape(-1, 2) for p in road.drivable_polygons])
        draw_map(self.ax, road, log.route.lane_ids, log.route.goal_xy, pts.min(axis=0), pts.max(axis=0))
        plan_label = "plan at this step (4 s, dot = 1 s)" if log.plan_xy is not None else \
            "no plans in this log (version 1)"
        handles = [Line2D([], [], color=PLAN_COLOUR, linewidth=2.5, marker="o", markerfacecolor="white",
                          markersize=4, label=plan_label),
                   Line2D([], [], color="black", linewidth=1.0, alpha=0.6, label="ego path so far"),
                   *agent_key(np.unique(log.agents.types))[:-1]]
        self.ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
        self._moving: list[Artist] = []

    @property
    def steps(self) -> range:
        """The logged steps a video shows (every ``stride``-th)."""
        return range(0, self.log.num_steps, self.config.stride)

    def frame(self, t: int) -> np.ndarray:
        """The frame of logged step ``t`` (H, W, 3) uint8."""
        self.draw(t)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def draw(self, t: int) -> None:
        """Replace the moving artists by those of step ``t`` (without rendering)."""
        log, cfg, ax = self.log, self.config, self.ax
        for artist in self._moving:
            artist.remove()
        state = log.ego[t]
        heading = float(state[StateIndex.HEADING])
        ego_c = center_xy(state, log.vehicle)
        centre = ego_c + cfg.lookahead_m * np.array([np.cos(heading), np.sin(heading)])
        half = 0.5 * np.array([cfg.view_m, cfg.view_m * cfg.height_px / cfg.width_px])
        lo, hi = centre - half, centre + half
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
        moving += draw_ego(ax, ego_c, heading, log.vehicle)
        moving += draw_scale_bar(ax, lo, hi)
        caption = (f"{self.title}\nt = {t * log.dt:5.1f} s   ego {state[StateIndex.SPEED]:4.1f} m/s   "
                   f"step {t}/{log.num_steps - 1}")
        moving.append(ax.text(0.01, 0.985, caption, transform=ax.transAxes, ha="left", va="top", fontsize=9,
                              family="monospace", zorder=11,
                              bbox={"facecolor": "white", "edgecolor": "#888888", "alpha": 0.85, "pad": 3.0}))
        self._moving = moving

    def frames(self) -> Iterator[np.ndarray]:
        """The frames of ``steps``, one at a time."""
        for t in self.steps:
            yield self.frame(t)


def write_video(log: RunLog, path: str | os.PathLike, fmt: str | None = None, config: VideoConfig | None = None,
                title: str | None = None) -> int:
    """Write the video of ``log`` to ``path`` as ``fmt`` (``gif`` / ``mp4``; default: the path's suffix) and return
    the number of frames. The parent folder is created."""
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown video format {fmt!r} (known: {', '.join(FORMATS)})")
    frames = RunFrames(log, config, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "mp4":
        return _write_mp4(frames, path)
    return _write_gif(frames, path)


def _write_mp4(frames: RunFrames, path: Path) -> int:
    import imageio.v2 as imageio

    count = 0
    # macro_block_size 2: keep the exact frame size (only 4:2:0's even sizes are needed), never rescale.
    with imageio.get_writer(path, format="FFMPEG", fps=frames.config.fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=2, ffmpeg_log_level="error",
                            output_params=["-movflags", "+faststart"]) as writer:
        for image in frames.frames():
            writer.append_data(image)
            count += 1
    return count


def _write_gif(frames: RunFrames, path: Path) -> int:
    from PIL import Image

    palette = None
    images = []
    for image in frames.frames():
        rgb = Image.fromarray(image)
        if palette is None:
            palette = rgb.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        images.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))  # 1 byte per pixel held
    duration_ms = int(round(1000.0 / frames.config.fps))
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)
    return len(images)
