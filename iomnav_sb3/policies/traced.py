"""Forward-only steps of a policy run as ONNX graphs by onnxruntime: the policy's own step code, recorded
once by ``torch.onnx.export`` (its TorchScript-based tracer), then run by onnxruntime's CPU executor with
the weights of the moment folded in.

At ``predict`` batch sizes (1-16 rows: one decision, or one step of an evaluation's or a DAgger collection's
envs) a step is about 140 small operations, and most of its time is dispatch around them. onnxruntime runs the graph with less of it, most of all where the weights are
constants of the graph, which it folds and pre-packs: measured in one process on 2 shared cores, a batch-1
decision took 0.38 ms so, 0.64 ms with the weights fed as inputs at every call, 1.1 ms as a
``torch.jit.trace`` (what this module used before) and 2.2 ms eagerly. RecurrentPPO's rollout steps are not
recorded (``IOMLstmPolicy.forward`` says why).

How a method goes:

* its first :data:`TRACE_AFTER` calls are eager (the recording, once per policy and method, costs ~0.35 s, the
  first of a process ~0.5 s with the imports of onnx and onnxruntime);
* then it is recorded, with a free batch axis (one graph for every batch size) and the weights as named
  inputs (``keep_initializers_as_inputs``: otherwise the exporter merges weights of equal values into one,
  as the zero-initialised biases of one shape are until training makes them differ);
* each call runs a session of that graph with the weights as they were when the session was made, as long as
  they have not changed since: changes are seen by the tensors' version counters (``load_state_dict`` and
  other in-place writes) and by a count of the process's optimizer steps (fused Adam, this package's default,
  leaves the version counters alone); a session also runs with the torch thread count it was made with, so a
  change of that count counts too. A changed method makes a new session (~35 ms) at its next call, or,
  where the last session served fewer than :data:`TRACE_AFTER` calls (weights changing at every few steps),
  once the weights have held for that many eager calls. Writes through ``.data`` are seen by neither: after
  them call :func:`forget`;
* each new graph is checked against the eager step at its call's batch and at one row more, each new
  session at its call; a method that cannot be recorded, or whose check fails, stays eager (with a warning);
* a caller that holds numpy arrays (``predict``) may skip the tensors: :func:`current_recording` gives the
  recording where its session is current, and :meth:`TracedStep.run_arrays` runs it on arrays.

A recording holds one path through the code, so a recorded method must take only branches fixed by its
inputs' shapes other than the batch size and by the policy's configuration (no ``len(batch)`` in shapes:
``flatten(1)``, not ``reshape(len(x), -1)``): the callers record forward-only steps of one row per
sequence, where that holds (NTMA trims rows only where gradients are computed). Checks that raise on bad
values are branches too: a recorded step's caller checks its logits and reruns the eager step when they are
not finite, so the eager code raises its own message. The graph's results equal the eager step's to float32
rounding (about 1e-6), not bit for bit.
"""

from __future__ import annotations

import io
import warnings
import weakref
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

TRACE_AFTER = 50  # eager calls of a method before it is recorded (and after fast-changing weights)
AGREEMENT = 1e-4  # the largest difference from the eager step (absolute, and relative) a check allows

_optimizer_steps = 0  # optimizer steps taken in this process, of any optimizer


def _count_optimizer_step(*_: Any) -> None:
    global _optimizer_steps
    _optimizer_steps += 1


register_optimizer_step_post_hook(_count_optimizer_step)

# A step's inputs or outputs, as a template: None for a tensor, the sorted keys of a dict of tensors, a
# tuple of templates for a tuple (of LSTM states, or of the step's inputs or outputs at the top level).
Layout = None | list[str] | tuple[Any, ...]


