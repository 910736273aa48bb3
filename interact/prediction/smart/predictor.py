"""``SmartPredictor``: the learned model behind the ``Predictor`` protocol, conditioned on each anchor or not.

Per planning cycle: the scene becomes a ``TrafficLog`` (``log_from_scene``: ego in column 0, 2 s history), its
agents valid now near the ego are tokenised and prefilled once, the map is segmented once per map and encoded
once per cycle, then ``rollout`` runs the K anchors in one batch. The anchors are rear-axle states; their box
centres at 0.5 s, 1 s, ... are the ego's token targets (beyond the anchor's end it continues at its final speed
and heading). Token poses are 10 Hz already (every token holds 5 steps); velocities are central differences,
the current velocity at t = 0. Agents the model does not roll (not valid now, beyond the radius or the cap)
get the constant-velocity forecast, with its validity (agents invalid now stay invalid, as ``cv`` does).
"""

from __future__ import annotations

import ctypes
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from interact.core.dynamics import center_xy
from interact.core.timing import DT
from interact.core.types import Scene
from interact.prediction.base import Prediction
from interact.prediction.constant_velocity import ConstantVelocityPredictor
from interact.prediction.smart.checkpoint import load_checkpoint
from interact.prediction.smart.data import MapPolylines, log_from_scene, map_polylines
from interact.prediction.smart.dataset import WindowConfig
from interact.prediction.smart.rollout import RolloutContext, build_context, rollout
from interact.prediction.smart.tokenizer import MapSegments, map_segments

DEFAULT_CHECKPOINT = Path(__file__).with_name("checkpoints") / "smart.pt"
"""Where the trained checkpoint ships (with ``smart.pt.sha256`` and the model card ``smart.pt.json``)."""


