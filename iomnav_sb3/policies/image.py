"""Image embedding: the backend's image feature (any shape, flattened), Linear + ReLU."""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

from iomnav_sb3.policies.layers import dense


class ImageEncoder(nn.Module):
    """Flatten ``image`` of shape ``image_shape`` and embed it to ``out_dim`` (Linear + ReLU)."""

    def __init__(self, image_shape: tuple[int, ...], out_dim: int = 64) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.linear = nn.Linear(int(np.prod(image_shape)), out_dim)

    def forward(self, image: th.Tensor) -> th.Tensor:
        return th.relu(dense(self.linear, image.flatten(1)))
