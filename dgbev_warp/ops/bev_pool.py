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
With ``nz == 1`` :func:`bev_pool` returns a permuted *view* of that buffer, i.e. a ``[B, C, ny, nx]`` tensor in
``torch.channels_last`` memory format (convolutions take it as is; call ``.contiguous()`` before ``.view``). With
``nz > 1`` the z-major channel stacking needs a copy and the result is contiguous. :func:`bev_pool_v2` always
returns a contiguous tensor, as BEVDet's op does.

Determinism: the kernels work on the plan's *runs* (the depth bins of one camera ray inside one cell, see
:func:`~dgbev_warp.ops.pool_plan.runs_of`). The forward is one launch: one thread per (cell, channels) over the
cell's runs in plan order (cells with more than ``plan.max_chunk`` runs in chunks, then a launch adds the chunks in
order), after a launch that sums each run's depths into its weight; the backward is one thread per run for
``depth`` (a dot product over channels, written to the run's depth bins) and one per (feature pixel, channels) for
``feat`` over the runs sorted by pixel (:mod:`dgbev_warp.kernels.bev_pool_two_pass`; float64 and C % 4 != 0 run the
one-pass scalar kernels of :mod:`dgbev_warp.kernels.bev_pool`, which sum the weights inside the threads). No float atomics anywhere, so results
are bitwise reproducible. float16 / bfloat16 (Warp's native ``wp.float16`` / ``wp.bfloat16``, no conversion at the
boundary), float32 and float64 inputs are accepted; sums run in float32 (float64 for float64 inputs) and the output
has the input dtype. No ``[points, C]`` tensor is materialised; the scratch is one weight per run and the chunks'
partial rows.

Host work per eager call: the plan records its launches once per (dtype, C, device, thread) with its index arrays
set (``_Program``), so a call checks its inputs, compares the plan's seal, allocates the zeroed output (and, with
grad, two zeroed gradients) and sets the changing pointers of its recorded launches;
``docs/benchmarks.md`` has the measurements.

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

import operator
import threading

import torch
import warp as wp

from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.kernels import bev_pool_two_pass as K2
from dgbev_warp.ops.bev_pool_v2 import BevPoolV2IndexError, bev_pool_v2, check_bev_pool_v2
from dgbev_warp.ops.frustum_plan import _TOKEN as _FRUSTUM_TOKEN
from dgbev_warp.ops.frustum_plan import FrustumPlan, build_frustum_plan
from dgbev_warp.ops.frustum_plan import pool_cells as frustum_cells
from dgbev_warp.ops.frustum_plan import pool_cells_reference as frustum_cells_reference
from dgbev_warp.ops.pool_plan import PoolPlan, build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_plan_reference
from dgbev_warp.warp_runtime import BoundLaunch, Typed, direct_call_ok, init, launch

__all__ = ["bev_pool", "bev_pool_v2", "check_bev_pool_v2", "BevPoolV2IndexError", "plan_from_bevdet",
           "bev_pool_from_geometry", "build_frustum_plan", "FrustumPlan", "SUPPORTED_DTYPES"]

SUPPORTED_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_INT32_MAX = 2**31 - 1


def _zero(dtype: torch.dtype):
    return wp.float64(0.0) if dtype == torch.float64 else wp.float32(0.0)


def _vec4(dtype: torch.dtype, channels: int):
    """The Warp 4-vector type of the four-channels-per-thread kernels, or None (C % 4 != 0, or float64)."""
    if channels <= 0 or channels % 4:
        return None
    entry = K.VEC4.get(str(dtype).removeprefix("torch."))
    return entry[1] if entry else None


