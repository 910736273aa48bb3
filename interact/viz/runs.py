"""Where the run logs and videos of a benchmark output folder are (``interact.bench.runner``'s layout):
``logs/<planner>/<scenario_id>/run.json`` and ``videos/<planner>/<scenario_id>.<format>``."""

from __future__ import annotations

import json
import os
from pathlib import Path


class RunLookupError(ValueError):
    """A run folder, scenario or planner asked for is not there; the message names it and what there is."""


def _planner_order(run_dir: Path, found: list[str]) -> list[str]:
    """``found`` in the order of ``config.json``'s planners (the order they were asked for), then the rest."""
    try:
        listed = list(json.loads((run_dir / "config.json").read_text()).get("planners", {}))
    except (OSError, ValueError, AttributeError):
        listed = []
    return [p for p in listed if p in found] + [p for p in found if p not in listed]


def find_run_log(run_dir: str | os.PathLike, scenario_id: str | None, planner: str | None = None
                 ) -> tuple[Path, str]:
    """The JSON path of a run log and its planner name. ``run_dir`` is a benchmark output folder (then
    ``scenario_id`` is required; ``planner`` defaults to the first planner, in ``config.json`` order, that ran
    that scenario) or one run log's own folder (holding ``run.json``). Raises ``RunLookupError``."""
    root = Path(run_dir)
    if not root.is_dir():
        raise RunLookupError(f"run directory {root} does not exist")
    if (root / "run.json").is_file():
        return root / "run.json", planner or root.parent.name
    logs = root / "logs"
    if not logs.is_dir():
        raise RunLookupError(f"{root} has no logs/ folder (not an `interact bench` or `interact demo` output)")
    planners = sorted(p.name for p in logs.iterdir() if p.is_dir())
    if scenario_id is None:
        raise RunLookupError(f"{root} is a benchmark folder: name a scenario (--scenario)")
    having = _planner_order(root, [p for p in planners if (logs / p / scenario_id / "run.json").is_file()])
    if not having:
        known = sorted({s.name for p in planners for s in (logs / p).iterdir() if (s / "run.json").is_file()})
        shown = ", ".join(known[:12]) + (", ..." if len(known) > 12 else "")
        raise RunLookupError(f"no run log for scenario {scenario_id!r} in {logs} (known: {shown or 'none'})")
    if planner is None:
        planner = having[0]
    elif planner not in having:
        raise RunLookupError(f"planner {planner!r} has no run log for scenario {scenario_id!r} in {logs} "
                             f"(planners that have: {', '.join(having)})")
    return logs / planner / scenario_id / "run.json", planner


def video_path(run_dir: str | os.PathLike, planner: str, scenario_id: str, fmt: str) -> Path:
    """Where ``interact render`` puts a scenario's video by default, and where the report looks for it."""
    return Path(run_dir) / "videos" / planner / f"{scenario_id}.{fmt}"
