"""Lift-splat view transform: frustum geometry → pooling plan → BEV pooling, with the plan cached for fixed cameras.

Convention:
    depth bins are metric depth along the camera z axis (``arange(min, max, step)``), or scale-invariant units when
    ``depth_scale`` is given (metric = bin × depth_scale, DG-BEV). Geometry follows ``docs/conventions.md``: frustum
    cell ``(i, j)`` of the stride-``s`` map sits at input pixel ``((j+0.5)s-0.5, (i+0.5)s-0.5)``, points end up in
    the augmented ego frame (after ``bev_aug``) and are pooled into ``grid``. Depth is ``[B, N, D, fH, fW]`` (already
    softmaxed), context ``[B, N, fH, fW, C]``, BEV ``[B, C, Y, X]``.

Plans: see :func:`plan_kind` (on the Warp backend on CUDA a :class:`~dgbev_warp.ops.frustum_plan.FrustumPlan` for new
cameras, replaced by a :class:`~dgbev_warp.ops.pool_plan.PoolPlan` once the cameras repeat; on the CPU a ``PoolPlan``).

Plan caching: building the pooling plan (sorting voxel indices) is the camera-only part. The plan of the
last call is reused when the camera tensors (intrinsics, sensor2ego, img_aug, bev_aug, depth_scale) hold the same
values as then, or unconditionally when ``fixed_cameras=True`` is passed (the caller promises they did not change;
no comparison, no device sync). A caller that holds the cameras on the host passes their ``camera_digest``
(:func:`~dgbev_warp.pipeline.camera_digest.camera_digest`, which also checks their values there): the cache then
compares digests and the frustum's value check is skipped, so planning new cameras reads nothing back from the
device (on CUDA: no sync before the image backbone is queued).
"""
from __future__ import annotations

import os

import torch
from torch import nn

from dgbev_warp.constants import OPS_BACKENDS as BACKENDS
from dgbev_warp.grid import BEVGrid

__all__ = ["ViewTransform", "depth_bin_values"]



def _ops():
    """The geometry ops (imported at call time; tests may substitute stand-ins before the real ops exist)."""
    from dgbev_warp.ops.bev_pool import bev_pool
    from dgbev_warp.ops.frustum import frustum_points
    from dgbev_warp.ops.frustum_plan import build_frustum_plan
    from dgbev_warp.ops.pool_plan import build_pool_plan

    def build(geometry, grid, kind: str):
        return (build_frustum_plan if kind == "frustum" else build_pool_plan)(geometry, grid)

    return frustum_points, build, bev_pool


PLAN_KINDS = ("auto", "sorted", "frustum")


def plan_kind(backend: str, device: torch.device, reused: bool = False) -> str:
    """Which plan the view transform builds on ``device``: ``"frustum"``
    (:class:`~dgbev_warp.ops.frustum_plan.FrustumPlan`) or ``"sorted"`` (:class:`~dgbev_warp.ops.pool_plan.PoolPlan`);
    ``reused``: for cameras whose plan is being used a second time (the cache hit).

    On the Warp backend ``DGBEV_WARP_POOL_PLAN`` decides: ``auto`` (the default) builds, on CUDA, a frustum plan for
    new cameras — a training step's augmented cameras, whose plan serves one forward and backward: it is built
    without a host read in a fraction of a sorted plan's time, which outweighs its slower kernels
    (``docs/benchmarks.md``, "BEV pooling") — and a sorted plan once the cameras repeat (evaluation of a fixed rig,
    ``fixed_cameras=True``): its kernels are about twice as fast and its build is paid once. On the CPU ``auto``
    builds sorted plans (a frustum plan's gain there is within the noise of the CPU training measurement, and the
    CPU-scale tables were trained with sorted plans). ``frustum`` / ``sorted`` force one kind on every device. The
    torch backend always builds a sorted plan (its reference pooling)."""
    if backend != "warp":
        return "sorted"
    forced = os.environ.get("DGBEV_WARP_POOL_PLAN", "auto")
    if forced not in PLAN_KINDS:
        raise ValueError(f"DGBEV_WARP_POOL_PLAN must be one of {PLAN_KINDS}, got {forced!r}")
    if forced == "auto":
        return "sorted" if reused or torch.device(device).type != "cuda" else "frustum"
    return forced


