"""Layers evaluated without ``nn.Module`` call overhead (~5 us a call: much of a batch-1 forward pass)."""

from __future__ import annotations

import torch as th
from torch import nn


def dense(layer: nn.Linear, inputs: th.Tensor) -> th.Tensor:
    """``layer(inputs)`` without the module call."""
    return nn.functional.linear(inputs, layer.weight, layer.bias)


class ReluMLP(nn.Sequential):
    """Linear, ReLU, Linear, ReLU: an ``nn.Sequential`` (its parameters keep their names), evaluated
    with :func:`dense`."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim), nn.ReLU())

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        first, _, second, _ = self._modules.values()
        return th.relu(dense(second, th.relu(dense(first, inputs))))  # type: ignore[arg-type]
