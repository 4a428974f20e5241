"""T-hat: target-memory rows, relative to the current pose, through Linear(11->16)+ReLU, Linear(16->32)+ReLU."""

from __future__ import annotations

from torch import nn

from iomnav_sb3.policies.arrays import Array, array_ops
from iomnav_sb3.policies.geometry import RELATIVE_MEMORY_SIZE, relative_memory
from iomnav_sb3.policies.layers import dense


class TargetEmbedding(nn.Module):
    """Embed the target-memory rows (B, tau, 9) given ``pose`` (B, 4) into (B, tau, ``out_dim``).

    Every row is computed (cheaper on CPU than gathering the filled rows, which needs a data-dependent
    shape); with a 0/1 ``mask`` the empty rows (their contents must be finite) are then zeroed.
    """

    def __init__(self, out_dim: int = 32, hidden_dim: int = 16) -> None:
        super().__init__()
        self.hidden = nn.Linear(RELATIVE_MEMORY_SIZE, hidden_dim)
        self.out = nn.Linear(hidden_dim, out_dim)

    def forward(self, memory: Array, pose: Array, mask: Array | None = None) -> Array:
        relu = array_ops(memory).relu
        rows = relu(dense(self.out, relu(dense(self.hidden, relative_memory(memory, pose[:, None])))))
        return rows if mask is None else rows * mask[..., None]
