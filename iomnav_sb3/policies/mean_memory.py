"""Baseline target aggregation: the masked mean of T-hat over the filled memory rows."""

from __future__ import annotations

from torch import nn

from iomnav_sb3.policies.arrays import Array, array_ops
from iomnav_sb3.policies.target_embedding import TargetEmbedding


class MeanMemory(nn.Module):
    """Mean of T-hat over the filled rows; an empty memory gives zeros."""

    numpy_inference = True  # forward also takes numpy arrays

    def __init__(self, dim: int = 32) -> None:
        super().__init__()
        self.out_dim = dim
        self.memory = TargetEmbedding(dim)

    def forward(self, memory: Array, mask: Array, pose: Array, goal: Array) -> Array:
        return self.memory(memory, pose, mask).sum(1) / array_ops(mask).clamp_min(mask.sum(1)[:, None], 1.0)
