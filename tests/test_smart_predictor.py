"""SMART predictor: rollout (conditioning, batching, cache), the Predictor seam, checkpoints, training."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from smart_fixtures import TINY_MODEL, TINY_TOKENIZER, synthetic_log, tiny_checkpoint

from interact.core.dynamics import state_from_ego
from interact.core.timing import DT
from interact.planning.registry import PREDICTORS
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.prediction.smart.checkpoint import CheckpointError, load_checkpoint, sha256_file
from interact.prediction.smart.data import MapPolylines, TrafficLog
from interact.prediction.smart.dataset import WindowConfig
from interact.prediction.smart.model import Batch
from interact.prediction.smart.predictor import SmartPredictor, anchor_centres
from interact.prediction.smart.rollout import rollout
from interact.prediction.smart.tokenizer import tokenize_log
from interact.prediction.smart.train import TrainConfig, train
from interact.scenes.synthetic import dense_traffic_scene

HORIZON = 50


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "smart.pt")


@pytest.fixture(scope="module")
def scene():
    return dense_traffic_scene(seed=2)


def _anchors(scene, speeds=(10.0, 6.0, 13.0), yaw_rates=(0.0, 0.0, 0.05)) -> np.ndarray:
    """Rear-axle states (K, 41, 7): constant speed and yaw rate from the ego's state."""
    s0 = state_from_ego(scene.ego)
    out = np.repeat(s0[None, None], len(speeds), 0).repeat(41, 1)
    for k, (v, w) in enumerate(zip(speeds, yaw_rates, strict=True)):
        out[k, :, 3] = v
        for t in range(1, 41):
            h = out[k, t - 1, 2]
            out[k, t, 0] = out[k, t - 1, 0] + v * np.cos(h) * DT
            out[k, t, 1] = out[k, t - 1, 1] + v * np.sin(h) * DT
            out[k, t, 2] = h + w * DT
    return out


def test_registry_offers_both_learned_predictors():
    assert {"cv", "smart", "smart-uncond"} <= set(PREDICTORS)


def test_prediction_shapes_current_state_and_fallbacks(checkpoint, scene):
    pred_ = SmartPredictor(checkpoint)
    anchors = _anchors(scene)
    pred = pred_.predict(scene, anchors, HORIZON, np.random.default_rng(0))
    a = scene.agents
    assert pred.xy.shape == (3, a.num, HORIZON + 1, 2) and pred.velocity.shape == pred.xy.shape
    assert pred.heading.shape == pred.valid.shape == (3, a.num, HORIZON + 1)
    assert np.isfinite(pred.xy).all() and np.isfinite(pred.velocity).all()
    np.testing.assert_allclose(pred.xy[:, :, 0], np.broadcast_to(a.current_xy(), (3, a.num, 2)))
    ctx = pred_.context(scene)
    rolled = ctx.agents[ctx.agents > 0] - 1
    others = np.setdiff1d(np.arange(a.num), rolled)
    assert len(rolled) > 3 and len(others) > 0  # dense traffic: some agents lie beyond the model's 80 m
    cv = ConstantVelocityPredictor().predict(scene, anchors, HORIZON)
    np.testing.assert_allclose(pred.xy[:, others], cv.xy[:, others])
    np.testing.assert_array_equal(pred.valid[:, others], cv.valid[:, others])
    assert pred.valid[:, rolled].all()
    # Agents move about as fast as they drove: the 10 Hz steps are continuous from the current pose.
    step = np.linalg.norm(np.diff(pred.xy[:, rolled], axis=2), axis=-1)
    assert step.max() < 4.0
    # Same rng seed, same prediction; another seed, another sample.
    again = pred_.predict(scene, anchors, HORIZON, np.random.default_rng(0))
    np.testing.assert_array_equal(again.xy, pred.xy)
    other = pred_.predict(scene, anchors, HORIZON, np.random.default_rng(1))
    assert not np.array_equal(other.xy, pred.xy)


def test_conditioned_rollout_reproduces_the_anchor(checkpoint, scene):
    pred_ = SmartPredictor(checkpoint)
    anchors = _anchors(scene)
    ctx = pred_.context(scene)
    centres = anchor_centres(anchors, scene, 50)  # (K, 51, 3) box centres at 10 Hz
    targets = centres[:, 5::5]  # at 0.5 s .. 5 s
    res = rollout(pred_.model, pred_.vocab, ctx, 10, [1, 2, 3], 5, targets)
    ego = res.poses[:, ctx.ego, 5::5]
    # The ego follows exactly the drift-corrected tokenisation of the anchor: its error is the tokenisation error.
    k = len(anchors)
    log = TrafficLog(centres[..., 0].T, centres[..., 1].T, centres[..., 2].T, np.zeros((51, k)), np.zeros((51, k)),
                     np.ones((51, k), bool), np.zeros(k, np.int8), np.full(k, 4.8), np.full(k, 2.0),
                     MapPolylines.from_list([], []))
    tokenised = tokenize_log(log, pred_.vocab).pose[1:].transpose(1, 0, 2)  # (K, 10, 3)
    np.testing.assert_allclose(ego, tokenised, atol=1e-4)
    err = np.linalg.norm(ego[..., :2] - targets[..., :2], axis=-1)
    assert err[:2].max() < 0.1  # straight anchors: a few centimetres
    assert err.max() < 1.0  # the curving one: bounded by the fixture vocabulary's curvature resolution
    free = rollout(pred_.model, pred_.vocab, ctx, 10, [1, 2, 3], 5, None)
    free_err = np.linalg.norm(free.poses[:, ctx.ego, 5::5, :2] - targets[..., :2], axis=-1)
    assert free_err.max() > 3 * err.max()  # the (untrained) model left alone does not follow the anchor
    uncond = SmartPredictor(checkpoint, conditioned=False)
    assert uncond.name == "smart-uncond" and pred_.name == "smart"


