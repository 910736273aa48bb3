"""CommonRoad variants built with commonroad-io's own writer: other time steps (resampled to 0.1 s, headings across
+-pi), every goal form, 2024 protobuf scenarios (three files) and map-only files, traffic lights into the scene's
signals, large maps cropped; and the map-only / problem-only files of ../shared/data."""

from __future__ import annotations

import copy
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import shapely

pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")

from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile  # noqa: E402
from commonroad.common.reader.file_reader_xml import XMLFileReader  # noqa: E402
from commonroad.common.util import AngleInterval, FileFormat, Interval  # noqa: E402
from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape  # noqa: E402
from commonroad.geometry.occupancy.circle_occupancy import CircleOccupancy  # noqa: E402
from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup  # noqa: E402
from commonroad.geometry.occupancy.polygon_occupancy import PolygonOccupancy  # noqa: E402
from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy  # noqa: E402
from commonroad.planning.goal import GoalRegion  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet  # noqa: E402
from commonroad.prediction.prediction import TrajectoryPrediction  # noqa: E402
from commonroad.scenario.lanelet import Bound, Lanelet, LaneletNetwork  # noqa: E402
from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType  # noqa: E402
from commonroad.scenario.scenario import Scenario, Tag  # noqa: E402
from commonroad.scenario.state import CustomState, InitialState  # noqa: E402
from commonroad.scenario.trajectory import Trajectory  # noqa: E402

from interact.core.types import Scene  # noqa: E402
from interact.io.commonroad import CommonRoadImportError, import_commonroad  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "commonroad"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real driving data not found at {DATA} "
                                                          "(see ../shared/data/README.md)")


def read(path: Path):
    return XMLFileReader(str(path)).open()


def write(scenario, problems, path: Path, fmt=FileFormat.XML) -> Path:
    writer = CommonRoadFileWriter(scenario, problems, author="interact tests", affiliation="-", source="-",
                                  decimal_precision=10, file_format=fmt)
    with warnings.catch_warnings():  # the writer warns per lanelet without a type (the default is written)
        warnings.simplefilter("ignore", UserWarning)
        writer.write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    return path


def straight_road(length: float = 200.0, lanes: int = 2, far_lanes: bool = False, bounds: bool = False
                  ) -> LaneletNetwork:
    """Parallel eastbound lanelets 3.5 m wide from x = -20 (lane 1 at y = 0); ``far_lanes``: also a lanelet 5 km
    away, so that the map exceeds the raster budget; ``bounds``: boundaries as ``Bound`` objects with ids (the
    2024 protobuf writer needs them)."""
    x = np.linspace(-20.0, length - 20.0, 41)
    lanelets = []
    for k in range(lanes):
        y = 3.5 * k
        left, right = np.stack([x, np.full_like(x, y + 1.75)], 1), np.stack([x, np.full_like(x, y - 1.75)], 1)
        if bounds:
            left, right = Bound(100 + 2 * k + 1, left), Bound(100 + 2 * k, right)
        lanelets.append(Lanelet(left, np.stack([x, np.full_like(x, y)], 1), right, k + 1,
                                adjacent_left=k + 2 if k + 1 < lanes else None,
                                adjacent_left_same_direction=True if k + 1 < lanes else None,
                                adjacent_right=k if k > 0 else None,
                                adjacent_right_same_direction=True if k > 0 else None))
    if far_lanes:
        y = 5000.0
        lanelets.append(Lanelet(np.stack([x, np.full_like(x, y + 1.75)], 1), np.stack([x, np.full_like(x, y)], 1),
                                np.stack([x, np.full_like(x, y - 1.75)], 1), 99))
    return LaneletNetwork.create_from_lanelet_list(lanelets)


