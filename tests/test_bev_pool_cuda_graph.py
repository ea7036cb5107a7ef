"""``bev_pool`` with a fixed plan captured into a CUDA graph: replays with new depth/feat (and output-gradient) values
copied into the static inputs give exactly the eager op's results.

Capture records the kernels of one call on torch's current stream; a replay runs them again on whatever the static
tensors hold. It works only if nothing in the call reads device values on the host (``.item()``, ``nonzero``, a
shape that depends on data), allocates outside torch's graph pool, or launches on another stream. The plan's
derived arrays (its runs, their schedule, the pixel-sorted runs of the backward) are built on first use with host
reads, so warm-up calls (or ``plan.prepare()``) before the capture build them; the capture then holds only launches
and torch ops on fixed shapes. Inside a capture, an unprepared plan is refused with a RuntimeError that says what to
do; ``bev_pool_v2`` reads nothing back and is captured as it is. The kernels are deterministic (no float atomics), so a replay
must equal an eager call bit for bit.

CUDA graphs exist on CUDA devices only: the CPU has no stream to capture, and the capture tests are skipped there with
that reason (``bash scripts/gpu.sh tests`` runs them on the GPU machine); what ``prepare`` builds is checked on
every device.
"""
import dataclasses

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2
from dgbev_warp.ops.plan_use import check_capturable
from dgbev_warp.ops.pool_plan import build_pool_plan

CUDA_ONLY = [pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="CUDA graphs capture CUDA streams: needs a CUDA device"))]
GRID = BEVGrid((-8.0, 8.0, 1.0), (-6.0, 6.0, 1.0), (-2.0, 2.0, 2.0))  # nz=2, ny=12, nx=16
SHAPE = (2, 3, 16, 4, 6)  # B, N, D, fH, fW: ~6 points per cell, so some cells have more than 4 runs
C = 8


def make_plan(device: torch.device, max_chunk: int):
    B, N, D, fH, fW = SHAPE
    gen = torch.Generator(device=device).manual_seed(0)
    lo = torch.tensor([-8.0, -6.0, -2.0], device=device)
    hi = torch.tensor([8.0, 6.0, 2.0], device=device)
    u = torch.rand(B, N, D, fH, fW, 3, device=device, generator=gen)
    return build_pool_plan(lo + (hi - lo) * (u * 1.2 - 0.1), GRID, max_chunk=max_chunk)  # some points outside


def inputs(device, dtype, gen):
    B, N, D, fH, fW = SHAPE
    depth = torch.rand(SHAPE, device=device, generator=gen).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=gen).to(dtype)
    grad = torch.randn(B, GRID.nz * C, GRID.ny, GRID.nx, device=device, generator=gen).to(dtype)
    return depth, feat, grad


def pool(depth, feat, grad, plan, backward: bool):
    """The call that is captured: ``(out,)`` or ``(out, grad_depth, grad_feat)``."""
    if not backward:
        with torch.no_grad():
            return (bev_pool(depth, feat, plan),)
    out = bev_pool(depth, feat, plan)
    return (out.detach(), *torch.autograd.grad(out, (depth, feat), grad))


def captured(device, depth, feat, grad, plan, backward: bool):
    """``(graph, static outputs)``: :func:`pool` on these static tensors captured into a CUDA graph, after three
    warm-up calls on the capture stream (they build the plan's cached arrays, load the Warp modules and register the
    stream)."""
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        for _ in range(3):
            pool(depth, feat, grad, plan, backward)
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=stream):
        out = pool(depth, feat, grad, plan, backward)
    return graph, out


