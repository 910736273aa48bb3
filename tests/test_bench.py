"""The benchmark runner (``interact.bench.runner``) on the first two ``smoke`` scenarios with PDM-Closed."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from interact.bench.runner import FAILED, OK, read_results, run_benchmark
from interact.planning.registry import make_planner
from interact.sim.log import RunLog
from interact.sim.metrics import MULTIPLICATIVE, WEIGHTS
from interact.sim.scenarios import SUITES

FAILING_SEED = SUITES["smoke"][1].key.seed
"""The second smoke scenario: the test planners below break on it only."""
RUN = {"suites": ["smoke"], "planners": ["pdm-closed"], "limit": 2, "progress": False}


class _Raising:
    name = "pdm-closed"

    def plan(self, scene):
        raise RuntimeError("planner crashed on purpose")


class _Dying:
    name = "pdm-closed"

    def plan(self, scene):
        os._exit(3)  # like a segfault in SUMO: the worker process is gone without a Python exception


class _Killed:
    name = "pdm-closed"

    def plan(self, scene):
        os.kill(os.getpid(), signal.SIGKILL)  # like the OOM killer


class _Hanging:
    name = "pdm-closed"

    def plan(self, scene):
        time.sleep(3600)


# Module-level factories: the process pool pickles them by name.
def raising_factory(name, predictor="cv", seed=0):
    return _Raising() if seed == FAILING_SEED else make_planner(name, predictor=predictor, seed=seed)


def dying_factory(name, predictor="cv", seed=0):
    return _Dying() if seed == FAILING_SEED else make_planner(name, predictor=predictor, seed=seed)


def killed_factory(name, predictor="cv", seed=0):
    return _Killed() if seed == FAILING_SEED else make_planner(name, predictor=predictor, seed=seed)


def hanging_factory(name, predictor="cv", seed=0):
    return _Hanging() if seed == FAILING_SEED else make_planner(name, predictor=predictor, seed=seed)


def _comparable(rows):
    """Rows without the measured columns (timings, memory: they differ from run to run)."""
    return [{k: v for k, v in r.items() if not k.startswith(("timing_", "overhead_", "worker_"))} for r in rows]


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    summary = run_benchmark(workers=0, out_dir=out, **RUN)
    return out, summary


def test_sequential_writes_every_output_and_term(sequential):
    out, summary = sequential
    rows = read_results(out / "results.parquet")
    ids = [s.id for s in SUITES["smoke"][:2]]
    assert [(r["scenario_id"], r["planner"]) for r in rows] == [(i, "pdm-closed") for i in ids]
    terms = {*MULTIPLICATIVE, *WEIGHTS, "ego_progress_along_expert_route", "time_to_collision_within_bound",
             "speed_limit_compliance", "ego_is_comfortable", "lane_changes_to_goal", "score"}
    for row in rows:
        assert row["status"] == OK and row["error"] is None
        assert terms <= set(row) and 0.0 <= row["score"] <= 1.0
        assert row["suite"] == "smoke" and row["density"] in ("low", "medium") and row["fallbacks"] >= 0
        assert row["timing_wall_p50_ms"] <= row["timing_wall_p95_ms"] <= row["timing_wall_max_ms"]
        assert "timing_total_p95_ms" in row and "overhead_p95_ms" in row
        assert 0 < row["worker_peak_rss_mb"] <= 1024  # the budget of one worker (ARCHITECTURE.md)
        assert (out / "logs" / "pdm-closed" / row["scenario_id"] / "run.json").exists()
    doc = json.loads((out / "summary.json").read_text())
    assert doc == json.loads(json.dumps(summary))
    mine = doc["planners"]["pdm-closed"]
    assert mine["scenarios"] == 2 and mine["failed"] == 0 and not doc["failures"]
    assert mine["score"] == pytest.approx(sum(r["score"] for r in rows) / 2)
    assert set(mine["by_density"]) == {"low", "medium"} and set(mine["by_suite"]) == {"smoke"}
    config = json.loads((out / "config.json").read_text())
    assert config["seeds"] == {s.id: s.key.seed for s in SUITES["smoke"][:2]}
    assert config["planners"]["pdm-closed"]["type"] == "PDMClosedPlanner"
    assert config["hardware"]["cpu_count"] == os.cpu_count()
    assert config["executor"] == {"kind": "sequential", "ray_address": None, "timeout_s": 900.0}
    assert doc["worker_peak_rss_mb"] == max(r["worker_peak_rss_mb"] for r in rows)
    assert not (out / "tmp").exists()  # the scenario builds are cleaned up


def test_rows_carry_the_plan_consistency_of_their_run_log_beside_an_unchanged_score(sequential):
    from interact.bench.runner import PLAN_CONSISTENCY_COLUMNS
    from interact.sim.metrics import cls_score, plan_consistency

    out, summary = sequential
    for row in read_results(out / "results.parquet"):
        log = RunLog.load(out / "logs" / "pdm-closed" / row["scenario_id"])
        consistency = plan_consistency(log)
        assert (row[PLAN_CONSISTENCY_COLUMNS[0]], row[PLAN_CONSISTENCY_COLUMNS[1]]) == pytest.approx(
            (consistency.mean_m, consistency.p95_m))
        assert 0.0 <= consistency.mean_m <= consistency.p95_m < 2.0
        assert row["score"] == pytest.approx(cls_score(log, lane_changes=True)["score"])
    # No score term: not among the summary's term means.
    assert not set(PLAN_CONSISTENCY_COLUMNS) & set(summary["planners"]["pdm-closed"]["terms"])


def test_pool_matches_sequential(sequential, tmp_path):
    run_benchmark(workers=2, out_dir=tmp_path, **RUN)
    pooled = read_results(tmp_path / "results.parquet")
    assert _comparable(pooled) == _comparable(read_results(sequential[0] / "results.parquet"))


def test_determinism_same_seed_same_row(sequential, tmp_path):
    run_benchmark(workers=0, out_dir=tmp_path, **{**RUN, "limit": 1})
    again = read_results(tmp_path / "results.parquet")
    assert _comparable(again) == _comparable(read_results(sequential[0] / "results.parquet"))[:1]


def test_raising_planner_fails_its_scenario_only(tmp_path):
    summary = run_benchmark(workers=0, out_dir=tmp_path, factory=raising_factory, **RUN)
    good, bad = read_results(tmp_path / "results.parquet")
    assert good["status"] == OK and good["score"] > 0
    assert bad["status"] == FAILED and bad["score"] == 0.0 and "planner crashed on purpose" in bad["error"]
    assert "Traceback" in bad["error"]
    assert summary["planners"]["pdm-closed"]["failed"] == 1
    assert summary["planners"]["pdm-closed"]["score"] == pytest.approx(good["score"] / 2)
    assert [f["scenario_id"] for f in summary["failures"]] == [bad["scenario_id"]]


@pytest.mark.parametrize(("factory", "reason"), [(dying_factory, "exit code 3"), (killed_factory, "killed by SIGKILL")])
def test_killed_worker_costs_its_scenario_only(sequential, tmp_path, factory, reason):
    run_benchmark(workers=2, out_dir=tmp_path, factory=factory, **RUN)
    good, bad = read_results(tmp_path / "results.parquet")
    assert _comparable([good]) == _comparable(read_results(sequential[0] / "results.parquet"))[:1]
    assert bad["status"] == FAILED and bad["score"] == 0.0
    assert f"worker process died while running this task ({reason})" in bad["error"]
    assert not (tmp_path / "tmp").exists()  # the dead worker's scenario build is removed too


def test_timeout_kills_the_task_and_fails_its_row_only(sequential, tmp_path):
    # The limit must exceed a healthy smoke task (a few seconds) with margin for a loaded machine.
    t0 = time.monotonic()
    run_benchmark(workers=2, out_dir=tmp_path, factory=hanging_factory, timeout=30.0, **RUN)
    assert time.monotonic() - t0 < 120.0  # the hanging task did not run its hour
    good, bad = read_results(tmp_path / "results.parquet")
    assert _comparable([good]) == _comparable(read_results(sequential[0] / "results.parquet"))[:1]
    assert bad["status"] == FAILED and bad["score"] == 0.0
    assert bad["error"].startswith("timed out: still running after 30 s")


def test_idm_row_is_the_expert_run(tmp_path):
    summary = run_benchmark(workers=0, out_dir=tmp_path, **{**RUN, "planners": ["idm"], "limit": 1})
    (row,) = read_results(tmp_path / "results.parquet")
    assert row["status"] == OK and row["planner"] == "idm"
    assert row["ego_progress_along_expert_route"] == pytest.approx(1.0)
    assert row["no_ego_at_fault_collisions"] == 1.0 and row["score"] > 0.5
    assert not any(k.startswith("timing_") for k in row)  # no planner ran
    log = RunLog.load(tmp_path / "logs" / "idm" / row["scenario_id"])
    np.testing.assert_array_equal(log.ego, log.expert)
    assert log.agents.valid.shape[0] == log.ego.shape[0] and log.metadata["planner"] == "idm"
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["planners"]["idm"]["type"] == "sumo-driver"
    assert summary["planners"]["idm"]["failed"] == 0


@pytest.mark.parametrize("bad", [{"suites": ["no-such-suite"]}, {"planners": ["no-such-planner"]},
                                      {"timeout": 0.0}, {"workers": -1}])
def test_bad_badraises_before_writing_anything(tmp_path, bad):
    out = tmp_path / "out"
    with pytest.raises(ValueError):
        run_benchmark(out_dir=out, **{**RUN, "workers": 0, **bad})
    assert not out.exists()


def test_resume_skips_finished_rows(tmp_path):
    calls = []

    def counting_factory(name, predictor="cv", seed=0):
        calls.append(seed)
        return make_planner(name, predictor=predictor, seed=seed)

    run_benchmark(workers=0, out_dir=tmp_path, factory=raising_factory, **RUN)
    logs = tmp_path / "logs" / "pdm-closed"
    first = SUITES["smoke"][0].id
    mtime = (logs / first / "run.npz").stat().st_mtime_ns
    run_benchmark(workers=0, out_dir=tmp_path, factory=counting_factory, resume=True, **{**RUN, "limit": 3})
    # One factory call for config.json, then only the failed and the new scenario run.
    assert calls == [0, *(s.key.seed for s in SUITES["smoke"][1:3])]
    assert (logs / first / "run.npz").stat().st_mtime_ns == mtime
    rows = read_results(tmp_path / "results.parquet")
    assert [r["scenario_id"] for r in rows] == [s.id for s in SUITES["smoke"]]
    assert all(r["status"] == OK for r in rows)
