"""DOA-style weighted object embedding: detections weighted by a target-conditioned attention."""

from __future__ import annotations

import math

import torch as th
from torch import nn


class ObjectAttention(nn.Module):
    """Embed the best detection per category and weight the categories by the goal.

    Each of the ``num_categories`` rows (bbox, confidence, is_target) is embedded (``embed_dim``). The
    weight of category c is ``softmax_c(A[goal, c] + q(goal) . k(row_c) / sqrt(embed_dim))``: a learned
    target-to-category relation (DOA's directed graph) plus a content term from the detection itself.
    The weighted rows are flattened and projected to ``out_dim``.
    """

    def __init__(self, num_categories: int, row_size: int, out_dim: int = 64, embed_dim: int = 16) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.embed = nn.Sequential(nn.Linear(row_size, embed_dim), nn.ReLU())
        self.relation = nn.Parameter(th.zeros(num_categories, num_categories))
        self.query = nn.Linear(num_categories, embed_dim, bias=False)
        self.key = nn.Linear(embed_dim, embed_dim, bias=False)
        self.scale = 1.0 / math.sqrt(embed_dim)
        self.project = nn.Sequential(nn.Flatten(), nn.Linear(num_categories * embed_dim, out_dim), nn.ReLU())

    def weights(self, rows: th.Tensor, goal: th.Tensor) -> th.Tensor:
        """Category weights (B, num_categories) for embedded ``rows`` and one-hot ``goal``."""
        content = th.einsum("bd,bcd->bc", self.query(goal), self.key(rows)) * self.scale
        return th.softmax(goal @ self.relation + content, dim=-1)

    def forward(self, objects: th.Tensor, goal: th.Tensor) -> th.Tensor:
        rows = self.embed(objects)
        return self.project(rows * self.weights(rows, goal).unsqueeze(-1))
