"""``bev_pool_v2``: BEVDet/mmdet3d's BEV pooling op as a drop-in, computed from BEVDet's arrays as they are passed, with
no host read on its default path.

Convention:
    point ``p`` adds ``depth.flatten()[ranks_depth[p]] * feat.view(-1, C)[ranks_feat[p]]`` to cell ``ranks_bev[p]``
    of ``bev_feat_shape = (B, Z, Y, X, C)``; the intervals ``interval_starts`` / ``interval_lengths`` are the runs of
    equal ``ranks_bev`` of the cell-sorted points (what BEVDet's ``voxel_pooling_prepare_v2`` builds). The result is
    ``[B, C, Z, Y, X]``, BEVDet's ``permute(0, 4, 1, 2, 3)`` of the cell-major ``[B, Z, Y, X, C]``.

Checks (see :func:`bev_pool_v2`): shapes, dtypes and devices on the host (no device read); every index value inside
the kernels, which read nothing out of range and raise flags instead. The forward first runs a point check (every
rank in range, ``ranks_bev`` non-decreasing) and then sums the intervals without per-point checks, or, for arrays that
fail it, checks every point as it sums; the two give the same bits, flags and NaN cells. With ``check="deferred"``
(the default) a CUDA call does not wait for its flags: they are copied to pinned host memory behind the kernels and
read by a later call once the GPU has passed them (or by :func:`check_bev_pool_v2`, which waits), so the call stays
free of host syncs and can be captured into a CUDA graph. On the CPU the flags are read at once.

Layers: Warp kernels ``v2_*`` in ``dgbev_warp.kernels.bev_pool``; custom ops ``dgbev_warp::bev_pool_v2_fwd`` /
``dgbev_warp::bev_pool_v2_bwd`` (no validation); :class:`_EagerV2` (eager autograd without the custom op's dispatch);
:func:`bev_pool_v2` (all validation).
"""
from __future__ import annotations

import collections
import threading

import torch
import warp as wp

from dgbev_warp.graph_modes import jit_trace_paused
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.ops.eager_pool import first_order_only
from dgbev_warp.ops.forward_ad import bilinear_dual, tangents_of
from dgbev_warp.ops.pool_plan import arange_int32
from dgbev_warp.ops.validate import check_index_array, check_pool_float, int_tuple, traced_sizes
from dgbev_warp.warp_runtime import Typed, aligned, direct_call_ok, flat_launch, init

__all__ = ["bev_pool_v2", "check_bev_pool_v2", "BevPoolV2IndexError"]

_INT32_MAX = 2**31 - 1
CHECK_MODES = ("deferred", "sync")


class BevPoolV2IndexError(ValueError):
    """Index arrays passed to :func:`bev_pool_v2` that break its contract (the message names each array)."""


def _message(flags: list[int], where: str) -> str:
    broken = [name for name, f in zip(K.V2_FLAG_NAMES, flags) if f]  # (the last slot, V2_SUSPECT, is not a check)
    if not broken:
        broken = ["an index array breaks the op's contract"]
    return (f"bev_pool_v2 ({where}): " + "; ".join(broken) + ". Out-of-range indices were skipped and the intervals "
            "concerned hold NaN: pass the arrays of BEVDet's voxel_pooling_prepare_v2 (points sorted by ranks_bev, "
            "intervals = the runs of equal ranks_bev)")


