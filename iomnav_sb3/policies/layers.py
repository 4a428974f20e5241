"""Layers evaluated without ``nn.Module`` call overhead (~5 us a call: much of a batch-1 forward pass), on
torch tensors or numpy arrays (see :mod:`iomnav_sb3.policies.arrays`)."""

from __future__ import annotations

from torch import nn

from iomnav_sb3.policies.arrays import Array, array_ops


def dense(layer: nn.Linear, inputs: Array) -> Array:
    """``layer(inputs)`` without the module call."""
    return array_ops(inputs).linear(inputs, layer)


def supports_arrays(net: nn.Sequential) -> bool:
    """Whether :func:`sequential` evaluates every layer of ``net`` itself (so also on numpy arrays)."""
    return all(type(layer) in (nn.Linear, nn.ReLU, nn.Tanh) for layer in net)


def sequential(net: nn.Sequential, inputs: Array) -> Array:
    """``net(inputs)`` with its Linear, ReLU and Tanh layers evaluated without module calls (others are called)."""
    ops = array_ops(inputs)
    activations = {nn.ReLU: ops.relu, nn.Tanh: ops.tanh}
    for layer in net:
        inputs = dense(layer, inputs) if type(layer) is nn.Linear else activations.get(type(layer), layer)(inputs)
    return inputs


class ReluMLP(nn.Sequential):
    """Linear, ReLU, Linear, ReLU: an ``nn.Sequential`` (its parameters keep their names), evaluated
    with :func:`dense`."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim), nn.ReLU())

    def forward(self, inputs: Array) -> Array:
        first, _, second, _ = self._modules.values()
        relu = array_ops(inputs).relu
        return relu(dense(second, relu(dense(first, inputs))))  # type: ignore[arg-type]
