"""DOA-style weighted object embedding: detections weighted by a learned target-to-category attention."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from iomnav_sb3.policies.parts import ExtractorPart


class ObjectAttention(ExtractorPart):
    """Embed the best detection per category and weight the categories by the goal.

    Each of the ``num_categories`` rows (bbox, confidence, is_target) is embedded (``embed_dim``, ReLU)
    and weighted by ``softmax_c(A[goal, c])``, a learned target-to-category relation (DOA's directed
    object attention graph). The weighted rows are flattened and projected to ``out_dim`` (ReLU).

    :param num_categories: target categories (rows of ``objects``).
    :param row_size: values per row.
    :param out_dim: size of the embedding.
    :param embed_dim: size of each row's embedding.
    """

    keys = ("objects", "goal")

    def __init__(self, num_categories: int, row_size: int, out_dim: int = 64, embed_dim: int = 16) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.embed = nn.Linear(row_size, embed_dim)
        self.relation = nn.Parameter(th.zeros(num_categories, num_categories))
        self.project = nn.Linear(num_categories * embed_dim, out_dim)

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> ObjectAttention:
        return cls(observation_space["goal"].shape[0], observation_space["objects"].shape[1], **kwargs)

    def weights(self, goal: th.Tensor) -> th.Tensor:
        """Category weights (B, num_categories) for the one-hot ``goal``."""
        return th.softmax(goal @ self.relation, -1)

    def forward(self, objects: th.Tensor, goal: th.Tensor) -> th.Tensor:
        rows = th.relu(self.embed(objects)) * self.weights(goal)[..., None]
        return th.relu(self.project(rows.flatten(1)))  # flatten, as in image.py
