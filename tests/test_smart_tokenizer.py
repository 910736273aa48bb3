"""Motion tokenizer: vocabulary, drift-corrected tokenisation, decoding, map segments (REFERENCE_smart.md §1)."""

from __future__ import annotations

import numpy as np
from smart_fixtures import TINY_TOKENIZER, synthetic_log, synthetic_vocabulary

from interact.prediction.smart.data import MapPolylines
from interact.prediction.smart.tokenizer import (
    build_vocabulary,
    compose,
    map_segments,
    relative,
    tokenize_log,
)

MEAN_BOUND_M, MAX_BOUND_M = 0.05, 1.5
"""Stated bounds over 5 s (10 tokens) of held-out logs, fixture vocabulary (1024 tokens from 40 synthetic logs):
mean position error of the reconstruction <= 5 cm, worst agent step <= 1.5 m (the worst case is a sustained curve
between two token curvatures; on 40 SUMO logs the shipped configuration gives mean 5 cm, p99 14 cm)."""


def _position_error(seq) -> np.ndarray:
    err = np.linalg.norm(seq.pose[..., :2] - seq.logged[..., :2], axis=-1)
    return np.where(seq.valid, err, 0.0)


def test_vocabulary_is_deterministic_and_starts_with_zero_motion():
    logs = [synthetic_log(s) for s in range(5)]
    vocab = build_vocabulary(logs, TINY_TOKENIZER, 3)
    again = build_vocabulary(logs, TINY_TOKENIZER, 3)
    assert vocab.sizes[0] <= TINY_TOKENIZER.vocab_size[0]
    np.testing.assert_array_equal(vocab.trajectories[0], again.trajectories[0])
    np.testing.assert_array_equal(vocab.trajectories[0][0], 0.0)
    assert vocab.borrowed == (False, True, True)  # no pedestrians / cyclists in the synthetic logs
    assert vocab.trajectories[0].shape[1:] == (TINY_TOKENIZER.shift + 1, 3)


def test_round_trip_within_bound_over_5_s():
    vocab = synthetic_vocabulary(0)
    for seed in (100, 101, 102):
        seq = tokenize_log(synthetic_log(seed, steps=51), vocab)
        assert len(seq.steps) == 11  # current step + 10 tokens = 5 s
        err = _position_error(seq)[seq.valid]
        assert err.mean() < MEAN_BOUND_M
        assert err.max() < MAX_BOUND_M
        # Decoding the tokens from the first pose reproduces the reconstructed poses (§1.4).
        pose = seq.pose[0]
        kinds = np.zeros(seq.pose.shape[1], dtype=np.int64)
        for i in range(1, len(seq.steps)):
            ok = seq.token[i] >= 0
            steps = vocab.decode(kinds[ok], pose[ok], seq.token[i, ok])
            np.testing.assert_allclose(steps[:, -1], seq.pose[i, ok], atol=1e-9)
            pose = np.where(ok[:, None], seq.pose[i], seq.logged[i])


def test_drift_correction_bounds_error_where_naive_accumulation_grows():
    vocab = synthetic_vocabulary(0)
    log = synthetic_log(200, steps=301, agents=6)  # 30 s = 60 tokens
    seq = tokenize_log(log, vocab)
    corrected = _position_error(seq)[:, :5]  # agents valid throughout
    # Naive: each token matched between consecutive *logged* poses, then the tokens are chained.
    kinds = np.zeros(5, dtype=np.int64)
    pose = seq.logged[0, :5]
    naive = np.zeros_like(corrected)
    for i in range(1, len(seq.steps)):
        ids, _ = vocab.match(kinds, seq.logged[i - 1, :5], seq.logged[i, :5])
        pose = compose(pose, vocab.padded()[0][0][ids, -1])
        naive[i] = np.linalg.norm(pose[:, :2] - seq.logged[i, :5, :2], axis=-1)
    assert corrected.mean() < MEAN_BOUND_M
    assert corrected.max() < MAX_BOUND_M
    assert corrected[-10:].max() < 2 * corrected[:10].max() + 0.1  # bounded: no growth with the sequence length
    assert naive[-1].mean() > 5 * corrected[-1].mean()


