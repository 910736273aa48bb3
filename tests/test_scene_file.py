"""The versioned scene file: exact round trip, and one named InvalidSceneError for every bad input."""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from interact.core.errors import InvalidSceneError
from interact.core.roadmap import LaneKind, RoadMap
from interact.core.scene_file import FORMAT, VERSION, load_scene, save_scene, scene_from_dict, scene_to_dict
from interact.core.types import Agents, AgentType, Route, Scene
from interact.scenes.synthetic import RoadSpec, Vehicle, make_scene

SMALL = RoadSpec(num_lanes=2, length=100.0)


def _small_scene() -> Scene:
    """2 lanes x 100 m (segments 0, 1), ego on lane 0 at 20 m, three agents: cheap to validate."""
    vehicles = [Vehicle(0, 45.0, 9.0), Vehicle(1, 30.0, 11.0), Vehicle(1, 70.0, 10.0, type=AgentType.CYCLIST)]
    return make_scene(SMALL, ego_lane=0, ego_s=20.0, vehicles=vehicles)


def _rich_scene() -> Scene:
    """Every feature of the format: a bend, a connector and a crossing, opposite lanes, areas, crosswalks,
    all agent types, a partial validity mask, no goal position, a non-zero time and nested metadata."""
    base = make_scene(RoadSpec(num_lanes=2, length=120.0, radius=90.0), ego_lane=1, ego_s=30.0,
                      vehicles=[Vehicle(0, 60.0, 8.0), Vehicle(1, 90.0, 12.0)])
    lanes = dict(base.map.lanes)
    lanes["0_0"] = dataclasses.replace(lanes["0_0"], kind=LaneKind.CONNECTOR, opposite="1_1")
    lanes["1_1"] = dataclasses.replace(lanes["1_1"], kind=LaneKind.CROSSING, opposite="0_0")
    area = np.array([[-10.0, -10.0], [0.0, -10.0], [0.0, 0.0], [-10.0, 0.0]])
    crosswalk = np.array([[20.0, -2.0], [24.0, -2.0], [24.0, 9.0], [20.0, 9.0], [20.0, -2.0]])
    road = RoadMap(lanes, areas=(area,), crosswalks=(crosswalk,), resolution=0.25,
                   metadata={"source": "test", "nested": {"a": [1, 2.5, None, True]}})
    a = base.agents
    extra = 2
    agents = Agents(
        ids=a.ids + ("ped", "cone"),
        types=np.concatenate([a.types, [AgentType.PEDESTRIAN, AgentType.STATIC]]).astype(np.int8),
        length=np.concatenate([a.length, [0.6, 0.4]]),
        width=np.concatenate([a.width, [0.6, 0.4]]),
        **{k: np.concatenate([getattr(a, k), np.full((extra, a.history_len), 0.1 * (i + 1))])
           for i, k in enumerate(("x", "y", "heading", "vx", "vy"))},
        valid=np.concatenate([a.valid, np.arange(extra * a.history_len).reshape(extra, -1) % 3 == 0]),
    )
    return dataclasses.replace(base, map=road, agents=agents, route=Route(base.route.lane_ids, None), timestep=17,
                               metadata={"name": "rich", "tags": ["x", "y"], "score": 0.1 + 0.2})


def _assert_scenes_identical(a: Scene, b: Scene) -> None:
    def same(x, y, what):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, what
        assert x.tobytes() == y.tobytes(), what  # bitwise, NaN-safe and sign-of-zero-safe

    assert a.map.lane_ids == b.map.lane_ids
    for la, lb in zip(a.map.lanes.values(), b.map.lanes.values(), strict=True):
        same(la.centerline, lb.centerline, la.id)
        same(la.width, lb.width, la.id)
        assert (la.id, la.speed_limit, la.kind, la.left, la.right, la.opposite, la.successors, la.predecessors) == (
            lb.id, lb.speed_limit, lb.kind, lb.left, lb.right, lb.opposite, lb.successors, lb.predecessors)
    for pa, pb in zip(a.map.areas + a.map.crosswalks, b.map.areas + b.map.crosswalks, strict=True):
        same(pa, pb, "polygon")
    assert len(a.map.areas) == len(b.map.areas) and a.map.resolution == b.map.resolution
    assert a.map.metadata == b.map.metadata and a.metadata == b.metadata
    assert a.ego == b.ego and a.vehicle == b.vehicle and a.timestep == b.timestep
    assert a.agents.ids == b.agents.ids
    for k in ("types", "length", "width", "x", "y", "heading", "vx", "vy", "valid"):
        same(getattr(a.agents, k), getattr(b.agents, k), k)
    assert a.route.lane_ids == b.route.lane_ids
    assert (a.route.goal_xy is None) == (b.route.goal_xy is None)
    if a.route.goal_xy is not None:
        same(a.route.goal_xy, b.route.goal_xy, "goal_xy")


