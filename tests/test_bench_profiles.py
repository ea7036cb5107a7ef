"""The benches' profile tables: what they print is what the profiler measured for the ranges and ops named."""
from __future__ import annotations

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from dgbev_warp.bench.host_overhead import profile_calls
from dgbev_warp.bench.timing import sync_sites
from dgbev_warp.bench.train_throughput import phase_table


def test_phase_table_lists_the_step_and_detector_ranges_per_step():
    x = torch.rand(64, 64)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(4):
            with record_function("step/forward+loss"):
                with record_function("detector/plan"):
                    x @ x
            with record_function("other/range"):
                x + x
    ka = prof.key_averages()
    text = phase_table(ka, 4)
    body = text.splitlines()[1:]
    rows = {line.split()[0]: float(line.split()[1]) for line in body}
    assert len(body) == len(rows)  # one row per range
    assert all(line.split()[3] == "-" for line in body)  # no GPU timeline on the CPU
    assert set(rows) == {"step/forward+loss", "detector/plan"}  # other ranges are not phases
    fwd = next(e for e in ka if e.key == "step/forward+loss")
    assert rows["step/forward+loss"] == round(fwd.cpu_time_total / 4 / 1e3, 2)  # host ms per step
    assert rows["step/forward+loss"] >= rows["detector/plan"]  # the inner range is part of the outer


def test_profile_calls_names_the_ops_a_call_spends_its_host_time_in():
    x = torch.rand(32, 32)
    text = profile_calls(lambda: torch.mm(x, x), torch.device("cpu"), calls=10)
    lines = text.splitlines()
    assert lines[0].startswith("profile of 10 calls")
    mm = [line for line in lines[1:] if line.split()[-1] == "aten::mm"]
    assert len(mm) == 1 and mm[0].split()[1] == "1.0x"  # one aten::mm per call
    assert not any("host syncs" in line for line in lines)  # the sync census is CUDA's


def test_sync_sites_is_empty_on_the_cpu_without_calling_the_function():
    calls = []
    assert sync_sites(lambda: calls.append(1), torch.device("cpu"), calls=3) == {}
    assert calls == []  # nothing synchronises on the CPU: the census does not run the function there


def test_backward_breakdown_times_the_body_where_it_runs_and_restores_the_program():
    import time as _time

    from dgbev_warp.bench.host_overhead import backward_breakdown

    class Prog:  # a program whose backward body sleeps 2 ms: the breakdown must put that time inside the body
        def backward_of(self, *args):
            _time.sleep(0.002)
            return None

    prog = Prog()
    seen = []

    class Op(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x * 2

        @staticmethod
        def backward(ctx, g):
            seen.append(prog.backward_of(g))
            return g * 2

    x = torch.rand(3, requires_grad=True)
    text = backward_breakdown(lambda: torch.autograd.grad(Op.apply(x), x, torch.ones(3)), prog, torch.device("cpu"),
                              calls=5)
    values = [float(line.split()[-1]) for line in text.splitlines()[1:]]
    assert len(values) == 4
    body, direct = values[1], values[3]
    assert 2000 <= body < 20000 and 2000 <= direct < 20000  # the sleep, in µs, inside autograd and outside
    assert values[0] < 2000 and values[2] < 2000  # the forward and the hand-back do not hold the sleep
    assert "backward_of" not in vars(prog)  # the timing wrapper is gone afterwards
    assert len(seen) == 25  # 20 warm-up calls and 5 timed ones went through the wrapped body


def test_backward_breakdown_refuses_a_program_the_call_does_not_use():
    """A program looked up under another key than the op's (``cuda`` against ``cuda:0``) is never entered by the
    call: the breakdown says so instead of failing on an empty list of marks."""
    import pytest

    from dgbev_warp.bench.host_overhead import backward_breakdown

    class Prog:
        def backward_of(self, *args):
            return None

    x = torch.rand(3, requires_grad=True)
    with pytest.raises(RuntimeError, match="not the program the call uses"):
        backward_breakdown(lambda: torch.autograd.grad((x * 2).sum(), x), Prog(), torch.device("cpu"), calls=3)


def test_autograd_floors_run_each_piece_where_it_says():
    from dgbev_warp.bench.host_overhead import autograd_floors

    d, f = torch.rand(2, requires_grad=True), torch.rand(3, requires_grad=True)
    g = torch.rand(1, 4, 2, 2)
    launches, timed = [], []

    def timeit(fn, calls):
        before = len(launches)
        fn()
        timed.append(len(launches) - before)
        return 7.0

    text = autograd_floors(d, f, g, lambda: launches.append(torch.is_grad_enabled()), timeit)
    lines = text.splitlines()
    assert lines[0].startswith("autograd floors") and len(lines) == 6
    assert [line.split(":")[0].strip() for line in lines[1:]] == [
        "plain", "output channels_last", "one torch launch in the backward", "one Warp launch in the backward",
        "one Warp launch in the forward"]
    assert all(line.endswith(": 7.0") for line in lines[1:])
    assert timed == [0, 0, 0, 1, 1]  # one launch per call, in the two cases that name it
    assert launches == [False, False]  # inside autograd.Function's forward and backward grad mode is off
