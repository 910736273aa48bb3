"""Autoregressive rollout of the SMART-style model: history prefill, then one incremental step per token.

Per rollout b (anchors x samples, all sharing one history and one encoded map) and token i = 1..n:

1. logits of step i-1 -> top-k sampling: among the ``top_k`` largest logits, token ~ softmax (temperature 1,
   SMART's ``beam_size`` 5), with its own ``torch.Generator`` per rollout (so a batch equals separate runs);
2. forced tokens: static agents take the zero-motion token; in conditioned mode (paper Eq. 4) the ego takes
   the token that moves its *reconstructed* pose closest to the anchor's pose at 0.5 i s (no drift);
3. decode the tokens to 10 Hz poses (REFERENCE §1.4), advance the poses;
4. (i < n) embed the tokens and run ``SmartModel.step`` against the cached keys/values of the previous
   steps and the map encoded once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from interact.core.types import AgentType
from interact.prediction.smart.data import TrafficLog
from interact.prediction.smart.dataset import WindowConfig
from interact.prediction.smart.kernels import sample_top_k as kernel_sample_top_k
from interact.prediction.smart.model import Batch, SmartModel
from interact.prediction.smart.tokenizer import MapSegments, MotionVocabulary, compose, tokenize_log, vocab_type


@dataclass(frozen=True, eq=False)
class RolloutContext:
    """The model input of one scene: ``batch`` (batch 1, A agents, S history token steps; coordinates shifted
    by ``origin`` (3,)), the agents' columns ``agents`` (A,) in the log, the ego's row ``ego`` (-1: not in),
    ``kinds`` (A,) vocabulary types, ``static`` (A,) agents that never move."""

    batch: Batch
    origin: np.ndarray
    agents: np.ndarray
    ego: int
    kinds: np.ndarray
    static: np.ndarray

    @property
    def current_pose(self) -> np.ndarray:
        """Poses (A, 3) at the current step, world frame."""
        return self.batch.pose[0, :, -1].double().numpy() + self.origin


def build_context(log: TrafficLog, vocab: MotionVocabulary, segments: MapSegments,
                  cfg: WindowConfig | None = None) -> RolloutContext:
    """The context of the last step of ``log``: the agents valid now within ``cfg.agent_radius`` of the ego
    (nearest ``cfg.max_agents``, ego first), their history tokenised so that the last token step is the current
    step, and the current poses reset to the logged ones (the futures start exactly where the agents are);
    the ``cfg.max_segments`` map segments nearest to the ego within ``cfg.map_radius``."""
    cfg = cfg or WindowConfig()
    shift = vocab.config.shift
    seq = tokenize_log(log, vocab, start=(log.num_steps - 1) % shift)
    now = seq.valid[-1]
    centre = seq.logged[-1, log.ego, :2] if log.ego >= 0 else np.zeros(2)
    dist = np.linalg.norm(seq.logged[-1, :, :2] - centre, axis=-1)
    cand = np.flatnonzero(now & (dist <= cfg.agent_radius))
    cand = cand[np.argsort(dist[cand], kind="stable")][: cfg.max_agents]
    pose = seq.pose[:, cand].transpose(1, 0, 2).copy()  # (A, S, 3)
    pose[:, -1] = seq.logged[-1, cand]
    origin = np.array([centre[0], centre[1], 0.0])
    pose[..., :2] -= origin[:2]
    seg_dist = np.linalg.norm(segments.pose[:, :2] - centre, axis=-1)
    near = np.flatnonzero(seg_dist <= cfg.map_radius)
    segs = segments.select(near[np.argsort(seg_dist[near], kind="stable")][: cfg.max_segments])
    kinds = vocab_type(log.types[cand])
    f32 = torch.float32
    map_valid = np.ones(max(segs.num, 1), bool)
    if segs.num == 0:  # no map in range: one invalid placeholder segment, as training batches pad
        segs, map_valid = MapSegments(np.zeros((1, 3)), np.zeros((1, 2, 2)), np.zeros(1, np.int64)), ~map_valid

    def t(a, dtype=None):
        return torch.as_tensor(np.asarray(a), dtype=dtype)[None]

    batch = Batch(t(pose, f32), t(seq.token[:, cand].T, torch.int64), t(seq.valid[:, cand].T, torch.bool),
                  t(kinds, torch.int64), t(log.types[cand], torch.int64),
                  t(np.stack([log.length[cand], log.width[cand]], -1), f32),
                  t(segs.pose - origin, f32), t(segs.points, f32), t(segs.kind, torch.int64), t(map_valid, torch.bool))
    ego = int(np.flatnonzero(cand == log.ego)[0]) if log.ego in cand else -1
    return RolloutContext(batch, origin, cand, ego, kinds, log.types[cand] == AgentType.STATIC)


@dataclass(frozen=True, eq=False)
class RolloutResult:
    """``tokens`` (B, A, n) chosen tokens, ``poses`` (B, A, n shift + 1, 3) 10 Hz world poses from the
    current step on, ``logits`` (n, B, A, N) of every decision (only with ``return_logits``); wall times
    [ms] of the prefill (map encoding and history) and of the n token steps (sampling, forcing, decoding and
    the incremental model step, all rollouts together)."""

    tokens: np.ndarray
    poses: np.ndarray
    logits: np.ndarray | None = None
    prefill_ms: float = 0.0
    token_ms: tuple[float, ...] = ()


def sample_top_k(logits: torch.Tensor, top_k: int, generators: list[torch.Generator]) -> np.ndarray:
    """Tokens (B, A): per row b, a draw from softmax over the ``top_k`` largest logits (B, A, N), by the
    Gumbel-max trick with uniforms from ``generators[b]`` (one compiled pass, ``kernels.sample_top_k``)."""
    u = torch.stack([torch.rand((logits.shape[1], top_k), generator=g, dtype=logits.dtype) for g in generators])
    tokens = np.empty(logits.shape[:2], dtype=np.int64)
    kernel_sample_top_k(logits.contiguous().numpy(), u.clamp(1e-12, 1.0 - 1e-7).numpy(), tokens)
    return tokens


@torch.inference_mode()
def rollout(model: SmartModel, vocab: MotionVocabulary, ctx: RolloutContext, num_tokens: int, seeds: list[int],
            top_k: int = 5, ego_targets: np.ndarray | None = None, return_logits: bool = False,
            table: torch.Tensor | None = None) -> RolloutResult:
    """Roll ``len(seeds)`` futures of ``num_tokens`` tokens. ``ego_targets`` (B, num_tokens, 3): world poses of
    the ego box centre at the token steps (conditioned mode); None lets the model sample the ego. ``table``: the
    model's ``token_table()`` if the caller keeps it (it depends on the weights only)."""
    b, shift = len(seeds), vocab.config.shift
    traj, _ = vocab.padded()
    kinds, a = ctx.kinds, len(ctx.kinds)
    generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
    table = model.token_table() if table is None else table
    start = time.perf_counter()
    feats, cache = model(ctx.batch, return_cache=True, table=table)
    kind_t = ctx.batch.kind.expand(b, -1)
    logits = model.logits(feats[:, :, -1], ctx.batch.kind).expand(b, -1, -1)
    valid = torch.ones(b, a, dtype=torch.bool)
    cache = cache.expand(b)
    pose = np.broadcast_to(ctx.current_pose, (b, a, 3)).copy()
    poses = np.zeros((b, a, num_tokens * shift + 1, 3))
    poses[:, :, 0] = pose
    tokens = np.zeros((b, a, num_tokens), dtype=np.int64)
    all_logits = []
    clock = [start, time.perf_counter()]
    for i in range(num_tokens):
        if return_logits:
            all_logits.append(logits.numpy().copy())
        tok = sample_top_k(logits, top_k, generators)
        tok[:, ctx.static] = 0
        if ego_targets is not None and ctx.ego >= 0:
            tok[:, ctx.ego], _ = vocab.match(np.full(b, kinds[ctx.ego]), pose[:, ctx.ego], ego_targets[:, i])
        local = traj[kinds[None, :], tok]  # (B, A, shift+1, 3)
        steps = compose(pose[:, :, None], local[:, :, 1:])
        poses[:, :, 1 + i * shift: 1 + (i + 1) * shift] = steps
        pose = steps[:, :, -1]
        tokens[:, :, i] = tok
        if i + 1 < num_tokens:
            shifted = torch.as_tensor(pose - ctx.origin, dtype=torch.float32)
            feats, cache = model.step(cache, shifted, torch.as_tensor(tok), valid, table)
            logits = model.logits(feats, kind_t)
        clock.append(time.perf_counter())
    ms = 1e3 * np.diff(clock)
    return RolloutResult(tokens, poses, np.stack(all_logits) if return_logits else None, float(ms[0]),
                         tuple(float(t) for t in ms[1:]))
