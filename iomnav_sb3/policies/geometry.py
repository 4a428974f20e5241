"""Memory rows made relative to the agent's current pose (shared by the memory encoders).

Conventions follow the observation spec: ``iom`` rows are ``[8 heading codes, x, z]`` (the layout in
:mod:`iomnav_sb3.constants`); ``target_memory``
rows are ``[x1, y1, x2, y2, confidence, x, z, yaw, pitch]``; ``pose`` is ``[x, z, yaw, pitch]``.
"""

from __future__ import annotations

import torch as th

from iomnav_sb3.constants import IOM_CODES, IOM_POSITION

RELATIVE_MEMORY_SIZE = 11  # bbox (4), confidence, dx, dz, sin/cos dyaw, sin/cos dpitch


def relative_iom(iom: th.Tensor, pose: th.Tensor) -> th.Tensor:
    """IOM rows with positions relative to the current position."""
    return th.cat((iom[..., IOM_CODES], iom[..., IOM_POSITION] - pose[..., None, :2]), -1)


def relative_memory(rows: th.Tensor, poses: th.Tensor) -> th.Tensor:
    """Target-memory rows (..., 9) with the agent's current pose (..., 4; broadcast against the rows) as
    (..., 11): detection, dx, dz, sin/cos of the yaw and pitch offsets."""
    angles = rows[..., 7:] - poses[..., 2:]  # a contiguous tensor: sin and cos of a strided one are ~50x slower
    return th.cat((rows[..., :5], rows[..., 5:7] - poses[..., :2], th.sin(angles), th.cos(angles)), -1)
