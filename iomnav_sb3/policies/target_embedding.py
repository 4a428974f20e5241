"""T-hat: target-memory rows, relative to the current pose, through Linear(11->16)+ReLU, Linear(16->32)+ReLU."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.geometry import RELATIVE_MEMORY_SIZE, relative_memory


class TargetEmbedding(nn.Module):
    """Embed the target-memory rows (B, tau, 9) given ``pose`` (B, 4) into (B, tau, ``out_dim``).

    Every row is computed (cheaper on CPU than gathering the filled rows, which needs a data-dependent
    shape); with a 0/1 ``mask`` the empty rows (their contents must be finite) are then zeroed.

    :param out_dim: size of a row's embedding.
    :param hidden_dim: size of the hidden layer.
    """

    def __init__(self, out_dim: int = 32, hidden_dim: int = 16) -> None:
        super().__init__()
        self.hidden = nn.Linear(RELATIVE_MEMORY_SIZE, hidden_dim)
        self.out = nn.Linear(hidden_dim, out_dim)

    def forward(self, memory: th.Tensor, pose: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
        rows = th.relu(self.out(th.relu(self.hidden(relative_memory(memory, pose.unsqueeze(1))))))
        return rows if mask is None else rows * mask[..., None]
