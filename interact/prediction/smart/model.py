"""The SMART-style next-token traffic model, in one file (REFERENCE_smart.md §2).

Shapes: B scenes (or anchors x samples), A agents, T token steps, M map segments, h = ``hidden``, N the largest
vocabulary, W = ``time_span``. Inputs per agent and token step: the reconstructed pose (x, y, theta) [m, rad]
(world frame: it only enters through relative features), the token id of the motion that ended there (-1:
unknown), validity; per agent its vocabulary type, ``AgentType`` and box size. The map is segments with a
pose and two local points (``tokenizer.map_segments``).

Network (pre-LayerNorm transformer blocks with dense, padded, masked attention over the k nearest sources):

* agent input  x = MLP(final box corners of the token) + Fourier(|motion|, angle(motion) - heading)
  + type embedding + Linear(length, width): a function of the token only, so the whole table is embedded once;
* map encoder: ``map_layers`` self-attention blocks over the ``map_neighbours`` nearest segments within
  ``map_radius``;
* ``agent_layers`` x [temporal attention over the agent's own last W steps (causal: w = 0..W-1 steps back),
  map -> agent attention (``map_agent_neighbours`` nearest segments within ``map_agent_radius``),
  agent <-> agent attention at the same step (``agent_neighbours`` nearest within ``agent_radius``),
  then one feed-forward block];
* next-token head MLP -> N logits, entries past the agent type's vocabulary masked.

Every relation between a destination (agent or segment) at pose (p_d, theta_d) and a source at (p_s, theta_s)
enters as an embedding r (Fourier features + one MLP with a per-kind offset, ``Relation``) of ``[|p_s - p_d| /
10 m, cos, sin of the bearing of R(-theta_d)(p_s - p_d), cos, sin of theta_s - theta_d, steps back (temporal
sources, else 0)]``, added to the keys and values: k = W_k x_s + W_kr r, v = W_v x_s + W_vr r. All features
are relative to the destination's frame, so the logits are invariant to a global rotation and translation of
the scene; no absolute coordinate enters the network.

``forward`` runs a whole sequence (training, history prefill); ``step`` runs one new token step against a
``Cache`` of the previous W steps' keys and values per layer (plus the map's, encoded once), which gives the
same features as ``forward`` on the full sequence. Without autograd on the CPU (rollouts) the attention and
the neighbour search run as compiled kernels (``kernels.py``), with the same arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from interact.prediction.smart.kernels import attention, knn
from interact.prediction.smart.tokenizer import VOCAB_TYPES, TokenizerConfig, box_corners

NEG = -1e9
"""Logit of masked entries: finite, so that an all-masked attention row stays finite (and is zeroed)."""


@dataclass(frozen=True)
class ModelConfig:
    """Model sizes. SMART-tiny (7 M) has hidden 128, 6 agent / 3 map layers; CAT-K's SMART-nano (1.2 M)
    hidden 64, 4 heads, 4 agent / 2 map layers. Ours is smaller (0.25 M parameters with a 1024-token vehicle
    vocabulary, most of them in the output head), sized by measurement for the rollout budget of 5 ms per
    token step for 5 anchors x 40 agents on this 2-core CPU, where a step is ~30 small linear layers, six
    attention passes and one relation embedding over ~200 rows: there the cost is mostly per operation, so
    layers and operations were cut before width (2 agent layers of 3 attentions and one feed-forward each,
    one relation MLP for all relation kinds, compiled attention and neighbour kernels), then the width."""

    hidden: int = 48
    """Feature width h. Our choice: 48 (SMART-nano 64) measured 10% faster per step than 64."""
    heads: int = 3
    """Attention heads, 16 features each (SMART-nano: 4 of 16)."""
    map_layers: int = 2
    """Map self-attention blocks (SMART-nano 2)."""
    agent_layers: int = 2
    """Agent layers, each temporal, map->agent and agent<->agent attention, then one feed-forward block. Our
    choices: 2 layers (SMART-nano 4), and one feed-forward per layer where SMART has one per attention: each
    block is a fixed cost in every rollout step."""
    fourier_bands: int = 4
    """Learnable frequencies per relative feature. Our choice: 4 instead of SMART's 64; the relation features
    are distances, cosines and sines (smooth, bounded), and the embedding is the largest per-pair cost."""
    rel_dim: int = 16
    """R: width of the relation embeddings. Our choice: every attention layer touches it once per pair and
    head (SMART projects a 128-wide embedding per pair and layer, affordable on a GPU only)."""
    rel_hidden: int = 32
    """Hidden width of the relation MLP (SMART: the model width)."""
    dropout: float = 0.1
    """Dropout on attention and feed-forward outputs (SMART 0.1)."""
    time_span: int = 4
    """W: token steps of the temporal window incl. the current one, 2 s (SMART-nano time_span 20 at 10 Hz)."""
    map_radius: float = 10.0
    """Segment <-> segment radius [m] (SMART pl2pl 10 m)."""
    map_neighbours: int = 16
    """Nearest segments per segment. Our choice (SMART caps at 100): dense padded attention on a CPU."""
    map_agent_radius: float = 30.0
    """Map -> agent radius [m] (SMART pl2a 30 m)."""
    map_agent_neighbours: int = 8
    """Nearest segments per agent. Our choice: the own lane and its neighbours around the agent; more cost
    latency in every layer and step."""
    agent_radius: float = 50.0
    """Agent <-> agent radius [m]. Our choice between SMART's 60 m and nano's 20 m: 5 s of closing speed."""
    agent_neighbours: int = 6
    """Nearest agents per agent incl. itself. Our choice (SMART: 300): leader, follower and the closest
    neighbours in the adjacent lanes; the pair count drives the per-step latency."""

    def __post_init__(self):
        if self.hidden % self.heads:
            raise ValueError(f"ModelConfig.hidden {self.hidden} must be a multiple of heads {self.heads}")


class Batch(NamedTuple):
    """Model inputs. Agents: ``pose`` (B, A, T, 3) float, ``token`` (B, A, T) long (-1 unknown), ``valid``
    (B, A, T) bool, ``kind`` (B, A) vocabulary type, ``agent_type`` (B, A) ``AgentType``, ``size`` (B, A, 2)
    length, width [m]. Map: ``map_pose`` (B, M, 3), ``map_points`` (B, M, 2, 2), ``map_kind`` (B, M),
    ``map_valid`` (B, M) bool. The map's batch may be 1 (shared by all B)."""

    pose: torch.Tensor
    token: torch.Tensor
    valid: torch.Tensor
    kind: torch.Tensor
    agent_type: torch.Tensor
    size: torch.Tensor
    map_pose: torch.Tensor
    map_points: torch.Tensor
    map_kind: torch.Tensor
    map_valid: torch.Tensor


