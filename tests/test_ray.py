"""The Ray executor (``interact bench --ray``) gives the process pool's rows, on a local Ray instance with 2 CPUs."""

from __future__ import annotations

import pytest

from interact.bench.runner import FAILED, OK, read_results, run_benchmark
from interact.planning.registry import make_planner
from interact.sim.scenarios import SUITES

pytest.importorskip("ray", reason="Ray is not installed (optional extra: pip install -e .[ray])")

RUN = {"suites": ["smoke"], "planners": ["pdm-closed", "idm"], "limit": 2, "workers": 2, "progress": False}


def _comparable(rows):
    """Rows without the measured columns (timings, memory: they differ from run to run)."""
    return [{k: v for k, v in r.items() if not k.startswith(("timing_", "overhead_", "worker_"))} for r in rows]


def test_ray_rows_equal_the_process_pool_rows(tmp_path):
    run_benchmark(out_dir=tmp_path / "pool", **RUN)
    summary = run_benchmark(out_dir=tmp_path / "ray", ray_address="local", **RUN)
    pool, ray = (read_results(tmp_path / name / "results.parquet") for name in ("pool", "ray"))
    assert len(ray) == 4 and all(r["status"] == OK for r in ray)
    assert _comparable(ray) == _comparable(pool)
    assert [r["scenario_id"] for r in ray[::2]] == [s.id for s in SUITES["smoke"][:2]]
    assert all(r["worker_peak_rss_mb"] > 0 for r in ray)
    assert summary["planners"]["idm"]["failed"] == 0
    for row in ray:
        assert (tmp_path / "ray" / "logs" / row["planner"] / row["scenario_id"] / "run.json").exists()
    assert not (tmp_path / "ray" / "tmp").exists()



def faulty_factory(name, predictor="cv", seed=0):
    """The second smoke scenario's planner kills its worker, the third's hangs; the first is PDM-Closed."""
    from test_bench import _Hanging, _Killed

    faults = {SUITES["smoke"][1].key.seed: _Killed, SUITES["smoke"][2].key.seed: _Hanging}
    return faults[seed]() if seed in faults else make_planner(name, predictor=predictor, seed=seed)


def test_killed_and_timed_out_ray_tasks_cost_their_scenarios_only(tmp_path):
    run_benchmark(out_dir=tmp_path, ray_address="local", factory=faulty_factory, timeout=30.0,
                  **{**RUN, "planners": ["pdm-closed"], "limit": 3})
    good, killed, hung = read_results(tmp_path / "results.parquet")
    assert good["status"] == OK and good["score"] > 0, good["error"]
    assert killed["status"] == hung["status"] == FAILED and killed["score"] == hung["score"] == 0.0
    assert "worker process died while running this task (WorkerCrashedError" in killed["error"]
    assert hung["error"].startswith("timed out: still running after 30 s")
