"""Training data for the learned predictor: multi-agent SUMO logs at 10 Hz (``interact datagen``).

Each scenario is a suite scenario type (every type of ``interact.sim.scenarios.SUITES`` except the CI, demo and
tuning selections) re-seeded with a seed from ``DATAGEN_SEED_BASE`` upwards, disjoint from every benchmark seed (the
suites use seeds below 10 000; a test checks the disjointness). The ego drives in one of two ways, drawn per
scenario:

* ``sumo``: SUMO's own driver with varied parameters (speed factor, imperfection, lane-change eagerness), the
  expert-run setting with more spread;
* ``anchor``: the ego follows one of the planner's own anchors (``interact.planning.anchors``), a new one drawn
  every ``replan_every`` steps, tracked by the closed-loop controller and placed in SUMO (``closed_loop``), so
  SUMO's drivers react to intents like the ones the predictor will be conditioned on (cut-ins, braking,
  speeding up).

Every scenario becomes one ``interact.prediction.smart.data.TrafficLog`` shard (``train/`` or ``validation/``
by a hash of the scenario's index, so the split is by scenario) and ``manifest.json`` lists every shard with its
SHA-256, the configuration and the versions. The run is resumable: shards that exist are kept.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing
import os
import tempfile
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from interact.core.dynamics import center_xy, trajectory_from_states
from interact.core.timing import DT
from interact.core.types import AgentType, Scene, Trajectory
from interact.planning.interact_planner import InteractConfig, InteractPlanner, extend_plan, straight_on_path
from interact.planning.result import PlanResult
from interact.prediction.smart.data import TrafficLog, map_polylines
from interact.sim.engine import EgoDriver, closed_loop, expert_log
from interact.sim.log import RunLog
from interact.sim.scenarios import SELECTION_SUITES, SUITE_VERSION, SUITES, ScenarioSpec, make_run, scenario_spec
from interact.sim.sumo_map import road_map_from_net

DATAGEN_SEED_BASE = 500_000
"""First datagen seed; benchmark suites use seeds below this (checked by a test)."""
DATAGEN_VERSION = 1
EXCLUDED_SUITES = SELECTION_SUITES
"""Selections (CI, the demo, tuning), not scenario types of their own."""
SCENARIO_TYPE_SUITES = tuple(name for name in SUITES if name not in EXCLUDED_SUITES)
"""Every suite that is a scenario type: the default of ``interact datagen`` and ``interact predict-eval``."""


@dataclass(frozen=True)
class DatagenConfig:
    """What ``generate`` produces. Defaults: our choice, sized for a ~1 h CPU training run."""

    scenarios: int = 400
    """Number of scenarios (one shard each)."""
    validation_fraction: float = 0.1
    """Share of scenarios in ``validation/`` (by scenario)."""
    anchor_fraction: float = 0.5
    """Share of scenarios whose ego follows anchors; the rest use SUMO's driver with varied parameters."""
    replan_every: int = 20
    """Steps between two anchor draws of the anchor-following ego (2 s)."""
    seed: int = 0
    """Seed of the draws (ego mode, ego parameters, anchors); scenario seeds are DATAGEN_SEED_BASE + index."""
    suites: tuple[str, ...] = SCENARIO_TYPE_SUITES
    """Benchmark suites whose scenario types are re-seeded (round robin over their scenarios)."""
    start: int = 0
    """First scenario index (a later batch with other suites continues the index range of an earlier one)."""


def scenario_templates(suites: tuple[str, ...]) -> tuple[ScenarioSpec, ...]:
    """The scenarios of ``suites`` in order (selections such as ``smoke`` and ``demo`` are refused)."""
    for name in suites:
        if name not in SUITES or name in EXCLUDED_SUITES:
            known = [n for n in SUITES if n not in EXCLUDED_SUITES]
            raise ValueError(f"datagen suite {name!r} is not a scenario-type suite (known: {', '.join(known)})")
    return tuple(spec for name in suites for spec in SUITES[name])


def datagen_spec(index: int, suites: tuple[str, ...]) -> ScenarioSpec:
    """Scenario ``index``: template ``index mod #templates`` of ``suites``, seed DATAGEN_SEED_BASE + index."""
    templates = scenario_templates(suites)
    template = templates[index % len(templates)]
    return scenario_spec(replace(template.key, seed=DATAGEN_SEED_BASE + index))


def split_of(index: int, validation_fraction: float) -> str:
    """``"validation"`` or ``"train"``, from a hash of the index (stable, independent of the set size)."""
    h = int.from_bytes(hashlib.sha256(f"interact-datagen-{index}".encode()).digest()[:8], "little")
    return "validation" if h / 2**64 < validation_fraction else "train"


