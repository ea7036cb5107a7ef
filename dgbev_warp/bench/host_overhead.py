"""Host time per call of the torch-facing ops on tiny inputs, so that only the Python, validation and launch
overhead is timed (on CUDA this is what a small op costs however fast its kernel is).

    python -m dgbev_warp.bench.host_overhead [--device cuda] [--profile] [--live-objects N]

One thread; each line is the best of 5 rounds of many calls (wall time, so run it on an idle machine). On CUDA the
inputs are as tiny, so the kernels take a few µs and a round of back-to-back calls is bound by the host: its time per
call is what a call costs the host there (a round ends with a device sync, spread over its calls). To compare two commits, run it from a ``git worktree``
of each (``python -m`` imports the package of the current directory).
"""
from __future__ import annotations

import time
from pathlib import Path


def best_us(fn, calls: int = 3000, sync=None) -> float:
    for _ in range(200):
        fn()
    if sync is not None:
        sync()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        if sync is not None:
            sync()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def profile_calls(fn, dev, calls: int = 50,
                  what: str = "bev_pool forward + backward (reused plan)") -> str:
    """torch.profiler over ``calls`` calls of ``fn`` (after warm-up): the top ops by host self-time per call, and on
    CUDA the synchronising calls of one more call (torch's sync debug mode) with the stack lines that made them."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from dgbev_warp.bench.timing import sync_sites

    for _ in range(20):
        fn()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for _ in range(calls):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
    rows = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:20]
    lines = [f"profile of {calls} calls, {what}: host self-time per call, us"]
    lines += [f"  {e.self_cpu_time_total / calls:8.1f}  {e.count / calls:5.1f}x  {e.key}" for e in rows]
    sites = sync_sites(fn, dev)
    if dev.type == "cuda":
        lines.append(f"host syncs in one call: {sum(sites.values()):g}")
        lines += [f"  {n:g}  {site}" for site, n in sites.items()]
    return "\n".join(lines)


def backward_breakdown(fn, prog, dev, calls: int = 300, what: str = "forward + backward of a reused plan") -> str:
    """Where a forward + backward call ``fn`` of a reused plan spends its wall time, in median µs per call: until the
    op's backward is entered (the forward, and torch handing the backward to its engine: on CUDA the engine's device
    thread), inside it (``prog.backward_of``, timed where it runs), and after it returns (the engine handing the
    gradients back); and the same body called on the caller's thread outside autograd. On CUDA a body much slower
    inside the engine than outside is the device thread's cost, not the op's."""
    import statistics
    import threading

    import torch

    marks: list[float] = []
    inner = prog.backward_of
    threads: set[int] = set()
    captured: list = []

    def timed(*args):
        captured[:] = args
        marks.append(time.perf_counter())
        try:
            return inner(*args)
        finally:
            marks.append(time.perf_counter())
            threads.add(threading.get_ident())

    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    prog.backward_of = timed
    try:
        for _ in range(20):
            fn()
        sync()
        before, body, after = [], [], []
        for _ in range(calls):
            marks.clear()
            t0 = time.perf_counter()
            fn()
            t1 = time.perf_counter()
            if len(marks) != 2:
                raise RuntimeError(f"backward_breakdown: the timed backward ran {len(marks) // 2} times in one call "
                                   "(expected once): prog is not the program the call uses")
            before.append(marks[0] - t0)
            body.append(marks[1] - marks[0])
            after.append(t1 - marks[1])
        sync()
    finally:
        del prog.backward_of
    args = captured
    direct = []
    for _ in range(20):
        inner(*args)
    sync()
    for _ in range(calls):
        t0 = time.perf_counter()
        inner(*args)
        direct.append(time.perf_counter() - t0)
    sync()
    med = lambda xs: statistics.median(xs) * 1e6  # noqa: E731
    where = "the caller's thread" if threads == {threading.get_ident()} else "another thread (autograd's device thread)"
    return "\n".join([
        f"{what}, median of {calls} calls, us (the backward ran on {where}):",
        f"  until the backward is entered (forward + hand-over): {med(before):8.1f}",
        f"  the op's backward body, inside autograd:            {med(body):8.1f}",
        f"  after it returns (hand-back, torch.autograd.grad):   {med(after):8.1f}",
        f"  the same body called outside autograd:              {med(direct):8.1f}",
    ])


def autograd_floors(dg, fg, g, launch, timeit) -> str:
    """What torch's autograd costs around a Python node on this device, piece by piece (µs per forward + backward
    call of an ``autograd.Function`` that does nearly nothing): the plain floor; the same with a channels_last output
    (as :func:`~dgbev_warp.ops.bev_pool.bev_pool` returns for nz = 1); with one torch launch in the backward; with
    one recorded Warp launch (``launch()``) in the backward, and in the forward. On CUDA the backward runs on
    autograd's device thread: a piece far above the plain floor names what a call pays there."""
    import torch

    cl = torch.channels_last

    def node(out_cl: bool, fwd_launch: bool, bwd: str):
        class Floor(torch.autograd.Function):
            @staticmethod
            def forward(ctx, d, f):
                if fwd_launch:
                    launch()
                return torch.empty_like(g, memory_format=cl) if out_cl else torch.empty_like(g)

            @staticmethod
            def backward(ctx, grad):
                if bwd == "torch":
                    grad.new_empty(1).fill_(0.0)
                elif bwd == "warp":
                    launch()
                return None, None

        return lambda: torch.autograd.grad(Floor.apply(dg, fg), (dg, fg), g, allow_unused=True)

    cases = [("plain", node(False, False, "")), ("output channels_last", node(True, False, "")),
             ("one torch launch in the backward", node(False, False, "torch")),
             ("one Warp launch in the backward", node(False, False, "warp")),
             ("one Warp launch in the forward", node(False, True, ""))]
    lines = ["autograd floors, forward + backward of a nearly empty autograd.Function, us/call:"]
    lines += [f"  {name}: {timeit(fn, 1000):.1f}" for name, fn in cases]
    return "\n".join(lines)


