"""Regression tests of issue 14's defects (bounded resources, plausibility bounds, one error per boundary), each with
the input that reproduced it. The benchmark runner's defects are in test_hardening_bench.py."""

from __future__ import annotations

import copy
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from interact.core.errors import InvalidSceneError, OutputPathError, UsageError, UserError
from interact.core.roadmap import MAX_RASTER_CELLS, Lane, RoadMap
from interact.core.scene_file import MAX_FILE_BYTES, load_scene, scene_from_dict, scene_to_dict
from interact.core.types import EgoState, Scene
from interact.io import SceneImportError
from interact.planning.interact_planner import InteractPlanner
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.scenes.synthetic import load_reference_scene

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
CR_FILE = SHARED / "commonroad" / "USA_US101-3_3_T-1.xml"
AV2_DIR = next(iter(sorted((SHARED / "av2").glob("*"))), SHARED / "av2" / "missing")
needs_commonroad = pytest.mark.skipif(not CR_FILE.is_file(), reason=f"recorded data absent: {CR_FILE}")
SLOW_S = 30.0
"""A generous wall-time limit for the resource regressions (they took 21-133 s): the timings themselves are measured
by the fuzz profile on an idle machine (docs/scene-format.md), never asserted tightly on a shared one."""
needs_av2 = pytest.mark.skipif(not AV2_DIR.is_dir(), reason=f"recorded data absent: {AV2_DIR}")


@pytest.fixture(scope="module")
def doc():
    return scene_to_dict(load_reference_scene())


def _load(doc, tmp_path, name="scene.json") -> Scene:
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return load_scene(path)


def _mutated(doc, edit):
    d = copy.deepcopy(doc)
    edit(d)
    return d


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _finite_plan(result, scene) -> None:
    traj = result.trajectory
    for part in (traj.poses, traj.speed, traj.acceleration):
        assert np.isfinite(part).all()
    # Feasible from the ego: the fallback and INTERACT's plans start at the ego and move at most at its speed.
    step = np.hypot(*np.diff(traj.poses[:, :2], axis=0).T)
    assert step.max() <= (abs(scene.ego.speed) + 10.0) * traj.dt * 1.5


# ------------------------------------------------------------------ 1. memory and time bounded by the input
@pytest.mark.parametrize("far", [1e4, 1e7])
def test_one_far_centreline_point_loads_fast_and_plans_within_the_cell_budget(doc, tmp_path, far):
    """Was: 1e4 m -> 2.3 s / 0.9 GB, 1e7 m -> 17.6 s / 7.1 GB at load (the raster followed the map's extent)."""
    def edit(d):
        lane = d["map"]["lanes"][-1]
        lane["centerline"].append([far, lane["centerline"][-1][1]])
        lane["width"].append(lane["width"][-1])
    scene = _load(_mutated(doc, edit), tmp_path)
    assert "raster" not in scene.map.__dict__  # validation did not build it: the load's cost is the file's
    raster = scene.map.raster
    assert raster.grid.shape[0] * raster.grid.shape[1] <= 1.01 * MAX_RASTER_CELLS
    assert raster.grid.resolution == pytest.approx(0.2)  # the window around the task keeps the resolution
    _finite_plan(PDMClosedPlanner().plan(scene), scene)


def test_centreline_point_at_1e20_is_an_implausible_coordinate(doc, tmp_path):
    """Was: MemoryError allocating a 55.7 TiB raster."""
    bad = _mutated(doc, lambda d: d["map"]["lanes"][0]["centerline"][1].__setitem__(0, 1e20))
    with pytest.raises(InvalidSceneError, match=r"map.lanes\['[^']+'\].centerline\[1, 0\] = 1e\+20: implausible"):
        _load(bad, tmp_path)


