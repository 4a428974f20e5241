"""T-hat: target-memory rows, relative to the current pose, through Linear(11->16)+ReLU, Linear(16->32)+ReLU."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.geometry import RELATIVE_MEMORY_SIZE, relative_memory


class TargetEmbedding(nn.Module):
    """Embed the filled target-memory rows (B, tau, 9) given ``pose`` (B, 4) into (B, tau, ``out_dim``).

    Every row is computed, then empty rows (their contents must be finite) are zeroed by the 0/1 ``mask``:
    cheaper on CPU than gathering the filled rows, which needs a data-dependent shape.
    """

    def __init__(self, out_dim: int = 32, hidden_dim: int = 16) -> None:
        super().__init__()
        self.hidden = nn.Linear(RELATIVE_MEMORY_SIZE, hidden_dim)
        self.out = nn.Linear(hidden_dim, out_dim)

    def forward(self, memory: th.Tensor, mask: th.Tensor, pose: th.Tensor) -> th.Tensor:
        rows = relative_memory(memory, pose.unsqueeze(1))
        return th.relu(self.out(th.relu(self.hidden(rows)))) * mask.unsqueeze(-1)
