"""Timing modes of an op call: latency, throughput and CUDA-graph replay.

* ``latency``: one call, then ``torch.cuda.synchronize``; the wall time of both (``time.perf_counter``), per call.
  What a caller that needs the result at once pays: host work (Python, validation, launches) plus the kernels.
* ``throughput``: ``n`` calls back to back, then one synchronize; the wall time over ``n``, per window of ``n`` calls.
  Host work overlaps the kernels of earlier calls, so this is the larger of the host and the device time per call.
* ``graph``: the call captured once into a ``torch.cuda.CUDAGraph`` (after warm-up calls on the capture stream), then
  ``n`` replays back to back and one synchronize, per window. The host work of a call is gone; what is left is the
  kernels and the graph launch.

Each returns ``median_us, p10_us, p90_us`` (over calls for latency, over windows for the others), ``iters`` (calls or
replays timed) and ``peak_extra_mb`` (CUDA: ``max_memory_allocated`` above what was allocated before; for a graph,
the capture's peak, i.e. the memory its private pool holds for one call; None on the CPU). On the CPU a call returns
when its work is done, so latency and throughput are the same measurement there.
"""
from __future__ import annotations

import contextlib
import gc
import statistics
import time
import typing
from typing import Callable

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stats(times_us: list[float], iters: int, peak: float | None) -> dict:
    times_us = sorted(times_us)
    return {"median_us": statistics.median(times_us), "p10_us": times_us[int(0.1 * (len(times_us) - 1))],
            "p90_us": times_us[int(0.9 * (len(times_us) - 1))], "iters": iters, "peak_extra_mb": peak}


class _Peak:
    """Peak CUDA memory above the level at entry (None on the CPU)."""

    def __init__(self, device: torch.device):
        self.device, self.mb = device, None

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda" and exc[0] is None:
            torch.cuda.synchronize(self.device)
            self.mb = (torch.cuda.max_memory_allocated(self.device) - self.base) / 2**20
        return False


def _per_call_s(fn: Callable[[], object], device: torch.device, warmup: int) -> float:
    """Warm-up calls; the last one timed with a synchronize on either side (seconds)."""
    for _ in range(max(warmup - 1, 0)):
        fn()
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def latency(fn: Callable[[], object], device: torch.device, warmup: int = 5, iters: int = 50,
            budget_s: float | None = None) -> dict:
    """``iters`` timed calls, each followed by a synchronize (at least 5 when ``budget_s`` caps them)."""
    per = _per_call_s(fn, device, warmup)
    if budget_s is not None:
        iters = max(5, min(iters, int(budget_s / max(per, 1e-9))))
    times = []
    with _Peak(device) as peak:
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            _sync(device)
            times.append((time.perf_counter() - t0) * 1e6)
    return _stats(times, iters, peak.mb)


