"""IOM encoders: M_t from the implicit obstacle map.

Two encodings of the IOM (``iom`` rows ``[8 world-heading codes, x, z]``, ``iom_mask``, ``pose``; ours also
reads where the agent is on it: ``heading`` and ``iom_current``), registered as the extractor's
``obstacle_memory`` options ``"iom"`` and ``"iom_paper"``:

* :class:`EgocentricIOMEncoder` (``"iom"``, our default): every row in the agent's frame (codes
  rotated so that code 0 is the current heading, positions as forward/lateral offsets), pooled by an
  attention over the filled rows that does not depend on their order, and the current cell's rotated
  codes given as they are, so "blocked ahead" is one input away.
* :class:`IOMEncoder` (``"iom_paper"``, eqs. 4-5 of the paper): world-frame codes, per-row Linear + ReLU,
  then a Linear across the row *slots* + ReLU.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from iomnav_sb3.constants import IOM_CODES, IOM_POSITION, NUM_HEADINGS
from iomnav_sb3.policies import geometry
from iomnav_sb3.policies.layers import masked_scores, softmax
from iomnav_sb3.policies.parts import IOM_KEYS, ExtractorPart

EGOCENTRIC_IOM_KEYS = (*IOM_KEYS, "heading", "iom_current")  # what the egocentric encoder reads


class IOMEncoder(ExtractorPart):
    """The paper's M_t: per-row Linear(10 -> ``out_dim``) + ReLU on rows with positions relative to the
    current position, then Linear(e -> 1, no bias) across rows + ReLU.

    Empty rows (``mask`` 0) get zero weight across rows, so an empty map gives exactly zeros.

    :param rows: e, rows of the IOM.
    :param row_size: values per row.
    :param out_dim: size of M_t.
    """

    keys = IOM_KEYS

    def __init__(self, rows: int, row_size: int = 10, out_dim: int = 32) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.row_layer = nn.Linear(row_size, out_dim)
        self.across_rows = nn.Linear(rows, 1, bias=False)

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> IOMEncoder:
        return cls(*observation_space["iom"].shape, **kwargs)

    def forward(self, iom: th.Tensor, mask: th.Tensor, pose: th.Tensor) -> th.Tensor:
        rows = th.relu(self.row_layer(geometry.relative_iom(iom, pose)))  # (B, e, out_dim)
        return th.relu(((self.across_rows.weight * mask)[..., None] * rows).sum(1))


class EgocentricIOMEncoder(ExtractorPart):
    """M_t = cat(attention-pooled row embedding (``embed_dim``), the current cell's rotated codes (8)).

    Each filled row becomes [its 8 codes rotated to the agent's heading, forward and lateral offset of
    its cell from the agent (m)], embedded by Linear + ReLU; a Linear score per row, softmax over the
    filled rows, weights the embeddings (so rotating the world together with the agent, or reordering
    the rows, leaves M_t unchanged). The rotated codes of the agent's cell (the env's ``iom_current`` row;
    zeros if it has none) come last: index 0 tells whether the heading ahead is known to be blocked (-1)
    or passable (+1).

    :param embed_dim: size of the pooled row embedding.
    """

    keys = EGOCENTRIC_IOM_KEYS

    def __init__(self, embed_dim: int = 32) -> None:
        super().__init__()
        self.out_dim = embed_dim + NUM_HEADINGS
        self.row_layer = nn.Linear(NUM_HEADINGS + 2, embed_dim)
        self.score = nn.Linear(embed_dim, 1)

    def forward(
        self, iom: th.Tensor, mask: th.Tensor, pose: th.Tensor, heading: th.Tensor, current: th.Tensor
    ) -> th.Tensor:
        codes, offsets = egocentric_rows(iom, pose, heading)
        embedded = th.relu(self.row_layer(th.cat((codes, offsets), -1)))  # (B, e, embed_dim)
        scores = masked_scores(self.score(embedded)[..., 0], mask)
        weights = softmax(scores, -1) * mask  # an empty map: zeros
        pooled = (weights[..., None] * embedded).sum(1)
        return th.cat((pooled, (current[..., None] * codes).sum(1)), -1)


def egocentric_rows(iom: th.Tensor, pose: th.Tensor, heading: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """IOM rows in the agent's frame: codes (B, e, 8) rotated so that code k is the heading k steps of
    45 degrees clockwise from the agent's (``heading``, one-hot (B, 8)), and (forward, lateral) offsets
    (B, e, 2) of each row's cell; forward is (sin yaw, cos yaw) in (x, z) (yaw 0 faces +z, yaw 90 faces +x).
    """
    yaw = pose[..., 2:3]  # (B, 1); ``...`` where ``:`` would add a slice to a traced step
    index = heading.argmax(-1, keepdim=True)  # (B, 1)
    order = (index + th.arange(NUM_HEADINGS, device=iom.device)) % NUM_HEADINGS  # (B, 8)
    codes = iom[..., IOM_CODES].gather(-1, order.unsqueeze(1).expand(-1, iom.shape[1], -1))
    sin, cos = th.sin(yaw), th.cos(yaw)
    rotation = th.cat((sin, cos, cos, -sin), -1).view(-1, 2, 2)  # (dx, dz) @ rotation = (forward, lateral)
    return codes, th.bmm(iom[..., IOM_POSITION] - pose[..., None, :2], rotation)  # lateral: positive to the right