# ------------------------------------------------------------------------------------------ deferred flag reports
class _FlagRing:
    """Per CUDA device: ``SLOTS`` rows of device flags (zero unless a call found a violation), their pinned host
    copies and one event per slot, recorded after the slot's copy. A call takes the next slot; the slots in flight
    are kept in the order they were taken, and a call reads, without waiting, those at the front whose event has
    passed (so a call queries one or two events, not the whole ring)."""

    SLOTS = 64

    def __init__(self, device: torch.device):
        self.device = device
        self.flags = torch.zeros(self.SLOTS, K.V2_FLAGS, dtype=torch.int32, device=device)
        self.host = torch.zeros(self.SLOTS, K.V2_FLAGS, dtype=torch.int32, pin_memory=True)
        self.host_rows = self.host.numpy()  # (a view: reading it is no torch op)
        self.events = [torch.cuda.Event() for _ in range(self.SLOTS)]
        self.pending: collections.deque[int] = collections.deque()  # slots whose copy may still be in flight
        self.graph_flags = torch.zeros(K.V2_FLAGS, dtype=torch.int32, device=device)  # calls captured into graphs
        self.next = 0
        self.lock = threading.Lock()

    def _read(self, k: int) -> None:
        """Slot ``k``'s copy has arrived: raise what it holds (after clearing it)."""
        row = self.host_rows[k]
        if row.any():
            flags = row.tolist()
            self.flags[k].zero_()
            row[:] = 0
            raise BevPoolV2IndexError(_message(flags, "an earlier call on " + str(self.device)))

    def poll(self) -> None:
        """Read the slots at the front of the queue whose copy has arrived (no waiting)."""
        with self.lock:
            while self.pending and self.events[self.pending[0]].query():
                self._read(self.pending.popleft())

    def take(self) -> int:
        with self.lock:
            k = self.next
            self.next = (k + 1) % self.SLOTS
            if self.pending and self.pending[0] == k:  # the GPU is a whole ring behind: wait for that slot (rare)
                self.pending.popleft()
                self.events[k].synchronize()
                self._read(k)
        return k

    def post(self, k: int) -> None:
        """After the kernels of slot ``k``: its flags to the host behind them, then the event."""
        self.host[k].copy_(self.flags[k], non_blocking=True)
        with self.lock:
            self.events[k].record()
            self.pending.append(k)

    def wait_all(self) -> None:
        with self.lock:
            while self.pending:
                k = self.pending.popleft()
                self.events[k].synchronize()
                self._read(k)
        # the flags of calls captured into CUDA graphs (written by their replays): read directly (a sync)
        if bool(self.graph_flags.any()):
            rows = self.graph_flags.tolist()
            self.graph_flags.zero_()
            raise BevPoolV2IndexError(_message(rows, "a call captured into a CUDA graph on " + str(self.device)))


_RINGS: dict[torch.device, _FlagRing] = {}


def _ring(device: torch.device) -> _FlagRing:
    ring = _RINGS.get(device)
    if ring is None:
        ring = _RINGS[device] = _FlagRing(device)
    return ring


def check_bev_pool_v2(device=None) -> None:
    """Wait for the :func:`bev_pool_v2` calls in flight on ``device`` (a CUDA device: a ``torch.device``, a device
    string or a CUDA index; default: every device used) and raise :class:`BevPoolV2IndexError` if any of them found an
    index array that breaks the op's contract (also calls replayed from a CUDA graph). A sync: for tests and for the
    end of an epoch, not for every step. A device no call has deferred flags on (a CPU, or CUDA that was never used
    or is absent) has nothing to report."""
    if device is None:
        devices = list(_RINGS)
    else:
        d = _device_arg(device)
        if not any(r.type == d.type for r in _RINGS):  # no call deferred flags there (no CUDA query needed)
            return
        devices = [_cuda_key(d)]
    for d in devices:
        if d in _RINGS:
            _RINGS[d].wait_all()


def _device_arg(device) -> torch.device:
    """``check_bev_pool_v2``'s ``device`` as a ``torch.device`` (an int is a CUDA index)."""
    want = "a torch.device, a device string such as 'cuda:0' or a CUDA index (int >= 0)"
    if isinstance(device, bool) or not isinstance(device, (torch.device, str, int)):
        raise TypeError(f"device must be {want}, got {type(device).__name__} {device!r}")
    try:
        return torch.device("cuda", device) if isinstance(device, int) else torch.device(device)
    except RuntimeError:
        raise ValueError(f"device must be {want}, got {device!r}") from None


def _cuda_key(device: torch.device) -> torch.device:
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", torch.cuda.current_device())
    return device


