"""``interact compare``: paired differences, bootstrap interval, win / tie / loss, failures as 0, several results
folders, clear errors, the CLI; on results tables written by the runner's own writer."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from interact.bench.compare import CompareError, bootstrap_interval, compare, format_comparison
from interact.bench.runner import FAILED, OK, Task, failed_row, run_benchmark, write_results
from interact.cli import main
from interact.planning.registry import make_planner
from interact.sim.scenarios import SUITE_VERSION, SUITES

LANE = SUITES["lane-change"]
NOMINAL = SUITES["nominal"]


def row(spec, planner, score, suite=None, mode="reactive", **terms):
    """An ok row of the runner's schema (identity columns, terms, score, status) for scenario ``spec``."""
    k = spec.key
    return {"scenario_id": spec.id, "suite": suite or k.type, "type": k.type, "density": k.density,
            "behaviour": k.behaviour, "seed": k.seed, "planner": planner, "mode": mode,
            "no_ego_at_fault_collisions": 1.0, "ego_is_comfortable": 1.0, **terms, "score": score,
            "fallbacks": 0, "status": OK, "error": None}


def write(folder, rows, suite_version=SUITE_VERSION, predictor="cv"):
    folder.mkdir(parents=True, exist_ok=True)
    write_results(folder / "results.parquet", rows)
    (folder / "config.json").write_text(json.dumps({"suite_version": suite_version, "predictor": predictor}))
    return folder


def paired(folder, diffs, base=0.5, specs=LANE, **kw):
    """Results with pdm-closed at ``base`` and interact at ``base + diffs[i]`` on the first len(diffs) ``specs``."""
    rows = []
    for spec, d in zip(specs, diffs, strict=False):
        rows += [row(spec, "interact", base + d, **kw), row(spec, "pdm-closed", base, **kw)]
    return write(folder, rows)


def test_bootstrap_interval_contains_the_mean_and_is_reproducible():
    d = np.random.default_rng(1).normal(0.05, 0.2, size=30)
    low, high = bootstrap_interval(d)
    assert low < d.mean() < high and (low, high) == bootstrap_interval(d)
    # The standard error of a mean of 30 values of sd 0.2 is 0.037: the 95 % interval is about +-0.07.
    assert 0.10 < high - low < 0.18
    assert bootstrap_interval(np.full(5, 0.2)) == pytest.approx((0.2, 0.2))
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_interval(np.zeros(0))


def test_a_planner_always_better_has_an_interval_above_zero(tmp_path):
    diffs = 0.1 + 0.05 * np.random.default_rng(2).random(30)
    c = compare(paired(tmp_path, diffs), "pdm-closed")
    g = c.overall
    assert g.scenarios == 30 and g.difference == pytest.approx(diffs.mean())
    assert 0.0 < g.low < g.difference < g.high
    assert (g.wins, g.ties, g.losses) == (30, 0, 0)
    assert g.planner.score == pytest.approx(0.5 + diffs.mean()) and g.baseline.score == pytest.approx(0.5)
    assert c.suites == (dataclasses.replace(g, name="lane-change"),)  # one suite: the same as overall


def test_win_tie_loss_counts_use_the_tolerance(tmp_path):
    c = compare(paired(tmp_path, [0.2, 0.011, 0.01, -0.005, 0.0, -0.01, -0.3]), "pdm-closed")
    assert (c.overall.wins, c.overall.ties, c.overall.losses) == (2, 4, 1)
    assert "tie: |diff| <= 0.01" in format_comparison(c)


def test_failed_runs_score_zero_and_stay_in_the_pairs(tmp_path):
    rows = [row(LANE[0], "interact", 0.8), row(LANE[0], "pdm-closed", 0.6),
            row(LANE[1], "pdm-closed", 0.6), row(LANE[2], "interact", 0.9), row(LANE[2], "pdm-closed", 0.6)]
    # The runner's own failed row: score 0, null terms.
    rows.insert(2, failed_row(Task("lane-change", LANE[1].id, "interact", "cv", str(tmp_path)), "boom"))
    assert rows[2]["status"] == FAILED and rows[2]["score"] == 0.0
    c = compare(write(tmp_path, rows), "pdm-closed")
    g = c.overall
    assert g.scenarios == 3 and g.planner.failed == 1 and g.baseline.failed == 0
    assert g.planner.score == pytest.approx((0.8 + 0.0 + 0.9) / 3)
    assert g.difference == pytest.approx((0.2 - 0.6 + 0.3) / 3) and g.losses == 1
    assert g.planner.ego_is_comfortable == 1.0  # term means over the ok runs only


def test_at_fault_collisions_and_term_means_per_planner_and_suite(tmp_path):
    rows = [
        row(LANE[0], "interact", 0.0, no_ego_at_fault_collisions=0.0, lane_changes_to_goal=1.0,
            plan_consistency_2s_m=1.0, plan_consistency_2s_p95_m=2.0),
        row(LANE[0], "pdm-closed", 0.7, lane_changes_to_goal=0.0, plan_consistency_2s_m=0.2),
        row(LANE[1], "interact", 0.9, lane_changes_to_goal=0.5, ego_is_comfortable=0.0, plan_consistency_2s_m=0.5),
        row(LANE[1], "pdm-closed", 0.7, lane_changes_to_goal=0.0, plan_consistency_2s_m=0.4),
        row(NOMINAL[0], "interact", 0.3, no_ego_at_fault_collisions=0.5),  # one static object: 0.5
        row(NOMINAL[0], "pdm-closed", 0.8),
    ]
    c = compare(write(tmp_path, rows), "pdm-closed", planner="interact")
    lane, nominal = c.suites
    assert (lane.name, nominal.name) == ("lane-change", "nominal") and lane.scenarios == 2
    assert lane.planner.at_fault_collisions == 1 and lane.baseline.at_fault_collisions == 0
    assert lane.planner.lane_changes_to_goal == 0.75 and lane.baseline.lane_changes_to_goal == 0.0
    assert lane.planner.ego_is_comfortable == 0.5 and lane.planner.plan_consistency_2s_m == 0.75
    assert lane.planner.plan_consistency_2s_p95_m == 2.0 and lane.baseline.plan_consistency_2s_p95_m is None
    assert nominal.planner.lane_changes_to_goal is None and nominal.planner.plan_consistency_2s_m is None
    assert c.overall.planner.at_fault_collisions == 2 and c.overall.scenarios == 3