@pytest.mark.parametrize("make", [_small_scene, _rich_scene], ids=["small", "rich"])
def test_round_trip_is_exact(tmp_path: Path, make: Callable[[], Scene]):
    scene = make()
    path = scene.save(tmp_path / "a" / "scene.json")
    loaded = Scene.load(path)
    _assert_scenes_identical(scene, loaded)
    assert scene_to_dict(loaded) == json.loads(path.read_text())
    # saving the loaded scene again writes the very same bytes
    assert save_scene(loaded, tmp_path / "b.json").read_bytes() == path.read_bytes()
    assert [p.name for p in path.parent.iterdir()] == ["scene.json"]  # no temporary left behind


def test_round_trip_keeps_the_history_length_of_no_agents(tmp_path: Path):
    scene = dataclasses.replace(_small_scene(), agents=Agents.empty(history=21))
    loaded = load_scene(save_scene(scene, tmp_path / "s.json"))
    assert loaded.agents.num == 0 and loaded.agents.x.shape == (0, 21) and loaded.agents.valid.dtype == bool
    _assert_scenes_identical(scene, loaded)


def test_document_header():
    doc = scene_to_dict(_small_scene())
    assert doc["format"] == FORMAT == "interact-scene" and doc["version"] == VERSION == 2
    assert list(doc) == ["format", "version", "timestep", "metadata", "vehicle", "ego", "map", "agents", "route",
                         "signals"]


# --------------------------------------------------------------------------------------------- invalid files
def _doc() -> dict:
    return json.loads(json.dumps(scene_to_dict(_small_scene())))


def _set(path: str, value) -> Callable[[dict], None]:
    """Mutation that sets ``doc[path]``; ``path`` is dotted, list indices as integers."""

    def apply(doc: dict) -> None:
        *parents, last = [int(p) if p.lstrip("-").isdigit() else p for p in path.split(".")]
        node = doc
        for p in parents:
            node = node[p]
        node[last] = value(copy.deepcopy(node[last])) if callable(value) else value

    return apply


def _delete(path: str) -> Callable[[dict], None]:
    def apply(doc: dict) -> None:
        *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]
        node = doc
        for p in parents:
            node = node[p]
        del node[last]

    return apply


def _with_nan_at(i: int, j: int) -> Callable[[list], list]:
    def apply(rows: list) -> list:
        rows[i][j] = float("nan")
        return rows

    return apply


