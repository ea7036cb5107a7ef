"""Frustum plan: BEV pooling of a lift-splat frustum with no host read, from the plan's build to the backward.

Convention:
    ``geometry [B, N, D, fH, fW, 3]`` in the augmented ego frame (x forward, y left, z up, metres), cells as
    :mod:`~dgbev_warp.ops.pool_plan` (``ix = floor((x - xmin) / dx)``, a point is kept iff ``min <= p < max`` on all
    axes, NaN is outside). Points are enumerated ray by ray (``p = ray * D + d``, ``ray`` the feature pixel
    ``(b*N + n)*fH*fW + h*fW + w``); ``keys [P]`` holds each point's flat cell ``((b*nz + iz)*ny + iy)*nx + ix`` or
    ``B*nz*ny*nx`` outside the grid, ``order [2, P]`` the points sorted by key (stable) as their ray (row 0) and their
    depth entry ``((b*N + n)*D + d)*fH*fW + h*fW + w`` (row 1), ``cell_start [B*nz*ny*nx + 1]`` where each cell's points
    begin in ``order``, and ``ray_range [2, B*N*fH*fW]`` each ray's first bin inside the grid and one past its last
    (0 and 0 when none is).

Unlike :class:`~dgbev_warp.ops.pool_plan.PoolPlan`, which keeps only the points inside the grid (its size, and that
of its runs and schedule, are read back to the host), this plan keeps every point of the frustum at a fixed size:
building it is one Warp launch, one stable sort, one ``searchsorted`` and two Warp launches (``order``, the rays'
ranges) on the device, and a call's outputs are written in full by the kernels (no zero fill): the forward is one
launch, the backward one launch for both gradients, and the backward of ``feat`` walks each ray's bins inside the
grid in their natural order (no pixel sort). For cameras that move
every step (training with augmentation) this is the plan to build; :func:`~dgbev_warp.ops.bev_pool.bev_pool` takes
either.

Trust: the kernels read the plan's arrays unchecked, so a plan comes only from :func:`build_frustum_plan` (a
hand-made one or a ``dataclasses.replace`` copy is refused by ``bev_pool``); its arrays are private (``_keys``,
``_order``, ``_cell_start``, ``_ray_range``) and in range by construction. A pickled, copied or ``torch.save``-d plan
keeps its shapes and cells only; loading checks the cells' range and builds the rest again.
"""
from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass, field

import torch
import warp as wp

from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import frustum_pool as K
from dgbev_warp.kernels.bev_pool import vec4_type
from dgbev_warp.ops.eager_pool import EagerProgramPool, plan_of
from dgbev_warp.ops.pool_plan import _tracked_tensors, arange_int32, check_geometry
from dgbev_warp.ops.validate import refuse_trace
from dgbev_warp.warp_runtime import Typed, aligned, direct_call_ok, flat_launch, init, launch

__all__ = ["FrustumPlan", "build_frustum_plan"]

_INT32_MAX = 2**31 - 1
_TOKEN = object()  # marks the plans build_frustum_plan made


@dataclass(frozen=True, eq=False)
class FrustumPlan:
    """Every frustum point's BEV cell, in ray order and sorted by cell (see the module docstring). Build it with
    :func:`build_frustum_plan` and pass it to :func:`~dgbev_warp.ops.bev_pool.bev_pool`."""

    input_shape: tuple[int, int, int, int, int]  # (B, N, D, fH, fW) of the depth it was built for
    bev_shape: tuple[int, int, int, int]  # (B, nz, ny, nx)
    _keys: torch.Tensor = field(repr=False)  # [P] int32, ray order
    _order: torch.Tensor = field(repr=False)  # [2, P] int32, points sorted by cell: ray, depth entry
    _cell_start: torch.Tensor = field(repr=False)  # [n_cells + 1] int32
    _ray_range: torch.Tensor = field(repr=False)  # [2, B*N*fH*fW] int32: each ray's first bin in the grid, last + 1
    # the mark of the plans made here: not an __init__ argument, so that neither a hand-made plan nor a
    # dataclasses.replace copy (whose arrays may be anything) carries it
    _token: object = field(default=None, init=False, repr=False, compare=False)
    _cache: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    @property
    def device(self) -> torch.device:
        return self._keys.device

    @property
    def num_cells(self) -> int:
        b, nz, ny, nx = self.bev_shape
        return b * nz * ny * nx

    def output_shape(self, channels: int) -> tuple[int, int, int, int]:
        b, nz, ny, nx = self.bev_shape
        return (b, nz * channels, ny, nx)

    def __reduce__(self):
        """For pickle, ``copy`` and ``torch.save``: the shapes and the points' cells only (not the recorded launches,
        whose ctypes pointers do not pickle). Loading checks the cells and sorts them again
        (:func:`_frustum_plan_of_keys`), so that the kernels read only arrays made here."""
        return (_frustum_plan_of_keys, (self.input_shape, self.bev_shape, self._keys))


