"""BEV (voxel) pooling — "splat" of lift-splat — as a differentiable, deterministic torch op over Warp kernels.

Convention:
    depth ``[B, N, D, fH, fW]`` (per-pixel depth-bin probabilities), feat ``[B, N, fH, fW, C]`` (channel-last context
    features), geometry ``[B, N, D, fH, fW, 3]`` in the augmented ego frame (x forward, y left, z up, metres). Each
    kept point adds ``depth[b, n, d, h, w] * feat[b, n, h, w, :]`` to its BEV cell. :func:`bev_pool` returns
    ``[B, nz*C, ny, nx]`` (row = y cell, column = x cell, as ``docs/conventions.md``); for ``nz > 1`` channels are
    stacked z-major (channel ``z*C + c``), exactly BEVDet's ``torch.cat(x.unbind(2), 1)`` of ``[B, C, Z, Y, X]``.
    :func:`bev_pool_v2` (:mod:`dgbev_warp.ops.bev_pool_v2`) is a drop-in for BEVDet/mmdet3d's op on its arrays: output
    ``[B, C, Z, Y, X]``.

Memory layout: the kernels write cell-major, channel-last rows (``[B*nz*ny*nx, C]``, each a contiguous write).
With ``nz == 1`` :func:`bev_pool` returns that buffer as a ``[B, C, ny, nx]`` tensor in ``torch.channels_last``
memory format (convolutions take it as is; call ``.contiguous()`` before ``.view``), and its backward reads a
channels_last gradient as it is. With
``nz > 1`` the z-major channel stacking needs a copy and the result is contiguous. :func:`bev_pool_v2` always
returns a contiguous tensor, as BEVDet's op does.

Determinism: the kernels work on the plan's *runs* (the depth bins of one camera ray inside one cell, see
:func:`~dgbev_warp.ops.pool_plan.runs_of`). The forward sums each run's depths into a run weight (one thread per
run), then runs one thread per (cell, channel) over the cell's runs in plan order (cells with more than
``plan.max_chunk`` runs in chunks, then the chunks in order); the backward of ``depth`` is one thread per run (a dot
product over channels, written to the run's depth bins), the backward of ``feat`` one thread per (feature pixel,
channel) over the runs sorted by pixel. No float atomics anywhere, so results are bitwise reproducible. The threads
take the cells, pixels and runs in the plan's order (:mod:`~dgbev_warp.ops.pool_plan`, "Order"), which decides which
thread sums what, not what a sum adds or in which order. float16 /
bfloat16 (Warp's native ``wp.float16`` / ``wp.bfloat16``, no conversion at the boundary), float32 and float64 inputs
are accepted; sums run in float32 (float64 for float64 inputs) and the output has the input dtype. No
``[points, C]`` tensor is materialised; the scratch is one weight per run plus the chunks' partial rows. (Summing
the run weights inside every channel thread instead, in one launch, measured about 2× slower on an H200 and on the
CPU: ``docs/benchmarks.md``.)

Host work per eager call: the plan records its launches once per (dtype, C, device, thread) with its index arrays
set (``_Program``; on the CPU a launch calls its kernel directly with one argument struct kept across calls, and a
launch of enough items runs as ``torch.get_num_threads()`` concurrent parts over item ranges of about equal work,
:class:`~dgbev_warp.warp_runtime.PartedLaunch`: every kernel of the plan path writes disjoint rows, so the parts
give one launch's results bit for bit), so a call checks its inputs, compares the plan's seal, allocates the output (its schedule writes every cell, so there is
no zero fill; with grad, the gradients, also written whole) and sets the changing pointers of its recorded launches
(two for the forward, two for the backward);
``docs/benchmarks.md`` has the measurements. A program holds its plan weakly (:mod:`~dgbev_warp.ops.eager_pool`): a
plan that is dropped, such as the last step's in training, is freed at once with its device arrays.

CUDA graphs: with a plan that needs no host reads (:meth:`~dgbev_warp.ops.pool_plan.PoolPlan.prepare`, or one eager
call that built what the capture's calls need), a :func:`bev_pool` call is only launches on torch's current stream and
torch ops of fixed shapes, so the forward and the backward can be captured with ``torch.cuda.graph`` and replayed
with new values in the same input tensors. Inside a capture an unprepared plan is refused with a ``RuntimeError``
(its host reads would break the capture). :func:`bev_pool_v2` reads nothing back on its default path and can be
captured as it is. Warm up (one eager call per dtype and stream) before capturing, as for any op: the first call of a kernel
signature records its launch and loads the Warp module.

Layers: Warp kernels in ``dgbev_warp.kernels.bev_pool``; custom ops ``dgbev_warp::bev_pool_fwd`` /
``dgbev_warp::bev_pool_bwd`` (plain tensors + ints, ``ranks_depth``, runs packed ``[4, R]`` / ``[3, R]`` plus interval schedules as in
:class:`~dgbev_warp.ops.pool_plan.PoolPlan`, no validation); public functions here (all validation).
"""
from __future__ import annotations

