"""Log replay that means something (issue 13, item 3): a start consistent with the logged state, the recorded ego
scored as its own row (``--planner log``), nuPlan's non-reactive caveat on collisions, the reactive (IDM) replay,
skipped rows for files that are no planning scene, and the per-scene differences of ``interact compare``.

The recorded scenes are read from ../shared/data (skipped with the reason when absent; never copied here)."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import pytest

from interact.core.comfort import comfortable
from interact.core.dynamics import STATE_DIM, StateIndex
from interact.core.timing import DT
from interact.core.types import AgentType, VehicleParams
from interact.sim.log import Tracks
from interact.sim.metrics import cls_score
from interact.sim.replay import (
    NONREACTIVE,
    OFF_LOG_M,
    REACTIVE,
    NoRecordedEgo,
    ReactiveConfig,
    _ReactiveAgents,
    blind_collisions,
    expert_replay,
    log_replay,
    recorded_ego_states,
    replay_from_import,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
AV2 = DATA / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
WOMD = DATA / "womd" / "womd_scenario_input.tfrecord"
CR = DATA / "commonroad"
RECORDED_EGO = ["av2", "womd"]


@functools.cache  # an ImportedScene is immutable; importing takes up to a second
def load(name: str):
    if name == "av2":
        pytest.importorskip("pyarrow", reason="needs the [av2] extra (pyarrow)")
        if not AV2.is_dir():
            pytest.skip(f"Argoverse 2 scenario not found at {AV2} (see ../shared/data/README.md)")
        from interact.io.av2 import import_av2

        return import_av2(AV2)
    if name == "womd":
        pytest.importorskip("google.protobuf", reason="needs the [womd] extra (protobuf)")
        if not WOMD.is_file():
            pytest.skip(f"Waymo Open Motion record not found at {WOMD} (see ../shared/data/README.md)")
        from interact.io.womd import import_womd

        return import_womd(WOMD)
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    if not (CR / name).is_file():
        pytest.skip(f"CommonRoad file not found at {CR / name} (see ../shared/data/README.md)")
    from interact.io.commonroad import import_commonroad

    return import_commonroad(CR / name)


class Hold:
    """Plans to stay where the ego is (the tracker brakes it to a stop): an ego that leaves its logged path."""

    name = "hold"

    def plan(self, scene):
        from interact.core.types import Trajectory
        from interact.planning.result import PlanResult

        poses = np.repeat([[scene.ego.x, scene.ego.y, scene.ego.heading]], 81, axis=0)
        empty = np.zeros((0, 81, 7))
        return PlanResult(Trajectory(poses, np.zeros(81), np.zeros(81)), 0, empty, empty, None, {}, {})


# ---------------------------------------------------------------------------------------------- the start
@pytest.mark.parametrize("name", RECORDED_EGO)
def test_recorded_ego_derivatives_use_the_history_before_the_start(name):
    imported = load(name)
    replay = replay_from_import(imported)
    track, t0 = imported.ego, replay.start_step
    rows = np.flatnonzero(track.valid)
    assert rows[0] < t0  # the recording has history before the start
    central = np.gradient(track.speed[rows], rows * DT)[np.searchsorted(rows, t0)]
    one_sided = (track.speed[t0 + 1] - track.speed[t0]) / DT
    assert replay.expert[0, StateIndex.ACCEL] == pytest.approx(central)
    assert central != pytest.approx(one_sided)  # the cut-first difference was another acceleration
    # The start state is the logged one, the same state as the log row's first.
    np.testing.assert_array_equal(replay.start, replay.expert[0])
    assert (replay.start[StateIndex.X], replay.start[StateIndex.Y]) == (imported.scene.ego.x, imported.scene.ego.y)


def test_steering_from_the_yaw_rate():
    imported = load("womd")
    vehicle = imported.scene.vehicle
    states = recorded_ego_states(imported.ego, 10, 90, vehicle)
    v, omega, delta = states[:, StateIndex.SPEED], states[:, StateIndex.YAW_RATE], states[:, StateIndex.STEER]
    moving = v >= 0.5
    np.testing.assert_allclose(np.tan(delta[moving]) * v[moving] / vehicle.wheel_base, omega[moving], atol=1e-9)
    assert not recorded_ego_states(imported.ego, 10, 90)[:, StateIndex.STEER].any()  # no vehicle: no steering


@pytest.mark.parametrize("name", RECORDED_EGO)
def test_log_row_comfort_is_its_own_trajectorys(name):
    replay = replay_from_import(load(name))
    log = expert_replay(replay)
    np.testing.assert_array_equal(log.ego, replay.expert)
    assert log.num_steps == replay.steps + 1 and log.plan_xy is None and log.metadata["planner"] == "log"
    scores = cls_score(log)
    own = bool(comfortable(replay.expert, DT, replay.vehicle.rear_axle_to_center))
    assert scores["ego_is_comfortable"] == float(own) == 1.0  # the human drove smoothly, from the first step
    assert scores["ego_progress_along_expert_route"] == 1.0 and scores["score"] == 1.0
    assert blind_collisions(log).blind == 0  # on its logged path: nothing blind about its collisions


@pytest.mark.parametrize("name", RECORDED_EGO)
def test_planner_run_starts_without_a_jerk(name):
    """A planner that brakes to a stop from the logged state: its run's first samples are the tracker's response to
    the logged state, not a jump from another estimate of it."""
    replay = replay_from_import(load(name))
    log = log_replay(replay, Hold())
    np.testing.assert_array_equal(log.ego[0], replay.expert[0])
    assert log.metadata["mode"] == NONREACTIVE


def test_commonroad_has_no_log_row():
    replay = replay_from_import(load("USA_US101-3_3_T-1.xml"))
    with pytest.raises(NoRecordedEgo, match="no recorded ego"):
        expert_replay(replay)


# ---------------------------------------------------------------------------------------------- caveat
def test_blind_collision_marked_where_the_ego_is_off_its_log():
    replay = replay_from_import(load("womd"))
    log = expert_replay(replay)
    tr = log.agents
    # Move the ego onto a vehicle's box at one step: a collision with an agent that replays while the ego is
    # metres off its logged position.
    a = next(i for i in range(tr.num) if tr.types[i] == AgentType.VEHICLE and tr.valid[20, i])
    ego = log.ego.copy()
    d = log.vehicle.rear_axle_to_center
    ego[20, StateIndex.X] = tr.x[20, a] - d * np.cos(tr.heading[20, a])
    ego[20, StateIndex.Y] = tr.y[20, a] - d * np.sin(tr.heading[20, a])
    ego[20, StateIndex.HEADING] = tr.heading[20, a]
    moved = dataclasses.replace(log, ego=ego)
    result = blind_collisions(moved)
    event = next(e for e in result.events if e["track"] == tr.ids[a])
    assert event["step"] == 20 and event["off_log_m"] > OFF_LOG_M
    assert result.blind >= 1 and result.collisions >= result.blind
    # Without a recorded ego nothing in the recording reacted to this ego: every collision is blind.
    no_log = dataclasses.replace(moved, metadata={**moved.metadata, "expert": "goal_region"})
    assert blind_collisions(no_log).blind == result.collisions
    # SUMO's reactive closed loop: no caveat.
    assert blind_collisions(dataclasses.replace(moved, metadata={"mode": "reactive"})) is None


# ---------------------------------------------------------------------------------------------- reactive replay
def _line_agent(steps: int, speed: float) -> Tracks:
    """One vehicle driving along +x from x = 0 at ``speed`` [m/s] for ``steps`` + 1 rows."""
    x = (np.arange(steps + 1) * speed * DT)[:, None]
    zeros = np.zeros_like(x)
    return Tracks(("car",), np.array([AgentType.VEHICLE], np.int8), np.array([4.5]), np.array([1.9]), x, zeros.copy(),
                  zeros.copy(), np.full_like(x, speed), zeros.copy(), np.ones_like(x, dtype=bool))


def _ego_at(x: float, y: float) -> np.ndarray:
    state = np.zeros(STATE_DIM)
    state[StateIndex.X], state[StateIndex.Y] = x, y
    return state


def test_reactive_agent_brakes_for_the_ego_on_its_path():
    vehicle, steps = VehicleParams(), 80
    agents = _ReactiveAgents(_line_agent(steps, 10.0), 0, vehicle, ReactiveConfig())
    ego = _ego_at(40.0, 0.0)  # stopped across the agent's logged path, 40 m ahead
    for row in range(steps):
        agents.advance(row, ego)
    front = agents.tracks.x[-1, 0] + 4.5 / 2
    rear = ego[StateIndex.X] + vehicle.rear_axle_to_center - vehicle.length / 2
    assert 0.0 < rear - front < 4.0  # stopped behind the ego, near IDM's minimum gap, no collision
    assert agents.tracks.vx[-1, 0] < 0.5 and agents.held == {"car"}  # creeping to the gap, as IDM does
    assert np.all(np.diff(agents.tracks.x[:, 0]) >= 0.0)  # brakes, never backs up


def test_reactive_agent_replays_exactly_when_the_ego_is_elsewhere():
    steps = 50
    recorded = _line_agent(steps, 10.0)
    agents = _ReactiveAgents(recorded, 0, VehicleParams(), ReactiveConfig())
    for row in range(steps):
        agents.advance(row, _ego_at(20.0, 15.0))  # beside its path, 15 m across
    np.testing.assert_array_equal(agents.tracks.x, recorded.x)
    assert not agents.held


def test_reactive_replay_of_a_recording():
    replay = replay_from_import(load("womd"), max_steps=30)
    blind = log_replay(replay, Hold())
    reactive = log_replay(replay, Hold(), reactive=ReactiveConfig())
    assert reactive.metadata["mode"] == REACTIVE
    held = set(reactive.metadata["reacted"])
    for a, track in enumerate(reactive.agents.ids):  # the others replay their log exactly
        if track not in held:
            np.testing.assert_array_equal(reactive.agents.x[:, a], blind.agents.x[:, a])
    caveat = blind_collisions(reactive)
    assert caveat is not None and caveat.collisions <= blind_collisions(blind).collisions + len(held)


# ---------------------------------------------------------------------------------------------- benchmark
def _recorded_folders(tmp_path: Path) -> tuple[Path, Path]:
    """A commonroad folder of links to a planning scene and a problem-only file, and a womd folder."""
    for name in ("USA_US101-3_3_T-1.xml", "test_reading_planning_problem.xml"):
        load("USA_US101-3_3_T-1.xml")  # skips without the data or the extra
        (tmp_path / "cr").mkdir(exist_ok=True)
        (tmp_path / "cr" / name).symlink_to(CR / name)
    load("womd")
    (tmp_path / "womd").mkdir()
    (tmp_path / "womd" / WOMD.name).symlink_to(WOMD)
    return tmp_path / "cr", tmp_path / "womd"


def test_bench_log_row_and_skipped_rows(tmp_path):
    from interact.bench.runner import SKIPPED, read_results, run_benchmark

    cr, womd = _recorded_folders(tmp_path)
    out = tmp_path / "out"
    summary = run_benchmark([f"commonroad:{cr}", f"womd:{womd}"], ["log"], out, workers=0, progress=False)
    assert summary["failures"] == []
    skipped = {s["scenario_id"]: s["reason"] for s in summary["skipped"]}
    assert skipped["test_reading_planning_problem"].startswith("skipped: planning problem only, not a planning scene")
    assert "no recorded ego" in skipped["USA_US101-3_3_T-1"]
    rows = read_results(out / "results.parquet")
    assert [(r["scenario_id"], r["planner"], r["status"]) for r in rows] == [("womd_scenario_input", "log", "ok")]
    row = rows[0]
    assert row["score"] == 1.0 and row["ego_is_comfortable"] == 1.0 and row["collisions_blind"] == 0
    assert all(r["status"] != SKIPPED for r in rows)
    assert "collisions_blind" not in summary["planners"]["log"]["terms"]  # a diagnostic, not a term
    config = json.loads((out / "config.json").read_text())
    assert config["planners"]["log"]["type"] == "recorded-ego" and config["reactive_replay"] is False


def test_bench_cli_reactive_log(tmp_path, capsys):
    from interact.bench.runner import read_results
    from interact.cli import main

    _, womd = _recorded_folders(tmp_path)
    out = tmp_path / "out"
    code = main(["bench", "--suite", f"womd:{womd}", "--planner", "log", "--reactive", "--workers", "0",
                 "--out", str(out)])
    assert code == 0
    assert [r["mode"] for r in read_results(out / "results.parquet")] == ["reactive"]


def test_log_planner_refused_on_a_simulated_suite(tmp_path):
    from interact.bench.runner import run_benchmark

    with pytest.raises(ValueError, match="planner 'log' is a recording's ego"):
        run_benchmark(["smoke"], ["log"], tmp_path / "out", workers=0, progress=False)


# ---------------------------------------------------------------------------------------------- compare
def test_scene_differences():
    from interact.bench.compare import scene_differences

    def row(scenario, score, **terms):
        return {"scenario_id": scenario, "suite": "s", "planner": "p", "mode": NONREACTIVE, "status": "ok",
                "score": score, "multiplicative": 1.0, "weighted": score, **terms}

    pairs = [(row("a", 0.5, ego_is_comfortable=0.0, speed_limit_compliance=1.0, collisions_blind=1),
              row("a", 1.0, ego_is_comfortable=1.0, speed_limit_compliance=1.0, collisions_blind=0)),
             (row("b", 1.0, ego_is_comfortable=1.0), row("b", 0.995, ego_is_comfortable=1.0))]
    (only,) = scene_differences(pairs)
    assert (only.scenario_id, only.difference) == ("a", -0.5)
    assert only.terms == {"ego_is_comfortable": (0.0, 1.0), "collisions_blind": (1, 0)}