def test_several_folders_pair_each_planner_from_the_first_folder_that_has_it(tmp_path):
    cv = paired(tmp_path / "cv", [0.1, 0.1, 0.1])
    smart = write(tmp_path / "smart", [row(s, "interact", 0.3) for s in LANE[:3]] + [row(LANE[5], "interact", 1.0)],
                  predictor="smart")
    c = compare([smart, cv], "pdm-closed")
    assert c.planner.folder == str(smart) and c.planner.predictor == "smart" and c.baseline.folder == str(cv)
    assert c.overall.scenarios == 3 and c.overall.difference == pytest.approx(-0.2)
    assert c.planner_only == (LANE[5].id,) and c.baseline_only == ()
    assert "only interact ran" in format_comparison(c)
    assert compare([cv, smart], "pdm-closed").overall.difference == pytest.approx(0.1)


def test_bad_input_is_one_clear_error(tmp_path):
    with pytest.raises(CompareError, match="does not exist"):
        compare(tmp_path / "nope", "pdm-closed")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CompareError, match="no results.parquet"):
        compare(tmp_path / "empty", "pdm-closed")
    folder = paired(tmp_path / "ok", [0.1])
    with pytest.raises(CompareError, match=r"unknown baseline 'idm'.*available: interact, pdm-closed"):
        compare(folder, "idm")
    with pytest.raises(CompareError, match=r"unknown planner 'nope'.*available: interact, pdm-closed"):
        compare(folder, "pdm-closed", planner="nope")
    with pytest.raises(CompareError, match="both 'interact'"):
        compare(folder, "interact")
    other = write(tmp_path / "other", [row(LANE[0], "interact", 0.5), row(LANE[1], "pdm-closed", 0.5)])
    with pytest.raises(CompareError, match="no paired scenarios"):
        compare(other, "pdm-closed")
    old = write(tmp_path / "old", [row(LANE[0], "pdm-closed", 0.5)], suite_version=SUITE_VERSION - 1)
    assert compare([folder, old], "pdm-closed").baseline.folder == str(folder)  # both from ok/: one version
    with pytest.raises(CompareError, match="suites version"):
        compare([old, folder], "pdm-closed")  # pdm-closed from old/, interact from ok/
    modes = write(tmp_path / "modes", [row(LANE[0], "interact", 0.5), row(LANE[0], "pdm-closed", 0.5,
                                                                          mode="nonreactive")])
    with pytest.raises(CompareError, match="agent modes"):
        compare(modes, "pdm-closed")


def test_cli_table_json_and_errors(tmp_path, capsys):
    folder = paired(tmp_path / "r", [0.1, -0.2, 0.0])
    assert main(["compare", str(folder), "--baseline", "pdm-closed"]) == 0
    text = capsys.readouterr().out
    assert "lane-change" in text and "overall" in text and "tie: |diff| <= 0.01" in text and "95 % interval" in text
    assert main(["compare", str(folder), "--baseline", "pdm-closed", "--planner", "interact", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["overall"]["scenarios"] == 3 and set(doc["suites"]) == {"lane-change"}
    assert doc["overall"]["difference"] == pytest.approx(-0.1 / 3) and doc["tie_tolerance"] == 0.01
    assert (doc["overall"]["wins"], doc["overall"]["ties"], doc["overall"]["losses"]) == (1, 1, 1)
    assert doc["overall"]["low"] <= doc["overall"]["difference"] <= doc["overall"]["high"]
    assert main(["compare", str(tmp_path / "nope"), "--baseline", "pdm-closed"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "does not exist" in err and "Traceback" not in err


def pdm_as_anything(name, predictor="cv", seed=0):
    """Every planner name builds PDM-Closed: two "planners" that drive identically."""
    return make_planner("pdm-closed", predictor=predictor, seed=seed)


def test_on_a_real_benchmark_output(tmp_path, capsys):
    """The runner's output end to end (one 5 s smoke scenario per planner): identical planners tie everywhere."""
    out = tmp_path / "bench"
    run_benchmark(["smoke"], ["interact", "pdm-closed"], out, workers=0, limit=1, progress=False,
                  factory=pdm_as_anything)
    c = compare(out, "pdm-closed")
    assert c.overall.scenarios == 1 and c.overall.difference == 0.0 and c.overall.ties == 1
    assert c.planner.suite_version == SUITE_VERSION and c.mode == "reactive"
    assert c.overall.planner.plan_consistency_2s_m == c.overall.baseline.plan_consistency_2s_m is not None
    assert main(["compare", str(out), "--baseline", "pdm-closed"]) == 0
    assert "smoke" in capsys.readouterr().out