def _windows(fn: Callable[[], object], device: torch.device, n: int, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        _sync(device)
        out.append((time.perf_counter() - t0) * 1e6 / n)
    return out


def _fit(per_s: float, n: int, reps: int, budget_s: float | None) -> tuple[int, int]:
    """``(n, reps)`` cut so that ``n * reps`` calls take about ``budget_s`` (at least 3 windows of 2 calls)."""
    if budget_s is None:
        return n, reps
    calls = max(6, int(budget_s / max(per_s, 1e-9)))
    if n * reps > calls:
        reps = max(3, min(reps, calls // n))
        n = max(2, min(n, calls // reps))
    return n, reps


def throughput(fn: Callable[[], object], device: torch.device, warmup: int = 5, n: int = 20, reps: int = 10,
               budget_s: float | None = None) -> dict:
    """``reps`` windows of ``n`` back-to-back calls and one synchronize; per-call time of each window."""
    n, reps = _fit(_per_call_s(fn, device, warmup), n, reps, budget_s)
    with _Peak(device) as peak:
        times = _windows(fn, device, n, reps)
    return _stats(times, n * reps, peak.mb)


class Captured(typing.NamedTuple):
    graph: object  # torch.cuda.CUDAGraph
    output: object  # what the captured call returned (its tensors are rewritten by every replay)
    peak_extra_mb: float | None


CAPTURE_ERROR_MODES = ("global", "thread_local", "relaxed")  # torch.cuda.graph's capture_error_mode


def capture(fn: Callable[[], object], device: torch.device, warmup: int = 3,
            error_mode: str = "global") -> Captured:
    """Warm ``fn`` up on a side stream, then capture one call into a CUDA graph on that stream. ``error_mode`` is
    ``torch.cuda.graph``'s ``capture_error_mode``: ``"global"`` (any capture-unsafe CUDA call of any thread ends the
    capture), ``"thread_local"`` or ``"relaxed"`` (unsafe calls such as a ``cudaMalloc`` are allowed; a host sync
    still fails).

    Raises whatever the capture raises (a host sync or another capture-unsafe call inside ``fn``)."""
    if device.type != "cuda":
        raise ValueError(f"device must be a CUDA device for graph capture, got {device}")
    if error_mode not in CAPTURE_ERROR_MODES:
        raise ValueError(f"error_mode must be one of {CAPTURE_ERROR_MODES}, got {error_mode!r}")
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with _Peak(device) as peak:
        with torch.cuda.graph(graph, stream=stream, capture_error_mode=error_mode):
            out = fn()
    return Captured(graph, out, peak.mb)


@contextlib.contextmanager
def _gc_off():
    """Python's cycle collector off inside the block (a collection during a capture can free objects whose CUDA
    resources are released by capture-unsafe calls)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


CAPTURE_TRIES = (("global", None), ("relaxed", None), ("global, gc off", _gc_off))


def raise_site(e: BaseException, frames: int = 3) -> str:
    """Where ``e`` was raised: the innermost ``frames`` Python frames, ``file:line function`` (innermost last)."""
    import os
    import traceback

    tb = traceback.extract_tb(e.__traceback__)[-frames:]
    return " <- ".join(f"{os.path.basename(f.filename)}:{f.lineno} {f.name}" for f in reversed(tb))


def capture_or_explain(fn: Callable[[], object], device: torch.device, warmup: int, recover: Callable[[], None],
                       tries=CAPTURE_TRIES) -> tuple[Captured | None, str | None, list[str]]:
    """:func:`capture` tried in turn as ``tries`` say (a ``capture_error_mode``, and a setting around the whole try:
    the cycle collector off), until one captures: ``(captured or None, the try that captured, what each failed try
    raised and where)``. ``recover`` runs after each failure (it must leave the device usable). A capture that fails
    in the first two tries and passes with the collector off points at a collection inside the capture; the raise
    site names the first call that found the capture broken (the call that broke it came before)."""
    failed: list[str] = []
    for name, setting in tries:
        mode = name.split(",")[0]
        try:
            if setting is None:
                return capture(fn, device, warmup=warmup, error_mode=mode), name, failed
            with setting():
                return capture(fn, device, warmup=warmup, error_mode=mode), name, failed
        except Exception as e:  # noqa: BLE001 - say why, try the next way
            first = str(e).splitlines()[0] if str(e) else ""
            failed.append(f"{name}: {type(e).__name__}: {first} (raised at {raise_site(e)})")
            recover()
    return None, None, failed


def graph_replay(captured: Captured, device: torch.device, n: int = 20, reps: int = 10,
                 budget_s: float | None = None) -> dict:
    """``reps`` windows of ``n`` back-to-back replays of a :func:`capture` and one synchronize."""
    replay = captured.graph.replay
    n, reps = _fit(_per_call_s(replay, device, 3), n, reps, budget_s)
    times = _windows(replay, device, n, reps)
    return _stats(times, n * reps, captured.peak_extra_mb)