NAN, INF = float("nan"), float("inf")
CASES = {
    # non-finite numbers (the JSON tokens NaN / Infinity)
    "ego_nan": (_set("ego.x", NAN), "ego.x"),
    "ego_inf": (_set("ego.speed", INF), "ego.speed"),
    "ego_heading_nan": (_set("ego.heading", NAN), "ego.heading"),
    "agents_x_nan": (_set("agents.x", _with_nan_at(1, 20)), "agents.x[1, 20]"),
    "agents_vy_inf": (_set("agents.vy", lambda v: [[INF] * len(v[0])] + v[1:]), "agents.vy[0, 0]"),
    "agents_length_nan": (_set("agents.length", lambda v: [NAN] + v[1:]), "agents.length[0]"),
    "centerline_nan": (_set("map.lanes.0.centerline", _with_nan_at(3, 1)), "map.lanes['0_0'].centerline[3, 1]"),
    "area_nan": (_set("map.areas", [[[0, 0], [1, NAN], [1, 1]]]), "map.areas[0][1, 1]"),
    "crosswalk_inf": (_set("map.crosswalks", [[[0, 0], [1, 0], [INF, 1]]]), "map.crosswalks[0][2, 0]"),
    "goal_nan": (_set("route.goal_xy", [NAN, 0.0]), "route.goal_xy[0]"),
    # bad values
    "empty_map": (_set("map.lanes", []), "map.lanes"),
    "ego_far_from_lanes": (_set("ego.y", 40.0), "ego"),
    "ego_heading_unwrapped": (_set("ego.heading", 7.0), "ego.heading"),
    "agents_heading_degrees": (_set("agents.heading", lambda v: [[90.0] * len(v[0])] + v[1:]), "agents.heading[0, 0]"),
    "negative_width": (_set("map.lanes.1.width", lambda w: [-w[0]] + w[1:]), "map.lanes['0_1'].width[0]"),
    "zero_speed_limit": (_set("map.lanes.1.speed_limit", 0.0), "map.lanes['0_1'].speed_limit"),
    "zero_agent_width": (_set("agents.width", lambda v: v[:-1] + [0.0]), "agents.width[2]"),
    "repeated_point": (_set("map.lanes.0.centerline", lambda c: c[:2] + c[1:]), "map.lanes['0_0'].centerline[2]"),
    "short_centerline": (_set("map.lanes.0.centerline", lambda c: c[:1]), "map.lanes['0_0'].centerline"),
    "zero_resolution": (_set("map.resolution", 0.0), "map.resolution"),
    "negative_wheel_base": (_set("vehicle.wheel_base", -3.0), "vehicle.wheel_base"),
    "history_steps_zero": (_set("agents.history_steps", 0), "agents.history_steps"),
    "history_steps_mismatch": (_set("agents.history_steps", 20), "agents.x"),
    "goal_wrong_shape": (_set("route.goal_xy", [1.0, 2.0, 3.0]), "route.goal_xy"),
    # the lane graph and the route
    "route_unknown_lane": (_set("route.lane_ids", ["0_0", "nope"]), "route.lane_ids[1]"),
    "route_not_a_chain": (_set("route.lane_ids", ["0_0", "1_1"]), "route.lane_ids[1]"),
    "route_empty": (_set("route.lane_ids", []), "route.lane_ids"),
    "unknown_successor": (_set("map.lanes.0.successors", ["9_9"]), "map.lanes['0_0'].successors"),
    "unknown_predecessor": (_set("map.lanes.2.predecessors", ["0_7"]), "map.lanes['1_0'].predecessors"),
    "unknown_left": (_set("map.lanes.0.left", "x"), "map.lanes['0_0'].left"),
    "unknown_opposite": (_set("map.lanes.0.opposite", "x"), "map.lanes['0_0'].opposite"),
    "unknown_lane_kind": (_set("map.lanes.0.kind", "highway"), "map.lanes['0_0'].kind"),
    "duplicate_lane_id": (_set("map.lanes.1.id", "0_0"), "map.lanes[1].id"),
    # arrays of mismatched length
    "agents_y_vs_x": (_set("agents.y", lambda v: v[:-1]), "agents.y"),
    "agents_valid_vs_x": (_set("agents.valid", lambda v: [r[:-1] for r in v]), "agents.valid"),
    "types_vs_ids": (_set("agents.types", lambda v: v[:-1]), "agents.types"),
    "length_vs_ids": (_set("agents.length", lambda v: v + [4.0]), "agents.length"),
    "lane_width_vs_centerline": (_set("map.lanes.0.width", lambda w: w[:-1]), "map.lanes['0_0'].width"),
    "ragged_history": (_set("agents.x", lambda v: [v[0][:-1]] + v[1:]), "agents.x"),
    "ragged_centerline": (_set("map.lanes.0.centerline", lambda c: [c[0][:1]] + c[1:]), "map.lanes['0_0'].centerline"),
    # agent ids and types
    "unknown_agent_type": (_set("agents.types", lambda v: v[:-1] + ["truck"]), "agents.types[2]"),
    "duplicate_agent_id": (_set("agents.ids", lambda v: [v[0], v[0]] + v[2:]), "agents.ids"),
    "numeric_agent_id": (_set("agents.ids", lambda v: [7] + v[1:]), "agents.ids[0]"),
    # wrong JSON types
    "ego_x_string": (_set("ego.x", "1.0"), "ego.x"),
    "ego_x_bool": (_set("ego.x", True), "ego.x"),
    "timestep_float": (_set("timestep", 1.5), "timestep"),
    "valid_as_numbers": (_set("agents.valid", lambda v: [[1] * len(r) for r in v]), "agents.valid"),
    "history_as_strings": (_set("agents.vx", lambda v: [[str(x) for x in r] for r in v]), "agents.vx"),
    "successors_as_string": (_set("map.lanes.0.successors", "1_0"), "map.lanes['0_0'].successors"),
    "lanes_as_object": (_set("map.lanes", {"0_0": {}}), "map.lanes"),
    "lane_id_number": (_set("map.lanes.0.id", 3), "map.lanes[0].id"),
    "metadata_list": (_set("metadata", [1, 2]), "metadata"),
    "map_metadata_string": (_set("map.metadata", "x"), "map.metadata"),
    "ego_not_object": (_set("ego", [0.0, 0.0]), "ego"),
    # header and structure
    "wrong_format": (_set("format", "nuplan-scene"), "format"),
    "future_version": (_set("version", 3), "version"),
    "version_as_string": (_set("version", "1"), "version"),
    "version_as_float": (_set("version", 1.0), "version"),
    "missing_format": (_delete("format"), "format"),
    "missing_version": (_delete("version"), "version"),
    "missing_ego_field": (_delete("ego.speed"), "ego.speed"),
    "missing_vehicle": (_delete("vehicle"), "vehicle"),
    "missing_agents_valid": (_delete("agents.valid"), "agents.valid"),
    "missing_history_steps": (_delete("agents.history_steps"), "agents.history_steps"),
    "missing_lane_kind": (_delete("map.lanes.0.kind"), "map.lanes['0_0'].kind"),
    "missing_goal": (_delete("route.goal_xy"), "route.goal_xy"),
    "unknown_top_level_field": (_set("extra", 1), "extra"),
    "unknown_ego_field": (_set("ego.z", 0.0), "ego.z"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_invalid_document_raises_naming_the_field(tmp_path: Path, case: str):
    mutate, field = CASES[case]
    doc = _doc()
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))  # allow_nan: writes the NaN / Infinity tokens Python's reader accepts
    with pytest.raises(InvalidSceneError) as info:
        load_scene(path)
    assert info.value.field == field, str(info.value)
    assert field in str(info.value)


