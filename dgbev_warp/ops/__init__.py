"""Torch-facing ops over Warp kernels (validation + autograd live here; kernels in ``dgbev_warp.kernels``)."""
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_from_geometry, bev_pool_v2, plan_from_bevdet
from dgbev_warp.ops.bev_pool_v2 import BevPoolV2IndexError, check_bev_pool_v2
from dgbev_warp.ops.frustum_plan import FrustumPlan, build_frustum_plan
from dgbev_warp.ops.frustum import frustum_points
from dgbev_warp.ops.pool_plan import PoolPlan, build_pool_plan
from dgbev_warp.ops.warp_perspective import warp_perspective

__all__ = ["PoolPlan", "build_pool_plan", "FrustumPlan", "build_frustum_plan", "bev_pool", "bev_pool_v2",
           "check_bev_pool_v2", "BevPoolV2IndexError", "plan_from_bevdet", "bev_pool_from_geometry", "frustum_points",
           "warp_perspective"]
