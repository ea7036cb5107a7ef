"""BEV (voxel) pooling — "splat" of lift-splat — as a differentiable, deterministic torch op over Warp kernels.

Convention:
    depth ``[B, N, D, fH, fW]`` (per-pixel depth-bin probabilities), feat ``[B, N, fH, fW, C]`` (channel-last context
    features), geometry ``[B, N, D, fH, fW, 3]`` in the augmented ego frame (x forward, y left, z up, metres). Each
    kept point adds ``depth[b, n, d, h, w] * feat[b, n, h, w, :]`` to its BEV cell. :func:`bev_pool` returns
    ``[B, nz*C, ny, nx]`` (row = y cell, column = x cell, as ``docs/conventions.md``); for ``nz > 1`` channels are
    stacked z-major (channel ``z*C + c``), exactly BEVDet's ``torch.cat(x.unbind(2), 1)`` of ``[B, C, Z, Y, X]``.
    :func:`bev_pool_v2` is a drop-in for BEVDet/mmdet3d's op: output ``[B, C, Z, Y, X]``.

Memory layout: the kernels write cell-major, channel-last rows (``[B*nz*ny*nx, C]``, each a contiguous write).
With ``nz == 1`` :func:`bev_pool` returns a permuted *view* of that buffer, i.e. a ``[B, C, ny, nx]`` tensor in
``torch.channels_last`` memory format (convolutions take it as is; call ``.contiguous()`` before ``.view``). With
``nz > 1`` the z-major channel stacking needs a copy and the result is contiguous. :func:`bev_pool_v2` always
returns a contiguous tensor, as BEVDet's op does.

Determinism: the kernels work on the plan's *runs* (the depth bins of one camera ray inside one cell, see
:func:`~dgbev_warp.ops.pool_plan.runs_of`). The forward sums each run's depths into a run weight (one thread per
run), then runs one thread per (cell, channel) over the cell's runs in plan order (cells with more than
``plan.max_chunk`` runs in chunks, then the chunks in order); the backward of ``depth`` is one thread per run (a dot
product over channels, written to the run's depth bins), the backward of ``feat`` one thread per (feature pixel,
channel) over the runs sorted by pixel. No float atomics anywhere, so results are bitwise reproducible. float16 /
bfloat16 (Warp's native ``wp.float16`` / ``wp.bfloat16``, no conversion at the boundary), float32 and float64 inputs
are accepted; sums run in float32 (float64 for float64 inputs) and the output has the input dtype. No
``[points, C]`` tensor is materialised; the scratch is one weight per run plus the chunks' partial rows.

CUDA graphs: with a plan that needs no host reads (:meth:`~dgbev_warp.ops.pool_plan.PoolPlan.prepare`, or one eager
call that built what the capture's calls need), a :func:`bev_pool` call is only launches on torch's current stream and
torch ops of fixed shapes, so the forward and the backward can be captured with ``torch.cuda.graph`` and replayed
with new values in the same input tensors. Inside a capture an unprepared plan is refused with a ``RuntimeError``
(its host reads would break the capture); so is :func:`bev_pool_v2`, which checks and plans on the host on every
call. Warm up (one eager call per dtype and stream) before capturing, as for any op: the first call of a kernel
signature records its launch and loads the Warp module.

Layers: Warp kernels in ``dgbev_warp.kernels.bev_pool``; custom ops ``dgbev_warp::bev_pool_fwd`` /
``dgbev_warp::bev_pool_bwd`` (plain tensors + ints, ``ranks_depth``, runs packed ``[4, R]`` / ``[3, R]`` plus interval schedules as in
:class:`~dgbev_warp.ops.pool_plan.PoolPlan`, no validation); public functions here (all validation).
"""
from __future__ import annotations

import operator

import torch
import warp as wp

from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.ops.pool_plan import PoolPlan, build_pool_plan, cell_schedule, runs_by_pixel, runs_of
from dgbev_warp.reference.bev_pool import bev_pool_plan_reference
from dgbev_warp.warp_runtime import Typed, direct_call_ok, init, launch

