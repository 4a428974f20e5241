"""The target aggregations: the target embedding, NTMA and the mean."""

from __future__ import annotations

import pytest
import torch as th

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import (
    IOMNavExtractor,
)
from iomnav_sb3.policies import ntma as ntma_module
from iomnav_sb3.policies.geometry import relative_memory
from iomnav_sb3.policies.mean_memory import MeanMemory
from iomnav_sb3.policies.ntma import NTMA
from iomnav_sb3.policies.target_embedding import TargetEmbedding


def test_target_embedding_equals_embedding_only_the_filled_rows(batch):
    """Every row embedded, then masked: the same as embedding the filled rows and zeros elsewhere."""
    th.manual_seed(0)
    embedding = TargetEmbedding()
    memory, mask, pose = batch["target_memory"], batch["target_mask"], batch["pose"]
    filled = mask > 0
    rows = relative_memory(memory[filled], pose.unsqueeze(1).expand(-1, memory.shape[1], -1)[filled])
    embedded = th.relu(embedding.out(th.relu(embedding.hidden(rows))))
    expected = th.zeros(*memory.shape[:2], 32).index_put((filled,), embedded)
    th.testing.assert_close(embedding(memory, pose, mask), expected)
    assert filled.any() and (~filled).any()


@pytest.mark.parametrize("aggregator_class", [NTMA, MeanMemory])
def test_target_memory_ignores_empty_rows(batch, aggregator_class):
    th.manual_seed(0)
    aggregator = (NTMA(22) if aggregator_class is NTMA else aggregator_class()).eval()
    memory, mask, pose, goal = batch["target_memory"], batch["target_mask"], batch["pose"], batch["goal"]
    expected = aggregator(memory, mask, pose, goal)
    noise = th.randn(memory.shape[0], 5, memory.shape[2])  # empty rows hold garbage: the mask decides
    longer = aggregator(th.cat((memory, noise), dim=1), th.cat((mask, th.zeros(mask.shape[0], 5)), dim=1), pose, goal)
    th.testing.assert_close(longer, expected)
    empty = mask.sum(dim=1) == 0
    assert empty.any() and (~empty).any()
    assert (expected[empty] == 0).all() and (expected[~empty].abs().sum(dim=1) > 0).all()


def test_ntma_attention_is_a_distribution_over_filled_rows(env, batch):
    th.manual_seed(0)
    extractor = IOMNavExtractor(env.observation_space).eval()
    extractor(batch)
    attention, mask = extractor.attention, batch["target_mask"]
    assert attention.shape == mask.shape
    assert (attention[mask == 0] == 0).all()
    filled = mask.sum(dim=1) > 0
    th.testing.assert_close(attention[filled].sum(dim=1), th.ones(int(filled.sum())))


def test_ntma_matches_formula_9_computed_head_by_head(batch):
    th.manual_seed(0)
    ntma = NTMA(22).eval()
    with th.no_grad():
        ntma.head_mix.copy_(th.tensor([0.7, -0.2, 0.4, 0.1]))
    memory, mask, pose, goal = batch["target_memory"], batch["target_mask"], batch["pose"], batch["goal"]
    t_hat = ntma.memory(memory, pose, mask)
    p_hat = ntma.query_net(th.cat((ntma.semantic(goal), pose), dim=-1))
    d_k = 32 // 4
    w_q, w_k = ntma.query.weight.T, ntma.key.weight.T  # x @ W, as in the paper
    heads = []
    for i in range(4):
        q_i = p_hat @ w_q[:, i * d_k : (i + 1) * d_k]  # (B, d_k)
        k_i = t_hat @ w_k[:, i * d_k : (i + 1) * d_k]  # (B, tau, d_k)
        scores = th.einsum("bd,bnd->bn", q_i, k_i) / d_k**0.5
        heads.append(th.softmax(scores.masked_fill(mask == 0, -1e30), dim=-1) * mask)
    weights = th.einsum("h,hbn->bn", ntma.head_mix, th.stack(heads))  # cat(h_i) W^O
    expected = th.einsum("bn,bnd->bd", weights, t_hat @ ntma.value.weight.T)  # ... V
    th.testing.assert_close(ntma(memory, mask, pose, goal), expected)
    th.testing.assert_close(ntma.last_attention, weights)


def test_ntma_empty_memory_gives_zeros_without_autograd():
    ntma = NTMA(22).eval()
    with th.inference_mode():
        out = ntma(th.randn(4, 27, 9), th.zeros(4, 27), th.randn(4, 4), th.eye(22)[:4])
    assert out.shape == (4, ntma.out_dim) and (out == 0).all() and (ntma.last_attention == 0).all()


def test_ntma_empty_memory_has_finite_gradients():
    ntma = NTMA(22).train()
    goal = th.eye(22)[:4]
    out = ntma(th.randn(4, 27, 9), th.zeros(4, 27), th.randn(4, 4, requires_grad=True), goal)
    out.sum().backward()
    assert (out == 0).all()
    assert all(th.isfinite(p.grad).all() for p in ntma.parameters() if p.grad is not None)


def test_ntma_trimming_empty_rows_changes_nothing(batch, monkeypatch):
    """A large batch computes only its samples with a filled row, up to the last row filled in any: the
    same features, attention and gradients as the whole batch (in float64: the float32 sums of the two
    differ by rounding)."""
    th.manual_seed(0)
    ntma = NTMA(22, dropout=0.0).double().train()
    inputs = [
        batch[key].repeat(40, *([1] * (batch[key].dim() - 1))).double()
        for key in ("target_memory", "target_mask", "pose", "goal")
    ]
    assert inputs[1].shape[0] * inputs[1].shape[1] > ntma_module.TRIM_ABOVE
    assert not inputs[1][:, -1].any() and 0 < inputs[1].any(1).sum() < len(inputs[1])  # both trimmings apply
    results = []
    for trim_above in (ntma_module.TRIM_ABOVE, 10**9):
        monkeypatch.setattr(ntma_module, "TRIM_ABOVE", trim_above)
        ntma.zero_grad()
        features = ntma(*inputs)
        (features * th.linspace(-1, 1, features.numel(), dtype=th.float64).reshape(features.shape)).sum().backward()
        results.append([features, ntma.last_attention, *(p.grad.clone() for p in ntma.parameters())])
    for trimmed, whole in zip(*results, strict=True):
        th.testing.assert_close(trimmed, whole, rtol=1e-9, atol=1e-12)


def test_ntma_trimming_an_empty_batch_keeps_zero_gradients(monkeypatch):
    monkeypatch.setattr(ntma_module, "TRIM_ABOVE", 0)
    ntma = NTMA(22).train()
    ntma(th.randn(8, 27, 9), th.zeros(8, 27), th.randn(8, 4), th.eye(22)[:8]).sum().backward()
    assert all(p.grad is not None and (p.grad == 0).all() for p in ntma.parameters())  # as without trimming


def test_ntma_dropout_acts_in_training_only(batch):
    """Training-mode outputs vary from call to call (dropout on the attention maps); eval-mode ones do not."""
    th.manual_seed(0)
    ntma = NTMA(22, dropout=0.5)
    inputs = [batch[key] for key in ("target_memory", "target_mask", "pose", "goal")]
    assert not th.equal(ntma.train()(*inputs), ntma(*inputs))
    assert th.equal(ntma.eval()(*inputs), ntma(*inputs))