def build_frustum_plan(geometry: torch.Tensor, grid: BEVGrid) -> FrustumPlan:
    """The :class:`FrustumPlan` of ``geometry [B, N, D, fH, fW, 3]`` (float32 or float64, augmented-ego-frame points)
    on ``grid``: one Warp launch for the cells, one stable sort, one ``searchsorted``, two Warp launches for the
    sorted points' rays and depth entries and for the rays' ranges inside the grid; no host read."""
    refuse_trace("build_frustum_plan")
    check_geometry(geometry, grid, dtypes=(torch.float32, torch.float64))
    B, N, D, fH, fW, _ = (int(s) for s in geometry.shape)
    nz, ny, nx = grid.shape_zyx
    P, n_cells = B * N * D * fH * fW, B * nz * ny * nx
    if min(B, N, D, fH, fW) <= 0:
        raise ValueError(f"geometry must have no empty dimension, got {tuple(geometry.shape)}")
    if 3 * P > _INT32_MAX or n_cells + 1 > _INT32_MAX:
        raise ValueError(f"geometry {tuple(geometry.shape)} / grid {grid.shape_zyx} too large: point and cell counts "
                         "must fit int32")
    init()
    dev = geometry.device
    g = geometry.detach()
    g = g if g.is_contiguous() else g.contiguous()
    vec = wp.vec3d if g.dtype == torch.float64 else wp.vec3f
    lo = vec(grid.xbound[0], grid.ybound[0], grid.zbound[0])
    hi = vec(grid.xbound[1], grid.ybound[1], grid.zbound[1])
    step = vec(grid.xbound[2], grid.ybound[2], grid.zbound[2])
    with _tracked_tensors():
        keys = torch.empty(P, dtype=torch.int32, device=dev)
        launch(K.frustum_keys_kernel, P, [g.view(-1), D, fH * fW, N, lo, hi, step, nx, ny, nz, n_cells, keys], dev)
    return _plan_of_keys((B, N, D, fH, fW), (B, nz, ny, nx), keys)


def _plan_of_keys(input_shape, bev_shape, keys: torch.Tensor) -> FrustumPlan:
    """The plan of in-range ``keys [P]`` (int32, each point's cell or ``n_cells`` outside): one stable sort, one
    ``searchsorted``, the sorted points' rays and depth entries (one launch) and the rays' ranges of bins inside the
    grid (one launch)."""
    b, nz, ny, nx = bev_shape
    _, _, D, fH, fW = input_shape
    n_cells = b * nz * ny * nx
    with _tracked_tensors():
        sorted_keys, points = torch.sort(keys, stable=True)
        cell_start = torch.searchsorted(sorted_keys, arange_int32(n_cells + 1, keys.device), out_int32=True)
        order = torch.empty(2, keys.shape[0], dtype=torch.int32, device=keys.device)
        launch(K.frustum_order_kernel, keys.shape[0], [points, D, fH * fW, order], keys.device)
        n_rays = keys.shape[0] // D
        ray_range = torch.empty(2, n_rays, dtype=torch.int32, device=keys.device)
        launch(K.frustum_ray_range_kernel, n_rays, [keys, D, n_cells, ray_range[0], ray_range[1]], keys.device)
    plan = FrustumPlan(input_shape=input_shape, bev_shape=bev_shape, _keys=keys, _order=order, _cell_start=cell_start,
                       _ray_range=ray_range)
    object.__setattr__(plan, "_token", _TOKEN)
    return plan


