"""Compiled inference kernels of the SMART-style model (``model.py``, ``rollout.py``, ``tokenizer.py``), numba
``@njit(cache=True)``.

A rollout step evaluates six attention sublayers over ~200 destinations (5 anchors x ~40 agents) with 4-8
sources each. As torch ops each sublayer is a dozen small passes (gather, products, softmax over a non-last
axis, masking, weighted sums), most of whose time is memory traffic and dispatch over tensors of ~10^5
floats. The kernels do such work in one pass each, with the same arithmetic as the code they stand for:

* ``attention``: gather, scores, masked softmax and weighted sums of ``Block.forward`` (float32, max-subtracted
  softmax); training keeps the torch path for autograd;
* ``knn``: the k nearest valid sources of ``model.nearest`` (instead of a distance matrix and ``topk``);
* ``match_tokens``: ``MotionVocabulary.match`` (the ego's conditioned token every step, and tokenisation);
* ``sample_top_k``: top-k Gumbel-max sampling of ``rollout.sample_top_k``.

``tests/test_smart_model.py`` and ``tests/test_smart_tokenizer.py`` check each against its torch / numpy form.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from interact.core.dynamics import _wrap


@njit(cache=True, fastmath=True)
def attention(q, src, idx, rel, mask, heads, scale, y, rel_sum):
    """Multi-head attention of n destinations over S sources each, written into ``y`` and ``rel_sum``.

    q (n, h + heads R): per destination [q, W_kr^T q] (``Block.q``); src (M, 2h): source keys and values
    [k, v] (``Block.project``); idx (n, S) int64 rows of ``src``; rel (n, S, R) relation embeddings; mask (n, S)
    bool; scale = 1 / sqrt(h / heads). Per destination i and head j over its unmasked sources s:

        score_s = scale (q_j . k_sj + (W_kr^T q)_j . r_s),   p = softmax_s(score),
        y_j = sum_s p_s v_sj  (n, h),                         rel_sum_j = sum_s p_s r_s  (n, heads R).

    A destination without an unmasked source gets zeros (``Block.forward``'s masked rows)."""
    n, num_src = idx.shape
    h = y.shape[1]
    d = h // heads
    r_dim = rel.shape[2]
    score = np.empty((num_src, heads), q.dtype)  # float32 in a rollout, float64 in the equality tests
    top = np.empty(heads, q.dtype)
    total = np.empty(heads, q.dtype)
    for i in range(n):
        qi, yi, ri = q[i], y[i], rel_sum[i]
        yi[:] = 0.0
        ri[:] = 0.0
        top[:] = -np.inf
        count = 0
        for s in range(num_src):
            if not mask[i, s]:
                continue
            count += 1
            k, r = src[idx[i, s]], rel[i, s]
            for j in range(heads):
                score[s, j] = 0.0
                for c in range(d):
                    score[s, j] += qi[j * d + c] * k[j * d + c]
                for c in range(r_dim):
                    score[s, j] += qi[h + j * r_dim + c] * r[c]
                score[s, j] *= scale
                top[j] = max(top[j], score[s, j])
        if count == 0:
            continue
        total[:] = 0.0
        for s in range(num_src):
            if mask[i, s]:
                for j in range(heads):
                    e = math.exp(score[s, j] - top[j])
                    score[s, j] = e
                    total[j] += e
        for s in range(num_src):
            if not mask[i, s]:
                continue
            v, r = src[idx[i, s]], rel[i, s]
            for j in range(heads):
                p = score[s, j] / total[j]
                for c in range(d):
                    yi[j * d + c] += p * v[h + j * d + c]
                for c in range(r_dim):
                    ri[j * r_dim + c] += p * r[c]


@njit(cache=True)
def knn(dst, src, valid, radius, idx, within):
    """The k = ``idx.shape[-1]`` nearest valid sources of each destination, written into ``idx`` (B, N, k)
    int64 and ``within`` (B, N, k) bool (distance <= ``radius``). dst (B, N, 2), src (Bs, S, 2), valid (Bs, S);
    Bs = B or 1. Nearest first, ties to the lower index; slots past the valid sources get invalid ones, never
    within. Squared distances in float64: the same order as the distance itself."""
    b_count, n, k = idx.shape
    s_count = src.shape[1]
    best = np.empty(k)
    r2 = radius * radius
    for b in range(b_count):
        bs = b if src.shape[0] > 1 else 0
        for i in range(n):
            filled = 0
            for s in range(s_count):
                if not valid[bs, s]:
                    continue
                dx = np.float64(src[bs, s, 0]) - dst[b, i, 0]
                dy = np.float64(src[bs, s, 1]) - dst[b, i, 1]
                d2 = dx * dx + dy * dy
                if filled == k and d2 >= best[k - 1]:
                    continue
                j = filled if filled < k else k - 1
                while j > 0 and best[j - 1] > d2:  # strict: an equal distance stays behind the earlier source
                    best[j] = best[j - 1]
                    idx[b, i, j] = idx[b, i, j - 1]
                    j -= 1
                best[j] = d2
                idx[b, i, j] = s
                filled = min(filled + 1, k)
            for j in range(k):
                within[b, i, j] = j < filled and best[j] <= r2
            s = 0
            for j in range(filled, k):  # pad with invalid sources (masked)
                while s < s_count and valid[bs, s]:
                    s += 1
                idx[b, i, j] = s if s < s_count else 0
                s += 1


@njit(cache=True)
def match_tokens(kinds, pose, target, finals, sizes, spread, ids, reached):
    """``MotionVocabulary.match`` in one pass, written into ``ids`` (A,) int64 and ``reached`` (A, 3): per agent
    a, the token of vocabulary ``kinds[a]`` whose final pose ``finals[k, :sizes[k]]`` (3, N, 3), in the frame
    of ``pose[a]``, is closest to ``target[a]`` by ``|dp|^2 + spread[k] (1 - cos dtheta)`` (first minimum), and
    the pose it reaches."""
    for a in range(len(kinds)):
        k = kinds[a]
        c, s = math.cos(pose[a, 2]), math.sin(pose[a, 2])
        dx, dy = target[a, 0] - pose[a, 0], target[a, 1] - pose[a, 1]
        gx, gy = c * dx + s * dy, -s * dx + c * dy
        gh = _wrap(target[a, 2] - pose[a, 2])
        best, best_d2 = 0, np.inf
        for n in range(sizes[k]):
            ex, ey = gx - finals[k, n, 0], gy - finals[k, n, 1]
            d2 = ex * ex + ey * ey + spread[k] * (1.0 - math.cos(gh - finals[k, n, 2]))
            if d2 < best_d2:
                best, best_d2 = n, d2
        ids[a] = best
        lx, ly = finals[k, best, 0], finals[k, best, 1]
        reached[a, 0] = pose[a, 0] + c * lx - s * ly
        reached[a, 1] = pose[a, 1] + s * lx + c * ly
        reached[a, 2] = _wrap(pose[a, 2] + finals[k, best, 2])


@njit(cache=True)
def sample_top_k(logits, uniforms, tokens):
    """Top-k sampling by the Gumbel-max trick, written into ``tokens`` (B, A) int64: per row, the k =
    ``uniforms.shape[-1]`` largest of ``logits`` (B, A, N) by rank (largest first, ties to the lower index),
    then argmax over rank j of logit_j - log(-log u_j) with ``uniforms`` (B, A, k) in (0, 1)."""
    b_count, a_count, n = logits.shape
    k = uniforms.shape[-1]
    value = np.empty(k, logits.dtype)
    index = np.empty(k, np.int64)
    for b in range(b_count):
        for a in range(a_count):
            row = logits[b, a]
            filled = 0
            for t in range(n):
                x = row[t]
                if filled == k and x <= value[k - 1]:
                    continue
                j = filled if filled < k else k - 1
                while j > 0 and value[j - 1] < x:
                    value[j] = value[j - 1]
                    index[j] = index[j - 1]
                    j -= 1
                value[j] = x
                index[j] = t
                filled = min(filled + 1, k)
            best, best_score = 0, -np.inf
            for j in range(filled):
                score = value[j] - math.log(-math.log(uniforms[b, a, j]))
                if score > best_score:
                    best, best_score = j, score
            tokens[b, a] = index[best]