def depth_bin_values(depth_bins: tuple[float, float, float]) -> torch.Tensor:
    """``[D]`` float32 bin values ``arange(min, max, step)`` of a ``(min, max, step)`` triple."""
    lo, hi, step = (float(v) for v in depth_bins)
    if not (hi > lo and step > 0):
        raise ValueError(f"depth_bins must be (min, max, step) with max > min and step > 0, got {depth_bins}")
    return torch.arange(lo, hi - 1e-6 * step, step, dtype=torch.float32)


class ViewTransform(nn.Module):
    def __init__(self, grid: BEVGrid, depth_bins: tuple[float, float, float], stride: int = 16, backend: str = "warp"):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.grid = grid
        self.stride = int(stride)
        self.backend = backend
        self.register_buffer("depth_values", depth_bin_values(depth_bins), persistent=False)  # [D]
        self._cache_key = None  # (feat_size, device, backend)
        self._cache_cams = None  # tuple of detached clones of the camera tensors
        self._cache_plan = None
        self._cache_kind = None  # plan_kind of the cached plan
        self._cache_digest = None  # the cached cameras' host digest (camera_digest), None: compared on the device
        self.plan_builds = 0  # number of plans built for new cameras (observable cache behaviour)
        self.plan_upgrades = 0  # cached frustum plans replaced by a sorted plan when their cameras came back

    @property
    def num_bins(self) -> int:
        return int(self.depth_values.numel())

    def clear_cache(self) -> None:
        self._cache_key = self._cache_cams = self._cache_plan = self._cache_kind = self._cache_digest = None

    def geometry(self, intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale=None,
                 check_values: bool = True) -> torch.Tensor:
        """Frustum points ``[B, N, D, fH, fW, 3]`` in the augmented ego frame."""
        frustum_points, _, _ = _ops()
        # autocast off: matmuls inside the op would otherwise hand bf16 rays to the float32 kernel
        with torch.no_grad(), torch.autocast(device_type=intrinsics.device.type, enabled=False):
            return frustum_points(intrinsics.float().contiguous(), sensor2ego.float().contiguous(), img_aug.float().contiguous(),
                                  bev_aug.float().contiguous(), feat_size=tuple(feat_size), stride=self.stride,
                                  depth_bins=self.depth_values, depth_scale=None if depth_scale is None else depth_scale.float().contiguous(),
                                  backend=self.backend, check_values=check_values)

    def plan(self, intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale=None, fixed_cameras: bool = False,
             camera_digest: bytes | None = None):
        """The pooling plan for these cameras, from the cache when valid (see module docstring); ``camera_digest``:
        the cameras' host digest, or None (compare and check on the device)."""
        if camera_digest is not None and not isinstance(camera_digest, bytes):
            raise TypeError("camera_digest must be bytes (pipeline.camera_digest of these cameras) or None, got "
                            f"{type(camera_digest).__name__}")
        _, build_plan, _ = _ops()
        key = (tuple(feat_size), intrinsics.device, self.backend, tuple(intrinsics.shape[:2]))
        cams = tuple(t.detach() for t in (intrinsics, sensor2ego, img_aug, bev_aug)) + (
            None if depth_scale is None else depth_scale.detach(),)
        if self._cache_plan is not None and self._cache_key == key:
            if fixed_cameras:
                same = True
            elif camera_digest is not None:  # (a digest also vouches for the values: no device read at all)
                same = camera_digest == self._cache_digest
            else:
                same = self._same_cameras(cams)
            if same:
                kind = plan_kind(self.backend, intrinsics.device, reused=True)
                if self._cache_kind != kind:
                    # the cameras repeat: the cached plan's cameras get the plan for reuse (with fixed_cameras those
                    # are the cached ones, whatever was passed)
                    K0, E0, A0, aug0, scale0 = self._cache_cams
                    self._cache_plan = self._build(build_plan, kind, K0, E0, A0, aug0, feat_size, scale0,
                                                   check_values=self._cache_digest is None)
                    self._cache_kind = kind
                    self.plan_upgrades += 1
                return self._cache_plan
        kind = plan_kind(self.backend, intrinsics.device)
        plan = self._build(build_plan, kind, intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale,
                           check_values=camera_digest is None)
        self.plan_builds += 1
        self._cache_key, self._cache_plan, self._cache_kind = key, plan, kind
        self._cache_digest = camera_digest
        self._cache_cams = tuple(None if t is None else t.clone() for t in cams)
        return plan

    def _build(self, build_plan, kind: str, intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale,
               check_values: bool = True):
        """A new plan of ``kind`` (:func:`plan_kind`) for these cameras."""
        geom = self.geometry(intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale, check_values)
        backward = torch.is_grad_enabled()  # (a training forward: the pooling's backward arrays too)
        with torch.no_grad():
            plan = build_plan(geom, self.grid, kind)
            prepare = getattr(plan, "prepare", None)  # a PoolPlan: the arrays its first pooling call would build
            if prepare is not None and self.backend == "warp":  # with host reads, built here, before the caller
                prepare(backward=backward)  # queues its image backbone, so that those reads do not wait for it
        return plan

    def _same_cameras(self, cams) -> bool:
        differ = []
        for old, new in zip(self._cache_cams, cams):
            if (old is None) != (new is None):
                return False
            if old is not None:
                if old.shape != new.shape or old.dtype != new.dtype or old.device != new.device:
                    return False
                differ.append((old != new).any())
        return not differ or not bool(torch.stack(differ).any())  # one host read for all the cameras

    def forward(self, depth: torch.Tensor, context: torch.Tensor, intrinsics, sensor2ego, img_aug, bev_aug,
                depth_scale=None, fixed_cameras: bool = False, plan=None,
                camera_digest: bytes | None = None) -> torch.Tensor:
        """``depth [B, N, D, fH, fW]`` (softmaxed), ``context [B, N, fH, fW, C]`` → BEV ``[B, C, Y, X]`` (float32).

        ``plan``: the pooling plan of these cameras from :meth:`plan` (called earlier by the detector, before its
        image backbone is queued, so that the plan's host reads do not wait for the backbone on the GPU); None =
        get it here."""
        if depth.dim() != 5 or depth.shape[2] != self.num_bins:
            raise ValueError(f"depth must be [B, N, {self.num_bins}, fH, fW], got {tuple(depth.shape)}")
        if context.dim() != 5 or context.shape[:2] != depth.shape[:2] or context.shape[2:4] != depth.shape[3:5]:
            raise ValueError(f"context must be [B, N, fH, fW, C] matching depth {tuple(depth.shape)}, got {tuple(context.shape)}")
        _, _, bev_pool = _ops()
        feat_size = tuple(depth.shape[3:5])
        if plan is None:
            plan = self.plan(intrinsics, sensor2ego, img_aug, bev_aug, feat_size, depth_scale, fixed_cameras,
                             camera_digest)
        elif tuple(plan.input_shape) != tuple(depth.shape):
            raise ValueError(f"plan was built for depth {tuple(plan.input_shape)}, got depth {tuple(depth.shape)}")
        with torch.autocast(device_type=depth.device.type, enabled=False):
            return bev_pool(depth.float().contiguous(), context.float().contiguous(), plan, backend=self.backend)  # [B, C, Y, X]
