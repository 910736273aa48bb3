"""The closed-loop benchmark runner: every (scenario, planner) pair of some suites, sequentially or in a local
process pool, with fault isolation, resume and atomically written results.

One task is one scenario run by one planner: build the scenario (``interact.sim.scenarios.make_run``) in a
temporary directory under the output, run it in closed loop (``interact.sim.engine.closed_loop``), score it
(``interact.sim.metrics.cls_score``; interPlan's lane-change-to-goal term on ``lane-change`` scenarios, which
the ``smoke`` suite consists of too), save its run log and return one flat row. In ``mode`` nonreactive the agents
replay the scenario's expert run instead (``interact.sim.replay.nonreactive_loop``); a recorded suite
``commonroad:DIR`` / ``av2:DIR`` / ``womd:DIR`` imports each recording and replays it
(``interact.sim.replay.log_replay``; planner ``log``: the recorded ego itself), reporting ``goal_reached`` and the
non-reactive caveat on its collisions (``BLIND_COLUMNS``) beside the score. Outputs in ``out_dir``:

* ``results.parquet``: one row per scenario x planner: id, suite, type, density, behaviour, seed, planner, mode, every
  metric term and the score, the planner's per-stage step timing (``timing_<stage>_{p50,p95,max}_ms``; stage
  ``wall`` is the wall time of the whole ``plan`` call), the simulation overhead, the worker's peak memory
  (``worker_peak_rss_mb``), the fallback count, the plan consistency (``plan_consistency_2s_m`` and
  ``plan_consistency_2s_p95_m``: ``interact.sim.metrics.plan_consistency``, a diagnostic, no score term; absent for
  the expert run, which has no plans), the status (``ok`` / ``failed``) and the error traceback (skipped tasks,
``SKIPPED``, only in ``summary.json``). A failed task scores
  0 and its terms are null, never dropped.
* ``summary.json``: per planner the mean score (failures count as 0) and per-term means (over the ok rows),
  overall and per suite, density and behaviour, plus the list of failures and the largest worker peak memory.
* ``config.json``: the resolved planner configs, suites and ``SUITE_VERSION``, seeds, versions and hardware.
* ``logs/<planner>/<scenario_id>/run.{json,npz}``: the run log of each ok task (``interact.sim.log``).

The three result files are rewritten atomically (temporary file + ``os.replace``) after every finished task, so
an interrupted benchmark leaves consistent files that ``resume=True`` continues from.

Isolation: libsumo is one global simulation per process, so every task runs in a fresh worker process of its own
(spawned; on Ray, a fresh Ray worker per task), and a SUMO left broken by a crash cannot poison the next task. An
exception in a task becomes a failed row; so does a worker process that dies (a segfault in SUMO, the OOM killer)
or that is killed because its task ran past the timeout: each costs its own task only. Every row also records
the peak resident memory of the process that ran it (``worker_peak_rss_mb``).
"""

from __future__ import annotations

import fcntl
import json
import math
import multiprocessing
import multiprocessing.connection as mp_connection
import os
import platform
import resource
import shutil
import signal
import tempfile
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, is_dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from interact import __version__
from interact.core.errors import OutputPathError
from interact.planning.registry import SUMO_DRIVER, make_planner
from interact.planning.result import Planner, PlanResult
from interact.sim.behaviours import BEHAVIOUR_CODES
from interact.sim.scenarios import DENSITY_NAMES, SUITE_VERSION, SUITES, ScenarioSpec, make_run

PlannerFactory = Callable[..., Planner]
"""Builds a planner: ``factory(name, predictor=..., seed=...)`` (``make_planner``'s signature). Must be picklable
(a module-level function) for the process pool."""

OK, FAILED, SKIPPED = "ok", "failed", "skipped"
"""Row statuses. A skipped task is no run: a recorded suite's file that is no planning scene (a CommonRoad map
without a planning problem, a planning problem without a map) or the ``log`` row of a recording without a recorded
ego. Its row, with the reason in ``error``, is kept out of ``results.parquet`` and the means and listed in
``summary.json``'s ``skipped``."""
LOG_PLANNER = "log"
"""``interact.sim.replay.LOG_PLANNER``: the recorded ego itself as the planner of a recorded suite's row (no
planner is built; ``interact.sim.replay.expert_replay``)."""
LANE_CHANGE_TYPES = ("lane-change",)
"""Scenario types scored with interPlan's lane_changes_to_goal term."""

