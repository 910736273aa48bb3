"""Pictures of what the planner saw and chose. The only package that imports matplotlib (always
through the Agg canvas, never pyplot), so planning stays free of it and rendering works headless.

``render_plan``: one planning cycle; ``write_video`` / ``RunFrames``: closed-loop videos from run logs;
``interact.viz.report.build_report``: the HTML benchmark report; ``interact.viz.bench``: frame timings;
``interact.viz.names``: the metrics' short column names (standard library only).

The names below load on first use (PEP 562): importing ``interact.viz.names`` from the CLI must not pull in
matplotlib and the planner."""

from __future__ import annotations

from importlib import import_module

_LAZY = {"render_plan": "interact.viz.bev", "RunFrames": "interact.viz.video", "VideoConfig": "interact.viz.video",
         "write_video": "interact.viz.video"}

__all__ = ["RunFrames", "VideoConfig", "render_plan", "write_video"]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'interact.viz' has no attribute {name!r}")
    return getattr(import_module(_LAZY[name]), name)