def ego_problem(goal_states, lanelets=None, problem_id: int = 1000) -> PlanningProblemSet:
    init = InitialState(time_step=0, position=np.array([0.0, 0.0]), orientation=0.0, velocity=8.0,
                        acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
    return PlanningProblemSet([PlanningProblem(problem_id, init, GoalRegion(goal_states, lanelets))])


def vehicle(obstacle_id: int, xs, ys, headings, speed: float, dt_steps: int = 1) -> DynamicObstacle:
    """A car along the given centre positions and orientations, one state per file step."""
    shape = RectObstacleShape(length=4.5, width=1.8)
    states = [CustomState(time_step=k, position=np.array([x, y]), orientation=h, velocity=speed)
              for k, (x, y, h) in enumerate(zip(xs, ys, headings, strict=True))]
    init = InitialState(time_step=0, position=states[0].position, orientation=states[0].orientation, velocity=speed,
                        acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)
    return DynamicObstacle(obstacle_id, ObstacleType.CAR, shape, init,
                           TrajectoryPrediction(Trajectory(1, states[1:]), shape))


def scenario_of(network: LaneletNetwork, dt: float, obstacles=()) -> Scenario:
    scenario = Scenario(dt, tags={Tag.URBAN})
    scenario.add_objects(network)
    for obstacle in obstacles:
        scenario.add_objects(obstacle)
    return scenario


# ---------------------------------------------------------------------------------------------- time steps
@needs_data
def test_a_0_2_s_recording_is_resampled_to_0_1_s(tmp_path):
    """US-101 written again at 0.2 s (every second state): the import matches the 0.1 s original at the shared
    time stamps to 1e-6 and interpolates the others."""
    original = import_commonroad(DATA / "USA_US101-3_3_T-1.xml")
    scenario, problems = read(DATA / "USA_US101-3_3_T-1.xml")
    coarse = Scenario(0.2, scenario_id=scenario.scenario_id, tags=scenario.tags)
    coarse.add_objects(scenario.lanelet_network)
    for obstacle in scenario.dynamic_obstacles:
        states = [s for s in obstacle.prediction.trajectory.state_list if s.time_step % 2 == 0]
        states = [copy.deepcopy(s) for s in states]
        for s in states:
            s.time_step //= 2
        coarse.add_objects(DynamicObstacle(obstacle.obstacle_id, obstacle.obstacle_type, obstacle.obstacle_shape,
                                           obstacle.initial_state,
                                           TrajectoryPrediction(Trajectory(1, states), obstacle.obstacle_shape)))
    for problem in problems.planning_problem_dict.values():
        for state in problem.goal.state_list:
            state.time_step = Interval(15, 16)
    imported = import_commonroad(write(coarse, problems, tmp_path / "us101_0.2s.xml"))
    a, b = imported.recorded, original.recorded
    assert imported.scene.metadata["time_step_s"] == 0.2
    assert a.ids == b.ids and a.x.shape[1] == b.x.shape[1] - (b.x.shape[1] - 1) % 2
    even = np.arange(0, a.x.shape[1], 2)
    for name in ("x", "y", "heading", "vx", "vy"):
        np.testing.assert_allclose(getattr(a, name)[:, even][a.valid[:, even]],
                                   getattr(b, name)[:, even][a.valid[:, even]], atol=1e-6)
    odd = np.arange(1, a.x.shape[1], 2)
    mask = a.valid[:, odd] & b.valid[:, odd]
    assert mask.sum() > 100
    err = np.hypot(a.x[:, odd] - b.x[:, odd], a.y[:, odd] - b.y[:, odd])[mask]
    assert err.max() < 0.05  # freeway traffic is nearly straight over 0.2 s
    assert imported.goal.steps == (30, 32)
    assert_plans(imported.scene)


def test_headings_interpolate_across_pi(tmp_path):
    """A westbound car whose recorded orientation flips between +pi - 0.02 and -pi + 0.02 every 0.3 s step: the
    0.1 s samples between stay near +-pi (a plain average would swing through 0)."""
    xs = 100.0 - 3.0 * np.arange(11)
    headings = np.where(np.arange(11) % 2 == 0, np.pi - 0.02, -np.pi + 0.02)
    scenario = scenario_of(straight_road(), 0.3, [vehicle(7, xs, np.full(11, 3.5), headings, 10.0)])
    problems = ego_problem([CustomState(time_step=Interval(0, 30))])
    imported = import_commonroad(write(scenario, problems, tmp_path / "west.xml"))
    h = imported.recorded.heading[0]
    assert imported.recorded.x.shape[1] == 31 and imported.recorded.valid[0].all()
    assert np.all(np.abs(np.abs(h) - np.pi) <= 0.02 + 1e-9)
    np.testing.assert_allclose(h[::3], np.where(np.arange(11) % 2 == 0, np.pi - 0.02, -np.pi + 0.02), atol=1e-9)
    np.testing.assert_allclose(imported.recorded.x[0, 1], 99.0, atol=1e-9)


def test_a_time_step_outside_the_supported_range_is_one_line(tmp_path):
    scenario = scenario_of(straight_road(), 2.0)
    path = write(scenario, ego_problem([CustomState(time_step=Interval(0, 3))]), tmp_path / "slow.xml")
    with pytest.raises(CommonRoadImportError, match=r"slow.xml: time step \(timeStepSize\) 2.0 s is outside"):
        import_commonroad(path)


# ---------------------------------------------------------------------------------------------- goals
def goal_forms():
    """(name, goal states, lanelets_of_goal_position, expected kind) for every goal form the format allows."""
    t = Interval(10, 40)
    return [
        # commonroad-io's GoalRegion refuses a point (the reader accepts one): written as a circle, edited below.
        ("point", [CustomState(position=CircleOccupancy(radius=1.0, circle_center=shapely.Point(60.0, 0.0)),
                               time_step=t)], None, "point"),
        ("rectangle", [CustomState(position=RectOccupancy(length=10.0, width=4.0, orientation=0.0,
                                                          rect_center=shapely.Point(60.0, 3.5)), time_step=t)],
         None, "shape"),
        ("circle", [CustomState(position=CircleOccupancy(radius=3.0, circle_center=shapely.Point(70.0, 0.0)),
                                time_step=t)], None, "shape"),
        ("polygon", [CustomState(position=PolygonOccupancy(shapely.Polygon([[50.0, -1.0], [60.0, -1.0], [60.0, 1.0],
                                                                     [50.0, 1.0]])), time_step=t)], None, "shape"),
        ("shape group", [CustomState(position=OccupancyGroup((
            RectOccupancy(length=4.0, width=2.0, orientation=0.0, rect_center=shapely.Point(60.0, 0.0)),
            CircleOccupancy(radius=2.0, circle_center=shapely.Point(80.0, 3.5)))), time_step=t)], None, "shape"),
        ("velocity and time", [CustomState(velocity=Interval(0.0, 20.0), time_step=t)], None, "time_only"),
        ("orientation and time", [CustomState(orientation=AngleInterval(-0.2, 0.2), time_step=t)], None, "time_only"),
    ]


@pytest.mark.parametrize("name, states, lanelets, kind", goal_forms(), ids=[g[0] for g in goal_forms()])
def test_every_goal_form_imports_and_plans(tmp_path, name, states, lanelets, kind):
    scenario = scenario_of(straight_road(), 0.1, [vehicle(7, 30.0 + 8.0 * 0.1 * np.arange(41), np.full(41, 3.5),
                                                          np.zeros(41), 8.0)])
    path = write(scenario, ego_problem(states, lanelets), tmp_path / "goal.xml")
    if kind == "point":
        tree = ET.parse(path)
        position = tree.getroot().find("planningProblem/goalState/position")
        position.remove(position.find("circle"))
        point = ET.SubElement(position, "point")
        ET.SubElement(point, "x").text, ET.SubElement(point, "y").text = "60.0", "0.0"
        tree.write(path)
    imported = import_commonroad(path)
    goal, scene = imported.goal, imported.scene
    assert scene.metadata["goal"]["kind"] == kind
    if kind == "point":
        np.testing.assert_allclose(goal.xy, [60.0, 0.0]) and not goal.shapes
    if kind == "shape":
        assert goal.shapes and not goal.lane_ids and goal.xy is None
    if kind in ("point", "shape"):
        assert scene.route.lane_ids[-1] in ("1", "2")
    assert_plans(scene)


def test_a_lanelet_goal_and_alternative_goal_states(tmp_path):
    """Two goal states (CommonRoad: either one): lanelet 2 late, or a circle on lanelet 1 early."""
    states = [CustomState(position=straight_road().find_lanelet_by_id(2).polygon, time_step=Interval(20, 40)),
              CustomState(position=CircleOccupancy(radius=3.0, circle_center=shapely.Point(40.0, 0.0)),
                          time_step=Interval(0, 10), velocity=Interval(0.0, 30.0))]
    path = write(scenario_of(straight_road(), 0.1), ego_problem(states, {0: [2]}), tmp_path / "lanelet_goal.xml")
    imported = import_commonroad(path)
    goal = imported.goal
    assert len(goal.alternatives) == 2 and goal.alternatives[0].lane_ids == ("2",)
    assert goal.alternatives[1].shapes and goal.alternatives[1].steps == (0, 10)
    assert goal.lane_ids == ("2",) and goal.steps == (0, 40)
    assert imported.scene.metadata["goal"]["kind"] == "lanelets+shape"


@needs_data
def test_the_planning_problem_file_s_goals_on_a_map(tmp_path):
    """../shared/data's test_reading_planning_problem.xml (a rectangle and a circle goal with time and velocity
    intervals) has no map: alone it is one clear line; on a road it imports with both goal states."""
    file = DATA / "test_reading_planning_problem.xml"
    with pytest.raises(CommonRoadImportError, match="planning problem only, not a planning scene: no lanelets"):
        import_commonroad(file)
    _, problems = read(file)
    imported = import_commonroad(write(scenario_of(straight_road(), 0.1), problems, tmp_path / "pp_on_road.xml"))
    rect, circle = imported.goal.alternatives
    assert rect.steps == (0, 1) and rect.speed == (0.0, 1.0) and len(rect.shapes[0]) == 4
    assert circle.steps == (1, 2) and len(circle.shapes[0]) == 32
    np.testing.assert_allclose(np.mean(circle.shapes[0], axis=0), [10.0, 0.0], atol=1e-9)
    assert_plans(imported.scene)


# ---------------------------------------------------------------------------------------------- files
@needs_data
@pytest.mark.parametrize("name", ["DEU_Starnberg-1_1_T-1.xml", "DEU_Starnberg-1_1_T-1.pb"])
def test_map_only_files_say_so_in_one_line(name):
    with pytest.raises(CommonRoadImportError) as info:
        import_commonroad(DATA / name)
    message = str(info.value)
    assert "\n" not in message and name in message
    assert "map only, not a planning scene" in message and "91 lanelets" in message and "4 traffic lights" in message


def test_commonroad_io_s_2024_protobuf_map_file(tmp_path):
    pytest.importorskip("commonroad.common.reader.file_reader_protobuf")
    scenario = scenario_of(straight_road(bounds=True), 0.1)
    writer = CommonRoadFileWriter(scenario, ego_problem([CustomState(time_step=Interval(0, 3))]),
                                  author="interact tests", affiliation="-", source="-", file_format=FileFormat.PROTOBUF)
    path = tmp_path / "map.pb"
    writer.write_map_to_file(str(path), OverwriteExistingFile.ALWAYS)
    with pytest.raises(CommonRoadImportError, match="map only, not a planning scene: a CommonRoad 2024 map file "
                                                    "with 2 lanelets"):
        import_commonroad(path)
    garbage = tmp_path / "garbage.pb"
    garbage.write_bytes(b"\xff\xff\xff\xff not protobuf")
    with pytest.raises(CommonRoadImportError, match="garbage.pb: not a CommonRoad protobuf file"):
        import_commonroad(garbage)


def write_protobuf_scenario(folder: Path, monkeypatch) -> dict[str, Path]:
    """US-101 written by commonroad-io's 2024 protobuf writer under its own default names (in ``folder``)."""
    scenario, problems = read(DATA / "USA_US101-3_3_T-1.xml")
    writer = CommonRoadFileWriter(scenario, problems, author="interact tests", affiliation="-", source="-",
                                  decimal_precision=10, file_format=FileFormat.PROTOBUF)
    monkeypatch.chdir(folder)  # the writer's default names are relative
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        writer.write_map_to_file(None, OverwriteExistingFile.ALWAYS)
        writer.write_dynamic_to_file(None, OverwriteExistingFile.ALWAYS)
        writer.write_scenario_to_file(None, OverwriteExistingFile.ALWAYS)
    files = {"map": folder / "USA_US101-3.pb", "dynamic": folder / "USA_US101-3_3_T-1.pb",
             "scenario": folder / "USA_US101-3_3_T-1-SC.pb"}
    assert sorted(folder.glob("*.pb")) == sorted(files.values())
    return files


@needs_data
@pytest.mark.parametrize("given", ["map", "dynamic", "scenario", "folder"])
def test_a_2024_protobuf_scenario_imports_as_its_xml(tmp_path, monkeypatch, given):
    """US-101 as a 2024 protobuf scenario (map, dynamic and scenario files), given as any one of them or their
    folder: the same lanes, agents, ego, route and goal as the XML."""
    pytest.importorskip("commonroad.common.reader.file_reader_protobuf")
    files = write_protobuf_scenario(tmp_path, monkeypatch)
    xml = import_commonroad(DATA / "USA_US101-3_3_T-1.xml")
    pb = import_commonroad(tmp_path if given == "folder" else files[given])
    a, b = xml.scene, pb.scene
    assert pb.scene.metadata["format_version"] == "2024" and pb.scene.metadata["name"] == "USA_US101-3_3_T-1"
    assert a.map.lanes.keys() == b.map.lanes.keys()
    for lane_id, lane in a.map.lanes.items():
        other = b.map.lanes[lane_id]
        np.testing.assert_allclose(other.centerline, lane.centerline, atol=1e-6)
        np.testing.assert_allclose(other.width, lane.width, atol=1e-6)
        assert (other.kind, other.left, other.right, other.opposite, other.successors, other.predecessors) == (
            lane.kind, lane.left, lane.right, lane.opposite, lane.successors, lane.predecessors)
        assert other.speed_limit == pytest.approx(lane.speed_limit, abs=1e-6)
    for name in ("x", "y", "heading", "speed", "acceleration", "yaw_rate"):
        assert getattr(b.ego, name) == pytest.approx(getattr(a.ego, name), abs=1e-6)
    assert b.route.lane_ids == a.route.lane_ids
    np.testing.assert_allclose(b.route.goal_xy, a.route.goal_xy, atol=1e-6)
    assert pb.goal.lane_ids == xml.goal.lane_ids and pb.goal.steps == xml.goal.steps
    assert pb.goal.speed == pytest.approx(xml.goal.speed, abs=1e-6)
    for agents, other in ((xml.recorded, pb.recorded), (a.agents, b.agents)):
        assert other.ids == agents.ids
        np.testing.assert_array_equal(other.types, agents.types)
        np.testing.assert_array_equal(other.valid, agents.valid)
        for name in ("length", "width", "x", "y", "heading", "vx", "vy"):
            np.testing.assert_allclose(getattr(other, name), getattr(agents, name), atol=1e-6)


@needs_data
@pytest.mark.parametrize("missing, given", [("map", "scenario"), ("dynamic", "map"), ("scenario", "dynamic")])
def test_a_2024_protobuf_scenario_s_missing_file_is_named(tmp_path, monkeypatch, missing, given):
    pytest.importorskip("commonroad.common.reader.file_reader_protobuf")
    files = write_protobuf_scenario(tmp_path, monkeypatch)
    files[missing].unlink()
    with pytest.raises(CommonRoadImportError) as info:
        import_commonroad(files[given])
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(files[given]))
    assert f"{files[missing].name} is missing" in message
    assert {"map": "map file (lanelets)", "dynamic": "dynamic file (obstacles)",
            "scenario": "scenario file (planning problems)"}[missing] in message