REACTIVE, NONREACTIVE = "reactive", "nonreactive"
MODES = (REACTIVE, NONREACTIVE)
"""Agent modes (``run_benchmark``'s ``mode``): SUMO's drivers react to the ego (closed_loop), or every agent
replays the expert run (``interact.sim.replay.nonreactive_loop``). Recorded suites always replay their log."""
RECORDED_KINDS = ("commonroad", "av2", "womd")
"""Recorded suites ``KIND:DIR`` (``recorded_scenarios``): each CommonRoad .xml / .pb file, AV2 scenario folder or
WOMD TFRecord record in DIR is one scenario, run in log replay (``interact.sim.replay``)."""

IDENTITY_COLUMNS = ("scenario_id", "suite", "type", "density", "behaviour", "seed", "planner", "mode")
"""The columns that name a row; the remaining columns are metrics, measurements (``timing_*``, ``overhead_*``,
``worker_*``), diagnostics (``plan_consistency_*``), ``fallbacks``, ``emergency_brakes`` (steps whose plan was the
planner's emergency stop), ``status`` and ``error``."""
PLAN_CONSISTENCY_COLUMNS = ("plan_consistency_2s_m", "plan_consistency_2s_p95_m")
"""The row's ``plan_consistency`` (mean, p95 [m]) at ``PLAN_CONSISTENCY_HORIZON_S`` = 2 s."""
_NON_METRIC = (*IDENTITY_COLUMNS, "fallbacks", "emergency_brakes", "status", "error")
_TIMING_PREFIXES = ("timing_", "overhead_", "worker_")  # measured, not scored: they differ from run to run
_DIAGNOSTIC_PREFIXES = ("plan_consistency_", "collisions_")  # deterministic but no score term: kept out of the means
BLIND_COLUMNS = ("collisions_total", "collisions_blind", "collisions_blind_at_fault")
"""A replayed row's collisions with nuPlan's non-reactive caveat (``interact.sim.replay.blind_collisions``): agents
the ego touched, of them those that replayed their log blindly while the ego was off its logged path, and of those
the ones counted at fault."""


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
    mode: str = REACTIVE
    recording: str | None = None
    """The CommonRoad file / AV2 folder of a recorded suite's scenario; None for the SUMO suites."""
    reactive: bool = False
    """A recorded suite's agents brake for the ego (``interact.sim.replay.ReactiveConfig``), else they replay."""
    scratch: str | None = None
    """This benchmark run's own folder for scenario builds (``run_benchmark``: ``out_dir/tmp/<run id>``); None:
    ``out_dir/tmp``."""

    @property
    def key(self) -> tuple[str, str]:
        return self.scenario_id, self.planner


class _TimedPlanner:
    """Wraps a planner to record each step's wall time of ``plan`` and its per-stage ``timings_ms``."""

    def __init__(self, inner: Planner):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.stages: dict[str, list[float]] = {"wall": []}

    def reset(self) -> None:
        if callable(getattr(self.inner, "reset", None)):
            self.inner.reset()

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
    if task.recording is not None:  # recorded traffic: no density or behaviour to draw, the agents replay
        return {"scenario_id": task.scenario_id, "suite": task.suite, "type": task.suite.partition(":")[0],
                "density": "recorded", "behaviour": "replay", "seed": 0, "planner": task.planner,
                "mode": REACTIVE if task.reactive else NONREACTIVE}
    key = _spec(task.suite, task.scenario_id).key
    return {"scenario_id": task.scenario_id, "suite": task.suite, "type": key.type,
            "density": DENSITY_NAMES[key.density], "behaviour": BEHAVIOUR_CODES[key.behaviour], "seed": key.seed,
            "planner": task.planner, "mode": task.mode}


def _seed(task: Task) -> int:
    return 0 if task.recording is not None else _spec(task.suite, task.scenario_id).key.seed


