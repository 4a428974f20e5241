"""TAMSA ablation: multi-scale 1-D convolutions over the zero-padded target memory."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.parts import TARGET_MEMORY_KEYS, ExtractorPart
from iomnav_sb3.policies.target_embedding import TargetEmbedding


class TAMSA(ExtractorPart):
    """T-hat (zero on empty rows), convolved along the memory with each (odd) kernel size, same padding,
    ReLU, averaged over the full (padded) length, concatenated and projected to ``dim``.
    """

    keys = TARGET_MEMORY_KEYS

    def __init__(self, dim: int = 32, kernels: tuple[int, ...] = (1, 3, 5)) -> None:
        super().__init__()
        self.out_dim = dim
        self.memory = TargetEmbedding(dim)
        self.convs = nn.ModuleList(nn.Conv1d(dim, dim, k, padding=k // 2) for k in kernels)
        self.project = nn.Sequential(nn.Linear(dim * len(kernels), dim), nn.ReLU())

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor, goal: th.Tensor) -> th.Tensor:
        t_hat = self.memory(memory, pose, mask).transpose(1, 2)
        return self.project(th.cat([th.relu(conv(t_hat)).mean(dim=-1) for conv in self.convs], dim=-1))
