"""IOM encoder (paper eqs. 4-5): per-row Linear(10->32) + ReLU, then Linear(e->1) + ReLU across rows."""

from __future__ import annotations

import torch as th
from torch import nn

from iomnav_sb3.policies.geometry import relative_iom


class IOMEncoder(nn.Module):
    """M_t from ``iom`` (B, e, 10) with positions made relative to the current pose.

    Empty rows (their contents must be finite) are zeroed after the row layer and the row-mixing layer
    has no bias, so empty rows contribute nothing and an empty map gives exactly zeros.
    """

    def __init__(self, rows: int, row_size: int = 10, out_dim: int = 32) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.row_layer = nn.Linear(row_size, out_dim)
        self.across_rows = nn.Linear(rows, 1, bias=False)

    def forward(self, iom: th.Tensor, pose: th.Tensor, mask: th.Tensor) -> th.Tensor:
        y1 = th.relu(self.row_layer(relative_iom(iom, pose))) * mask.unsqueeze(-1)
        return th.relu(self.across_rows(y1.transpose(1, 2)).squeeze(-1))
