"""Image embedding: the backend's image feature (any shape, flattened) through a small MLP."""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn


class ImageEncoder(nn.Module):
    """Flatten ``image`` of shape ``image_shape`` and embed it: Linear + ReLU, twice."""

    def __init__(self, image_shape: tuple[int, ...], out_dim: int = 64, hidden_dim: int = 128) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.net = nn.Sequential(
            nn.Flatten(),
            nn.Linear(int(np.prod(image_shape)), hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, out_dim),
            nn.ReLU(),
        )

    def forward(self, image: th.Tensor) -> th.Tensor:
        return self.net(image)
