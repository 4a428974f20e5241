"""Memory rows made relative to the agent's current pose (shared by the memory encoders).

Conventions follow the observation spec: ``iom`` rows are ``[8 heading codes, x, z]``; ``target_memory``
rows are ``[x1, y1, x2, y2, confidence, x, z, yaw, pitch]``; ``pose`` is ``[x, z, yaw, pitch]``.
"""

from __future__ import annotations

from iomnav_sb3.policies.arrays import Array, array_ops

NUM_CODES = 8  # heading codes at the front of an IOM row
RELATIVE_MEMORY_SIZE = 11  # bbox (4), confidence, dx, dz, sin/cos dyaw, sin/cos dpitch
# Memory rows in a batch (samples x rows) above which the memory encoders leave out the rows empty in every
# sample (and NTMA the samples with no filled row), which give zeros and zero gradients: finding them costs
# ~10 small operations.
TRIM_ABOVE = 1024


def iom_row_mask(iom: Array) -> Array:
    """Filled rows of ``iom`` (B, e, 10) as a bool mask (B, e).

    Filled rows are compact at the front. Row 0 is the start position and always filled (it may be all
    zeros: position (0, 0), nothing known yet), so row ``r`` is filled iff ``r == 0`` or some row at or
    after ``r`` holds a non-zero value. This also keeps an all-zero row in the middle (a revisited
    origin) filled.
    """
    ops = array_ops(iom)
    rank = ops.arange(1, iom.shape[1] + 1, iom)
    return rank <= ops.clamp_min(ops.amax((iom != 0).any(-1) * rank, -1), 1)


def rows_in_use(filled: Array) -> int:
    """1 + the index of the last row filled in any sample of the boolean ``filled`` (B, rows); at least 1."""
    return int(filled.any(0).cumsum(0).argmax()) + 1


def relative_iom(iom: Array, pose: Array) -> Array:
    """IOM rows with positions relative to the current position."""
    return array_ops(iom).cat((iom[..., :NUM_CODES], iom[..., NUM_CODES:] - pose[:, None, :2]), -1)


def relative_memory(rows: Array, poses: Array) -> Array:
    """Target-memory rows (..., 9) with the agent's current pose (..., 4; broadcast against the rows) as
    (..., 11): detection, dx, dz, sin/cos of the yaw and pitch offsets."""
    angles = rows[..., 7:] - poses[..., 2:]  # a contiguous tensor: sin and cos of a strided one are ~50x slower
    ops = array_ops(rows)
    return ops.cat((rows[..., :5], rows[..., 5:7] - poses[..., :2], ops.sin(angles), ops.cos(angles)), -1)