def _acc(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


_NO_PARTIAL: dict[tuple, torch.Tensor] = {}  # (device, dtype, C) -> an empty [0, C] partial buffer


def _partial(n: int, C: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The chunks' partial rows ``[n, C]`` in the accumulator type (an empty buffer, made once, when there are none)."""
    if n:
        return torch.empty(n, C, dtype=dtype, device=device)
    key = (device, dtype, C)
    empty = _NO_PARTIAL.get(key)
    if empty is None:
        empty = _NO_PARTIAL[key] = torch.empty(0, C, dtype=dtype, device=device)
    return empty


# ----------------------------------------------------------------------------------------------- custom ops (no checks)
# The index arrays travel packed (``runs [4, R]``: rows start, length, cell, pixel; ``feat_runs [3, R]``: start,
# length, cell in pixel order; a schedule: ``[3, *]`` tensors of ``interval_schedule``), and as plain tensor
# arguments, not lists: torch's autograd wrapper of a custom op spends time quadratic in the argument count
# (``fill_defaults``: ≈ 39 µs per call for 13 arguments, ≈ 9 µs for 6, on the CPU of the CI VM), and a
# ``list[Tensor]`` argument costs more than its tensors passed one by one (a no-op op with this signature, with grad:
# 69 µs with two lists of three, 45 µs with the same tensors as separate arguments).
def _two_pass(device: torch.device, v4) -> bool:
    """The kernels a call runs: for four-vector rows (C % 4 == 0, float16/bfloat16/float32) the two-pass ones
    (:mod:`dgbev_warp.kernels.bev_pool_two_pass`: the run weights first, then the sums), measured about 2× faster
    than the one-pass kernels of :mod:`dgbev_warp.kernels.bev_pool` on an H200 and on the 2-core CPU
    (``python -m dgbev_warp.bench.pool_sweep``); the one-pass scalar kernels for the rest (float64, C % 4 != 0)."""
    return v4 is not None


def _sum_kernel(device: torch.device, C: int):
    """The two-pass interval-sum kernel and its threads per interval: on the CPU (C % 16 == 0) sixteen channels per
    thread (it runs a launch's threads one after another), else four."""
    if device.type == "cpu" and C % 16 == 0:
        return K2.run_sum_vec4x4_kernel, C // 16
    return K2.run_sum_vec4_kernel, C // 4


def _fwd_impl(depth, feat, ranks_depth, runs, direct, chunks, long, n_cells: int) -> torch.Tensor:
    """Forward: ``[n_cells, C]``, cell-major and channel-last; one launch (two when some cell has more than
    ``max_chunk`` runs). The body of the custom op ``bev_pool_fwd``; the public functions call it directly when no
    autograd graph is needed in eager mode (``direct_call_ok``)."""
    init()
    C = feat.shape[-1]
    dev = feat.device
    out = torch.zeros(n_cells, C, dtype=feat.dtype, device=dev)
    if runs.shape[1] == 0 or C == 0:
        return out
    v4 = _vec4(feat.dtype, C)
    acc = _acc(feat.dtype)
    partial = _partial(chunks.shape[1], C, acc, dev)  # [n_chunks, C]
    m = direct.shape[1] + chunks.shape[1]
    if _two_pass(dev, v4):
        quads = C // 4
        w = torch.empty(runs.shape[1], dtype=torch.float32, device=dev)  # [R] run weights
        launch(K2.run_weight_kernel, runs.shape[1], [depth.view(-1), ranks_depth, runs[0], runs[1], w], dev)
        sum_kernel, per_row = _sum_kernel(dev, C)
        for sched, dst, vt in ((direct, out, v4), (chunks, partial, wp.vec4f)):
            if sched.shape[1]:
                launch(sum_kernel, sched.shape[1] * per_row,
                       [w, Typed(feat.view(-1, 4), v4), runs[3], sched[0], sched[1], sched[2], quads,
                        Typed(dst.view(-1, 4), vt)], dev)
        if long.shape[1]:
            launch(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                   [Typed(partial.view(-1, 4), wp.vec4f), long[0], long[1], long[2], quads,
                    Typed(out.view(-1, 4), v4)], dev)
    elif v4 is not None:
        quads = C // 4
        # the CPU runs a launch's threads one after another: there, fewer and wider threads (16 channels each)
        wide = dev.type == "cpu" and C % 16 == 0
        kernel, per_row = (K.pool_sum_vec4x4_kernel, C // 16) if wide else (K.pool_sum_vec4_kernel, quads)
        launch(kernel, m * per_row, [depth.view(-1), ranks_depth, runs, Typed(feat.view(-1, 4), v4), direct, chunks,
                                     quads, Typed(out.view(-1, 4), v4), Typed(partial.view(-1, 4), wp.vec4f)], dev)
        if long.shape[1]:
            launch(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                   [Typed(partial.view(-1, 4), wp.vec4f), long[0], long[1], long[2], quads,
                    Typed(out.view(-1, 4), v4)], dev)
    else:
        launch(K.pool_sum_kernel, m * C, [depth.view(-1), ranks_depth, runs, feat.view(-1), direct, chunks, C,
                                         out.view(-1), partial.view(-1)], dev)
        if long.shape[1]:
            launch(K.chunk_reduce_kernel, long.shape[1] * C,
                   [partial.view(-1), long[0], long[1], long[2], C, out.view(-1)], dev)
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
) -> torch.Tensor:
    """Forward as a custom op (autograd, ``torch.compile``, ``opcheck``): :func:`_fwd_impl`."""
    return _fwd_impl(depth, feat, ranks_depth, runs, direct, chunks, long, n_cells)


@_bev_pool_fwd.register_fake
def _(depth, feat, ranks_depth, runs, direct, chunks, long, feat_runs, pixel_groups, n_cells):
    return feat.new_empty((n_cells, feat.shape[-1]))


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
    """The body of the custom op ``bev_pool_bwd``: one launch for both gradients (eager calls run the same launch
    through :class:`_Program`)."""
    init()
    C = feat.shape[-1]
    grad_depth, grad_feat = torch.zeros_like(depth), torch.zeros_like(feat)
    r = runs.shape[1]
    if r == 0 or C == 0 or not (need_depth or need_feat):
        return grad_depth, grad_feat
    dev = feat.device
    n_depth_threads = r if need_depth else 0
    v4 = _vec4(feat.dtype, C)
    if _two_pass(dev, v4):
        quads = C // 4
        if need_depth:
            launch(K2.run_grad_depth_vec4_kernel, r, [Typed(grad_out.view(-1, 4), v4), Typed(feat.view(-1, 4), v4),
                                                      ranks_depth, runs, quads, grad_depth.view(-1)], dev)
        if need_feat:
            w = torch.empty(r, dtype=torch.float32, device=dev)  # [R] run weights, pixel order
            launch(K2.run_weight_kernel, r, [depth.view(-1), ranks_depth, feat_runs[0], feat_runs[1], w], dev)
            sum_kernel, per_row = _sum_kernel(dev, C)
            launch(sum_kernel, pixel_groups.shape[1] * per_row,
                   [w, Typed(grad_out.view(-1, 4), v4), feat_runs[2], pixel_groups[0], pixel_groups[1],
                    pixel_groups[2], quads, Typed(grad_feat.view(-1, 4), v4)], dev)
    elif v4 is not None:
        quads = C // 4
        per_thread = 4 if dev.type == "cpu" and quads % 4 == 0 else 1  # the CPU: 16 channels per feat thread
        n_feat_threads = pixel_groups.shape[1] * (quads // per_thread) if need_feat else 0
        launch(K.pool_grad_vec4_kernel, n_depth_threads + n_feat_threads,
               [Typed(grad_out.view(-1, 4), v4), depth.view(-1), Typed(feat.view(-1, 4), v4), ranks_depth, runs,
                feat_runs, pixel_groups, n_depth_threads, quads, per_thread, grad_depth.view(-1),
                Typed(grad_feat.view(-1, 4), v4)], dev)
    else:
        n_feat_threads = pixel_groups.shape[1] * C if need_feat else 0
        launch(K.pool_grad_kernel, n_depth_threads + n_feat_threads,
               [grad_out.view(-1), depth.view(-1), feat.view(-1), ranks_depth, runs, feat_runs, pixel_groups,
                n_depth_threads, C, _zero(feat.dtype), grad_depth.view(-1), grad_feat.view(-1)], dev)
    return grad_depth, grad_feat


@_bev_pool_bwd.register_fake
def _(grad_out, depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth, need_feat):
    return torch.empty_like(depth), torch.empty_like(feat)


def _setup_context(ctx, inputs, output):
    depth, feat, ranks_depth, runs, _, _, _, feat_runs, pixel_groups, _ = inputs
    ctx.save_for_backward(depth, feat, ranks_depth, runs, feat_runs, pixel_groups)


def _backward(ctx, grad):
    depth, feat, ranks_depth, runs, feat_runs, pixel_groups = ctx.saved_tensors
    need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gd, gf = _bev_pool_bwd(grad.contiguous(), depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth,
                           need_feat)
    return (gd if need_depth else None, gf if need_feat else None) + (None,) * 8


_bev_pool_fwd.register_autograd(_backward, setup_context=_setup_context)


class _Program:
    """The launches of one plan for one (dtype, C, device, thread) in eager mode: recorded once with the plan's arrays
    set (:class:`~dgbev_warp.warp_runtime.BoundLaunch`), so that a call sets only depth, feat and the outputs. The same
    kernels and arguments as :func:`_fwd_impl` / :func:`_bwd_impl`, so the same results bit for bit."""

    def __init__(self, plan: PoolPlan, dtype: torch.dtype, C: int, device: torch.device):
        init()
        self.plan, self.dtype, self.C, self.device = plan, dtype, C, device
        b, nz, ny, nx = plan.bev_shape
        self.n_cells = b * nz * ny * nx
        self.ranks_depth = plan._kernel_ranks()[0]
        self.runs = plan._runs()
        direct, chunks, long = plan._schedule()
        self.acc = _acc(dtype)
        self.n_chunks = chunks.shape[1]
        self.v4 = _vec4(dtype, C)
        self.empty = self.runs.shape[1] == 0 or C == 0
        self._bwd = None
        if self.empty:
            return
        stub = torch.empty(0, dtype=dtype, device=device)
        acc_stub = torch.empty(0, dtype=self.acc, device=device)
        m = direct.shape[1] + chunks.shape[1]
        self.two_pass = _two_pass(device, self.v4)
        R = self.runs.shape[1]
        if self.two_pass:
            quads = C // 4
            v = lambda t, vt: Typed(t.view(-1, 4), vt)  # noqa: E731
            f32 = torch.empty(0, dtype=torch.float32, device=device)
            self.weights = BoundLaunch(K2.run_weight_kernel, R, [stub, self.ranks_depth, self.runs[0], self.runs[1], f32],
                                       device, {0: 1, 4: 1})
            sum_kernel, per_row = _sum_kernel(device, C)
            self.sums = [BoundLaunch(sum_kernel, sched.shape[1] * per_row,
                                     [f32, v(stub, self.v4), self.runs[3], sched[0], sched[1], sched[2], quads,
                                      v(stub if to_out else acc_stub, self.v4 if to_out else wp.vec4f)],
                                     device, {0: 1, 1: 4, 7: 4})
                         for sched, to_out in ((direct, True), (chunks, False)) if sched.shape[1]]
            self.sums_to_out = [to_out for sched, to_out in ((direct, True), (chunks, False)) if sched.shape[1]]
            self.reduce = BoundLaunch(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                                      [v(acc_stub, wp.vec4f), long[0], long[1], long[2], quads, v(stub, self.v4)],
                                      device, {0: 4, 5: 4}) if long.shape[1] else None
        elif self.v4 is not None:
            quads = C // 4
            wide = device.type == "cpu" and C % 16 == 0
            kernel, per_row = (K.pool_sum_vec4x4_kernel, C // 16) if wide else (K.pool_sum_vec4_kernel, quads)
            v = lambda t, vt: Typed(t.view(-1, 4), vt)  # noqa: E731
            self.fwd = BoundLaunch(kernel, m * per_row, [stub, self.ranks_depth, self.runs, v(stub, self.v4), direct,
                                                         chunks, quads, v(stub, self.v4), v(acc_stub, wp.vec4f)],
                                   device, {0: 1, 3: 4, 7: 4, 8: 4})
            self.reduce = BoundLaunch(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                                      [v(acc_stub, wp.vec4f), long[0], long[1], long[2], quads, v(stub, self.v4)],
                                      device, {0: 4, 5: 4}) if long.shape[1] else None
        else:
            self.fwd = BoundLaunch(K.pool_sum_kernel, m * C, [stub, self.ranks_depth, self.runs, stub, direct, chunks,
                                                              C, stub, acc_stub], device, {0: 1, 3: 1, 7: 1, 8: 1})
            self.reduce = BoundLaunch(K.chunk_reduce_kernel, long.shape[1] * C,
                                      [acc_stub, long[0], long[1], long[2], C, stub], device,
                                      {0: 1, 5: 1}) if long.shape[1] else None

    def forward(self, depth: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(self.n_cells, self.C, dtype=self.dtype, device=self.device)
        if self.empty:
            return out
        partial = _partial(self.n_chunks, self.C, self.acc, self.device)
        if self.two_pass:
            w = torch.empty(self.runs.shape[1], dtype=torch.float32, device=self.device)
            self.weights(depth, w)
            for launch_sum, to_out in zip(self.sums, self.sums_to_out):
                launch_sum(w, feat, out if to_out else partial)
        else:
            self.fwd(depth, feat, out, partial)
        if self.reduce is not None:
            self.reduce(partial, out)
        return out

    def backward(self, grad_out, depth, feat, need_depth: bool, need_feat: bool):
        grad_depth, grad_feat = torch.zeros_like(depth), torch.zeros_like(feat)
        if self.empty or not (need_depth or need_feat):
            return grad_depth, grad_feat
        key = (need_depth, need_feat)
        if self._bwd is None or self._bwd[0] != key:
            self._bwd = (key, self._record_bwd(need_depth, need_feat))
        if self.two_pass:
            depth_launch, weight_launch, sum_launch = self._bwd[1]
            if depth_launch is not None:
                depth_launch(grad_out, feat, grad_depth)
            if weight_launch is not None:
                w = torch.empty(self.runs.shape[1], dtype=torch.float32, device=self.device)
                weight_launch(depth, w)
                sum_launch(w, grad_out, grad_feat)
        else:
            self._bwd[1](grad_out, depth, feat, grad_depth, grad_feat)
        return grad_depth, grad_feat

    def _record_bwd(self, need_depth: bool, need_feat: bool) -> BoundLaunch:
        C, dev = self.C, self.device
        feat_runs, groups = self.plan._feat_runs()
        r = self.runs.shape[1]
        nd = r if need_depth else 0
        stub = torch.empty(0, dtype=self.dtype, device=dev)
        if self.two_pass:
            quads = C // 4
            v = lambda t: Typed(t.view(-1, 4), self.v4)  # noqa: E731
            f32 = torch.empty(0, dtype=torch.float32, device=dev)
            depth_launch = BoundLaunch(K2.run_grad_depth_vec4_kernel, r, [v(stub), v(stub), self.ranks_depth, self.runs,
                                                                          quads, stub], dev,
                                       {0: 4, 1: 4, 5: 1}) if need_depth else None
            weight_launch = BoundLaunch(K2.run_weight_kernel, r, [stub, self.ranks_depth, feat_runs[0], feat_runs[1],
                                                                  f32], dev, {0: 1, 4: 1}) if need_feat else None
            sum_kernel, per_row = _sum_kernel(dev, C)
            sum_launch = BoundLaunch(sum_kernel, groups.shape[1] * per_row,
                                     [f32, v(stub), feat_runs[2], groups[0], groups[1], groups[2], quads, v(stub)],
                                     dev, {0: 1, 1: 4, 7: 4}) if need_feat else None
            return depth_launch, weight_launch, sum_launch
        if self.v4 is not None:
            quads = C // 4
            per_thread = 4 if dev.type == "cpu" and quads % 4 == 0 else 1
            nf = groups.shape[1] * (quads // per_thread) if need_feat else 0
            v = lambda t: Typed(t.view(-1, 4), self.v4)  # noqa: E731
            return BoundLaunch(K.pool_grad_vec4_kernel, nd + nf,
                               [v(stub), stub, v(stub), self.ranks_depth, self.runs, feat_runs, groups, nd, quads,
                                per_thread, stub, v(stub)], dev, {0: 4, 1: 1, 2: 4, 10: 1, 11: 4})
        nf = groups.shape[1] * C if need_feat else 0
        return BoundLaunch(K.pool_grad_kernel, nd + nf,
                           [stub, stub, stub, self.ranks_depth, self.runs, feat_runs, groups, nd, C,
                            _zero(self.dtype), stub, stub], dev, {0: 1, 1: 1, 2: 1, 10: 1, 11: 1})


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
    return grad.reshape(b, nz, C, ny, nx).permute(0, 1, 3, 4, 2).contiguous().view(-1, C)


class _EagerProgramPool(torch.autograd.Function):
    """Eager autograd over a :class:`_Program` (the plan path of :func:`bev_pool` with grad): one autograd node that
    returns the ``[B, nz*C, ny, nx]`` layout itself (no view and permute nodes of its own in the graph)."""

    @staticmethod
    def forward(ctx, depth, feat, prog):
        ctx.save_for_backward(depth, feat)
        ctx.prog = prog
        return _to_bev(prog.forward(depth, feat), prog.plan.bev_shape)

    @staticmethod
    def backward(ctx, grad):
        depth, feat = ctx.saved_tensors
        need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        prog = ctx.prog
        rows = _to_rows(grad, prog.plan.bev_shape, prog.C)
        if direct_call_ok(grad, depth, feat):
            gd, gf = prog.backward(rows, depth, feat, need_depth, need_feat)
        else:
            gd, gf = _bev_pool_bwd(rows, depth, feat, prog.ranks_depth, prog.runs, *prog.plan._feat_runs(),
                                   need_depth, need_feat)
        return gd if need_depth else None, gf if need_feat else None, None


# -------------------------------------------------------------------------------------------------- validation helpers
def _check_float(name: str, t, ndim: int | None = None, contiguous: bool = True) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"{name} must be float16, bfloat16, float32 or float64, got {t.dtype}")
    if ndim is not None and t.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be on a cpu or cuda device, got {t.device}")
    if contiguous and not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")
    if t.numel() > _INT32_MAX:
        raise ValueError(f"{name} has {t.numel()} elements; at most 2**31-1 are supported")


def _check_index(name: str, t, device: torch.device, int64: bool = False) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.int32 and not (int64 and t.dtype == torch.int64):
        want = "int32 or int64" if int64 else "int32"
        raise TypeError(f"{name} must be {want}, got {t.dtype} (call .int() first)")
    if t.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    if t.device != device:
        raise ValueError(f"{name} must be on {device} (the device of depth/feat), got {t.device}")
    if not int64 and not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")


def _mismatch(letters: str, got, want) -> str:
    """Which named sizes differ, e.g. ``"D is 2, not 3"`` (``letters``: one per dim, ``H``/``W`` mean fH/fW)."""
    names = {"H": "fH", "W": "fW"}
    return ", ".join(f"{names.get(k, k)} is {g}, not {w}" for k, g, w in zip(letters, got, want) if g != w)


def _capturing(t) -> bool:
    """True when ``t`` is a CUDA tensor and torch's current stream is capturing a CUDA graph (eager mode only)."""
    return (isinstance(t, torch.Tensor) and t.is_cuda and not torch.compiler.is_compiling()
            and torch.cuda.is_current_stream_capturing())


def _check_capturable(plan: PoolPlan, depth, feat, backend: str) -> None:
    """Inside a CUDA graph capture: refuse a plan that a call would still validate or build arrays for (host reads)."""
    needs_grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in (depth, feat))
    missing = plan.unprepared(backward=needs_grad)
    if backend == "torch":  # the reference reads the ranks only
        missing = [m for m in missing if m == "validation"]
    if missing:
        raise RuntimeError(f"plan: bev_pool is being captured into a CUDA graph, but the plan still needs "
                           f"{', '.join(missing)} (host reads, which a capture cannot hold): call "
                           f"plan.prepare(backward={needs_grad}) before the capture (or run the call once eagerly)")


def _check_range(name: str, t: torch.Tensor, upper: int, what: str) -> None:
    if t.numel() == 0:
        return
    lo, hi = torch.aminmax(t)
    lo, hi = int(lo), int(hi)
    if lo < 0 or hi >= upper:
        raise ValueError(f"{name} must lie in [0, {upper}) ({what}), got values in [{lo}, {hi}]")


# ---------------------------------------------------------------------------------------------------------- public API
def bev_pool(depth: torch.Tensor, feat: torch.Tensor, plan: PoolPlan | FrustumPlan,
             backend: str = "warp") -> torch.Tensor:
    """Pool ``depth ⊗ feat`` into BEV cells with a :class:`PoolPlan` or a
    :class:`~dgbev_warp.ops.frustum_plan.FrustumPlan`; differentiable w.r.t. ``depth`` and ``feat``.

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
    """
    if backend not in ("warp", "torch"):
        raise ValueError(f"backend must be 'warp' or 'torch', got {backend!r}")
    frustum = isinstance(plan, FrustumPlan)
    if frustum:
        if plan._token is not _FRUSTUM_TOKEN:
            raise TypeError("plan: a FrustumPlan must come from build_frustum_plan (its arrays are not checked)")
    elif not isinstance(plan, PoolPlan):
        raise TypeError(f"plan must be a PoolPlan (from build_pool_plan) or a FrustumPlan (from build_frustum_plan), "
                        f"got {type(plan).__name__}")
    elif _capturing(depth):
        _check_capturable(plan, depth, feat, backend)
    if not frustum:  # host reads only for a sealed, unchanged plan; a full check of its indices once for any other
        plan.ensure_valid()
    _check_float("depth", depth, 5)
    _check_float("feat", feat, 5)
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
    needs_grad = torch.is_grad_enabled() and (depth.requires_grad or feat.requires_grad)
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
            return _EagerProgramPool.apply(depth, feat, prog)
        out = prog.forward(depth, feat)
    elif needs_grad:  # traced (torch.compile) or a tensor subclass: the custom ops
        out = _bev_pool_fwd(depth, feat, plan._kernel_ranks()[0], plan._runs(), *plan._schedule(),
                            *plan._feat_runs(), b * nz * ny * nx)  # [B*nz*ny*nx, C]
    else:
        out = _bev_pool_fwd(depth, feat, plan._kernel_ranks()[0], plan._runs(), *plan._schedule(),
                            *_empty_feat_runs(plan.device), b * nz * ny * nx)
    return _to_bev(out, plan.bev_shape)  # [B*nz*ny*nx, C] -> [B, nz*C, ny, nx]


_EMPTY: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}


def _empty_feat_runs(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Empty ``(feat_runs [3, 0], pixel_groups [3, 0])``: the pixel-sorted runs of a call that needs no backward (made
    once per device)."""
    empty = _EMPTY.get(device)
    if empty is None:
        empty = _EMPTY[device] = (torch.zeros(3, 0, dtype=torch.int32, device=device),
                                  torch.zeros(3, 0, dtype=torch.int32, device=device))
    return empty


def bev_pool_from_geometry(
    depth: torch.Tensor, feat: torch.Tensor, geometry: torch.Tensor, grid: BEVGrid, backend: str = "warp"
) -> torch.Tensor:
    """:func:`build_pool_plan` + :func:`bev_pool`: ``[B, nz*C, ny, nx]``."""
    return bev_pool(depth, feat, build_pool_plan(geometry, grid), backend=backend)


def plan_from_bevdet(depth_shape, ranks_depth: torch.Tensor, ranks_feat: torch.Tensor, ranks_bev: torch.Tensor,
                     bev_feat_shape, interval_starts: torch.Tensor, interval_lengths: torch.Tensor) -> PoolPlan:
    """BEVDet's ``voxel_pooling_prepare_v2`` arrays as a :class:`PoolPlan` for :func:`bev_pool` (the fast path of
    :func:`bev_pool_v2`: checked once, on its first use, then reused with its runs and backward arrays).

    Convention: ``depth_shape`` is ``(B, N, D, fH, fW)`` of the depth the arrays index, ``bev_feat_shape`` BEVDet's
    ``(B, Z, Y, X, C)``; ranks and intervals as BEVDet builds them (int32 or int64; points sorted by ``ranks_bev``).
    ``bev_pool(depth, feat, plan)`` with ``feat [B, N, fH, fW, C]`` then returns ``[B, Z*C, Y, X]``, i.e.
    ``torch.cat(bev_pool_v2(...).unbind(2), 1)``. A plan whose arrays do not fit ``depth_shape`` is refused by
    :meth:`PoolPlan.validate` on first use, naming the array.
    """
    B, Z, Y, X, _ = (operator.index(v) for v in bev_feat_shape)
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        _check_index(name, t, ranks_bev.device if isinstance(ranks_bev, torch.Tensor) else torch.device("cpu"),
                     int64=True)
    # int64 values clamped to [-1, 2**31-1] before the int32 conversion (both out of range of any plan): nothing
    # wraps into range, and the plan's validation on first use names the array
    as32 = lambda *ts: torch.stack([t.clamp(-1, _INT32_MAX) if t.dtype == torch.int64 else t  # noqa: E731
                                    for t in ts]).to(torch.int32).contiguous()
    ranks = as32(ranks_depth, ranks_feat, ranks_bev)  # [3, P]
    intervals = as32(interval_starts, interval_lengths)  # [2, M]
    return PoolPlan(ranks=ranks, intervals=intervals, input_shape=tuple(operator.index(v) for v in depth_shape),
                    bev_shape=(B, Z, Y, X))
