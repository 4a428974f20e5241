"""Forward-only steps of a policy run by ``torch.jit.trace``: the policy's own step code, recorded once per
method and batch size, then replayed by TorchScript's interpreter.

At rollout and ``predict`` batch sizes (1-16 rows) a step is a few hundred small operations and most of its
time is Python and dispatch around them; the trace dispatches the same operations with far less of it
(measured on 2 shared CPU cores: ``predict`` at batch 1 about 2.5x faster). Recording a trace and its first
optimised runs cost about as much as 500-1,000 eager steps (~0.5-1.4 s here), so a step is traced only
after :data:`TRACE_AFTER` eager calls with that method and batch size: a short run (a 200-episode
evaluation) never pays for a trace, a long one (training rollouts, DAgger rounds, a robot's episodes)
pays once. The trace reads the policy's parameter tensors themselves, so optimizer steps and
``load_state_dict`` (both in place) reach it.

A trace holds one path through the code, so a traced method must take only branches fixed by its inputs'
shapes and the policy's configuration: the callers trace forward-only steps of one row per sequence, where
that holds (NTMA trims rows only where gradients are computed). Checks that raise on bad values are
branches too: a traced step's caller checks its logits and reruns the eager step when they are not finite,
so the eager code raises its own message.

``torch.jit.trace`` is deprecated in favour of ``torch.compile`` in torch 2.13 (its warning is silenced
here); ``torch.compile`` needs a C++ compiler and tens of seconds per shape on this CPU, more than an
evaluation takes.
"""

from __future__ import annotations

import warnings
import weakref
from typing import Any

import torch as th
from torch import nn

TRACE_AFTER = 1000  # eager calls of a (method, batch size) before its trace is recorded
# per module: (method, batch size) -> its trace, or the count of its eager calls so far
_TRACES: weakref.WeakKeyDictionary[nn.Module, dict[tuple[str, int], th.jit.ScriptModule | int]] = (
    weakref.WeakKeyDictionary()
)


class _Method(nn.Module):
    """``module.<name>`` as a module's ``forward``, the form ``torch.jit.trace`` records parameters in."""

    def __init__(self, module: nn.Module, name: str) -> None:
        super().__init__()
        self.module, self.name = module, name

    def forward(self, *inputs: Any) -> Any:
        return getattr(self.module, self.name)(*inputs)


def traced_call(module: nn.Module, name: str, batch: int, *inputs: Any) -> Any:
    """``module.<name>(*inputs)`` (tensors, tuples and dicts of tensors): eagerly for the first
    :data:`TRACE_AFTER` calls with this ``batch`` size, then by its trace (recorded without gradients)."""
    traces = _TRACES.setdefault(module, {})
    trace = traces.get((name, batch), 0)
    if isinstance(trace, int):
        if trace < TRACE_AFTER:
            traces[name, batch] = trace + 1
            return getattr(module, name)(*inputs)
        with warnings.catch_warnings(), th.no_grad():
            warnings.simplefilter("ignore", th.jit.TracerWarning)  # the shape-fixed branches it warns about
            warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 points to torch.compile (see above)
            trace = th.jit.trace(_Method(module, name), inputs, check_trace=False, strict=False)
        traces[name, batch] = trace
    return trace(*inputs)
