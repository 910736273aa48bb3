"""Motion and map tokenisation for the SMART-style predictor (REFERENCE_smart.md §1).

Motion tokens. A token is a 0.5 s motion (``shift`` = 5 steps at 10 Hz) given as six poses (x, y, theta) in
the frame of its start pose, frame 0 = (0, 0, 0). Token step ``i`` of a sequence sits at 10 Hz index
``t0 + shift * i``; the token *of* step i describes the motion (i-1 -> i). The vocabulary of every agent type
is built by k-disk clustering of the box corners of the segments' final poses (§1.2), the distance between a
segment and a token being the mean corner distance

    d(s, k) = 1/4 sum_c || R(theta_s) c + p_s - (R(theta_k) c + p_k) ||,   c in the nominal box's 4 corners.

Tokenising a trajectory is drift-corrected (§1.3): token i is the one whose box lands closest to the logged
box of step i when started from the *reconstructed* pose of step i-1 (the pose the chosen tokens lead to, not
the logged one), so errors never accumulate; an invalid step resets the reconstruction to the logged pose.
Matching uses the mean *squared* corner distance (closed form, ``MotionVocabulary.match``), clustering the mean
corner distance d above (the k-disk radius is a distance). Decoding (§1.4) composes a
token's poses with the current pose: ``world = R(theta) local_xy + p``, ``theta_world = theta + theta_local``.

Map segments. Polylines are resampled every 0.5 m and cut into 5 m pieces of three points (0, 2.5, 5 m,
§1.5); a segment's pose is its first point and the heading of its first 0.5 m; its features are the other
two points in that frame and the polyline kind. No map vocabulary: the model embeds the continuous points.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from interact.core.geometry import wrap_angle
from interact.core.types import AgentType
from interact.prediction.smart.data import MapPolylines, TrafficLog
from interact.prediction.smart.kernels import match_tokens

VOCAB_TYPES = ("vehicle", "pedestrian", "cyclist")
"""The vocabularies, indexed by ``vocab_type``: one per moving agent type (SMART veh / ped / cyc)."""


def vocab_type(agent_types: np.ndarray) -> np.ndarray:
    """Vocabulary index per ``AgentType`` code: static objects use the vehicle vocabulary (they only ever
    need its zero-motion token)."""
    agent_types = np.asarray(agent_types)
    return np.where(agent_types == AgentType.PEDESTRIAN, 1, np.where(agent_types == AgentType.CYCLIST, 2, 0))


@dataclass(frozen=True)
class TokenizerConfig:
    """Tokeniser settings. Tuples are per ``VOCAB_TYPES`` (vehicle, pedestrian, cyclist)."""

    shift: int = 5
    """10 Hz steps per token: 0.5 s (SMART)."""
    vocab_size: tuple[int, int, int] = (1024, 256, 256)
    """Maximum tokens per type. Our choice: SMART-tiny's paper value 1024 for vehicles (the repo uses 2048):
    SUMO motion is smoother than WOMD, the output layer stays small for the CPU budget and a few hundred
    scenarios fill 1024 clusters; pedestrians (slow, few in the data) and cyclists need far fewer."""
    tolerance: tuple[float, float, float] = (0.1, 0.05, 0.05)
    """k-disk radius: mean corner distance [m] (CAT-K: 0.05 for every type). Our choice 0.1 m for vehicles:
    on the SUMO logs 1024 disks of 0.05 m leave the fast / turning tail uncovered, 0.1 m covers every segment
    with ~980 tokens (300 logs: tokenisation error mean 5 cm, p99 13 cm, worst step 1.9 m)."""
    box_length: tuple[float, float, float] = (4.8, 1.0, 2.0)
    """Nominal box length per type [m] for the corner distance (SMART: veh 4.8, ped 1.0, cyc 2.0)."""
    box_width: tuple[float, float, float] = (2.0, 1.0, 1.0)
    """Nominal box width per type [m] (SMART: veh 2.0, ped 1.0, cyc 1.0)."""
    samples_per_token: int = 100
    """Clustering uses at most ``samples_per_token * vocab_size`` random segments per type (CAT-K: 100)."""
    heading_jump: float = 1.5
    """A heading change above this [rad] between consecutive valid steps is a flip and is replaced by the
    previous heading before matching (CAT-K 1.5 rad; SMART 1.0)."""
    map_spacing: float = 0.5
    """Resampling step of map polylines [m] (SMART)."""
    map_points_per_segment: int = 11
    """Resampled points per map segment: 10 intervals of ``map_spacing`` = 5 m (SMART's unfold(11, 10))."""

    def __post_init__(self):
        for name in ("vocab_size", "tolerance", "box_length", "box_width"):
            if len(getattr(self, name)) != len(VOCAB_TYPES):
                raise ValueError(f"TokenizerConfig.{name} needs one value per type {VOCAB_TYPES}")
        if self.shift < 1 or min(self.vocab_size) < 2:
            raise ValueError("TokenizerConfig needs shift >= 1 and at least 2 tokens per type")

    @property
    def max_vocab(self) -> int:
        return max(self.vocab_size)


def box_corners(pose: np.ndarray, length: float | np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) [m] of boxes at ``pose`` (..., 3): left-front, right-front, right-back, left-back."""
    length, width = np.asarray(length, float), np.asarray(width, float)
    local = np.stack(np.broadcast_arrays(0.5 * length[..., None] * np.array([1, 1, -1, -1]),
                                         0.5 * width[..., None] * np.array([1, -1, -1, 1])), axis=-1)
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    x = c * local[..., 0] - s * local[..., 1] + pose[..., 0:1]
    y = s * local[..., 0] + c * local[..., 1] + pose[..., 1:2]
    return np.stack([x, y], axis=-1)


def compose(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World poses (..., 3) of poses ``local`` (..., 3) given in the frame of ``pose`` (broadcast)."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([pose[..., 0] + c * local[..., 0] - s * local[..., 1],
                     pose[..., 1] + s * local[..., 0] + c * local[..., 1],
                     wrap_angle(pose[..., 2] + local[..., 2])], axis=-1)


def relative(pose: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Poses ``other`` (..., 3) expressed in the frame of ``pose`` (..., 3): the inverse of ``compose``."""
    dx, dy = other[..., 0] - pose[..., 0], other[..., 1] - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(other[..., 2] - pose[..., 2])], axis=-1)