def _frustum_plan_of_keys(input_shape, bev_shape, keys) -> FrustumPlan:
    """A pickled or copied :class:`FrustumPlan` loaded: its shapes and cells checked (one host read), then sorted as
    :func:`build_frustum_plan` sorts them. Raises ``ValueError`` naming the field."""
    for name, shape, n in (("input_shape", input_shape, 5), ("bev_shape", bev_shape, 4)):
        if (not isinstance(shape, tuple) or len(shape) != n
                or not all(type(s) is int and 0 < s <= _INT32_MAX for s in shape)):
            raise ValueError(f"a loaded FrustumPlan's {name} must be a tuple of {n} positive ints, got {shape!r}")
    if bev_shape[0] != input_shape[0]:
        raise ValueError(f"a loaded FrustumPlan's bev_shape {bev_shape} must have input_shape's batch size "
                         f"{input_shape[0]}")
    P = math.prod(input_shape)
    n_cells = math.prod(bev_shape)
    if 3 * P > _INT32_MAX or n_cells + 1 > _INT32_MAX:
        raise ValueError(f"a loaded FrustumPlan's input_shape {input_shape} / bev_shape {bev_shape} are too large: "
                         "point and cell counts must fit int32")
    if not isinstance(keys, torch.Tensor) or keys.dtype != torch.int32 or keys.shape != (P,):
        got = f"{keys.dtype} {tuple(keys.shape)}" if isinstance(keys, torch.Tensor) else type(keys).__name__
        raise ValueError(f"a loaded FrustumPlan's keys must be an int32 tensor of shape ({P},) (one per point of "
                         f"input_shape {input_shape}), got {got}")
    lo, hi = torch.aminmax(keys)
    lo, hi = int(lo), int(hi)
    if lo < 0 or hi > n_cells:
        raise ValueError(f"a loaded FrustumPlan's keys must lie in [0, {n_cells}] (a cell of bev_shape {bev_shape}, "
                         f"or {n_cells} outside the grid), got values in [{lo}, {hi}]")
    return _plan_of_keys(input_shape, bev_shape, keys.contiguous())


# ---------------------------------------------------------------------------------------------------------- kernels
def _layout(dtype: torch.dtype, C: int):
    """``(per, row element type or None, zero, wzero)``: four-vectors when C % 4 == 0 (float16/bfloat16/float32),
    else scalars; the accumulators' zeros."""
    v4 = vec4_type(dtype, C)
    wzero = wp.float64(0.0) if dtype == torch.float64 else wp.float32(0.0)
    if v4 is not None:
        return C // 4, v4, wp.vec4f(), wzero
    return C, None, wzero, wzero


def _rows(t: torch.Tensor, v4):
    return Typed(t.view(-1, 4), v4) if v4 is not None else t.view(-1)


def _fwd_impl(depth, feat, keys, order, cell_start, n_cells: int) -> torch.Tensor:
    """``[n_cells, C]`` cell-major, channel-last: one launch, every element written."""
    init()
    C = feat.shape[-1]
    feat = aligned(feat)
    out = torch.empty(n_cells, C, dtype=feat.dtype, device=feat.device)
    if C == 0 or n_cells == 0:
        return out
    per, v4, zero, wzero = _layout(feat.dtype, C)
    launch(K.frustum_fwd_kernel, n_cells * per, [depth.view(-1), _rows(feat, v4), order[0], order[1], cell_start, per,
                                                 wzero, zero, _rows(out, v4)], feat.device)
    return out


