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
~65 ms. Every call passes the tensors the module held when it was recorded, so optimizer steps and
``load_state_dict`` (both in place) reach it.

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

    def __call__(self, *inputs: Any) -> Any:
        with th.jit.optimized_execution(False):  # as recorded (see the module's docstring)
            return self.trace(self.tensors, *inputs)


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
