"""Baseline target aggregation: the masked mean of T-hat over the filled memory rows."""

from __future__ import annotations

import torch as th

from iomnav_sb3.policies.parts import TARGET_MEMORY_KEYS, ExtractorPart
from iomnav_sb3.policies.target_embedding import TargetEmbedding


class MeanMemory(ExtractorPart):
    """Mean of T-hat over the filled rows; an empty memory gives zeros.

    :param dim: size of T-hat and of the output.
    """

    keys = TARGET_MEMORY_KEYS

    def __init__(self, dim: int = 32) -> None:
        super().__init__()
        self.out_dim = dim
        self.memory = TargetEmbedding(dim)

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor) -> th.Tensor:
        return self.memory(memory, pose, mask).sum(1) / mask.sum(1, keepdim=True).clamp(min=1.0)
