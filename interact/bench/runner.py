"""The closed-loop benchmark runner: every (scenario, planner) pair of some suites, sequentially or in a local
process pool, with fault isolation, resume and atomically written results.

One task is one scenario run by one planner: build the scenario (``interact.sim.scenarios.make_run``) in a
temporary directory under the output, run it in closed loop (``interact.sim.engine.closed_loop``), score it
(``interact.sim.metrics.cls_score``; interPlan's lane-change-to-goal term on ``lane-change`` scenarios, which
the ``smoke`` suite consists of too), save its run log and return one flat row. Outputs in ``out_dir``:

* ``results.parquet``: one row per scenario x planner: id, suite, type, density, behaviour, seed, planner, every
  metric term and the score, the planner's per-stage step timing (``timing_<stage>_{p50,p95,max}_ms``; stage
  ``wall`` is the wall time of the whole ``plan`` call), the simulation overhead, the fallback count, the status
  (``ok`` / ``failed``) and the error traceback. A failed task scores 0 and its terms are null, never dropped.
* ``summary.json``: per planner the mean score (failures count as 0) and per-term means (over the ok rows),
  overall and per suite, density and behaviour, plus the list of failures.
* ``config.json``: the resolved planner configs, suites and ``SUITE_VERSION``, seeds, versions and hardware.
* ``logs/<planner>/<scenario_id>/run.{json,npz}``: the run log of each ok task (``interact.sim.log``).

The three result files are rewritten atomically (temporary file + ``os.replace``) after every finished task, so
an interrupted benchmark leaves consistent files that ``resume=True`` continues from.

Isolation: libsumo is one global simulation per process, so a worker process runs one task at a time, and (where
``ProcessPoolExecutor`` supports it, Python >= 3.11) each worker process runs a single task, so that a SUMO left
broken by a crash cannot poison the next task. An exception in a task becomes a failed row. A worker process
that dies (a segfault in SUMO, the OOM killer) breaks the whole pool and with it every task in flight: those are
re-run one by one, each alone in a fresh pool, and only a task that kills its worker again is recorded as failed.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from interact import __version__
from interact.planning.registry import make_planner
from interact.planning.result import Planner, PlanResult
from interact.sim.behaviours import BEHAVIOUR_CODES
from interact.sim.scenarios import DENSITY_NAMES, SUITE_VERSION, SUITES, ScenarioSpec, make_run

PlannerFactory = Callable[..., Planner]
"""Builds a planner: ``factory(name, predictor=..., seed=...)`` (``make_planner``'s signature). Must be picklable
(a module-level function) for the process pool."""

OK, FAILED = "ok", "failed"
LANE_CHANGE_TYPES = ("lane-change",)
"""Scenario types scored with interPlan's lane_changes_to_goal term."""

IDENTITY_COLUMNS = ("scenario_id", "suite", "type", "density", "behaviour", "seed", "planner")
"""The columns that name a row; the remaining columns are metrics, timings (``timing_*``, ``overhead_*``),
``fallbacks``, ``status`` and ``error``."""
_NON_METRIC = (*IDENTITY_COLUMNS, "fallbacks", "status", "error")
_TIMING_PREFIXES = ("timing_", "overhead_")


@dataclass(frozen=True)
class Task:
    """One (scenario, planner) pair; the worker looks the scenario up by ``suite`` and ``scenario_id`` (cheaper
    and more robust to pickle than the spec)."""

    suite: str
    scenario_id: str
    planner: str
    predictor: str
    out_dir: str
    factory: PlannerFactory = make_planner

    @property
    def key(self) -> tuple[str, str]:
        return self.scenario_id, self.planner


class _TimedPlanner:
    """Wraps a planner to record each step's wall time of ``plan`` and its per-stage ``timings_ms``."""

    def __init__(self, inner: Planner):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.stages: dict[str, list[float]] = {"wall": []}

    def plan(self, scene) -> PlanResult:
        t0 = time.perf_counter()
        result = self.inner.plan(scene)
        self.stages["wall"].append(1e3 * (time.perf_counter() - t0))
        for stage, ms in result.timings_ms.items():
            self.stages.setdefault(stage, []).append(float(ms))
        return result

    def columns(self) -> dict[str, float]:
        """``timing_<stage>_{p50,p95,max}_ms`` over the recorded steps."""
        out = {}
        for stage, values in self.stages.items():
            if values:
                arr = np.asarray(values)
                out[f"timing_{stage}_p50_ms"] = float(np.median(arr))
                out[f"timing_{stage}_p95_ms"] = float(np.percentile(arr, 95))
                out[f"timing_{stage}_max_ms"] = float(arr.max())
        return out


def _spec(suite: str, scenario_id: str) -> ScenarioSpec:
    return next(s for s in SUITES[suite] if s.id == scenario_id)


def _identity(task: Task) -> dict[str, Any]:
    key = _spec(task.suite, task.scenario_id).key
    return {"scenario_id": task.scenario_id, "suite": task.suite, "type": key.type,
            "density": DENSITY_NAMES[key.density], "behaviour": BEHAVIOUR_CODES[key.behaviour], "seed": key.seed,
            "planner": task.planner}


def failed_row(task: Task, error: str) -> dict[str, Any]:
    """The row of a task that did not finish: score 0, status failed, ``error`` (a traceback or a reason)."""
    return {**_identity(task), "score": 0.0, "status": FAILED, "error": error}


def run_task(task: Task) -> dict[str, Any]:
    """Run one task (module docstring) and return its row; any exception becomes a failed row."""
    # Imported here so that a spawned worker pays for the engine only when it runs a task.
    from interact.sim.engine import closed_loop
    from interact.sim.metrics import cls_score

    try:
        spec = _spec(task.suite, task.scenario_id)
        planner = _TimedPlanner(task.factory(task.planner, predictor=task.predictor, seed=spec.key.seed))
        tmp_root = Path(task.out_dir) / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=tmp_root) as tmp:
            log = closed_loop(make_run(spec, tmp), planner)
        log.save(Path(task.out_dir) / "logs" / task.planner / task.scenario_id)
        scores = cls_score(log, lane_changes=spec.key.type in LANE_CHANGE_TYPES)
        overhead = log.metadata.get("overhead_ms", {})
        return {**_identity(task), **scores, **planner.columns(),
                **{f"overhead_{k}_ms": float(v) for k, v in overhead.items()},
                "fallbacks": int(log.metadata.get("fallbacks", 0)), "status": OK, "error": None}
    except Exception:
        return failed_row(task, traceback.format_exc())


