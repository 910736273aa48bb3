"""SMART-style model: shapes, causality, rigid-motion invariance, incremental = full forward, loss."""

from __future__ import annotations

import math

import pytest
import torch
from smart_fixtures import TINY_MODEL, synthetic_vocabulary, tiny_model

from interact.prediction.smart.model import NEG, Batch, Block, ModelConfig, nearest, next_token_loss


@pytest.fixture(scope="module")
def model():
    return tiny_model(synthetic_vocabulary(0)).double()


def _batch(b=2, a=6, t=7, m=30, seed=1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    pose = torch.rand(b, a, t, 3, generator=g, dtype=d) * torch.tensor([40.0, 10.0, 1.0], dtype=d)
    token = torch.randint(0, 32, (b, a, t), generator=g)
    token[:, :, 0] = -1
    valid = torch.rand(b, a, t, generator=g) > 0.1
    kind = torch.randint(0, 3, (b, a), generator=g)
    return Batch(pose, token, valid, kind, kind, 1 + torch.rand(b, a, 2, generator=g, dtype=d),
                 torch.rand(b, m, 3, generator=g, dtype=d) * torch.tensor([40.0, 10.0, 3.0], dtype=d),
                 torch.rand(b, m, 2, 2, generator=g, dtype=d), torch.randint(0, 3, (b, m), generator=g),
                 torch.rand(b, m, generator=g) > 0.1)


def _moved(batch: Batch, angle: float, shift: tuple[float, float]) -> Batch:
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)

    def tf(p):
        q = p.clone()
        q[..., :2] = p[..., :2] @ rot.T + torch.tensor(shift, dtype=torch.float64)
        q[..., 2] = p[..., 2] + angle
        return q

    return batch._replace(pose=tf(batch.pose), map_pose=tf(batch.map_pose))


@torch.no_grad()
def test_output_shapes_and_vocabulary_mask(model):
    batch = _batch()
    feats = model(batch)
    assert feats.shape == (2, 6, 7, TINY_MODEL.hidden)
    logits = model.logits(feats, batch.kind[:, :, None].expand(-1, -1, 7))
    assert logits.shape == (2, 6, 7, model.num_tokens)
    sizes = model.vocab_mask.sum(-1)
    ped = batch.kind == 1
    assert (logits[ped][..., sizes[1]:] < -1e8).all()  # tokens past the pedestrian vocabulary are masked


@torch.no_grad()
def test_causality_future_tokens_cannot_change_earlier_features(model):
    batch = _batch()
    token, pose = batch.token.clone(), batch.pose.clone()
    token[:, :, 4:] = (token[:, :, 4:] + 7) % 32
    pose[:, :, 4:] += 2.5
    changed = model(batch._replace(token=token, pose=pose))
    base = model(batch)
    torch.testing.assert_close(changed[:, :, :4], base[:, :, :4], rtol=0, atol=0)
    assert (changed[:, :, 4:] - base[:, :, 4:]).abs().max() > 1e-3


@torch.no_grad()
def test_logits_invariant_to_global_rotation_and_translation(model):
    batch = _batch()
    base = model(batch)
    for angle, shift in ((0.7, (100.0, -50.0)), (-2.9, (-3000.0, 1200.0))):
        moved = model(_moved(batch, angle, shift))
        torch.testing.assert_close(moved[batch.valid], base[batch.valid], rtol=0, atol=1e-9)


@torch.no_grad()
@pytest.mark.parametrize("agents", [6, 3])  # 3: fewer agents than agent_neighbours
def test_incremental_steps_equal_the_full_forward(model, agents):
    batch = _batch(a=agents, t=8)
    full = model(batch)
    head = Batch(*(x[:, :, :3] for x in batch[:3]), *batch[3:])
    feats, cache = model(head, return_cache=True)
    torch.testing.assert_close(feats, full[:, :, :3], rtol=0, atol=1e-12)
    for t in range(3, 8):
        feats, cache = model.step(cache, batch.pose[:, :, t], batch.token[:, :, t], batch.valid[:, :, t])
        valid = batch.valid[:, :, t]
        torch.testing.assert_close(feats[valid], full[:, :, t][valid], rtol=0, atol=1e-12)


def test_loss_is_smoothed_cross_entropy_and_backpropagates():
    model = tiny_model(synthetic_vocabulary(0))
    model.train()
    batch = Batch(*(x.float() if x.is_floating_point() else x for x in _batch()))
    feats = model(batch)
    target = batch.token.roll(-1, dims=2)
    sel = batch.valid & (target >= 0)
    kind = batch.kind[:, :, None].expand_as(target)[sel]
    logits = model.logits(feats[sel], kind)
    loss, stats = next_token_loss(logits, target[sel], model.vocab_mask[kind], 0.1)
    assert math.isfinite(loss.item()) and loss.item() > 0
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())
    assert 0 <= float(stats["top1"]) <= float(stats["top5"]) <= float(stats["count"])
    # Without smoothing the loss is the plain cross-entropy over the agent's own vocabulary.
    plain, _ = next_token_loss(logits, target[sel], model.vocab_mask[kind], 0.0)
    torch.testing.assert_close(plain, torch.nn.functional.cross_entropy(logits, target[sel]))


