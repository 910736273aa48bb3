"""Property-based fuzzing (hypothesis) of the input boundaries: scene documents, importer inputs and checkpoint files,
mutated field by field.

Invariants: a load either raises the boundary's named error or returns a scene; planning a loaded scene returns a
finite trajectory within a time bound; nothing raises anything else. The default run is bounded (a few hundred
examples, under a minute); ``python -m pytest -m fuzz tests/test_fuzz.py -s`` is the full profile (>= 10,000 scene
and >= 2,000 importer examples) and prints the worst load time and the process's peak memory
(docs/scene-format.md, "Resource bounds").
"""

from __future__ import annotations

import copy
import json
import math
import os
import resource
import time
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from interact.core.errors import InvalidSceneError  # noqa: E402
from interact.core.scene_file import load_scene  # noqa: E402
from interact.io import SceneImportError  # noqa: E402
from interact.planning.interact_planner import InteractPlanner  # noqa: E402
from interact.planning.pdm_closed import PDMClosedPlanner  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scene-format.md"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
AV2_DIR = next(iter(sorted((SHARED / "av2").glob("*"))), SHARED / "av2" / "missing")
CR_FILE = SHARED / "commonroad" / "USA_US101-3_3_T-1.xml"

BOUNDED = {"scene": 150, "av2": 25, "commonroad": 8, "checkpoint": 12}
FULL = {"scene": 10_000, "av2": 2_000, "commonroad": 600, "checkpoint": 300}
LOAD_LIMIT_S = 2.0
PLAN_LIMIT_S = 20.0
STATS: dict[str, float] = {}


def _settings(n: int, derandomize: bool) -> settings:
    return settings(max_examples=n, deadline=None, database=None, derandomize=derandomize,
                    suppress_health_check=list(HealthCheck), print_blob=True)


def _note(kind: str, seconds: float) -> None:
    STATS[f"{kind}_examples"] = STATS.get(f"{kind}_examples", 0) + 1
    STATS[f"{kind}_max_s"] = max(STATS.get(f"{kind}_max_s", 0.0), seconds)
    STATS["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = os.environ.get("INTERACT_FUZZ_STATS")  # a long profile's figures so far, for a run that is cut short
    if out and STATS[f"{kind}_examples"] % 50 == 0:
        Path(out).write_text(json.dumps(STATS, indent=1))


def _minimal_scene() -> dict:
    """The version-2 example of docs/scene-format.md (two lanes, one car, a red light): small enough to plan fast."""
    text = DOCS.read_text()
    start = text.index("```json", text.index("## Minimal example")) + len("```json")
    return json.loads(text[start: text.index("```", start)])


# ------------------------------------------------------------------ mutations
NASTY = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1e308, -1e308, 1e20, 1e7, -1e-300, 2**63, 0.5, 3.3]),
    st.text(max_size=8), st.sampled_from(["\ud800", "", "1.0", "nan", "a" * 300]), st.none(), st.booleans(),
    st.lists(st.floats(allow_nan=False, width=32), max_size=4), st.just([]), st.just({}),
    st.integers(min_value=2, max_value=80).map(lambda d: _nest(d)),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _nest(depth: int):
    value = 1.0
    for _ in range(depth):
        value = [value]
    return value


