"""Memory rows made relative to the agent's current pose (shared by the memory encoders).

Conventions follow the observation spec: ``iom`` rows are ``[8 heading codes, x, z]``; ``target_memory``
rows are ``[x1, y1, x2, y2, confidence, x, z, yaw, pitch]``; ``pose`` is ``[x, z, yaw, pitch]``.
"""

from __future__ import annotations

import torch as th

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
    filled = ((iom != 0).any(dim=-1) * rank).amax(dim=-1).clamp(min=1)
    return rank <= filled.unsqueeze(-1)


def relative_iom(iom: th.Tensor, pose: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """IOM rows with positions relative to the current position; empty rows are zeros."""
    position = iom[..., NUM_CODES:] - pose[:, None, :2]
    return th.cat((iom[..., :NUM_CODES], position), dim=-1) * mask.unsqueeze(-1)


def relative_memory(rows: th.Tensor, poses: th.Tensor) -> th.Tensor:
    """Target-memory rows (..., 9), each with the agent's current pose (..., 4), as (..., 11): detection,
    dx, dz, sin/cos of the yaw and pitch offsets."""
    offset = rows[..., 5:] - poses
    angles = offset[..., 2:]
    return th.cat((rows[..., :5], offset[..., :2], th.sin(angles), th.cos(angles)), dim=-1)