def _bwd_impl(grad_out, depth, feat, keys, ray_range, need_depth: bool, need_feat: bool):
    """``(grad_depth, grad_feat)``: one launch, every element of a wanted gradient written (zeros otherwise)."""
    init()
    C = feat.shape[-1]
    grad_out, feat = aligned(grad_out), aligned(feat)
    D, HW = depth.shape[2], depth.shape[3] * depth.shape[4]
    n_cells = grad_out.shape[0]
    grad_depth = torch.empty_like(depth) if need_depth else torch.zeros_like(depth)
    grad_feat = torch.empty_like(feat) if need_feat and C else torch.zeros_like(feat)
    if C == 0:
        if need_depth:
            grad_depth.zero_()
        return grad_depth, grad_feat
    per, v4, zero, wzero = _layout(feat.dtype, C)
    nd = keys.shape[0] if need_depth else 0
    nf = (feat.numel() // C) * per if need_feat else 0
    launch(K.frustum_bwd_kernel, nd + nf, [_rows(grad_out, v4), depth.view(-1), _rows(feat, v4), keys, ray_range[0],
                                           ray_range[1], D, HW, per, n_cells, nd, wzero, zero, grad_depth.view(-1),
                                           _rows(grad_feat, v4)], feat.device)
    return grad_depth, grad_feat


@torch.library.custom_op("dgbev_warp::frustum_pool_fwd", mutates_args=())
def _frustum_pool_fwd(depth: torch.Tensor, feat: torch.Tensor, keys: torch.Tensor, order: torch.Tensor,
                      cell_start: torch.Tensor, ray_range: torch.Tensor, n_cells: int) -> torch.Tensor:
    """:func:`_fwd_impl` as a custom op (autograd, ``torch.compile``, ``opcheck``), after a check of the inputs'
    shapes against the plan's keys (host metadata only: a graph recorded by ``torch.jit.trace`` replays the op without
    :func:`~dgbev_warp.ops.bev_pool.bev_pool`'s checks)."""
    if (depth.ndim != 5 or feat.ndim != 5 or keys.shape[0] != depth.numel()
            or tuple(feat.shape[:-1]) != (depth.shape[0], depth.shape[1], depth.shape[3], depth.shape[4])):
        raise ValueError(f"bev_pool: depth {list(depth.shape)} and feat {list(feat.shape)} do not fit the frustum "
                         f"plan's {keys.shape[0]} points (depth [B, N, D, fH, fW], feat [B, N, fH, fW, C]); a graph "
                         "traced with one shape was called with another?")
    return _fwd_impl(depth, feat, keys, order, cell_start, n_cells)


@_frustum_pool_fwd.register_fake
def _(depth, feat, keys, order, cell_start, ray_range, n_cells):
    return feat.new_empty((n_cells, feat.shape[-1]))


@torch.library.custom_op("dgbev_warp::frustum_pool_bwd", mutates_args=())
def _frustum_pool_bwd(grad_out: torch.Tensor, depth: torch.Tensor, feat: torch.Tensor, keys: torch.Tensor,
                      ray_range: torch.Tensor,
                      need_depth: bool, need_feat: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_bwd_impl` as a custom op."""
    return _bwd_impl(grad_out, depth, feat, keys, ray_range, need_depth, need_feat)


@_frustum_pool_bwd.register_fake
def _(grad_out, depth, feat, keys, ray_range, need_depth, need_feat):
    return torch.empty_like(depth), torch.empty_like(feat)


def _setup_context(ctx, inputs, output):
    depth, feat, keys, _order, _cell_start, ray_range = inputs[:6]
    ctx.save_for_backward(depth, feat, keys, ray_range)


def _backward(ctx, grad):
    depth, feat, keys, ray_range = ctx.saved_tensors
    nd, nf = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gd, gf = _frustum_pool_bwd(grad.contiguous(), depth, feat, keys, ray_range, nd, nf)
    return (gd if nd else None, gf if nf else None) + (None,) * 5


_frustum_pool_fwd.register_autograd(_backward, setup_context=_setup_context)


class _Program:
    """The plan's eager calls for one (dtype, C, device, thread): each a :class:`~dgbev_warp.warp_runtime.FlatLaunch`
    shared by all plans of that dtype and layout, given the plan's arrays per call. Unlike a ``PoolPlan``'s programs,
    which bind their plan's arrays once (``BoundLaunch``), nothing is recorded per plan: a frustum plan is the plan of
    cameras that change every step, used for one forward and backward."""

    def __init__(self, plan: FrustumPlan, dtype: torch.dtype, C: int, device: torch.device):
        init()
        self._plan = weakref.ref(plan)  # (the plan holds its programs: a strong reference back would be a cycle)
        self.dtype, self.C, self.device = dtype, C, device
        B, N, D, fH, fW = plan.input_shape
        self.n_cells, self.D, self.HW = plan.num_cells, D, fH * fW
        self.per, self.v4, self.zero, self.wzero = _layout(dtype, C)
        self.empty = C == 0
        if self.empty:
            return
        # each kernel's launch, shared by every plan of this dtype and layout on this device and thread (the plan's
        # arrays are passed per call: a new plan each training step records nothing)
        key = (dtype, self.v4 is not None)  # (what fixes the launches' signatures and their zeros)
        self.fwd, self.bwd = (flat_launch(k, lambda k=k: self._template(k), device, key)
                              for k in (K.frustum_fwd_kernel, K.frustum_bwd_kernel))
        # the backward's threads: one per point (depth gradient), then one per (feature row, channel group)
        self.P = plan._keys.shape[0]
        self.bwd_dim = self.P + B * N * self.HW * self.per

    def _template(self, kernel):
        """The argument list of ``kernel``'s shared :class:`FlatLaunch` (empty tensors of this program's types)."""
        stub = torch.empty(0, dtype=self.dtype, device=self.device)
        idx = torch.empty(0, dtype=torch.int32, device=self.device)
        if kernel is K.frustum_fwd_kernel:
            return [stub, _rows(stub, self.v4), idx, idx, idx, 0, self.wzero, self.zero, _rows(stub, self.v4)]
        return [_rows(stub, self.v4), stub, _rows(stub, self.v4), idx, idx, idx, 0, 0, 0, 0, 0, self.wzero, self.zero,
                stub, _rows(stub, self.v4)]

    @property
    def plan(self) -> FrustumPlan:
        """The plan this program was recorded for (held weakly, as ``bev_pool``'s programs hold theirs)."""
        return plan_of(self._plan)

    def forward(self, depth, feat):
        out = torch.empty(self.n_cells, self.C, dtype=self.dtype, device=self.device)
        if not self.empty:
            plan = self.plan
            self.fwd(self.n_cells * self.per, depth, aligned(feat), plan._order[0], plan._order[1], plan._cell_start,
                     self.per, None, None, out)
        return out

    def backward_of(self, grad, depth, feat, need_depth: bool, need_feat: bool):
        """The gradients of ``grad`` ``[n_cells, C]``, for :class:`EagerProgramPool`: the recorded launch for a plain
        tensor, the custom op otherwise."""
        if direct_call_ok(grad, depth, feat):
            return self.backward(grad.contiguous(), depth, feat, need_depth, need_feat)
        plan = self.plan
        return _frustum_pool_bwd(grad.contiguous(), depth, feat, plan._keys, plan._ray_range, need_depth, need_feat)

    def backward(self, grad_out, depth, feat, need_depth: bool, need_feat: bool):
        plan = self.plan
        if self.empty or not (need_depth and need_feat):  # (the rare cases: the custom op's body)
            return _bwd_impl(grad_out, depth, feat, plan._keys, plan._ray_range, need_depth, need_feat)
        grad_out, feat = aligned(grad_out), aligned(feat)
        grad_depth, grad_feat = torch.empty_like(depth), torch.empty_like(feat)
        lo, hi = plan._ray_range
        self.bwd(self.bwd_dim, grad_out, depth, feat, plan._keys, lo, hi, self.D, self.HW, self.per, self.n_cells,
                 self.P, None, None, grad_depth, grad_feat)
        return grad_depth, grad_feat


def _program(plan: FrustumPlan, dtype: torch.dtype, C: int, device: torch.device) -> _Program:
    key = (dtype, C, device, threading.get_ident())
    prog = plan._cache.get(key)
    if prog is None:
        prog = plan._cache[key] = _Program(plan, dtype, C, device)
    return prog


def pool_cells(depth: torch.Tensor, feat: torch.Tensor, plan: FrustumPlan, needs_grad: bool) -> torch.Tensor:
    """``[n_cells, C]`` for checked inputs: the recorded launches in eager mode, the custom op otherwise."""
    if direct_call_ok(depth, feat):
        prog = _program(plan, depth.dtype, int(feat.shape[-1]), depth.device)
        return EagerProgramPool.apply(depth, feat, prog) if needs_grad else prog.forward(depth, feat)
    return _frustum_pool_fwd(depth, feat, plan._keys, plan._order, plan._cell_start, plan._ray_range, plan.num_cells)


def pool_cells_reference(depth: torch.Tensor, feat: torch.Tensor, plan: FrustumPlan) -> torch.Tensor:
    """Pure torch (``index_add`` of the ``[points, C]`` products), differentiable: ``[n_cells, C]`` in the
    accumulator type (float32; float64 for float64)."""
    B, N, D, fH, fW = plan.input_shape
    C = feat.shape[-1]
    acc = torch.float64 if depth.dtype == torch.float64 else torch.float32
    keys = plan._keys.long()
    inside = keys < plan.num_cells  # [P]
    d = depth.to(acc).reshape(B * N, D, fH * fW).transpose(1, 2).reshape(-1)  # [P] ray order
    rows = torch.arange(keys.shape[0], device=keys.device) // D  # [P] feature row
    x = d[inside, None] * feat.to(acc).reshape(B * N * fH * fW, C)[rows[inside]]  # [P', C]
    return torch.zeros(plan.num_cells, C, dtype=acc, device=depth.device).index_add(0, keys[inside], x)