import math
import threading
import weakref

import torch
import warp as wp

from dgbev_warp.graph_modes import jit_trace_paused
from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.ops.bev_pool_v2 import BevPoolV2IndexError, bev_pool_v2, check_bev_pool_v2
from dgbev_warp.ops.bevdet_plan import plan_from_bevdet
from dgbev_warp.ops.eager_pool import EagerProgramPool, plan_of
from dgbev_warp.ops.forward_ad import bilinear_dual, tangents_of
from dgbev_warp.ops.frustum_plan import _TOKEN as _FRUSTUM_TOKEN
from dgbev_warp.ops.frustum_plan import FrustumPlan, build_frustum_plan
from dgbev_warp.ops.frustum_plan import pool_cells as frustum_cells
from dgbev_warp.ops.frustum_plan import pool_cells_reference as frustum_cells_reference
from dgbev_warp.ops.plan_use import capturing, check_capturable, prepare_outside_trace
from dgbev_warp.ops.pool_plan import PoolPlan, _device_constant, build_pool_plan
from dgbev_warp.ops.validate import POOL_FLOATS, check_pool_float
from dgbev_warp.reference.bev_pool import bev_pool_plan_reference
from dgbev_warp.warp_runtime import (BoundLaunch, PartedLaunch, Typed, aligned, balanced_ranges, cpu_parts,
                                    direct_call_ok, init, launch)

__all__ = ["bev_pool", "bev_pool_v2", "check_bev_pool_v2", "BevPoolV2IndexError", "plan_from_bevdet",
           "bev_pool_from_geometry", "build_frustum_plan", "FrustumPlan", "SUPPORTED_DTYPES"]

SUPPORTED_DTYPES = POOL_FLOATS
_INT32_MAX = 2**31 - 1
_MAX_ITEMS = _INT32_MAX  # items of one launch (int32 thread numbers)


def _zero(dtype: torch.dtype):
    return wp.float64(0.0) if dtype == torch.float64 else wp.float32(0.0)


_vec4 = K.vec4_type  # the Warp 4-vector type of a dtype and C, or None