def test_batch_of_anchors_equals_separate_runs(checkpoint, scene):
    pred_ = SmartPredictor(checkpoint)
    ctx = pred_.context(scene)
    targets = anchor_centres(_anchors(scene), scene, 50)[:, 5::5]
    seeds = [11, 12, 13]
    batched = rollout(pred_.model, pred_.vocab, ctx, 10, seeds, 5, targets)
    for b, seed in enumerate(seeds):
        alone = rollout(pred_.model, pred_.vocab, ctx, 10, [seed], 5, targets[b:b + 1])
        np.testing.assert_array_equal(alone.tokens[0], batched.tokens[b])
        np.testing.assert_allclose(alone.poses[0], batched.poses[b], atol=1e-9)


def test_incremental_rollout_equals_full_recomputation(checkpoint, scene):
    pred_ = SmartPredictor(checkpoint)
    model, ctx = pred_.model, pred_.context(scene)
    n = 6
    res = rollout(model, pred_.vocab, ctx, n, [5, 6], 5, None, return_logits=True)
    assert res.prefill_ms > 0 and len(res.token_ms) == n and min(res.token_ms) > 0  # what `latency` reports
    hist = ctx.batch
    s = hist.token.shape[2]
    future = torch.as_tensor(res.poses[:, :, 5::5] - ctx.origin, dtype=torch.float32)  # (B, A, n, 3)
    pose = torch.cat([hist.pose.expand(2, -1, -1, -1), future], 2)
    token = torch.cat([hist.token.expand(2, -1, -1), torch.as_tensor(res.tokens)], 2)
    valid = torch.cat([hist.valid.expand(2, -1, -1), torch.ones(2, len(ctx.agents), n, dtype=torch.bool)], 2)
    full = Batch(pose, token, valid, *(x.expand(2, *x.shape[1:]) for x in hist[3:]))
    with torch.no_grad():
        logits = model.logits(model(full), full.kind[:, :, None].expand(-1, -1, s + n))
    for i in range(n):  # decision i was taken on the logits of step s - 1 + i
        np.testing.assert_allclose(res.logits[i], logits[:, :, s - 1 + i].numpy(), rtol=0, atol=2e-4)


def test_samples_per_anchor(checkpoint, scene):
    pred_ = SmartPredictor(checkpoint, samples=3)
    preds = pred_.predict_samples(scene, _anchors(scene), HORIZON, np.random.default_rng(4))
    assert len(preds) == 3 and preds[0].xy.shape == preds[2].xy.shape
    assert not np.array_equal(preds[0].xy, preds[1].xy)


# ------------------------------------------------------------------------------------------- checkpoints
def _rewrite(path: Path, edit) -> None:
    doc = torch.load(path, weights_only=True)
    edit(doc)
    torch.save(doc, path)
    Path(f"{path}.sha256").write_text(f"{sha256_file(path)}  {path.name}\n")


@pytest.fixture()
def fresh(checkpoint, tmp_path) -> Path:
    out = tmp_path / "copy.pt"
    out.write_bytes(checkpoint.read_bytes())
    Path(f"{out}.sha256").write_text(Path(f"{checkpoint}.sha256").read_text().replace(checkpoint.name, out.name))
    return out


def test_checkpoint_round_trip_and_card(checkpoint):
    model, vocab, meta = load_checkpoint(checkpoint)
    card = json.loads(Path(f"{checkpoint}.json").read_text())
    assert card["sha256"] == meta["sha256"] == sha256_file(checkpoint)
    assert card["vocabulary_sizes"] == list(vocab.sizes) and card["parameters"] == sum(
        p.numel() for p in model.parameters())
    assert torch.load(checkpoint, weights_only=True)["format"] == "interact-smart"


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="nothere.pt.*not found"):
        load_checkpoint(tmp_path / "nothere.pt")


