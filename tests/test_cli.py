"""The command line: plan, latency and demo, and clear errors for bad input."""

import json

import pytest

from interact.cli import main
from interact.scenes.synthetic import REFERENCE_SCENE_PATH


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
    assert "planner pdm-closed" in text and "timings:" in text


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
