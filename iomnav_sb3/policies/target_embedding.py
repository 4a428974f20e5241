"""T-hat: target-memory rows, relative to the current pose, through Linear(11->16)+ReLU, Linear(16->32)+ReLU."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.geometry import RELATIVE_MEMORY_SIZE, relative_memory


class TargetEmbedding(nn.Module):
    """Embed the filled target-memory rows (B, tau, 9) given ``pose`` (B, 4) into (B, tau, ``out_dim``).

    Only the filled rows are computed (memories are mostly empty early in episodes); empty rows are zeros.
    """

    def __init__(self, out_dim: int = 32, hidden_dim: int = 16) -> None:
        super().__init__()
        self.hidden = nn.Linear(RELATIVE_MEMORY_SIZE, hidden_dim)
        self.out = nn.Linear(hidden_dim, out_dim)

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor) -> th.Tensor:
        filled = mask > 0
        rows = relative_memory(memory[filled], pose.unsqueeze(1).expand(-1, memory.shape[1], -1)[filled])
        t_hat = memory.new_zeros((*memory.shape[:2], self.out.out_features))
        return t_hat.index_put((filled,), th.relu(self.out(th.relu(self.hidden(rows)))))