# ---------------------------------------------------------------------------------------------- outputs
def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` to a temporary file next to ``path``, then rename it over ``path`` (readers never see a
    partial file)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_json(path: Path, doc: Any) -> None:
    _atomic_write(path, lambda p: p.write_text(json.dumps(doc, indent=2, default=_plain) + "\n"))


def _columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The union of the rows' keys, in order of first appearance."""
    return list(dict.fromkeys(k for row in rows for k in row))


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """``results.parquet``: the rows with the union of their columns (missing values are null)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = _columns(rows)
    table = pa.Table.from_pydict({c: [row.get(c) for row in rows] for c in columns})
    _atomic_write(path, lambda p: pq.write_table(table, p))


def read_results(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a ``results.parquet`` (nulls of absent columns dropped per row)."""
    import pyarrow.parquet as pq

    return [{k: v for k, v in row.items() if v is not None or k == "error"}
            for row in pq.read_table(path).to_pylist()]


def metric_columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The metric columns (every term, ``multiplicative``, ``weighted`` and ``score``) of some rows."""
    return [c for c in _columns(rows) if c not in _NON_METRIC and not c.startswith(_TIMING_PREFIXES)]


def _aggregate(rows: list[dict[str, Any]], metrics: list[str]) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] == OK]
    terms = {}
    for m in metrics:
        values = [r[m] for r in ok if r.get(m) is not None]
        if values and m != "score":
            terms[m] = float(np.mean(values))
    return {"scenarios": len(rows), "failed": len(rows) - len(ok),
            "score": float(np.mean([r["score"] for r in rows])), "terms": terms}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``summary.json`` (module docstring): per planner overall and per suite / density / behaviour."""
    metrics = metric_columns(rows)
    planners: dict[str, Any] = {}
    for planner in dict.fromkeys(r["planner"] for r in rows):
        mine = [r for r in rows if r["planner"] == planner]
        doc = _aggregate(mine, metrics)
        for group in ("suite", "density", "behaviour"):
            doc[f"by_{group}"] = {value: _aggregate([r for r in mine if r[group] == value], metrics)
                                  for value in dict.fromkeys(r[group] for r in mine)}
        planners[planner] = doc
    failures = [{"scenario_id": r["scenario_id"], "planner": r["planner"], "error": r["error"]}
                for r in rows if r["status"] != OK]
    return {"suite_version": SUITE_VERSION, "planners": planners, "failures": failures}


def _plain(value: Any) -> Any:
    """JSON encoding of what ``json`` does not know: dataclasses, numpy values, paths, anything else as text."""
    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _planner_config(factory: PlannerFactory, name: str, predictor: str) -> Any:
    """The planner's resolved config (its ``config`` dataclass) or, if it has none, its type name; the seed in it is
    the factory's default; each scenario's planner gets the scenario's seed (``config.json`` ``seeds``)."""
    planner = factory(name, predictor=predictor, seed=0)
    config = getattr(planner, "config", None)
    return {"type": type(planner).__name__, "config": asdict(config) if is_dataclass(config) else config}


def make_config(suites: list[str], planners: list[str], predictor: str, tasks: list[Task], workers: int,
                limit: int | None, factory: PlannerFactory) -> dict[str, Any]:
    """``config.json`` (module docstring)."""
    import scipy
    import sumo

    return {
        "interact_version": __version__,
        "suites": suites, "suite_version": SUITE_VERSION, "limit": limit,
        "scenarios": {s: sorted({t.scenario_id for t in tasks if t.suite == s}) for s in suites},
        "seeds": {t.scenario_id: _spec(t.suite, t.scenario_id).key.seed for t in tasks},
        "planners": {p: _planner_config(factory, p, predictor) for p in planners},
        "predictor": predictor, "workers": workers,
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
                     "sumo": getattr(sumo, "__version__", None)},
        "hardware": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                     "processor": platform.processor() or platform.machine()},
    }


# ---------------------------------------------------------------------------------------------- execution
def _pool(workers: int) -> cf.ProcessPoolExecutor:
    # spawn: a fresh interpreter per worker (no forked libsumo / numba / torch state).
    kwargs: dict[str, Any] = {"max_workers": workers, "mp_context": multiprocessing.get_context("spawn")}
    if sys.version_info >= (3, 11):
        kwargs["max_tasks_per_child"] = 1
    return cf.ProcessPoolExecutor(**kwargs)


def _run_pool(tasks: list[Task], workers: int, done: Callable[[dict[str, Any]], None]) -> None:
    """Run ``tasks`` with at most ``workers`` in flight; ``done(row)`` for each (module docstring: a worker that
    dies costs only its own task, found by re-running the tasks of a broken pool alone)."""
    queue = list(tasks)
    while queue:
        in_flight: dict[cf.Future, Task] = {}
        broken: list[Task] = []
        pool = _pool(workers)
        try:
            while (queue or in_flight) and not broken:
                # Submit no more than the pool can run, so that a breaking pool takes only running tasks with it.
                while queue and len(in_flight) < workers:
                    future = pool.submit(run_task, queue[0])  # pop only once submitted: submit may raise
                    in_flight[future] = queue.pop(0)
                finished, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
                for future in finished:
                    task = in_flight.pop(future)
                    try:
                        row = future.result()
                    except cf.process.BrokenProcessPool:
                        broken.append(task)
                        continue
                    done(row)
        except cf.process.BrokenProcessPool:
            pass  # submit found the pool broken: the tasks in flight are handled below, the queue is intact
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        # A broken pool fails every task in flight, not only the one whose worker died: run each alone.
        for task in [*broken, *in_flight.values()]:
            done(_run_alone(task))


def _run_alone(task: Task) -> dict[str, Any]:
    """Run ``task`` alone in a fresh one-worker pool; if its worker dies, a failed row that says so."""
    with _pool(1) as pool:
        try:
            return pool.submit(run_task, task).result()
        except cf.process.BrokenProcessPool as exc:
            return failed_row(task, f"worker process died while running this task ({type(exc).__name__}: {exc})")


def _tasks(suites: list[str], planners: list[str], predictor: str, out_dir: Path, limit: int | None,
           factory: PlannerFactory) -> list[Task]:
    tasks: dict[tuple[str, str], Task] = {}
    for suite in suites:
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r} (known: {', '.join(SUITES)})")
        for spec in SUITES[suite][:limit]:
            for planner in planners:
                # A scenario in two suites runs once (under the first suite named).
                tasks.setdefault((spec.id, planner), Task(suite, spec.id, planner, predictor, str(out_dir), factory))
    return list(tasks.values())


def run_benchmark(suites: list[str], planners: list[str], out_dir: str | os.PathLike, predictor: str = "cv",
                  workers: int | None = None, limit: int | None = None, resume: bool = False, progress: bool = True,
                  factory: PlannerFactory = make_planner) -> dict[str, Any]:
    """Run every scenario of ``suites`` (the first ``limit`` of each) with every planner; write the outputs to
    ``out_dir`` (module docstring) and return the summary.

    ``workers``: processes of the local pool (default ``os.cpu_count()``); 0 runs the tasks sequentially in this
    process (no isolation from a crashing SUMO: for debugging and tests). ``resume``: keep the ok rows of a
    previous ``results.parquet`` in ``out_dir`` and run only the other tasks (failed ones again). ``factory``
    builds the planners (``PlannerFactory``; the seam for test planners). The results describe exactly the
    requested tasks: rows of earlier runs outside them are not kept.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    workers = (os.cpu_count() or 1) if workers is None else workers
    tasks = _tasks(suites, planners, predictor, out, limit, factory)
    order = {t.key: i for i, t in enumerate(tasks)}
    results_path = out / "results.parquet"

    rows: dict[tuple[str, str], dict[str, Any]] = {}
    if resume and results_path.exists():
        rows = {(r["scenario_id"], r["planner"]): r for r in read_results(results_path)
                if r["status"] == OK and (r["scenario_id"], r["planner"]) in order}
    todo = [t for t in tasks if t.key not in rows]
    _write_json(out / "config.json", make_config(suites, planners, predictor, tasks, workers, limit, factory))

    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), disable=not progress, desc="bench", unit="run")

    def done(row: dict[str, Any]) -> None:
        rows[(row["scenario_id"], row["planner"])] = row
        ordered = sorted(rows.values(), key=lambda r: order[(r["scenario_id"], r["planner"])])
        write_results(results_path, ordered)
        _write_json(out / "summary.json", summarize(ordered))
        bar.update(1)

    try:
        if workers == 0:
            for task in todo:
                done(run_task(task))
        elif todo:
            _run_pool(todo, workers, done)
    finally:
        bar.close()
    ordered = sorted(rows.values(), key=lambda r: order[(r["scenario_id"], r["planner"])])
    summary = summarize(ordered) if ordered else {"suite_version": SUITE_VERSION, "planners": {}, "failures": []}
    _write_json(out / "summary.json", summary)
    return summary
