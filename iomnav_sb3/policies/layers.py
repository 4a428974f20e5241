"""Small layers and kernels shared by the policy modules."""

from __future__ import annotations

import math

import torch as th
from torch import nn

# PyTorch's CPU softmax kernels vectorise along the reduced axis when it is the last one, and are several
# times slower when it is shorter than a vector register (16 floats); along the first axis they vectorise
# across the others. Measured here, forward + backward: (256, 4, 3) 137 -> 59 us, (1200, 5) 227 -> 81 us.
_SHORT_AXIS = 16
# 1 as a float32 tensor, for the constants of a traced step's arithmetic: a Python float there is recorded as
# a float64 constant that every call of the trace casts to float32 (four more operations each); a 0-dim tensor
# also combines with tensors on any device. The same values as with the Python float.
ONE = th.tensor(1.0)
# added, times -1, to the attention scores of empty slots: finite, so an empty memory stays NaN-free; a float32
# exactly, so one th.add(..., alpha=) gives scores + (mask - 1) * MASKED_SCORE
MASKED_SCORE = 1e9


def softmax(inputs: th.Tensor, dim: int = -1) -> th.Tensor:
    """``th.softmax(inputs, dim)``; along a short axis on CPU, computed along the first axis (same values)."""
    if _short_axis_on_cpu(inputs, dim):
        dim %= inputs.ndim  # a non-negative axis: the ONNX exporter records a negative one as an invalid Transpose
        return th.softmax(inputs.movedim(dim, 0), dim=0).movedim(0, dim)
    return th.softmax(inputs, dim=dim)


def log_softmax(inputs: th.Tensor) -> th.Tensor:
    """``th.log_softmax(inputs, -1)``, along the first axis where the last is short (as :func:`softmax`)."""
    if _short_axis_on_cpu(inputs, -1):
        last = inputs.ndim - 1  # non-negative, as in softmax
        return th.log_softmax(inputs.movedim(last, 0), dim=0).movedim(0, last)
    return th.log_softmax(inputs, dim=-1)


def masked_scores(scores: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """``scores`` with ``MASKED_SCORE`` subtracted where ``mask`` (0 or 1, broadcast to them) is 0, in one
    operation.

    :param scores: attention scores.
    :param mask: 1 for a filled slot, 0 for an empty one.
    """
    return th.add(scores, mask - ONE, alpha=MASKED_SCORE)


def finite(inputs: th.Tensor) -> bool:
    """Whether ``inputs`` holds no NaN or infinity, by one reduction (a sum that overflows counts as not
    finite): ``math.isfinite`` of the sum's value, measured here at a quarter of ``bool(th.isfinite(sum))``."""
    return math.isfinite(inputs.sum().item())


def _short_axis_on_cpu(inputs: th.Tensor, dim: int) -> bool:
    return inputs.shape[dim] < _SHORT_AXIS and inputs.ndim > 1 and inputs.device.type == "cpu"


def lstm_step(
    inputs: th.Tensor, states: tuple[th.Tensor, th.Tensor], lstm: nn.LSTM
) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
    """One time step of ``lstm`` (inputs: (batch, input_size)) with ``th.lstm_cell``, layer by layer: the
    same result as calling ``lstm`` on a length-1 sequence, several times cheaper on CPU (no projections,
    no dropout)."""
    hidden, cell = [], []
    for layer, weights in enumerate(lstm.all_weights):
        h, c = th.lstm_cell(inputs, (states[0][layer], states[1][layer]), *weights)
        hidden.append(h)
        cell.append(c)
        inputs = h
    if len(hidden) == 1:  # a view of the one layer's states (stack would copy them: one operation each)
        return inputs, (hidden[0].unsqueeze(0), cell[0].unsqueeze(0))
    return inputs, (th.stack(hidden), th.stack(cell))


class ReluMLP(nn.Sequential):
    """Linear, ReLU, Linear, ReLU."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim), nn.ReLU())
