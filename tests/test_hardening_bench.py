"""Regression tests of issue 14's benchmark defects: two runs into one --out, re-runs without --resume, exit codes,
file permissions, Ctrl-C and kill -9 of the benchmark process."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interact.bench.runner import LOCK_FILE, OK, read_results, run_benchmark
from interact.core.errors import OutputPathError
from interact.planning.registry import make_planner
from interact.sim.scenarios import SUITES

TESTS = Path(__file__).resolve().parent
RUN = {"suites": ["smoke"], "planners": ["pdm-closed"], "limit": 2, "progress": False, "workers": 0}


class _Hanging:
    name = "pdm-closed"

    def plan(self, scene):
        time.sleep(3600)


def hanging_second_factory(name, predictor="cv", seed=0):
    """The second smoke scenario's planner hangs: a run that holds its --out long enough to be interrupted."""
    return _Hanging() if seed == SUITES["smoke"][1].key.seed else make_planner(name, predictor=predictor, seed=seed)


_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from test_hardening_bench import hanging_second_factory
from interact.bench.runner import run_benchmark
from interact.cli_errors import guarded
argv = ["bench", "--suite", "smoke", "--planner", "pdm-closed", "--out", {out!r}]
sys.exit(guarded(lambda: run_benchmark(["smoke"], ["pdm-closed"], {out!r}, workers=0, limit=2, progress=False,
                                       factory=hanging_second_factory) and 0, argv))
"""


def _start_hanging_run(out: Path) -> subprocess.Popen:
    """A benchmark process that finishes the first smoke scenario, then hangs on the second (holding the lock)."""
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT.format(tests=str(TESTS), out=str(out))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (out / "results.parquet").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first scenario did not finish"
        time.sleep(0.2)
    return proc


def test_second_run_into_a_locked_out_is_refused_and_ctrl_c_keeps_the_rows(tmp_path):
    """Was: both exited 0, one run's rows were lost and its cleanup deleted the other's SUMO files; Ctrl-C gave a
    KeyboardInterrupt traceback without a hint to --resume."""
    out = tmp_path / "out"
    first = _start_hanging_run(out)
    try:
        rows_before = read_results(out / "results.parquet")
        with pytest.raises(OutputPathError, match="in use by another interact bench run"):
            run_benchmark(out_dir=out, resume=True, **RUN)
        assert read_results(out / "results.parquet") == rows_before  # the refused run touched nothing
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=60)
    finally:
        first.kill()
    assert first.returncode == 130
    assert "Traceback" not in err and "--resume" in err and "interact bench" in err
    (row,) = read_results(out / "results.parquet")
    assert row["status"] == OK and row["scenario_id"] == SUITES["smoke"][0].id
    # The lock went with the process: --resume continues and runs only the missing scenario.
    summary = run_benchmark(out_dir=out, resume=True, **RUN)
    assert [r["status"] for r in read_results(out / "results.parquet")] == [OK, OK]
    assert summary["failures"] == []
    assert not (out / "tmp").exists()


def test_kill_9_releases_the_lock_and_loses_nothing(tmp_path):
    out = tmp_path / "out"
    first = _start_hanging_run(out)
    first.kill()
    first.wait()
    (row,) = read_results(out / "results.parquet")
    assert row["status"] == OK
    run_benchmark(out_dir=out, resume=True, **RUN)  # not refused: the kernel released the dead run's lock
    assert len(read_results(out / "results.parquet")) == 2


def test_existing_out_needs_resume_or_overwrite_and_files_get_normal_permissions(tmp_path):
    """Was: a re-run without --resume silently replaced the results and left stale logs; result files were 0600."""
    out = tmp_path / "out"
    run_benchmark(out_dir=out, **{**RUN, "planners": ["idm"], "limit": 1})
    umask = os.umask(0o022)
    os.umask(umask)
    for name in ("results.parquet", "summary.json", "config.json"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o666 & ~umask
    stale = out / "logs" / "idm" / "stale-scenario"
    stale.mkdir(parents=True)
    with pytest.raises(OutputPathError, match="--resume .* --overwrite"):
        run_benchmark(out_dir=out, **{**RUN, "planners": ["idm"], "limit": 1})
    run_benchmark(out_dir=out, overwrite=True, **{**RUN, "planners": ["idm"], "limit": 1})
    assert not stale.exists() and (out / LOCK_FILE).exists()
    assert len(read_results(out / "results.parquet")) == 1


@pytest.mark.parametrize("limit", [0, -1])
def test_bad_limit_is_refused(tmp_path, limit):
    """Was: --limit -1 silently ran 2 of 3 scenarios."""
    with pytest.raises(ValueError, match="limit"):
        run_benchmark(out_dir=tmp_path / "out", **{**RUN, "limit": limit})
    assert not (tmp_path / "out").exists()


def test_bench_exits_non_zero_when_a_run_failed(tmp_path, capsys):
    """Was: a bench where every run failed exited 0."""
    from interact.cli_errors import bench_exit_code

    assert bench_exit_code({"failures": []}) == 0
    assert bench_exit_code({"failures": [{"scenario_id": "x", "planner": "p", "error": "e"}]}) == 1
    assert "1 run(s) failed" in capsys.readouterr().err
