"""Memory rows made relative to the agent's current pose (shared by the memory encoders).

Conventions follow the observation spec: ``iom`` rows are ``[8 heading codes, x, z]``; ``target_memory``
rows are ``[x1, y1, x2, y2, confidence, x, z, yaw, pitch]``; ``pose`` is ``[x, z, yaw, pitch]``.
"""

from __future__ import annotations

import torch as th
from torch import nn

NUM_CODES = 8  # heading codes at the front of an IOM row
RELATIVE_MEMORY_SIZE = 11  # bbox (4), confidence, dx, dz, sin/cos dyaw, sin/cos dpitch


def iom_row_mask(iom: th.Tensor) -> th.Tensor:
    """Filled rows of ``iom`` (B, e, 10) as a bool mask (B, e).

    Filled rows are compact at the front. Row 0 is the start position and always filled (it may be all
    zeros: position (0, 0), nothing known yet), so row ``r`` is filled iff ``r == 0`` or some row at or
    after ``r`` holds a non-zero value. This also keeps an all-zero row in the middle (a revisited
    origin) filled.
    """
    rank = th.arange(1, iom.shape[1] + 1, device=iom.device)
    return rank <= ((iom != 0).any(dim=-1) * rank).amax(dim=-1, keepdim=True).clamp(min=1)


def relative_iom(iom: th.Tensor, pose: th.Tensor) -> th.Tensor:
    """IOM rows with positions relative to the current position (one subtraction of the zero-padded position)."""
    return iom - nn.functional.pad(pose[:, None, :2], (NUM_CODES, 0))


def relative_memory(rows: th.Tensor, poses: th.Tensor) -> th.Tensor:
    """Target-memory rows (..., 9) with the agent's current pose (..., 4; broadcast against the rows) as
    (..., 11): detection, dx, dz, sin/cos of the yaw and pitch offsets."""
    angles = rows[..., 7:] - poses[..., 2:]  # a contiguous tensor: sin and cos of a strided one are ~50x slower
    return th.cat((rows[..., :5], rows[..., 5:7] - poses[..., :2], th.sin(angles), th.cos(angles)), dim=-1)
