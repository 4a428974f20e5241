"""Layers evaluated without ``nn.Module`` call overhead (~5 us a call: much of a batch-1 forward pass)."""

from __future__ import annotations

import torch as th
from torch import nn


_ACTIVATIONS = {nn.ReLU: th.relu, nn.Tanh: th.tanh}


def dense(layer: nn.Linear, inputs: th.Tensor) -> th.Tensor:
    """``layer(inputs)`` without the module call."""
    return nn.functional.linear(inputs, layer.weight, layer.bias)


def sequential(net: nn.Sequential, inputs: th.Tensor) -> th.Tensor:
    """``net(inputs)`` with its Linear, ReLU and Tanh layers evaluated without module calls (others are called)."""
    for layer in net:
        inputs = dense(layer, inputs) if type(layer) is nn.Linear else _ACTIVATIONS.get(type(layer), layer)(inputs)
    return inputs


class ReluMLP(nn.Sequential):
    """Linear, ReLU, Linear, ReLU: an ``nn.Sequential`` (its parameters keep their names), evaluated
    with :func:`dense`."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim), nn.ReLU())

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        first, _, second, _ = self._modules.values()
        return th.relu(dense(second, th.relu(dense(first, inputs))))  # type: ignore[arg-type]
