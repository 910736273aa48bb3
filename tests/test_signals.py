"""Traffic signals: the scene field and its file (version 2, version 1 still read), validation, the stop-line
pseudo-agents of ``with_signal_stops``, PDM-Closed stopping at a red line, and the signals SUMO reports."""

from __future__ import annotations

import dataclasses
import json
import tempfile

import numpy as np
import pytest

from interact.core.control import track
from interact.core.dynamics import StateIndex, state_from_ego
from interact.core.errors import InvalidSceneError
from interact.core.roadmap import LaneKind
from interact.core.scene_file import load_scene, scene_from_dict, scene_to_dict
from interact.core.types import AgentType, EgoState, Scene, SignalState
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.planning.signals import SIGNAL_AGENT_PREFIX, SignalStopConfig, signals_to_stop_for, with_signal_stops
from interact.scenes.synthetic import RoadSpec, Vehicle, make_scene

ROAD = RoadSpec(num_lanes=2, length=300.0)
"""Two straight lanes along +x, segments of 50 m: lane ``"2_0"`` starts at x = 100 m, y = 0."""
LINE_X = 100.0
FRONT = 4.049  # rear axle -> front bumper of the default vehicle [m]


def _scene(state: str = "red", front_to_line: float = 40.0, speed: float = 10.0, vehicles=()) -> Scene:
    """The ego on lane 0 with its front bumper ``front_to_line`` [m] before a signal controlling lane ``2_0``."""
    scene = make_scene(ROAD, ego_lane=0, ego_s=LINE_X - front_to_line - FRONT, ego_speed=speed,
                       vehicles=list(vehicles))
    return dataclasses.replace(scene, signals=(SignalState("2_0", state, (LINE_X, 0.0), 0.0),))


# --------------------------------------------------------------------------------------------- scene file
def test_round_trip_keeps_the_signals(tmp_path):
    scene = dataclasses.replace(_scene(), signals=(
        SignalState("2_0", "red", (LINE_X, 0.0), 0.0), SignalState("2_1", "amber", (LINE_X, 3.5), 0.0),
        SignalState("3_0", "green", (150.0, 0.1 + 0.2), -np.pi), SignalState("4_1", "unknown", (200.0, 3.5), 1e-3),
    ))
    path = scene.save(tmp_path / "s.json")
    loaded = Scene.load(path)
    assert loaded.signals == scene.signals  # floats round-trip exactly
    assert scene_to_dict(loaded) == json.loads(path.read_text())
    assert json.loads(path.read_text())["signals"][1] == {
        "lane_id": "2_1", "state": "amber", "stop_xy": [100.0, 3.5], "stop_heading": 0.0}


def test_a_version_1_file_loads_as_a_scene_without_signals(tmp_path):
    doc = scene_to_dict(_scene())
    del doc["signals"]
    doc["version"] = 1
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(doc))
    scene = load_scene(path)
    assert scene.signals == () and scene.agents.num == 0 and scene.route.lane_ids[0] == "1_0"
    # A version-1 document has no signals field; one there is unknown, as any other.
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict({**doc, "signals": []})
    assert info.value.field == "signals" and "version 1" in str(info.value)


def test_a_version_2_document_needs_its_signals():
    doc = scene_to_dict(_scene())
    del doc["signals"]
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict(doc)
    assert info.value.field == "signals"


@pytest.mark.parametrize(("signal", "field"), [
    ({"state": "purple"}, "signals[0].state"),
    ({"state": 1}, "signals[0].state"),
    ({"lane_id": 7}, "signals[0].lane_id"),
    ({"lane_id": "nowhere"}, "signals[0].lane_id"),
    ({"stop_xy": [1.0]}, "signals[0].stop_xy"),
    ({"stop_xy": ["a", 0.0]}, "signals[0].stop_xy"),
    ({"stop_heading": None}, "signals[0].stop_heading"),
    ({"stop_heading": 4.0}, "signals[0].stop_heading"),
    ({"colour": "red"}, "signals[0].colour"),
])
def test_invalid_signal_in_a_file_names_the_field(signal, field):
    doc = scene_to_dict(_scene())
    doc["signals"][0].update(signal)
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict(json.loads(json.dumps(doc)))
    assert info.value.field == field, str(info.value)