def test_invalid_step_resets_to_the_log_and_yields_no_token():
    vocab = synthetic_vocabulary(0)
    log = synthetic_log(7, steps=60)
    seq = tokenize_log(log, vocab)
    late = log.num_agents - 1  # invalid for the first third
    first = int(np.flatnonzero(seq.valid[:, late])[0])
    assert (seq.token[: first + 1, late] == -1).all()
    np.testing.assert_allclose(seq.pose[first, late], seq.logged[first, late])
    assert (seq.token[first + 1:, late] >= 0).all()


def test_heading_flip_is_cleaned_before_matching():
    log = synthetic_log(3, steps=40, agents=2)
    heading = log.heading.copy()
    heading[20, 1] += np.pi  # a one-step 180-degree flip of the box heading
    flipped = type(log)(**{**log.__dict__, "heading": heading})
    vocab = synthetic_vocabulary(0)
    a, b = tokenize_log(log, vocab), tokenize_log(flipped, vocab)
    np.testing.assert_array_equal(a.token, b.token)


def test_match_target_reaches_the_target_within_token_resolution():
    vocab = synthetic_vocabulary(0)
    start = np.array([[10.0, -3.0, 0.4], [0.0, 0.0, -2.0]])
    target = compose(start, np.array([[5.0, 0.2, 0.03], [3.0, -0.1, -0.02]]))
    ids, reached = vocab.match(np.zeros(2, dtype=np.int64), start, target)
    np.testing.assert_allclose(reached, compose(start, vocab.trajectories[0][ids, -1]))
    assert np.linalg.norm(reached[:, :2] - target[:, :2], axis=-1).max() < 0.2


def test_match_is_the_argmin_of_the_closed_form_corner_distance():
    """The compiled ``match`` picks, per agent and own vocabulary, the first token minimising
    |dp|^2 + (l^2 + w^2) / 2 (1 - cos dtheta) in the start frame (brute force in numpy here)."""
    vocab = synthetic_vocabulary(0)
    cfg = vocab.config
    rng = np.random.default_rng(4)
    kinds = rng.integers(0, 3, 200)
    start = rng.normal(size=(200, 3)) * [30.0, 30.0, 2.0]
    target = compose(start, rng.normal(size=(200, 3)) * [3.0, 1.0, 0.2])
    ids, reached = vocab.match(kinds, start, target)
    for a, k in enumerate(kinds):
        goal, final = relative(start[a], target[a]), vocab.trajectories[k][:, -1]
        spread = 0.5 * (cfg.box_length[k] ** 2 + cfg.box_width[k] ** 2)
        d2 = ((goal[:2] - final[:, :2]) ** 2).sum(-1) + spread * (1.0 - np.cos(goal[2] - final[:, 2]))
        assert ids[a] == int(np.argmin(d2))
    np.testing.assert_allclose(reached, np.stack([compose(start[a], vocab.trajectories[k][ids[a], -1])
                                                  for a, k in enumerate(kinds)]), atol=1e-9)


def test_vocabulary_from_empty_types_borrows_vehicle_tokens():
    vocab = build_vocabulary([synthetic_log(0)], TINY_TOKENIZER, 0)
    np.testing.assert_array_equal(vocab.trajectories[1], vocab.trajectories[0][: TINY_TOKENIZER.vocab_size[1]])


def test_map_segments_are_5_m_pieces_in_their_own_frame():
    line = np.stack([np.linspace(0, 23, 24), np.zeros(24)], -1)
    seg = map_segments(MapPolylines.from_list([line], [0]))
    # 23 m: four 5 m pieces and a 3 m remainder.
    assert seg.num == 5
    np.testing.assert_allclose(seg.pose[:, 0], [0, 5, 10, 15, 20])
    np.testing.assert_allclose(seg.points[:4], np.tile([[2.5, 0.0], [5.0, 0.0]], (4, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(seg.points[4], [[1.5, 0.0], [3.0, 0.0]], atol=1e-9)
    # Rotation and translation of the map move the poses and leave the local points unchanged.
    th = 0.8
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = map_segments(MapPolylines.from_list([line @ rot.T + [100.0, -20.0]], [0]))
    # (polylines are stored as float32: 1e-4 m)
    np.testing.assert_allclose(moved.points, seg.points, atol=1e-4)
    np.testing.assert_allclose(relative(moved.pose[:1], moved.pose), relative(seg.pose[:1], seg.pose), atol=1e-4)