# ---------------------------------------------------------------------------------------------- egos
class AnchorFollower:
    """A "planner" that follows one of INTERACT's anchors (no prediction-based refinement), drawing a new one
    uniformly every ``replan_every`` steps: the ego's intents are the anchor set's (lane changes, speed
    profiles), not the best plan's."""

    name = "anchor-follower"

    def __init__(self, seed: int, replan_every: int = 20):
        self._planner = InteractPlanner(InteractConfig(use_refinement=False, seed=seed))
        self._rng = np.random.default_rng(seed)
        self._every = replan_every
        self._plan: tuple[int, np.ndarray] | None = None  # (start step, states (S+1, 7) of the followed plan)

    def plan(self, scene: Scene) -> PlanResult:
        cfg = self._planner.config
        if self._plan is None or scene.timestep - self._plan[0] >= self._every:
            result = self._planner.plan(scene)
            if result.fell_back or len(result.anchors) == 0:
                self._plan = (scene.timestep, _states_of(result.trajectory))
                return result
            k = int(self._rng.integers(len(result.anchors)))
            states = result.anchors[k]
            trajectory = extend_plan(states, _controls(states), straight_on_path(states, 200.0),
                                     cfg.output_steps + self._every, scene.vehicle, cfg.lqr)
            self._plan = (scene.timestep, _states_of(trajectory))
        start, states = self._plan
        offset = scene.timestep - start
        steps = cfg.output_steps
        tail = states[offset:offset + steps + 1]
        if len(tail) < steps + 1:  # past the stored plan (a fallback plan is only 8 s): hold its last state
            tail = np.concatenate([tail, np.repeat(tail[-1:], steps + 1 - len(tail), axis=0)])
        plan = tail[None, :cfg.anchors.horizon + 1]
        return PlanResult(trajectory_from_states(tail), 0, plan, plan, None, {}, {})


def _states_of(trajectory: Trajectory) -> np.ndarray:
    """Rear-axle states (T+1, 7) of a trajectory (steering and yaw rate 0: a trajectory does not carry them)."""
    states = np.zeros((len(trajectory.poses), 7))
    states[:, :3], states[:, 3], states[:, 4] = trajectory.poses, trajectory.speed, trajectory.acceleration
    return states


def _controls(states: np.ndarray) -> np.ndarray:
    """Acceleration and steering rate (T, 2) from consecutive states (T+1, 7)."""
    return np.stack([np.diff(states[:, 3]), np.diff(states[:, 5])], axis=-1) / DT


def _traffic_from_runlog(log: RunLog, polylines) -> TrafficLog:
    """A closed-loop ``RunLog`` as a ``TrafficLog``: the ego (rear-axle states -> centred box) in column 0."""
    ego, tracks, vehicle = log.ego, log.agents, log.vehicle
    centre = center_xy(ego, vehicle)
    heading = ego[:, 2]
    n = len(ego)

    def col(e, a):
        return np.concatenate([np.asarray(e)[:, None], np.asarray(a)[:n]], axis=1)

    return TrafficLog(
        col(centre[:, 0], tracks.x), col(centre[:, 1], tracks.y), col(heading, tracks.heading),
        col(ego[:, 3] * np.cos(heading), tracks.vx), col(ego[:, 3] * np.sin(heading), tracks.vy),
        np.concatenate([np.ones((n, 1), bool), tracks.valid[:n]], axis=1),
        np.concatenate([[int(AgentType.VEHICLE)], tracks.types]).astype(np.int8),
        np.concatenate([[vehicle.length], tracks.length]), np.concatenate([[vehicle.width], tracks.width]),
        polylines, ego=0, scenario_id=log.scenario_id, seed=log.seed,
    )


def generate_one(index: int, out_dir: str | os.PathLike, config: DatagenConfig) -> dict:
    """Scenario ``index`` -> its shard in ``out_dir/<split>/``; returns its manifest entry (existing shards are
    kept and only hashed)."""
    out_dir = Path(out_dir)
    spec = datagen_spec(index, config.suites)
    rng = np.random.default_rng([config.seed, index])
    mode = "anchor" if rng.random() < config.anchor_fraction else "sumo"
    split = split_of(index, config.validation_fraction)
    path = out_dir / split / f"{index:05d}_{spec.id}_{mode}.npz"
    if not path.exists():
        with tempfile.TemporaryDirectory(prefix="interact-datagen-") as tmp:
            run = replace(make_run(spec, tmp), end_at_goal=False)  # training logs keep the full duration
            polylines = map_polylines(road_map_from_net(run.net_path))
            if mode == "anchor":
                log = _traffic_from_runlog(closed_loop(run, AnchorFollower(int(rng.integers(2**31)),
                                                                           config.replan_every), expert=False),
                                           polylines)
            else:
                driver = EgoDriver(float(rng.uniform(0.75, 1.25)), float(rng.uniform(0.0, 0.8)),
                                   float(rng.uniform(0.5, 5.0)), float(rng.uniform(0.5, 3.0)))
                log = replace(_traffic_from_runlog(expert_log(run, driver), polylines),
                              metadata={"ego_driver": asdict(driver)})
        log = replace(log, metadata={**log.metadata, "ego_mode": mode, "index": index, "suite_id": spec.id})
        log.save(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"file": f"{split}/{path.name}", "sha256": digest, "split": split, "mode": mode, "scenario": spec.id,
            "index": index}