@pytest.mark.parametrize(("signal", "field"), [
    (SignalState("nowhere", "red", (LINE_X, 0.0), 0.0), "signals[1].lane_id"),
    (SignalState("2_0", "red", (LINE_X, 0.0), 0.0), "signals[1].lane_id"),  # a second signal for one lane
    (SignalState("2_1", "flashing", (LINE_X, 3.5), 0.0), "signals[1].state"),
    (SignalState("2_1", "red", (LINE_X, float("nan")), 0.0), "signals[1].stop_xy[1]"),
    (SignalState("2_1", "red", (LINE_X, float("inf")), 0.0), "signals[1].stop_xy[1]"),
    (SignalState("2_1", "red", (LINE_X, 3.5, 0.0), 0.0), "signals[1].stop_xy"),
    (SignalState("2_1", "red", (LINE_X, 3.5), float("nan")), "signals[1].stop_heading"),
    (("2_1", "red"), "signals[1]"),
])
def test_invalid_signal_in_memory_names_the_field(signal, field):
    scene = _scene()
    with pytest.raises(InvalidSceneError) as info:
        dataclasses.replace(scene, signals=scene.signals + (signal,)).validate()
    assert info.value.field == field, str(info.value)


# --------------------------------------------------------------------------------------------- stop lines
def test_red_puts_a_still_static_box_at_the_stop_line():
    scene = _scene("red", vehicles=[Vehicle(1, 60.0, 8.0)])
    out = with_signal_stops(scene)
    assert out.agents.num == scene.agents.num + 1
    assert out.agents.ids[:-1] == scene.agents.ids and out.agents.ids[-1] == SIGNAL_AGENT_PREFIX + "2_0"
    np.testing.assert_array_equal(out.agents.x[:-1], scene.agents.x)  # the real agents are untouched
    box = out.agents.select(np.array([out.agents.num - 1]))
    assert box.types[0] == AgentType.STATIC and box.valid.all()
    assert np.all(box.vx == 0.0) and np.all(box.vy == 0.0) and np.all(box.heading == 0.0)
    length = SignalStopConfig().box_length
    np.testing.assert_allclose(box.x, LINE_X + 0.5 * length)  # near face on the line
    np.testing.assert_allclose(box.y, 0.0)
    assert box.length[0] == length and box.width[0] == ROAD.lane_width
    out.validate()
    assert scene.agents.num == 1  # the input scene is unchanged


@pytest.mark.parametrize("state", ["green", "unknown"])
def test_green_and_unknown_add_nothing(state):
    scene = _scene(state)
    assert with_signal_stops(scene) is scene


def test_no_box_once_the_front_bumper_is_over_the_line():
    assert with_signal_stops(_scene("red", front_to_line=-0.5, speed=2.0)).agents.num == 0
    assert with_signal_stops(_scene("red", front_to_line=0.5, speed=2.0)).agents.num == 1


def test_amber_stops_only_where_a_comfortable_stop_is_possible():
    # 10 m/s at 3 m/s^2 needs 16.7 m.
    assert with_signal_stops(_scene("amber", front_to_line=20.0, speed=10.0)).agents.num == 1
    assert with_signal_stops(_scene("amber", front_to_line=15.0, speed=10.0)).agents.num == 0
    assert with_signal_stops(_scene("amber", front_to_line=1.0, speed=0.0)).agents.num == 1


def test_red_too_close_to_stop_even_hard_is_driven_through():
    # 14 m/s at 4.05 m/s^2 needs 24.2 m: closer, the ego is committed and must not stop inside the junction.
    assert with_signal_stops(_scene("red", front_to_line=20.0, speed=14.0)).agents.num == 0
    assert with_signal_stops(_scene("red", front_to_line=26.0, speed=14.0)).agents.num == 1


def test_only_signals_on_the_way_ahead_within_reach():
    scene = _scene("red")
    signals = (
        SignalState("2_1", "red", (LINE_X, 3.5), 0.0),  # the neighbour lane's line: a lane change target
        SignalState("0_0", "red", (0.0, 0.0), 0.0),  # behind the ego
        SignalState("5_0", "red", (250.0, 0.0), 0.0),  # 196 m ahead: beyond 8 s at 15 m/s
    )
    scene = dataclasses.replace(scene, signals=scene.signals + signals)
    assert [s.lane_id for s in signals_to_stop_for(scene)] == ["2_0", "2_1"]
    lanes = dict(scene.map.lanes)
    lanes["x"] = dataclasses.replace(lanes["2_0"], id="x", kind=LaneKind.CONNECTOR, left=None, right=None,
                                     successors=(), predecessors=())  # off the road ahead, same place
    off_way = dataclasses.replace(scene, map=dataclasses.replace(scene.map, lanes=lanes),
                                  signals=(SignalState("x", "red", (LINE_X, 0.0), 0.0),))
    assert signals_to_stop_for(off_way) == ()


# --------------------------------------------------------------------------------------------- PDM-Closed
def _drive(scene: Scene, steps: int, planner=None) -> np.ndarray:
    """A planner (default PDM-Closed) in closed loop on the fixed ``scene`` (the engine's loop: plan, track one step
    with lags)."""
    planner, state = planner or PDMClosedPlanner(), state_from_ego(scene.ego)
    states = [state]
    for t in range(steps):
        ego = EgoState(*(float(v) for v in state))
        result = planner.plan(dataclasses.replace(scene, ego=ego, timestep=t))
        assert not result.fell_back
        _, rolled = track(state, result.trajectory.poses[None], scene.vehicle, num_steps=1, lags=True)
        state = rolled[0, 1].copy()
        states.append(state)
    return np.array(states)


