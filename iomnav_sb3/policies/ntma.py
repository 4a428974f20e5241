"""Non-local target memory aggregation (NTMA, paper formula 9)."""

from __future__ import annotations

import math

import torch as th
from torch import nn

from iomnav_sb3.policies.target_embedding import TargetEmbedding


class NTMA(nn.Module):
    """F_t: target memory weighted by a cross-attention with the target semantic.

    p = MLP(goal) (64); P-hat = MLP([p, pose]) (``dim``); per head i, Q_i = P-hat W_i^Q, K_i = T-hat W_i^K and
    h_i = softmax(Q_i K_i^T / sqrt(d_k)) over the filled rows only. The head maps are mixed by W^O (one
    weight per head, initialised to their mean) into one map over the rows, which weights
    V = T-hat W^V. Empty rows get zero weight in every head, so an empty memory gives zeros.
    :attr:`last_attention` holds the last mixed map (B, tau), oldest row first.
    """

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
        self.semantic = nn.Sequential(
            nn.Linear(num_categories, semantic_dim), nn.ReLU(), nn.Linear(semantic_dim, semantic_dim), nn.ReLU()
        )
        self.query_net = nn.Sequential(
            nn.Linear(semantic_dim + pose_size, semantic_dim), nn.ReLU(), nn.Linear(semantic_dim, dim), nn.ReLU()
        )
        self.query = nn.Linear(dim, dim, bias=False)  # the W_i^Q side by side
        self.key = nn.Linear(dim, dim, bias=False)  # the W_i^K side by side
        self.value = nn.Linear(dim, dim, bias=False)
        self.head_mix = nn.Parameter(th.full((heads,), 1.0 / heads))  # W^O
        self.dropout = nn.Dropout(dropout)
        self.last_attention: th.Tensor | None = None

    def head_weights(self, t_hat: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor) -> th.Tensor:
        """The per-head maps h_i (B, heads, tau), zero on empty rows."""
        batch, rows, dim = t_hat.shape
        p_hat = self.query_net(th.cat((self.semantic(goal), pose), dim=-1))
        query = self.query(p_hat).view(batch, self.heads, 1, dim // self.heads)
        key = self.key(t_hat).view(batch, rows, self.heads, dim // self.heads).transpose(1, 2)
        scores = (query @ key.transpose(-1, -2)).squeeze(2) * self.scale
        filled = mask.unsqueeze(1) > 0
        return th.softmax(scores.masked_fill(~filled, th.finfo(scores.dtype).min), dim=-1) * filled

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor) -> th.Tensor:
        t_hat = self.memory(memory, pose)
        heads = self.dropout(self.head_weights(t_hat, mask, pose, goal))
        weights = th.einsum("h,bhn->bn", self.head_mix, heads)
        self.last_attention = weights.detach()
        return th.einsum("bn,bnd->bd", weights, self.value(t_hat))
