"""Grid-map ablation: the IOM's trial-and-error data rasterised into an egocentric grid, then a CNN."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.constants import GRID_SIZE, HEADING_STEPS, IOM_CODES, IOM_POSITION
from iomnav_sb3.policies.geometry import relative_iom
from iomnav_sb3.policies.parts import IOM_KEYS, ExtractorPart


class GridMapEncoder(ExtractorPart):
    """A ``size`` x ``size`` grid of ``cell`` metre cells, centred on the agent and world-aligned.

    Each filled IOM row adds free-space evidence (channel 0) to its own cell and to the neighbour cell of
    every passable heading, and obstacle evidence (channel 1) to the neighbour cell of every impassable
    heading; cells outside the grid are dropped. A three-layer strided CNN embeds the grid.
    """

    keys = IOM_KEYS

    def __init__(self, size: int = 40, cell: float = GRID_SIZE, out_dim: int = 32) -> None:
        super().__init__()
        self.size, self.cell, self.out_dim = size, cell, out_dim
        self.register_buffer("steps", th.tensor(((0, 0), *HEADING_STEPS), dtype=th.float32), persistent=False)
        side = (size + 7) // 8
        self.cnn = nn.Sequential(
            nn.Conv2d(2, 8, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(8, 16, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 16, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(16 * side * side, out_dim),
            nn.ReLU(),
        )

    def rasterise(self, iom: th.Tensor, mask: th.Tensor, pose: th.Tensor) -> th.Tensor:
        """Evidence counts (B, 2, size, size); row index is z (forward at yaw 0), column index is x."""
        rows = relative_iom(iom, pose) * mask.unsqueeze(-1)  # empty rows: zeros
        cells = th.round(rows[..., IOM_POSITION] / self.cell).unsqueeze(2) + self.steps + self.size // 2
        inside = ((cells >= 0) & (cells < self.size)).all(dim=-1)
        index = (cells[..., 1] * self.size + cells[..., 0]).long().clamp(0, self.size**2 - 1).flatten(1)
        codes = rows[..., IOM_CODES]
        free = th.cat((mask.unsqueeze(-1).float(), (codes > 0).float()), dim=-1)
        blocked = th.cat((th.zeros_like(free[..., :1]), (codes < 0).float()), dim=-1)
        evidence = th.stack((free, blocked), dim=1) * inside.unsqueeze(1)
        grid = th.zeros(iom.shape[0], 2, self.size**2, dtype=iom.dtype, device=iom.device)
        grid.scatter_add_(2, index.unsqueeze(1).expand(-1, 2, -1), evidence.flatten(2))
        return grid.view(-1, 2, self.size, self.size)

    def forward(self, iom: th.Tensor, mask: th.Tensor, pose: th.Tensor) -> th.Tensor:
        return self.cnn(self.rasterise(iom, mask, pose))
