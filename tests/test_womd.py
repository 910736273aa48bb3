"""The Waymo Open Motion importer (``interact.io.womd``) on ../shared/data/womd: TFRecord framing, the Scenario
schema, the scene, the CLI and a log-replay run."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("google.protobuf", reason="needs the [womd] extra (protobuf)")

from interact.core.types import AgentType, Scene  # noqa: E402
from interact.io.womd import WOMDImportError, import_womd, read_records  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "womd"
FILE = DATA / "womd_scenario_input.tfrecord"
needs_data = pytest.mark.skipif(not FILE.is_file(), reason=f"WOMD test file not found at {FILE} "
                                                           "(see ../shared/data/README.md)")


@pytest.fixture(scope="module")
def womd():
    if not FILE.is_file():
        pytest.skip(f"WOMD test file not found at {FILE} (see ../shared/data/README.md)")
    return import_womd(FILE)


@needs_data
def test_counts_as_the_data_readme_says(womd):
    """Scenario ee519cf571686d19: 91 steps (current 10), 257 tracks (189 vehicles incl. the SDC, 68 pedestrians),
    114 lanes (no bike lanes), 4 crosswalks, 4 stop signs."""
    scene, rec = womd.scene, womd.recorded
    assert scene.metadata["scenario_id"] == "ee519cf571686d19" and scene.timestep == 10
    assert rec.num + 1 == 257 and rec.x.shape[1] == 91
    assert int(np.sum(rec.types == AgentType.VEHICLE)) == 188 and int(np.sum(rec.types == AgentType.PEDESTRIAN)) == 68
    assert len(scene.map.lanes) == 114 and len(scene.map.crosswalks) == 4
    assert len(scene.metadata["stop_signs"]) == 4
    assert scene.agents.history_len == 11
    assert len(womd.signals) == 91


@needs_data
def test_ego_is_the_sdc_at_its_rear_axle_and_moves_26_m(womd):
    ego, scene = womd.ego, womd.scene
    moved = np.hypot(ego.x[ego.valid][-1] - ego.x[ego.valid][0], ego.y[ego.valid][-1] - ego.y[ego.valid][0])
    assert 20.0 < moved < 32.0
    assert scene.ego.x == ego.x[10] and scene.route.lane_ids
    np.testing.assert_allclose(scene.route.goal_xy, [ego.x[ego.valid][-1], ego.y[ego.valid][-1]])
    lanes = [scene.map.lanes[i] for i in scene.route.lane_ids]
    assert all(b.id in a.successors for a, b in zip(lanes, lanes[1:], strict=False))
    # The SDC and the vehicles that drive (> 5 m) stay on the lane ribbons (widths from the road lines and edges);
    # most of the 188 are parked off the lanes.
    assert np.all(scene.map.signed_distance(np.stack([ego.x[ego.valid], ego.y[ego.valid]], -1)) <= 0.0)
    rec = womd.recorded
    span = np.array([np.hypot(np.ptp(rec.x[i][rec.valid[i]]), np.ptp(rec.y[i][rec.valid[i]])) for i in range(rec.num)])
    driving = (rec.types == AgentType.VEHICLE) & (span > 5.0)
    mask = rec.valid & driving[:, None]
    dist = scene.map.signed_distance(np.stack([rec.x[mask], rec.y[mask]], -1))
    assert driving.sum() >= 5 and np.mean(dist <= 0.5) >= 0.99


@needs_data
def test_round_trip_and_plan(womd, tmp_path):
    from interact.planning.interact_planner import InteractPlanner

    loaded = Scene.load(womd.scene.save(tmp_path / "womd"))
    assert loaded.map.lane_ids == womd.scene.map.lane_ids and loaded.metadata == womd.scene.metadata
    result = InteractPlanner().plan(womd.scene)
    assert not result.fell_back, result.error


@needs_data
def test_log_replay_row(womd):
    from interact.planning.pdm_closed import PDMClosedPlanner
    from interact.sim.metrics import cls_score
    from interact.sim.replay import log_replay, replay_from_import

    log = log_replay(replay_from_import(womd, max_steps=15), PDMClosedPlanner())
    assert log.num_steps == 16 and log.metadata["expert"] == "recorded_ego"
    assert 0.0 <= cls_score(log)["score"] <= 1.0


@needs_data
def test_framing_errors_are_one_line(tmp_path):
    data = FILE.read_bytes()
    cases = {
        "truncated.tfrecord": (data[: len(data) // 2], "length 996519 runs past the end of the file"),
        "header.tfrecord": (data[:5], "record 0: truncated header"),
        "garbage.tfrecord": (b"\x01" * 64, "length CRC"),
        "empty.tfrecord": (b"", "holds no records"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(WOMDImportError) as info:
            import_womd(tmp_path / name)
        assert message in str(info.value) and name in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(WOMDImportError, match="record index 2 outside the file's 1 records"):
        import_womd(f"{FILE}:2")
    # a well-framed record that is not a Scenario
    payload = b"\xff" * 10
    length = struct.pack("<Q", len(payload))
    from interact.io.womd import _masked_crc

    (tmp_path / "bad.tfrecord").write_bytes(length + struct.pack("<I", _masked_crc(length)) + payload + b"\0" * 4)
    assert read_records(tmp_path / "bad.tfrecord") == [payload]
    with pytest.raises(WOMDImportError, match="record 0: not a Scenario message"):
        import_womd(tmp_path / "bad.tfrecord")


@needs_data
def test_cli_import_womd(tmp_path, capsys):
    from interact.cli import main

    out = tmp_path / "womd.json"
    assert main(["import", "womd", f"{FILE}:0", "-o", str(out)]) == 0
    assert "114 lanes" in capsys.readouterr().out
    assert Scene.load(out).metadata["source"] == "womd"
    assert main(["import", "womd", f"{FILE}:5", "-o", str(tmp_path / "no.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "record index 5" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "no.json").exists()
