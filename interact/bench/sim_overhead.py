"""The closed loop's simulation overhead per step at a given traffic size (``interact bench-sim``).

The overhead is what ``interact.sim.engine.closed_loop`` spends per step outside ``planner.plan``: the SUMO
step with reading back every vehicle's box, the behaviour hook, the agent history and ``Scene`` construction,
and one step of the LQR tracker (``closed_loop``'s ``metadata['overhead_ms']``). The planner is a trivial
constant-speed one, so the measurement does not depend on any planner.

The traffic is ``vehicles`` SUMO-driven cars on a straight ``BENCH_LANES``-lane road long enough that none
leaves it during the run, ``BENCH_SPACING`` m apart (front bumper to front bumper) in every lane, with the ego in
the middle of the second lane; every other car is cautious, so the behaviour hook has work to do. Performance
budget (../shared/design/ARCHITECTURE.md): ``OVERHEAD_BUDGET_MS`` per step at 100 vehicles.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from interact.core.types import Scene, Trajectory, VehicleParams
from interact.planning.result import PlanResult

OVERHEAD_BUDGET_MS = 5.0
"""Simulation overhead budget [ms per step] at 100 vehicles (ARCHITECTURE.md, Performance budgets)."""
BENCH_LANES = 4
BENCH_SPACING = 30.0
"""Front-to-front distance [m] of consecutive cars in a lane (25.5 m bumper gap for 4.5 m cars)."""
BENCH_SPEED = 13.0
"""Departure speed of every car and the ego's constant speed [m/s]; the road's limit is ``BENCH_SPEED_LIMIT``."""
BENCH_SPEED_LIMIT = 16.67
WARMUP_STEPS = 5
"""Steps of a first, unmeasured run in the same process (numba kernels of the tracker load or compile there)."""
PLAN_STEPS = 80


@dataclass(frozen=True)
class ConstantSpeedPlanner:
    """Straight ahead along the ego's heading at its current speed for ``PLAN_STEPS`` steps of DT: a planner that
    costs next to nothing, so that a closed loop with it measures the simulation alone."""

    name: str = "constant-speed"

    def plan(self, scene: Scene) -> PlanResult:
        ego = scene.ego
        t = np.arange(PLAN_STEPS + 1) * 0.1
        poses = np.stack([ego.x + ego.speed * t * math.cos(ego.heading), ego.y + ego.speed * t * math.sin(ego.heading),
                          np.full_like(t, ego.heading)], axis=-1)
        traj = Trajectory(poses, np.full_like(t, ego.speed), np.zeros_like(t))
        states = np.zeros((1, PLAN_STEPS + 1, 7))
        return PlanResult(traj, 0, states, states, None, {}, {})


def crowded_run(vehicles: int, steps: int, out_dir: str | Path, seed: int = 0):
    """A ``ScenarioRun`` of ``steps`` steps with ``vehicles`` SUMO cars (module docstring) built in ``out_dir``."""
    from interact.sim.behaviours import ASSERTIVE, CAUTIOUS, behaviour_vtype
    from interact.sim.engine import EgoStart, ScenarioRun, VehicleSpec, VehicleTypeSpec
    from interact.sim.network import EdgeSpec, NetworkSpec, NodeSpec, build_network

    if vehicles < 1 or steps < 1:
        raise ValueError(f"vehicles ({vehicles}) and steps ({steps}) must be >= 1")
    per_lane = math.ceil((vehicles + 1) / BENCH_LANES)  # + 1: the ego takes one slot
    platoon = per_lane * BENCH_SPACING
    # The front car must not reach the road's end within the run even at the speed limit (+ 10 % speed factor).
    length = platoon + 1.1 * BENCH_SPEED_LIMIT * steps * 0.1 + 100.0
    net = NetworkSpec("bench_sim", (NodeSpec("start", 0.0, 0.0), NodeSpec("end", length, 0.0)),
                      (EdgeSpec("road", "start", "end", BENCH_LANES, 3.5, BENCH_SPEED_LIMIT),))
    ego_lane, ego_slot = 1, per_lane // 2
    base = VehicleTypeSpec()
    traffic = []
    for lane in range(BENCH_LANES):
        for k in range(per_lane):
            if (lane, k) == (ego_lane, ego_slot) or len(traffic) == vehicles:
                continue
            mode = CAUTIOUS if len(traffic) % 2 else ASSERTIVE
            traffic.append(VehicleSpec(f"car_{lane}_{k}", ("road",), lane, (k + 1) * BENCH_SPACING, BENCH_SPEED,
                                       vtype=behaviour_vtype(mode, base)))
    vehicle = VehicleParams()
    # Rear axle of the ego such that its front bumper is at its slot's position.
    start = EgoStart(f"road_{ego_lane}", (ego_slot + 1) * BENCH_SPACING - vehicle.front_length, BENCH_SPEED)
    return ScenarioRun(build_network(net, out_dir), tuple(traffic), start, (f"road_{ego_lane}",), steps, seed=seed,
                       vehicle=vehicle, scenario_id=f"bench-sim-v{vehicles}")


def measure_sim_overhead(vehicles: int = 100, steps: int = 200, seed: int = 0) -> dict:
    """Run the crowded scenario in closed loop with ``ConstantSpeedPlanner`` -> the overhead per step [ms] (p50,
    p95, max over ``steps``; wall clock, so a loaded machine inflates the tail), the agents in the scene per step
    (mean, min), the whole run's wall time [s] and CPU time per step [ms] (the run includes the network build and
    the map extraction; CPU time does not count waiting for a core), peak RSS [MB] and the budget. A short run
    first warms up the process (``WARMUP_STEPS``)."""
    from interact.bench.runner import peak_rss_mb
    from interact.sim.engine import closed_loop

    planner = ConstantSpeedPlanner()
    with tempfile.TemporaryDirectory(prefix="interact-bench-sim-") as tmp:
        closed_loop(crowded_run(vehicles, WARMUP_STEPS, Path(tmp) / "warmup", seed), planner, expert=False)
        run = crowded_run(vehicles, steps, Path(tmp) / "run", seed)
        t0, c0 = time.perf_counter(), time.process_time()
        log = closed_loop(run, planner, expert=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    agents = log.agents.valid.sum(axis=1)
    overhead = log.metadata["overhead_ms"]
    return {
        "vehicles": vehicles, "steps": steps, "agents_mean": float(agents.mean()), "agents_min": int(agents.min()),
        "overhead_p50_ms": overhead["p50"], "overhead_p95_ms": overhead["p95"], "overhead_max_ms": overhead["max"],
        "run_wall_s": wall, "run_cpu_ms_per_step": 1e3 * cpu / steps, "peak_rss_mb": peak_rss_mb(),
        "budget_ms": OVERHEAD_BUDGET_MS, "within_budget": overhead["p50"] <= OVERHEAD_BUDGET_MS,
    }
