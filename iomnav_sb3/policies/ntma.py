"""Non-local target memory aggregation (NTMA, paper formula 9)."""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from iomnav_sb3.policies.layers import ReluMLP, masked_scores
from iomnav_sb3.policies.parts import TARGET_MEMORY_KEYS, ExtractorPart
from iomnav_sb3.policies.target_embedding import TargetEmbedding

# Memory cells in a batch (samples x rows) above which only the samples with a filled row, up to the last
# row filled in any, are computed (the others give zeros and zero gradients): finding them costs ~10 small
# operations, worth it on training batches (train() 6-8% faster), not on rollout steps. Forward-only passes
# never trim: their shapes then follow the inputs' alone, as a traced step needs (policies/traced.py).
TRIM_ABOVE = 1024


class NTMA(ExtractorPart):
    """F_t: target memory weighted by a cross-attention with the target semantic.

    p = MLP(goal) (64); P-hat = MLP([p, pose]) (``dim``); per head i, Q_i = P-hat W_i^Q, K_i = T-hat W_i^K and
    h_i = softmax(Q_i K_i^T / sqrt(d_k)) over the filled rows only (dropout on the maps while training). The
    head maps are mixed by W^O (one weight per head, initialised to their mean) into one map over the rows,
    which weights V = T-hat W^V. Empty rows get zero weight, so an empty memory gives zeros.
    :attr:`last_attention` holds the last mixed map (B, tau), oldest row first.

    Computed in an equal, cheaper order: Q_i K_i^T = (Q_i W_i^K^T) T-hat^T maps each query into T-hat's
    space instead of computing a key per memory row, and w V = (w T-hat) W^V.

    :param num_categories: size of the one-hot goal.
    :param pose_size: size of the pose.
    :param dim: size of T-hat, P-hat and F_t.
    :param heads: attention heads.
    :param semantic_dim: size of the target semantic p.
    :param dropout: dropout rate on the attention maps.
    """

    keys = TARGET_MEMORY_KEYS

    def __init__(
        self,
        num_categories: int,
        pose_size: int = 4,
        dim: int = 32,
        heads: int = 4,
        semantic_dim: int = 64,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim ({dim}) must be a multiple of heads ({heads}).")
        self.out_dim, self.heads = dim, heads
        self.scale = th.tensor(1.0 / math.sqrt(dim // heads))  # a float32 tensor, as layers.ONE (the same products)
        self.memory = TargetEmbedding(dim)
        self.semantic = ReluMLP(num_categories, semantic_dim, semantic_dim)  # g -> p
        self.query_net = ReluMLP(semantic_dim + pose_size, semantic_dim, dim)  # P = [p, l_t] -> P-hat
        self.query = nn.Linear(dim, dim, bias=False)  # the W_i^Q side by side
        self.key = nn.Linear(dim, dim, bias=False)  # the W_i^K side by side
        self.value = nn.Linear(dim, dim, bias=False)  # W^V
        self.head_mix = nn.Parameter(th.full((heads,), 1.0 / heads))  # W^O
        self.dropout = nn.Dropout(dropout)
        self.last_attention: th.Tensor | None = None

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> NTMA:
        return cls(observation_space["goal"].shape[0], observation_space["pose"].shape[0], **kwargs)

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor) -> th.Tensor:
        batch, size = mask.shape
        if batch * size <= TRIM_ABOVE or not th.is_grad_enabled():
            features, weights = self._aggregate(memory, mask, pose, goal)
            self.last_attention = weights.detach()
            return features
        filled = mask > 0
        samples = filled.any(1).nonzero()[:, 0]
        if len(samples) == 0:  # keep one sample, so that every parameter still gets its (zero) gradient
            samples = samples.new_zeros(1)
        rows = int(filled.any(0).nonzero().max()) + 1 if filled.any() else 1
        features, weights = self._aggregate(memory[samples, :rows], mask[samples, :rows], pose[samples], goal[samples])
        weights = nn.functional.pad(weights.detach(), (0, size - rows))
        self.last_attention = weights.new_zeros((batch, size)).index_copy(0, samples, weights)
        return features.new_zeros((batch, features.shape[1])).index_copy(0, samples, features)

    def _aggregate(
        self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """F_t and the mixed weight map (B, tau) for these memories."""
        t_hat = self.memory(memory, pose)  # (B, tau, dim); empty rows are weighted 0 below
        p_hat = self.query_net(th.cat((self.semantic(goal), pose), -1))
        scores = self._query_in_memory_space(p_hat) @ t_hat.transpose(1, 2)  # (B, heads, tau)
        heads = th.softmax(masked_scores(scores, mask.unsqueeze(1)), -1)
        if self.training:  # (evaluation mode's dropout is the identity, but one more operation in a traced step)
            heads = self.dropout(heads)
        # cat(h_i) W^O: (B, tau), zero on empty rows (where a head is non-zero only if the memory is empty)
        weights = (heads * self.head_mix.reshape(1, -1, 1)).sum(1) * mask
        return self.value((weights[..., None] * t_hat).sum(1)), weights  # w V = (w T-hat) W^V

    def _query_in_memory_space(self, p_hat: th.Tensor) -> th.Tensor:
        """Q_i W_i^K^T / sqrt(d_k) for every head: (B, heads, dim), by one product of P-hat with the
        per-head products W_i^Q W_i^K^T side by side (dim, heads * dim)."""
        dim = self.out_dim
        query_weight = self.query.weight.reshape(self.heads, -1, dim)  # W_i^Q^T: (heads, d_k, dim)
        key_weight = self.key.weight.reshape(self.heads, -1, dim)  # W_i^K^T: (heads, d_k, dim)
        combined = query_weight.transpose(1, 2) @ (key_weight * self.scale)  # (heads, dim, dim)
        return (p_hat @ combined.transpose(0, 1).reshape(dim, -1)).reshape(-1, self.heads, dim)