@pytest.mark.parametrize("backward", [False, True], ids=["fwd", "fwd+bwd"])
@pytest.mark.parametrize("max_chunk", [0, 4])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=str)
@pytest.mark.parametrize("dev", CUDA_ONLY)
def test_graph_replay_matches_eager(dev, dtype, max_chunk, backward):
    device = torch.device(dev)
    plan = make_plan(device, max_chunk)
    if max_chunk == 4:
        assert plan.schedule()[1].shape[1] > 0  # chunked cells (partial sums, then the chunk reduction) are captured
    gen = torch.Generator(device=device).manual_seed(1)
    d0, f0, g0 = inputs(device, dtype, gen)
    static_depth = d0.clone().requires_grad_(backward)
    static_feat = f0.clone().requires_grad_(backward)
    static_grad = g0.clone()

    graph, static_out = captured(device, static_depth, static_feat, static_grad, plan, backward)

    previous = None
    for _ in range(3):
        depth, feat, grad = inputs(device, dtype, gen)
        with torch.no_grad():
            static_depth.copy_(depth)
            static_feat.copy_(feat)
            static_grad.copy_(grad)
        for t in static_out:
            t.zero_()  # what the replay leaves there must be its own
        graph.replay()
        torch.cuda.synchronize(device)
        d, f = depth.requires_grad_(backward), feat.requires_grad_(backward)
        eager = pool(d, f, grad, plan, backward)
        for name, got, want in zip(("out", "grad_depth", "grad_feat"), static_out, eager):
            assert got.shape == want.shape and got.dtype == want.dtype, name
            assert torch.equal(got, want), f"{name}: replay differs from eager by {(got - want).abs().max()}"
        ref = bev_pool(depth.detach(), feat.detach(), plan, backend="torch")
        tol = 1e-5 if dtype == torch.float32 else 2e-2
        torch.testing.assert_close(static_out[0], ref, rtol=tol, atol=tol)
        assert static_out[0].abs().max() > 0.1
        if previous is not None:  # new inputs, new result: the replay reads the static inputs
            assert not torch.equal(static_out[0], previous)
        previous = static_out[0].clone()


FLAT = BEVGrid((-8.0, 8.0, 1.0), (-6.0, 6.0, 1.0), (-2.0, 2.0, 4.0))  # nz = 1: the output is channels_last


@pytest.mark.parametrize("grad_layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("dev", CUDA_ONLY)
def test_graph_replay_of_a_one_level_grid_matches_eager(dev, dtype, grad_layout):
    """The layout the detector and the bench use (nz = 1: a channels_last output, whose gradient arrives contiguous
    or channels_last), forward + backward in each float type, fresh plan and a prepared one: a replay gives the eager
    call's results bit for bit."""
    device = torch.device(dev)
    B, N, D, fH, fW = SHAPE
    gen = torch.Generator(device=device).manual_seed(4)
    lo = torch.tensor([-8.0, -6.0, -2.0], device=device)
    hi = torch.tensor([8.0, 6.0, 2.0], device=device)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device, generator=gen) * 1.2 - 0.1)
    plan = build_pool_plan(geom, FLAT).prepare(backward=True)

    def draw():
        depth = torch.rand(SHAPE, device=device, generator=gen).to(dtype)
        feat = torch.randn(B, N, fH, fW, C, device=device, generator=gen).to(dtype)
        grad = torch.randn(B, C, FLAT.ny, FLAT.nx, device=device, generator=gen).to(dtype)
        if grad_layout == "channels_last":
            grad = grad.contiguous(memory_format=torch.channels_last)
        return depth, feat, grad

    d0, f0, g0 = draw()
    static_depth, static_feat, static_grad = d0.requires_grad_(True), f0.requires_grad_(True), g0
    graph, static_out = captured(device, static_depth, static_feat, static_grad, plan, True)
    depth, feat, grad = draw()
    with torch.no_grad():
        static_depth.copy_(depth)
        static_feat.copy_(feat)
        static_grad.copy_(grad)
    for t in static_out:
        t.zero_()
    graph.replay()
    torch.cuda.synchronize(device)
    eager = pool(depth.requires_grad_(True), feat.requires_grad_(True), grad, plan, True)
    for name, got, want in zip(("out", "grad_depth", "grad_feat"), static_out, eager):
        assert torch.equal(got, want), f"{name}: replay differs from eager by {(got - want).abs().max()}"
    assert static_out[0].abs().max() > 0.1 and static_out[2].abs().max() > 0.1


