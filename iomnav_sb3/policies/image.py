"""Image embedding: the backend's image feature (any shape, flattened), Linear + ReLU."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from iomnav_sb3.policies.parts import ExtractorPart


class ImageEncoder(ExtractorPart):
    """Flatten ``image`` of shape ``image_shape`` and embed it to ``out_dim`` (Linear + ReLU).

    :param image_shape: shape of one image observation.
    :param out_dim: size of the embedding.
    """

    keys = ("image",)

    def __init__(self, image_shape: tuple[int, ...], out_dim: int = 64) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.linear = nn.Linear(int(np.prod(image_shape)), out_dim)

    @classmethod
    def from_space(cls, observation_space: spaces.Dict, **kwargs: Any) -> ImageEncoder:
        return cls(observation_space["image"].shape, **kwargs)

    def forward(self, image: th.Tensor) -> th.Tensor:
        return th.relu(self.linear(image.flatten(1)))  # not reshape(len(image), -1): a recording would fix the batch
