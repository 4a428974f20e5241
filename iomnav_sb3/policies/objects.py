"""DOA-style weighted object embedding: detections weighted by a learned target-to-category attention."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.arrays import Array, array_ops
from iomnav_sb3.policies.layers import dense


class ObjectAttention(nn.Module):
    """Embed the best detection per category and weight the categories by the goal.

    Each of the ``num_categories`` rows (bbox, confidence, is_target) is embedded (``embed_dim``, ReLU)
    and weighted by ``softmax_c(A[goal, c])``, a learned target-to-category relation (DOA's directed
    object attention graph). The weighted rows are flattened and projected to ``out_dim`` (ReLU).
    """

    numpy_inference = True  # forward also takes numpy arrays

    def __init__(self, num_categories: int, row_size: int, out_dim: int = 64, embed_dim: int = 16) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.embed = nn.Linear(row_size, embed_dim)
        self.relation = nn.Parameter(th.zeros(num_categories, num_categories))
        self.project = nn.Linear(num_categories * embed_dim, out_dim)

    def weights(self, goal: Array) -> Array:
        """Category weights (B, num_categories) for the one-hot ``goal``."""
        ops = array_ops(goal)
        return ops.softmax(goal @ ops.param(self.relation), -1)

    def forward(self, objects: Array, goal: Array) -> Array:
        relu = array_ops(objects).relu
        rows = relu(dense(self.embed, objects)) * self.weights(goal)[..., None]
        return relu(dense(self.project, rows.reshape(len(rows), -1)))