__all__ = ["bev_pool", "bev_pool_v2", "plan_from_bevdet", "bev_pool_from_geometry", "SUPPORTED_DTYPES"]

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


def _run_weights(depth: torch.Tensor, ranks_depth: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor):
    """``w[j] = Σ depth[ranks_depth[p]]`` over the points of run ``j`` (accumulator dtype): ``[R]``."""
    w = torch.empty(starts.shape[0], dtype=_acc(depth.dtype), device=depth.device)  # [R]
    launch(K.run_weight_kernel, w.shape[0], [depth.view(-1), ranks_depth, starts, lengths, w], depth.device)
    return w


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
            # the CPU runs a launch's threads one after another: there, fewer and wider threads (16 channels each)
            wide = dev.type == "cpu" and C % 16 == 0
            kernel, per = (K.run_sum_vec4x4_kernel, C // 16) if wide else (K.run_sum_vec4_kernel, C // 4)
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
    """The body of the custom op ``bev_pool_bwd``; :class:`_EagerPool` calls it directly in eager mode."""
    init()
    C = feat.shape[-1]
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
    depth, feat, ranks_depth, runs, _, _, _, feat_runs, pixel_groups, _ = inputs
    ctx.save_for_backward(depth, feat, ranks_depth, runs, feat_runs, pixel_groups)


def _grads(ctx, grad, body):
    """The inputs' gradients from what :func:`_setup_context` saved, computed by ``body`` (``bev_pool_bwd`` or its
    implementation): one entry per forward input."""
    depth, feat, ranks_depth, runs, feat_runs, pixel_groups = ctx.saved_tensors
    need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gd, gf = body(grad.contiguous(), depth, feat, ranks_depth, runs, feat_runs, pixel_groups, need_depth, need_feat)
    return (gd if need_depth else None, gf if need_feat else None) + (None,) * 8


def _backward(ctx, grad):
    return _grads(ctx, grad, _bev_pool_bwd)


_bev_pool_fwd.register_autograd(_backward, setup_context=_setup_context)


class _EagerPool(torch.autograd.Function):
    """The forward with autograd in eager mode, without the custom op's dispatch and autograd wrapper (≈ 20 % of the
    host time of a forward+backward on tiny inputs, measured on the CPU): the same bodies (:func:`_fwd_impl`,
    :func:`_bwd_impl`) as ``bev_pool_fwd`` / ``bev_pool_bwd``, so the results are those of the custom op bit for bit.
    The public functions use it only where ``direct_call_ok`` holds; ``torch.compile`` and fake tensors get the
    custom op. A backward on tensors that are not plain (compiled autograd) goes through ``bev_pool_bwd``."""

    @staticmethod
    def forward(ctx, *inputs):  # the inputs of bev_pool_fwd
        _setup_context(ctx, inputs, None)
        depth, feat, ranks_depth, runs, direct, chunks, long, _, _, n_cells = inputs
        return _fwd_impl(depth, feat, ranks_depth, runs, direct, chunks, long, n_cells)

    @staticmethod
    def backward(ctx, grad):
        return _grads(ctx, grad, _bwd_impl if direct_call_ok(grad, *ctx.saved_tensors[:2]) else _bev_pool_bwd)


def _pool_with_grad(depth, feat, ranks_depth, runs, direct, chunks, long, feat_runs, pixel_groups, n_cells: int):
    """``[n_cells, C]`` with an autograd graph: :class:`_EagerPool` in eager mode, the custom op otherwise."""
    if direct_call_ok(depth, feat):
        return _EagerPool.apply(depth, feat, ranks_depth, runs, direct, chunks, long, feat_runs, pixel_groups, n_cells)
    return _bev_pool_fwd(depth, feat, ranks_depth, runs, direct, chunks, long, feat_runs, pixel_groups, n_cells)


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
def bev_pool(depth: torch.Tensor, feat: torch.Tensor, plan: PoolPlan, backend: str = "warp") -> torch.Tensor:
    """Pool ``depth ⊗ feat`` into BEV cells with a :class:`PoolPlan`; differentiable w.r.t. ``depth`` and ``feat``.

    Convention: see the module docstring; output ``[B, nz*C, ny, nx]`` in the input dtype, channel ``z*C + c``.

    Args:
        depth: ``[B, N, D, fH, fW]`` float16/bfloat16/float32/float64, contiguous, on the plan's device.
        feat: ``[B, N, fH, fW, C]``, same dtype and device, contiguous.
        plan: from :func:`~dgbev_warp.ops.pool_plan.build_pool_plan` for exactly this ``(B, N, D, fH, fW)``. Any
            other plan (built by hand, a ``dataclasses.replace`` copy, one whose ``ranks`` were written in place) is
            checked in full once (:meth:`~dgbev_warp.ops.pool_plan.PoolPlan.validate`: a few device syncs) before
            its indices reach a kernel; a sealed, unchanged plan costs host reads only.
        backend: ``"warp"`` (the Warp kernels) or ``"torch"`` (the pure-torch reference).

    Raises ``TypeError``/``ValueError`` naming the argument (``depth``, ``feat``, ``plan.<field>``) and what was
    expected: a bad plan, or inputs whose dtype, device or ``(B, N, D, fH, fW)`` do not match it.
    """
    if backend not in ("warp", "torch"):
        raise ValueError(f"backend must be 'warp' or 'torch', got {backend!r}")
    if not isinstance(plan, PoolPlan):
        raise TypeError(f"plan must be a PoolPlan (from build_pool_plan), got {type(plan).__name__}")
    if _capturing(depth):
        _check_capturable(plan, depth, feat, backend)
    # host reads only for a sealed, unchanged plan; a full check of its indices once for any other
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
    if backend == "torch":
        return bev_pool_plan_reference(depth, feat, plan)
    needs_grad = torch.is_grad_enabled() and (depth.requires_grad or feat.requires_grad)
    if not needs_grad and direct_call_ok(depth, feat):
        out = _fwd_impl(depth, feat, plan.ranks_depth, plan.runs(), *plan.schedule(), b * nz * ny * nx)
    elif needs_grad:
        out = _pool_with_grad(depth, feat, plan.ranks_depth, plan.runs(), *plan.schedule(), *plan.feat_runs(),
                              b * nz * ny * nx)  # [B*nz*ny*nx, C]
    else:  # traced (torch.compile) or a tensor subclass, without grad
        out = _bev_pool_fwd(depth, feat, plan.ranks_depth, plan.runs(), *plan.schedule(),
                            *_empty_feat_runs(plan.device), b * nz * ny * nx)
    # [B, nz, ny, nx, C] -> [B, nz, C, ny, nx] -> [B, nz*C, ny, nx]: a view (channels_last strides) when nz == 1
    return out.view(b, nz, ny, nx, C).permute(0, 1, 4, 2, 3).reshape(b, nz * C, ny, nx)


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


def bev_pool_v2(
    depth: torch.Tensor,
    feat: torch.Tensor,
    ranks_depth: torch.Tensor,
    ranks_feat: torch.Tensor,
    ranks_bev: torch.Tensor,
    bev_feat_shape,
    interval_starts: torch.Tensor,
    interval_lengths: torch.Tensor,
) -> torch.Tensor:
    """Drop-in for BEVDet/mmdet3d's ``bev_pool_v2``: ``[B, C, Z, Y, X]``, differentiable w.r.t. ``depth`` and ``feat``.

    Convention: point ``p`` adds ``depth.flatten()[ranks_depth[p]] * feat.view(-1, C)[ranks_feat[p]]`` to cell
    ``ranks_bev[p]`` of ``bev_feat_shape = (B, Z, Y, X, C)``; the result is permuted ``(0, 4, 1, 2, 3)``.

    Takes what BEVDet's ``voxel_pooling_v2`` passes, as BEVDet's op does: ``depth`` and ``feat`` of any strides
    (``feat.permute(0, 1, 3, 4, 2)`` included) and any float dtype, mixed or not (float16, bfloat16, float32,
    float64); ranks and intervals int32 or int64 of any strides. Like BEVDet's op it computes in float32 and returns
    float32, except that two float64 inputs stay float64 (gradcheck); gradients come back in each input's own dtype.

    Checked (``ValueError``/``TypeError`` naming the argument otherwise): ``bev_feat_shape`` 5 positive integers (ints
    or other integer types; floats and bools are refused, not truncated); ``depth`` and ``feat`` on one device,
    ``feat.shape[-1] == C``; ranks and intervals 1-D integer tensors on that device; ranks in range (checked before
    any int64 → int32 conversion); the intervals partition ``[0, len(ranks))`` in order (as BEVDet's
    ``voxel_pooling_prepare_v2`` builds them), each interval's points share one ``ranks_bev`` and no cell appears in two
    intervals; when ``depth`` needs a gradient, no ``ranks_depth`` value repeats.

    Cost: every call checks the arrays, builds the runs and, for a gradient of ``feat``, the feature-sorted backward
    arrays again. For cameras that do not move between calls (or to reuse them for forward and backward), wrap the
    arrays once in a plan, :func:`plan_from_bevdet`, and call :func:`bev_pool` (``[B, Z*C, Y, X]``, which is BEVDet's
    ``torch.cat(bev_feat.unbind(2), 1)`` that follows its ``bev_pool_v2`` call) — ``docs/benchmarks.md`` times both.
    These checks and the runs read values back to the host on every call, so a call cannot be captured into a CUDA
    graph (``RuntimeError`` inside a capture): capture :func:`bev_pool` with a prepared plan instead.
    """
    if _capturing(depth):
        raise RuntimeError("bev_pool_v2 checks its index arrays and builds its runs with host reads on every call, "
                           "which a CUDA graph capture cannot hold: build a PoolPlan once, call plan.prepare() and "
                           "capture bev_pool(depth, feat, plan)")
    _check_float("depth", depth, contiguous=False)
    _check_float("feat", feat, contiguous=False)
    if feat.device != depth.device:
        raise ValueError(f"feat must be on depth's device {depth.device}, got {feat.device}")
    work = torch.float64 if depth.dtype == feat.dtype == torch.float64 else torch.float32  # BEVDet: .float()
    depth = depth.to(work).contiguous()  # (differentiable: the gradient returns in the input's dtype and strides)
    feat = feat.to(work).contiguous()
    try:  # integers only: operator.index refuses floats (5.7 is not truncated to 5); bools are refused below
        shape = tuple(operator.index(s) for s in bev_feat_shape)
    except (TypeError, ValueError):
        raise TypeError(f"bev_feat_shape must be a sequence of 5 ints (B, Z, Y, X, C), got {bev_feat_shape!r}") from None
    if any(isinstance(s, bool) or (isinstance(s, torch.Tensor) and s.dtype == torch.bool) for s in bev_feat_shape):
        raise TypeError(f"bev_feat_shape must be a sequence of 5 ints (B, Z, Y, X, C), not bools, got {bev_feat_shape!r}")
    if len(shape) != 5 or min(shape) <= 0:
        raise ValueError(f"bev_feat_shape must be 5 positive ints (B, Z, Y, X, C), got {shape}")
    B, Z, Y, X, C = shape
    if feat.ndim < 1 or feat.shape[-1] != C:
        raise ValueError(f"feat's last dimension must be C={C} of bev_feat_shape, got feat shape {tuple(feat.shape)}")
    n_cells = B * Z * Y * X
    if n_cells * C > _INT32_MAX:
        raise ValueError(f"bev_feat_shape {shape} has more than 2**31-1 elements")
    dev = depth.device
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        _check_index(name, t, dev, int64=True)
    n = ranks_bev.shape[0]
    if ranks_depth.shape[0] != n or ranks_feat.shape[0] != n:
        raise ValueError(
            f"ranks_depth, ranks_feat and ranks_bev must have one length, got "
            f"{ranks_depth.shape[0]}, {ranks_feat.shape[0]}, {n}"
        )
    if interval_lengths.shape[0] != interval_starts.shape[0]:
        raise ValueError(
            f"interval_lengths must have interval_starts' length {interval_starts.shape[0]}, got {interval_lengths.shape[0]}"
        )
    _check_range("ranks_depth", ranks_depth, depth.numel(), "flat indices into depth")
    _check_range("ranks_feat", ranks_feat, feat.numel() // C, "rows of feat.view(-1, C)")
    _check_range("ranks_bev", ranks_bev, n_cells, "flat cells of bev_feat_shape[:4]")
    _check_intervals(ranks_bev, interval_starts, interval_lengths, n_cells)
    # in range now (so below 2**31): the kernels' int32, contiguous
    ranks_depth, ranks_feat, ranks_bev = (t.to(torch.int32).contiguous() for t in (ranks_depth, ranks_feat, ranks_bev))
    needs_grad = torch.is_grad_enabled() and (depth.requires_grad or feat.requires_grad)
    if needs_grad and depth.requires_grad and n > 0:
        seen = torch.zeros(depth.numel(), dtype=torch.bool, device=dev)
        seen[ranks_depth.long()] = True
        if int(seen.sum()) != n:
            raise ValueError("ranks_depth must not repeat a value when depth requires grad (the gradient would be lost)")
    runs = runs_of(torch.stack((ranks_depth, ranks_feat, ranks_bev)))  # [4, R]
    schedule = cell_schedule(runs)
    if not needs_grad and direct_call_ok(depth, feat):
        out = _fwd_impl(depth, feat, ranks_depth, runs, *schedule, n_cells)
    elif needs_grad:
        out = _pool_with_grad(depth, feat, ranks_depth, runs, *schedule, *runs_by_pixel(runs), n_cells)
    else:
        out = _bev_pool_fwd(depth, feat, ranks_depth, runs, *schedule, *_empty_feat_runs(dev), n_cells)
    # out: [B*Z*Y*X, C], BEVDet's layout
    return out.view(B, Z, Y, X, C).permute(0, 4, 1, 2, 3).contiguous()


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
        if t.numel() and int(t.max()) > _INT32_MAX:
            raise ValueError(f"{name} holds values above 2**31-1")
    ranks = torch.stack((ranks_depth, ranks_feat, ranks_bev)).to(torch.int32).contiguous()  # [3, P]
    intervals = torch.stack((interval_starts, interval_lengths)).to(torch.int32).contiguous()  # [2, M]
    return PoolPlan(ranks=ranks, intervals=intervals, input_shape=tuple(operator.index(v) for v in depth_shape),
                    bev_shape=(B, Z, Y, X))


def _check_intervals(ranks_bev, starts, lengths, n_cells: int) -> None:
    n, m = ranks_bev.shape[0], starts.shape[0]
    if m == 0:
        if n != 0:
            raise ValueError(f"interval_starts is empty but there are {n} ranks: the intervals must cover every point")
        return
    if int(lengths.min()) < 1:
        raise ValueError("interval_lengths must all be >= 1")
    s, l = starts.long(), lengths.long()
    if int(s.min()) < 0:
        raise ValueError("interval_starts must be >= 0")
    ends = s + l  # [M]
    if int(ends.max()) > n:
        raise ValueError(f"interval_starts + interval_lengths must be <= len(ranks) = {n}, got up to {int(ends.max())}")
    if int(s[0]) != 0 or int(ends[-1]) != n or not bool((s[1:] == ends[:-1]).all()):
        raise ValueError("interval_starts/interval_lengths must partition [0, len(ranks)) in order (each start = previous end)")
    first = ranks_bev[starts.long()]  # [M]
    is_start = torch.zeros(n, dtype=torch.bool, device=ranks_bev.device)
    is_start[s] = True
    if bool(((ranks_bev[1:] != ranks_bev[:-1]) & ~is_start[1:]).any()):
        raise ValueError("ranks_bev must be constant within each interval (intervals group points of one BEV cell)")
    seen = torch.zeros(n_cells, dtype=torch.bool, device=ranks_bev.device)
    seen[first.long()] = True
    if int(seen.sum()) != m:
        raise ValueError("ranks_bev: a BEV cell appears in more than one interval (sort the points by ranks_bev)")
