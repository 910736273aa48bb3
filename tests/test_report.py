"""The HTML benchmark report from a small results folder (two planners, a lambda sweep, a failed scenario)."""

import json
import re
from pathlib import Path

import pytest

from interact.bench.runner import write_results
from interact.cli import main
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.viz.bench import crowded_scene, scene_run_log
from interact.viz.report import COLUMNS, build_report, sweeps, timing_table_rows

TRACEBACK = 'Traceback (most recent call last):\n  File "x.py", line 1\nRuntimeError: SUMO <crashed> & stopped\n'
_TERMS = [col for _, col in COLUMNS]


def _row(planner, scenario, score, status="ok", density="low"):
    row = {"scenario_id": scenario, "suite": "smoke", "type": "lane-change", "density": density,
           "behaviour": "assertive", "seed": 1, "planner": planner}
    if status != "ok":
        return {**row, "score": 0.0, "status": "failed", "error": TRACEBACK}
    return {**row, **{t: 1.0 for t in _TERMS}, "multiplicative": 1.0, "weighted": score, "score": score,
            "timing_wall_p50_ms": 20.0, "timing_wall_p95_ms": 30.0, "timing_wall_max_ms": 90.0,
            "overhead_p50_ms": 1.0, "overhead_p95_ms": 2.0, "overhead_max_ms": 4.0, "fallbacks": 0,
            "status": "ok", "error": None}


def _config(weight):
    return {"type": "InteractPlanner", "config": {"seed": 0, "cem": {"trust_region_weight": weight, "iterations": 10},
                                                  "anchors": {"num_anchors": 5}}}


def make_results(root: Path) -> Path:
    """A benchmark folder: interact (2 scenarios), interact-l0 (lambda 0), pdm-closed with one failure, and one run
    log (interact on s1) to render a video from."""
    root.mkdir(parents=True, exist_ok=True)
    rows = [_row("interact", "s1", 0.9), _row("interact", "s2", 0.7, density="high"),
            _row("interact-l0", "s1", 0.6), _row("interact-l0", "s2", 0.5, density="high"),
            _row("pdm-closed", "s1", 0.4), _row("pdm-closed", "s2", 0.0, status="failed", density="high")]
    write_results(root / "results.parquet", rows)
    (root / "config.json").write_text(json.dumps({
        "planners": {"interact": _config(0.1), "interact-l0": _config(0.0),
                     "pdm-closed": {"type": "PDMClosedPlanner", "config": None}},
        "versions": {"python": "3"}, "hardware": {"cpu_count": 2}}))
    scene = crowded_scene(8)
    result = InteractPlanner(InteractConfig(cem=CEMConfig(iterations=2))).plan(scene)
    scene_run_log(scene, result.trajectory.poses[:41, :2]).save(root / "logs" / "interact" / "s1")
    return root


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return make_results(tmp_path_factory.mktemp("report") / "bench")


def test_report_is_self_contained_with_tables_plots_failures_and_video(results, tmp_path):
    page = build_report(results, tmp_path / "moved" / "report.html", videos=1)
    text = page.read_text()
    for header in [h for h, _ in COLUMNS] + ["Score", "Per suite", "Per density", "Per behaviour", "p95 [ms]"]:
        assert f">{header}<" in text
    # The failure with its traceback, escaped, and its row marked.
    assert "pdm-closed on s2" in text and "RuntimeError: SUMO &lt;crashed&gt; &amp; stopped" in text
    assert text.count('class="failed"') == 1
    # Plots embedded: the score per suite and the lambda sweep (N is the same for all: no N sweep).
    assert len(re.findall(r'src="data:image/png;base64,[A-Za-z0-9+/=]{200,}"', text)) == 2
    assert 'alt="score against trust-region weight λ"' in text and "anchors N" not in text
    # The video is copied next to the page and linked relatively, from the player and from its row.
    video = page.parent / "report_files" / "videos" / "interact" / "s1.mp4"
    assert video.stat().st_size > 1000
    assert text.count('"report_files/videos/interact/s1.mp4"') == 2 and "<video" in text
    assert (results / "videos" / "interact" / "s1.mp4").is_file()
    # Nothing is fetched from the network.
    assert not re.search(r"(src|href)=\"(https?:)?//", text) and "@import" not in text


def test_report_summary_counts_failures_as_zero(results, tmp_path):
    text = build_report(results, tmp_path / "r.html").read_text()
    # pdm-closed: 2 runs, 1 failed, score (0.4 + 0) / 2.
    assert re.search(r"<td class=\"l\">pdm-closed</td><td>2</td><td>1</td>.*?<b>0\.200</b>", text)


def test_sweeps_and_timing_rows(results):
    config = json.loads((results / "config.json").read_text())
    from interact.bench.runner import read_results, summarize

    rows = read_results(results / "results.parquet")
    found = sweeps(config, summarize(rows))
    assert list(found) == ["lambda"]
    assert [(v, round(s, 3), p) for v, s, p in found["lambda"]] == [(0.0, 0.55, "interact-l0"), (0.1, 0.8, "interact")]
    timing = {(p, s): (n, a, b, c) for p, s, n, a, b, c in timing_table_rows(rows)}
    assert timing[("pdm-closed", "wall")] == (1, 20.0, 30.0, 90.0)
    assert timing[("interact", "simulation overhead")] == (2, 1.0, 2.0, 4.0)


def test_cli_report(results, tmp_path, capsys):
    out = tmp_path / "cli.html"
    assert main(["report", str(results), "-o", str(out)]) == 0
    assert out.is_file() and str(out) in capsys.readouterr().out


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "missing", "does not exist"),
    (lambda p: p, "has no results.parquet"),
])
def test_cli_report_bad_input(tmp_path, capsys, make, message):
    assert main(["report", str(make(tmp_path))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