def test_the_unmodified_document_is_valid(tmp_path: Path):
    path = tmp_path / "ok.json"
    path.write_text(json.dumps(_doc()))
    load_scene(path)


def test_corrupt_file_of_random_bytes(tmp_path: Path):
    path = tmp_path / "random.json"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InvalidSceneError, match="file") as info:
        load_scene(path)
    assert info.value.field == "file"


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.5, 0.999])
def test_truncated_file(tmp_path: Path, fraction: float):
    text = json.dumps(_doc())
    path = tmp_path / "cut.json"
    path.write_text(text[: int(len(text) * fraction)])
    with pytest.raises(InvalidSceneError, match="truncated") as info:
        load_scene(path)
    assert info.value.field == "file"


@pytest.mark.parametrize(("text", "field"), [("[1, 2]", "document"), ("null", "document"), ("3", "document"),
                                             ("[" * 100_000, "file")])
def test_not_a_scene_document(tmp_path: Path, text: str, field: str):
    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(InvalidSceneError) as info:
        load_scene(path)
    assert info.value.field == field


def test_missing_file(tmp_path: Path):
    with pytest.raises(InvalidSceneError, match="does not exist") as info:
        load_scene(tmp_path / "nope.json")
    assert info.value.field == "file"


def test_scene_from_dict_rejects_with_the_same_error():
    with pytest.raises(InvalidSceneError) as info:
        scene_from_dict({**_doc(), "version": 99})
    assert info.value.field == "version" and "version 1" in str(info.value)


def test_save_refuses_invalid_scenes_and_writes_nothing(tmp_path: Path):
    scene = _small_scene()
    bad = dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, x=float("nan")))
    with pytest.raises(InvalidSceneError, match=r"ego\.x"):
        save_scene(bad, tmp_path / "bad.json")
    unserialisable = dataclasses.replace(scene, metadata={"array": np.zeros(2)})
    with pytest.raises(InvalidSceneError, match="metadata"):
        save_scene(unserialisable, tmp_path / "bad.json")
    assert list(tmp_path.iterdir()) == []


def test_validation_names_fields_of_in_memory_scenes():
    scene = _small_scene()
    a = scene.agents
    cases = {
        "agents.types": dataclasses.replace(a, types=a.types.astype(float)),
        "agents.types[1]": dataclasses.replace(a, types=np.array([0, 9, 0], np.int8)),
        "agents.valid": dataclasses.replace(a, valid=a.valid.astype(int)),
        "agents.ids": dataclasses.replace(a, ids=("a", 2, "c")),
    }
    for field, agents in cases.items():
        with pytest.raises(InvalidSceneError) as info:
            dataclasses.replace(scene, agents=agents).validate()
        assert info.value.field == field
    with pytest.raises(InvalidSceneError) as info:
        dataclasses.replace(scene, timestep=2.0).validate()
    assert info.value.field == "timestep"


# --------------------------------------------------------------------------------------------- the spec
SPEC = Path(__file__).resolve().parents[1] / "docs" / "scene-format.md"


def test_the_documented_minimal_example_is_a_valid_scene():
    text = SPEC.read_text()
    example = text[text.index("```json") + len("```json"): text.index("```", text.index("```json") + 1)]
    scene = scene_from_dict(json.loads(example))
    assert scene.map.lane_ids == ("a", "b") and scene.agents.num == 1 and scene.agents.history_len == 2
    assert scene_to_dict(scene) == json.loads(example)


def test_the_spec_documents_every_field_the_writer_writes():
    text = SPEC.read_text()
    doc = scene_to_dict(_rich_scene())
    keys = set(doc) | set(doc["vehicle"]) | set(doc["ego"]) | set(doc["map"]) | set(doc["map"]["lanes"][0])
    keys |= set(doc["agents"]) | set(doc["route"])
    missing = sorted(k for k in keys if f"`{k}`" not in text)
    assert not missing, f"{SPEC.name} does not document {missing}"
    for name in ("driving", "connector", "crossing", "vehicle", "pedestrian", "cyclist", "static"):
        assert f'`"{name}"`' in text
