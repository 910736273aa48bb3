"""Log replay (``interact.sim.replay``) on the real recorded scenes in ../shared/data, the SUMO non-reactive mode,
and the benchmark's recorded suites and ``mode``."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import pytest

from interact.core.dynamics import center_xy, state_from_ego
from interact.core.geometry import project_to_polyline
from interact.core.types import Trajectory
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.planning.registry import make_planner
from interact.planning.result import PlanResult
from interact.sim.log import RunLog
from interact.sim.metrics import MULTIPLICATIVE, WEIGHTS, cls_score
from interact.sim.replay import NONREACTIVE, goal_reached, log_replay, nonreactive_loop, replay_from_import

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real driving data not found at {DATA} "
                                                          "(see ../shared/data/README.md)")
CR_DIR, AV2_DIR = DATA / "commonroad", DATA / "av2"
RECORDINGS = ["commonroad/FRA_Anglet-1_1_T-1.xml", "commonroad/USA_Peach-4_8_T-1.xml",
              "commonroad/USA_US101-3_3_T-1.xml", "av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151"]


@functools.cache  # an ImportedScene is immutable; AV2's map raster alone takes seconds to build
def load(name: str):
    if name.startswith("commonroad/"):
        pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
        from interact.io.commonroad import import_commonroad

        return import_commonroad(DATA / name)
    pytest.importorskip("pyarrow", reason="needs the [av2] extra (pyarrow)")
    from interact.io.av2 import import_av2

    return import_av2(DATA / name)


class Recorder:
    """Wraps a planner and keeps every scene it was given."""

    def __init__(self, inner):
        self.inner, self.name, self.scenes = inner, inner.name, []

    def plan(self, scene):
        self.scenes.append(scene)
        return self.inner.plan(scene)


class Standstill:
    """Plans to stay where the ego is: the tracker brakes it to a stop."""

    name = "standstill"

    def plan(self, scene):
        poses = np.repeat([[scene.ego.x, scene.ego.y, scene.ego.heading]], 81, axis=0)
        empty = np.zeros((0, 81, 7))
        return PlanResult(Trajectory(poses, np.zeros(81), np.zeros(81)), 0, empty, empty, None, {}, {})


@pytest.fixture(scope="module", params=RECORDINGS)
def recording(request):
    if not DATA.is_dir():
        pytest.skip(f"real driving data not found at {DATA} (see ../shared/data/README.md)")
    return request.param, load(request.param)


@pytest.fixture(scope="module")
def pdm_logs(recording):
    """The PDM-Closed log replay of each recording, with the scenes PDM-Closed saw."""
    name, imported = recording
    planner = Recorder(PDMClosedPlanner())
    replay = replay_from_import(imported)
    return name, imported, replay, log_replay(replay, planner), planner.scenes


# ---------------------------------------------------------------------------------------------- replay
def test_agents_replay_the_recording_exactly(pdm_logs):
    _, imported, replay, log, _ = pdm_logs
    rec, t0 = imported.recorded, imported.scene.timestep
    assert log.num_steps == replay.steps + 1 and log.agents.ids == rec.ids
    rows = slice(t0, t0 + log.num_steps)
    for name in ("x", "y", "heading", "vx", "vy", "valid"):
        np.testing.assert_array_equal(getattr(log.agents, name), getattr(rec, name)[:, rows].T)
    np.testing.assert_array_equal(log.agents.types, rec.types)
    assert log.metadata["mode"] == NONREACTIVE and log.metadata["start_step"] == t0


def test_runs_to_the_end_of_the_recording(pdm_logs):
    _, imported, replay, log, scenes = pdm_logs
    last = imported.recorded.x.shape[1] - 1
    assert imported.scene.timestep + replay.steps == last  # CommonRoad: 31-60 steps; AV2: 49 -> 109
    # The planner's clock is the run's (as in closed_loop): timestep 0 is where the metrics' filters start.
    assert [s.timestep for s in scenes] == list(range(last - imported.scene.timestep))


def test_planner_sees_the_imported_scene_first(pdm_logs):
    _, imported, _, log, scenes = pdm_logs
    first, scene = scenes[0], imported.scene
    assert first.route is scene.route and first.map is scene.map
    np.testing.assert_array_equal(log.ego[0], state_from_ego(first.ego))
    if imported.ego is None:  # CommonRoad: the planning problem's initial state
        assert first.ego == scene.ego
    else:  # the logged state at the start (log_replay's start test: the same pose, derivatives of the log)
        np.testing.assert_array_equal(log.ego[0], log.expert[0])
        assert (first.ego.x, first.ego.y, first.ego.speed) == (scene.ego.x, scene.ego.y, scene.ego.speed)
    now = scene.agents.valid[:, -1]  # the planner's agents are those observed now, with 2 s of history
    assert first.agents.ids == tuple(np.asarray(scene.agents.ids)[now])
    width = scene.agents.history_len
    np.testing.assert_array_equal(first.agents.x[:, -width:], scene.agents.x[now])
    np.testing.assert_array_equal(first.agents.valid[:, -width:], scene.agents.valid[now])
    assert first.agents.history_len == 21 and not first.agents.valid[:, :-width].any()


def test_progress_reference(pdm_logs):
    name, imported, replay, log, _ = pdm_logs
    if imported.ego is not None:  # AV2: the recorded AV over the same steps
        assert log.metadata["expert"] == "recorded_ego" and len(log.expert) == log.num_steps
        rows = slice(imported.scene.timestep, imported.scene.timestep + log.num_steps)
        np.testing.assert_array_equal(log.expert[:, 0], imported.ego.x[rows])
        return
    # CommonRoad: the distance along the route to where the goal region begins.
    assert log.metadata["expert"] == "goal_region" and log.expert.shape == (2, 7)
    road, route = log.map, log.route
    xy, s = road.chain_polyline(route.lane_ids)
    ego_s, ref_s = project_to_polyline(center_xy(log.expert, log.vehicle), xy, s)[0]
    goal = imported.goal
    if name.endswith("US101-3_3_T-1.xml"):  # the ego starts in the goal lanelet
        assert ref_s == pytest.approx(ego_s)
    elif name.endswith("Peach-4_8_T-1.xml"):  # the goal lanelets begin after the junction
        first = next(i for i in route.lane_ids if i in goal.lane_ids)
        start_s = project_to_polyline(road.lanes[first].centerline[:1], xy, s)[0][0]
        assert ref_s == pytest.approx(start_s) and ref_s - ego_s > 10.0
    else:  # FRA_Anglet: a time-only goal: as far as the start speed goes until the recording ends
        assert goal.lane_ids == () and goal.xy is None
        assert ref_s - ego_s == pytest.approx(imported.scene.ego.speed * 0.1 * replay.steps, rel=1e-6)


def test_goal_reached_conditions(pdm_logs, tmp_path):
    _, imported, _, log, _ = pdm_logs
    result = goal_reached(log)
    assert result is not None and result.score in (0.0, 1.0)
    loaded = RunLog.load(log.save(tmp_path / "run"))
    assert goal_reached(loaded) == result  # the goal travels in the run log's metadata

    def with_goal(**goal):
        doc = {"lane_ids": [], "xy": None, "radius_m": 2.0, "steps": None, "speed": None, "heading": None, **goal}
        return goal_reached(dataclasses.replace(log, metadata={**log.metadata, "goal": doc}))

    ten = log.ego[10]
    assert with_goal(xy=ten[:2].tolist()).details["first_step"] <= 10
    assert with_goal(xy=ten[:2].tolist(), steps=[10, 10]).score == 1.0
    assert with_goal(xy=(ten[:2] + 50.0).tolist()).score == 0.0
    speed = float(ten[3])
    assert with_goal(steps=[10, 10], speed=[speed - 0.01, speed + 0.01]).score == 1.0
    assert with_goal(steps=[10, 10], speed=[speed + 1.0, speed + 2.0]).score == 0.0
    h = float(ten[2])
    assert with_goal(steps=[10, 10], heading=[h - 0.1 + 2 * np.pi, h + 0.1 + 2 * np.pi]).score == 1.0  # wraps
    assert with_goal(steps=[10, 10], heading=[h + 0.5, h + 1.0]).score == 0.0
    lane = log.map.lane_ids[max(log.map.lanes_at(center_xy(ten, log.vehicle)))]  # the ego is on a lane there
    assert with_goal(lane_ids=[lane], steps=[10, 10]).score == 1.0
    assert with_goal(steps=[log.num_steps, log.num_steps + 5]).score == 0.0  # the run ends before the goal time


@needs_data
@pytest.mark.parametrize("planner", ["interact", "pdm-closed"])
@pytest.mark.parametrize("name", RECORDINGS)
def test_planners_complete_log_replay(name, planner, capsys):
    """INTERACT and PDM-Closed complete the replay of every recording (full length: 31 to 60 steps)."""
    replay = replay_from_import(load(name))
    log = log_replay(replay, make_planner(planner))
    scores = cls_score(log)
    assert log.num_steps == replay.steps + 1 and np.isfinite(log.ego).all()
    assert set(MULTIPLICATIVE) | set(WEIGHTS) - {"lane_changes_to_goal"} <= set(scores)
    assert 0.0 <= scores["score"] <= 1.0 and log.metadata["fallbacks"] == 0
    with capsys.disabled():
        print(f"\n{name} {planner}: score {scores['score']:.3f}, goal reached {goal_reached(log).score:.0f}")


@needs_data
def test_replay_checks_its_length():
    imported = load(RECORDINGS[2])
    replay = replay_from_import(imported, max_steps=5)
    assert replay.steps == 5
    with pytest.raises(ValueError, match="need recording rows up to 99"):
        dataclasses.replace(replay, steps=99)


# ---------------------------------------------------------------------------------------------- SUMO
def test_sumo_nonreactive_agents_follow_the_expert_run_whatever_the_ego_does(tmp_path):
    from interact.sim.engine import expert_log
    from interact.sim.scenarios import SUITES, make_run

    run = dataclasses.replace(make_run(SUITES["smoke"][0], tmp_path), steps=40)
    expert = expert_log(run)
    driven = nonreactive_loop(run, PDMClosedPlanner())
    stopped = nonreactive_loop(run, Standstill())
    for log in (driven, stopped):
        assert log.metadata["mode"] == NONREACTIVE and log.metadata["expert"] == "sumo_driver"
        assert log.metadata["goal_reached_step"] is None  # 4 s do not reach the goal; the run would end there
        assert log.num_steps == expert.num_steps == 41
        np.testing.assert_array_equal(log.expert, expert.ego)
        assert log.agents.ids == expert.agents.ids
        for name in ("x", "y", "heading", "vx", "vy", "valid"):
            np.testing.assert_array_equal(getattr(log.agents, name), getattr(expert.agents, name))
    travelled = [np.hypot(*(log.ego[-1, :2] - log.ego[0, :2])) for log in (driven, stopped)]
    assert travelled[0] > travelled[1] + 20.0  # very different egos, identical agents


# ---------------------------------------------------------------------------------------------- benchmark
@needs_data
def test_bench_recorded_suites(tmp_path):
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    from interact.bench.runner import OK, read_results, run_benchmark

    # One known scene of ../shared/data/commonroad (the folder also holds files of other forms, e.g. map-only).
    cr_dir = tmp_path / "commonroad"
    cr_dir.mkdir()
    (cr_dir / "FRA_Anglet-1_1_T-1.xml").symlink_to(Path(CR_DIR) / "FRA_Anglet-1_1_T-1.xml")
    suites = [f"commonroad:{cr_dir}", f"av2:{AV2_DIR}"]
    out = tmp_path / "out"
    run_benchmark(suites, ["pdm-closed"], out, workers=0, limit=1, progress=False)
    rows = read_results(out / "results.parquet")
    assert [(r["scenario_id"], r["suite"]) for r in rows] == [
        ("FRA_Anglet-1_1_T-1", suites[0]), ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", suites[1])]
    for row in rows:
        assert row["status"] == OK and row["mode"] == NONREACTIVE and row["density"] == "recorded"
        assert row["goal_reached"] in (0.0, 1.0) and "lane_changes_to_goal" not in row
        log = RunLog.load(out / "logs" / "pdm-closed" / row["scenario_id"])
        assert row["score"] == pytest.approx(cls_score(log)["score"])  # goal_reached stays out of the score
    config = json.loads((out / "config.json").read_text())
    assert config["mode"] == "reactive" and config["seeds"] == {r["scenario_id"]: 0 for r in rows}
    summary = json.loads((out / "summary.json").read_text())
    assert "goal_reached" in summary["planners"]["pdm-closed"]["terms"]


def test_bench_nonreactive_mode_and_resume(tmp_path):
    from interact.bench.runner import read_results, run_benchmark

    run = {"suites": ["smoke"], "planners": ["pdm-closed"], "limit": 1, "workers": 0, "progress": False}
    run_benchmark(out_dir=tmp_path, mode=NONREACTIVE, **run)
    (row,) = read_results(tmp_path / "results.parquet")
    assert row["mode"] == NONREACTIVE and row["status"] == "ok"
    assert json.loads((tmp_path / "config.json").read_text())["mode"] == NONREACTIVE
    assert RunLog.load(tmp_path / "logs" / "pdm-closed" / row["scenario_id"]).metadata["mode"] == NONREACTIVE
    # A reactive resume does not take the non-reactive row for finished work.
    run_benchmark(out_dir=tmp_path, mode="reactive", resume=True, **run)
    (row,) = read_results(tmp_path / "results.parquet")
    assert row["mode"] == "reactive"


def test_bench_recorded_suite_errors(tmp_path):
    from interact.bench.runner import recorded_scenarios, run_benchmark
    from interact.cli import main

    with pytest.raises(ValueError, match="unknown suite 'lidar:"):
        recorded_scenarios(f"lidar:{tmp_path}")
    with pytest.raises(ValueError, match="is not a directory"):
        recorded_scenarios(f"commonroad:{tmp_path / 'missing'}")
    with pytest.raises(ValueError, match=r"no \*.xml / \*.pb files in"):
        recorded_scenarios(f"commonroad:{tmp_path}")
    with pytest.raises(ValueError, match="no scenario folders"):
        recorded_scenarios(f"av2:{tmp_path}")
    with pytest.raises(ValueError, match="unknown mode 'replay'"):
        run_benchmark(["smoke"], ["pdm-closed"], tmp_path / "out", mode="replay")
    assert main(["bench", "--suite", f"commonroad:{tmp_path}", "--planner", "pdm-closed", "--out",
                 str(tmp_path / "out")]) == 2
    if DATA.is_dir():
        with pytest.raises(ValueError, match="'idm' is SUMO's driver"):
            run_benchmark([f"av2:{AV2_DIR}"], ["idm"], tmp_path / "out")


@needs_data
def test_replay_ends_at_the_finish_goal():
    """A replay with a ``finish`` goal (the SUMO scenarios' goal) ends when the ego reaches it, as closed_loop."""
    from interact.sim.goal import Goal

    replay = replay_from_import(load(RECORDINGS[0]))  # FRA_Anglet: 33 steps at about 7 m/s
    xy, s = replay.road.chain_polyline(replay.route.lane_ids)
    ego_s = project_to_polyline(center_xy(replay.start, replay.vehicle)[None], xy, s)[0][0]
    finish = Goal(xy, s, float(ego_s) + 10.0)
    log = log_replay(dataclasses.replace(replay, finish=finish), PDMClosedPlanner())
    step = log.metadata["goal_reached_step"]
    assert step == log.num_steps - 1 < replay.steps and finish.first_reached(log.ego, log.vehicle) == step
    assert log.agents.x.shape[0] == log.num_steps and log.plan_xy.shape[0] == log.num_steps