def _worker(args) -> dict:
    index, out_dir, config = args
    marker = Path(out_dir) / ".running" / str(index)
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.touch()  # left behind if SUMO takes the process down: names the scenario that crashed
    try:
        return generate_one(index, out_dir, config)
    except Exception:  # noqa: BLE001 - one failed scenario must not end the run; it is listed
        return {"index": index, "error": traceback.format_exc()}
    finally:
        marker.unlink(missing_ok=True)


def _run_pool(jobs: list, workers: int, out_dir: Path, done) -> None:
    """Run ``jobs`` on a spawn process pool; a worker that dies (a SUMO crash) costs only its scenario: the pool
    is restarted for the rest, and the scenarios that were running then are retried alone once, then listed."""
    # spawn: libsumo is one global simulation per process, a fork would share the parent's state.
    ctx = multiprocessing.get_context("spawn")
    running = out_dir / ".running"
    pending = list(jobs)
    while pending:
        broken: list = []
        with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            futures = {pool.submit(_worker, job): job for job in pending}
            for future in cf.as_completed(futures):
                try:
                    done(future.result())
                except cf.process.BrokenProcessPool:
                    broken.append(futures[future])
        crashed = {int(p.name) for p in running.glob("*")} if running.is_dir() else set()
        pending = [job for job in broken if job[0] not in crashed]
        for job in (job for job in broken if job[0] in crashed):
            (running / str(job[0])).unlink(missing_ok=True)
            with cf.ProcessPoolExecutor(1, mp_context=ctx) as alone:
                try:
                    done(alone.submit(_worker, job).result())
                except cf.process.BrokenProcessPool:
                    done({"index": job[0], "error": "the worker process died (SUMO crashed) twice on this scenario"})
                    (running / str(job[0])).unlink(missing_ok=True)


def generate(out_dir: str | os.PathLike, config: DatagenConfig = DatagenConfig(), workers: int = 1,
             progress: bool = True) -> dict:
    """Write ``config.scenarios`` shards under ``out_dir`` and ``manifest.json``; returns the manifest."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenario_templates(config.suites)  # unknown suites fail before any work
    jobs = [(i, str(out_dir), config) for i in range(config.start, config.start + config.scenarios)]
    entries: list[dict] = []
    bar = tqdm(total=len(jobs), desc="datagen", unit="scenario", disable=not progress)
    if workers <= 1:
        for job in jobs:
            entries.append(_worker(job))
            bar.update()
    else:
        def done(entry: dict) -> None:
            entries.append(entry)
            bar.update()

        _run_pool(jobs, workers, out_dir, done)
    bar.close()
    manifest = {"format": "interact-datagen", "version": DATAGEN_VERSION, "seed_base": DATAGEN_SEED_BASE, "dt": DT,
                "batches": [], "shards": [], "failed": []}
    previous = out_dir / "manifest.json"
    if previous.exists():  # a later batch: keep the earlier batches' entries
        manifest = json.loads(previous.read_text())
        if manifest.get("format") != "interact-datagen" or manifest.get("version") != DATAGEN_VERSION:
            raise ValueError(f"{previous}: not an interact-datagen manifest of version {DATAGEN_VERSION}")
    done = {e["index"] for e in entries}
    manifest["batches"] = [*manifest["batches"], {**asdict(config), "suites": list(config.suites),
                                                    "suite_version": SUITE_VERSION}]
    manifest["shards"] = sorted([e for e in manifest["shards"] if e["index"] not in done]
                                + [e for e in entries if "error" not in e], key=lambda e: e["index"])
    manifest["failed"] = sorted([e for e in manifest["failed"] if e["index"] not in done]
                                + [e for e in entries if "error" in e], key=lambda e: e["index"])
    tmp = out_dir / ".manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, out_dir / "manifest.json")
    return manifest
