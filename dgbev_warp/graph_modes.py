"""The mode a call of an op runs in, beyond eager: recorded into a graph (``torch.compile``/``torch.export``,
``torch.jit.trace``), with a ``torch.jit.trace`` paused, or under ``torch.use_deterministic_algorithms``."""
from __future__ import annotations

import contextlib
import warnings

import torch

__all__ = ["traced", "exporting", "jit_trace_paused", "alert_not_deterministic"]


def traced() -> bool:
    """True while the call is being recorded into a graph: traced by ``torch.compile``/``torch.export`` (dynamo) or
    by ``torch.jit.trace`` (and so by ``torch.onnx.export``'s TorchScript exporter). A Warp launch made directly
    there is not in the graph: the graph would replay its trace-time result as a constant. The ops then go through
    their ``torch.library`` custom ops, which the graph records."""
    return torch.compiler.is_compiling() or torch.jit.is_tracing()


def exporting() -> bool:
    """True while a non-strict ``torch.export`` runs the call's Python (under fake tensors, outside dynamo). Not asked
    inside dynamo (``torch.compile`` or a strict export, where the ops' Python is a graph break): before torch 2.14
    dynamo answers ``torch.compiler.is_exporting()`` with True under ``torch.compile`` too (pytorch/pytorch#176347)."""
    return torch.compiler.is_exporting() and not torch.compiler.is_dynamo_compiling()


@contextlib.contextmanager
def jit_trace_paused():
    """Inside ``torch.jit.trace``: the torch ops of the block are run, not recorded (an op's checks on the trace-time
    inputs, a plan's validation and derived arrays, which the trace then holds as constants). Elsewhere a no-op."""
    state = torch._C._get_tracing_state()
    if state is None:
        yield
        return
    torch._C._set_tracing_state(None)
    try:
        yield
    finally:
        torch._C._set_tracing_state(state)


def alert_not_deterministic(what: str, instead: str) -> None:
    """What torch's own ops do for a path whose results may vary between runs (float atomic adds on CUDA) while
    ``torch.use_deterministic_algorithms(True)`` is set: raise a ``RuntimeError``, or warn with ``warn_only=True``
    (``instead``: what the user can do)."""
    if torch.are_deterministic_algorithms_enabled():
        message = (f"{what} does not have a deterministic implementation, but torch.use_deterministic_algorithms(True) "
                   f"is set: {instead}, or pass warn_only=True")
        if torch.is_deterministic_algorithms_warn_only_enabled():
            warnings.warn(message, UserWarning, stacklevel=3)
        else:
            raise RuntimeError(message)
