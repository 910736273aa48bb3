"""Pictures of what the planner saw and chose. The only package that imports matplotlib (always
through the Agg canvas, never pyplot), so planning stays free of it and rendering works headless."""

from interact.viz.bev import render_plan

__all__ = ["render_plan"]
