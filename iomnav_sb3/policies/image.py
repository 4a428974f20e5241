"""Image embedding: the backend's image feature (any shape, flattened), Linear + ReLU."""

from __future__ import annotations

import numpy as np
from torch import nn

from iomnav_sb3.policies.arrays import Array, array_ops
from iomnav_sb3.policies.layers import dense


class ImageEncoder(nn.Module):
    """Flatten ``image`` of shape ``image_shape`` and embed it to ``out_dim`` (Linear + ReLU)."""

    numpy_inference = True  # forward also takes numpy arrays

    def __init__(self, image_shape: tuple[int, ...], out_dim: int = 64) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.linear = nn.Linear(int(np.prod(image_shape)), out_dim)

    def forward(self, image: Array) -> Array:
        return array_ops(image).relu(dense(self.linear, image.reshape(len(image), -1)))