# ----------------------------------------------------------------------------------------------- kernels' callers
def _vec4(t: torch.Tensor, C: int) -> bool:
    """The four-channel kernels: float32 rows of C % 4 == 0 channels."""
    return t.dtype == torch.float32 and C % 4 == 0


def _arrays(dtype: torch.dtype, device: torch.device, vec4: bool):
    """Template arguments of the kernels' recordings: an empty float array of ``dtype`` (or of 4-vectors), an int32
    array, and the same as int64."""
    f = torch.empty(0, dtype=dtype, device=device)
    return (f, Typed(f.view(-1, 4), wp.vec4f) if vec4 else f, torch.empty(0, dtype=torch.int32, device=device),
            torch.empty(0, dtype=torch.int64, device=device))


def _fwd_impl(depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, n_cells: int,
              flags: torch.Tensor) -> torch.Tensor:
    """``[n_cells, C]`` (the inputs' dtype): the point check, then the forward; violations raise ``flags``
    (``[V2_FLAGS]`` int32; the last slot, ``V2_SUSPECT``, is set when a point failed the point check, and the
    forward then checks every point as it sums)."""
    init()
    C = feat.shape[-1]
    feat = aligned(feat)
    out = torch.zeros(n_cells, C, dtype=feat.dtype, device=feat.device)
    m = interval_starts.shape[0]
    if m and C:
        dev, v4 = feat.device, _vec4(feat, C)
        per = C // 4 if v4 else C
        n_rows = feat.numel() // C

        def check_template():
            _, _, i32, _ = _arrays(feat.dtype, dev, v4)
            return [i32, i32, i32, 0, 0, 0, i32]

        # every point's ranks first (flags[V2_SUSPECT]); the forward sums without per-point checks when none failed
        flat_launch(K.v2_point_check_kernel, check_template, dev, None)(
            ranks_bev.shape[0], ranks_depth, ranks_feat, ranks_bev, depth.numel(), n_rows, n_cells, flags)

        def template():
            f, rows, i32, _ = _arrays(feat.dtype, dev, v4)
            return [f, rows, i32, i32, i32, i32, i32, 0, 0, 0, 0, i32, rows]

        kernel = K.v2_fwd_vec4_kernel if v4 else K.v2_fwd_kernel
        flat_launch(kernel, template, dev, feat.dtype)(
            m * per, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, depth.numel(),
            n_rows, n_cells, per, flags, out)
    return out


def _bwd_impl(grad_out, depth, feat, ranks_depth, ranks_feat, ranks_bev, need_depth: bool, need_feat: bool):
    """``(grad_depth, grad_feat)`` of ``grad_out [n_cells, C]``: the depth gradient per point (an atomic add per depth
    entry: a repeated ``ranks_depth`` gets the sum), the feature gradient per (feature row, channel) over the row's
    points in point order (a stable sort by ``ranks_feat`` on the device; no host read)."""
    init()
    C = feat.shape[-1]
    grad_out, feat = aligned(grad_out), aligned(feat)
    n_cells = grad_out.shape[0]
    n_rows = feat.numel() // C if C else 0
    grad_depth = torch.zeros_like(depth)  # (the depth gradient adds into it)
    P = ranks_bev.shape[0]
    if P == 0 or C == 0:
        return grad_depth, torch.zeros_like(feat)
    grad_feat = torch.empty_like(feat) if need_feat else torch.zeros_like(feat)  # (every (row, channel) written below)
    dev, v4 = feat.device, _vec4(feat, C)
    per = C // 4 if v4 else C
    if need_depth:
        def template():
            f, rows, i32, _ = _arrays(feat.dtype, dev, v4)
            return [rows, rows, i32, i32, i32, 0, 0, 0, 0, f]

        kernel = K.v2_grad_depth_vec4_kernel if v4 else K.v2_grad_depth_kernel
        flat_launch(kernel, template, dev, feat.dtype)(
            P, grad_out, feat, ranks_depth, ranks_feat, ranks_bev, depth.numel(), n_rows, n_cells, per, grad_depth)
    if need_feat:
        order = torch.argsort(ranks_feat, stable=True)  # [P] int64
        row_start = torch.searchsorted(ranks_feat[order], arange_int32(n_rows + 1, dev))  # [n_rows + 1] int64

        def template():
            f, rows, i32, i64 = _arrays(feat.dtype, dev, v4)
            return [rows, f, i32, i32, i64, i64, 0, 0, 0, rows]

        kernel = K.v2_grad_feat_vec4_kernel if v4 else K.v2_grad_feat_kernel
        flat_launch(kernel, template, dev, feat.dtype)(
            n_rows * per, grad_out, depth, ranks_depth, ranks_bev, order, row_start, depth.numel(), n_cells, per,
            grad_feat)
    return grad_depth, grad_feat