@needs_data
def test_the_bench_lists_a_2024_protobuf_scenario_as_one_row(tmp_path, monkeypatch):
    """The three files of one scenario are one bench row (its scenario file), beside its XML twin's row; a lone
    map file stays a row of its own (skipped as a map)."""
    from interact.bench.runner import recorded_scenarios

    pytest.importorskip("commonroad.common.reader.file_reader_protobuf")
    files = write_protobuf_scenario(tmp_path, monkeypatch)
    (tmp_path / "USA_US101-3_3_T-1.xml").write_bytes((DATA / "USA_US101-3_3_T-1.xml").read_bytes())
    (tmp_path / "DEU_Other-1.pb").write_bytes(files["map"].read_bytes())
    assert recorded_scenarios(f"commonroad:{tmp_path}") == [
        ("DEU_Other-1.pb", tmp_path / "DEU_Other-1.pb"), ("USA_US101-3_3_T-1", tmp_path / "USA_US101-3_3_T-1.xml"),
        ("USA_US101-3_3_T-1-SC.pb", files["scenario"])]
    with pytest.raises(CommonRoadImportError, match="map only, not a planning scene"):
        import_commonroad(tmp_path / "DEU_Other-1.pb")


# ---------------------------------------------------------------------------------------------- signals, crop
@needs_data
def test_traffic_lights_become_the_scene_s_signals(tmp_path):
    """Peachtree St.: each light on an incoming lanelet controls the junction lanelets it leads into, with the
    cycle's state at each step and the lanelet's stop line."""
    imported = import_commonroad(DATA / "USA_Peach-4_8_T-1.xml")
    scenario, _ = read(DATA / "USA_Peach-4_8_T-1.xml")
    network = scenario.lanelet_network
    lights = {tl.traffic_light_id: tl for tl in network.traffic_lights}
    assert len(imported.signals) == imported.recorded.x.shape[1]
    assert imported.scene.signals == imported.signals[0] and imported.scene.signals
    incoming = {s: ll for ll in network.lanelets if ll.traffic_lights for s in ll.successor}
    names = {"RED": "red", "RED_YELLOW": "red", "YELLOW": "amber", "GREEN": "green", "INACTIVE": "unknown"}
    for step in (0, 30, 60):
        for signal in imported.signals[step]:
            ll = incoming[int(signal.lane_id)]
            light = lights[next(iter(ll.traffic_lights))]
            assert signal.state == names[light.get_state_at_time_step(step).name]
            stop = 0.5 * (ll.stop_line.start + ll.stop_line.end)
            np.testing.assert_allclose(signal.stop_xy, stop, atol=1e-9)
    assert Scene.load(imported.scene.save(tmp_path / "peach")).signals == imported.scene.signals


