"""Array operations for the two evaluations of the policy modules: torch tensors (training, any device) and
numpy arrays (CPU inference, where numpy's cheaper calls make a rollout step about twice as fast).

A module's ``forward`` writes its maths once, with ``ops = array_ops(x)`` for what the two libraries spell
differently and with what they share: operators (``@`` included), slicing, ``reshape``, ``swapaxes``,
positional ``sum``/``any``/``cumsum``/``argmax``. The numpy evaluation reads the parameters through
zero-copy views of their storage, so it sees every update (optimizer steps, ``load_state_dict``, writes
through ``.data``); a view is made again when a parameter gets new storage (``param.data = ...``, ``.to()``).
"""

from __future__ import annotations

import functools
import weakref
from typing import TypeAlias

import numpy as np
import torch as th
from torch import nn

Array: TypeAlias = th.Tensor | np.ndarray
LstmStates: TypeAlias = tuple[Array, Array]  # hidden and cell states, (n_layers, batch, hidden) each


class TorchOps:
    """The operations on torch tensors."""

    relu, tanh, sin, cos = th.relu, th.tanh, th.sin, th.cos

    @staticmethod
    def param(parameter: nn.Parameter) -> th.Tensor:
        return parameter

    @staticmethod
    def linear(inputs: th.Tensor, layer: nn.Linear) -> th.Tensor:
        return nn.functional.linear(inputs, layer.weight, layer.bias)

    @staticmethod
    def cat(arrays: tuple[th.Tensor, ...] | list[th.Tensor], axis: int = -1) -> th.Tensor:
        return th.cat(arrays, dim=axis)

    @staticmethod
    def softmax(inputs: th.Tensor, axis: int = -1) -> th.Tensor:
        """Softmax along ``axis``; along a short one on CPU, computed along the first axis (see ``_SHORT_AXIS``)."""
        if _short_axis_on_cpu(inputs, axis):
            return th.softmax(inputs.movedim(axis, 0), dim=0).movedim(0, axis)
        return th.softmax(inputs, dim=axis)

    @staticmethod
    def weighted_sum(weights: th.Tensor, rows: th.Tensor) -> th.Tensor:
        """``sum_r weights[b, r] * rows[b, r]``: (B, R) and (B, R, D) to (B, D). A product and a sum: with
        autograd on CPU, several times cheaper than a bmm of (1, R) rows, whose backward is an outer product."""
        return (weights[..., None] * rows).sum(1)

    @staticmethod
    def log_softmax(inputs: th.Tensor) -> th.Tensor:
        """Log-softmax over the last axis (along the first where it is short, as :meth:`softmax`)."""
        if _short_axis_on_cpu(inputs, -1):
            return th.log_softmax(inputs.movedim(-1, 0), dim=0).movedim(0, -1)
        return th.log_softmax(inputs, dim=-1)

    @staticmethod
    def take_last(values: th.Tensor, indices: th.Tensor) -> th.Tensor:
        """``values[i, indices[i]]`` for each row i: (B, n) and (B,) to (B,)."""
        return values.gather(-1, indices.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def exponential_like(like: th.Tensor) -> th.Tensor:
        """Draws of Exp(1) in ``like``'s shape, from torch's generator (in row-major order, whatever
        ``like``'s strides)."""
        return th.empty(like.shape, dtype=like.dtype, device=like.device).exponential_()

    @staticmethod
    def amax(inputs: th.Tensor, axis: int) -> th.Tensor:
        """Maximum along ``axis``, which is kept (size 1)."""
        return inputs.amax(dim=axis, keepdim=True)

    @staticmethod
    def clamp_min(inputs: th.Tensor, value: float) -> th.Tensor:
        return inputs.clamp(min=value)

    @staticmethod
    def arange(start: int, stop: int, like: th.Tensor) -> th.Tensor:
        return th.arange(start, stop, device=like.device)

    @staticmethod
    def zeros(shape: tuple[int, ...], like: th.Tensor) -> th.Tensor:
        return like.new_zeros(shape)

    @staticmethod
    def flatnonzero(flags: th.Tensor) -> th.Tensor:
        """Indices of the true entries of a 1-D ``flags``."""
        return flags.nonzero()[:, 0]

    @staticmethod
    def put_rows(values: th.Tensor, indices: th.Tensor, size: int) -> th.Tensor:
        """``values`` (n, ...) at rows ``indices`` of zeros of ``size`` rows."""
        return values.new_zeros((size, *values.shape[1:])).index_copy(0, indices, values)

    @staticmethod
    def lstm_step(inputs: th.Tensor, states: LstmStates, lstm: nn.LSTM) -> tuple[th.Tensor, LstmStates]:
        """One time step of ``lstm`` (inputs: (batch, input_size)) with ``th.lstm_cell``, layer by layer: the
        same result as calling ``lstm``, several times cheaper on CPU."""
        hidden, cell = [], []
        for layer, weights in enumerate(lstm.all_weights):
            h, c = th.lstm_cell(inputs, (states[0][layer], states[1][layer]), *weights)
            hidden.append(h)
            cell.append(c)
            inputs = h
        if len(hidden) == 1:  # unsqueeze: cheaper than stacking one tensor
            return inputs, (hidden[0].unsqueeze(0), cell[0].unsqueeze(0))
        return inputs, (th.stack(hidden), th.stack(cell))


class NumpyOps:
    """The same operations on float32 numpy arrays, with the parameters of CPU modules."""

    tanh, sin, cos = np.tanh, np.sin, np.cos

    @staticmethod
    def relu(inputs: np.ndarray) -> np.ndarray:
        return np.maximum(inputs, 0)

    @staticmethod
    def param(parameter: nn.Parameter) -> np.ndarray:
        """A view of ``parameter``'s storage (no copy), kept while the storage stays the same."""
        key, pointer = id(parameter), parameter.data_ptr()
        entry = _VIEWS.get(key)
        if entry is None or entry[0]() is not parameter or entry[1] != pointer:
            entry = _VIEWS[key] = (weakref.ref(parameter, lambda _: _VIEWS.pop(key, None)), pointer, parameter.detach().numpy())
        return entry[2]

    @staticmethod
    def linear(inputs: np.ndarray, layer: nn.Linear) -> np.ndarray:
        """``layer`` on the last axis; a stack of rows goes through one 2-D product (numpy loops over the
        leading axes of a stacked one)."""
        parameters = layer._parameters  # what layer.weight reads, without Module.__getattr__
        weight, bias = NumpyOps.param(parameters["weight"]).T, parameters["bias"]
        if inputs.ndim == 2:
            outputs = inputs @ weight
        else:
            outputs = (inputs.reshape(-1, inputs.shape[-1]) @ weight).reshape((*inputs.shape[:-1], -1))
        if bias is not None:
            outputs += NumpyOps.param(bias)
        return outputs

    @staticmethod
    def cat(arrays: tuple[np.ndarray, ...] | list[np.ndarray], axis: int = -1) -> np.ndarray:
        return np.concatenate(arrays, axis=axis)

    @staticmethod
    def softmax(inputs: np.ndarray, axis: int = -1) -> np.ndarray:
        exp = np.exp(inputs - inputs.max(axis=axis, keepdims=True))
        exp /= exp.sum(axis=axis, keepdims=True)
        return exp

    @staticmethod
    def weighted_sum(weights: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """As :meth:`TorchOps.weighted_sum`; a stacked matmul, several times cheaper in numpy than broadcasting."""
        return (weights[:, None, :] @ rows)[:, 0]

    @staticmethod
    def log_softmax(inputs: np.ndarray) -> np.ndarray:
        shifted = inputs - inputs.max(axis=-1, keepdims=True)
        return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))

    @staticmethod
    def take_last(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
        return np.take_along_axis(values, indices[:, None], -1)[:, 0]

    @staticmethod
    def exponential_like(like: np.ndarray) -> np.ndarray:
        """The same draws as :meth:`TorchOps.exponential_like` (torch's generator), as an array."""
        return th.empty(like.shape, dtype=th.float32).exponential_().numpy()

    @staticmethod
    def amax(inputs: np.ndarray, axis: int) -> np.ndarray:
        return inputs.max(axis=axis, keepdims=True)

    @staticmethod
    def clamp_min(inputs: np.ndarray, value: float) -> np.ndarray:
        return np.maximum(inputs, value)

    @staticmethod
    def arange(start: int, stop: int, like: np.ndarray) -> np.ndarray:
        return np.arange(start, stop)

    @staticmethod
    def zeros(shape: tuple[int, ...], like: np.ndarray) -> np.ndarray:
        return np.zeros(shape, like.dtype)

    flatnonzero = staticmethod(np.flatnonzero)

    @staticmethod
    def put_rows(values: np.ndarray, indices: np.ndarray, size: int) -> np.ndarray:
        rows = np.zeros((size, *values.shape[1:]), values.dtype)
        rows[indices] = values
        return rows

    @staticmethod
    def lstm_step(inputs: np.ndarray, states: LstmStates, lstm: nn.LSTM) -> tuple[np.ndarray, LstmStates]:
        """One time step of ``lstm``: PyTorch's LSTM equations (gates i, f, g, o), layer by layer, with one
        tanh for all gates (sigmoid(x) = (tanh(x / 2) + 1) / 2)."""
        size, hidden, cell = lstm.hidden_size, [], []
        scale = _gate_scale(size)
        for layer, weights in enumerate(lstm.all_weights):
            w_ih, w_hh, *biases = (NumpyOps.param(weight) for weight in weights)
            gates = (w_ih @ inputs.T + w_hh @ states[0][layer].T).T  # ~2x faster than inputs @ w_ih.T here
            for bias in biases:
                gates += bias
            activations = np.tanh(gates * scale)
            sigmoids = activations * 0.5 + 0.5
            c = sigmoids[:, size:2 * size] * states[1][layer] + sigmoids[:, :size] * activations[:, 2 * size:3 * size]
            inputs = sigmoids[:, 3 * size:] * np.tanh(c)
            hidden.append(inputs)
            cell.append(c)
        if len(hidden) == 1:  # a new axis: cheaper than stacking one array
            return inputs, (hidden[0][None], cell[0][None])
        return inputs, (np.stack(hidden), np.stack(cell))


@functools.cache
def _gate_scale(size: int) -> np.ndarray:
    """Factors of the LSTM gates before :meth:`NumpyOps.lstm_step`'s tanh: 1/2 for i, f, o (a sigmoid), 1 for g."""
    return np.repeat(np.array([0.5, 0.5, 1.0, 0.5], np.float32), size)


Ops: TypeAlias = type[TorchOps] | type[NumpyOps]
# PyTorch's CPU softmax kernels vectorise along the reduced axis when it is the last one, and are several
# times slower when it is shorter than a vector register (16 floats); along the first axis they vectorise
# across the others. Measured here, forward + backward: (256, 4, 3) 137 -> 59 us, (1200, 5) 227 -> 81 us.
_SHORT_AXIS = 16
# id(parameter) -> (weak reference to it, its storage address, a numpy view of it); dropped with the parameter
_VIEWS: dict[int, tuple[weakref.ref, int, np.ndarray]] = {}


def _short_axis_on_cpu(inputs: th.Tensor, axis: int) -> bool:
    """Whether a softmax of ``inputs`` along ``axis`` is faster computed along the first axis (see _SHORT_AXIS)."""
    return inputs.shape[axis] < _SHORT_AXIS and inputs.ndim > 1 and inputs.device.type == "cpu"


def array_ops(array: Array) -> Ops:
    """The operations for ``array``'s library."""
    return NumpyOps if isinstance(array, np.ndarray) else TorchOps
