"""Pictures of what the planner saw and chose. The only package that imports matplotlib (always
through the Agg canvas, never pyplot), so planning stays free of it and rendering works headless.

``render_plan``: one planning cycle; ``write_video`` / ``RunFrames``: closed-loop videos from run logs;
``interact.viz.report.build_report``: the HTML benchmark report; ``interact.viz.bench``: frame timings."""

from interact.viz.bev import render_plan
from interact.viz.video import RunFrames, VideoConfig, write_video

__all__ = ["RunFrames", "VideoConfig", "render_plan", "write_video"]