@torch.library.custom_op("dgbev_warp::bev_pool_v2_fwd", mutates_args=())
def _v2_fwd(depth: torch.Tensor, feat: torch.Tensor, ranks_depth: torch.Tensor, ranks_feat: torch.Tensor,
            ranks_bev: torch.Tensor, interval_starts: torch.Tensor, interval_lengths: torch.Tensor,
            n_cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(out [n_cells, C], flags [V2_FLAGS])``: :func:`_fwd_impl` with a flags tensor of its own."""
    flags = torch.zeros(K.V2_FLAGS, dtype=torch.int32, device=feat.device)
    out = _fwd_impl(depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, n_cells, flags)
    return out, flags


@_v2_fwd.register_fake
def _(depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, n_cells):
    return feat.new_empty((n_cells, feat.shape[-1])), feat.new_empty((K.V2_FLAGS,), dtype=torch.int32)


@torch.library.custom_op("dgbev_warp::bev_pool_v2_bwd", mutates_args=())
def _v2_bwd(grad_out: torch.Tensor, depth: torch.Tensor, feat: torch.Tensor, ranks_depth: torch.Tensor,
            ranks_feat: torch.Tensor, ranks_bev: torch.Tensor, need_depth: bool,
            need_feat: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_bwd_impl` as a custom op."""
    return _bwd_impl(grad_out, depth, feat, ranks_depth, ranks_feat, ranks_bev, need_depth, need_feat)


@_v2_bwd.register_fake
def _(grad_out, depth, feat, ranks_depth, ranks_feat, ranks_bev, need_depth, need_feat):
    return torch.empty_like(depth), torch.empty_like(feat)


def _v2_setup_context(ctx, inputs, output):
    depth, feat, ranks_depth, ranks_feat, ranks_bev = inputs[:5]
    ctx.save_for_backward(depth, feat, ranks_depth, ranks_feat, ranks_bev)
    ctx.mark_non_differentiable(output[1])


def _v2_backward(ctx, grad, _grad_flags):
    depth, feat, ranks_depth, ranks_feat, ranks_bev = ctx.saved_tensors
    nd, nf = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gd, gf = _v2_bwd(grad.contiguous(), depth, feat, ranks_depth, ranks_feat, ranks_bev, nd, nf)
    return (gd if nd else None, gf if nf else None) + (None,) * 6


_v2_fwd.register_autograd(_v2_backward, setup_context=_v2_setup_context)


class _EagerV2(torch.autograd.Function):
    """Eager autograd over :func:`_fwd_impl` / :func:`_bwd_impl` (the custom ops' bodies), flags written into the
    caller's slot."""

    @staticmethod
    def forward(ctx, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, shape,
                flags):
        ctx.save_for_backward(depth, feat, ranks_depth, ranks_feat, ranks_bev)
        B, Z, Y, X, C = shape
        out = _fwd_impl(depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths,
                        B * Z * Y * X, flags)
        return _to_bevdet(out, shape)  # one autograd node, BEVDet's layout

    @staticmethod
    def backward(ctx, grad):
        depth, feat, ranks_depth, ranks_feat, ranks_bev = ctx.saved_tensors
        nd, nf = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        body = _bwd_impl if direct_call_ok(grad, depth, feat) else _v2_bwd
        rows = grad.permute(0, 2, 3, 4, 1).contiguous().view(-1, grad.shape[1])  # [B*Z*Y*X, C]
        gd, gf = body(rows, depth, feat, ranks_depth, ranks_feat, ranks_bev, nd, nf)
        gd, gf = first_order_only("bev_pool_v2", (gd if nd else None, gf if nf else None), (grad, depth, feat),
                                  "call bev_pool(depth, feat, plan_from_bevdet(...), backend='torch')")
        return (gd, gf) + (None,) * 7


def _to_bevdet(out: torch.Tensor, shape) -> torch.Tensor:
    """``[B*Z*Y*X, C]`` as BEVDet's contiguous ``[B, C, Z, Y, X]``."""
    B, Z, Y, X, C = shape
    return out.view(B, Z, Y, X, C).permute(0, 4, 1, 2, 3).contiguous()


# ------------------------------------------------------------------------------------------------------ public op
def _index(name: str, t, device: torch.device) -> torch.Tensor:
    """An index array as contiguous int32 whose values are in range exactly when the original's are: int64 values
    are clamped to [-1, 2**31-1] first (both out of range of any array here), so nothing wraps into range."""
    check_index_array(name, t, device, int64=True)
    return _as_int32(t)


def _as_int32(t: torch.Tensor) -> torch.Tensor:
    if t.dtype == torch.int64:
        t = t.clamp(-1, _INT32_MAX).to(torch.int32)
    return t if t.is_contiguous() else t.contiguous()


def _work_dtype(depth: torch.Tensor, feat: torch.Tensor) -> torch.dtype:
    """float32, as BEVDet's ``.float()``; float64 when both inputs are (gradcheck)."""
    return torch.float64 if depth.dtype == feat.dtype == torch.float64 else torch.float32


def _as_work(t: torch.Tensor, work: torch.dtype) -> torch.Tensor:
    """``t`` as a contiguous tensor of ``work``: itself when it is one (``.to`` and ``.contiguous`` cost host time
    even when they return it)."""
    if t.dtype != work:
        t = t.to(work)
    return t if t.is_contiguous() else t.contiguous()


_CPU_FLAGS = threading.local()


def _cpu_flags() -> torch.Tensor:
    """This thread's ``[V2_FLAGS]`` int32 flags for a CPU call: zero between calls (a call that raises clears them
    first), so no call allocates or fills its own."""
    flags = getattr(_CPU_FLAGS, "flags", None)
    if flags is None:
        flags = _CPU_FLAGS.flags = torch.zeros(K.V2_FLAGS, dtype=torch.int32)
    return flags


def _shape5(bev_feat_shape) -> tuple[int, int, int, int, int]:
    shape = int_tuple("bev_feat_shape", bev_feat_shape, "5 ints (B, Z, Y, X, C)")
    if len(shape) != 5 or min(shape) <= 0:
        raise ValueError(f"bev_feat_shape must be 5 positive ints (B, Z, Y, X, C), got {shape}")
    return shape


def check_lengths(ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths) -> None:
    """``ValueError`` naming the arrays unless the three ranks have one length and the two interval arrays another
    (1-D tensors, already checked)."""
    n = ranks_bev.shape[0]
    if ranks_depth.shape[0] != n or ranks_feat.shape[0] != n:
        raise ValueError(f"ranks_depth, ranks_feat and ranks_bev must have one length, got {ranks_depth.shape[0]}, "
                         f"{ranks_feat.shape[0]}, {n}")
    if interval_lengths.shape[0] != interval_starts.shape[0]:
        raise ValueError(f"interval_lengths must have interval_starts' length {interval_starts.shape[0]}, got "
                         f"{interval_lengths.shape[0]}")


def bev_pool_v2(
    depth: torch.Tensor,
    feat: torch.Tensor,
    ranks_depth: torch.Tensor,
    ranks_feat: torch.Tensor,
    ranks_bev: torch.Tensor,
    bev_feat_shape,
    interval_starts: torch.Tensor,
    interval_lengths: torch.Tensor,
    check: str = "deferred",
) -> torch.Tensor:
    """Drop-in for BEVDet/mmdet3d's ``bev_pool_v2``: ``[B, C, Z, Y, X]``, differentiable w.r.t. ``depth`` and ``feat``
    (first order: a gradient of its gradient raises a ``RuntimeError``, as BEVDet's op has no second order either).

    Convention: see the module docstring. Each interval's sum runs over its points in order (float32; float64 when
    both inputs are float64); the forward is deterministic, and so is the backward unless ``ranks_depth`` repeats a
    value (then that entry's gradient is a sum of atomic adds).

    Takes what BEVDet's ``voxel_pooling_v2`` passes, as BEVDet's op does: ``depth`` and ``feat`` of any strides
    (``feat.permute(0, 1, 3, 4, 2)`` included) and any float dtype, mixed or not (float16, bfloat16, float32,
    float64); ranks and intervals int32 or int64 of any strides. Like BEVDet's op it computes in float32 and returns
    float32, except that two float64 inputs stay float64 (gradcheck); gradients come back in each input's own dtype.

    Checked on the host, raising ``TypeError``/``ValueError`` that names the argument (metadata only, no device read):
    ``bev_feat_shape`` 5 positive integers (floats and bools refused, not truncated); ``depth`` and ``feat`` on one
    device, ``feat.shape[-1] == C``; ranks and intervals 1-D integer tensors on that device, of matching lengths.

    Checked inside the kernels (a point check, then the sums), for every value (nothing out of range is read or
    written): ranks in range (int64 values are clamped before the int32 conversion, so nothing wraps into range);
    the intervals partition ``[0, len(ranks))`` in order; ``ranks_bev`` constant within each interval and increasing
    from one interval to the next (so no cell is in two intervals). A violation raises :class:`BevPoolV2IndexError`
    (a ``ValueError``) naming the arrays, and the cells of the intervals concerned hold NaN (on CUDA a cell that two
    intervals far apart both write, ``ranks_bev`` not sorted, may keep the unflagged interval's sum; a cell split into
    two neighbouring intervals is NaN from both):

    * ``check="deferred"`` (default): on the CPU at once; on CUDA without waiting for the GPU, by the first later
      ``bev_pool_v2`` call that finds this call's flags arrived (typically the next one), or by
      :func:`check_bev_pool_v2`, which waits. No host sync, so the call can be captured into a CUDA graph (replays'
      violations: :func:`check_bev_pool_v2`). Under ``torch.compile`` violations show only as NaN cells.
    * ``check="sync"``: this call waits for its flags and raises (one device sync on CUDA).

    For cameras that do not move between calls, a plan (:func:`~dgbev_warp.ops.bev_pool.plan_from_bevdet` +
    :func:`~dgbev_warp.ops.bev_pool.bev_pool`) skips even the sort of the backward.
    """
    if torch.jit.is_tracing():
        return _traced(depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts,
                       interval_lengths, check)
    if check not in CHECK_MODES:
        raise ValueError(f"check must be one of {CHECK_MODES}, got {check!r}")
    check_pool_float("depth", depth, contiguous=False)
    check_pool_float("feat", feat, contiguous=False)
    if feat.device != depth.device:
        raise ValueError(f"feat must be on depth's device {depth.device}, got {feat.device}")
    shape = _shape5(bev_feat_shape)
    B, Z, Y, X, C = shape
    if feat.ndim < 1 or feat.shape[-1] != C:
        raise ValueError(f"feat's last dimension must be C={C} of bev_feat_shape, got feat shape {tuple(feat.shape)}")
    n_cells = B * Z * Y * X
    if n_cells * C > _INT32_MAX:
        raise ValueError(f"bev_feat_shape {shape} has more than 2**31-1 elements")
    dev = depth.device
    ranks_depth = _index("ranks_depth", ranks_depth, dev)
    ranks_feat = _index("ranks_feat", ranks_feat, dev)
    ranks_bev = _index("ranks_bev", ranks_bev, dev)
    interval_starts = _index("interval_starts", interval_starts, dev)
    interval_lengths = _index("interval_lengths", interval_lengths, dev)
    check_lengths(ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths)
    n = ranks_bev.shape[0]
    if interval_starts.shape[0] == 0 and n:
        raise ValueError(f"interval_starts is empty but there are {n} ranks: the intervals must cover every point")
    if interval_starts.shape[0] > n:
        raise ValueError(f"interval_starts has {interval_starts.shape[0]} intervals for {n} points: the intervals "
                         "must partition the points (each at least one long)")
    if n and depth.numel() == 0:
        raise ValueError(f"depth is empty (shape {tuple(depth.shape)}) but there are {n} ranks to read from it")
    if n and feat.numel() == 0:
        raise ValueError(f"feat is empty (shape {tuple(feat.shape)}) but there are {n} ranks to read from it")
    work = _work_dtype(depth, feat)
    depth = _as_work(depth, work)  # (differentiable: the gradient returns in the input's dtype and strides)
    feat = _as_work(feat, work)
    found = tangents_of(depth=depth, feat=feat)  # forward-mode tangents (none without an open dual level)
    if found:
        return bilinear_dual(lambda d, f: bev_pool_v2(d, f, ranks_depth, ranks_feat, ranks_bev, shape, interval_starts,
                                                      interval_lengths, check), depth, feat, found)
    needs_grad = torch.is_grad_enabled() and (depth.requires_grad or feat.requires_grad)
    args = (depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, n_cells)
    if direct_call_ok(depth, feat):
        capturing = dev.type == "cuda" and torch.cuda.is_current_stream_capturing()
        if capturing and check == "sync":
            raise RuntimeError("bev_pool_v2(check='sync') waits for its flags, which a CUDA graph capture cannot hold: "
                               "capture the default check='deferred' and call check_bev_pool_v2() after replays")
        if capturing:  # no event or copy inside a capture: the replays' flags are read by check_bev_pool_v2()
            ring = _ring(_cuda_key(dev))
            flags = ring.graph_flags
        elif dev.type == "cuda":
            ring = _ring(_cuda_key(dev))
            ring.poll()  # earlier calls' flags that have arrived: raise now
            k = ring.take()
            flags = ring.flags[k]
        else:
            flags = _cpu_flags()
        if needs_grad:
            out = _EagerV2.apply(*args[:-1], shape, flags)  # [B, C, Z, Y, X]
        else:
            out = _to_bevdet(_fwd_impl(*args, flags), shape)
        if dev.type == "cuda" and not capturing:
            if check == "sync":
                row = flags.tolist()
                if any(row):
                    flags.zero_()
                    raise BevPoolV2IndexError(_message(row, "this call"))
            else:
                ring.post(k)
        elif dev.type != "cuda":
            row = flags.tolist()
            if any(row):
                flags.zero_()  # (this thread's buffer, for its next call)
                raise BevPoolV2IndexError(_message(row, "this call"))
    else:  # traced (torch.compile) or a tensor subclass: the custom op
        out = _to_bevdet(_v2_fwd(*args)[0], shape)
    return out


def _traced(depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts, interval_lengths,
            check: str) -> torch.Tensor:
    """:func:`bev_pool_v2` inside ``torch.jit.trace``: every check of an eager call (``check="sync"``) made on the
    trace-time inputs with the trace paused, then what the graph records: the conversions, the custom op (whose
    kernels check every index of a replay's arrays: a violation shows as NaN cells) and the layout."""
    with jit_trace_paused(), torch.no_grad():
        bev_feat_shape = traced_sizes(bev_feat_shape)  # (BEVDet reads B and C off the tensors' traced shapes)
        bev_pool_v2(depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts, interval_lengths,
                    "sync" if check in CHECK_MODES else check)
        shape = _shape5(bev_feat_shape)
    work = _work_dtype(depth, feat)
    B, Z, Y, X, _ = shape
    out = _v2_fwd(_as_work(depth, work), _as_work(feat, work), *(_as_int32(t) for t in (
        ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths)), B * Z * Y * X)[0]
    return _to_bevdet(out, shape)