def keep_freed_memory(mmap_threshold: int = 16 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Keep large freed blocks in the process heap (glibc ``mallopt``; False where the C library is not glibc).
    By default glibc serves blocks over ~128 KiB with fresh ``mmap`` pages and returns freed heap tops to the OS,
    so every rollout step of ~40 agents (tensors of 0.2-2 MB) pays ~700-1700 page faults, 20-25% of the step; with
    ``mmap_threshold`` / ``trim_threshold`` [bytes] raised the blocks are reused. Process-wide; the cost is up
    to ``trim_threshold`` of freed memory kept."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mmap_set = libc.mallopt(m_mmap_threshold, mmap_threshold)
    return bool(mmap_set and libc.mallopt(m_trim_threshold, trim_threshold))


def anchor_centres(anchors: np.ndarray, scene: Scene, steps: int) -> np.ndarray:
    """Box-centre poses (K, steps+1, 3) of rear-axle anchor states (K, T+1, 7) at DT, continued past T at the
    final speed and heading."""
    k, t1 = anchors.shape[:2]
    states = anchors[:, : steps + 1]
    if t1 <= steps:
        extra = np.arange(1, steps + 2 - t1) * DT  # seconds past the anchor's end
        last = anchors[:, -1]
        ext = np.repeat(last[:, None], len(extra), axis=1)
        ext[..., 0] += last[:, None, 3] * extra * np.cos(last[:, None, 2])
        ext[..., 1] += last[:, None, 3] * extra * np.sin(last[:, None, 2])
        states = np.concatenate([states, ext], axis=1)
    return np.concatenate([center_xy(states, scene.vehicle), states[..., 2:3]], axis=-1)


class SmartPredictor:
    """The SMART-style predictor. ``conditioned``: the ego follows each anchor (name ``smart``); otherwise the
    model samples the ego too (``smart-uncond``). ``top_k`` tokens are sampled from (SMART 5); ``samples``
    futures per anchor in ``predict_samples``. ``threads``: torch CPU threads set at construction (1: the
    per-step ops are small, a second OpenMP thread only adds synchronisation; None leaves torch's setting).
    Construction also calls ``keep_freed_memory`` (process-wide)."""

    def __init__(self, checkpoint: str | os.PathLike = DEFAULT_CHECKPOINT, conditioned: bool = True, top_k: int = 5,
                 samples: int = 1, threads: int | None = 1, windows: WindowConfig | None = None):
        self.model, self.vocab, self.meta = load_checkpoint(checkpoint)
        self.conditioned, self.top_k, self.samples = conditioned, top_k, samples
        self.windows = windows or WindowConfig()  # the agent / map selection of training
        self.name = "smart" if conditioned else "smart-uncond"
        if threads is not None:
            torch.set_num_threads(threads)
        keep_freed_memory()
        with torch.inference_mode():
            self.table = self.model.token_table()  # (3, N+1, h): embeds every token once, not per cycle
        self._map: tuple[object, MapPolylines, MapSegments] | None = None
        self.last_timings: dict = {}  # of the latest predict call, see prediction_latency

    def _segments(self, scene: Scene) -> tuple[MapPolylines, MapSegments]:
        """Polylines and segments of the scene's map, recomputed only when the map object changes."""
        if self._map is None or self._map[0] is not scene.map:
            polylines = map_polylines(scene.map)
            self._map = (scene.map, polylines, map_segments(polylines, self.vocab.config))
        return self._map[1], self._map[2]

    def context(self, scene: Scene) -> RolloutContext:
        polylines, segments = self._segments(scene)
        log = log_from_scene(scene, polylines, min_history=self.vocab.config.shift)
        return build_context(log, self.vocab, segments, self.windows)

    def predict_samples(self, scene: Scene, anchors: np.ndarray, horizon: int, rng: np.random.Generator,
                        samples: int | None = None) -> list[Prediction]:
        """``samples`` (default ``self.samples``) futures per anchor, one ``Prediction`` (K, A, F+1) each."""
        samples = self.samples if samples is None else samples
        k = anchors.shape[0]
        shift = self.vocab.config.shift
        num_tokens = max(1, -(-horizon // shift))
        start = time.perf_counter()
        ctx = self.context(scene)
        context_ms = 1e3 * (time.perf_counter() - start)
        base = int(rng.integers(2**62))
        # One generator per (anchor, sample): rollout b = k * samples + s draws the same whatever the batch.
        seeds = [int(np.random.SeedSequence([base, i, s]).generate_state(1)[0]) for i in range(k)
                 for s in range(samples)]
        targets = None
        if self.conditioned:
            centres = anchor_centres(anchors, scene, num_tokens * shift)[:, shift::shift]  # (K, n, 3)
            targets = np.repeat(centres, samples, axis=0)
        result = rollout(self.model, self.vocab, ctx, num_tokens, seeds, self.top_k, targets, table=self.table)
        cv = ConstantVelocityPredictor().predict(scene, anchors, horizon)
        agents = scene.agents
        rows = ctx.agents - 1  # log column c > 0 is scene agent c - 1; column 0 is the ego
        keep = rows >= 0
        out = []
        for s in range(samples):
            poses = result.poses[s::samples][:, keep, : horizon + 1]  # (K, a, F+1, 3)
            xy, heading = np.array(cv.xy), np.array(cv.heading)
            vel, valid = np.array(cv.velocity), np.array(cv.valid)
            r = rows[keep]
            xy[:, r], heading[:, r] = poses[..., :2], poses[..., 2]
            v = np.gradient(poses[..., :2], DT, axis=2) if horizon > 0 else np.zeros_like(poses[..., :2])
            v[:, :, 0] = np.stack([agents.vx[r, -1], agents.vy[r, -1]], -1)
            xy[:, r, 0] = np.stack([agents.x[r, -1], agents.y[r, -1]], -1)
            heading[:, r, 0] = agents.heading[r, -1]
            vel[:, r] = v
            valid[:, r] = True
            out.append(Prediction(xy, heading, vel, valid))
        self.last_timings = {"context_ms": context_ms, "prefill_ms": result.prefill_ms,
                             "token_ms": result.token_ms, "total_ms": 1e3 * (time.perf_counter() - start),
                             "num_agents": len(ctx.agents)}
        return out

    def predict(self, scene: Scene, anchors: np.ndarray, horizon: int, rng: np.random.Generator) -> Prediction:
        return self.predict_samples(scene, anchors, horizon, rng, samples=1)[0]


def prediction_latency(predictor: SmartPredictor, scene: Scene, anchors: np.ndarray, horizon: int = 50,
                       repeat: int = 10, seed: int = 0) -> dict[str, float]:
    """Wall times [ms] of ``predict`` for ``anchors`` on ``scene``, medians over ``repeat`` calls after one
    warm-up, split as the call measured them (``SmartPredictor.last_timings``):

    * ``prediction_ms_per_token``: one token step of all rollouts together, the token loop's time over its
      tokens (top-k sampling, ego forcing, decoding to poses, the incremental model step; the last token has
      no model step after it);
    * ``step_ms``: the token steps that include the model step (the median one);
    * ``prefill_ms``: map encoding and history prefill, once per call; ``context_ms``: scene to tokens;
    * ``prediction_ms``: the whole call (the constant-velocity forecast of agents the model does not roll
      and the output assembly included)."""
    rng = np.random.default_rng(seed)
    predictor.predict(scene, anchors, horizon, rng)
    calls = []
    for _ in range(repeat):
        predictor.predict(scene, anchors, horizon, rng)
        calls.append(predictor.last_timings)
    tokens = [c["token_ms"] for c in calls]

    def med(values) -> float:
        return float(np.median(values))

    return {"prediction_ms": med([c["total_ms"] for c in calls]),
            "prediction_ms_per_token": med([np.mean(t) for t in tokens]),
            "step_ms": med([x for t in tokens for x in t[:-1]] or [0.0]),
            "prefill_ms": med([c["prefill_ms"] for c in calls]), "context_ms": med([c["context_ms"] for c in calls]),
            "num_tokens": len(tokens[0]), "num_anchors": int(anchors.shape[0]), "num_agents": calls[0]["num_agents"]}