class Cache(NamedTuple):
    """State of an incremental rollout: the last W steps (index 0 = latest) of the poses ``pose`` (B, A, W, 3)
    and ``valid`` (B, A, W) and, per agent layer, the temporal keys/values ``kv`` (B, A, W, 2h); the encoded
    map ``map_pose`` (Bm, M, 3), ``map_valid`` (Bm, M) and per agent layer its map->agent keys/values
    ``map_kv`` (Bm, M, 2h) (Bm = 1 when shared); the agents' vocabulary types ``kind`` (B, A) and their
    per-agent input embedding ``agent_emb`` (B, A, h) (``SmartModel.agent_embedding``, computed once)."""

    pose: torch.Tensor
    valid: torch.Tensor
    kv: tuple[torch.Tensor, ...]
    map_pose: torch.Tensor
    map_valid: torch.Tensor
    map_kv: tuple[torch.Tensor, ...]
    kind: torch.Tensor
    agent_emb: torch.Tensor

    def expand(self, batch: int) -> Cache:
        """The cache of a batch-1 prefill repeated for ``batch`` rollouts (views; the map stays batch 1)."""
        def ex(t):
            return t.expand(batch, *t.shape[1:])

        return self._replace(pose=ex(self.pose), valid=ex(self.valid), kv=tuple(map(ex, self.kv)),
                             kind=ex(self.kind), agent_emb=ex(self.agent_emb))


def wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def relation(dst: torch.Tensor, src: torch.Tensor, back: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Relative features (..., 6) of poses ``src`` seen from poses ``dst`` (broadcast): distance / 10 m, cosine
    and sine of the bearing in the destination frame, cosine and sine of the heading difference, and ``back``
    (steps back of a temporal source, 0 otherwise; broadcast). Cosines and sines instead of SMART's raw angles:
    no jump at +-pi (a car right behind, an oncoming one), and a source at the destination itself gets bearing
    (0, 0) whatever the signs of the zeros."""
    dx, dy = src[..., 0] - dst[..., 0], src[..., 1] - dst[..., 1]
    c, s = torch.cos(dst[..., 2]), torch.sin(dst[..., 2])
    lx, ly = c * dx + s * dy, c * dy - s * dx
    dist = torch.hypot(lx, ly)
    inv = 1.0 / dist.clamp_min(1e-6)
    dh = src[..., 2] - dst[..., 2]
    back = torch.as_tensor(back, dtype=dist.dtype, device=dist.device).expand_as(dist)
    return torch.stack([dist / 10.0, lx * inv, ly * inv, torch.cos(dh), torch.sin(dh), back], -1)


def nearest(dst: torch.Tensor, src: torch.Tensor, src_valid: torch.Tensor, k: int, radius: float
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (B, N, k') of the k' = min(k, S) nearest valid sources ``src`` (Bs, S, 2) of each destination
    ``dst`` (B, N, 2), nearest first (ties: lower index first), and the mask (B, N, k') of those within
    ``radius`` [m]. Slots beyond the valid sources hold some invalid source, masked. On the CPU one compiled
    pass (``kernels.knn``); elsewhere distance matrix and ``topk``."""
    k = min(k, src.shape[1])
    if dst.device.type == "cpu":
        b, n = dst.shape[:2]
        idx, within = torch.empty(b, n, k, dtype=torch.int64), torch.empty(b, n, k, dtype=torch.bool)
        knn(dst.contiguous().numpy(), src.contiguous().numpy(), src_valid.contiguous().numpy(), radius,
            idx.numpy(), within.numpy())
        return idx, within
    dist = torch.cdist(dst, src)
    dist = dist.masked_fill(~src_valid[:, None, :], math.inf)
    d, idx = torch.topk(dist, k, dim=-1, largest=False, sorted=True)
    return idx, d <= radius


def flat_rows(src: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows (Bs S, C) of ``src`` (Bs, S, C) and ``idx`` (B, N, k) (per-batch indices) as indices into
    them; Bs = B or 1."""
    b, s = idx.shape[0], src.shape[1]
    if src.shape[0] == 1:
        return src[0], idx
    return src.reshape(b * s, -1), idx + torch.arange(b, device=idx.device)[:, None, None] * s


def gather(src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``src`` (Bs, S, C) rows picked by ``idx`` (B, N, k) -> (B, N, k, C); Bs = B or 1. One ``index_select``
    on the flattened rows (much faster on a CPU than batched advanced indexing)."""
    rows, flat = flat_rows(src, idx)
    return torch.index_select(rows, 0, flat.reshape(-1)).reshape(*idx.shape, src.shape[-1])


class Fourier(nn.Module):
    """Fourier features of continuous inputs (..., D) -> (..., D (2F + 1)): per input learnable frequencies
    f (F,), [cos(2 pi f x), sin(2 pi f x), x] (SMART's FourierEmbedding before its MLP)."""

    def __init__(self, dims: int, bands: int):
        super().__init__()
        self.freqs = nn.Parameter(torch.randn(dims, bands))
        self.dim = dims * (2 * bands + 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = x[..., None] * (2 * math.pi * self.freqs)  # the scale on the (D, F) frequencies, not on every pair
        return torch.cat([a.cos(), a.sin(), x[..., None]], -1).flatten(-2)


REL_TEMPORAL, REL_MAP_AGENT, REL_SOCIAL, REL_MAP = range(4)
"""Relation kinds: an agent's own earlier step, a map segment seen from an agent, another agent at the same
step, a map segment seen from a map segment."""


class Relation(nn.Module):
    """Embedding (..., R) of relation features (..., 6) of a relation kind (``REL_*``, broadcast): Fourier
    features, Linear, + kind embedding, ReLU, Linear (SMART's Fourier MLP, one per relation kind there). Ours is
    one MLP for all kinds with a learned per-kind offset after the first layer: a rollout step embeds its
    temporal, map and agent relations in one call. Computed once per pair and shared by every layer; R is small
    because each layer's attention touches it once per pair and head."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fourier = Fourier(6, cfg.fourier_bands)
        self.first = nn.Linear(self.fourier.dim, cfg.rel_hidden)
        self.kind = nn.Embedding(4, cfg.rel_hidden)
        self.second = nn.Linear(cfg.rel_hidden, cfg.rel_dim)

    def forward(self, x: torch.Tensor, kind: torch.Tensor | int) -> torch.Tensor:
        kind = torch.as_tensor(kind, device=x.device)
        return self.second(torch.relu(self.first(self.fourier(x)) + self.kind(kind)))


class Block(nn.Module):
    """Pre-LN multi-head attention of destinations x (..., h) over S sources each, then (``feed_forward``) a
    pre-LN feed-forward block, both residual. Source keys/values k_s = W_k x_s, v_s = W_v x_s come from
    ``project`` (cacheable: they depend on the source only); the relation features r_s (..., S, R) of the
    source seen from the destination enter keys and values through per-head linear maps, k_s + W_kr r_s and
    v_s + W_vr r_s (SMART), evaluated without forming them per pair:

        score_s = (q . k_s + (W_kr^T q) . r_s) / sqrt(d),     y = sum_s p_s v_s + W_vr (sum_s p_s r_s),

    so a pair costs O(h + heads R) instead of the O(h R) of a per-pair projection."""

    def __init__(self, cfg: ModelConfig, feed_forward: bool = True):
        super().__init__()
        h, rel_dim = cfg.hidden, cfg.rel_dim
        self.heads, self.head_dim, self.rel_dim = cfg.heads, h // cfg.heads, rel_dim
        self.ln_q, self.ln_src = nn.LayerNorm(h), nn.LayerNorm(h)
        self.q = nn.Linear(h, h + cfg.heads * rel_dim)  # [q, W_kr^T q] in one product
        self.kv = nn.Linear(h, 2 * h)
        self.rel_v = nn.Linear(cfg.heads * rel_dim, h, bias=False)
        self.out = nn.Linear(h, h)
        self.ff = (nn.Sequential(nn.LayerNorm(h), nn.Linear(h, 4 * h), nn.ReLU(), nn.Linear(4 * h, h))
                   if feed_forward else None)
        self.drop = nn.Dropout(cfg.dropout)

    def project(self, src: torch.Tensor) -> torch.Tensor:
        """Keys and values (..., 2h) of source features (..., h)."""
        return self.kv(self.ln_src(src))

    def forward(self, x: torch.Tensor, src: torch.Tensor, idx: torch.Tensor | None, rel: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        """x (..., h); sources from ``project``, either per destination, ``src`` (..., S, 2h) with ``idx``
        None, or as rows ``src`` (M, 2h) picked by ``idx`` (..., S) int64; rel (..., S, R); mask (..., S).
        Softmax over the unmasked sources; a destination without any source gets a zero attention output.
        With autograd on (training) or off the CPU: torch ops; otherwise one compiled pass for gather, scores,
        softmax and weighted sums (``kernels.attention``, the same arithmetic)."""
        hd, d, r_dim = self.heads, self.head_dim, self.rel_dim
        h = hd * d
        q = self.q(self.ln_q(x)).reshape(-1, h + hd * r_dim)
        n, scale = q.shape[0], 1.0 / math.sqrt(d)
        num_src = mask.shape[-1]
        if torch.is_grad_enabled() or x.device.type != "cpu":
            kv = src if idx is None else torch.index_select(src, 0, idx.reshape(-1))
            kv = kv.reshape(n, num_src, 2, hd, d)
            r = rel.reshape(n, num_src, r_dim)
            # The relation terms as batched products over the S sources, (n, S, R) @ (n, R, heads), with the
            # scale folded into the same call: about a third of the time of broadcast products and sums.
            score = torch.baddbmm((q[:, None, :h].reshape(n, 1, hd, d) * kv[:, :, 0]).sum(-1), r,
                                  q[:, h:].reshape(n, hd, r_dim).transpose(1, 2), beta=scale, alpha=scale)
            off = ~mask.reshape(n, -1, 1)
            att = torch.softmax(score.masked_fill(off, NEG), dim=1).masked_fill(off, 0.0)  # (n, S, heads)
            y = (att[..., None] * kv[:, :, 1]).sum(1).reshape(n, h)
            rel_sum = torch.bmm(att.transpose(1, 2), r).reshape(n, hd * r_dim)
        else:
            if idx is None:
                src, idx = src.reshape(n * num_src, 2 * h), torch.arange(n * num_src).reshape(n, num_src)
            y, rel_sum = q.new_empty(n, h), q.new_empty(n, hd * r_dim)
            q_np = q.numpy()
            attention(q_np, src.contiguous().numpy(), idx.reshape(n, num_src).contiguous().numpy(),
                      rel.reshape(n, num_src, r_dim).contiguous().numpy(),
                      mask.reshape(n, num_src).contiguous().numpy(), hd, q_np.dtype.type(scale), y.numpy(),
                      rel_sum.numpy())
        x = x + self.drop(self.out((y + self.rel_v(rel_sum)).reshape(x.shape)))
        return x if self.ff is None else x + self.drop(self.ff(x))


class AgentLayer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.temporal, self.map, self.social = Block(cfg, False), Block(cfg, False), Block(cfg)


class SmartModel(nn.Module):
    """Next-token model over a fixed motion vocabulary ``vocab`` (3, N, shift+1, 3) with ``sizes`` (3,)."""

    def __init__(self, cfg: ModelConfig, tokenizer: TokenizerConfig, vocab: torch.Tensor, sizes: torch.Tensor):
        super().__init__()
        self.cfg = cfg
        h, n = cfg.hidden, vocab.shape[1]
        final = vocab[:, :, -1].double()  # (3, N, 3) final token poses in the start frame
        corners = torch.stack([torch.as_tensor(box_corners(final[k].numpy(), tokenizer.box_length[k],
                                                           tokenizer.box_width[k])) for k in range(len(sizes))])
        motion = torch.stack([final[..., :2].norm(dim=-1),
                              wrap(torch.atan2(final[..., 1], final[..., 0]) - final[..., 2])], -1)
        self.register_buffer("token_corners", corners.reshape(len(sizes), n, 8).float())
        self.register_buffer("token_motion", motion.float())
        self.register_buffer("vocab_mask", torch.arange(n)[None, :] < sizes[:, None])
        self.token_mlp = nn.Sequential(nn.Linear(8, h), nn.ReLU(), nn.Linear(h, h))
        self.motion_emb = nn.Sequential(Fourier(2, cfg.fourier_bands), nn.Linear(2 * (2 * cfg.fourier_bands + 1), h),
                                        nn.ReLU(), nn.Linear(h, h))
        self.unknown_token = nn.Parameter(torch.zeros(h))
        self.type_emb = nn.Embedding(4, h)
        self.size_emb = nn.Linear(2, h)
        self.segment_mlp = nn.Sequential(nn.Linear(4, h), nn.ReLU(), nn.Linear(h, h))
        self.segment_kind = nn.Embedding(3, h)
        self.rel = Relation(cfg)
        self.map_blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.map_layers))
        self.layers = nn.ModuleList(AgentLayer(cfg) for _ in range(cfg.agent_layers))
        self.head = nn.Sequential(nn.Linear(h, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, n))

    @property
    def num_tokens(self) -> int:
        return self.vocab_mask.shape[1]

    # ---------------------------------------------------------------- embeddings
    def token_table(self) -> torch.Tensor:
        """Embeddings (3, N+1, h) of every token of every type; row N is the unknown token."""
        emb = self.token_mlp(self.token_corners) + self.motion_emb(self.token_motion)
        return torch.cat([emb, self.unknown_token.expand(len(VOCAB_TYPES), 1, -1)], 1)

    def agent_embedding(self, agent_type: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        """The per-agent part (B, A, h) of the input features: type embedding + Linear(length, width)."""
        return self.type_emb(agent_type) + self.size_emb(size)

    def agent_input(self, table: torch.Tensor, token: torch.Tensor, kind: torch.Tensor, agent_emb: torch.Tensor
                    ) -> torch.Tensor:
        """Input features (B, A, [T,] h) of tokens (B, A, [T]) (-1: unknown) of agents of vocabulary type
        ``kind`` (B, A) with the per-agent embedding ``agent_emb`` (B, A, h)."""
        if token.dim() > kind.dim():
            kind, agent_emb = kind[:, :, None], agent_emb[:, :, None]
        token = torch.where(token < 0, self.num_tokens, token)
        return table[kind.expand_as(token), token] + agent_emb

    def encode_map(self, pose: torch.Tensor, points: torch.Tensor, kind: torch.Tensor, valid: torch.Tensor
                   ) -> tuple[torch.Tensor, ...]:
        """Map features after the map blocks, projected to each agent layer's map->agent keys/values
        (Bm, M, 2h)."""
        cfg = self.cfg
        x = self.segment_mlp(points.flatten(-2)) + self.segment_kind(kind)
        idx, mask = nearest(pose[..., :2], pose[..., :2], valid, cfg.map_neighbours, cfg.map_radius)
        rel = self.rel(relation(pose[:, :, None], gather(pose, idx)), REL_MAP)
        mask = mask & valid[..., None]
        for block in self.map_blocks:
            x = block(x, *flat_rows(block.project(x), idx), rel, mask)
        return tuple(layer.map.project(x) for layer in self.layers)

    def _relations(self, pose: torch.Tensor, valid: torch.Tensor, window_pose: torch.Tensor,
                   window_valid: torch.Tensor, map_pose: torch.Tensor, map_valid: torch.Tensor):
        """Neighbours, masks and relation features of agent steps ``pose`` (B, A, Tq, 3) (Tq query steps):
        temporal over ``window_pose`` (B, A, Tq, W, 3) (w steps back), map->agent over the segments, and
        agent<->agent among the agents of the same step."""
        cfg = self.cfg
        b, a, tq = valid.shape
        back = torch.arange(window_pose.shape[-2], device=pose.device, dtype=pose.dtype)
        t_rel = self.rel(relation(pose[..., None, :], window_pose, back), REL_TEMPORAL)
        t_mask = window_valid & valid[..., None]
        flat, flat_valid = pose.reshape(b, a * tq, 3), valid.reshape(b, a * tq)
        m_idx, m_mask = nearest(flat[..., :2], map_pose[..., :2], map_valid, cfg.map_agent_neighbours,
                                cfg.map_agent_radius)
        m_rel = self.rel(relation(flat[:, :, None], gather(map_pose, m_idx)), REL_MAP_AGENT)
        m_mask = m_mask & flat_valid[..., None]
        # Agent <-> agent per step: time folded into the batch, (B Tq, A, ...).
        per_step = pose.transpose(1, 2).reshape(b * tq, a, 3)
        step_valid = valid.transpose(1, 2).reshape(b * tq, a)
        a_idx, a_mask = nearest(per_step[..., :2], per_step[..., :2], step_valid, cfg.agent_neighbours,
                                cfg.agent_radius)
        a_rel = self.rel(relation(per_step[:, :, None], gather(per_step, a_idx)), REL_SOCIAL)
        a_mask = a_mask & step_valid[..., None]
        return (t_rel, t_mask), (m_idx, m_rel, m_mask), (a_idx, a_rel, a_mask)

    def _layers(self, x: torch.Tensor, temporal_kv, relations, map_kv) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The agent layers on features x (B, A, Tq, h). ``temporal_kv(l, kv)`` turns layer l's projected
        keys/values of the query steps (B, A, Tq, 2h) into their windows (B, A, Tq, W, 2h); returns the
        features and every layer's projected keys/values."""
        (t_rel, t_mask), (m_idx, m_rel, m_mask), (a_idx, a_rel, a_mask) = relations
        b, a, tq, h = x.shape
        projected = []
        for index, (layer, mkv) in enumerate(zip(self.layers, map_kv, strict=True)):
            kv = layer.temporal.project(x)
            projected.append(kv)
            x = layer.temporal(x, temporal_kv(index, kv), None, t_rel, t_mask)
            x = layer.map(x.reshape(b, a * tq, h), *flat_rows(mkv, m_idx), m_rel, m_mask)
            x = x.reshape(b, a, tq, h).transpose(1, 2).reshape(b * tq, a, h)
            x = layer.social(x, *flat_rows(layer.social.project(x), a_idx), a_rel, a_mask)
            x = x.reshape(b, tq, a, h).transpose(1, 2)
        return x, projected

    # ---------------------------------------------------------------- full sequence
    def forward(self, batch: Batch, return_cache: bool = False, table: torch.Tensor | None = None):
        """Features (B, A, T, h) of every agent step (and, with ``return_cache``, the ``Cache`` after step T-1
        for an incremental continuation). ``table``: a precomputed ``token_table()`` (inference)."""
        w, t = self.cfg.time_span, batch.token.shape[2]

        def window(z: torch.Tensor) -> torch.Tensor:  # (B, A, T, ...) -> (B, A, T, W, ...), w steps back
            pad = torch.cat([torch.zeros_like(z[:, :, :1]).expand(-1, -1, w - 1, *z.shape[3:]), z], 2)
            return torch.stack([pad[:, :, w - 1 - k: w - 1 - k + t] for k in range(w)], 3)

        map_kv = self.encode_map(batch.map_pose, batch.map_points, batch.map_kind, batch.map_valid)
        agent_emb = self.agent_embedding(batch.agent_type, batch.size)
        x = self.agent_input(self.token_table() if table is None else table, batch.token, batch.kind, agent_emb)
        relations = self._relations(batch.pose, batch.valid, window(batch.pose), window(batch.valid),
                                    batch.map_pose, batch.map_valid)
        x, projected = self._layers(x, lambda _, kv: window(kv), relations, map_kv)
        if not return_cache:
            return x
        last = tuple(window(kv)[:, :, -1] for kv in projected)
        return x, Cache(window(batch.pose)[:, :, -1], window(batch.valid)[:, :, -1], last, batch.map_pose,
                        batch.map_valid, map_kv, batch.kind, agent_emb)

    # ---------------------------------------------------------------- one incremental step
    def step(self, cache: Cache, pose: torch.Tensor, token: torch.Tensor, valid: torch.Tensor,
             table: torch.Tensor | None = None) -> tuple[torch.Tensor, Cache]:
        """Features (B, A, h) of a new token step (poses (B, A, 3), tokens (B, A), valid (B, A)) attending to
        the cached previous steps, and the updated cache. ``table``: a precomputed ``token_table()``.

        The same computation as ``forward`` at one query step, arranged for inference: no time axis, and one
        ``relation`` call for the temporal, map and agent sources, which all share the destination pose."""
        cfg, w = self.cfg, self.cfg.time_span
        b, a = token.shape
        table = self.token_table() if table is None else table
        x = self.agent_input(table, token, cache.kind, cache.agent_emb)  # (B, A, h)
        win_pose = torch.cat([pose[:, :, None], cache.pose[:, :, : w - 1]], 2)  # (B, A, W, 3)
        win_valid = torch.cat([valid[:, :, None], cache.valid[:, :, : w - 1]], 2)
        xy = pose[..., :2]
        m_idx, m_mask = nearest(xy, cache.map_pose[..., :2], cache.map_valid, cfg.map_agent_neighbours,
                                cfg.map_agent_radius)
        a_idx, a_mask = nearest(xy, xy, valid, cfg.agent_neighbours, cfg.agent_radius)
        km, ka = m_idx.shape[-1], a_idx.shape[-1]
        kinds = torch.tensor([REL_TEMPORAL] * w + [REL_MAP_AGENT] * km + [REL_SOCIAL] * ka)
        back = torch.cat([torch.arange(w, dtype=pose.dtype), torch.zeros(km + ka, dtype=pose.dtype)])
        src = torch.cat([win_pose, gather(cache.map_pose, m_idx), gather(pose, a_idx)], 2)
        rel = self.rel(relation(pose[:, :, None], src, back), kinds)  # (B, A, W + km + ka, R)
        t_rel, m_rel, a_rel = rel[:, :, :w], rel[:, :, w: w + km], rel[:, :, w + km:]
        here = valid[..., None]
        t_mask, m_mask, a_mask = win_valid & here, m_mask & here, a_mask & here
        windows = []
        for layer, kv, map_kv in zip(self.layers, cache.kv, cache.map_kv, strict=True):
            windows.append(torch.cat([layer.temporal.project(x)[:, :, None], kv[:, :, : w - 1]], 2))
            x = layer.temporal(x, windows[-1], None, t_rel, t_mask)
            x = layer.map(x, *flat_rows(map_kv, m_idx), m_rel, m_mask)
            x = layer.social(x, *flat_rows(layer.social.project(x), a_idx), a_rel, a_mask)
        return x, cache._replace(pose=win_pose, valid=win_valid, kv=tuple(windows))

    # ---------------------------------------------------------------- outputs
    def logits(self, features: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
        """Next-token logits (..., N) of features (..., h) of agents of vocabulary type ``kind`` (...)."""
        return self.head(features).masked_fill_(~self.vocab_mask[kind], NEG)  # in place: (..., N) is large


def next_token_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, smoothing: float = 0.1
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Cross-entropy with label smoothing over each agent's own vocabulary: logits (n, N), target (n,),
    vocabulary mask (n, N):  L = (1 - eps) (-log p_target) + eps mean_{valid j} (-log p_j)  (eps = 0.1, SMART).
    Also returns top-1 / top-5 accuracy (sums, for averaging by the caller) and the count."""
    logp = torch.log_softmax(logits, -1)
    nll = -logp.gather(-1, target[:, None])[:, 0]
    uniform = -torch.where(mask, logp, torch.zeros_like(logp)).sum(-1) / mask.sum(-1)
    loss = ((1 - smoothing) * nll + smoothing * uniform).mean()
    top5 = logits.topk(min(5, logits.shape[-1]), -1).indices
    hits = top5 == target[:, None]
    return loss, {"top1": hits[:, 0].float().sum().detach(), "top5": hits.any(-1).float().sum().detach(),
                  "count": torch.tensor(float(len(target)))}
