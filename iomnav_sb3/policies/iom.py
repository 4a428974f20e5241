"""IOM encoder (paper eqs. 4-5): per-row Linear(10->32) + ReLU, then Linear(e->1) + ReLU across rows."""

from __future__ import annotations

from torch import nn

from iomnav_sb3.policies import geometry
from iomnav_sb3.policies.arrays import Array, array_ops
from iomnav_sb3.policies.layers import dense


class IOMEncoder(nn.Module):
    """M_t from ``iom`` (B, e, 10) with positions made relative to the current pose.

    Empty rows (their contents must be finite) get zero weight in the row-mixing layer, which has no
    bias, so they contribute nothing and an empty map gives exactly zeros; in a large batch the rows
    empty in every sample are left out (see :data:`~iomnav_sb3.policies.geometry.TRIM_ABOVE`).
    """

    numpy_inference = True  # forward also takes numpy arrays

    def __init__(self, rows: int, row_size: int = 10, out_dim: int = 32) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.row_layer = nn.Linear(row_size, out_dim)
        self.across_rows = nn.Linear(rows, 1, bias=False)

    def forward(self, iom: Array, pose: Array, mask: Array) -> Array:
        ops = array_ops(iom)
        weight = ops.param(self.across_rows.weight)  # (1, e)
        if mask.shape[0] * mask.shape[1] > geometry.TRIM_ABOVE:  # the rows empty in every sample need no work
            rows = geometry.rows_in_use(mask)
            iom, mask, weight = iom[:, :rows], mask[:, :rows], weight[:, :rows]
        y1 = ops.relu(dense(self.row_layer, geometry.relative_iom(iom, pose)))  # (B, e, out_dim)
        return ops.relu(ops.weighted_sum(weight * mask, y1))  # the mask folded into W