def _acc(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _run_weights(depth: torch.Tensor, ranks_depth: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor):
    """``w[j] = Σ depth[ranks_depth[p]]`` over the points of run ``j`` (accumulator dtype): ``[R]``."""
    w = torch.empty(starts.shape[0], dtype=_acc(depth.dtype), device=depth.device)  # [R]
    launch(K.run_weight_kernel, w.shape[0], [depth.view(-1), ranks_depth, starts, lengths, w], depth.device)
    return w


def _sum_kernel(device: torch.device, C: int):
    """The four-vector interval-sum kernel and its threads per interval: on the CPU, which runs a launch's threads one
    after another, fewer and wider threads (16 channels each) when C % 16 == 0; else four channels per thread."""
    if device.type == "cpu" and C % 16 == 0:
        return K.run_sum_vec4x4_kernel, C // 16
    return K.run_sum_vec4_kernel, C // 4


def _run_sum(w, rows, run_row, direct, chunks, long, out) -> None:
    """``out[row_i] = Σ_j w[j] · rows[run_row[j]]`` over the runs ``j`` of each interval ``i`` of the schedule
    ``direct, chunks, long`` (see :func:`~dgbev_warp.ops.pool_plan.interval_schedule`; rows of C values): the forward
    (feat → cells) and the backward of feat (grad_out → pixels) are this one computation. Long intervals go in chunks
    through a partial buffer of the accumulator type, then :func:`chunk_reduce_kernel` adds each one's chunks in
    order."""
    C = rows.shape[-1]
    if C == 0:
        return
    dev = rows.device
    v4 = _vec4(rows.dtype, C)
    partial = torch.empty(chunks.shape[1], C, dtype=w.dtype, device=dev)  # [n_chunks, C]
    for sched, dst in ((direct, out), (chunks, partial)):
        m = sched.shape[1]
        if m == 0:  # (no launch to build: most plans have no long intervals)
            continue
        if v4 is not None:
            kernel, per = _sum_kernel(dev, C)
            launch(kernel, m * per, [w, Typed(rows.view(-1, 4), v4), run_row, sched[0], sched[1], sched[2], C // 4,
                                     Typed(dst.view(-1, 4), v4 if dst is out else wp.vec4f)], dev)
        else:
            launch(K.run_sum_kernel, m * C,
                   [w, rows.view(-1), run_row, sched[0], sched[1], sched[2], C, dst.view(-1)], dev)
    m = long.shape[1]
    if m == 0:
        return
    if v4 is not None:
        launch(K.chunk_reduce_vec4_kernel, m * (C // 4),
               [Typed(partial.view(-1, 4), wp.vec4f), long[0], long[1], long[2], C // 4, Typed(out.view(-1, 4), v4)],
               dev)
    else:
        launch(K.chunk_reduce_kernel, m * C, [partial.view(-1), long[0], long[1], long[2], C, out.view(-1)], dev)


# ----------------------------------------------------------------------------------------------- custom ops (no checks)
# The index arrays travel packed (``runs [4, R]``: rows start, length, cell, pixel; ``feat_runs [3, R]``: start,
# length, cell in pixel order; a schedule: ``[3, *]`` tensors of ``interval_schedule``), and as plain tensor
# arguments, not lists: torch's autograd wrapper of a custom op spends time quadratic in the argument count
# (``fill_defaults``: ≈ 39 µs per call for 13 arguments, ≈ 9 µs for 6, on the CPU of the CI VM), and a
# ``list[Tensor]`` argument costs more than its tensors passed one by one (a no-op op with this signature, with grad:
# 69 µs with two lists of three, 45 µs with the same tensors as separate arguments).
def _fwd_impl(depth, feat, ranks_depth, runs, direct, chunks, long, n_cells: int) -> torch.Tensor:
    """Forward: ``[n_cells, C]``, cell-major and channel-last. The body of the custom op ``bev_pool_fwd``; the public
    functions call it directly when no autograd graph is needed in eager mode (``direct_call_ok``)."""
    init()
    feat = aligned(feat)
    out = torch.zeros(n_cells, feat.shape[-1], dtype=feat.dtype, device=feat.device)
    if runs.shape[1] and feat.shape[-1]:
        w = _run_weights(depth, ranks_depth, runs[0], runs[1])  # [R]
        _run_sum(w, feat, runs[3], direct, chunks, long, out)  # rows of feat per pixel → rows of out per cell
    return out


@torch.library.custom_op("dgbev_warp::bev_pool_fwd", mutates_args=())
def _bev_pool_fwd(
    depth: torch.Tensor,  # [B, N, D, fH, fW]
    feat: torch.Tensor,  # [B, N, fH, fW, C]
    ranks_depth: torch.Tensor,  # [P], cell order
    runs: torch.Tensor,  # [4, R], cell order
    direct: torch.Tensor,  # [3, Md] \
    chunks: torch.Tensor,  # [3, Mc]  } interval_schedule of the runs by cell
    long: torch.Tensor,  # [3, Ml]   /
    feat_runs: torch.Tensor,  # [3, R], pixel order (only kept for the backward; [3, 0] when none is needed)
    pixel_groups: torch.Tensor,  # [3, M'] feat_runs grouped by pixel ([3, 0] when none is needed)
    n_cells: int,
    input_shape: list[int],  # the plan's (B, N, D, fH, fW)
) -> torch.Tensor:
    """Forward as a custom op (autograd, ``torch.compile``, ``opcheck``): :func:`_fwd_impl`, after a check of the
    inputs' shapes against the plan's (host metadata only). :func:`bev_pool` checks them before the call; a graph
    recorded by ``torch.jit.trace`` replays the op without that Python, so the op checks them itself."""
    _check_replayed_shapes(depth, feat, input_shape)
    return _fwd_impl(depth, feat, ranks_depth, runs, direct, chunks, long, n_cells)


@_bev_pool_fwd.register_fake
def _(depth, feat, ranks_depth, runs, direct, chunks, long, feat_runs, pixel_groups, n_cells, input_shape):
    return feat.new_empty((n_cells, feat.shape[-1]))


def _check_replayed_shapes(depth: torch.Tensor, feat: torch.Tensor, input_shape) -> None:
    """``depth [B, N, D, fH, fW]`` and ``feat [B, N, fH, fW, C]`` of the plan's ``input_shape``, else a ``ValueError``
    (the plan's indices would reach past them)."""
    B, N, D, fH, fW = input_shape
    if tuple(depth.shape) != (B, N, D, fH, fW) or tuple(feat.shape[:-1]) != (B, N, fH, fW) or feat.ndim != 5:
        raise ValueError(f"bev_pool: depth {list(depth.shape)} and feat {list(feat.shape)} do not fit the plan's "
                         f"[B, N, D, fH, fW] = {list(input_shape)} (depth [B, N, D, fH, fW], feat [B, N, fH, fW, C]); "
                         "a graph traced with one shape was called with another?")


@torch.library.custom_op("dgbev_warp::bev_pool_bwd", mutates_args=())
def _bev_pool_bwd(
    grad_out: torch.Tensor,  # [n_cells, C]
    depth: torch.Tensor,
    feat: torch.Tensor,
    ranks_depth: torch.Tensor,
    runs: torch.Tensor,
    feat_runs: torch.Tensor,
    pixel_groups: torch.Tensor,
    need_depth: bool,
    need_feat: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Backward of ``grad_out [n_cells, C]``: ``(grad_depth, grad_feat)`` shaped like ``depth`` / ``feat`` (zeros where
    not requested): :func:`_bwd_impl`."""
    return _bwd_impl(grad_out, depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth, need_feat)


def _bwd_impl(grad_out, depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth: bool, need_feat: bool):
    """The body of the custom op ``bev_pool_bwd``; its programs call it for the rows they do not record."""
    init()
    C = feat.shape[-1]
    grad_out, feat = aligned(grad_out), aligned(feat)
    grad_depth = torch.zeros_like(depth)
    grad_feat = torch.zeros_like(feat)
    r = runs.shape[1]
    if r == 0 or C == 0:
        return grad_depth, grad_feat
    v4 = _vec4(feat.dtype, C)
    if need_depth:
        if v4 is not None:
            launch(K.run_grad_depth_vec4_kernel, r,
                   [Typed(grad_out.view(-1, 4), v4), Typed(feat.view(-1, 4), v4), ranks_depth, runs, C // 4,
                    grad_depth.view(-1)], feat.device)
        else:
            launch(K.run_grad_depth_kernel, r,
                   [grad_out.view(-1), feat.view(-1), ranks_depth, runs, C, _zero(feat.dtype), grad_depth.view(-1)],
                   feat.device)
    if need_feat:  # rows of grad_out per cell, summed into rows per pixel, over the runs in pixel order
        w = _run_weights(depth, ranks_depth, feat_runs[0], feat_runs[1])  # [R], pixel order
        no_chunks = pixel_groups[:, :0]  # a pixel has at most D runs: never chunked
        _run_sum(w, grad_out, feat_runs[2], pixel_groups, no_chunks, no_chunks, grad_feat)
    return grad_depth, grad_feat


@_bev_pool_bwd.register_fake
def _(grad_out, depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth, need_feat):
    return torch.empty_like(depth), torch.empty_like(feat)


def _setup_context(ctx, inputs, output):
    depth, feat, ranks_depth, runs, _, _, _, feat_runs, pixel_groups, _, _ = inputs
    ctx.save_for_backward(depth, feat, ranks_depth, runs, feat_runs, pixel_groups)


def _backward(ctx, grad):
    depth, feat, ranks_depth, runs, feat_runs, pixel_groups = ctx.saved_tensors
    need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gd, gf = _bev_pool_bwd(grad.contiguous(), depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth,
                           need_feat)
    return (gd if need_depth else None, gf if need_feat else None) + (None,) * 9


_bev_pool_fwd.register_autograd(_backward, setup_context=_setup_context)


class _Program:
    """The launches of one plan for one (dtype, C, device, thread) in eager mode, for four-vector rows: recorded once
    with the plan's arrays set (:class:`~dgbev_warp.warp_runtime.BoundLaunch`), so that a call sets only depth, feat,
    the run weights and the outputs. The same sums, in the same order, as :func:`_fwd_impl` / :func:`_bwd_impl`, so
    the same results bit for bit. No output needs a zero fill: the sums' schedules also cover the rows without runs
    (cells, feature pixels), written as zeros, and the backward's first launch
    (:func:`run_grad_depth_weight_vec4_kernel`: the depth gradient, the pixel-order run weights) writes a zero into
    every depth entry no run reads; the feature gradient's sums are the second. Other rows (float64, C % 4 != 0) and
    a backward of one input only go through those functions."""

    def __init__(self, plan: PoolPlan, dtype: torch.dtype, C: int, device: torch.device):
        init()
        self._plan = weakref.ref(plan)  # (the plan holds its programs: a strong reference back would be a cycle)
        self.dtype, self.C, self.device, self.bev_shape = dtype, C, device, plan.bev_shape
        b, nz, ny, nx = plan.bev_shape
        self.n_cells = b * nz * ny * nx
        self.ranks_depth = plan._kernel_ranks()[0]
        self.runs = plan._runs()
        self.schedule = plan._schedule()
        self.v4 = _vec4(dtype, C)
        self.recorded = self.v4 is not None and self.runs.shape[1] > 0
        # the backward's first launch has an item per run (twice) and per depth entry: int32 item numbers
        self.fused_bwd = 2 * self.runs.shape[1] + math.prod(plan.input_shape) <= _MAX_ITEMS
        self._bwd = None
        if not self.recorded:
            return
        direct, chunks, long = self.schedule
        direct = self.cell_rows = plan._cell_rows()  # [3, n_cells], built with the schedule (no device work here)
        self.n_chunks = chunks.shape[1]
        quads, R = C // 4, self.runs.shape[1]
        stub = torch.empty(0, dtype=dtype, device=device)
        f32 = torch.empty(0, dtype=torch.float32, device=device)
        v = lambda t, vt=self.v4: Typed(t.view(-1, 4), vt)  # noqa: E731
        runs = self.runs
        self.weights = self._bind(K.run_weight_kernel, R, 1, lambda a, b: [stub, self.ranks_depth, runs[0][a:b],
                                                                           runs[1][a:b], f32],
                                  {0: 1, 4: 1}, sliced={1: 1}, work=lambda: runs[1])
        sum_kernel, per_row = _sum_kernel(device, C)
        self.sums = [(self._bind(sum_kernel, sched.shape[1], per_row,
                                 lambda a, b, sched=sched, to_out=to_out: [
                                     f32, v(stub), runs[3], sched[0][a:b], sched[1][a:b], sched[2][a:b], quads,
                                     v(stub) if to_out else v(f32, wp.vec4f)],
                                 {0: 1, 1: 4, 7: 4}, work=lambda sched=sched: sched[1] + 1), to_out)
                     for sched, to_out in ((direct, True), (chunks, False)) if sched.shape[1]]
        self.reduce = self._bind(K.chunk_reduce_vec4_kernel, long.shape[1], quads,
                                 lambda a, b: [v(f32, wp.vec4f), long[0][a:b], long[1][a:b], long[2][a:b], quads,
                                               v(stub)],
                                 {0: 4, 5: 4}, work=lambda: long[2]) if long.shape[1] else None

    @property
    def plan(self) -> PoolPlan:
        """The plan this program was recorded for (held weakly: whoever calls the program holds the plan)."""
        return plan_of(self._plan)

    def _bind(self, kernel, n_items: int, per_item: int, inputs_for, variable: dict[int, int],
              sliced: dict[int, int] | None = None, work=None):
        """The recorded launch of ``kernel`` over ``n_items`` items of ``per_item`` threads: one
        :class:`BoundLaunch` with ``inputs_for(0, n_items)``, or on a CPU with the threads for it a
        :class:`PartedLaunch` over item ranges of about equal ``work()`` (a cost per item; each part's fixed arrays
        ``inputs_for(lo, hi)``; ``sliced``: the changing tensors indexed by item). Every kernel bound here writes
        disjoint rows per item (no atomics), so the parts' results are those of one launch, bit for bit."""
        parts = cpu_parts(n_items, self.device)
        if parts == 1:
            return BoundLaunch(kernel, n_items * per_item, inputs_for(0, n_items), self.device, variable)
        ranges = balanced_ranges(n_items, parts, None if work is None else work().cpu())
        return PartedLaunch(ranges, lambda a, b: BoundLaunch(kernel, (b - a) * per_item, inputs_for(a, b), self.device,
                                                             variable), sliced)

    def forward(self, depth: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """The pooled BEV ``[B, nz*C, ny, nx]`` (as :func:`_to_bev` lays it out)."""
        if not self.recorded:
            return _to_bev(_fwd_impl(depth, feat, self.ranks_depth, self.runs, *self.schedule, self.n_cells),
                           self.bev_shape)
        feat = aligned(feat)
        b, nz, ny, nx = self.bev_shape
        if nz == 1:  # the kernels' cell rows are this tensor's memory: no view or copy to make
            out = torch.empty((b, self.C, ny, nx), dtype=self.dtype, device=self.device,
                              memory_format=torch.channels_last)
        else:
            out = torch.empty(self.n_cells, self.C, dtype=self.dtype, device=self.device)
        w = torch.empty(self.runs.shape[1], dtype=torch.float32, device=self.device)
        self.weights(depth, w)
        partial = None
        for launch_sum, to_out in self.sums:
            if not to_out:
                partial = torch.empty(self.n_chunks, self.C, dtype=torch.float32, device=self.device)
            launch_sum(w, feat, out if to_out else partial)
        if self.reduce is not None:
            self.reduce(partial, out)
        return out if nz == 1 else _to_bev(out, self.bev_shape)

    def grad_rows(self, grad: torch.Tensor) -> torch.Tensor:
        """A gradient of the forward's output as what :meth:`backward` reads: itself when it is laid out as the
        forward's output (channels_last, nz == 1; the kernels read its memory as cell rows), else contiguous
        ``[B*nz*ny*nx, C]`` rows."""
        if self.recorded and self.bev_shape[1] == 1 and grad.is_contiguous(memory_format=torch.channels_last):
            return grad
        return _to_rows(grad, self.bev_shape, self.C)

    def backward_of(self, grad, depth, feat, need_depth: bool, need_feat: bool):
        """The gradients of ``grad`` (the layout :meth:`forward` returned), for :class:`EagerProgramPool`: the recorded
        launches for a plain tensor, the custom op otherwise."""
        if direct_call_ok(grad, depth, feat):
            return self.backward(self.grad_rows(grad), depth, feat, need_depth, need_feat)
        return _bev_pool_bwd(_to_rows(grad, self.bev_shape, self.C), depth, feat, self.ranks_depth, self.runs,
                             *self.plan._feat_runs(), need_depth, need_feat)

    def backward(self, grad_out, depth, feat, need_depth: bool, need_feat: bool):
        if not (self.recorded and self.fused_bwd and need_depth and need_feat):  # (one gradient only: the op's body)
            rows = grad_out if grad_out.dim() == 2 else _to_rows(grad_out, self.bev_shape, self.C)
            return _bwd_impl(rows, depth, feat, self.ranks_depth, self.runs, *self.plan._feat_runs(), need_depth,
                             need_feat)
        if self._bwd is None:
            self._bwd = self._record_bwd()
        first, sum_launch = self._bwd
        grad_out, feat = aligned(grad_out), aligned(feat)
        grad_depth = torch.empty_like(depth)  # every entry written: the runs' bins and a zero in all others
        grad_feat = torch.empty_like(feat)  # every pixel's row is written
        w = torch.empty(self.runs.shape[1], dtype=torch.float32, device=self.device)
        first(grad_out, feat, depth, grad_depth, w)  # the depth gradient, the run weights by pixel, the zeros
        sum_launch(w, grad_out, grad_feat)
        return grad_depth, grad_feat

    def _record_bwd(self):
        """The backward's two launches: :func:`run_grad_depth_weight_vec4_kernel` over the runs (depth gradient), the
        pixel-sorted runs (their weights) and every depth entry (zeros where no run reads), then the feature
        gradient's sums over the runs by pixel."""
        C, dev = self.C, self.device
        feat_runs = self.plan._feat_runs()[0]
        groups = self.plan._pixel_rows()  # [3, every feature pixel] (built with the pixel-sorted runs)
        covered = self.plan._covered()  # [B*N*D*fH*fW] uint8
        run_order = self.plan._run_order()  # [R] the runs in the order the depth gradient takes them
        quads, R = C // 4, self.runs.shape[1]
        n_depth = covered.shape[0]
        stub = torch.empty(0, dtype=self.dtype, device=dev)
        f32 = torch.empty(0, dtype=torch.float32, device=dev)
        v = lambda t: Typed(t.view(-1, 4), self.v4)  # noqa: E731
        runs, rd = self.runs, self.ranks_depth
        self._bwd_arrays = [feat_runs, groups, covered, run_order]

        def work():  # cost per item: a run's quads and points, a pixel-order run's points, one byte per depth entry
            return torch.cat([runs[1][run_order.long()] + quads, feat_runs[1],
                              torch.ones(n_depth, dtype=runs.dtype, device=dev)])

        first = self._bind(K.run_grad_depth_weight_vec4_kernel, 2 * R + n_depth, 1,
                           lambda a, b: [v(stub), v(stub), stub, rd, runs, run_order, feat_runs[0], feat_runs[1],
                                         covered, quads, R, a, stub, f32],
                           {0: 4, 1: 4, 2: 1, 12: 1, 13: 1}, work=work)
        sum_kernel, per_row = _sum_kernel(dev, C)
        sum_launch = self._bind(sum_kernel, groups.shape[1], per_row,
                                lambda a, b: [f32, v(stub), feat_runs[2], groups[0][a:b], groups[1][a:b],
                                              groups[2][a:b], quads, v(stub)],
                                {0: 1, 1: 4, 7: 4}, work=lambda: groups[1] + 1)
        return first, sum_launch


def _program(plan: PoolPlan, dtype: torch.dtype, C: int, device: torch.device) -> _Program:
    """The plan's :class:`_Program` for this dtype, C, device and thread (made on first use, dropped with the plan's
    derived arrays when it is validated again)."""
    programs = plan._cache.get("programs")
    if programs is None:
        programs = plan._cache["programs"] = {}
    key = (dtype, C, device, threading.get_ident())
    prog = programs.get(key)
    if prog is None:
        prog = programs[key] = _Program(plan, dtype, C, device)
    return prog


def _to_bev(out: torch.Tensor, bev_shape) -> torch.Tensor:
    """``[B*nz*ny*nx, C]`` cell rows as ``[B, nz*C, ny, nx]``: a permuted view (channels_last strides) when nz == 1,
    else a copy with the channels stacked z-major."""
    b, nz, ny, nx = bev_shape
    C = out.shape[-1]
    if nz == 1:
        return out.view(b, ny, nx, C).permute(0, 3, 1, 2)
    return out.view(b, nz, ny, nx, C).permute(0, 1, 4, 2, 3).reshape(b, nz * C, ny, nx)


def _to_rows(grad: torch.Tensor, bev_shape, C: int) -> torch.Tensor:
    """The inverse of :func:`_to_bev` for a gradient ``[B, nz*C, ny, nx]``: contiguous ``[B*nz*ny*nx, C]``."""
    b, nz, ny, nx = bev_shape
    if nz == 1:  # (one copy of a permuted view: fewer torch calls than the general case's)
        return grad.permute(0, 2, 3, 1).contiguous().view(b * ny * nx, C)
    return grad.reshape(b, nz, C, ny, nx).permute(0, 1, 3, 4, 2).contiguous().view(b * nz * ny * nx, C)


# -------------------------------------------------------------------------------------------------- validation helpers
def _mismatch(letters: str, got, want) -> str:
    """Which named sizes differ, e.g. ``"D is 2, not 3"`` (``letters``: one per dim, ``H``/``W`` mean fH/fW)."""
    names = {"H": "fH", "W": "fW"}
    return ", ".join(f"{names.get(k, k)} is {g}, not {w}" for k, g, w in zip(letters, got, want) if g != w)


# ---------------------------------------------------------------------------------------------------------- public API
def bev_pool(depth: torch.Tensor, feat: torch.Tensor, plan: PoolPlan | FrustumPlan,
             backend: str = "warp") -> torch.Tensor:
    """Pool ``depth ⊗ feat`` into BEV cells with a :class:`PoolPlan` or a
    :class:`~dgbev_warp.ops.frustum_plan.FrustumPlan`; differentiable w.r.t. ``depth`` and ``feat`` (the Warp
    backend to first order: a gradient of its gradient raises a ``RuntimeError``; ``backend="torch"`` has both).

    Convention: see the module docstring; output ``[B, nz*C, ny, nx]`` in the input dtype, channel ``z*C + c``.

    Args:
        depth: ``[B, N, D, fH, fW]`` float16/bfloat16/float32/float64, contiguous, on the plan's device.
        feat: ``[B, N, fH, fW, C]``, same dtype and device, contiguous.
        plan: from :func:`~dgbev_warp.ops.pool_plan.build_pool_plan` for exactly this ``(B, N, D, fH, fW)``. Any
            other plan (built by hand, a ``dataclasses.replace`` copy, one whose ``ranks`` were written in place) is
            checked in full once (:meth:`~dgbev_warp.ops.pool_plan.PoolPlan.validate`: a few device syncs) before
            its indices reach a kernel; a sealed, unchanged plan costs host reads only. Or from
            :func:`~dgbev_warp.ops.frustum_plan.build_frustum_plan` (no host read to build or use; the same sums in
            another order, so results agree to rounding, not bit for bit).
        backend: ``"warp"`` (the Warp kernels) or ``"torch"`` (the pure-torch reference).

    Raises ``TypeError``/``ValueError`` naming the argument (``depth``, ``feat``, ``plan.<field>``) and what was
    expected: a bad plan, or inputs whose dtype, device or ``(B, N, D, fH, fW)`` do not match it.

    Inside ``torch.jit.trace`` the checks run once, on the trace-time inputs, and the graph records the custom op
    with the plan's arrays as constants (the op itself refuses a replay whose shapes do not fit the plan); inside
    ``torch.export`` a ``PoolPlan`` must be prepared first (:meth:`~dgbev_warp.ops.pool_plan.PoolPlan.prepare`).
    """
    if torch.jit.is_tracing():  # the checks (and the plan's preparation) on the trace-time inputs, outside the graph
        with jit_trace_paused(), torch.no_grad():
            C, frustum = _checked(depth, feat, plan, backend)
            if not frustum and backend == "warp":
                plan.prepare(backward=True)
        # recorded: the custom ops (or torch), the same graph with or without grad (the trace's check runs without)
        return _pooled(depth, feat, plan, backend, frustum, C, True)
    C, frustum = _checked(depth, feat, plan, backend)
    if backend == "warp":  # forward-mode tangents (none without an open dual level: one attribute read)
        found = tangents_of(depth=depth, feat=feat)
        if found:
            return bilinear_dual(lambda d, f: bev_pool(d, f, plan), depth, feat, found)
    needs_grad = torch.is_grad_enabled() and (depth.requires_grad or feat.requires_grad)
    return _pooled(depth, feat, plan, backend, frustum, C, needs_grad)


def _checked(depth, feat, plan, backend: str) -> tuple[int, bool]:
    """:func:`bev_pool`'s checks (the plan validated once, prepared outside a ``torch.compile`` trace, refused in a
    CUDA graph capture if it still needs host reads): ``(C, whether plan is a FrustumPlan)``."""
    if backend not in ("warp", "torch"):
        raise ValueError(f"backend must be 'warp' or 'torch', got {backend!r}")
    frustum = isinstance(plan, FrustumPlan)
    if frustum:
        if plan._token is not _FRUSTUM_TOKEN:
            raise TypeError("plan: a FrustumPlan must come from build_frustum_plan (its arrays are not checked)")
    elif not isinstance(plan, PoolPlan):
        raise TypeError(f"plan must be a PoolPlan (from build_pool_plan) or a FrustumPlan (from build_frustum_plan), "
                        f"got {type(plan).__name__}")
    elif capturing(depth):
        check_capturable(plan, depth, feat, backend)
    elif torch.compiler.is_compiling() and backend == "warp":
        prepare_outside_trace(plan, depth, feat)
    if not frustum:  # host reads only for a sealed, unchanged plan; a full check of its indices once for any other
        plan.ensure_valid()
    check_pool_float("depth", depth, 5)
    check_pool_float("feat", feat, 5)
    if feat.dtype != depth.dtype:
        raise TypeError(f"feat must have depth's dtype {depth.dtype}, got {feat.dtype}")
    if depth.device != plan.device:
        raise ValueError(f"depth must be on the plan's device {plan.device}, got {depth.device}")
    if feat.device != plan.device:
        raise ValueError(f"feat must be on the plan's device {plan.device}, got {feat.device}")
    B, N, D, fH, fW = plan.input_shape
    if tuple(depth.shape) != plan.input_shape:
        raise ValueError(f"depth must have the plan's shape [B, N, D, fH, fW] = {list(plan.input_shape)}, got "
                         f"{list(depth.shape)} ({_mismatch('BNDHW', depth.shape, plan.input_shape)})")
    if tuple(feat.shape[:4]) != (B, N, fH, fW):
        raise ValueError(f"feat must have shape [B, N, fH, fW, C] = [{B}, {N}, {fH}, {fW}, C] to match the plan, got "
                         f"{list(feat.shape)} ({_mismatch('BNHW', feat.shape[:4], (B, N, fH, fW))})")
    C = int(feat.shape[-1])
    b, nz, ny, nx = plan.bev_shape
    if b * nz * C * ny * nx > _INT32_MAX:
        raise ValueError(f"feat has C={C} channels: the output {list(plan.output_shape(C))} would have more than "
                         "2**31-1 elements")
    return C, frustum


def _pooled(depth, feat, plan, backend: str, frustum: bool, C: int, needs_grad: bool) -> torch.Tensor:
    """The pooled BEV of checked inputs: the reference, the recorded launches (eager) or the custom ops."""
    b, nz, ny, nx = plan.bev_shape
    if frustum:
        if backend == "torch":
            out = frustum_cells_reference(depth, feat, plan).to(depth.dtype)
        else:
            out = frustum_cells(depth, feat, plan, needs_grad)
    elif backend == "torch":
        return bev_pool_plan_reference(depth, feat, plan)
    elif direct_call_ok(depth, feat):  # eager: the plan's recorded launches
        prog = _program(plan, depth.dtype, C, depth.device)
        if needs_grad:
            return EagerProgramPool.apply(depth, feat, prog)
        return prog.forward(depth, feat)
    elif needs_grad:  # traced (torch.compile, torch.jit.trace) or a tensor subclass: the custom ops
        out = _bev_pool_fwd(depth, feat, plan._kernel_ranks()[0], plan._runs(), *plan._schedule(),
                            *plan._feat_runs(), b * nz * ny * nx, list(plan.input_shape))  # [B*nz*ny*nx, C]
    else:
        out = _bev_pool_fwd(depth, feat, plan._kernel_ranks()[0], plan._runs(), *plan._schedule(),
                            *_empty_feat_runs(plan.device), b * nz * ny * nx, list(plan.input_shape))
    return _to_bev(out, plan.bev_shape)  # [B*nz*ny*nx, C] -> [B, nz*C, ny, nx]


_EMPTY: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _empty_feat_runs(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Empty ``(feat_runs [3, 0], pixel_groups [3, 0])``: the pixel-sorted runs of a call that needs no backward (made
    once per device, except while a graph is traced: ``torch.export`` would keep its fake tensors)."""
    return _device_constant(_EMPTY, (device,), lambda: (torch.zeros(3, 0, dtype=torch.int32, device=device),
                                                        torch.zeros(3, 0, dtype=torch.int32, device=device)))


def bev_pool_from_geometry(
    depth: torch.Tensor, feat: torch.Tensor, geometry: torch.Tensor, grid: BEVGrid, backend: str = "warp"
) -> torch.Tensor:
    """:func:`build_pool_plan` + :func:`bev_pool`: ``[B, nz*C, ny, nx]``."""
    return bev_pool(depth, feat, build_pool_plan(geometry, grid), backend=backend)