class _Skip(Exception):
    """A task that is no run (``SKIPPED``); the message is the reason."""


def _replay_log(task: Task, planner: Planner | None):
    """The log-replay ``RunLog`` of a recorded suite's task; ``planner`` None: the recorded ego itself
    (``LOG_PLANNER``). ``_Skip`` for a file that is no planning scene and for the log row of a recording without a
    recorded ego."""
    from interact.sim.replay import NoRecordedEgo, ReactiveConfig, expert_replay, log_replay, replay_from_import

    kind = task.suite.partition(":")[0]
    if kind == "commonroad":
        from interact.io.commonroad import CommonRoadImportError, import_commonroad

        try:
            imported = import_commonroad(task.recording)
        except CommonRoadImportError as exc:
            if "not a planning scene" in exc.problem:  # the importer's wording for map-only / problem-only files
                raise _Skip(exc.problem) from None
            raise
    elif kind == "womd":
        from interact.io.womd import import_womd

        imported = import_womd(task.recording)
    else:
        from interact.io.av2 import import_av2

        imported = import_av2(task.recording)
    replay = replay_from_import(imported, task.scenario_id)
    if planner is None:
        try:
            return expert_replay(replay)
        except NoRecordedEgo as exc:
            raise _Skip(f"no log row: {exc}") from None
    return log_replay(replay, planner, reactive=ReactiveConfig() if task.reactive else None)


def failed_row(task: Task, error: str) -> dict[str, Any]:
    """The row of a task that did not finish: score 0, status failed, ``error`` (a traceback or a reason)."""
    return {**_identity(task), "score": 0.0, "status": FAILED, "error": error}


def run_task(task: Task) -> dict[str, Any]:
    """Run one task (module docstring) and return its row; any exception becomes a failed row."""
    # Imported here so that a spawned worker pays for the engine only when it runs a task.
    from interact.sim.engine import closed_loop, expert_log
    from interact.sim.metrics import PLAN_CONSISTENCY_HORIZON_S, cls_score, plan_consistency
    from interact.sim.replay import blind_collisions, goal_reached, nonreactive_loop

    try:
        # SUMO's own driver (SUMO_DRIVER) and the recorded ego (LOG_PLANNER) are no planners: their runs are the
        # expert runs, without planner timings.
        planner = None if task.planner in (SUMO_DRIVER, LOG_PLANNER) else _TimedPlanner(
            task.factory(task.planner, predictor=task.predictor, seed=_seed(task)))
        if task.recording is not None:
            log, lane_changes, obstacles, kind = _replay_log(task, planner), False, (), ""
        else:
            spec = _spec(task.suite, task.scenario_id)
            tmp_root = Path(task.scratch) if task.scratch is not None else Path(task.out_dir) / "tmp"
            tmp_root.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=tmp_root) as tmp:
                run = make_run(spec, tmp)
                # The expert run is the same in both modes: its agents are the ones a non-reactive run replays.
                log = (expert_log(run) if planner is None else
                       nonreactive_loop(run, planner) if task.mode == NONREACTIVE else closed_loop(run, planner))
            lane_changes = spec.key.type in LANE_CHANGE_TYPES
            # interPlan's "passes the obstacle" term and multiplicative set on the obstacle types.
            obstacles, kind = spec.obstacle_ids, spec.key.type
        log.save(Path(task.out_dir) / "logs" / task.planner / task.scenario_id)
        scores = cls_score(log, lane_changes=lane_changes, obstacles=obstacles, scenario_type=kind)
        goal = goal_reached(log)  # recorded scenes: reported beside the score, not part of it
        if goal is not None:
            scores["goal_reached"] = goal.score
        consistency = plan_consistency(log, PLAN_CONSISTENCY_HORIZON_S)
        diagnostics = {} if consistency is None else dict(zip(PLAN_CONSISTENCY_COLUMNS,
                                                              (consistency.mean_m, consistency.p95_m), strict=True))
        blind = blind_collisions(log)  # replayed agents: which collisions the replay's blindness may have made
        if blind is not None:
            diagnostics.update(zip(BLIND_COLUMNS, (blind.collisions, blind.blind, blind.blind_at_fault), strict=True))
        overhead = log.metadata.get("overhead_ms", {})
        return {**_identity(task), **scores, **diagnostics, **(planner.columns() if planner else {}),
                **{f"overhead_{k}_ms": float(v) for k, v in overhead.items()},
                "fallbacks": int(log.metadata.get("fallbacks", 0)),
                "emergency_brakes": int(log.metadata.get("emergency_brakes", 0)), "status": OK, "error": None}
    except _Skip as exc:
        return {**_identity(task), "score": None, "status": SKIPPED, "error": f"skipped: {exc}"}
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
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; results are meant to be shared like any new file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _current_umask() -> int:
    mask = os.umask(0o022)  # the only way to read it (before Python 3.13): set, then restore at once
    os.umask(mask)
    return mask