@pytest.mark.parametrize("feed_forward", [True, False])
def test_block_attention_equals_the_per_pair_formula(feed_forward):
    """``Block`` gives the docstring's per-pair attention: score_s = (q . k_s + (W_kr^T q) . r_s) / sqrt(d),
    masked softmax, y = sum_s p_s v_s + W_vr sum_s p_s r_s, then the feed-forward block if it has one; no
    source -> zero attention output. Both paths: torch ops (autograd on) and the compiled kernel (off), with
    the sources per destination or as rows picked by indices."""
    torch.manual_seed(0)
    cfg = ModelConfig(dropout=0.0)
    block = Block(cfg, feed_forward).double().eval()
    n, s, h, hd, r_dim = 7, 5, cfg.hidden, cfg.heads, cfg.rel_dim
    d = h // hd
    x, kv = torch.randn(n, h, dtype=torch.float64), torch.randn(n, s, 2 * h, dtype=torch.float64)
    rel = torch.randn(n, s, r_dim, dtype=torch.float64)
    mask = torch.rand(n, s) > 0.3
    mask[0] = False  # a destination without sources
    with torch.no_grad():
        q = block.q(block.ln_q(x))
        qk, qr = q[:, :h].reshape(n, hd, d), q[:, h:].reshape(n, hd, r_dim)
        k, v = kv[..., :h].reshape(n, s, hd, d), kv[..., h:].reshape(n, s, hd, d)
        score = (torch.einsum("nhd,nshd->nsh", qk, k) + torch.einsum("nhr,nsr->nsh", qr, rel)) / math.sqrt(d)
        p = torch.softmax(score.masked_fill(~mask[..., None], NEG), dim=1) * mask[..., None]
        y = (torch.einsum("nsh,nshd->nhd", p, v).reshape(n, h)
             + block.rel_v(torch.einsum("nsh,nsr->nhr", p, rel).reshape(n, -1)))
        expected = x + block.out(y)
        no_source = x[:1] + block.out(torch.zeros(1, h, dtype=torch.float64))
        if feed_forward:
            expected, no_source = expected + block.ff(expected), no_source + block.ff(no_source)
        torch.testing.assert_close(expected[:1], no_source, rtol=0, atol=1e-12)
    rows = torch.randn(11, 2 * h, dtype=torch.float64)
    idx = torch.randint(0, 11, (n, s))
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            torch.testing.assert_close(block(x, kv, None, rel, mask), expected, rtol=0, atol=1e-12)
            torch.testing.assert_close(block(x, rows, idx, rel, mask), block(x, rows[idx], None, rel, mask),
                                       rtol=0, atol=1e-12)


@pytest.mark.parametrize("sources", [3, 40])
def test_nearest_kernel_equals_distance_matrix_and_topk(sources):
    """The compiled k-nearest search picks the same sources in the same order as cdist + topk (random
    positions, no ties), with a per-row or a shared (batch 1) source table; slots past the valid sources are
    masked."""
    g = torch.Generator().manual_seed(3)
    dst, src = torch.rand(2, 9, 2, generator=g) * 60, torch.rand(2, sources, 2, generator=g) * 60
    valid = torch.rand(2, sources, generator=g) > 0.3
    for table, ok in ((src, valid), (src[:1], valid[:1])):
        idx, within = nearest(dst, table, ok, 6, 25.0)
        dist = torch.cdist(dst, table.expand(2, -1, -1)).masked_fill(~ok[:, None], math.inf)
        d, ref = torch.topk(dist, min(6, sources), dim=-1, largest=False, sorted=True)
        torch.testing.assert_close(within, d <= 25.0)
        torch.testing.assert_close(idx[d.isfinite()], ref[d.isfinite()])
        assert ((idx >= 0) & (idx < sources)).all()


def test_top_k_sampling_kernel_equals_topk_and_gumbel_max():
    """``rollout.sample_top_k`` (compiled) draws the token of torch's ``topk`` + Gumbel-max with the same
    uniforms, never outside the top k, and the same tokens for the same generator seeds."""
    from interact.prediction.smart.rollout import sample_top_k

    g = torch.Generator().manual_seed(5)
    logits = torch.randn(3, 7, 50, generator=g)
    tokens = sample_top_k(logits, 5, [torch.Generator().manual_seed(s) for s in range(3)])
    u = torch.stack([torch.rand((7, 5), generator=torch.Generator().manual_seed(s)) for s in range(3)])
    values, index = logits.topk(5, dim=-1)
    expected = index.gather(-1, (values - torch.log(-torch.log(u.clamp(1e-12, 1 - 1e-7)))).argmax(-1, keepdim=True))
    assert (torch.from_numpy(tokens) == expected[..., 0]).all()
    again = sample_top_k(logits, 5, [torch.Generator().manual_seed(s) for s in range(3)])
    assert (tokens == again).all()