def test_cli_names_a_missing_checkpoint_and_exits_2(tmp_path, monkeypatch, capsys):
    from interact.cli import main

    missing = tmp_path / "checkpoints" / "smart.pt"
    monkeypatch.setitem(PREDICTORS, "smart", lambda: SmartPredictor(missing))
    assert main(["latency", "--predictor", "smart", "--repeat", "1", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and f"{missing}: file not found" in err


def test_latency_json_reports_the_learned_prediction_per_token(checkpoint, monkeypatch, capsys):
    from interact.cli import main

    monkeypatch.setitem(PREDICTORS, "smart", lambda: SmartPredictor(checkpoint))
    assert main(["latency", "--predictor", "smart", "--repeat", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"prediction_ms", "pdm_closed_ms", "prediction_ms_per_token", "prediction_step_ms",
            "prediction_prefill_ms", "prediction_call_ms", "crowded_prediction_ms_per_token",
            "crowded_prediction_step_ms"} <= set(out)
    assert out["prediction_num_anchors"] == 5 and out["crowded_prediction_num_agents"] == 40
    # The whole call holds its prefill and its 10 token steps.
    for prefix in ("", "crowded_"):
        parts = out[f"{prefix}prediction_prefill_ms"] + 10 * out[f"{prefix}prediction_ms_per_token"]
        assert out[f"{prefix}prediction_num_agents"] > 0 and parts < out[f"{prefix}prediction_call_ms"]


def test_missing_hash_file(fresh):
    Path(f"{fresh}.sha256").unlink()
    with pytest.raises(CheckpointError, match="missing hash file"):
        load_checkpoint(fresh)


def test_hash_mismatch(fresh):
    data = bytearray(fresh.read_bytes())
    data[len(data) // 2] ^= 0xFF
    fresh.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        load_checkpoint(fresh)


def test_corrupt_file_with_matching_hash(fresh):
    fresh.write_bytes(b"not a torch archive")
    Path(f"{fresh}.sha256").write_text(f"{sha256_file(fresh)}  {fresh.name}\n")
    with pytest.raises(CheckpointError, match="not a readable torch file"):
        load_checkpoint(fresh)


def test_version_mismatch(fresh):
    _rewrite(fresh, lambda d: d.update(version=99))
    with pytest.raises(CheckpointError, match="unsupported version 99"):
        load_checkpoint(fresh)


def test_vocabulary_mismatch(fresh):
    def edit(doc):
        doc["vocabulary"]["trajectories"][0] = doc["vocabulary"]["trajectories"][0][:100]

    _rewrite(fresh, edit)
    with pytest.raises(CheckpointError, match="vocabulary does not match the weights"):
        load_checkpoint(fresh)


def test_vocabulary_larger_than_config(fresh):
    _rewrite(fresh, lambda d: d["tokenizer"].update(vocab_size=[64, 32, 32]))
    with pytest.raises(CheckpointError, match="vocabulary vehicle has shape"):
        load_checkpoint(fresh)


def test_model_config_mismatch(fresh):
    _rewrite(fresh, lambda d: d["model"].update(hidden=64))
    with pytest.raises(CheckpointError, match="weights do not fit the model config"):
        load_checkpoint(fresh)


def test_config_missing_field(fresh):
    _rewrite(fresh, lambda d: d["model"].pop("heads"))
    with pytest.raises(CheckpointError, match=r"ModelConfig mismatch: missing \['heads'\]"):
        load_checkpoint(fresh)


# ------------------------------------------------------------------------------------------- training
def test_train_is_deterministic_and_writes_a_loadable_checkpoint(tmp_path):
    for split, seeds in (("train", (0, 1, 2)), ("val", (50,))):
        for s in seeds:
            synthetic_log(s, steps=120).save(tmp_path / "data" / split / f"{s:03d}.npz")
    cfg = TrainConfig(tokenizer=replace(TINY_TOKENIZER, vocab_size=(128, 16, 16)), model=TINY_MODEL,
                      windows=WindowConfig(phases=(0, 2)), batch_size=4, steps=3, warmup_steps=1)
    metrics = train(tmp_path / "data", tmp_path / "a.pt", cfg, seed=1, device="cpu", progress=False)
    train(tmp_path / "data", tmp_path / "b.pt", cfg, seed=1, device="cpu", progress=False)
    assert {"val_loss", "val_top1", "val_top5"} <= set(metrics)
    a, b = (torch.load(tmp_path / n, weights_only=True) for n in ("a.pt", "b.pt"))
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert a["training"]["steps"] == 3 and len(a["manifest"]["files"]) == 4
    card = json.loads((tmp_path / "a.pt.json").read_text())
    assert card["sha256"] == sha256_file(tmp_path / "a.pt") and card["training"]["steps"] == 3
    assert (tmp_path / "a.pt").stat().st_size < 20e6
    assert not Path(f"{tmp_path / 'a.pt'}.resume.pt").exists()
    SmartPredictor(tmp_path / "a.pt")  # loads through the predictor


def test_edge_cases_no_agents_no_map_odd_horizon(checkpoint, scene):
    import dataclasses

    from interact.scenes.synthetic import make_scene

    pred_ = SmartPredictor(checkpoint)
    rng = np.random.default_rng(0)
    empty = make_scene()
    assert pred_.predict(empty, _anchors(empty), HORIZON, rng).xy.shape == (3, 0, HORIZON + 1, 2)
    far = dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, x=scene.ego.x + 5000.0))  # no map in range
    assert np.isfinite(pred_.predict(far, _anchors(far), HORIZON, rng).xy).all()
    for horizon in (1, 42):
        assert pred_.predict(scene, _anchors(scene), horizon, rng).xy.shape[2] == horizon + 1
