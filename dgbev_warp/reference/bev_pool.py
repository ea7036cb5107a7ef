"""Pure-torch BEV pooling references (slow, simple, materialise ``[points, C]``): ground truth for tests and benches.

Convention:
    depth ``[B, N, D, fH, fW]``, feat ``[B, N, fH, fW, C]``, geometry ``[B, N, D, fH, fW, 3]`` in the augmented ego
    frame (x forward, y left, z up); a point is kept iff ``min <= p < max`` on every axis of the
    :class:`~dgbev_warp.grid.BEVGrid`, cell ``floor((p - min) / step)``. Output ``[B, nz*C, ny, nx]``, z-major channel
    stacking (channel ``z*C + c``), as BEVDet's ``torch.cat(x.unbind(2), 1)``. Sums run in float32 (float64 for
    float64 inputs) and are cast back to the input dtype. All functions are differentiable by plain torch autograd.
"""
from __future__ import annotations

import torch

from dgbev_warp.grid import BEVGrid


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _cells_to_bev(cells: torch.Tensor, b: int, nz: int, ny: int, nx: int, dtype: torch.dtype) -> torch.Tensor:
    c = cells.shape[-1]
    out = cells.view(b, nz, ny, nx, c).permute(0, 1, 4, 2, 3)  # [B, nz, C, ny, nx]
    return out.reshape(b, nz * c, ny, nx).to(dtype)


def bev_pool_reference(depth: torch.Tensor, feat: torch.Tensor, geometry: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Lift-splat straight from the geometry (no plan): ``[B, nz*C, ny, nx]``."""
    B, N, D, fH, fW = depth.shape
    C = feat.shape[-1]
    nz, ny, nx = grid.shape_zyx
    acc = _acc_dtype(depth.dtype)
    g = geometry.detach().to(acc)  # [B, N, D, fH, fW, 3]
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], dtype=acc, device=g.device)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], dtype=acc, device=g.device)
    step = torch.tensor([grid.xbound[2], grid.ybound[2], grid.zbound[2]], dtype=acc, device=g.device)
    inside = ((g >= lo) & (g < hi)).all(-1)  # [B, N, D, fH, fW]
    idx = torch.floor((g - lo) / step).long()
    ix = idx[..., 0].clamp(0, nx - 1)
    iy = idx[..., 1].clamp(0, ny - 1)
    iz = idx[..., 2].clamp(0, nz - 1)
    bidx = torch.arange(B, device=g.device).view(B, 1, 1, 1, 1).expand_as(ix)
    cell = ((bidx * nz + iz) * ny + iy) * nx + ix  # [B, N, D, fH, fW]
    x = depth.to(acc).unsqueeze(-1) * feat.to(acc).unsqueeze(2)  # [B, N, D, fH, fW, C]
    x = x[inside]  # [P, C]
    out = torch.zeros(B * nz * ny * nx, C, dtype=acc, device=g.device).index_add(0, cell[inside], x)
    return _cells_to_bev(out, B, nz, ny, nx, depth.dtype)


def bev_pool_from_ranks(
    depth: torch.Tensor,
    feat: torch.Tensor,
    ranks_depth: torch.Tensor,
    ranks_feat: torch.Tensor,
    ranks_bev: torch.Tensor,
    n_cells: int,
) -> torch.Tensor:
    """``out[ranks_bev[p], :] += depth.flat[ranks_depth[p]] * feat.view(-1, C)[ranks_feat[p], :]``: ``[n_cells, C]``.

    Accumulates in float32 (float64 for float64 inputs); returns the accumulator dtype.
    """
    C = feat.shape[-1]
    acc = _acc_dtype(depth.dtype)
    d = depth.reshape(-1)[ranks_depth.long()].to(acc)  # [P]
    f = feat.reshape(feat.shape[:-1].numel(), C)[ranks_feat.long()].to(acc)  # [P, C]
    return torch.zeros(n_cells, C, dtype=acc, device=feat.device).index_add(0, ranks_bev.long(), d[:, None] * f)


def bev_pool_plan_reference(depth: torch.Tensor, feat: torch.Tensor, plan) -> torch.Tensor:
    """Reference pooling through a :class:`~dgbev_warp.ops.pool_plan.PoolPlan`: ``[B, nz*C, ny, nx]``."""
    B, nz, ny, nx = plan.bev_shape
    cells = bev_pool_from_ranks(depth, feat, plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, B * nz * ny * nx)
    return _cells_to_bev(cells, B, nz, ny, nx, depth.dtype)


def bev_pool_cumsum(depth: torch.Tensor, feat: torch.Tensor, plan) -> torch.Tensor:
    """LSS's "cumsum trick" (Philion & Fidler 2020) on a cell-sorted plan: ``[B, nz*C, ny, nx]``.

    Cumulative sum of the per-point products in cell order, read at each interval's last point, differenced.
    (Fast on GPUs, but loses precision for long runs; here it is a baseline for benchmarks.)
    """
    B, nz, ny, nx = plan.bev_shape
    C = feat.shape[-1]
    acc = _acc_dtype(depth.dtype)
    cells = torch.zeros(B * nz * ny * nx, C, dtype=acc, device=feat.device)
    if plan.num_intervals > 0:
        d = depth.reshape(-1)[plan.ranks_depth.long()].to(acc)  # [P]
        x = d[:, None] * feat.reshape(feat.shape[:-1].numel(), C)[plan.ranks_feat.long()].to(acc)  # [P, C]
        # the scan runs along the innermost axis of a [C, P] copy: torch's CUDA cumsum of [P, C] along dim 0 scans
        # each of the C columns serially (with it this op is about 200x slower than the index_add reference at the
        # bench's B = 1 on an H100)
        x = x.t().contiguous().cumsum(1)  # [C, P]
        ends = (plan.interval_starts + plan.interval_lengths - 1).long()  # [M]
        x = x[:, ends].t()  # [M, C]
        x = torch.cat([x[:1], x[1:] - x[:-1]], 0)  # [M, C]
        cells = cells.index_copy(0, plan.ranks_bev[ends].long(), x)
    return _cells_to_bev(cells, B, nz, ny, nx, depth.dtype)


def bev_pool_v2_reference(
    depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts, interval_lengths
) -> torch.Tensor:
    """mmdet3d ``bev_pool_v2`` semantics in torch: ``[B, C, Z, Y, X]`` (intervals partition the point list)."""
    B, Z, Y, X, C = (int(s) for s in bev_feat_shape)
    cells = bev_pool_from_ranks(depth, feat, ranks_depth, ranks_feat, ranks_bev, B * Z * Y * X)
    return cells.view(B, Z, Y, X, C).permute(0, 4, 1, 2, 3).contiguous().to(depth.dtype)
