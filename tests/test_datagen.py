"""Training data for the learned predictor: shard format, generation, split, resume, held-out evaluation."""

import json

import numpy as np
import pytest

from interact.bench.datagen import (
    DATAGEN_SEED_BASE,
    DatagenConfig,
    datagen_spec,
    generate,
    split_of,
)
from interact.bench.predict_eval import EVAL_START, evaluate, situations, stay_in_lane
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.prediction.smart.data import InvalidTrafficLogError, TrafficLog, log_from_scene, map_polylines
from interact.scenes.synthetic import load_reference_scene
from interact.sim.scenarios import SUITES


def test_datagen_seeds_are_disjoint_from_every_benchmark_seed():
    bench = {spec.key.seed for specs in SUITES.values() for spec in specs}
    assert max(bench) < DATAGEN_SEED_BASE
    assert datagen_spec(0, ("lane-change",)).key.seed == DATAGEN_SEED_BASE
    assert datagen_spec(EVAL_START, ("lane-change",)).key.seed == DATAGEN_SEED_BASE + EVAL_START


def test_split_is_by_scenario_and_stable():
    splits = [split_of(i, 0.1) for i in range(2000)]
    assert splits == [split_of(i, 0.1) for i in range(2000)]
    share = splits.count("validation") / len(splits)
    assert 0.07 < share < 0.13
    assert all(split_of(i, 1.0) == "validation" for i in range(50))


def test_unknown_or_selection_suite_is_refused(tmp_path):
    with pytest.raises(ValueError, match="smoke"):
        generate(tmp_path, DatagenConfig(scenarios=1, suites=("smoke",)), progress=False)
    with pytest.raises(ValueError, match="nope"):
        generate(tmp_path, DatagenConfig(scenarios=1, suites=("nope",)), progress=False)
    with pytest.raises(ValueError, match="tune"):  # the tuning seeds are no scenario type to re-seed
        generate(tmp_path, DatagenConfig(scenarios=1, suites=("tune",)), progress=False)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("datagen")
    # Scenario 0 uses SUMO's driver and scenario 2 follows anchors (drawn from seed 0; asserted below).
    manifest = generate(out, DatagenConfig(scenarios=3), progress=False)
    return out, manifest


def test_generation_writes_loadable_shards_with_hashes(generated):
    out, manifest = generated
    assert not manifest["failed"]
    assert [e["index"] for e in manifest["shards"]] == [0, 1, 2]
    assert {e["mode"] for e in manifest["shards"]} == {"sumo", "anchor"}
    for entry in manifest["shards"]:
        path = out / entry["file"]
        import hashlib

        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
        log = TrafficLog.load(path)
        assert log.ego == 0 and log.valid[:, 0].all()
        assert log.num_steps == 201 and log.num_agents > 3
        assert np.isfinite(log.x[log.valid]).all()
        assert log.polylines.num > 0
        assert log.metadata["ego_mode"] == entry["mode"]
        speed = np.hypot(log.vx[:, 0], log.vy[:, 0])
        step = np.hypot(np.diff(log.x[:, 0]), np.diff(log.y[:, 0])) / log.dt
        # The stored ego velocity is consistent with its motion (box centre, 10 Hz).
        assert np.median(np.abs(step - 0.5 * (speed[1:] + speed[:-1]))) < 0.3


def test_generation_resumes_without_rewriting(generated):
    out, manifest = generated
    first = out / manifest["shards"][0]["file"]
    mtime = first.stat().st_mtime_ns
    again = generate(out, DatagenConfig(scenarios=3), progress=False)
    assert first.stat().st_mtime_ns == mtime
    assert [e["sha256"] for e in again["shards"]] == [e["sha256"] for e in manifest["shards"]]
    assert len(json.loads((out / "manifest.json").read_text())["batches"]) == 2


def test_shard_errors_name_the_problem(tmp_path, generated):
    out, manifest = generated
    log = TrafficLog.load(out / manifest["shards"][0]["file"])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InvalidTrafficLogError, match="bad.npz"):
        TrafficLog.load(bad)
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes((out / manifest["shards"][0]["file"]).read_bytes()[:200])
    with pytest.raises(InvalidTrafficLogError, match="trunc.npz"):
        TrafficLog.load(truncated)
    from dataclasses import replace

    other = replace(log, x=log.x[:, :2])
    with pytest.raises(InvalidTrafficLogError, match="shape"):
        TrafficLog.load(other.save(tmp_path / "shape.npz"))