def test_a_large_map_is_cropped_around_the_route(tmp_path):
    scenario = scenario_of(straight_road(far_lanes=True), 0.1)
    states = [CustomState(position=CircleOccupancy(radius=2.0, circle_center=shapely.Point(150.0, 0.0)),
                          time_step=Interval(0, 40))]
    imported = import_commonroad(write(scenario, ego_problem(states), tmp_path / "large.xml"))
    road = imported.scene.map
    assert set(road.lanes) == {"1", "2"}
    assert road.metadata["cropped"]["lanes_dropped"] == 1


# ---------------------------------------------------------------------------------------------- helpers
def assert_plans(scene: Scene) -> None:
    from interact.planning.interact_planner import InteractPlanner

    result = InteractPlanner().plan(scene)
    assert not result.fell_back, result.error


@needs_data
def test_the_cli_imports_a_2024_protobuf_scenario_folder(tmp_path, monkeypatch, capsys):
    pytest.importorskip("commonroad.common.reader.file_reader_protobuf")
    from interact.cli import main

    folder = tmp_path / "pb"
    folder.mkdir()
    write_protobuf_scenario(folder, monkeypatch)
    out = tmp_path / "scene.json"
    assert main(["import", "commonroad", str(folder), "-o", str(out)]) == 0
    assert out.exists() and "wrote" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    assert main(["import", "commonroad", str(tmp_path / "empty"), "-o", str(out)]) == 2
    assert "-SC.pb" in capsys.readouterr().err