def test_large_drivable_area_rasterises_in_bounded_time_and_memory():
    """A 400-vertex area over the whole cell budget: point-in-polygon per cell and vertex took 21 s."""
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    area = np.stack([200 + 200 * np.cos(th), 200 * np.sin(th)], -1)
    road = RoadMap({"a": Lane("a", np.array([[0.0, 0.0], [400.0, 0.0]]), np.array([3.5, 3.5]), 13.9)}, areas=(area,))
    t0 = time.perf_counter()
    raster = road.raster
    assert time.perf_counter() - t0 < SLOW_S
    assert raster.drivable[raster.grid.cell_of(np.array([200.0, 100.0]))[:2]]
    assert not raster.drivable[raster.grid.cell_of(np.array([5.0, 190.0]))[:2]]


def test_padded_scene_file_over_the_cap_is_refused_before_parsing(doc, tmp_path):
    """Was: a 500 MB padded scene file accepted."""
    path = tmp_path / "padded.json"
    with path.open("w") as fh:
        fh.write(json.dumps(doc))
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk use
    with pytest.raises(InvalidSceneError, match="larger than the scene-file limit"):
        load_scene(path)


def test_scene_file_that_is_no_regular_file(tmp_path):
    with pytest.raises(InvalidSceneError, match="not a regular file"):
        load_scene(tmp_path)


# ------------------------------------------------------------------ 2. non-finite or absurd plans
@pytest.mark.parametrize(("field", "value"), [("speed", 1e308), ("speed", -1e20), ("steering_angle", 2.0**63),
                                              ("acceleration", 1e5), ("yaw_rate", 1e3)])
def test_absurd_ego_state_is_rejected(doc, tmp_path, field, value):
    """Was: speed 1e308 -> an infinite fallback plan (exit 0, x=inf); -1e20 -> x = -1e19 at 4 s, no fallback;
    steering 2^63 accepted."""
    bad = _mutated(doc, lambda d: d["ego"].__setitem__(field, value))
    with pytest.raises(InvalidSceneError, match=rf"ego.{field} = .*implausible"):
        _load(bad, tmp_path)


@pytest.mark.parametrize(("path", "value"), [(("vehicle", "width"), 50.0), (("vehicle", "accel_time_constant"), -0.1),
                                             (("vehicle", "max_steering_angle"), 2.0), (("timestep",), 2**40),
                                             (("map", "resolution"), 1e-9)])
