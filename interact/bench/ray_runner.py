"""The Ray executor of the benchmark runner (``interact bench --ray [ADDRESS]``; optional extra ``[ray]``).

The same tasks as the local process pool (``interact.bench.runner._run_pool``) with the same rows: each task runs
``runner.run_measured`` as a Ray task in a fresh Ray worker process (``max_calls=1``: libsumo is one global
simulation per process), with one CPU, and is never retried (a task that kills its worker once is recorded as
failed, as in the pool). A task still running after ``timeout`` is cancelled with its worker killed.

``address`` ``"local"`` (``LOCAL``, Ray's own name for it) starts a local Ray instance with ``workers`` CPUs;
any other address connects to that cluster (``ray.init(address=...)``, e.g. ``"auto"`` or ``"ray://host:10001"``).
A local instance's workers get this process's import path (``sys.path``). Ray already initialised in this process
(``ray.init`` called by the caller) is used as it is. On a cluster every node needs this package (and any custom
planner factory) installed, and the output directory must be one all nodes share: the workers write the run logs
there.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

from interact.bench.runner import Task, died_reason, failed_row, run_measured, timeout_reason

LOCAL = "local"
INSTALL_HINT = "pip install -e .[ray]"


def import_ray():
    """The ``ray`` module; ``ValueError`` saying how to install it where it is missing."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError(f"--ray needs Ray, which is not installed ({exc}); install it with: {INSTALL_HINT}") from None
    return ray


def run_ray(tasks: list[Task], workers: int, done: Callable[[dict[str, Any]], None], timeout: float,
            address: str = LOCAL) -> None:
    """Run ``tasks`` on Ray (module docstring); ``done(row)`` for each as it finishes. At most as many tasks are
    submitted as there are CPUs (``workers`` locally, the cluster's otherwise), so that a task's ``timeout`` [s]
    counts from about when it starts."""
    ray = import_ray()
    in_flight: dict[Any, tuple[Task, float]] = {}  # object ref -> task, deadline (monotonic clock [s])
    started = not ray.is_initialized()
    if started:
        if address == LOCAL:
            # The workers get this process's import path, as the pool's spawned workers do: a planner factory
            # importable here (a test's, a script's) is importable there.
            path = os.pathsep.join(p for p in sys.path if p)
            ray.init(address=LOCAL, num_cpus=workers, include_dashboard=False,
                     runtime_env={"env_vars": {"PYTHONPATH": path}})
        else:
            ray.init(address=address)
    try:
        capacity = workers if started and address == LOCAL else max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(run_measured)
        queue = list(tasks)
        while queue or in_flight:
            while queue and len(in_flight) < capacity:
                task = queue.pop(0)
                in_flight[remote.remote(task)] = (task, time.monotonic() + timeout)
            wait_s = max(0.0, min(deadline for _, deadline in in_flight.values()) - time.monotonic())
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=wait_s)
            for ref in ready:
                task, _ = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    # The worker died (WorkerCrashedError: a segfault, the OOM killer) or Ray lost the task.
                    first = (str(exc).strip().splitlines() or [""])[0]
                    row = failed_row(task, died_reason(f"{type(exc).__name__}: {first}"))
                done(row)
            now = time.monotonic()
            for ref, (task, deadline) in list(in_flight.items()):
                if now >= deadline:
                    ray.cancel(ref, force=True)
                    del in_flight[ref]
                    done(failed_row(task, timeout_reason(timeout)))
    finally:
        for ref in in_flight:  # an interrupted benchmark leaves no tasks running on the cluster
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