@pytest.mark.parametrize("dev", CUDA_ONLY)
def test_capture_needs_a_prepared_plan(dev):
    """Inside a capture, a plan whose derived arrays are not built yet is refused with a RuntimeError that says what
    to do (the arrays need host reads, which would break the capture); after ``plan.prepare()`` the same capture
    works and replays as eager. ``bev_pool_v2``, which reads nothing back (its index checks run in its kernel), is
    captured as it is and replays as eager."""
    device = torch.device(dev)
    gen = torch.Generator(device=device).manual_seed(2)
    depth, feat, grad = inputs(device, torch.float32, gen)
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):  # Warp modules loaded and the stream registered, with another plan object
        pool(depth, feat, grad, make_plan(device, 4), False)
    torch.cuda.current_stream(device).wait_stream(stream)
    plan = make_plan(device, 4)
    assert plan.unprepared(backward=False) == ["runs", "schedule"]
    with pytest.raises(RuntimeError, match=r"plan\.prepare\(backward=False\)"):
        with torch.cuda.graph(torch.cuda.CUDAGraph(), stream=stream):
            pool(depth, feat, grad, plan, False)
    ranks = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (2, GRID.nz, GRID.ny, GRID.nx, C),
             plan.interval_starts, plan.interval_lengths)
    with torch.cuda.stream(stream), torch.no_grad():
        eager_v2 = bev_pool_v2(depth, feat, *ranks)
    torch.cuda.current_stream(device).wait_stream(stream)
    v2_graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(v2_graph, stream=stream), torch.no_grad():
        static_v2 = bev_pool_v2(depth, feat, *ranks)
    static_v2.zero_()
    v2_graph.replay()
    torch.cuda.synchronize(device)
    assert torch.equal(static_v2, eager_v2) and static_v2.abs().max() > 0.1
    assert plan.prepare(backward=False) is plan and plan.unprepared(backward=False) == []
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=stream):
        (static_out,) = pool(depth, feat, grad, plan, False)
    static_out.zero_()
    graph.replay()
    torch.cuda.synchronize(device)
    assert torch.equal(static_out, pool(depth, feat, grad, plan, False)[0]) and static_out.abs().max() > 0.1


def test_prepare_builds_what_a_call_needs(device):
    """``PoolPlan.unprepared`` names what a ``bev_pool`` call would still build or check with host reads (any
    device); ``prepare`` builds it."""
    plan = make_plan(device, 4)
    assert plan.unprepared(backward=True) == ["runs", "schedule", "feat_runs"]
    depth, feat, _ = inputs(device, torch.float32, torch.Generator(device=device).manual_seed(3))
    # what bev_pool checks when it runs inside a capture (on a CUDA stream; the check itself reads the host only)
    with pytest.raises(RuntimeError, match=r"^plan: .* still needs runs, schedule \(.* plan\.prepare\(backward=False\)"):
        check_capturable(plan, depth, feat, "warp")
    check_capturable(plan, depth, feat, "torch")  # the reference reads the sealed ranks only
    with pytest.raises(RuntimeError, match=r"runs, schedule, feat_runs .* plan\.prepare\(backward=True\)"):
        check_capturable(plan, depth, feat.requires_grad_(True), "warp")
    with torch.no_grad():
        check_capturable(plan, depth, feat, "torch")
    plan.prepare(backward=False)
    assert plan.unprepared(backward=False) == [] and plan.unprepared(backward=True) == ["feat_runs"]
    plan.prepare()
    assert plan.unprepared(backward=True) == []
    copy = dataclasses.replace(plan)  # a copy is unsealed: it is validated on first use
    assert copy.unprepared(backward=False) == ["validation", "runs", "schedule"]
    assert copy.prepare().unprepared(backward=True) == []
    plan.ranks[2, :1] = plan.ranks[2, :1]  # an in-place write: the seal no longer holds
    assert plan.unprepared(backward=False)[0] == "validation"
    plan.prepare()
    assert plan.unprepared(backward=True) == []
    runs = plan.runs()
    runs[0, :1] = runs[0, :1]  # what runs() hands out is a copy: the plan's own arrays are untouched
    assert plan.unprepared(backward=True) == []


# torch ops that read device data back to the host (a sync, which a CUDA graph capture cannot hold)
HOST_READS = {"nonzero", "_local_scalar_dense", "masked_select", "unique_consecutive", "_unique2", "is_nonzero",
              "equal", "item"}


class _OpNames(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.add(func.overloadpacket.__name__)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("C", [8, 6])  # the recorded four-channel path, and the other one
def test_calls_with_a_prepared_plan_read_nothing_back(device, C):
    """After ``plan.prepare()``, the first and later calls on any device run no torch op that reads device data back
    (what would break a capture): the recorded launches and the row schedules are built from what prepare built."""
    plan = make_plan(device, 4).prepare()
    B, N, D, fH, fW = SHAPE
    gen = torch.Generator(device=device).manual_seed(4)
    depth = torch.rand(SHAPE, device=device, generator=gen).requires_grad_(True)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=gen).requires_grad_(True)
    for _ in range(2):  # the first call records the plan's launches, the second reuses them
        with _OpNames() as ops:
            out = bev_pool(depth, feat, plan)
            torch.autograd.grad(out, (depth, feat), torch.ones_like(out))
            with torch.no_grad():
                bev_pool(depth, feat, plan)
        assert ops.names and not (ops.names & HOST_READS), sorted(ops.names & HOST_READS)
