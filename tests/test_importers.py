"""Importers on the real recorded scenes in ../shared/data (CommonRoad XML, Argoverse 2)."""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from interact.core.types import AgentType, Scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
if not DATA.is_dir():
    pytest.skip(f"real driving data not found at {DATA} (see ../shared/data/README.md)", allow_module_level=True)

CR_FILES = {  # file: (lanelets in the XML, recorded vehicles per ../shared/data/README.md)
    "USA_US101-3_3_T-1.xml": (12, 12),
    "USA_Peach-4_8_T-1.xml": (79, 9),
    "FRA_Anglet-1_1_T-1.xml": (20, 8),
}
AV2_DIR = next((DATA / "av2").glob("*"), None)
DRIVABLE_TOLERANCE = 0.5
"""[m] a recorded position counts as on the drivable area within this signed distance."""
MIN_DRIVABLE_FRACTION = {"commonroad": 0.99, "av2": 0.8}
"""AV2's local map is cropped to the AV's surroundings: parked cars in lots and vehicles entering from outside
it lie off the map, so about 18 % of its vehicle positions are off-road; CommonRoad maps cover all traffic."""


@pytest.fixture(scope="module", params=sorted(CR_FILES))
def commonroad(request):
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    from interact.io.commonroad import import_commonroad

    return request.param, import_commonroad(DATA / "commonroad" / request.param)


@pytest.fixture(scope="module")
def av2():
    pytest.importorskip("pyarrow", reason="needs the [av2] extra (pyarrow)")
    from interact.io.av2 import import_av2

    return import_av2(AV2_DIR)


def drivable_fraction(imported) -> float:
    """Fraction of all recorded vehicle positions within DRIVABLE_TOLERANCE of the drivable area."""
    a = imported.recorded
    mask = a.valid & (a.types == AgentType.VEHICLE)[:, None]
    dist = imported.scene.map.signed_distance(np.stack([a.x[mask], a.y[mask]], axis=-1))
    return float(np.mean(dist <= DRIVABLE_TOLERANCE))


def assert_round_trip(scene: Scene, tmp_path: Path) -> None:
    loaded = Scene.load(scene.save(tmp_path / "scene"))
    assert loaded.map.lane_ids == scene.map.lane_ids
    assert loaded.route.lane_ids == scene.route.lane_ids
    assert loaded.ego == scene.ego
    for name in ("x", "y", "heading", "vx", "vy", "valid", "length", "width", "types"):
        np.testing.assert_array_equal(getattr(loaded.agents, name), getattr(scene.agents, name))
    assert loaded.metadata == scene.metadata


def assert_plans(scene: Scene) -> None:
    from interact.planning.interact_planner import InteractPlanner

    result = InteractPlanner().plan(scene)
    assert not result.fell_back, result.error


# ---------------------------------------------------------------------------------------------- CommonRoad
def test_commonroad_counts(commonroad):
    name, imported = commonroad
    lanelets, vehicles = CR_FILES[name]
    xml_lanelets = len(ET.parse(DATA / "commonroad" / name).getroot().findall("lanelet"))
    assert xml_lanelets == lanelets
    assert len(imported.scene.map.lanes) == lanelets
    assert np.sum(imported.recorded.types == AgentType.VEHICLE) == vehicles == imported.recorded.num
    assert imported.ego is None  # CommonRoad has only the planning problem's initial state
    assert imported.scene.agents.history_len == 1  # the problems start at step 0: no history


def test_commonroad_vehicles_on_drivable_area(commonroad):
    name, imported = commonroad
    fraction = drivable_fraction(imported)
    print(f"{name}: {fraction:.3f} of vehicle positions on the drivable area")
    assert fraction >= MIN_DRIVABLE_FRACTION["commonroad"]


def test_commonroad_route_reaches_goal(commonroad):
    name, imported = commonroad
    scene = imported.scene
    goal = scene.metadata["goal"]
    ego_lane, _ = scene.map.nearest_lane(scene.ego.center_xy(scene.vehicle), heading=scene.ego.heading)
    assert scene.route.lane_ids[0] in scene.map.roadblock([ego_lane])
    if goal["kind"] == "lanelets":
        assert scene.route.lane_ids[-1] in goal["lanelets"]
    else:  # FRA_Anglet's goal is only a time interval: the route covers the ego's travel until then
        assert name.startswith("FRA_Anglet") and scene.route.goal_xy is None
        length = sum(scene.map.lanes[i].length for i in scene.route.lane_ids)
        assert length >= scene.ego.speed * 0.1 * goal["time_step"][1]


def test_commonroad_round_trip_and_plan(commonroad, tmp_path):
    _, imported = commonroad
    assert_round_trip(imported.scene, tmp_path)
    assert_plans(imported.scene)