def test_other_plausibility_bounds(doc, tmp_path, path, value):
    def edit(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    with pytest.raises(InvalidSceneError, match="implausible"):
        _load(_mutated(doc, edit), tmp_path)


def test_agent_bounds(doc, tmp_path):
    with pytest.raises(InvalidSceneError, match=r"agents.speed .* implausible"):
        _load(_mutated(doc, lambda d: d["agents"]["vx"][0].__setitem__(-1, 1e6)), tmp_path)
    with pytest.raises(InvalidSceneError, match=r"agents.length\[0\] .* implausible"):
        _load(_mutated(doc, lambda d: d["agents"]["length"].__setitem__(0, 1e4)), tmp_path)


def test_plans_are_finite_at_the_bounds(doc, tmp_path):
    """The fastest plausible ego still gets a finite plan from both planners."""
    scene = _load(_mutated(doc, lambda d: d["ego"].__setitem__("speed", 149.0)), tmp_path)
    for planner in (PDMClosedPlanner(), InteractPlanner()):
        _finite_plan(planner.plan(scene), scene)


def test_nan_weights_in_a_correctly_hashed_checkpoint_fail_at_load(tmp_path):
    """Was: loaded, then every cycle fell back on ZeroDivisionError, exit 0."""
    torch = pytest.importorskip("torch")
    from smart_fixtures import tiny_checkpoint

    from interact.prediction.smart.checkpoint import CheckpointError, load_checkpoint, sha256_file

    path = tiny_checkpoint(tmp_path / "smart.pt")
    doc = torch.load(path, weights_only=True)
    name = next(k for k, v in doc["state_dict"].items() if v.is_floating_point() and v.numel() > 1)
    doc["state_dict"][name][0] = float("nan")
    torch.save(doc, path)
    Path(f"{path}.sha256").write_text(f"{sha256_file(path)}  {path.name}\n")
    with pytest.raises(CheckpointError, match="weights are not finite"):
        load_checkpoint(path)


@pytest.mark.parametrize("vocabulary", [[1, 2, 3], {"trajectories": "x", "borrowed": []},
                                        {"trajectories": [1, 2, 3], "borrowed": [False] * 3}])
def test_malformed_checkpoint_vocabulary_is_a_checkpoint_error(tmp_path, vocabulary):
    """Was: AttributeError (a list where the vocabulary dict belongs)."""
    torch = pytest.importorskip("torch")
    from smart_fixtures import tiny_checkpoint

    from interact.prediction.smart.checkpoint import CheckpointError, load_checkpoint, sha256_file

    path = tiny_checkpoint(tmp_path / "smart.pt")
    doc = torch.load(path, weights_only=True)
    doc["vocabulary"] = vocabulary
    torch.save(doc, path)
    Path(f"{path}.sha256").write_text(f"{sha256_file(path)}  {path.name}\n")
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_checkpoint_config_that_sizes_a_huge_model_is_refused(tmp_path):
    torch = pytest.importorskip("torch")
    from smart_fixtures import tiny_checkpoint

    from interact.prediction.smart.checkpoint import CheckpointError, load_checkpoint, sha256_file

    path = tiny_checkpoint(tmp_path / "smart.pt")
    doc = torch.load(path, weights_only=True)
    doc["model"]["hidden"] = 60_000
    torch.save(doc, path)
    Path(f"{path}.sha256").write_text(f"{sha256_file(path)}  {path.name}\n")
    before = _peak_mb()
    with pytest.raises(CheckpointError, match="parameters"):
        load_checkpoint(path)
    assert _peak_mb() - before < 200


# ------------------------------------------------------------------ 3. valid input the planner cannot take
def test_negative_timestep_is_planned_without_falling_back(doc, tmp_path):
    """Was: timestep -1 (allowed by the format) -> INTERACT always fell back (default_rng rejects it)."""
    scene = _load(_mutated(doc, lambda d: d.__setitem__("timestep", -1)), tmp_path)
    result = InteractPlanner().plan(scene)
    assert not result.fell_back, result.error
    _finite_plan(result, scene)


def test_negative_seed_is_planned_and_non_negative_ones_are_unchanged():
    from interact.planning.interact_planner import InteractConfig

    scene = load_reference_scene()
    assert not InteractPlanner(InteractConfig(seed=-3)).plan(scene).fell_back
    a, b = InteractPlanner(InteractConfig(seed=5)).plan(scene), InteractPlanner(InteractConfig(seed=5)).plan(scene)
    np.testing.assert_array_equal(a.trajectory.poses, b.trajectory.poses)


def test_pdm_closed_with_the_ego_off_every_route_lane_brakes_from_the_ego():
    """Was: 81 identical poses 45 m from the ego. The reference scene's ego moved onto a lane of the far end of the
    map, 45 m from every route lane's polygon (still on the drivable area)."""
    scene = load_reference_scene()
    route = set(scene.route.lane_ids) | scene.map.roadblock(scene.route.lane_ids)
    off = [lane for key, lane in scene.map.lanes.items() if key not in route]
    assert off, "the reference scene needs a lane off the route's roadblocks"
    lane = off[0]
    x, y = lane.centerline[len(lane.centerline) // 2]
    moved = replace(scene, ego=replace(scene.ego, x=float(x), y=float(y),
                                       heading=float(lane.heading[len(lane.centerline) // 2])))
    from interact.planning.paths import current_lane
    from interact.planning.pdm_closed import OFF_ROUTE_DISTANCE, off_route_distance

    if off_route_distance(moved, current_lane(moved)) <= OFF_ROUTE_DISTANCE:
        pytest.skip("no lane of the reference scene lies far enough from its route")
    result = PDMClosedPlanner().plan(moved)
    assert result.fell_back and "route lane" in result.error
    poses = result.trajectory.poses
    assert np.hypot(poses[0, 0] - moved.ego.x, poses[0, 1] - moved.ego.y) < 1e-6
    assert len(np.unique(poses[:, :2], axis=0)) > 1 or moved.ego.speed == 0.0
    _finite_plan(result, moved)


# ------------------------------------------------------------------ 4. raw tracebacks: the named error instead
def test_arrays_nested_33_deep_are_a_scene_error(doc, tmp_path):
    """Was: RuntimeError from numpy."""
    deep = 1.0
    for _ in range(33):
        deep = [deep]
    bad = _mutated(doc, lambda d: d["agents"].__setitem__("x", deep))
    with pytest.raises(InvalidSceneError, match="agents.x"):
        _load(bad, tmp_path)


def test_lone_surrogate_in_a_lane_id_is_a_scene_error(doc, tmp_path):
    """Was: UnicodeEncodeError while printing the plan summary."""
    text = json.dumps(doc).replace(f'"{doc["map"]["lanes"][0]["id"]}"', '"\\ud800"')
    path = tmp_path / "surrogate.json"
    path.write_text(text)
    with pytest.raises(InvalidSceneError, match="lone surrogate"):
        load_scene(path)


def test_nan_in_metadata_is_rejected_at_load(doc, tmp_path):
    """Was: NaN in metadata loaded but could not be saved."""
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(_mutated(doc, lambda d: d["metadata"].__setitem__("x", float("nan")))))
    with pytest.raises(InvalidSceneError, match="metadata"):
        load_scene(path)


@pytest.mark.parametrize("edit", [
    lambda d: d.__setitem__("map", []),
    lambda d: d["map"].__setitem__("lanes", {"a": 1}),
    lambda d: d["agents"].pop("x"),
    lambda d: d["route"].__setitem__("lane_ids", "1_1"),
    lambda d: d["map"]["lanes"][0].__setitem__("width", [[[1.0]]]),
])
def test_structural_mutations_are_scene_errors(doc, edit):
    with pytest.raises(InvalidSceneError):
        scene_from_dict(_mutated(doc, edit))


def test_user_error_hierarchy():
    """One base for every boundary's error, so that the CLI prints one line and exits 2 for all of them."""
    assert issubclass(InvalidSceneError, UserError) and issubclass(SceneImportError, UserError)
    assert issubclass(UsageError, UserError) and issubclass(OutputPathError, UserError)
    assert str(OutputPathError("/x", "is not writable")) == "/x: is not writable"


# ------------------------------------------------------------------ importers (4, 5)
@needs_commonroad
def test_commonroad_coordinates_of_1e308_are_an_import_error(tmp_path):
    """Was: ValueError from arange."""
    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    text = CR_FILE.read_text()
    start = text.index("<x>", text.index("<lanelet ")) + 3
    bad = tmp_path / "far.xml"
    bad.write_text(text[:start] + "1e308" + text[text.index("</x>", start):])
    with pytest.raises(CommonRoadImportError):
        import_commonroad(bad)


@needs_commonroad
def test_commonroad_point_moved_800_m_imports_fast(tmp_path):
    """Was: import 36 s / 5.4 GB (one lanelet point ~800 m off: an 800 m wide lane rasterised at validation)."""
    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    text = CR_FILE.read_text()
    start = text.index("<x>", text.index("<lanelet ")) + 3
    end = text.index("</x>", start)
    bad = tmp_path / "moved.xml"
    bad.write_text(text[:start] + str(float(text[start:end]) + 800.0) + text[end:])
    t0 = time.perf_counter()
    try:
        import_commonroad(bad)
    except CommonRoadImportError as exc:
        assert "lane" in str(exc)
    assert time.perf_counter() - t0 < SLOW_S


@needs_commonroad
def test_commonroad_nan_time_step_size_is_refused(tmp_path):
    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    text = CR_FILE.read_text()
    assert 'timeStepSize="0.1"' in text
    bad = tmp_path / "nan.xml"
    bad.write_text(text.replace('timeStepSize="0.1"', 'timeStepSize="nan"', 1))
    with pytest.raises(CommonRoadImportError, match="time step"):
        import_commonroad(bad)


@needs_commonroad
def test_commonroad_duplicate_lanelet_id_is_refused(tmp_path):
    """Was: the second lanelet silently replaced the first."""
    import re

    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    text = CR_FILE.read_text()
    ids = re.findall(r'<lanelet id="(\d+)"', text)
    bad = tmp_path / "dup.xml"
    bad.write_text(text.replace(f'<lanelet id="{ids[1]}"', f'<lanelet id="{ids[0]}"', 1))
    with pytest.raises(CommonRoadImportError, match="duplicate lanelet id"):
        import_commonroad(bad)


def _av2_copy(tmp_path) -> tuple[Path, dict, Path]:
    out = tmp_path / AV2_DIR.name
    out.mkdir()
    for f in AV2_DIR.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    map_path = next(out.glob("log_map_archive_*.json"))
    return out, json.loads(map_path.read_text()), map_path


@needs_av2
def test_av2_string_coordinate_is_refused_fast(tmp_path):
    """Was: a lane boundary coordinate given as "1.0" parsed silently, and cost 133 s / 1.45 GB."""
    from interact.io.av2 import AV2ImportError, import_av2

    folder, doc, map_path = _av2_copy(tmp_path)
    seg = next(iter(doc["lane_segments"].values()))
    seg["left_lane_boundary"][0]["x"] = "1.0"
    map_path.write_text(json.dumps(doc))
    t0 = time.perf_counter()
    with pytest.raises(AV2ImportError, match="left_lane_boundary"):
        import_av2(folder)
    assert time.perf_counter() - t0 < SLOW_S


@needs_av2
@pytest.mark.parametrize("edit", [
    lambda d: d.__setitem__("lane_segments", []),
    lambda d: next(iter(d["lane_segments"].values())).__setitem__("successors", {"a": 1}),
    lambda d: next(iter(d["lane_segments"].values())).pop("right_lane_boundary"),
    lambda d: next(iter(d["lane_segments"].values())).__setitem__("left_neighbor_id", [1]),
    lambda d: next(iter(d["drivable_areas"].values())).__setitem__("area_boundary", [[1, 2]]),
])
def test_av2_map_structure_errors_are_import_errors(tmp_path, edit):
    """Was: TypeError, KeyError, AttributeError tracebacks (lists where dicts belong, missing keys)."""
    from interact.io.av2 import AV2ImportError, import_av2

    folder, doc, map_path = _av2_copy(tmp_path)
    edit(doc)
    map_path.write_text(json.dumps(doc))
    with pytest.raises(AV2ImportError):
        import_av2(folder)


@needs_av2
def test_av2_deeply_nested_map_is_an_import_error(tmp_path):
    """Was: RecursionError."""
    from interact.io.av2 import AV2ImportError, import_av2

    folder, _, map_path = _av2_copy(tmp_path)
    map_path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(AV2ImportError):
        import_av2(folder)


def _av2_table_edit(tmp_path, edit):
    import pyarrow.parquet as pq

    folder, _, _ = _av2_copy(tmp_path)
    path = next(folder.glob("scenario_*.parquet"))
    table = pq.read_table(path)
    pq.write_table(edit(table), path)
    return folder


@needs_av2
@pytest.mark.parametrize(("edit", "match"), [
    ("negative", "timestep -3 outside"),
    ("float", "timestep has type double"),
    ("string", "timestep has type string"),
    ("huge", "outside 0..999"),
    ("duplicate", "two states at timestep"),
])
def test_av2_timesteps(tmp_path, edit, match):
    """Was: a row at timestep -3 written at step 107 (a finished track reappeared); float timesteps truncated;
    string or huge timesteps raised tracebacks; a second state at a step silently overwrote the first."""
    pa = pytest.importorskip("pyarrow")
    import pyarrow.compute as pc

    from interact.io.av2 import AV2ImportError, import_av2

    def change(table):
        i = table.column_names.index("timestep")
        steps = table.column("timestep").to_pylist()
        if edit == "negative":
            steps[0] = -3
            return table.set_column(i, "timestep", pa.array(steps, pa.int64()))
        if edit == "float":
            return table.set_column(i, "timestep", pc.cast(table.column("timestep"), pa.float64()))
        if edit == "string":
            return table.set_column(i, "timestep", pa.array([str(s) for s in steps]))
        if edit == "huge":
            steps[0] = 10**15
            return table.set_column(i, "timestep", pa.array(steps, pa.int64()))
        steps[1] = steps[0]  # rows 0 and 1 are one track's consecutive states
        return table.set_column(i, "timestep", pa.array(steps, pa.int64()))

    with pytest.raises(AV2ImportError, match=match):
        import_av2(_av2_table_edit(tmp_path, change))


def test_importer_file_size_cap(tmp_path):
    from interact.io import MAX_FILE_BYTES as CAP
    from interact.io.commonroad import CommonRoadImportError, import_commonroad

    big = tmp_path / "big.xml"
    with big.open("w") as fh:
        fh.truncate(CAP + 1)
    with pytest.raises(CommonRoadImportError, match="larger than the importers' limit"):
        import_commonroad(big)


# ------------------------------------------------------------------ CLI boundary
def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "interact.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_cli_user_errors_are_one_line_exit_2(tmp_path):
    ref = str(Path(__file__).resolve().parents[1] / "interact" / "scenes" / "data" / "reference.json")
    cases = [
        ("plan", str(tmp_path / "missing.json")),
        ("bench", "--suite", "smoke", "--planner", "idm", "--timeout", "inf", "--out", str(tmp_path / "b")),
        ("bench", "--suite", "smoke", "--planner", "idm", "--limit", "-1", "--out", str(tmp_path / "b")),
        ("plan", ref, "--planner", "pdm-closed", "--png", str(tmp_path / "no" / "such" / "x.png")),
    ]
    for args in cases:
        out = _cli(*args)
        assert out.returncode == 2, (args, out.stderr)
        lines = [line for line in out.stderr.splitlines() if line.startswith("error:")]
        assert len(lines) == 1 and "Traceback" not in out.stderr, (args, out.stderr)


def test_cli_bench_out_under_a_file_and_read_only(tmp_path):
    afile = tmp_path / "file"
    afile.write_text("x")
    read_only = tmp_path / "ro"
    read_only.mkdir()
    read_only.chmod(0o500)
    try:
        # root writes into read-only folders: that case only means something for other users
        for out in (afile / "sub", afile, *([] if os.geteuid() == 0 else [read_only / "sub"])):
            res = _cli("bench", "--suite", "smoke", "--planner", "idm", "--limit", "1", "--workers", "0",
                       "--out", str(out))
            assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
            assert str(out) in res.stderr
    finally:
        read_only.chmod(0o700)


def test_cli_fallback_warning_and_strict(tmp_path, doc):
    """A fallback plan: a warning line, and exit 3 under --strict (was exit 0 and nothing said but the summary)."""
    scene = load_reference_scene()
    route = set(scene.route.lane_ids) | scene.map.roadblock(scene.route.lane_ids)
    lane = next(lane for key, lane in scene.map.lanes.items() if key not in route)
    x, y = lane.centerline[len(lane.centerline) // 2]
    moved = replace(scene, ego=EgoState(float(x), float(y), float(lane.heading[len(lane.centerline) // 2]), 5.0))
    path = moved.save(tmp_path / "off.json")
    result = PDMClosedPlanner().plan(moved)
    if not result.fell_back:
        pytest.skip("the moved ego is not off the route here")
    plain = _cli("plan", str(path), "--planner", "pdm-closed")
    assert plain.returncode == 0 and "warning: the planner fell back" in plain.stderr
    strict = _cli("plan", str(path), "--planner", "pdm-closed", "--strict")
    assert strict.returncode == 3


def test_cli_internal_error_is_one_line_and_debug_shows_the_traceback(monkeypatch, capsys):
    from interact import cli
    from interact.cli_errors import guarded

    def boom():
        raise ZeroDivisionError("on purpose")

    assert guarded(boom, ["plan"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--debug" in err and "Traceback" not in err
    assert guarded(boom, ["plan"], debug=True) == 1
    assert "Traceback" in capsys.readouterr().err
    assert cli  # the boundary is what cli.main calls