_UMASK = _current_umask()
"""The process's umask, read once at import (reading it sets it for a moment)."""


def _write_json(path: Path, doc: Any) -> None:
    _atomic_write(path, lambda p: p.write_text(json.dumps(doc, indent=2, default=_plain) + "\n"))


def _columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The union of the rows' keys, in order of first appearance."""
    return list(dict.fromkeys(k for row in rows for k in row))


def write_results(path: Path, rows: list[dict[str, Any]]) -> None:
    """``results.parquet``: the rows (but the skipped ones) with the union of their columns (missing values are
    null)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [row for row in rows if row["status"] != SKIPPED]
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
    return [c for c in _columns(rows)
            if c not in _NON_METRIC and not c.startswith(_TIMING_PREFIXES + _DIAGNOSTIC_PREFIXES)]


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
    """``summary.json`` (module docstring): per planner overall and per suite / density / behaviour; the skipped
    rows (``SKIPPED``) only in ``skipped``, with their reasons."""
    skipped = [{"scenario_id": r["scenario_id"], "planner": r["planner"], "reason": r["error"]}
               for r in rows if r["status"] == SKIPPED]
    rows = [r for r in rows if r["status"] != SKIPPED]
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
    peaks = [r["worker_peak_rss_mb"] for r in rows if r.get("worker_peak_rss_mb") is not None]
    return {"suite_version": SUITE_VERSION, "planners": planners, "failures": failures, "skipped": skipped,
            "worker_peak_rss_mb": max(peaks, default=None)}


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
    if name == SUMO_DRIVER:
        return {"type": "sumo-driver", "config": "SUMO's own driver as the ego: the expert run of each scenario"}
    if name == LOG_PLANNER:
        return {"type": "recorded-ego", "config": "the recorded ego's own states, not tracked (recorded suites)"}
    planner = factory(name, predictor=predictor, seed=0)
    config = getattr(planner, "config", None)
    return {"type": type(planner).__name__, "config": asdict(config) if is_dataclass(config) else config}


def make_config(suites: list[str], planners: list[str], predictor: str, tasks: list[Task], workers: int,
                limit: int | None, factory: PlannerFactory, mode: str = REACTIVE,
                reactive: bool = False) -> dict[str, Any]:
    """``config.json`` (module docstring)."""
    import scipy
    import sumo

    return {
        "interact_version": __version__,
        "suites": suites, "suite_version": SUITE_VERSION, "limit": limit,
        "scenarios": {s: sorted({t.scenario_id for t in tasks if t.suite == s}) for s in suites},
        "seeds": {t.scenario_id: _seed(t) for t in tasks},
        "planners": {p: _planner_config(factory, p, predictor) for p in planners},
        "predictor": predictor, "workers": workers,
        # Rows of recorded suites say nonreactive whatever the mode: recorded agents can only replay.
        "mode": mode,
        # Recorded suites: agents that brake for the ego along their logged paths (interact.sim.replay).
        "reactive_replay": reactive,
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
                     "sumo": getattr(sumo, "__version__", None)},
        "hardware": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                     "processor": platform.processor() or platform.machine()},
    }


# ---------------------------------------------------------------------------------------------- execution
DEFAULT_TIMEOUT_S = 900.0
"""Wall-time limit [s] of one task in a worker process (``run_benchmark``'s ``timeout``): a 20 s lane change takes
about 10 s with INTERACT on this machine, so only a hung task reaches it."""


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MB] (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_measured(task: Task) -> dict[str, Any]:
    """``run_task``'s row plus ``worker_peak_rss_mb``, the peak resident memory [MB] of the process that ran it: a
    worker process runs one task, so this is the task's own peak (with ``workers=0``, the benchmark process's)."""
    row = run_task(task)
    row["worker_peak_rss_mb"] = peak_rss_mb()
    return row


def _worker(task: Task, conn: Connection) -> None:
    """Body of a worker process: run ``task`` and send its row to the parent."""
    conn.send(run_measured(task))
    conn.close()


def died_reason(detail: str) -> str:
    """The error of a task whose worker process died."""
    return f"worker process died while running this task ({detail})"


def timeout_reason(timeout: float) -> str:
    """The error of a task that ran past ``timeout`` [s] and was killed."""
    return f"timed out: still running after {timeout:g} s (timeout), its worker process was killed"


def _exit_detail(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


@dataclass(frozen=True)
class _Running:
    """A task running in its worker ``process``; its row arrives on ``conn``; killed at ``deadline`` (monotonic
    clock [s])."""

    task: Task
    process: multiprocessing.process.BaseProcess
    conn: Connection
    deadline: float


def _start_ignoring_interrupts(process: multiprocessing.process.BaseProcess) -> None:
    """Start ``process`` with SIGINT ignored (inherited through the spawn's exec): Ctrl-C reaches the whole
    foreground process group, and the benchmark process alone handles it (it kills its workers and saves what
    finished), instead of every worker printing a KeyboardInterrupt traceback."""
    if threading.current_thread() is not threading.main_thread():  # signal handlers are the main thread's only
        process.start()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        process.start()
    finally:
        signal.signal(signal.SIGINT, previous)


def _run_pool(tasks: list[Task], workers: int, done: Callable[[dict[str, Any]], None],
              timeout: float = DEFAULT_TIMEOUT_S) -> None:
    """Run each task in a fresh worker process, at most ``workers`` at a time; ``done(row)`` for each as it ends.

    A fresh process per task (spawned: no forked libsumo / numba / torch state) means a SUMO left broken by one
    task cannot poison the next. A worker that dies without sending its row (a segfault in SUMO, the OOM killer)
    or still runs after ``timeout`` [s] (it is then killed) gives its task a failed row that says so; the other
    tasks never notice.
    """
    ctx = multiprocessing.get_context("spawn")
    queue = list(tasks)
    running: list[_Running] = []
    rows: dict[tuple[str, str], dict[str, Any]] = {}  # rows received from processes that have not exited yet
    closed: set[tuple[str, str]] = set()  # tasks whose pipe is at its end (row received or the worker gone)

    def receive(r: _Running) -> None:
        if r.task.key not in closed and r.conn.poll():
            try:
                rows[r.task.key] = r.conn.recv()
            except EOFError:
                pass  # the worker ended without a row
            closed.add(r.task.key)

    def finish(r: _Running, row: dict[str, Any]) -> None:
        r.conn.close()
        running.remove(r)
        closed.discard(r.task.key)
        rows.pop(r.task.key, None)
        done(row)

    try:
        while queue or running:
            while queue and len(running) < workers:
                task = queue.pop(0)
                conn, child_conn = ctx.Pipe(duplex=False)
                process = ctx.Process(target=_worker, args=(task, child_conn), name=f"bench {task.scenario_id}")
                _start_ignoring_interrupts(process)
                child_conn.close()  # the worker holds the sending end: EOF here once it is gone
                running.append(_Running(task, process, conn, time.monotonic() + timeout))
            waiting = [r.conn for r in running if r.task.key not in closed] + [r.process.sentinel for r in running]
            mp_connection.wait(waiting, timeout=max(0.0, min(r.deadline for r in running) - time.monotonic()))
            for r in list(running):
                receive(r)
                if not r.process.is_alive():
                    r.process.join()
                    receive(r)  # a row sent just before the exit
                    row = rows.get(r.task.key) or failed_row(r.task, died_reason(_exit_detail(r.process.exitcode)))
                    finish(r, row)
                elif time.monotonic() >= r.deadline:
                    r.process.kill()
                    r.process.join()
                    # A row that came before the deadline counts (the worker hung on its way out).
                    finish(r, rows.get(r.task.key) or failed_row(r.task, timeout_reason(timeout)))
    finally:
        for r in running:  # an interrupted benchmark leaves no workers behind
            r.process.kill()
            r.process.join()
            r.conn.close()


def recorded_scenarios(suite: str) -> list[tuple[str, Path]]:
    """The (scenario id, path) of each scenario of a recorded suite ``KIND:DIR`` (``RECORDED_KINDS``), by id:
    ``commonroad:DIR`` every ``*.xml`` / ``*.pb`` in DIR, a 2024 protobuf scenario's three files as one, its
    scenario file (id: the XML's stem, the .pb's name; ``scenario_paths``), ``av2:DIR`` every
    folder in DIR holding a ``scenario_*.parquet`` (id: the folder's name; DIR itself if it is one), ``womd:DIR`` every
    record of every ``*.tfrecord`` in DIR (id: the file's stem, ``-INDEX`` where it holds several).
    ``ValueError`` if there are none."""
    kind, _, folder = suite.partition(":")
    if kind not in RECORDED_KINDS or not folder:
        raise ValueError(f"unknown suite {suite!r} (known: {', '.join(SUITES)}, "
                         f"{', '.join(k + ':DIR' for k in RECORDED_KINDS)})")
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"suite {suite!r}: {root} is not a directory")
    if kind == "commonroad":  # a .pb beside its .xml twin gets its own id; a 2024 protobuf scenario is one row
        from interact.io.commonroad import scenario_paths

        found = [(path.stem if path.suffix == ".xml" else path.name, path) for path in scenario_paths(root)]
    elif kind == "womd":  # one scenario per record: FILE.tfrecord:INDEX
        from interact.io.womd import read_records

        found = []
        for path in root.glob("*.tfrecord*"):
            count = len(read_records(path))
            found += [(path.stem if count == 1 else f"{path.stem}-{i}", Path(f"{path}:{i}")) for i in range(count)]
    else:
        dirs = [root] if any(root.glob("scenario_*.parquet")) else [
            d for d in root.iterdir() if d.is_dir() and any(d.glob("scenario_*.parquet"))]
        found = [(d.name, d) for d in dirs]
    if not found:
        what = {"commonroad": "*.xml / *.pb files", "womd": "*.tfrecord files"}.get(
            kind, "scenario folders (with a scenario_*.parquet)")
        raise ValueError(f"suite {suite!r}: no {what} in {root}")
    return sorted(found)


def _tasks(suites: list[str], planners: list[str], predictor: str, out_dir: Path, limit: int | None,
           factory: PlannerFactory, mode: str = REACTIVE, reactive: bool = False) -> list[Task]:
    tasks: dict[tuple[str, str], Task] = {}
    for suite in suites:
        if suite in SUITES:
            scenarios = [(spec.id, None) for spec in SUITES[suite][:limit]]
            if LOG_PLANNER in planners:
                raise ValueError(f"planner {LOG_PLANNER!r} is a recording's ego: suite {suite!r} is simulated (its "
                                 f"expert run is SUMO's driver, planner {SUMO_DRIVER!r})")
        else:
            scenarios = [(sid, str(path)) for sid, path in recorded_scenarios(suite)[:limit]]
            if SUMO_DRIVER in planners:
                raise ValueError(f"planner {SUMO_DRIVER!r} is SUMO's driver: suite {suite!r} is recorded traffic "
                                 "without SUMO (its recorded ego is the progress reference)")
        for scenario_id, recording in scenarios:
            for planner in planners:
                # A scenario in two suites runs once (under the first suite named).
                tasks.setdefault((scenario_id, planner), Task(suite, scenario_id, planner, predictor, str(out_dir),
                                                              factory, mode, recording,
                                                              reactive and recording is not None))
    return list(tasks.values())


BENCH_OUTPUTS = ("results.parquet", "summary.json", "config.json", "logs", "tmp", "videos", "report.html",
                 "report_files")
"""What a benchmark (and the report / videos made from it) writes into its output folder: an earlier run's, when
present, are refused without ``resume`` and removed first with ``overwrite``."""
LOCK_FILE = ".interact-bench.lock"
"""The output folder's lock (``fcntl.flock``, held while a benchmark runs; the kernel releases it when the process
ends, even by ``kill -9``); the file holds the holder's pid and start time."""


def _lock_output(out: Path) -> Any:
    """Take ``out``'s lock (``LOCK_FILE``) or raise ``OutputPathError`` naming the run that holds it. Returns the
    open lock file: the lock lasts until it is closed (or the process ends)."""
    path = out / LOCK_FILE
    try:
        fh = open(path, "a+")  # noqa: SIM115 - held open for the whole run
    except OSError as exc:
        raise OutputPathError(out, f"cannot be written ({exc.strerror or exc})") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read().strip() or "another process"
        fh.close()
        raise OutputPathError(out, f"is in use by another interact bench run ({holder}); wait for it or choose "
                                   "another --out") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()} on {platform.node()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    fh.flush()
    return fh


def _prepare_output(out: Path, resume: bool, overwrite: bool) -> tuple[bool, Any]:
    """Create and lock ``out``; refuse an earlier run's outputs unless ``resume`` (kept) or ``overwrite`` (removed).
    Returns whether ``out`` was created and the lock file."""
    if out.exists() and not out.is_dir():
        raise OutputPathError(out, "is a file, not a folder")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(out, f"cannot be created ({exc.strerror or exc})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputPathError(out, "is not writable")
    lock = _lock_output(out)
    try:
        earlier = [name for name in BENCH_OUTPUTS if name != "tmp" and (out / name).exists()]
        if earlier and not resume:
            if not overwrite:
                raise OutputPathError(out, f"holds an earlier benchmark's results ({', '.join(earlier)}): pass "
                                           "--resume to continue it or --overwrite to replace it")
            for name in BENCH_OUTPUTS:
                target = out / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
        # Scratch folders left by a run that was killed: nobody else can be using them while we hold the lock.
        shutil.rmtree(out / "tmp", ignore_errors=True)
    except BaseException:
        lock.close()
        raise
    return created, lock


def run_benchmark(suites: list[str], planners: list[str], out_dir: str | os.PathLike, predictor: str = "cv",
                  workers: int | None = None, limit: int | None = None, resume: bool = False, progress: bool = True,
                  factory: PlannerFactory = make_planner, timeout: float = DEFAULT_TIMEOUT_S,
                  ray_address: str | None = None, mode: str = REACTIVE, overwrite: bool = False,
                  reactive: bool = False) -> dict[str, Any]:
    """Run every scenario of ``suites`` (the first ``limit`` of each) with every planner; write the outputs to
    ``out_dir`` (module docstring) and return the summary.

    ``workers``: processes of the local pool (default ``os.cpu_count()``), one fresh process per task (``_run_pool``);
    0 runs the tasks sequentially in this process (no isolation from a crashing SUMO and no timeout: for debugging
    and tests). ``timeout`` [s]: a task still running after it is killed and recorded as failed. ``ray_address``:
    run the tasks on Ray instead (``interact.bench.ray_runner``; ``"local"`` starts a local instance with
    ``workers`` CPUs), with the same rows. ``resume``: keep the ok rows of a previous ``results.parquet`` in
    ``out_dir`` and run only the other tasks (failed ones again). ``factory`` builds the planners
    (``PlannerFactory``; the seam for test planners); the planner ``SUMO_DRIVER`` is SUMO's own driver, never
    built. The results describe exactly the requested tasks: rows of earlier runs outside them are not kept.
    ``mode`` (``MODES``): reactive SUMO agents or non-reactive ones that replay the expert run; suites ``KIND:DIR``
    (``recorded_scenarios``) are recorded traffic, replayed: blindly, or with ``reactive`` by agents that brake for
    the ego along their logged paths (``interact.sim.replay.ReactiveConfig``; rows of mode reactive). Each row and
    ``config.json`` record the mode. Planner ``LOG_PLANNER`` (recorded suites only) scores the recorded ego itself;
    a recording without one, or a file that is no planning scene, gives a skipped row (``SKIPPED``).

    The output folder is locked for the run (``LOCK_FILE``): a second benchmark into it is refused with
    ``OutputPathError``. A folder holding an earlier run's outputs (``BENCH_OUTPUTS``) is refused too, unless
    ``resume`` continues it or ``overwrite`` removes them first. Scenario builds go to this run's own scratch
    folder (``out_dir/tmp/<run id>``), removed at its end. Result files get the usual permissions (0666 less the
    umask).

    Bad arguments (an unknown suite or planner, ``workers`` < 0, ``timeout`` not finite and > 0, ``limit`` < 1, Ray
    not installed) raise ``ValueError`` before anything is written, an unusable ``out_dir`` ``OutputPathError``; a
    benchmark that fails before its first row leaves no ``out_dir`` it created, and none leaves its scenario builds
    behind.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 0 or not (timeout > 0 and math.isfinite(timeout)):
        raise ValueError(f"workers ({workers}) must be >= 0 and timeout ({timeout} s) finite and > 0")
    if limit is not None and limit < 1:  # a negative limit sliced from the end: -1 ran 2 of 3 scenarios
        raise ValueError(f"limit ({limit}) must be >= 1 (or None: every scenario)")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")
    if ray_address is not None:
        from interact.bench.ray_runner import import_ray, run_ray

        import_ray()  # fails early, with the install hint, if Ray is missing
    scratch = out / "tmp" / f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tasks = [replace(t, scratch=str(scratch))
             for t in _tasks(suites, planners, predictor, out, limit, factory, mode, reactive)]
    # Resolving the planners' configs builds each planner once: an unknown name fails here, before any output.
    config = make_config(suites, planners, predictor, tasks, workers, limit, factory, mode, reactive)
    config["executor"] = {"kind": "sequential" if workers == 0 and ray_address is None else
                          "ray" if ray_address is not None else "process-pool",
                          "ray_address": ray_address, "timeout_s": timeout}
    order = {t.key: i for i, t in enumerate(tasks)}
    results_path = out / "results.parquet"
    created, lock = _prepare_output(out, resume, overwrite)

    try:
        rows: dict[tuple[str, str], dict[str, Any]] = {}
        if resume and results_path.exists():
            modes = {t.key: _identity(t)["mode"] for t in tasks}  # a row of the other mode is not finished work
            rows = {(r["scenario_id"], r["planner"]): r for r in read_results(results_path)
                    if r["status"] == OK and r.get("mode", REACTIVE) == modes.get((r["scenario_id"], r["planner"]))}
        todo = [t for t in tasks if t.key not in rows]
        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), disable=not progress, desc="bench", unit="run")

        def done(row: dict[str, Any]) -> None:
            rows[(row["scenario_id"], row["planner"])] = row
            ordered = sorted(rows.values(), key=lambda r: order[(r["scenario_id"], r["planner"])])
            write_results(results_path, ordered)
            _write_json(out / "summary.json", summarize(ordered))
            bar.update(1)

        try:
            _write_json(out / "config.json", config)
            if ray_address is not None:
                if todo:
                    run_ray(todo, max(workers, 1), done, timeout, ray_address)
            elif workers == 0:
                for task in todo:
                    done(run_measured(task))
            elif todo:
                _run_pool(todo, workers, done, timeout)
        except BaseException:
            if created and not results_path.exists():
                lock.close()
                shutil.rmtree(out, ignore_errors=True)
            raise
        finally:
            bar.close()
            # This run's scenario builds only (workers that were killed leave theirs behind); the folder above it
            # goes when empty.
            shutil.rmtree(scratch, ignore_errors=True)
            try:
                (out / "tmp").rmdir()
            except OSError:
                pass
        ordered = sorted(rows.values(), key=lambda r: order[(r["scenario_id"], r["planner"])])
        summary = summarize(ordered) if ordered else {"suite_version": SUITE_VERSION, "planners": {}, "failures": []}
        _write_json(out / "summary.json", summary)
        return summary
    finally:
        lock.close()
