"""Forward-only steps of a policy run by ``torch.jit.trace``: the policy's own step code, recorded once per
method and batch size, then replayed by TorchScript's interpreter.

At rollout and ``predict`` batch sizes (1-16 rows) a step is a few hundred small operations and most of its
time is Python and dispatch around them; the trace dispatches the same operations with far less of it
(measured on 2 shared CPU cores: ``predict`` at batch 1 about 2x faster). The step is recorded as a function
whose first input is the list of the module's parameters and buffers (the tracer maps each tensor it meets
in that list to the input, not to a constant), not as a traced copy of the module tree: recording takes
~25 ms instead of ~150-300 ms. A method's first :data:`TRACE_AFTER` calls, at any batch size, are eager (a
recording costs about as much as 40 of them, and every traced call saves 0.5-0.8 ms); after them each batch
size's trace is recorded at its first call (a step called that often at one batch size, by a rollout, an
evaluation or ``predict``, is called often at the others too), then always runs as recorded: TorchScript's
optimising (profiling) executor ran these steps no faster (decision steps at batch 1 and 16, rollout steps
at batch 8: 1.00 of the recorded run's time, median of 30 paired rounds) and its first two runs cost
~65 ms. A trace runs with the module's parameters and buffers put in as constants, and every operation on
them alone (weight products, reshapes, transposes) computed once (:func:`with_constant_tensors`, as
``torch.jit.freeze`` does; measured here: the batch-1 decision step's trace has 133 operations instead of
142, the same results bit for bit, and ``predict`` at batch 1 was 1.14-1.19x faster in two runs of
``benchmarks/speed.py``); it is made again whenever one of those tensors was changed in place (their
version counters: optimizer steps and ``load_state_dict``), at ~4 ms, once per update for a rollout's
batch size and never during an evaluation.

A trace holds one path through the code, so a traced method must take only branches fixed by its inputs'
shapes and the policy's configuration: the callers trace forward-only steps of one row per sequence, where
that holds (NTMA trims rows only where gradients are computed). Checks that raise on bad values are
branches too: a traced step's caller checks its logits and reruns the eager step when they are not finite,
so the eager code raises its own message.

``torch.jit.trace`` is deprecated in favour of ``torch.compile`` in torch 2.13 (its warning is silenced
here); ``torch.compile`` needs a C++ compiler and over a minute for this step on this CPU, and its compiled
step was no faster at batch 1.
"""

from __future__ import annotations

import warnings
import weakref
from typing import Any

import torch as th
from torch import nn

TRACE_AFTER = 50  # eager calls of a method (all batch sizes together) before its traces are recorded


class TracedStep:
    """``module.<name>`` recorded by ``torch.jit.trace`` on ``inputs`` (without gradients), the module's
    parameters and buffers as the trace's first input.

    :param module: the module whose method it runs.
    :param name: the method's name.
    :param inputs: example inputs (tensors, tuples and dicts of tensors) of the shapes it will be called with.
    """

    def __init__(self, module: nn.Module, name: str, inputs: tuple[Any, ...]) -> None:
        self.tensors = [*module.parameters(), *module.buffers()]
        method = weakref.WeakMethod(getattr(module, name))  # the trace keeps ``step``: it must not keep the module

        def step(tensors: list[th.Tensor], *step_inputs: Any) -> Any:  # tensors: the inputs the method reads
            return method()(*step_inputs)

        with warnings.catch_warnings(), th.no_grad():
            warnings.simplefilter("ignore", th.jit.TracerWarning)  # the shape-fixed branches it warns about
            warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 points to torch.compile (see above)
            self.trace = th.jit.trace(step, (self.tensors, *inputs), check_trace=False, strict=False)
        self._versions: list[int] | None = None  # the tensors' versions when ``self._run`` was made
        self._run: Any = None

    def __call__(self, *inputs: Any) -> Any:
        versions = [tensor._version for tensor in self.tensors]  # an in-place change (optimizer, loading) counts
        if versions != self._versions:
            self._run, self._versions = with_constant_tensors(self.trace.graph, self.tensors), versions
        with th.jit.optimized_execution(False):  # as recorded (see the module's docstring)
            return self._run(*inputs)


def with_constant_tensors(graph: th.Graph, tensors: list[th.Tensor]) -> th.ScriptFunction:
    """A function of ``graph``'s inputs after its first, the list ``tensors``: those are put in as constants
    and every operation on them alone is computed once, here (as ``torch.jit.freeze`` does for a module's
    attributes); the same results, bit for bit.

    :param graph: a trace's graph whose first input is a list of tensors, unpacked once.
    :param tensors: the values of that list.
    """
    graph = graph.copy()
    (unpack,) = [use.user for use in next(graph.inputs()).uses()]
    for value, tensor in zip(unpack.outputs(), tensors, strict=True):
        constant = graph.insertConstant(tensor.detach())
        constant.node().moveBefore(unpack)
        value.replaceAllUsesWith(constant)
    unpack.destroy()
    graph.eraseInput(0)
    th._C._jit_pass_constant_propagation(graph)
    return th._C._create_function_from_graph("step_with_constant_tensors", graph)


# per module: (method, batch size) -> its trace; method -> the count of its eager calls so far
_TRACES: weakref.WeakKeyDictionary[nn.Module, dict[tuple[str, int] | str, TracedStep | int]] = (
    weakref.WeakKeyDictionary()
)


def traced_call(module: nn.Module, name: str, batch: int, *inputs: Any) -> Any:
    """``module.<name>(*inputs)`` (tensors, tuples and dicts of tensors): eagerly for the method's first
    :data:`TRACE_AFTER` calls (any ``batch`` size), then by the :class:`TracedStep` of this ``batch`` size."""
    traces = _TRACES.setdefault(module, {})
    trace = traces.get((name, batch))
    if trace is None:
        eager_calls = traces.get(name, 0)
        if eager_calls < TRACE_AFTER:
            traces[name] = eager_calls + 1
            return getattr(module, name)(*inputs)
        trace = traces[name, batch] = TracedStep(module, name, inputs)
    return trace(*inputs)
