"""Non-local target memory aggregation (NTMA, paper formula 9)."""

from __future__ import annotations

import math

import numpy as np
import torch as th
from torch import nn

from iomnav_sb3.policies import geometry
from iomnav_sb3.policies.arrays import Array, NumpyOps, array_ops
from iomnav_sb3.policies.layers import ReluMLP, dense
from iomnav_sb3.policies.target_embedding import TargetEmbedding

_MASKED_SCORE = 1e9  # subtracted from the scores of empty rows: finite, so an empty memory stays NaN-free


class NTMA(nn.Module):
    """F_t: target memory weighted by a cross-attention with the target semantic.

    p = MLP(goal) (64); P-hat = MLP([p, pose]) (``dim``); per head i, Q_i = P-hat W_i^Q, K_i = T-hat W_i^K and
    h_i = softmax(Q_i K_i^T / sqrt(d_k)) over the filled rows only. The head maps are mixed by W^O (one
    weight per head, initialised to their mean) into one map over the rows, which weights
    V = T-hat W^V. Empty rows get zero weight, so an empty memory gives zeros.
    :attr:`last_attention` holds the last mixed map (B, tau), oldest row first.

    Computed in an equal, cheaper order: Q_i K_i^T = (Q_i W_i^K^T) T-hat^T maps each query into T-hat's
    space instead of computing a key per memory row, and w V = (w T-hat) W^V. In a large batch, only the
    samples with a filled row are computed, up to the last row filled in any of them (see
    :data:`~iomnav_sb3.policies.geometry.TRIM_ABOVE`).
    """

    numpy_inference = True  # forward also takes numpy arrays (evaluated as in eval mode: no dropout)

    def __init__(
        self, num_categories: int, pose_size: int = 4, dim: int = 32, heads: int = 4, semantic_dim: int = 64,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim ({dim}) must be a multiple of heads ({heads}).")
        self.out_dim, self.heads = dim, heads
        self.scale = 1.0 / math.sqrt(dim // heads)
        self.memory = TargetEmbedding(dim)
        self.semantic = ReluMLP(num_categories, semantic_dim, semantic_dim)  # g -> p
        self.query_net = ReluMLP(semantic_dim + pose_size, semantic_dim, dim)  # P = [p, l_t] -> P-hat
        self.query = nn.Linear(dim, dim, bias=False)  # the W_i^Q side by side
        self.key = nn.Linear(dim, dim, bias=False)  # the W_i^K side by side
        self.value = nn.Linear(dim, dim, bias=False)  # W^V
        self.head_mix = nn.Parameter(th.full((heads,), 1.0 / heads))  # W^O
        self.dropout = dropout
        self.last_attention: th.Tensor | None = None

    def forward(self, memory: Array, mask: Array, pose: Array, goal: Array) -> Array:
        ops = array_ops(memory)
        batch, size = mask.shape
        if (ops is NumpyOps or not th.is_grad_enabled()) and not mask.any():  # inference, empty memories: F_t = 0
            self._keep_attention(ops.zeros(mask.shape, mask), size)
            return ops.zeros((batch, self.out_dim), mask)
        if batch * size <= geometry.TRIM_ABOVE:
            features, weights = self._aggregate(memory, mask, pose, goal)
            self._keep_attention(weights, size)
            return features
        # A large batch: only the samples with a filled row, and the rows up to the last one filled in any,
        # need work (the others give zeros, and zero gradients).
        filled = mask > 0
        samples, rows = _samples_in_use(filled), geometry.rows_in_use(filled)
        features, weights = self._aggregate(memory[samples, :rows], mask[samples, :rows], pose[samples], goal[samples])
        self._keep_attention(ops.put_rows(weights, samples, batch), size)
        return ops.put_rows(features, samples, batch)

    def _aggregate(self, memory: Array, mask: Array, pose: Array, goal: Array) -> tuple[Array, Array]:
        """F_t and the mixed weight map (B, tau) for these memories."""
        ops = array_ops(memory)
        t_hat = self.memory(memory, pose)  # (B, tau, dim); empty rows are weighted 0 below
        p_hat = self.query_net(ops.cat((self.semantic(goal), pose), -1))
        scores = self._query_in_memory_space(p_hat) @ t_hat.swapaxes(1, 2)  # (B, heads, tau)
        heads = self._dropout(ops.softmax(scores + ((mask - 1.0) * _MASKED_SCORE)[:, None, :], -1))  # mask: 0 or 1
        # cat(h_i) W^O: (B, tau), zero on empty rows (where a head is non-zero only if the memory is empty)
        weights = (heads * ops.param(self.head_mix).reshape(1, -1, 1)).sum(1) * mask
        return dense(self.value, ops.weighted_sum(weights, t_hat)), weights  # w V = (w T-hat) W^V

    def _query_in_memory_space(self, p_hat: Array) -> Array:
        """Q_i W_i^K^T / sqrt(d_k) for every head: (B, heads, dim), by one product of P-hat with the
        per-head products W_i^Q W_i^K^T side by side (dim, heads * dim)."""
        dim, param = self.out_dim, array_ops(p_hat).param
        query_weight = param(self.query.weight).reshape(self.heads, -1, dim)  # W_i^Q^T: (heads, d_k, dim)
        key_weight = param(self.key.weight).reshape(self.heads, -1, dim)  # W_i^K^T: (heads, d_k, dim)
        combined = query_weight.swapaxes(1, 2) @ (key_weight * self.scale)  # (heads, dim, dim)
        return (p_hat @ combined.swapaxes(0, 1).reshape(dim, -1)).reshape(-1, self.heads, dim)

    def _keep_attention(self, weights: Array, size: int) -> None:
        """:attr:`last_attention`: ``weights`` as a tensor without gradient, zero padded to ``size`` rows."""
        weights = th.from_numpy(weights) if isinstance(weights, np.ndarray) else weights.detach()
        self.last_attention = nn.functional.pad(weights, (0, size - weights.shape[1])) if weights.shape[1] < size else weights

    def _dropout(self, heads: Array) -> Array:
        """Inverted dropout from a uniform draw: same as ``nn.Dropout``, about 5x faster than its CPU kernel."""
        if not self.training or self.dropout == 0.0 or isinstance(heads, np.ndarray):
            return heads
        return heads * ((th.rand_like(heads) >= self.dropout) / (1.0 - self.dropout))  # one autograd node


def _samples_in_use(filled: Array) -> Array:
    """Indices of the samples with a filled row in ``filled`` (B, tau); sample 0 if none has one, so that
    the parameters still get their (zero) gradients."""
    ops = array_ops(filled)
    samples = ops.flatnonzero(filled.any(1))
    return samples if len(samples) else ops.arange(0, 1, filled)
