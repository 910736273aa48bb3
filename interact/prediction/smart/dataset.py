"""Training windows: TrafficLogs tokenised once, cut into fixed-length token windows, batched with padding.

A window is ``history + 1 + future`` token steps of one log at one 10 Hz phase (every log is tokenised from
each start offset in ``phases``, so token boundaries fall on every 10 Hz step: 5x the data). Agents are those
valid at the window's current step (index ``history``) within ``agent_radius`` of the ego, nearest first,
ego included, at most ``max_agents``; the map is the ``max_segments`` segments nearest to the ego within
``map_radius``. Coordinates are shifted so that the ego's current position is the origin (only to keep
float32 precise: the model sees relative features only). Teacher forcing: the target of step t is the
drift-corrected token of step t+1 (matched from the reconstructed pose of step t to the logged pose of t+1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from interact.prediction.smart.data import TrafficLog
from interact.prediction.smart.model import Batch
from interact.prediction.smart.tokenizer import MapSegments, MotionVocabulary, map_segments, tokenize_log, vocab_type


@dataclass(frozen=True)
class WindowConfig:
    """How logs become training windows."""

    history: int = 4
    """Token steps before the current one: 2 s, what a planning scene holds (nuPlan's 2 s buffer)."""
    future: int = 12
    """Token steps after the current one: 6 s, more than the 10 predicted tokens. Our choice: logs are
    15-20 s, a 8.5 s window leaves room for 2-3 windows per phase."""
    stride: int = 8
    """Token steps between consecutive windows of one phase (overlapping windows: more contexts)."""
    phases: tuple[int, ...] = (0, 1, 2, 3, 4)
    """10 Hz start offsets of the tokenisation. All five: every step is a token boundary once."""
    agent_radius: float = 80.0
    """Agents farther than this from the ego at the current step are left out [m] (SMART: 100 m)."""
    max_agents: int = 48
    """Cap on agents per window, the nearest kept (SMART trains on <= 32 per scene; ours are 20-60)."""
    map_radius: float = 120.0
    """Map segments within this distance of the ego at the current step [m]: 6 s at 20 m/s."""
    max_segments: int = 384
    """Cap on map segments per window, nearest first."""

    @property
    def length(self) -> int:
        return self.history + 1 + self.future


@dataclass(frozen=True, eq=False)
class Window:
    """One training sample (numpy, padded later): agents (A, L) / (A, L, 3) shifted by ``origin`` (3,) (the ego's
    current position), the indices of its map segments in map ``map_id``."""

    pose: np.ndarray
    token: np.ndarray
    valid: np.ndarray
    target: np.ndarray
    kind: np.ndarray
    agent_type: np.ndarray
    size: np.ndarray
    segments: np.ndarray
    map_id: int
    origin: np.ndarray


def _window(seq, log: TrafficLog, segs: MapSegments, map_id: int, start: int, cfg: WindowConfig) -> Window | None:
    now = start + cfg.history
    sl = slice(start, start + cfg.length)
    ego = log.ego
    if not seq.valid[now, ego]:
        return None
    origin = seq.pose[now, ego, :2]
    dist = np.linalg.norm(seq.pose[now, :, :2] - origin, axis=-1)
    cand = np.flatnonzero(seq.valid[now] & (dist <= cfg.agent_radius))
    cand = cand[np.argsort(dist[cand], kind="stable")][: cfg.max_agents]  # the ego (distance 0) comes first
    token = seq.token[sl, cand].T
    valid = seq.valid[sl, cand].T
    target = np.full_like(token, -1)
    target[:, :-1] = np.where(valid[:, :-1] & (token[:, 1:] >= 0), token[:, 1:], -1)
    pose = seq.pose[sl, cand].transpose(1, 0, 2).copy()
    pose[..., :2] -= origin
    seg_dist = np.linalg.norm(segs.pose[:, :2] - origin, axis=-1)
    near = np.flatnonzero(seg_dist <= cfg.map_radius)
    near = near[np.argsort(seg_dist[near], kind="stable")][: cfg.max_segments]
    return Window(pose.astype(np.float32), token.astype(np.int64), valid, target.astype(np.int64),
                  vocab_type(log.types[cand]).astype(np.int64), log.types[cand].astype(np.int64),
                  np.stack([log.length[cand], log.width[cand]], -1).astype(np.float32), near, map_id,
                  np.array([origin[0], origin[1], 0.0]))


class WindowDataset:
    """All windows of ``logs`` under ``vocab``; maps are segmented once per distinct polyline set."""

    def __init__(self, logs: list[TrafficLog], vocab: MotionVocabulary, cfg: WindowConfig = WindowConfig(),
                 progress: bool = False):
        self.cfg = cfg
        self.maps: list[tuple[MapSegments, np.ndarray]] = []
        self.windows: list[Window] = []
        keys: dict[bytes, int] = {}
        logs_iter = logs
        if progress:
            from tqdm import tqdm

            logs_iter = tqdm(logs, desc="tokenise", unit="log")
        for log in logs_iter:
            key = log.polylines.points.tobytes() + log.polylines.offsets.tobytes()
            if key not in keys:
                keys[key] = len(self.maps)
                segs = map_segments(log.polylines, vocab.config)
                self.maps.append((segs, segs.pose[:, :2].copy()))
            map_id = keys[key]
            segs = self.maps[map_id][0]
            for phase in cfg.phases:
                seq = tokenize_log(log, vocab, phase)
                for start in range(0, len(seq.steps) - cfg.length + 1, cfg.stride):
                    win = _window(seq, log, segs, map_id, start, cfg)
                    if win is not None and (win.target >= 0).any():
                        self.windows.append(win)

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, indices: np.ndarray) -> tuple[Batch, torch.Tensor]:
        """Padded model inputs and targets (B, A, L) (-1: no loss) of windows ``indices``."""
        wins = [self.windows[i] for i in indices]
        b, a, m = len(wins), max(len(w.kind) for w in wins), max(max(len(w.segments) for w in wins), 1)
        length = self.cfg.length
        pose = np.zeros((b, a, length, 3), np.float32)
        token = np.full((b, a, length), -1, np.int64)
        target = np.full((b, a, length), -1, np.int64)
        valid = np.zeros((b, a, length), bool)
        kind, agent_type = np.zeros((b, a), np.int64), np.zeros((b, a), np.int64)
        size = np.ones((b, a, 2), np.float32)
        map_pose = np.zeros((b, m, 3), np.float32)
        map_points = np.zeros((b, m, 2, 2), np.float32)
        map_kind, map_valid = np.zeros((b, m), np.int64), np.zeros((b, m), bool)
        for i, w in enumerate(wins):
            n = len(w.kind)
            pose[i, :n], token[i, :n], target[i, :n], valid[i, :n] = w.pose, w.token, w.target, w.valid
            kind[i, :n], agent_type[i, :n], size[i, :n] = w.kind, w.agent_type, w.size
            segs = self.maps[w.map_id][0].select(w.segments)
            k = segs.num
            map_pose[i, :k] = segs.pose - w.origin  # the agents were shifted by the same origin
            map_points[i, :k], map_kind[i, :k], map_valid[i, :k] = segs.points, segs.kind, True
        t = torch.from_numpy
        return Batch(t(pose), t(token), t(valid), t(kind), t(agent_type), t(size), t(map_pose), t(map_points),
                     t(map_kind), t(map_valid)), t(target)
