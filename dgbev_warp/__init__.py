"""dgbev-warp: DG-BEV with NVIDIA Warp kernels (frustum lifting, BEV pooling, homography warps) as PyTorch ops.

The ops are importable from the top level, e.g. ``dgbev_warp.bev_pool_v2`` is a drop-in for BEVDet/mmdet3d's op of
that name. They are loaded lazily so that ``import dgbev_warp`` stays cheap.
"""
__version__ = "0.1.0"

_OPS = ("PoolPlan", "build_pool_plan", "FrustumPlan", "build_frustum_plan", "bev_pool", "bev_pool_v2",
        "check_bev_pool_v2", "BevPoolV2IndexError", "plan_from_bevdet", "bev_pool_from_geometry", "frustum_points",
        "warp_perspective")
__all__ = ["BEVGrid", *_OPS]


def __getattr__(name):
    if name in _OPS:
        from dgbev_warp import ops

        return getattr(ops, name)
    if name == "BEVGrid":
        from dgbev_warp.grid import BEVGrid

        return BEVGrid
    raise AttributeError(f"module 'dgbev_warp' has no attribute {name!r}")