def test_round_trip(tmp_path):
    scene = load_reference_scene()
    log = log_from_scene(scene)
    back = TrafficLog.load(log.save(tmp_path / "scene"))
    assert np.allclose(back.x, log.x, atol=1e-4) and (back.valid == log.valid).all()
    assert (back.polylines.offsets == log.polylines.offsets).all()


def test_log_from_scene_puts_the_ego_box_centre_first():
    scene = load_reference_scene()
    log = log_from_scene(scene)
    centre = scene.ego.center_xy(scene.vehicle)
    assert np.allclose([log.x[-1, 0], log.y[-1, 0]], centre)
    assert log.num_agents == scene.agents.num + 1
    assert np.allclose(log.x[:, 1:], scene.agents.x.T)
    assert map_polylines(scene.map).num == len(scene.map.lanes) + len(scene.map.crosswalks) + len(scene.map.areas)


def test_evaluation_of_constant_velocity_on_generated_logs(generated):
    from interact.bench.predict_eval import road_for

    out, manifest = generated
    items = []
    for entry in manifest["shards"]:
        log = TrafficLog.load(out / entry["file"])
        found = situations(log, road_for(log, {}, out / "nets"))
        for item in found:
            # The rebuilt scene puts the ego and the agents where the log has them at the current step.
            t0 = item.scene.timestep
            centre = item.scene.ego.center_xy(item.scene.vehicle)
            assert np.allclose(centre, [log.x[t0, 0], log.y[t0, 0]], atol=1e-3)
            cols = np.array([int(i) for i in item.scene.agents.ids], dtype=int)
            assert np.allclose(item.scene.agents.current_xy(), np.stack([log.x[t0, cols], log.y[t0, cols]], -1))
            assert np.allclose(item.truth_xy[:, 0], item.scene.agents.current_xy())
        items += found
    assert items
    doc = evaluate(ConstantVelocityPredictor(), items, samples=2, progress=False)
    assert doc["situations"] == len(items) and doc["agents"] > 0
    assert 0.0 < doc["ade_5s"] < doc["fde_5s"]
    assert doc["min_ade_5s"] == doc["ade_5s"]  # deterministic predictor
    assert 0.0 <= doc["collision_rate"] <= 1.0
    if doc["cut_ins"]:
        assert doc["conditioning_effect"] == 0.0  # constant velocity ignores the ego


def test_stay_in_lane_anchor_keeps_speed_and_heading():
    future = np.zeros((51, 7))
    future[:, 2], future[:, 3] = 0.3, 10.0
    anchor = stay_in_lane(future)
    step = np.hypot(*np.diff(anchor[:, :2], axis=0).T)
    assert np.allclose(step, 1.0) and np.allclose(anchor[:, 2], 0.3)


def test_log_from_scene_backfills_an_agent_first_seen_now_at_constant_velocity():
    """An agent observed only at the current step gets ``min_history`` earlier steps from its current velocity
    (so the model sees its speed in a token); observed steps and other agents are left as they are."""
    from dataclasses import replace

    scene = load_reference_scene()
    a = scene.agents
    valid = a.valid.copy()
    valid[0, :-1] = False
    valid[1, :-3] = False  # seen for the last 3 steps
    vx, vy = a.vx.copy(), a.vy.copy()
    vx[0, -1], vy[0, -1] = 4.0, -1.0
    scene = replace(scene, agents=replace(a, valid=valid, vx=vx, vy=vy))
    plain, filled = log_from_scene(scene), log_from_scene(scene, min_history=5)
    assert (plain.valid[:-1, 1] == False).all()  # noqa: E712 -- column 1 is agent 0
    back = np.arange(1, 6)[::-1]  # steps before now, oldest first
    assert filled.valid[-6:, 1].all() and not filled.valid[:-6, 1].any()
    np.testing.assert_allclose(filled.x[-6:-1, 1], a.x[0, -1] - 0.4 * back)
    np.testing.assert_allclose(filled.y[-6:-1, 1], a.y[0, -1] + 0.1 * back)
    np.testing.assert_allclose(filled.heading[-6:-1, 1], a.heading[0, -1])
    assert filled.valid[-6:, 2].all() and np.allclose(filled.x[-3:, 2], a.x[1, -3:])  # observed steps kept
    others = np.arange(filled.num_agents) > 2
    assert (filled.valid[:, others] == plain.valid[:, others]).all()
    assert np.allclose(filled.x[:, others], plain.x[:, others])