def _paths(doc, prefix=()) -> list[tuple]:
    """Every container entry's path in a JSON document (lists capped at their first 3 entries)."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc[:3]) if isinstance(doc, list) else ()
    for key, value in items:
        out.append((*prefix, key))
        out.extend(_paths(value, (*prefix, key)))
    return out


@st.composite
def mutated(draw, base: dict) -> dict:
    """``base`` with 1-3 field-level mutations: a value replaced, scaled or shifted, a key removed or added, a list
    entry dropped or repeated."""
    doc = copy.deepcopy(base)
    paths = _paths(doc)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        parent = doc
        try:
            for key in path[:-1]:
                parent = parent[key]
            key = path[-1]
            current = parent[key]
        except (KeyError, IndexError, TypeError):
            continue
        if not isinstance(parent, (dict, list)):  # an earlier mutation replaced a container on the path by a string
            continue
        op = draw(st.sampled_from(["replace", "replace", "scale", "shift", "delete", "add", "repeat"]))
        if op == "replace":
            parent[key] = draw(NASTY)
        elif op in ("scale", "shift") and isinstance(current, (int, float)) and not isinstance(current, bool):
            factor = draw(st.sampled_from([-1.0, 1e3, 1e6, 1e-6, 10.0, 0.0]))
            parent[key] = current * factor if op == "scale" else current + draw(st.floats(-1e4, 1e4))
        elif op == "delete":
            del parent[key]
        elif op == "add" and isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=5))] = draw(NASTY)
        elif op == "repeat" and isinstance(parent, list):
            parent.insert(int(key), copy.deepcopy(current))
    return doc


def _check_plan(result) -> None:
    traj = result.trajectory
    for part in (traj.poses, traj.speed, traj.acceleration):
        assert np.isfinite(np.asarray(part, dtype=float)).all(), result.error
    assert len(traj.poses) > 1


def _scene_example(doc: dict, tmp: Path, plan_interact: bool) -> None:
    path = tmp / "scene.json"
    path.write_text(json.dumps(doc))
    t0 = time.perf_counter()
    try:
        scene = load_scene(path)
    except InvalidSceneError:
        _note("scene_load", time.perf_counter() - t0)
        return
    elapsed = time.perf_counter() - t0
    _note("scene_load", elapsed)
    assert elapsed <= LOAD_LIMIT_S or STATS.get("scene_load_examples", 0) < 3  # the first loads import / compile
    t0 = time.perf_counter()
    _check_plan(PDMClosedPlanner().plan(scene))
    if plan_interact:
        _check_plan(InteractPlanner().plan(scene))
    _note("plan", time.perf_counter() - t0)
    assert time.perf_counter() - t0 <= PLAN_LIMIT_S


def _scene_test(n: int, derandomize: bool):
    base = _minimal_scene()

    @_settings(n, derandomize)
    @given(doc=mutated(base), plan_interact=st.booleans())
    def run(tmp_path_factory, doc, plan_interact):
        _scene_example(doc, tmp_path_factory.getbasetemp(), plan_interact)

    return run


test_scene_documents = _scene_test(BOUNDED["scene"], derandomize=True)
test_scene_documents_full = pytest.mark.fuzz(_scene_test(FULL["scene"], derandomize=False))


# ------------------------------------------------------------------ importers
def _av2_base():
    if not AV2_DIR.is_dir():
        pytest.skip(f"recorded data absent: {AV2_DIR}")
    return json.loads(next(AV2_DIR.glob("log_map_archive_*.json")).read_text())


def _av2_example(folder: Path, doc: dict, table_edit) -> None:
    from interact.io.av2 import import_av2

    if not folder.exists():
        folder.mkdir(parents=True)
        for f in AV2_DIR.iterdir():
            (folder / f.name).write_bytes(f.read_bytes())
    map_path = next(folder.glob("log_map_archive_*.json"))
    map_path.write_text(json.dumps(doc))
    parquet = next(folder.glob("scenario_*.parquet"))
    original = next(AV2_DIR.glob("scenario_*.parquet"))
    if table_edit is None:
        parquet.write_bytes(original.read_bytes())
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pq.read_table(original)
        column, row, value = table_edit
        values = table.column(column).to_pylist()
        values[row % len(values)] = value
        try:
            table = table.set_column(table.column_names.index(column), column, pa.array(values))
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError, TypeError, ValueError):
            return  # pyarrow cannot hold the mixed column: no file to import
        pq.write_table(table, parquet)
    t0 = time.perf_counter()
    try:
        imported = import_av2(folder)
    except SceneImportError:
        _note("import", time.perf_counter() - t0)
        return
    _note("import", time.perf_counter() - t0)
    _check_plan(PDMClosedPlanner().plan(imported.scene))


TABLE_EDITS = st.one_of(st.none(), st.tuples(
    st.sampled_from(["timestep", "position_x", "position_y", "heading", "velocity_x", "track_id", "object_type"]),
    st.integers(0, 10_000), NASTY))


def _av2_test(n: int, derandomize: bool):
    @_settings(n, derandomize)
    @given(data=st.data())
    def run(tmp_path_factory, data):
        base = _av2_base()
        small = {"lane_segments": base["lane_segments"], "drivable_areas": base["drivable_areas"],
                 "pedestrian_crossings": dict(list(base["pedestrian_crossings"].items())[:1])}
        doc = data.draw(mutated(small))
        _av2_example(tmp_path_factory.getbasetemp() / "av2", doc, data.draw(TABLE_EDITS))

    return run


test_av2_inputs = _av2_test(BOUNDED["av2"], derandomize=True)
test_av2_inputs_full = pytest.mark.fuzz(_av2_test(FULL["av2"], derandomize=False))

XML_VALUES = st.one_of(st.sampled_from(["nan", "inf", "-1", "1e308", "0", "", "abc", "99999999999", "0.1", "-0.0"]),
                       st.floats(allow_nan=True).map(repr), st.integers(-(2**40), 2**40).map(str))


def _cr_test(n: int, derandomize: bool):
    @_settings(n, derandomize)
    @given(data=st.data())
    def run(tmp_path_factory, data):
        import re

        from interact.io.commonroad import import_commonroad

        if not CR_FILE.is_file():
            pytest.skip(f"recorded data absent: {CR_FILE}")
        text = CR_FILE.read_text()
        # A value between tags (<x>1.5</x>) or of an attribute (id="3"): the XML's fields.
        spans = [m.span(1) for m in re.finditer(r">([^<>\s]+)</", text)]
        spans += [m.span(1) for m in re.finditer(r'="([^"]*)"', text)]
        for _ in range(data.draw(st.integers(1, 3))):
            a, b = data.draw(st.sampled_from(spans))
            text = text[:a] + data.draw(XML_VALUES) + text[b:]
            spans = [(x, y) for x, y in spans if y <= a]  # earlier spans keep their offsets
            if not spans:
                break
        path = tmp_path_factory.getbasetemp() / "cr.xml"
        path.write_text(text)
        t0 = time.perf_counter()
        try:
            imported = import_commonroad(path)
        except SceneImportError:
            _note("import", time.perf_counter() - t0)
            return
        _note("import", time.perf_counter() - t0)
        _check_plan(PDMClosedPlanner().plan(imported.scene))

    return run


test_commonroad_inputs = _cr_test(BOUNDED["commonroad"], derandomize=True)
test_commonroad_inputs_full = pytest.mark.fuzz(_cr_test(FULL["commonroad"], derandomize=False))


# ------------------------------------------------------------------ checkpoints
CHECKPOINT_EDITS = st.tuples(st.sampled_from(["tokenizer", "model", "vocabulary", "state_dict", "format", "version"]),
                             st.integers(0, 50), st.sampled_from(["nan", "value", "drop", "shape", "type"]))


def _checkpoint_test(n: int, derandomize: bool):
    @_settings(n, derandomize)
    @given(edit=CHECKPOINT_EDITS, value=NASTY)
    def run(tmp_path_factory, edit, value):
        torch = pytest.importorskip("torch")
        from smart_fixtures import tiny_checkpoint

        from interact.prediction.smart.checkpoint import CheckpointError, load_checkpoint, sha256_file

        base = tmp_path_factory.getbasetemp() / "base.pt"
        if not base.exists():
            tiny_checkpoint(base)
        doc = torch.load(base, weights_only=True)
        section, index, how = edit
        target = doc[section]
        if isinstance(target, dict) and target:
            key = sorted(target, key=str)[index % len(target)]
            old = target[key]
            if how == "drop":
                del target[key]
            elif how == "nan" and isinstance(old, torch.Tensor) and old.is_floating_point() and old.numel():
                old.view(-1)[index % old.numel()] = math.nan
            elif how == "shape" and isinstance(old, torch.Tensor):
                target[key] = old.reshape(-1)[:-1] if old.numel() > 1 else old.reshape(1, 1)
            elif how == "type":
                target[key] = [old] if not isinstance(old, list) else {"x": old}
            else:
                target[key] = value if not isinstance(value, str) or value.isascii() else "x"
        else:
            doc[section] = value if not isinstance(value, str) or value.isascii() else "x"
        path = tmp_path_factory.getbasetemp() / "fuzz.pt"
        torch.save(doc, path)
        Path(f"{path}.sha256").write_text(f"{sha256_file(path)}  {path.name}\n")
        t0 = time.perf_counter()
        try:
            load_checkpoint(path)
        except CheckpointError:
            pass
        _note("checkpoint", time.perf_counter() - t0)

    return run


test_checkpoint_files = _checkpoint_test(BOUNDED["checkpoint"], derandomize=True)
test_checkpoint_files_full = pytest.mark.fuzz(_checkpoint_test(FULL["checkpoint"], derandomize=False))


@pytest.mark.fuzz
def test_zz_fuzz_report(capsys):
    """Prints the figures of the profile (run with -s): examples, worst times, peak memory."""
    with capsys.disabled():
        print("\nfuzz profile:", json.dumps(STATS, indent=1))
