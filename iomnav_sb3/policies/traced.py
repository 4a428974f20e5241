"""Forward-only steps of a policy run as ONNX graphs by onnxruntime: the policy's own step code, recorded
by ``torch.onnx.export`` (its TorchScript-based tracer), then run by onnxruntime's CPU executor.

At rollout and ``predict`` batch sizes (1-16 rows) a step is a couple of hundred small operations, and
most of its time is dispatch around them: onnxruntime runs the recorded graph with less of it than
PyTorch's eager mode or TorchScript's interpreter. A method's first :data:`TRACE_AFTER` calls are eager (a
recording costs 0.1-0.4 s, the first of a process about 1 s more); then it is recorded with its
parameters as constants (the fastest graph, where onnxruntime folds and pre-packs them), and where they
change after that (an optimizer step or ``load_state_dict``, seen by the tensors' version counters), it
is recorded once more with them as the graph's first inputs, fed at every call as views of the live
tensors (slower, but never stale: training rollouts, DAgger rounds). The batch axis is left free, so one
recording serves every batch size; the recording call checks the graph against the eager step at its
batch size and at one more row, and a step the exporter cannot record, or whose graph disagrees, stays
eager (with a warning).

A recording holds one path through the code, so a recorded method must take only branches fixed by its
inputs' shapes other than the batch size and by the policy's configuration (no ``len(batch)`` in shapes:
``flatten(1)``, not ``reshape(len(x), -1)``): the callers record forward-only steps of one row per
sequence, where that holds (NTMA trims rows only where gradients are computed). Checks that raise on bad
values are branches too: a recorded step's caller checks its logits and reruns the eager step when they
are not finite, so the eager code raises its own message. The graph's results equal the eager step's to
float32 rounding (about 1e-6), not bit for bit.
"""

from __future__ import annotations

import io
import warnings
import weakref
from collections.abc import Iterator
from typing import Any

import onnxruntime
import torch as th
from torch import nn

TRACE_AFTER = 50  # eager calls of a method (all batch sizes together) before it is recorded
AGREEMENT = 1e-4  # the largest difference from the eager step a recording may show at its check


class TracedStep:
    """``module.<name>`` recorded by ``torch.onnx.export`` on ``inputs`` (without gradients) and run by
    onnxruntime.

    :param module: the module whose method it runs.
    :param name: the method's name.
    :param inputs: example inputs: tensors and dicts of tensors, batch first, and tuples (nested) of LSTM
        states (layers, batch, hidden); the batch axis is left free in the graph.
    :param live: the module's parameters and buffers as the graph's first inputs, read at every call;
        otherwise constants of the graph (:attr:`current` says whether they still hold).
    """

    def __init__(self, module: nn.Module, name: str, inputs: tuple[Any, ...], live: bool = False) -> None:
        self.live = live
        self.input_layout = _layout(inputs)
        self.output_layout = _layout(getattr(module, name)(*inputs))
        leaves = _leaves(inputs)
        names = [f"input_{index}" for index in range(len(leaves))]
        outputs = [f"output_{index}" for index in range(_count(self.output_layout))]
        graph = io.BytesIO()
        with warnings.catch_warnings(), th.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on shape-fixed branches, the exporter's deprecation
            th.onnx.export(
                _Step(module, name, self.input_layout, self.output_layout),
                tuple(leaves),
                graph,
                dynamo=False,
                export_params=not live,
                do_constant_folding=not live,  # folding would turn live parameters into new inputs (transposes)
                input_names=names,
                output_names=outputs,
                dynamic_axes={
                    **dict(zip(names, _batch_axes(self.input_layout), strict=True)),
                    **dict(zip(outputs, _batch_axes(self.output_layout), strict=True)),
                },
            )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = th.get_num_threads()
        options.log_severity_level = 3  # errors only
        self.session = onnxruntime.InferenceSession(graph.getvalue(), options, providers=["CPUExecutionProvider"])
        graph_inputs = {each.name for each in self.session.get_inputs()}
        self.used = [(n, index) for index, n in enumerate(names) if n in graph_inputs]  # unused ones are dropped
        self.tensors = [*module.parameters(), *module.buffers()]
        self.versions = [tensor._version for tensor in self.tensors]
        named = {**dict(module.named_parameters()), **dict(module.named_buffers())}
        prefix = f"{_Step.MODULE}."
        self.parameters = {  # views of the live tensors: what they hold at each call is what the graph reads
            n: named[n[len(prefix) :]].detach().numpy() for n in graph_inputs if n.startswith(prefix)
        }

    @property
    def current(self) -> bool:
        """Whether the graph computes with the module's parameters as they are now."""
        return self.live or [tensor._version for tensor in self.tensors] == self.versions

    def __call__(self, *inputs: Any) -> Any:
        leaves = _leaves(inputs)
        feed = {**self.parameters, **{n: leaves[index].numpy() for n, index in self.used}}
        outputs = iter(th.from_numpy(each) for each in self.session.run(None, feed))
        return _rebuild(self.output_layout, outputs)


