"""``dgbev_warp.graph_modes`` on its own: what ``traced()`` says in eager mode, inside ``torch.jit.trace`` and
inside ``torch.compile``; ``jit_trace_paused`` keeps a block's ops out of a trace (and is a no-op elsewhere); and
``alert_not_deterministic`` follows ``torch.use_deterministic_algorithms`` as torch's own ops do."""
import os
import warnings

import pytest
import torch

from dgbev_warp.graph_modes import alert_not_deterministic, jit_trace_paused, traced


def test_traced_says_when_a_graph_records_the_call():
    seen = []

    def fn(x):
        seen.append(traced())
        return x + 1

    fn(torch.zeros(2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.trace(fn, (torch.zeros(2),), check_trace=False)
    assert seen == [False, True]


@pytest.mark.skipif("MUTANT_UNDER_TEST" in os.environ,
                    reason="mutmut's trampolines (a ContextVar lookup) cannot be traced with fullgraph=True")
def test_traced_is_true_inside_torch_compile():
    seen = []

    def fn(x):
        seen.append(traced())
        return x + 1

    torch.compile(fn, backend="eager", fullgraph=True)(torch.zeros(3))
    assert seen == [True]


def test_jit_trace_paused_keeps_the_block_out_of_the_graph():
    def fn(x):
        with jit_trace_paused():
            hidden = (x * 3).sum()  # run, not recorded: a constant of the trace
        return x + hidden

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        traced_fn = torch.jit.trace(fn, (torch.ones(2),), check_trace=False)
    graph = str(traced_fn.graph)
    assert "aten::mul" not in graph and "aten::sum" not in graph and "aten::add" in graph
    assert torch.equal(traced_fn(torch.zeros(2)), torch.full((2,), 6.0))  # the trace-time sum, 6, kept
    with jit_trace_paused():  # outside a trace: nothing to pause
        assert torch.equal(fn(torch.zeros(2)), torch.zeros(2))


def test_alert_not_deterministic_follows_torch_settings():
    was, warn_only = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        torch.use_deterministic_algorithms(False)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            alert_not_deterministic("op X", "do Y")  # nothing asked: nothing said
        torch.use_deterministic_algorithms(True)
        with pytest.raises(RuntimeError, match=r"^op X does not have a deterministic implementation, but "
                                               r"torch.use_deterministic_algorithms\(True\) is set: do Y, or pass "
                                               r"warn_only=True$"):
            alert_not_deterministic("op X", "do Y")
        torch.use_deterministic_algorithms(True, warn_only=True)
        with pytest.warns(UserWarning, match=r"^op X does not have a deterministic implementation"):
            alert_not_deterministic("op X", "do Y")
    finally:
        torch.use_deterministic_algorithms(was, warn_only=warn_only)