_LIVE: list = []  # --live-objects


def main(argv=None) -> int:
    import argparse
    import functools

    import torch

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.host_overhead", description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--profile", action="store_true",
                    help="also: where a reused plan's forward + backward spends its host time (torch.profiler, top ops "
                         "by host self-time), and on CUDA the calls in it that synchronise with the device")
    ap.add_argument("--live-objects", type=int, default=0, metavar="N",
                    help="hold N small Python objects alive while timing, as a training process holds its dataset "
                         "tables and modules (the cost of Python's cycle collector grows with them; default 0)")
    args = ap.parse_args(argv)
    if args.live_objects < 0:
        ap.error(f"--live-objects must be >= 0, got {args.live_objects}")
    _LIVE[:] = [{"i": i} for i in range(args.live_objects)]  # (held until the next main)
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device here")
    timeit = functools.partial(best_us, sync=torch.cuda.synchronize if dev.type == "cuda" else None)

    import dgbev_warp
    from dgbev_warp.grid import BEVGrid
    from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2, build_frustum_plan
    from dgbev_warp.ops.mat3 import inverse_3x3
    from dgbev_warp.ops.pool_plan import build_pool_plan
    from dgbev_warp.ops.warp_perspective import warp_perspective

    torch.set_num_threads(1)
    print(f"dgbev_warp from {Path(dgbev_warp.__file__).parent}, device {dev}"
          + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else "")
          + (f", {args.live_objects} live objects held" if args.live_objects else ""))
    grid = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0), (-2.0, 2.0, 4.0))
    geom = torch.rand(1, 1, 2, 2, 3, 3, device=dev) * 8 - 4
    plan = build_pool_plan(geom, grid)
    depth, feat = torch.rand(1, 1, 2, 2, 3, device=dev), torch.rand(1, 1, 2, 3, 4, device=dev)
    img = torch.randint(0, 256, (1, 1, 4, 4), dtype=torch.uint8, device=dev)
    hom = torch.eye(3, device=dev)[None]
    with torch.no_grad():
        print(f"bev_pool, no grad: {timeit(lambda: bev_pool(depth, feat, plan)):.1f} us/call")
        print(f"warp_perspective, no grad: {timeit(lambda: warp_perspective(img, hom, (4, 4))):.1f} us/call")
    dg, fg, g = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True), torch.rand(1, 4, 8, 8, device=dev)
    print(f"bev_pool fwd with grad: {timeit(lambda: bev_pool(dg, fg, plan), 1000):.1f} us/call")
    print(f"bev_pool fwd+bwd: {timeit(lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), g), 1000):.1f} "
          f"us/call")
    class Nothing(torch.autograd.Function):  # torch's own cost of a Python autograd node: the floor under the op's
        @staticmethod
        def forward(ctx, d, f):
            return torch.empty_like(g)

        @staticmethod
        def backward(ctx, grad):
            return None, None

    print(f"empty autograd.Function fwd+bwd (torch's floor): "
          f"{timeit(lambda: torch.autograd.grad(Nothing.apply(dg, fg), (dg, fg), g, allow_unused=True), 1000):.1f} "
          "us/call")
    fplan = build_frustum_plan(geom, grid)
    with torch.no_grad():
        print(f"bev_pool (frustum plan), no grad: {timeit(lambda: bev_pool(depth, feat, fplan)):.1f} us/call")
    print(f"bev_pool (frustum plan) fwd+bwd: "
          f"{timeit(lambda: torch.autograd.grad(bev_pool(dg, fg, fplan), (dg, fg), g), 1000):.1f} us/call")
    print(f"build_frustum_plan: {timeit(lambda: build_frustum_plan(geom, grid), 1000):.1f} us/call")
    print(f"build_pool_plan + prepare: {timeit(lambda: build_pool_plan(geom, grid).prepare(), 300):.1f} us/call")
    # a training step's pattern: augmentation moves the cameras every step, so every step pools with a new plan
    gcl = g.contiguous(memory_format=torch.channels_last)
    print(f"new plan each call: build_pool_plan + fwd+bwd: "
          f"{timeit(lambda: torch.autograd.grad(bev_pool(dg, fg, build_pool_plan(geom, grid)), (dg, fg), gcl), 300):.1f} us/call")
    print(f"new plan each call: build_frustum_plan + fwd+bwd: "
          f"{timeit(lambda: torch.autograd.grad(bev_pool(dg, fg, build_frustum_plan(geom, grid)), (dg, fg), gcl), 300):.1f} us/call")
    print(f"bev_pool fwd+bwd, gradient channels_last (as the output): "
          f"{timeit(lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), gcl), 1000):.1f} us/call")
    B, nz, ny, nx = plan.bev_shape
    v2 = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (B, nz, ny, nx, 4), plan.interval_starts,
          plan.interval_lengths)
    g5 = torch.rand(1, 4, nz, ny, nx, device=dev)
    with torch.no_grad():
        print(f"bev_pool_v2 (drop-in), no grad: {timeit(lambda: bev_pool_v2(depth, feat, *v2), 1000):.1f} us/call")
    print(f"bev_pool_v2 (drop-in) fwd+bwd: "
          f"{timeit(lambda: torch.autograd.grad(bev_pool_v2(dg, fg, *v2), (dg, fg), g5), 1000):.1f} us/call")
    if args.profile:
        step = lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), gcl)  # noqa: E731
        print(profile_calls(step, dev))
        from dgbev_warp.ops.bev_pool import _program
        prog = _program(plan, dg.dtype, int(fg.shape[-1]), dg.device)  # the step's own (a device with its index)
        print(backward_breakdown(step, prog, dev))
        step_contiguous = lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), g)  # noqa: E731
        print(backward_breakdown(step_contiguous, prog, dev,
                                 what="the same with a contiguous gradient (the output is channels_last)"))
        print(profile_calls(step_contiguous, dev, what="bev_pool forward + backward, a contiguous gradient"))
        print(profile_calls(lambda: torch.autograd.grad(bev_pool_v2(dg, fg, *v2), (dg, fg), g5), dev,
                            what="bev_pool_v2 (drop-in) forward + backward"))
        w = torch.empty(prog.runs.shape[1], dtype=torch.float32, device=dev)
        print(f"one recorded Warp launch (the plan's run weights): {timeit(lambda: prog.weights(depth, w)):.1f} us/call; "
              f"one torch launch (fill_): {timeit(lambda: w.fill_(0.0)):.1f} us/call")
        print(autograd_floors(dg, fg, g, lambda: prog.weights(depth, w), timeit))
    m = torch.randn(1, 6, 3, 3, device=dev) + 3 * torch.eye(3, device=dev)
    print(f"inverse_3x3 [1, 6, 3, 3] (the frustum op's): {timeit(lambda: inverse_3x3(m), 5000):.1f} us/call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
