"""Synthetic TrafficLogs and tiny SMART models for the predictor tests (no SUMO, no training data needed).

Agents drive a unicycle model at 10 Hz with random, smooth acceleration and yaw-rate profiles (lane-change like
swerves, braking, a few stationary agents), on a map of straight and curved lane polylines.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from interact.core.types import AgentType
from interact.prediction.smart.checkpoint import save_checkpoint
from interact.prediction.smart.data import MapPolylines, PolylineKind, TrafficLog
from interact.prediction.smart.model import ModelConfig, SmartModel
from interact.prediction.smart.tokenizer import MotionVocabulary, TokenizerConfig, build_vocabulary

TINY_TOKENIZER = TokenizerConfig(vocab_size=(1024, 32, 32), tolerance=(0.03, 0.05, 0.05))
"""Finer than the shipped 0.1 m: 40 small synthetic logs need it to cover held-out curves."""
TINY_MODEL = ModelConfig(hidden=32, heads=4, map_layers=1, agent_layers=2, dropout=0.0)


def synthetic_log(seed: int, steps: int = 150, agents: int = 8) -> TrafficLog:
    """``agents`` vehicles (agent 0 = ego) near a 3-lane road, ``steps`` steps at 10 Hz; the last agent appears
    after a third of the log."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    x, y, h = np.zeros((steps, agents)), np.zeros((steps, agents)), np.zeros((steps, agents))
    speed = np.zeros((steps, agents))
    x[0] = rng.uniform(0, 120, agents)
    y[0] = rng.integers(0, 3, agents) * 3.5
    h[0] = rng.normal(0, 0.02, agents)
    speed[0] = rng.uniform(4, 16, agents)
    stopped = rng.random(agents) < 0.15
    speed[0, stopped] = 0.0
    # Smooth random controls: a sum of a few sinusoids per agent.
    t = np.arange(steps)[:, None] * dt
    acc = sum(rng.normal(0, 0.6, agents) * np.sin(rng.uniform(0.1, 0.6, agents) * t + rng.uniform(0, 6, agents))
              for _ in range(2))
    yaw = sum(rng.normal(0, 0.02, agents) * np.sin(rng.uniform(0.2, 0.8, agents) * t + rng.uniform(0, 6, agents))
              for _ in range(2))
    for i in range(1, steps):
        speed[i] = np.where(stopped, 0.0, np.clip(speed[i - 1] + acc[i - 1] * dt, 0.0, 18.0))
        h[i] = h[i - 1] + np.where(speed[i - 1] > 0.5, yaw[i - 1], 0.0) * dt
        x[i] = x[i - 1] + speed[i - 1] * np.cos(h[i - 1]) * dt
        y[i] = y[i - 1] + speed[i - 1] * np.sin(h[i - 1]) * dt
    valid = np.ones((steps, agents), bool)
    if agents > 3:
        valid[: steps // 3, agents - 1] = False  # one agent appears later
    s = np.linspace(0, 400, 81)
    lanes = [np.stack([s - 50, np.full_like(s, k * 3.5)], -1) for k in range(3)]
    arc = np.linspace(0, np.pi / 2, 30)
    lanes.append(np.stack([350 + 40 * np.sin(arc), 40 * (1 - np.cos(arc))], -1))
    polylines = MapPolylines.from_list(lanes, [PolylineKind.LANE_CENTERLINE] * len(lanes))
    return TrafficLog(x, y, h, speed * np.cos(h), speed * np.sin(h), valid,
                      np.full(agents, AgentType.VEHICLE, np.int8), np.full(agents, 4.6), np.full(agents, 1.9),
                      polylines, ego=0, scenario_id=f"synthetic-{seed}", seed=seed)


@functools.lru_cache(maxsize=4)
def synthetic_vocabulary(seed: int = 0, cfg: TokenizerConfig = TINY_TOKENIZER) -> MotionVocabulary:
    """The vocabulary of 40 synthetic logs (seeds ``seed`` ..); held-out tests use seeds >= 100."""
    return build_vocabulary([synthetic_log(s) for s in range(seed, seed + 40)], cfg, seed)


def tiny_model(vocab: MotionVocabulary, cfg: ModelConfig = TINY_MODEL, seed: int = 0) -> SmartModel:
    torch.manual_seed(seed)
    traj, sizes = vocab.padded()
    return SmartModel(cfg, vocab.config, torch.tensor(traj, dtype=torch.float32), torch.tensor(sizes)).eval()


def tiny_checkpoint(path: Path, seed: int = 0) -> Path:
    """An untrained tiny model saved as a complete checkpoint (weights, vocabulary, manifest, card)."""
    vocab = synthetic_vocabulary(seed)
    manifest = {"files": [{"name": "synthetic", "sha256": "0" * 64}], "sha256": "0" * 64}
    return save_checkpoint(path, tiny_model(vocab, seed=seed), vocab, manifest, {"seed": seed, "steps": 0}, {})