def test_commonroad_centre_to_rear_axle(commonroad):
    name, imported = commonroad
    scene = imported.scene
    root = ET.parse(DATA / "commonroad" / name).getroot()
    pos = root.find("planningProblem/initialState/position/point")
    centre = np.array([float(pos.find("x").text), float(pos.find("y").text)])
    np.testing.assert_allclose(scene.ego.center_xy(scene.vehicle), centre, atol=1e-9)


def _edited_copy(tmp_path: Path, name: str, edit) -> Path:
    tree = ET.parse(DATA / "commonroad" / name)
    edit(tree.getroot())
    out = tmp_path / name
    tree.write(out)
    return out


def test_commonroad_errors(tmp_path):
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad commonRoadVersion='2020a'><lanelet")
    with pytest.raises(CommonRoadImportError, match="bad.xml: malformed XML"):
        import_commonroad(bad)
    with pytest.raises(CommonRoadImportError, match="no such file"):
        import_commonroad(tmp_path / "missing.xml")

    name = "USA_Peach-4_8_T-1.xml"
    old = _edited_copy(tmp_path, name, lambda r: r.set("commonRoadVersion", "2017a"))
    with pytest.raises(CommonRoadImportError, match="unsupported commonRoadVersion '2017a'"):
        import_commonroad(old)

    def drop_problem(root):
        root.remove(root.find("planningProblem"))

    with pytest.raises(CommonRoadImportError, match="has no planning problem"):
        import_commonroad(_edited_copy(tmp_path, name, drop_problem))

    # A goal lanelet no successor chain from the ego's lanes reaches (e.g. one behind the ego).
    scene = import_commonroad(DATA / "commonroad" / name).scene
    reachable, stack = set(), list(scene.map.roadblock([scene.route.lane_ids[0]]))
    while stack:
        lane_id = stack.pop()
        if lane_id not in reachable:
            reachable.add(lane_id)
            stack.extend(scene.map.lanes[lane_id].successors)
    unreachable = next(k for k in scene.map.lane_ids if k not in reachable)

    def retarget_goal(root):
        for ref in root.findall("planningProblem/goalState/position/lanelet"):
            ref.set("ref", unreachable)

    with pytest.raises(CommonRoadImportError, match=f"no lane reaches the goal lanelets \\['{unreachable}'\\]"):
        import_commonroad(_edited_copy(tmp_path, name, retarget_goal))


# ---------------------------------------------------------------------------------------------- Argoverse 2
def test_av2_counts(av2):
    rec, scene = av2.recorded, av2.scene
    assert rec.num + 1 == 58  # the AV is the ego, not a recorded agent
    assert len(scene.map.lanes) == 71 and len(scene.map.crosswalks) == 6 and len(scene.map.areas) == 2
    counts = {t: int(np.sum(rec.types == t)) for t in AgentType}
    # README: 32 vehicles incl. the AV; static 8 + background 2; cyclists are AV2's riderless bicycles.
    assert counts == {AgentType.VEHICLE: 31, AgentType.PEDESTRIAN: 12, AgentType.CYCLIST: 4, AgentType.STATIC: 10}
    assert av2.ego is not None and av2.ego.valid.sum() == 110
    assert scene.timestep == 49 and scene.agents.history_len == 21


def test_av2_vehicles_on_drivable_area(av2):
    fraction = drivable_fraction(av2)
    print(f"av2: {fraction:.3f} of vehicle positions on the drivable area")
    assert fraction >= MIN_DRIVABLE_FRACTION["av2"]
    ego = av2.ego
    ego_dist = av2.scene.map.signed_distance(np.stack([ego.x, ego.y], axis=-1))
    assert np.all(ego_dist <= DRIVABLE_TOLERANCE)


def test_av2_route_reaches_goal(av2):
    scene = av2.scene
    last = scene.map.lanes[scene.route.lane_ids[-1]]
    _, dist = scene.map.nearest_lane(scene.route.goal_xy, candidates=[last.id])
    assert dist == 0.0  # the AV's last recorded position lies on the route's final lane
    np.testing.assert_allclose(scene.route.goal_xy, [av2.ego.x[-1], av2.ego.y[-1]])


def test_av2_round_trip_and_plan(av2, tmp_path):
    assert_round_trip(av2.scene, tmp_path)
    assert_plans(av2.scene)


def test_av2_errors(tmp_path):
    pytest.importorskip("pyarrow", reason="needs the [av2] extra (pyarrow)")
    from interact.io.av2 import AV2ImportError, import_av2

    with pytest.raises(AV2ImportError, match="needs exactly one scenario_\\*.parquet file, found 0"):
        import_av2(tmp_path)
    (tmp_path / "scenario_x.parquet").write_bytes(b"not parquet")
    for src in AV2_DIR.glob("log_map_archive_*.json"):
        shutil.copy(src, tmp_path / src.name)
    with pytest.raises(AV2ImportError, match="scenario_x.parquet: malformed parquet"):
        import_av2(tmp_path)
    with pytest.raises(AV2ImportError, match="current_step 500 outside the recording"):
        import_av2(AV2_DIR, current_step=500)