class _Step(nn.Module):
    """``module.<name>`` with flat tensors in and out (what the exporter records)."""

    MODULE = "module"  # the attribute holding the module: the prefix of its parameters' graph inputs

    def __init__(self, module: nn.Module, name: str, input_layout: Layout, output_layout: Layout) -> None:
        super().__init__()
        self.module, self.name, self.input_layout, self.output_layout = module, name, input_layout, output_layout
        self.train(module.training)  # the exporter restores this mode on the whole tree after recording

    def forward(self, *leaves: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(_leaves(getattr(self.module, self.name)(*_rebuild(self.input_layout, iter(leaves)))))


# A step's inputs or outputs, as a template: None for a tensor, the sorted keys of a dict of tensors, a
# tuple of templates for a tuple (of LSTM states, or of the step's inputs or outputs at the top level).
Layout = None | list[str] | tuple[Any, ...]


def _layout(item: Any) -> Layout:
    if isinstance(item, th.Tensor):
        return None
    if isinstance(item, dict):
        return sorted(item)
    return tuple(_layout(each) for each in item)


def _leaves(item: Any) -> list[th.Tensor]:
    """The tensors of ``item`` in its layout's order (a dict's by sorted key, whatever its own order)."""
    if isinstance(item, th.Tensor):
        return [item]
    if isinstance(item, dict):
        return [item[key] for key in sorted(item)]
    return [leaf for each in item for leaf in _leaves(each)]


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


# per module: method -> its recording (None: it stays eager), or the count of its eager calls so far
_TRACES: weakref.WeakKeyDictionary[nn.Module, dict[str, TracedStep | int | None]] = weakref.WeakKeyDictionary()


def traced_call(module: nn.Module, name: str, *inputs: Any) -> Any:
    """``module.<name>(*inputs)``: eagerly for the method's first :data:`TRACE_AFTER` calls, then by its
    :class:`TracedStep`, recorded at the next call (with live parameters where they changed under an earlier
    recording) and checked there against the eager step; a step that cannot be recorded, or whose check
    fails, stays eager."""
    traces = _TRACES.setdefault(module, {})
    trace = traces.get(name, 0)
    if isinstance(trace, TracedStep) and trace.current:
        return trace(*inputs)
    if trace is None or isinstance(trace, int) and trace < TRACE_AFTER:
        traces[name] = None if trace is None else trace + 1
        return getattr(module, name)(*inputs)
    traces[name] = None
    try:
        recorded = TracedStep(module, name, inputs, live=isinstance(trace, TracedStep))
        _check(recorded, getattr(module, name), inputs)
    except Exception as error:  # noqa: BLE001 - any failure leaves the eager step, which is always right
        warnings.warn(f"{type(module).__name__}.{name} runs eagerly: recording it failed ({error}).", stacklevel=3)
        return getattr(module, name)(*inputs)
    traces[name] = recorded
    return recorded(*inputs)


def forget(module: nn.Module) -> None:
    """Drop ``module``'s recordings and call counts: its next steps run as a fresh module's (eager for
    :data:`TRACE_AFTER` calls, then recorded from its parameters as they are then). A computation that must
    give the same bits whatever the process ran before it (a DAgger round, resumed or not) starts with it."""
    _TRACES.pop(module, None)


def _check(recorded: TracedStep, eager: Any, inputs: tuple[Any, ...]) -> None:
    """Raise where ``recorded`` differs from ``eager`` by more than :data:`AGREEMENT` on ``inputs`` or on them
    with their first row once more (another batch size)."""
    axes = [next(iter(each)) for each in _batch_axes(recorded.input_layout)]
    leaves = [th.cat((leaf, leaf.narrow(axis, 0, 1)), axis) for leaf, axis in zip(_leaves(inputs), axes, strict=True)]
    for each in (inputs, _rebuild(recorded.input_layout, iter(leaves))):
        for ours, expected in zip(_leaves(recorded(*each)), _leaves(eager(*each)), strict=True):
            if ours.shape != expected.shape or not th.allclose(ours, expected, rtol=0, atol=AGREEMENT):
                raise ValueError(f"its graph differs from the eager step at shape {tuple(expected.shape)}")