class TracedStep:
    """``module.<name>`` recorded by ``torch.onnx.export`` on ``inputs`` and run by onnxruntime, with the
    module's weights as they are at :meth:`bake`.

    :param module: the module whose method it runs.
    :param name: the method's name.
    :param inputs: example inputs: tensors and dicts of tensors, batch first, and tuples (nested) of LSTM
        states (layers, batch, hidden); the batch axis is left free in the graph.
    """

    PREFIX = "module."  # the graph inputs of the weights: PREFIX + the name in ``module.state_dict()``

    def __init__(self, module: nn.Module, name: str, inputs: tuple[Any, ...]) -> None:
        import onnx  # the exporter's own import; both cost ~0.5 s, so only where a step is recorded

        self.input_layout = _layout(inputs)
        self.output_layout = _layout(getattr(module, name)(*inputs))
        self.dtypes = [_numpy_dtype(leaf) for leaf in _leaves(self.input_layout, inputs)]
        names = [f"input_{index}" for index in range(len(self.dtypes))]
        outputs = [f"output_{index}" for index in range(_count(self.output_layout))]
        graph = io.BytesIO()
        with warnings.catch_warnings(), th.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on shape-fixed branches, the exporter's deprecation
            th.onnx.export(
                _Step(module, name, self.input_layout, self.output_layout),
                # clones: inference tensors cannot be recorded outside inference mode
                tuple(leaf.clone() for leaf in _leaves(self.input_layout, inputs)),
                graph,
                dynamo=False,
                export_params=False,
                keep_initializers_as_inputs=True,  # each weight its own input, whatever its value
                do_constant_folding=False,  # folding would turn weights into new inputs (transposes)
                input_names=names,
                output_names=outputs,
                dynamic_axes={
                    **dict(zip(names, _batch_axes(self.input_layout), strict=True)),
                    **dict(zip(outputs, _batch_axes(self.output_layout), strict=True)),
                },
            )
        self.graph = onnx.load_from_string(graph.getvalue())
        named = {**dict(module.named_parameters()), **dict(module.named_buffers())}
        graph_inputs = [each.name for each in self.graph.graph.input]
        self.weights = {n: named[n[len(self.PREFIX) :]] for n in graph_inputs if n.startswith(self.PREFIX)}
        self.used = [(n, index) for index, n in enumerate(names) if n in graph_inputs]  # unused ones are dropped
        self.tensors = list(named.values())
        self.session: Any = None
        self.key: tuple[int, int, list[int]] | None = None

    def state_key(self) -> tuple[int, int, list[int]]:
        """What a session depends on besides the graph: :func:`_state_key` of the module's tensors."""
        return _state_key(self.tensors)

    @property
    def current(self) -> bool:
        """Whether the session computes with the module's weights as they are now."""
        return self.session is not None and self.state_key() == self.key

    def bake(self) -> None:
        """Make the session, with the module's weights as they are now as the graph's constants."""
        import onnx
        import onnxruntime
        from onnx import numpy_helper

        graph = onnx.ModelProto()
        graph.CopyFrom(self.graph)
        data = [each for each in graph.graph.input if each.name not in self.weights]
        del graph.graph.input[:]
        graph.graph.input.extend(data)
        graph.graph.initializer.extend(
            numpy_helper.from_array(tensor.detach().cpu().numpy(), n) for n, tensor in self.weights.items()
        )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = th.get_num_threads()
        options.log_severity_level = 3  # errors only
        self.key = self.state_key()
        self.session = onnxruntime.InferenceSession(
            graph.SerializeToString(), options, providers=["CPUExecutionProvider"]
        )

    def __call__(self, *inputs: Any) -> Any:
        leaves = [leaf.numpy() for leaf in _leaves(self.input_layout, inputs)]
        return _rebuild(self.output_layout, iter([th.from_numpy(each) for each in self._run(leaves)]))

    def run_arrays(self, *inputs: Any) -> Any:
        """As a call, with numpy arrays in place of the tensors, in and out (no tensors made: the cheaper
        way for a caller that holds arrays)."""
        return _rebuild(self.output_layout, iter(self._run(_leaves(self.input_layout, inputs))))

    def _run(self, leaves: list[np.ndarray]) -> list[np.ndarray]:
        feed = {n: np.ascontiguousarray(leaves[index], self.dtypes[index]) for n, index in self.used}
        return self.session.run(None, feed)

    def check(self, eager: Any, inputs: tuple[Any, ...], other_batch: bool = False) -> None:
        """Raise where this step differs from ``eager`` by more than :data:`AGREEMENT` on ``inputs`` (and, with
        ``other_batch``, on them with their first row once more)."""
        cases = [inputs]
        if other_batch:
            axes = [next(iter(each)) for each in _batch_axes(self.input_layout)]
            leaves = _leaves(self.input_layout, inputs)
            grown = [th.cat((leaf, leaf.narrow(axis, 0, 1)), axis) for leaf, axis in zip(leaves, axes, strict=True)]
            cases.append(_rebuild(self.input_layout, iter(grown)))
        for each in cases:
            recorded, expected = (_leaves(self.output_layout, out) for out in (self(*each), eager(*each)))
            for ours, theirs in zip(recorded, expected, strict=True):
                if ours.shape != theirs.shape or not th.allclose(ours, theirs, rtol=AGREEMENT, atol=AGREEMENT):
                    raise ValueError(f"its graph differs from the eager step at shape {tuple(theirs.shape)}")


class _Step(nn.Module):
    """``module.<name>`` with flat tensors in and out (what the exporter records)."""

    def __init__(self, module: nn.Module, name: str, input_layout: Layout, output_layout: Layout) -> None:
        super().__init__()
        self.module, self.name, self.input_layout, self.output_layout = module, name, input_layout, output_layout
        self.train(module.training)  # the exporter restores this mode on the whole tree after recording

    def forward(self, *leaves: th.Tensor) -> tuple[th.Tensor, ...]:
        outputs = getattr(self.module, self.name)(*_rebuild(self.input_layout, iter(leaves)))
        return tuple(_leaves(self.output_layout, outputs))


def _numpy_dtype(tensor: th.Tensor) -> np.dtype:
    return th.empty(0, dtype=tensor.dtype).numpy().dtype


def _layout(item: Any) -> Layout:
    if isinstance(item, th.Tensor):
        return None
    if isinstance(item, dict):
        return sorted(item)
    return tuple(_layout(each) for each in item)