@dataclass(frozen=True, eq=False)
class MotionVocabulary:
    """Per type ``trajectories[k]`` (N_k, shift+1, 3): token poses in the start frame, token 0 = no motion.
    ``borrowed[k]``: the type had no training segments and uses the vehicle tokens."""

    trajectories: tuple[np.ndarray, ...]
    config: TokenizerConfig
    borrowed: tuple[bool, ...] = (False, False, False)

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(t) for t in self.trajectories)

    def final_corners(self, kind: int) -> np.ndarray:
        """Corners (N_k, 4, 2) of every token's final pose, nominal box of type ``kind``, start frame."""
        cfg = self.config
        return box_corners(self.trajectories[kind][:, -1], cfg.box_length[kind], cfg.box_width[kind])

    def padded(self) -> tuple[np.ndarray, np.ndarray]:
        """All vocabularies in one array (3, N_max, shift+1, 3) (rows past a type's size repeat its token 0)
        and the sizes (3,): the model's token table."""
        n_max = self.config.max_vocab
        out = np.zeros((len(VOCAB_TYPES), n_max, self.config.shift + 1, 3))
        for k, traj in enumerate(self.trajectories):
            out[k, : len(traj)] = traj
        return out, np.array(self.sizes)

    def match(self, kinds: np.ndarray, pose: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The token of each agent that moves its box from ``pose`` (A, 3) closest to ``target`` (A, 3); ``kinds``
        (A,) vocabulary indices. Returns token ids (A,) and the reached poses (A, 3). Closeness is the mean
        squared corner distance of the nominal boxes, in closed form (the corners are centred, so cross terms
        vanish): ``|dp|^2 + (1 - cos dtheta) (l^2 + w^2) / 2`` -- no corner arrays, fast enough to tokenise
        thousands of logs and to condition every rollout step."""
        ids, reached = np.empty(len(kinds), dtype=np.int64), np.empty((len(kinds), 3))
        finals, sizes, spread = self._match_tables
        match_tokens(np.asarray(kinds, dtype=np.int64), np.ascontiguousarray(pose, dtype=float),
                     np.ascontiguousarray(target, dtype=float), finals, sizes, spread, ids, reached)
        return ids, reached

    @cached_property
    def _match_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Final token poses (3, N_max, 3), sizes (3,) and corner spreads (l^2 + w^2) / 2 (3,) for ``match``."""
        traj, sizes = self.padded()
        cfg = self.config
        spread = np.array([0.5 * (cfg.box_length[k] ** 2 + cfg.box_width[k] ** 2) for k in range(len(sizes))])
        return np.ascontiguousarray(traj[:, :, -1]), sizes.astype(np.int64), spread

    def decode(self, kinds: np.ndarray, pose: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """10 Hz poses (A, shift, 3) of tokens ``ids`` (A,) started at ``pose`` (A, 3): frames 1..shift."""
        local = np.stack([self.trajectories[k][i, 1:] for k, i in zip(kinds, ids, strict=True)])
        return compose(pose[:, None], local)


def clean_headings(heading: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """Headings (T, A) with flips removed: where two consecutive valid steps differ by more than ``jump``
    [rad], the later one copies the earlier (cleaned) one, so a 180-degree flip never becomes a token."""
    out = np.array(heading, dtype=float)
    for t in range(1, len(out)):
        flip = valid[t] & valid[t - 1] & (np.abs(wrap_angle(out[t] - out[t - 1])) > jump)
        out[t] = np.where(flip, out[t - 1], out[t])
    return out


def log_poses(log: TrafficLog, jump: float) -> np.ndarray:
    """Poses (T, A, 3) of a log with cleaned headings."""
    return np.stack([log.x, log.y, clean_headings(log.heading, log.valid, jump)], axis=-1).astype(float)


def motion_segments(logs: list[TrafficLog], cfg: TokenizerConfig) -> list[np.ndarray]:
    """All valid (shift+1)-step windows (stride 1) of all agents, per vocabulary type, each in the frame of
    its first pose: a list of three (n_k, shift+1, 3) arrays."""
    out: list[list[np.ndarray]] = [[] for _ in VOCAB_TYPES]
    w = cfg.shift + 1
    for log in logs:
        poses = log_poses(log, cfg.heading_jump)
        kinds = vocab_type(log.types)
        moving = log.types != AgentType.STATIC
        for t in range(log.num_steps - cfg.shift):
            ok = log.valid[t : t + w].all(0) & moving
            if not ok.any():
                continue
            seg = relative(poses[t, ok][:, None], poses[t : t + w, ok].transpose(1, 0, 2))  # (a, w, 3)
            for k in range(len(VOCAB_TYPES)):
                out[k].append(seg[kinds[ok] == k])
    return [np.concatenate(parts) if parts else np.zeros((0, w, 3)) for parts in out]


def _k_disk(segments: np.ndarray, size: int, tol: float, length: float, width: float,
            rng: np.random.Generator) -> np.ndarray:
    """k-disk clustering (§1.2): token 0 is exact zero motion and absorbs the segments within ``tol`` of it;
    then repeatedly a random remaining segment seeds a disk of radius ``tol`` (mean corner distance of the
    final boxes) whose members' mean trajectory (circular mean for headings) becomes the next token and
    leave the pool, until ``size`` tokens or no segment is left."""
    corners = box_corners(segments[:, -1], length, width)  # (n, 4, 2)
    zero = box_corners(np.zeros(3), length, width)
    tokens = [np.zeros(segments.shape[1:])]
    remaining = np.flatnonzero(np.linalg.norm(corners - zero, axis=-1).mean(-1) > tol)
    while len(tokens) < size and len(remaining):
        seed_corners = corners[remaining[rng.integers(len(remaining))]]
        near = np.linalg.norm(corners[remaining] - seed_corners, axis=-1).mean(-1) <= tol
        seg = segments[remaining[near]]
        remaining = remaining[~near]
        mean = seg.mean(0)
        mean[:, 2] = np.arctan2(np.sin(seg[:, :, 2]).mean(0), np.cos(seg[:, :, 2]).mean(0))
        tokens.append(mean)
    return np.stack(tokens)


def build_vocabulary(logs: list[TrafficLog], cfg: TokenizerConfig = TokenizerConfig(), seed: int = 0
                     ) -> MotionVocabulary:
    """The motion vocabulary of ``logs`` (k-disk per type, deterministic for ``seed``). A type without any
    training segment borrows the vehicle tokens."""
    rng = np.random.default_rng(seed)
    segments = motion_segments(logs, cfg)
    trajs: list[np.ndarray] = []
    borrowed = []
    for k, seg in enumerate(segments):
        cap = cfg.samples_per_token * cfg.vocab_size[k]
        if len(seg) > cap:
            seg = seg[rng.choice(len(seg), cap, replace=False)]
        if len(seg) == 0 and k > 0:
            trajs.append(trajs[0][: cfg.vocab_size[k]])
            borrowed.append(True)
            continue
        trajs.append(_k_disk(seg, cfg.vocab_size[k], cfg.tolerance[k], cfg.box_length[k], cfg.box_width[k], rng))
        borrowed.append(False)
    return MotionVocabulary(tuple(t.astype(np.float32).astype(float) for t in trajs), cfg, tuple(borrowed))


@dataclass(frozen=True, eq=False)
class TokenSequence:
    """A log at token resolution: ``pose`` (S, A, 3) reconstructed poses (x, y, theta) [m, rad] at the token
    steps, ``token`` (S, A) int64 id of the motion ending at each step (-1: none: first step or a reset),
    ``valid`` (S, A) the agent exists at the step, ``logged`` (S, A, 3) the (heading-cleaned) logged poses,
    ``steps`` (S,) the 10 Hz indices of the token steps."""

    pose: np.ndarray
    token: np.ndarray
    valid: np.ndarray
    logged: np.ndarray
    steps: np.ndarray


def tokenize_log(log: TrafficLog, vocab: MotionVocabulary, start: int = 0) -> TokenSequence:
    """Drift-corrected tokenisation (§1.3) of every agent from 10 Hz step ``start`` on: token i is matched from
    the reconstructed pose of step i-1 to the logged pose of step i when the agent is valid at both, the
    reconstruction follows the chosen token; elsewhere the reconstruction restarts at the logged pose."""
    shift = vocab.config.shift
    steps = np.arange(start, log.num_steps, shift)
    logged = log_poses(log, vocab.config.heading_jump)[steps]
    valid = np.asarray(log.valid[steps], dtype=bool)
    kinds = vocab_type(log.types)
    token = np.full(valid.shape, -1, dtype=np.int64)
    pose = np.where(valid[..., None], logged, 0.0)
    for i in range(1, len(steps)):
        both = np.flatnonzero(valid[i - 1] & valid[i])
        if len(both):
            token[i, both], pose[i, both] = vocab.match(kinds[both], pose[i - 1, both], logged[i, both])
    return TokenSequence(pose, token, valid, logged, steps)


@dataclass(frozen=True, eq=False)
class MapSegments:
    """Map pieces of ~5 m: ``pose`` (M, 3) start point and initial heading in the world frame, ``points``
    (M, 2, 2) the middle and end point in the segment's own frame [m], ``kind`` (M,) ``PolylineKind`` codes."""

    pose: np.ndarray
    points: np.ndarray
    kind: np.ndarray

    @property
    def num(self) -> int:
        return len(self.kind)

    def select(self, index: np.ndarray) -> MapSegments:
        return MapSegments(self.pose[index], self.points[index], self.kind[index])


def map_segments(polylines: MapPolylines, cfg: TokenizerConfig = TokenizerConfig()) -> MapSegments:
    """Resample every polyline at ``map_spacing`` along its arc length (plus its end point) and cut it into
    windows of ``map_points_per_segment`` points with stride one less (SMART ``unfold(11, 10)``), keeping the
    first, middle and last point; a remainder of >= 3 resampled points becomes one shorter segment."""
    n = cfg.map_points_per_segment - 1
    poses, points, kinds = [], [], []
    for index in range(polylines.num):
        line = np.asarray(polylines.polyline(index), dtype=float)
        step = np.linalg.norm(np.diff(line, axis=0), axis=1) if len(line) > 1 else np.zeros(0)
        keep = np.concatenate([[True], step > 1e-6]) if len(line) else np.zeros(0, bool)
        line, step = line[keep], step[step > 1e-6]
        if len(line) < 2:
            continue
        s = np.concatenate([[0.0], np.cumsum(step)])
        stations = np.arange(0.0, s[-1], cfg.map_spacing)
        stations = np.append(stations, s[-1]) if s[-1] - stations[-1] > 1e-6 else stations
        if len(stations) < 3:
            continue
        starts = np.arange(0, len(stations) - n, n)
        pieces = [stations[[a, a + n // 2, a + n]] for a in starts]
        rest = starts[-1] + n if len(starts) else 0
        if len(stations) - rest >= 3:
            pieces.append(np.linspace(stations[rest], stations[-1], 3))
        for st in pieces:
            xy = np.stack([np.interp(st, s, line[:, 0]), np.interp(st, s, line[:, 1])], axis=-1)
            ahead = np.stack([np.interp(st[0] + cfg.map_spacing, s, line[:, 0]),
                              np.interp(st[0] + cfg.map_spacing, s, line[:, 1])])
            heading = np.arctan2(*(ahead - xy[0])[::-1])
            pose = np.array([xy[0, 0], xy[0, 1], heading])
            poses.append(pose)
            points.append(relative(pose, np.concatenate([xy[1:], np.zeros((2, 1))], axis=1))[:, :2])
            kinds.append(polylines.kinds[index])
    if not poses:
        return MapSegments(np.zeros((0, 3)), np.zeros((0, 2, 2)), np.zeros(0, np.int64))
    return MapSegments(np.stack(poses), np.stack(points), np.asarray(kinds, dtype=np.int64))
