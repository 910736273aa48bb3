"""The command line: plan, latency, demo, bench, scenarios and bench-sim, and clear errors for bad input
(``compare``: tests/test_compare.py)."""

import json
import sys

import pytest

from interact.cli import main
from interact.core.types import Scene
from interact.scenes.synthetic import REFERENCE_SCENE_PATH
from interact.sim.scenarios import SUITES


def test_plan_json_has_the_documented_fields(capsys):
    assert main(["plan", str(REFERENCE_SCENE_PATH), "--json", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["planner"] == "interact" and out["predictor"] == "cv" and out["seed"] == 3
    assert len(out["trajectory"]["poses"]) == 81 and out["trajectory"]["dt"] == pytest.approx(0.1)
    assert 0 <= out["selected"] < 5 and not out["fell_back"]
    assert set(out["timings_ms"]) >= {"anchors", "prediction", "refinement", "selection", "total"}
    assert len(out["scores"]["total"]) == 5
    assert out["config"]["cem"]["population"] == 24 and out["config"]["seed"] == 3


def test_plan_summary_for_pdm_closed(capsys):
    assert main(["plan", str(REFERENCE_SCENE_PATH), "--planner", "pdm-closed"]) == 0
    text = capsys.readouterr().out
    assert "planner pdm-closed" in text and "timings (warm cycle):" in text and "first cycle of this process" in text
    # Full column names or a legend line: every short header is explained under the table.
    text = " ".join(text.split())
    assert "speed-lim: speed-limit compliance" in text and "drivable: drivable-area compliance" in text


@pytest.mark.parametrize("content", ["{not json", '{"format": "interact-scene", "version": 99}', ""])
def test_bad_scene_file_is_one_clear_error(tmp_path, capsys, content):
    path = tmp_path / "bad.json"
    path.write_text(content)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: invalid scene:") and "Traceback" not in err


def test_missing_scene_file(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "nope.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_latency_json_keys(capsys):
    assert main(["latency", "--repeat", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("total_ms", "anchors_ms", "prediction_ms", "refinement_ms", "selection_ms", "pdm_closed_ms",
                "ratio_to_pdm_closed"):
        assert out[key] > 0
    assert out["num_agents"] == 30 and out["fallbacks"] == 0
    # The same cycle on the crowded scene: 40 agents in range, the cycle budget's case.
    assert out["crowded_num_agents"] == 45 and out["crowded_total_ms"] > 0 and out["crowded_pdm_closed_ms"] > 0


@pytest.mark.slow
def test_demo_runs_both_planners_in_closed_loop(tmp_path, capsys):
    """The README's main command, end to end: six SUMO lane-change scenarios per planner (~40 s)."""
    assert main(["demo", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "interact " in text and "pdm-closed " in text and "FAILED" not in text
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["planners"]) == {"interact", "pdm-closed"}
    assert all(doc["scenarios"] == 6 and doc["failed"] == 0 for doc in summary["planners"].values())


def test_plan_png(tmp_path, capsys):
    out = tmp_path / "bev.png"
    assert main(["plan", str(REFERENCE_SCENE_PATH), "--planner", "pdm-closed", "--png", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("command", ["plan", "latency"])
def test_idm_is_a_clear_error_outside_the_simulator(capsys, command):
    """plan / latency offer only the planners that plan a scene; SUMO's driver is named as the simulator's."""
    argv = [command, str(REFERENCE_SCENE_PATH)] if command == "plan" else [command]
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--planner", "idm"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "idm is SUMO's own driver" in err and "interact bench" in err and "Traceback" not in err


@pytest.mark.parametrize("command", ["plan", "latency"])
def test_scene_planner_choices_exclude_the_sumo_driver(capsys, command):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    assert "{interact,pdm-closed}" in capsys.readouterr().out


def test_cli_names_mirror_the_registries():
    """The CLI lists the names its options accept without importing the planners; they must be the registries'."""
    from interact import cli
    from interact.bench.runner import DEFAULT_TIMEOUT_S
    from interact.planning import registry

    assert cli.PLANNERS == registry.PLANNERS and cli.SUMO_DRIVER == registry.SUMO_DRIVER
    assert cli.BENCH_PLANNERS == registry.BENCH_PLANNERS and cli.PREDICTORS == tuple(registry.PREDICTORS)
    assert cli.DEFAULT_TIMEOUT_S == DEFAULT_TIMEOUT_S


def test_plan_points_a_recording_to_interact_import(tmp_path, capsys):
    xml = tmp_path / "scenario.xml"
    xml.write_text("<commonRoad/>")
    assert main(["plan", str(xml)]) == 2
    err = capsys.readouterr().err
    assert "is a recording, not a scene file" in err and "interact import commonroad" in err
    assert main(["plan", str(tmp_path)]) == 2
    assert "interact import av2" in capsys.readouterr().err


def test_import_names_a_folder_as_a_folder(tmp_path, capsys):
    (tmp_path / "a.xml").write_text("<commonRoad/>")
    assert main(["import", "commonroad", str(tmp_path), "-o", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert "is a folder; name one CommonRoad .xml file in it (a.xml)" in err
    assert main(["import", "av2", str(tmp_path / "a.xml"), "-o", str(tmp_path / "s.json")]) == 2
    assert "is a file; name the scenario's folder" in capsys.readouterr().err
    assert main(["import", "av2", str(tmp_path / "nope"), "-o", str(tmp_path / "s.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_version_names_sumo_numba_and_torch(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("interact 0.1.0") and "SUMO 1." in text and "numba 0." in text and "torch " in text


def test_missing_optional_package_names_its_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ModuleNotFoundError
    monkeypatch.delitem(sys.modules, "interact.prediction.smart.predictor", raising=False)
    monkeypatch.delitem(sys.modules, "interact.prediction.smart", raising=False)
    assert main(["plan", str(REFERENCE_SCENE_PATH), "--predictor", "smart"]) == 2
    err = capsys.readouterr().err
    assert "pip install -e '.[smart]'" in err and "download.pytorch.org/whl/cpu" in err


@pytest.mark.parametrize(("args", "message"), [
    (["--suite", "smoke", "--planner", "idm,nope"], "--planner: unknown nope (known: idm, interact, pdm-closed, log)"),
    (["--suite", "nope", "--planner", "idm"], "unknown suite 'nope'"),
    (["--suite", "smoke", "--planner", "idm", "--timeout", "0"], "timeout (0.0 s)"),
])
def test_bad_bench_request_is_one_clear_error_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert main(["bench", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err and "Traceback" not in err
    assert not out.exists()


def test_bench_ray_without_ray_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["bench", "--suite", "smoke", "--planner", "idm", "--ray", "--out", str(tmp_path / "out")]) == 2
    assert "pip install -e .[ray]" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_scenarios_list(capsys):
    assert main(["scenarios", "list", "--suite", "smoke", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == [s.id for s in SUITES["smoke"]]
    assert rows[0] == {"suite": "smoke", "id": SUITES["smoke"][0].id, "type": "lane-change", "density": "low",
                       "behaviour": "assertive", "goal_lanes": 1, "seed": 1001, "duration_s": 5.0}
    assert main(["scenarios", "list"]) == 0
    text = capsys.readouterr().out
    assert text.splitlines()[0].split() == ["suite", "id", "type", "density", "behaviour", "seed", "duration"]
    assert all(s.id in text for specs in SUITES.values() for s in specs)
    assert main(["scenarios", "list", "--suite", "nope"]) == 2
    assert "unknown suite 'nope'" in capsys.readouterr().err


def test_bench_runs_the_tune_suite_on_the_reserved_seeds(tmp_path, capsys):
    from interact.bench.runner import read_results

    out = tmp_path / "tune"
    assert main(["bench", "--suite", "tune", "--planner", "idm", "--limit", "1", "--workers", "0", "--out",
                 str(out)]) == 0
    (row,) = read_results(out / "results.parquet")
    assert (row["suite"], row["scenario_id"], row["seed"], row["status"]) == ("tune", SUITES["tune"][0].id, 2001, "ok")
    assert "lane_changes_to_goal" in row and "plan_consistency_2s_m" not in row  # SUMO's driver has no plans
    text = " ".join(capsys.readouterr().out.split())
    assert "tune" in text and "at-fault: no at-fault collision" in text  # the table's legend
    # --resume keeps the finished run and says so.
    assert main(["bench", "--suite", "tune", "--planner", "idm", "--limit", "1", "--workers", "0", "--resume",
                 "--out", str(out)]) == 0
    assert "--resume: 1 finished runs kept, 0 run now (1 in all)" in capsys.readouterr().out


def test_scenarios_export_round_trip(tmp_path, capsys):
    spec = SUITES["smoke"][2]
    path = tmp_path / "first.json"
    assert main(["scenarios", "export", spec.id, "-o", str(path)]) == 0
    assert f"wrote {path}" in capsys.readouterr().out
    scene = Scene.load(path).validate()
    assert scene.metadata["scenario_id"] == spec.id and scene.timestep == 0
    assert scene.agents.num > 0 and scene.agents.history_len == 21
    assert scene.agents.valid[:, -1].all() and not scene.agents.valid[:, :-1].any()  # one step of history
    assert scene.route.lane_ids[0] == spec.goal_lane and scene.route.goal_xy is not None
    assert scene.ego.x == pytest.approx(spec.ego_start.position)  # the lane starts at x = 0
    assert main(["plan", str(path), "--planner", "pdm-closed", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trajectory"]["poses"]
    assert main(["scenarios", "export", "not-an-id", "-o", str(tmp_path / "x.json")]) == 2
    assert "scenario id 'not-an-id'" in capsys.readouterr().err


def test_bench_sim_json_keys(capsys):
    assert main(["bench-sim", "--vehicles", "8", "--steps", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["vehicles"] == 8 and out["steps"] == 10 and out["agents_min"] == 8
    for key in ("overhead_p50_ms", "overhead_p95_ms", "overhead_max_ms", "peak_rss_mb", "run_wall_s",
                "run_cpu_ms_per_step"):
        assert out[key] > 0
    assert out["overhead_p50_ms"] <= out["overhead_p95_ms"] <= out["overhead_max_ms"]
    assert out["budget_ms"] == 5.0
    assert main(["bench-sim", "--vehicles", "0"]) == 2