def _leaves(layout: Layout, item: Any) -> list[th.Tensor]:
    """The tensors of ``item`` in ``layout``'s order (a dict's by the layout's keys: keys it lacks are left out)."""
    if layout is None:
        return [item]
    if isinstance(layout, list):
        return [item[key] for key in layout]
    return [leaf for part, each in zip(layout, item, strict=True) for leaf in _leaves(part, each)]


def _rebuild(layout: Layout, leaves: Iterator[th.Tensor]) -> Any:
    if layout is None:
        return next(leaves)
    if isinstance(layout, list):
        return {key: next(leaves) for key in layout}
    return tuple(_rebuild(each, leaves) for each in layout)


def _count(layout: Layout) -> int:
    return 1 if layout is None else len(layout) if isinstance(layout, list) else sum(map(_count, layout))


def _batch_axes(layout: Layout) -> list[dict[int, str]]:
    """The free batch axis of each leaf of a step's inputs or outputs (a tuple of them, or one): the first of
    a tensor or a dict's tensors, the second of the LSTM states in a tuple."""
    items = layout if isinstance(layout, tuple) else (layout,)
    return [{int(isinstance(each, tuple)): "batch"} for each in items for _ in range(_count(each))]


class _Method:
    """One method's recording and the calls that decide when it runs (see the module's docstring)."""

    def __init__(self) -> None:
        self.recorded: TracedStep | None = None
        self.failed = False  # recording or checking failed: eager from now on
        self.key: Any = None  # the state key at the last eager call
        self.steady = 0  # eager calls since the weights last changed
        self.served = 0  # calls the current session has served
        self.wait: int | None = None  # eager calls at the same weights before a session; None: TRACE_AFTER

    def serving(self) -> TracedStep | None:
        """The recording, counted as serving a call, where its session computes with the weights as they are
        now; None otherwise."""
        recorded = self.recorded
        if recorded is None or not recorded.current:
            return None
        self.served += 1
        return recorded

    def __call__(self, module: nn.Module, name: str, inputs: tuple[Any, ...]) -> Any:
        serving = self.serving()
        if serving is not None:
            return serving(*inputs)
        recorded = self.recorded
        eager = getattr(module, name)
        if recorded is not None and recorded.session is not None:  # stale: the weights changed under it
            self.wait = 0 if self.served >= TRACE_AFTER else None
            recorded.session = None
        key = recorded.state_key() if recorded is not None else _state_key([*module.parameters(), *module.buffers()])
        if key != self.key:
            self.key, self.steady = key, 0
        self.steady += 1
        if self.failed or self.steady <= (TRACE_AFTER if self.wait is None else self.wait):
            return eager(*inputs)
        try:
            if recorded is None:
                recorded = TracedStep(module, name, inputs)
            recorded.bake()
            recorded.check(eager, inputs, other_batch=self.recorded is None)
        except Exception as error:  # noqa: BLE001 - any failure leaves the eager step, which is always right
            self.failed = True
            if recorded is not None:
                recorded.session = None
            warnings.warn(f"{type(module).__name__}.{name} runs eagerly: recording it failed ({error}).", stacklevel=4)
            return eager(*inputs)
        self.recorded, self.served = recorded, 1
        return recorded(*inputs)

    def forget(self) -> None:
        """Back to a fresh method's calls (the recording, which does not depend on the weights, is kept)."""
        if self.recorded is not None:
            self.recorded.session = None
        self.key, self.steady, self.served, self.wait = None, 0, 0, None


def _state_key(tensors: list[th.Tensor]) -> tuple[int, int, list[int]]:
    """What changes whenever a session of weights ``tensors`` must be remade: the torch thread count (a session
    runs with the count it was made with), the process's optimizer steps and the tensors' version counters."""
    return th.get_num_threads(), _optimizer_steps, [tensor._version for tensor in tensors]


# per module: method name -> its recording and call counts
_TRACES: weakref.WeakKeyDictionary[nn.Module, dict[str, _Method]] = weakref.WeakKeyDictionary()


def traced_call(module: nn.Module, name: str, *inputs: Any) -> Any:
    """``module.<name>(*inputs)`` (tensors, tuples and dicts of tensors, batch first; no gradients): eagerly, or
    by its :class:`TracedStep`, as the module's docstring says."""
    methods = _TRACES.setdefault(module, {})
    method = methods.get(name)
    if method is None:
        method = methods[name] = _Method()
    return method(module, name, inputs)


def current_recording(module: nn.Module, name: str) -> TracedStep | None:
    """``module.<name>``'s recording where its session computes with the weights as they are now (the call
    the caller makes with it, by :meth:`TracedStep.run_arrays`, counts as one of the method's calls); None
    where :func:`traced_call` must take the call (to record, to make a session, or to run eagerly)."""
    method = _TRACES.get(module, {}).get(name)
    return None if method is None else method.serving()


def forget(module: nn.Module) -> None:
    """Make ``module``'s next steps run as a fresh module's: eager for :data:`TRACE_AFTER` calls, then by a
    session made from its weights as they are then. A computation that must give the same bits whatever the
    process ran before it (a DAgger collection, resumed or not), or that follows writes through ``.data``,
    starts with it."""
    for method in _TRACES.get(module, {}).values():
        method.forget()
