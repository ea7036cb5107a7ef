"""Timing primitives shared by every benchmark: median of N timed runs after warm-up, peak extra memory.

On CUDA each run is timed with CUDA events on the current stream; on CPU with ``time.perf_counter``.
Peak memory: on CUDA ``torch.cuda.max_memory_allocated`` above what was allocated before the run; on CPU the
peak of live tensor bytes is not tracked by torch, so ``peak_extra_mb`` is reported as ``None``.
"""
from __future__ import annotations

import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import torch


def measure(fn: Callable[[], object], device: torch.device, warmup: int = 5, iters: int = 50,
            budget_s: float | None = None) -> dict:
    """Run ``fn`` ``warmup`` times untimed, then ``iters`` times timed; return median/p10/p90 in µs and peak memory.

    ``budget_s``: cap the timed runs so that they take about this long (at least 5 runs), judged from the last
    warm-up call; the row's ``iters`` says how many ran. For slow baselines that would otherwise eat a whole
    benchmark's time limit."""
    for _ in range(warmup):
        if budget_s is not None:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
        fn()
    if budget_s is not None and warmup > 0:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        per_call = time.perf_counter() - t0
        iters = max(5, min(iters, int(budget_s / max(per_call, 1e-9))))
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        times = []
        for _ in range(iters):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) * 1e3)
        peak = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    else:
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e6)
        peak = None
    times.sort()
    return {
        "median_us": statistics.median(times),
        "p10_us": times[int(0.1 * (len(times) - 1))],
        "p90_us": times[int(0.9 * (len(times) - 1))],
        "iters": iters,
        "peak_extra_mb": peak,
    }


def measure_interleaved(fa: Callable[[], object], fb: Callable[[], object], warmup: int = 3,
                        iters: int = 30) -> dict:
    """CPU A/B timing: ``fa`` and ``fb`` alternate (order swapped every pair), so both see the same machine state.

    Returns ``a_median_us``, ``b_median_us`` and ``ratio_median`` (median over pairs of a / b). On a shared VM whose
    speed drifts between runs, the per-pair ratio is far steadier than the ratio of two separately measured medians;
    it also charges each side for the other's thread-pool wake-ups, as a pipeline that mixes them would.
    """
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []
    for i in range(iters):
        for f, ts in ((fa, ta), (fb, tb)) if i % 2 == 0 else ((fb, tb), (fa, ta)):
            t0 = time.perf_counter()
            f()
            ts.append((time.perf_counter() - t0) * 1e6)
    return {"a_median_us": statistics.median(ta), "b_median_us": statistics.median(tb),
            "ratio_median": statistics.median(a / b for a, b in zip(ta, tb))}


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def sync_sites(fn: Callable[[], object], device: torch.device, calls: int = 1) -> dict[str, float]:
    """The host syncs per call of ``fn`` on CUDA ``device``, by the project's source lines that caused each (torch's
    sync debug mode warns at every synchronising call: ``.item()``, ``.tolist()``, ``bool()``, ``nonzero``, a copy to
    the host; the site is the innermost three project frames), averaged over ``calls`` calls, most frequent first.
    Empty on the CPU, where nothing synchronises."""
    import traceback
    import warnings

    if device.type != "cuda":
        return {}
    sites: dict[str, int] = {}

    armed = False  # (torch may warn at the mode switch itself: only what fn() causes counts)

    def keep(message, category, filename, lineno, file=None, line=None):
        if not armed:
            return
        frames = [f for f in traceback.extract_stack()[:-1] if "dgbev_warp" in f.filename or "/train/" in f.filename]
        site = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in reversed(frames[-3:])) or f"{filename}:{lineno}"
        sites[site] = sites.get(site, 0) + 1

    torch.cuda.synchronize(device)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = keep
        torch.cuda.set_sync_debug_mode("warn")
        armed = True
        try:
            for _ in range(calls):
                fn()
        finally:
            armed = False
            torch.cuda.set_sync_debug_mode(0)
    return {k: v / calls for k, v in sorted(sites.items(), key=lambda kv: -kv[1])}