# ---------------------------------------------------------------------------------------------- goals, CLI
def test_commonroad_goal_region(commonroad):
    name, imported = commonroad
    root = ET.parse(DATA / "commonroad" / name).getroot()
    goal_xml = root.find("planningProblem/goalState")
    refs = sorted(ref.get("ref") for ref in goal_xml.findall("position/lanelet"))
    goal = imported.goal
    assert list(goal.lane_ids) == refs and goal.xy is None
    assert goal.steps == (int(goal_xml.find("time/intervalStart").text), int(goal_xml.find("time/intervalEnd").text))
    velocity = goal_xml.find("velocity")
    if velocity is None:
        assert goal.speed is None
    else:  # US101: arrive no faster than 8.6 m/s
        assert goal.speed == (float(velocity.find("intervalStart").text), float(velocity.find("intervalEnd").text))


def test_commonroad_reader_needs_no_protobuf(commonroad):
    """commonroad-io pins protobuf 3.20; its protobuf reader breaks under the newer protobuf that ray installs, and
    the XML files need only its XML reader (checked in a fresh interpreter: other tests import commonroad-io's writer,
    which loads the protobuf modules)."""
    import subprocess
    import sys

    name, _ = commonroad
    code = ("import sys; from interact.io.commonroad import import_commonroad; "
            f"import_commonroad({str(DATA / 'commonroad' / name)!r}); "
            "print('commonroad.common.reader.file_reader_protobuf' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_av2_ego_acceleration_is_fitted_over_recent_steps(av2):
    t = av2.scene.timestep
    steps = np.arange(t - 4, t + 1)
    slope = np.polyfit(steps * 0.1, av2.ego.speed[steps], 1)[0]
    assert av2.scene.ego.acceleration == pytest.approx(slope)
    # A one-step difference would start the ego at 3 m/s^2, beyond nuPlan's 2.40 m/s^2 comfort bound.
    assert (av2.ego.speed[t] - av2.ego.speed[t - 1]) / 0.1 > 2.4 > av2.scene.ego.acceleration


def test_cli_import_writes_the_scene(tmp_path, capsys):
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    from interact.cli import main
    from interact.io.commonroad import import_commonroad

    for source, path in (("commonroad", DATA / "commonroad" / "USA_US101-3_3_T-1.xml"), ("av2", AV2_DIR)):
        out = tmp_path / f"{source}.json"
        assert main(["import", source, str(path), "-o", str(out)]) == 0
        assert f"wrote {out}" in capsys.readouterr().out
        loaded = Scene.load(out)
        if source == "commonroad":
            assert_round_trip(import_commonroad(path).scene, tmp_path)
            assert loaded.metadata["goal"]["lanelets"] == ["31"]
        else:
            assert loaded.timestep == 49 and loaded.metadata["source"] == "av2"
    assert main(["import", "av2", str(AV2_DIR), "--step", "60", "-o", str(tmp_path / "later.json")]) == 0
    assert Scene.load(tmp_path / "later.json").timestep == 60


def test_cli_import_errors_exit_2(tmp_path, capsys):
    pytest.importorskip("commonroad", reason="needs the [commonroad] extra (commonroad-io)")
    from interact.cli import main

    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad commonRoadVersion='2020a'><lanelet")
    problem = _edited_copy(tmp_path, "FRA_Anglet-1_1_T-1.xml", lambda r: r.remove(r.find("planningProblem")))
    (tmp_path / "av2").mkdir()
    (tmp_path / "av2" / "scenario_x.parquet").write_bytes(b"PAR1 truncated")
    for src in AV2_DIR.glob("log_map_archive_*.json"):
        shutil.copy(src, tmp_path / "av2" / src.name)
    cases = [
        (["commonroad", str(bad)], "bad.xml: malformed XML"),
        (["commonroad", str(problem)], "has no planning problem"),
        (["commonroad", str(DATA / "commonroad" / "USA_Peach-4_8_T-1.xml"), "--step", "3"],
         "is not the planning problem's initial time step 0"),
        (["av2", str(tmp_path / "av2")], "scenario_x.parquet: malformed parquet"),
    ]
    for args, message in cases:
        assert main(["import", *args, "-o", str(tmp_path / "out.json")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.json").exists()


def test_commonroad_both_format_versions_load(commonroad):
    name, imported = commonroad
    expected = "2018b" if name.startswith("USA_US101") else "2020a"  # per ../shared/data/README.md
    assert ET.parse(DATA / "commonroad" / name).getroot().get("commonRoadVersion") == expected
    assert imported.scene.metadata["format_version"] == expected
