"""BEVDet's ``voxel_pooling_prepare_v2`` arrays as a :class:`~dgbev_warp.ops.pool_plan.PoolPlan` (for
:func:`~dgbev_warp.ops.bev_pool.bev_pool`, which re-exports :func:`plan_from_bevdet`)."""
from __future__ import annotations

import torch

from dgbev_warp.ops.bev_pool_v2 import check_lengths
from dgbev_warp.ops.pool_plan import PoolPlan
from dgbev_warp.ops.validate import check_index_array, int_tuple, refuse_trace

__all__ = ["plan_from_bevdet"]

_INT32_MAX = 2**31 - 1


def plan_from_bevdet(depth_shape, ranks_depth: torch.Tensor, ranks_feat: torch.Tensor, ranks_bev: torch.Tensor,
                     bev_feat_shape, interval_starts: torch.Tensor, interval_lengths: torch.Tensor) -> PoolPlan:
    """BEVDet's ``voxel_pooling_prepare_v2`` arrays as a :class:`PoolPlan` for :func:`bev_pool` (the fast path of
    :func:`bev_pool_v2`: checked once, on its first use, then reused with its runs and backward arrays).

    Convention: ``depth_shape`` is ``(B, N, D, fH, fW)`` of the depth the arrays index, ``bev_feat_shape`` BEVDet's
    ``(B, Z, Y, X, C)``; ranks and intervals as BEVDet builds them (int32 or int64; points sorted by ``ranks_bev``).
    ``bev_pool(depth, feat, plan)`` with ``feat [B, N, fH, fW, C]`` then returns ``[B, Z*C, Y, X]``, i.e.
    ``torch.cat(bev_pool_v2(...).unbind(2), 1)``. Refused here, with a ``TypeError``/``ValueError`` naming the
    argument: shapes that are not sequences of ints (floats and bools refused; ``bev_feat_shape`` of another length
    than 5), index arrays that are not 1-D int32/int64 tensors on one device, ranks or intervals of different
    lengths. A plan whose sizes or arrays do not fit ``depth_shape`` is refused by :meth:`PoolPlan.validate` on first
    use, naming the field or array.
    """
    # integer sequences here (bev_feat_shape of 5, for its C is dropped); sizes and values are checked by
    # PoolPlan.validate on first use, naming plan.input_shape / plan.bev_shape
    refuse_trace("plan_from_bevdet")
    input_shape = int_tuple("depth_shape", depth_shape, "5 ints (B, N, D, fH, fW)")
    B, Z, Y, X, _ = int_tuple("bev_feat_shape", bev_feat_shape, "5 ints (B, Z, Y, X, C)", n=5)
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        check_index_array(name, t, ranks_bev.device if isinstance(ranks_bev, torch.Tensor) else torch.device("cpu"),
                     int64=True)
    check_lengths(ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths)
    # int64 values clamped to [-1, 2**31-1] before the int32 conversion (both out of range of any plan): nothing
    # wraps into range, and the plan's validation on first use names the array
    as32 = lambda *ts: torch.stack([t.clamp(-1, _INT32_MAX) if t.dtype == torch.int64 else t  # noqa: E731
                                    for t in ts]).to(torch.int32).contiguous()
    ranks = as32(ranks_depth, ranks_feat, ranks_bev)  # [3, P]
    intervals = as32(interval_starts, interval_lengths)  # [2, M]
    return PoolPlan(ranks=ranks, intervals=intervals, input_shape=input_shape, bev_shape=(B, Z, Y, X))
