"""``interact scenarios``: list the benchmark's scenarios and export a scenario's first frame as a scene file.

The exported scene is exactly what ``interact.sim.engine.closed_loop`` hands the planner at step 0 (SUMO has
inserted the traffic; the agents have one step of history), captured by running one closed-loop step with a
constant-speed planner, and written with ``interact.core.scene_file`` (docs/scene-format.md), so that
``interact plan`` can plan it.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

from interact.bench.sim_overhead import ConstantSpeedPlanner
from interact.core.types import Scene
from interact.planning.result import PlanResult
from interact.sim.behaviours import BEHAVIOUR_CODES
from interact.sim.scenarios import DENSITY_NAMES, SUITE_VERSION, SUITES, ScenarioSpec, make_run, scenario_spec


def scenario_rows(suite: str | None = None) -> list[dict[str, Any]]:
    """One row per scenario of ``suite`` (default: every suite, in ``SUITES`` order): suite, id, type, density,
    behaviour, goal lanes, seed, duration [s]. ``ValueError`` for an unknown suite."""
    if suite is not None and suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r} (known: {', '.join(SUITES)})")
    rows = []
    for name in [suite] if suite is not None else list(SUITES):
        for spec in SUITES[name]:
            k = spec.key
            rows.append({"suite": name, "id": spec.id, "type": k.type, "density": DENSITY_NAMES[k.density],
                         "behaviour": BEHAVIOUR_CODES[k.behaviour], "goal_lanes": k.goal_lanes, "seed": k.seed,
                         "duration_s": k.duration})
    return rows


def find_spec(scenario_id: str) -> ScenarioSpec:
    """The spec of a scenario id: a suite's scenario, or any id that follows the grammar
    (``interact.sim.scenarios.parse_scenario_id``; its ``ValueError`` names the id)."""
    for specs in SUITES.values():
        for spec in specs:
            if spec.id == scenario_id:
                return spec
    return scenario_spec(scenario_id)


@dataclasses.dataclass
class _FirstScene:
    """A planner that keeps the first scene it is given (and drives on at constant speed)."""

    name: str = "first-scene"
    scene: Scene | None = None

    def plan(self, scene: Scene) -> PlanResult:
        if self.scene is None:
            self.scene = scene
        return ConstantSpeedPlanner().plan(scene)


def first_scene(spec: ScenarioSpec) -> Scene:
    """The scene the planner sees at step 0 of ``spec`` in closed loop (module docstring), with metadata naming
    the scenario."""
    from interact.sim.engine import closed_loop

    capture = _FirstScene()
    with tempfile.TemporaryDirectory(prefix="interact-export-") as tmp:
        closed_loop(dataclasses.replace(make_run(spec, tmp), steps=1), capture, expert=False)
    assert capture.scene is not None  # closed_loop plans at least once for steps >= 1
    metadata = {**capture.scene.metadata, "source": "sumo", "scenario_id": spec.id, "suite_version": SUITE_VERSION}
    return dataclasses.replace(capture.scene, metadata=metadata)


def export_scene(scenario_id: str, path: str | os.PathLike) -> Path:
    """Write the first frame of ``scenario_id`` (``find_spec``) as a validated scene file; returns its JSON path."""
    return first_scene(find_spec(scenario_id)).validate().save(path)