def _front_x(poses: np.ndarray) -> np.ndarray:
    return poses[..., 0] + FRONT * np.cos(poses[..., 2])


@pytest.mark.parametrize("front_to_line", [40.0, 80.0])  # 80 m: beyond PDM's 50 m object radius
def test_pdm_closed_plans_to_stop_behind_a_red_line(front_to_line):
    scene = _scene("red", front_to_line=front_to_line, speed=10.0)
    result = PDMClosedPlanner().plan(scene)
    front = _front_x(result.trajectory.poses)
    assert front.max() < LINE_X
    assert result.trajectory.speed[-1] < (0.5 if front_to_line < 50.0 else 4.0)  # the far one: still braking at 8 s
    assert result.predictions.xy.shape[1] == 1  # the planner's scene holds the stop-line box
    green = PDMClosedPlanner().plan(dataclasses.replace(scene, signals=(
        dataclasses.replace(scene.signals[0], state="green"),)))
    assert _front_x(green.trajectory.poses).max() > LINE_X


def test_pdm_closed_stops_at_a_red_line_in_closed_loop_and_drives_on_green():
    red = _drive(_scene("red", front_to_line=40.0, speed=10.0), 100)
    front = _front_x(red[:, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]])
    assert front.max() < LINE_X and LINE_X - front[-1] < 3.0  # at the line, not short of it
    assert red[-1, StateIndex.SPEED] < 0.1
    green = _drive(_scene("green", front_to_line=40.0, speed=10.0), 60)
    assert _front_x(green[-1, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]]) > LINE_X + 10.0


def test_interact_stops_at_a_red_line_in_closed_loop_and_drives_on_green():
    from interact.planning.cem import CEMConfig
    from interact.planning.interact_planner import InteractConfig, InteractPlanner

    def interact():
        return InteractPlanner(InteractConfig(cem=CEMConfig(iterations=3)))

    red = _drive(_scene("red", front_to_line=40.0, speed=10.0), 100, interact())
    front = _front_x(red[:, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]])
    assert front.max() < LINE_X and LINE_X - front[-1] < 4.0
    assert red[-1, StateIndex.SPEED] < 0.1
    green = _drive(_scene("green", front_to_line=40.0, speed=10.0), 60, interact())
    assert _front_x(green[-1, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]]) > LINE_X + 10.0


# --------------------------------------------------------------------------------------------- SUMO
class _Recorder:
    """PDM-Closed that keeps every scene it is given and whether its own scene held stop-line boxes."""

    name = "recorder"

    def __init__(self):
        self.scenes, self.boxes = [], []
        self._pdm = PDMClosedPlanner()

    def plan(self, scene):
        self.scenes.append(scene)
        result = self._pdm.plan(scene)
        self.boxes.append(result.predictions.xy.shape[1] - scene.agents.num)
        return result


def test_sumo_reports_red_and_green_signals_of_the_nominal_grid_and_metrics_never_see_the_boxes():
    from interact.sim.engine import closed_loop
    from interact.sim.scenarios import make_run, scenario_spec

    spec = scenario_spec("nominal-dh-oc-g0-s606")
    recorder = _Recorder()
    with tempfile.TemporaryDirectory() as tmp:
        run = dataclasses.replace(make_run(spec, tmp), steps=30)
        log = closed_loop(run, recorder, expert=False)
    road = log.map
    first = recorder.scenes[0].signals
    states = {s.state for s in first}
    assert {"red", "green"} <= states and states <= {"red", "amber", "green"}
    assert len(first) == 4 * 12  # four junctions of four single-lane arms, three links each
    for sig in first:
        lane = road.lanes[sig.lane_id]
        assert lane.kind == LaneKind.CONNECTOR and len(lane.predecessors) == 1
        incoming = road.lanes[lane.predecessors[0]]
        np.testing.assert_allclose(sig.stop_xy, incoming.centerline[-1])  # the incoming lane's end
    # Every step's scene has the signals, and the ego's first route connector is red at the start.
    assert all(len(s.signals) == len(first) for s in recorder.scenes)
    route_connector = next(lane for lane in run.route_lanes if lane.startswith(":"))
    assert {s.lane_id: s.state for s in first}[route_connector] == "red"
    assert max(recorder.boxes) >= 1  # the planner stopped for it ...
    assert not any(i.startswith(SIGNAL_AGENT_PREFIX) for i in log.agents.ids)  # ... the scored tracks never see it
