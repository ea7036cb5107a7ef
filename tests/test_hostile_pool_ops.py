"""Hostile inputs to the public torch-facing ops of ``dgbev_warp.ops`` on the CPU: empty and zero-size dimensions,
odd dtypes, strided / expanded / offset / meta tensors, non-tensors, wrong keyword types, int32 overflow, degenerate
grids, NaN / inf, plans reused across dtypes and channel counts, degenerate homographies, random BEVDet arrays.

The standard: bad input gets a ``TypeError`` / ``ValueError`` (or the op's own error class) naming the argument;
valid-but-unusual input gets the pure-torch reference's answer. The tests of the ``bugs`` section below assert the
behaviour that the ops should have and do not have yet (each names the file and line that lacks the check).
Cases already covered elsewhere (``test_pool_plan_safety.py``, ``test_bev_pool*.py``, ``test_frustum*.py``,
``test_warp_perspective.py``) are not repeated here.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_frustum import bins, random_cameras

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops import (BevPoolV2IndexError, PoolPlan, bev_pool, bev_pool_v2, build_frustum_plan, build_pool_plan,
                            check_bev_pool_v2, frustum_points, plan_from_bevdet, warp_perspective)
from dgbev_warp.reference.bev_pool import bev_pool_reference, bev_pool_v2_reference
from dgbev_warp.reference.frustum import frustum_points_reference
from dgbev_warp.reference.warp_perspective import warp_perspective_reference

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))  # nz=1, ny=12, nx=8
GRID_Z = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz=4, ny=6, nx=8
SHAPE = (2, 2, 3, 2, 3)  # (B, N, D, fH, fW)


def inputs(shape=SHAPE, C=4, dtype=torch.float64, grid=GRID, seed=0):
    """depth [B, N, D, fH, fW], feat [B, N, fH, fW, C] of ``dtype``; float64 geometry, ~half the points inside."""
    g = torch.Generator().manual_seed(seed)
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, dtype=torch.float64, generator=g).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, dtype=torch.float64, generator=g).to(dtype)
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], dtype=torch.float64)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], dtype=torch.float64)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, dtype=torch.float64, generator=g) * 1.6 - 0.3)
    return depth, feat, geom


def tol(dtype):
    return {torch.float16: 2e-2, torch.bfloat16: 1e-1, torch.float32: 1e-4}.get(dtype, 1e-10)


def pool_and_grads(depth, feat, plan=None, geom=None, grid=GRID, backend="warp"):
    """(out, grad_depth, grad_feat) through ``plan`` (``bev_pool``) or, with ``geom``, the geometry reference."""
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = bev_pool(d, f, plan, backend=backend) if geom is None else bev_pool_reference(d, f, geom, grid)
    up = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view(out.shape)
    gd, gf = torch.autograd.grad(out, (d, f), up, allow_unused=True)
    return out, torch.zeros_like(depth) if gd is None else gd, torch.zeros_like(feat) if gf is None else gf


def assert_pools_like_reference(depth, feat, geom, plan, grid=GRID):
    got, want = pool_and_grads(depth, feat, plan), pool_and_grads(depth, feat, geom=geom, grid=grid)
    for g, w, what in zip(got, want, ("output", "grad depth", "grad feat")):
        assert g.shape == w.shape, what
        torch.testing.assert_close(g, w, rtol=tol(depth.dtype), atol=tol(depth.dtype), equal_nan=True, msg=what)


def offset_view(t: torch.Tensor) -> torch.Tensor:
    """``t``'s values in a contiguous view that starts one element into its storage (``x[1:]`` of a flat buffer)."""
    big = torch.cat([t.new_zeros(1), t.reshape(-1)])
    return big[1:].view(t.shape)


def bevdet_arrays(C=4, grid=GRID, dtype=torch.float64):
    depth, feat, geom = inputs(C=C, dtype=dtype, grid=grid)
    plan = build_pool_plan(geom, grid)
    shape5 = (SHAPE[0], grid.nz, grid.ny, grid.nx, C)
    return depth, feat, geom, [plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, shape5, plan.interval_starts,
                               plan.interval_lengths]


def cameras(B=2, N=3, dtype=torch.float32):
    K, E, A, bev, scale = random_cameras(B, N, dtype, "cpu", seed=9)
    return dict(intrinsics=K, sensor2ego=E, img_aug=A, bev_aug=bev, feat_size=(2, 3), stride=8,
                depth_bins=bins(4, dtype), depth_scale=scale)


def images_and_homographies(B=2, C=3, H=8, W=9, dtype=torch.float32):
    g = torch.Generator().manual_seed(3)
    images = torch.rand(B, C, H, W, generator=g).to(dtype)
    hom = torch.eye(3).repeat(B, 1, 1) + torch.tensor([[0.0, 0.1, 0.5], [0.05, 0.0, -0.3], [1e-3, 0.0, 0.0]])
    return images, hom


# ================================================================================= handled correctly (must stay so)
@pytest.mark.parametrize("axis", range(5), ids=["B0", "N0", "D0", "fH0", "fW0"])
def test_zero_size_dimensions_pool_like_the_reference(axis):
    shape = list(SHAPE)
    shape[axis] = 0
    depth, feat, geom = inputs(tuple(shape))
    assert_pools_like_reference(depth, feat, geom, build_pool_plan(geom, GRID))
    with pytest.raises(ValueError, match="geometry must have no empty dimension"):  # the frustum plan refuses them
        build_frustum_plan(geom, GRID)


@pytest.mark.parametrize("layout", ["transposed", "expanded", "offset", "float16", "requires_grad", "non_finite"])
@pytest.mark.parametrize("kind", ["pool", "frustum"])
def test_unusual_geometry_pools_like_the_reference(layout, kind):
    depth, feat, geom = inputs()
    if layout == "transposed":
        g = geom.transpose(3, 4).contiguous().transpose(3, 4)
    elif layout == "expanded":  # stride 0: both cameras of a sample share one frustum
        g = geom[:, :1].expand(-1, 2, -1, -1, -1, -1)
    elif layout == "offset":
        g = offset_view(geom)
    elif layout == "float16":
        g = geom.half()
    elif layout == "requires_grad":
        g = geom.clone().requires_grad_(True)
    else:  # inf, -inf, NaN and huge values: all outside the grid
        g = geom.clone()
        g[0, 0, 0, 0, 0, 0] = float("inf")
        g[0, 1, 1, 1, 1, 1] = float("-inf")
        g[1, 0, 2, 0, 0, 2] = float("nan")
        g[1, 1, 0, 1, 2] = torch.tensor([1e38, -1e38, 0.0])
    if kind == "frustum":
        if g.dtype == torch.float16:
            with pytest.raises(TypeError, match="geometry must be float32 or float64"):
                build_frustum_plan(g, GRID)
            return
        depth, feat, g = depth.float(), feat.float(), g.float()
        plan = build_frustum_plan(g, GRID)
    else:
        plan = build_pool_plan(g, GRID)
    assert_pools_like_reference(depth, feat, g.detach().to(torch.float64 if kind == "pool" else torch.float32), plan)


@pytest.mark.parametrize("kind", ["pool", "frustum"])
def test_a_plan_reused_across_dtypes_and_channel_counts_pools_right(kind):
    _, _, geom = inputs()
    plan = build_pool_plan(geom, GRID) if kind == "pool" else build_frustum_plan(geom, GRID)
    for dtype, C in ((torch.float64, 4), (torch.float32, 4), (torch.float32, 8), (torch.float16, 4),
                     (torch.bfloat16, 3), (torch.float32, 5), (torch.float64, 4)):
        depth, feat, _ = inputs(C=C, dtype=dtype, seed=C)
        assert_pools_like_reference(depth, feat, geom, plan)
    depth, feat, _ = inputs((2, 2, 3, 3, 2))  # another (fH, fW) with the same point count
    with pytest.raises(ValueError, match=r"depth must have the plan's shape .*fH is 3, not 2"):
        bev_pool(depth, feat, plan)


def test_offset_inputs_and_nan_data_pool_like_the_reference():
    depth, feat, geom = inputs(dtype=torch.float32)
    plan = build_pool_plan(geom, GRID)
    assert_pools_like_reference(offset_view(depth), offset_view(feat), geom, plan)
    # NaN data (not geometry) at a point inside the grid is pooled like any value (one outside is not pooled at all:
    # there the reference's autograd gives 0 * NaN = NaN feature gradients, the op 0)
    inside = int(plan.ranks_depth[0])
    depth.view(-1)[inside] = float("nan")
    assert_pools_like_reference(depth, feat, geom, plan)


def test_odd_dtypes_are_refused_naming_the_argument():
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32)
    K = cameras()
    images, hom = images_and_homographies()
    cases = [
        (lambda: build_pool_plan(geom.to(torch.complex64), GRID), "geometry must be a floating-point tensor"),
        (lambda: build_pool_plan(geom > 0, GRID), "geometry must be a floating-point tensor"),
        (lambda: build_pool_plan(geom.int(), GRID), "geometry must be a floating-point tensor"),
        (lambda: bev_pool(depth.to(torch.complex128), feat, plan), "depth must be float16, bfloat16"),
        (lambda: bev_pool(depth > 0.5, feat, plan), "depth must be float16, bfloat16"),
        (lambda: bev_pool_v2(d.to(torch.complex64), f, *arrays), "depth must be float16, bfloat16"),
        (lambda: bev_pool_v2(d, f, arrays[0], arrays[1], arrays[2] > 0, *arrays[3:]),
         "ranks_bev must be int32 or int64"),
        (lambda: plan_from_bevdet(SHAPE, arrays[0], arrays[1], arrays[2].float(), *arrays[3:]),
         "ranks_bev must be int32 or int64"),
        (lambda: frustum_points(**{**K, "intrinsics": K["intrinsics"].to(torch.complex64)}),
         "intrinsics must have dtype"),
        (lambda: frustum_points(**{**K, "depth_bins": K["depth_bins"].int()}), "depth_bins must have dtype"),
        (lambda: warp_perspective(images > 0.5, hom, (6, 7)), "images must have dtype"),
        (lambda: warp_perspective(images.to(torch.complex64), hom, (6, 7)), "images must have dtype"),
        (lambda: warp_perspective(images.to(torch.int8), hom, (6, 7)), "images must have dtype"),
        (lambda: warp_perspective(images, hom.long(), (6, 7)), "homographies must have dtype"),
    ]
    for call, message in cases:
        with pytest.raises(TypeError, match=message):
            call()


def test_meta_tensors_and_non_tensors_are_refused_naming_the_argument():
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32)
    K = cameras()
    images, hom = images_and_homographies()
    meta = [
        (lambda: build_pool_plan(geom.to("meta"), GRID), "geometry must be on a cpu or cuda device"),
        (lambda: build_frustum_plan(geom.to("meta"), GRID), "geometry must be on a cpu or cuda device"),
        (lambda: bev_pool(depth.to("meta"), feat.to("meta"), plan), "depth must be on a cpu or cuda device"),
        (lambda: bev_pool_v2(d.to("meta"), f.to("meta"), *arrays), "depth must be on a cpu or cuda device"),
        (lambda: bev_pool_v2(d, f, arrays[0], arrays[1], arrays[2].to("meta"), *arrays[3:]),
         "ranks_bev must be on cpu"),
        (lambda: bev_pool(depth, feat, PoolPlan(plan.ranks.to("meta"), plan.intervals.to("meta"), plan.input_shape,
                                                plan.bev_shape)), "plan.ranks must be on a cpu or cuda device"),
        (lambda: warp_perspective(images, hom.to("meta"), (6, 7)), "homographies must be a cpu or cuda tensor"),
    ]
    for call, message in meta:
        with pytest.raises(ValueError, match=message):
            call()
    not_tensors = [
        (lambda: build_pool_plan(geom.numpy(), GRID), "geometry must be a torch.Tensor"),
        (lambda: build_frustum_plan([[0.0]], GRID), "geometry must be a torch.Tensor"),
        (lambda: bev_pool(depth, feat.numpy(), plan), "feat must be a torch.Tensor"),
        (lambda: bev_pool(depth, feat, None), "plan must be a PoolPlan"),
        (lambda: bev_pool_v2(d, f, arrays[0].numpy(), *arrays[1:]), "ranks_depth must be a torch.Tensor"),
        (lambda: bev_pool_v2(d, f, arrays[0].tolist(), *arrays[1:]), "ranks_depth must be a torch.Tensor"),
        (lambda: plan_from_bevdet(SHAPE, arrays[0].numpy(), *arrays[1:]), "ranks_depth must be a torch.Tensor"),
        (lambda: frustum_points(**{**K, "depth_scale": 2.0}), "depth_scale must be a torch.Tensor"),
        (lambda: warp_perspective(images.numpy(), hom, (6, 7)), "images must be a torch.Tensor"),
        (lambda: warp_perspective(images, hom.numpy(), (6, 7)), "homographies must be a torch.Tensor"),
    ]
    for call, message in not_tensors:
        with pytest.raises(TypeError, match=message):
            call()


def test_expanded_inputs_that_must_be_contiguous_are_refused_naming_the_argument():
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    K = cameras()
    images, hom = images_and_homographies()
    with pytest.raises(ValueError, match=r"depth must be contiguous"):
        bev_pool(depth[:, :1].expand(-1, 2, -1, -1, -1), feat, plan)
    with pytest.raises(ValueError, match=r"intrinsics must be contiguous .*strides \(0, 0, 3, 1\)"):
        frustum_points(**{**K, "intrinsics": K["intrinsics"][:1, :1].expand(2, 3, 3, 3)})
    with pytest.raises(ValueError, match=r"images must be contiguous"):
        warp_perspective(images[:, :1].expand(-1, 3, -1, -1), hom, (6, 7))


def test_wrong_keyword_types_are_refused_naming_the_argument():
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32)
    K = cameras()
    images, hom = images_and_homographies()
    value_errors = [
        (lambda: bev_pool(depth, feat, plan, backend=None), "backend must be 'warp' or 'torch'"),
        (lambda: bev_pool(depth, feat, plan, backend=["warp"]), "backend must be 'warp' or 'torch'"),
        (lambda: bev_pool_v2(d, f, *arrays, check=True), "check must be one of"),
        (lambda: bev_pool_v2(d, f, *arrays, check="SYNC"), "check must be one of"),
        (lambda: build_pool_plan(geom, GRID, max_chunk="64"), "max_chunk must be an int"),
        (lambda: build_pool_plan(geom, GRID, max_chunk=True), "max_chunk must be an int"),
        (lambda: build_pool_plan(geom, GRID, max_chunk=-1), "max_chunk must be an int"),
        (lambda: frustum_points(**K, backend=None), "backend must be one of"),
        (lambda: warp_perspective(images, hom, (6, 7), padding=None), "padding must be one of"),
    ]
    for call, message in value_errors:
        with pytest.raises(ValueError, match=message):
            call()
    type_errors = [
        (lambda: frustum_points(**{**K, "stride": True}), "stride must be a positive int"),
        (lambda: frustum_points(**{**K, "feat_size": (True, 3)}), "feat_size must be a"),
        (lambda: frustum_points(**{**K, "feat_size": np.array([2, 3])}), "feat_size must be a"),
        (lambda: warp_perspective(images, hom, (True, 7)), "out_size must be a"),
        (lambda: warp_perspective(images, hom, (np.int64(6), 7)), "out_size must be a"),
        (lambda: warp_perspective(images, hom, (6, 7), out_dtype=None), "out_dtype must be one of"),
        (lambda: warp_perspective(images, hom, (6, 7), out_dtype=torch.bool), "out_dtype must be one of"),
    ]
    for call, message in type_errors:
        with pytest.raises(TypeError, match=message):
            call()


def test_int32_overflow_is_refused_before_any_allocation():
    # expanded (stride-0) tensors: billions of elements without the memory
    with pytest.raises(ValueError, match=r"geometry \(65536, 65536, 1, 1, 1, 3\) .* must fit int32"):
        build_pool_plan(torch.zeros(1, 1, 1, 1, 1, 3).expand(2**16, 2**16, 1, 1, 1, 3), GRID)
    with pytest.raises(ValueError, match=r"geometry \(32768, 32768, 1, 1, 1, 3\) .* must fit int32"):
        build_frustum_plan(torch.zeros(1, 1, 1, 1, 1, 3).expand(2**15, 2**15, 1, 1, 1, 3), GRID)
    fine = BEVGrid((-4.0, 4.0, 1e-4), (-4.0, 4.0, 1e-4), (-2.0, 2.0, 4.0))  # 80000 x 80000 cells
    _, _, geom = inputs()
    for build in (build_pool_plan, build_frustum_plan):
        with pytest.raises(ValueError, match=r"grid \(1, 80000, 80000\) too large"):
            build(geom, fine)
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32)
    with pytest.raises(ValueError, match=r"depth has 2147483648 elements"):
        bev_pool_v2(torch.zeros(1).expand(2**31), f, *arrays)
    with pytest.raises(ValueError, match=r"bev_feat_shape \(2, 4, 16384, 16384, 4\) has more than 2\*\*31-1"):
        bev_pool_v2(d, f, *arrays[:3], (2, 4, 2**14, 2**14, 4), *arrays[4:])
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    with pytest.raises(ValueError, match=r"plan.bev_shape \(2, 1, 65536, 65536\): point and cell counts must fit"):
        bev_pool(depth, feat, dataclasses.replace(plan, bev_shape=(2, 1, 2**16, 2**16)))


@pytest.mark.parametrize("bound", [(-4.0, 4.0, 0.0), (-4.0, 4.0, -1.0), (4.0, -4.0, 1.0), (1.0, 1.0, 0.5)],
                         ids=["step0", "step-neg", "reversed", "empty"])
def test_grid_with_degenerate_cells_is_refused(bound):
    with pytest.raises(ValueError, match=r"BEVGrid\.ybound must be \(min, max, step\) with max > min and step > 0"):
        BEVGrid(ybound=bound)


def test_hand_built_plan_fields_are_refused_naming_the_field():
    depth, feat, geom = inputs()
    plan = build_pool_plan(geom, GRID)
    cases = [
        (ValueError, "plan.input_shape must be a tuple of 5 positive ints", dict(input_shape=(2, 2, 0, 2, 3))),
        (TypeError, "plan.input_shape must be a tuple of 5 positive ints",
         dict(input_shape=tuple(np.int64(v) for v in SHAPE))),
        (ValueError, "plan.max_chunk must be an int >= 0", dict(max_chunk=-3)),
        (ValueError, "plan.max_chunk must be an int >= 0", dict(max_chunk=2.0)),
        (TypeError, "plan.intervals must be int32", dict(intervals=plan.intervals.long())),
        (ValueError, r"plan.intervals must be \[2, 0\] for a plan without points",
         dict(ranks=plan.ranks[:, :0].contiguous(), intervals=plan.intervals[:, :1].contiguous())),
    ]
    for exc, message, fields in cases:
        with pytest.raises(exc, match=message):
            bev_pool(depth, feat, dataclasses.replace(plan, **fields))
    # a field swapped after a first call (frozen dataclass bypassed): seen, validated, refused
    bev_pool(depth, feat, plan)
    object.__setattr__(plan, "intervals", plan.intervals.tolist())
    with pytest.raises(TypeError, match=r"plan.intervals must be a torch.Tensor \[2, M\]"):
        bev_pool(depth, feat, plan)
    # a max_chunk beyond every cell's run count, and ranks that start off their storage: pooled right
    plan = build_pool_plan(geom, GRID)
    assert_pools_like_reference(depth, feat, geom, dataclasses.replace(plan, max_chunk=2**40))
    assert_pools_like_reference(depth, feat, geom, PoolPlan(offset_view(plan.ranks), plan.intervals.clone(),
                                                            plan.input_shape, plan.bev_shape))


def test_plan_from_bevdet_takes_strided_int64_and_refuses_bad_values_on_first_use():
    depth, feat, geom, arrays = bevdet_arrays()
    strided = [t.long().repeat_interleave(2)[::2] if isinstance(t, torch.Tensor) else t for t in arrays]
    assert not strided[0].is_contiguous()
    assert_pools_like_reference(depth, feat, geom, plan_from_bevdet(SHAPE, *strided))
    e = torch.zeros(0, dtype=torch.int32)
    outside = geom.new_full(geom.shape, 1e9)  # no point in the grid: what the empty arrays pool
    assert_pools_like_reference(depth, feat, outside, plan_from_bevdet(SHAPE, e, e, e, arrays[3], e, e))
    neg = arrays[0].clone()
    neg[0] = -1
    with pytest.raises(ValueError, match=r"plan.ranks_depth must lie in \[0, 72\).*got values in \[-1,"):
        bev_pool(depth, feat, plan_from_bevdet(SHAPE, neg, *arrays[1:]))
    with pytest.raises(ValueError, match=r"plan.bev_shape must be a tuple of 4 positive ints"):
        bev_pool(depth, feat, plan_from_bevdet(SHAPE, *arrays[:3], (2, 0, 12, 8, 4), *arrays[4:]))
    with pytest.raises(ValueError, match=r"plan.input_shape must be a tuple of 5 positive ints"):
        bev_pool(depth, feat, plan_from_bevdet((2, 2, 3, 6), *arrays))
    with pytest.raises(ValueError, match="ranks_depth must be on cpu"):
        plan_from_bevdet(SHAPE, arrays[0].to("meta"), *arrays[1:])


def test_bev_pool_v2_bev_feat_shape_is_refused_naming_it():
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32, grid=GRID_Z)
    for shape, exc in (((2, -4, 6, 8, 4), ValueError), ((2, 4, 6, 8, 0), ValueError), ((2, 4, 6, 8, 4, 1), ValueError),
                       ("24684", TypeError), (torch.tensor([2.0, 4, 6, 8, 4]), TypeError)):
        with pytest.raises(exc, match="bev_feat_shape must be"):
            bev_pool_v2(d, f, *arrays[:3], shape, *arrays[4:])
    want = bev_pool_v2(d, f, *arrays)
    assert torch.equal(bev_pool_v2(d, f, *arrays[:3], np.array(arrays[3]), *arrays[4:]), want)
    assert torch.equal(bev_pool_v2(d, f, *arrays[:3], torch.tensor(arrays[3]), *arrays[4:]), want)


def test_bev_pool_v2_intervals_beyond_int32_are_flagged_not_wrapped():
    d, f, _, arrays = bevdet_arrays(dtype=torch.float32, grid=GRID_Z)
    starts, lengths = arrays[4], arrays[5]
    bad_len = lengths.clone()
    bad_len[0] = 2**31 - 1  # start + length would wrap int32 in the kernel
    big_start = starts.long().clone()
    big_start[1] = 2**33
    neg_len = lengths.clone()
    neg_len[0] = -1
    far_rank = arrays[0].long().clone()
    far_rank[0] = -2**40
    for over, message in (({5: bad_len}, "interval_starts/interval_lengths: an interval must lie in"),
                          ({4: big_start}, "interval_starts/interval_lengths: an interval must lie in"),
                          ({5: neg_len}, "interval_lengths must all be >= 1"),
                          ({0: far_rank}, r"ranks_depth must lie in \[0, depth.numel\(\)\)")):
        args = [over.get(i, a) for i, a in enumerate(arrays)]
        with pytest.raises(BevPoolV2IndexError, match=message):
            bev_pool_v2(d, f, *args)
    e, one = torch.zeros(0, dtype=torch.int32), torch.ones(1, dtype=torch.int32)
    with pytest.raises(ValueError, match="interval_starts has 1 intervals for 0 points"):
        bev_pool_v2(d, f, e, e, e, arrays[3], one * 0, one)


def test_bev_pool_v2_strided_expanded_and_mixed_inputs_match_the_reference():
    d, f, _, arrays = bevdet_arrays(C=4, dtype=torch.float32, grid=GRID_Z)
    ref = lambda d, f, a=arrays: bev_pool_v2_reference(d.contiguous().float(), f.contiguous().float(), *a)  # noqa: E731
    de = d[:, :1].expand(-1, 2, -1, -1, -1)
    fe = f[..., :1].expand(-1, -1, -1, -1, 4)
    torch.testing.assert_close(bev_pool_v2(de, f, *arrays), ref(de, f), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(bev_pool_v2(d, fe, *arrays), ref(d, fe), rtol=1e-5, atol=1e-5)
    want = bev_pool_v2(d, f, *arrays)
    for conv in (lambda t: t.repeat_interleave(2)[::2], lambda t: t.long().repeat_interleave(2)[::2]):
        strided = [conv(t) if isinstance(t, torch.Tensor) else t for t in arrays]
        assert torch.equal(bev_pool_v2(d, f, *strided), want)
    # mixed float16 / float64 inputs: float32 result, gradients in each input's dtype
    d, f, _, arrays = bevdet_arrays(C=5, dtype=torch.float32, grid=GRID_Z)
    dd, ff = d.half().requires_grad_(True), f.double().requires_grad_(True)
    out = bev_pool_v2(dd, ff, *arrays)
    gd, gf = torch.autograd.grad(out.sum(), (dd, ff))
    assert (out.dtype, gd.dtype, gf.dtype) == (torch.float32, torch.float16, torch.float64)
    torch.testing.assert_close(out, ref(dd.detach(), ff.detach(), arrays), rtol=1e-5, atol=1e-5)


def _v2_contract_holds(rd, rf, rb, starts, lengths, n_depth, n_rows, n_cells) -> bool:
    """The contract of bev_pool_v2's arrays (see its docstring), checked in Python."""
    P, M = len(rb), len(starts)
    if M > P or (M == 0 and P > 0):
        return False
    if any(not (0 <= v < n_depth) for v in rd) or any(not (0 <= v < n_rows) for v in rf):
        return False
    if any(not (0 <= v < n_cells) for v in rb):
        return False
    end = 0
    prev_cell = None
    for s, n in zip(starts, lengths):
        if n < 1 or s != end:
            return False
        cells = set(rb[s:s + n])
        if len(cells) != 1 or (prev_cell is not None and rb[s] <= prev_cell):
            return False
        prev_cell, end = rb[s], s + n
    return end == P


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(1, 6), st.lists(st.integers(0, 11), max_size=10),
       st.lists(st.tuples(st.integers(0, 4), st.integers(0, 20), st.integers(-3, 14)), max_size=3), st.booleans())
def test_bev_pool_v2_random_arrays_are_refused_exactly_when_they_break_the_contract(C, cells, edits, int64):
    """Property: valid BEVDet arrays with up to three entries overwritten (values in and out of range) are pooled like
    the loop reference when they still keep the contract, and refused with BevPoolV2IndexError otherwise."""
    g = torch.Generator().manual_seed(len(cells) * 7 + C)
    depth = torch.rand(2, 3, dtype=torch.float64, generator=g)
    feat = torch.randn(5, C, dtype=torch.float64, generator=g)
    rb = sorted(cells)
    P = len(rb)
    rd = torch.randint(0, 6, (P,), generator=g).tolist()
    rf = torch.randint(0, 5, (P,), generator=g).tolist()
    starts, lengths = [], []
    for i, c in enumerate(rb):
        if i == 0 or c != rb[i - 1]:
            starts.append(i)
            lengths.append(0)
        lengths[-1] += 1
    arrays = [rd, rf, rb, starts, lengths]
    for which, at, value in edits:
        if arrays[which]:
            arrays[which][at % len(arrays[which])] = value
    dtype = torch.int64 if int64 else torch.int32
    tensors = [torch.tensor(a, dtype=dtype) for a in arrays]
    shape = (1, 1, 3, 4, C)
    valid = _v2_contract_holds(*arrays, n_depth=6, n_rows=5, n_cells=12)
    try:
        out = bev_pool_v2(depth, feat, *tensors[:3], shape, *tensors[3:])
    except BevPoolV2IndexError:
        assert not valid, f"valid arrays refused: {arrays}"
        return
    assert valid, f"arrays that break the contract were pooled: {arrays}"
    torch.testing.assert_close(out, bev_pool_v2_reference(depth, feat, *tensors[:3], shape, *tensors[3:]))


def test_frustum_points_empty_batch_views_and_gradients_match_the_reference():
    K = cameras()
    empty_b = {k: (v[:0] if k in ("intrinsics", "sensor2ego", "img_aug", "bev_aug", "depth_scale") else v)
               for k, v in K.items()}
    assert frustum_points(**empty_b).shape == (0, 3, 4, 2, 3, 3)
    empty_n = {k: (v[:, :0].contiguous() if k in ("intrinsics", "sensor2ego", "img_aug", "depth_scale") else v)
               for k, v in K.items()}
    assert frustum_points(**empty_n).shape == (2, 0, 4, 2, 3, 3)
    offset = {k: (offset_view(v) if isinstance(v, torch.Tensor) else v) for k, v in K.items()}
    offset["feat_size"] = [2, 3]  # a list is a pair too
    torch.testing.assert_close(frustum_points(**offset), frustum_points_reference(**K), rtol=1e-5, atol=5e-4)
    K = cameras(dtype=torch.float64)
    names = ("intrinsics", "sensor2ego", "img_aug", "bev_aug", "depth_bins", "depth_scale")
    for k in names:
        K[k] = K[k].clone().requires_grad_(True)
    out = frustum_points(**K)
    up = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view(out.shape)
    got = torch.autograd.grad(out, [K[k] for k in names], up)
    want = torch.autograd.grad(frustum_points_reference(**K), [K[k] for k in names], up)
    for g, w, k in zip(got, want, names):
        torch.testing.assert_close(g, w, rtol=1e-8, atol=1e-8, msg=k)


def test_warp_perspective_degenerate_but_valid_inputs_match_the_reference():
    images, hom = images_and_homographies()
    ref = lambda im, h, size=(6, 7), **kw: warp_perspective_reference(im, h, size, **kw)  # noqa: E731
    assert warp_perspective(images[:0], hom[:0], (6, 7)).shape == (0, 3, 6, 7)
    assert warp_perspective(images[:, :0], hom, (6, 7)).shape == (2, 0, 6, 7)
    for padding in ("zeros", "border"):
        torch.testing.assert_close(warp_perspective(images[..., :1, :1].contiguous(), hom, (6, 7), padding=padding),
                                   ref(images[..., :1, :1], hom, padding=padding), rtol=1e-5, atol=1e-5)
        # destination column x = 3 maps to infinity (w = 0): sampled as off-image, like the reference
        to_infinity = torch.linalg.inv(torch.tensor([[1.0, 0, 0], [0, 1, 0], [-1 / 3.0, 0, 1]]))[None].repeat(2, 1, 1)
        torch.testing.assert_close(warp_perspective(images, to_infinity, (6, 7), padding=padding),
                                   ref(images, to_infinity, padding=padding), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(warp_perspective(images, hom, (1, 1)), ref(images, hom, (1, 1)))
    torch.testing.assert_close(warp_perspective(offset_view(images), offset_view(hom), (6, 7)), ref(images, hom),
                               rtol=1e-5, atol=1e-5)
    eye = torch.eye(3).repeat(2, 1, 1)
    want = warp_perspective(images, eye, (6, 7))
    for scaled in (eye.double() * 1e200, eye.double() * 1e-300, eye * 3e38):
        torch.testing.assert_close(warp_perspective(images, scaled, (6, 7)), want, rtol=1e-6, atol=1e-6)


# ============================================================================================ bugs (fail until fixed)
@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("grid", [GRID, GRID_Z], ids=["nz1", "nz4"])
def test_bug_pool_plan_with_zero_channels_has_zero_size_gradients(backend, grid):
    """A PoolPlan pools C = 0 features forward (as a FrustumPlan does both ways), but the backward raises
    ``RuntimeError: cannot reshape tensor of 0 elements into shape [-1, 0]`` (bev_pool.py:419, ``_to_rows``'s
    ``.view(-1, C)``), and ``backend="torch"`` raises it in the forward (reference/bev_pool.py:65)."""
    depth, feat, geom = inputs(C=0, grid=grid)
    out, gd, gf = pool_and_grads(depth, feat, build_pool_plan(geom, grid), backend=backend)
    B, nz, ny, nx = SHAPE[0], grid.nz, grid.ny, grid.nx
    assert out.shape == (B, 0, ny, nx)
    assert gd.shape == depth.shape and not gd.any()
    assert gf.shape == feat.shape
    _, fd, ff = pool_and_grads(depth, feat, build_frustum_plan(geom, grid))  # what the frustum plan already gives
    assert torch.equal(gd, fd) and ff.shape == gf.shape


@pytest.mark.parametrize("depth_shape,bev_feat_shape,exc,name", [
    (SHAPE, (2, 1, 12, 8), ValueError, "bev_feat_shape"),  # ValueError: not enough values to unpack
    (SHAPE, (2, 1, 12, 8, 4, 1), ValueError, "bev_feat_shape"),  # ValueError: too many values to unpack
    (SHAPE, (2, 1, 12, 8.0, 4), TypeError, "bev_feat_shape"),  # 'float' object cannot be interpreted as an integer
    (SHAPE, None, TypeError, "bev_feat_shape"),  # 'NoneType' object is not iterable
    (SHAPE, (2, True, 12, 8, 4), TypeError, "bev_feat_shape"),  # accepted as Z = 1 (bev_pool_v2 refuses bools)
    ((2, 2, 3.0, 2, 3), (2, 1, 12, 8, 4), TypeError, "depth_shape"),  # 'float' object cannot be interpreted ...
    (None, (2, 1, 12, 8, 4), TypeError, "depth_shape"),  # 'NoneType' object is not iterable
], ids=["shape4", "shape6", "float", "none", "bool", "depth-float", "depth-none"])
def test_bug_plan_from_bevdet_refuses_bad_shapes_naming_them(depth_shape, bev_feat_shape, exc, name):
    """plan_from_bevdet unpacks ``bev_feat_shape`` and ``depth_shape`` with bare ``operator.index`` (bev_pool.py:555
    and :566): Python's unpacking / iteration errors come out, naming neither argument, and a bool is taken as 1."""
    _, _, _, arrays = bevdet_arrays()
    with pytest.raises(exc, match=name):
        plan_from_bevdet(depth_shape, *arrays[:3], bev_feat_shape, *arrays[4:])


@pytest.mark.parametrize("which", [1, 2, 5], ids=["ranks_feat", "ranks_bev", "interval_lengths"])
def test_bug_plan_from_bevdet_refuses_arrays_of_different_lengths_naming_them(which):
    """Arrays of different lengths reach ``torch.stack`` (bev_pool.py:562) unchecked: ``RuntimeError: stack expects
    each tensor to be equal size`` instead of a ValueError naming the arrays (as bev_pool_v2 gives)."""
    _, _, _, arrays = bevdet_arrays()
    arrays[which] = arrays[which][:-1]
    name = "interval_lengths" if which == 5 else "ranks_"
    with pytest.raises(ValueError, match=name):
        plan_from_bevdet(SHAPE, *arrays)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("scale", [
    torch.tensor([1e308, 1e308, 1e308], dtype=torch.float64),  # finite entries whose sum overflows in the kernel
    torch.tensor([1e308, 9e307, 8e307], dtype=torch.float64),
    torch.tensor([1e-310, 1e-310, 1e-310], dtype=torch.float64),  # subnormal scale: 1 / max|H| overflows there
], ids=["1e308", "1e308-rows", "1e-310"])
def test_bug_extreme_homography_scales_warp_like_the_unscaled_matrix(backend, scale):
    """A homography is defined up to scale (the docstring: ``H`` and ``s·H`` warp alike), but the kernel
    ``invert_homographies`` flags these as bad (kernels/homography_warp.py:182 sums the raw entries, :186 takes
    ``1 / scale``) while ``scaled_inverse_3x3`` finds nothing wrong, so ``_inverse`` indexes an empty ``nonzero``:
    ``IndexError: index 0 is out of bounds`` (ops/warp_perspective.py:203), for either backend."""
    images, _ = images_and_homographies(B=1, dtype=torch.float64)
    h = torch.diag(scale)[None].contiguous()
    want = warp_perspective(images, torch.diag(scale / scale.max())[None], (6, 7),
                            out_dtype=torch.float64, backend=backend)
    torch.testing.assert_close(warp_perspective(images, h, (6, 7), out_dtype=torch.float64, backend=backend), want)


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_bug_a_large_translation_is_not_singular(padding):
    """A pure translation by (1e7, 1e7) px has det 1, but the singularity test ``|det| <= 1e-12 · |row 0| |row 1|
    |row 2|`` (kernels/homography_warp.py:204, mat3.scaled_inverse_3x3) is not translation-invariant: refused as
    'rows linearly dependent', although the docstring of ``_inverse`` says a large translation passes."""
    images, _ = images_and_homographies(B=1, dtype=torch.float64)
    far = torch.tensor([[1.0, 0, 1e7], [0, 1, 1e7], [0, 0, 1]], dtype=torch.float64)[None]
    out = warp_perspective(images, far, (6, 7), padding=padding, out_dtype=torch.float64)
    # every destination pixel samples ~1e7 px above-left of the image: zeros, or the top-left pixel replicated
    want = torch.zeros_like(out) if padding == "zeros" else images[..., :1, :1].expand_as(out)
    torch.testing.assert_close(out, want)


@pytest.mark.parametrize("device", ["cuda", torch.device("cuda"), 0], ids=["str", "device", "int"])
def test_bug_check_bev_pool_v2_of_a_device_without_calls_returns(device):
    """Nothing was pooled on CUDA (this build may have no CUDA at all): there is nothing to wait for. ``_cuda_key``
    (bev_pool_v2.py:138) calls ``torch.cuda.current_device()`` first: ``AssertionError: Torch not compiled with CUDA
    enabled`` (``0``: ``RuntimeError: Cannot access accelerator device``) on a CPU-only build."""
    assert check_bev_pool_v2(device) is None


@pytest.mark.parametrize("device", ["bogus", 1.5, torch.zeros(1)], ids=["bogus", "float", "tensor"])
def test_bug_check_bev_pool_v2_refuses_a_bad_device_naming_it(device):
    """``torch.device(device)`` (bev_pool_v2.py:130) unguarded: torch's RuntimeError / TypeError about ``device()``
    instead of the op's own message naming its ``device`` argument."""
    with pytest.raises((ValueError, TypeError), match="device must be"):
        check_bev_pool_v2(device)


def _horizon_img_aug(a):
    # img_aug⁻¹ has last row (-0.25, 0, 1): network pixel u = 4 (a feature-cell centre at stride 1) maps to infinity
    aug = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0.25, 0, 1]], dtype=a["intrinsics"].dtype)
    return aug.expand(1, 1, 3, 3).contiguous()


def _overflowing_translations(a):
    E, bev = a["sensor2ego"].clone(), a["bev_aug"].clone()
    E[..., :3, 3] = 3e38  # finite float32 inputs whose sum overflows
    bev[..., :3, 3] = 3e38
    return dict(sensor2ego=E, bev_aug=bev)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("case,name", [("horizon", "img_aug"), ("overflow", "finite")])
def test_bug_frustum_points_never_returns_non_finite_geometry_silently(backend, case, name):
    """frustum_points checks that its inputs and the inverses of intrinsics / img_aug are finite, but not the
    homogeneous divide ``p / p[..., 2:3]`` (ops/frustum.py:233) nor the result: an invertible img_aug whose inverse
    maps a feature-cell centre to the line at infinity, or finite inputs whose sum overflows, give inf / NaN
    geometry without an error (build_pool_plan then drops those points silently)."""
    a = cameras(B=1, N=1)
    a.update(feat_size=(2, 6), stride=1, depth_scale=a["depth_scale"])
    if case == "horizon":
        a["img_aug"] = _horizon_img_aug(a)
    else:
        a.update(_overflowing_translations(a))
    with pytest.raises(ValueError, match=name):
        frustum_points(**a, backend=backend)


@pytest.mark.parametrize("bound,exc", [((-4.0, 4.0), ValueError), (("-4", "4", "1"), TypeError)],
                         ids=["two-entries", "strings"])
def test_bug_bev_grid_malformed_bounds_name_the_field(bound, exc):
    """BEVGrid.__post_init__ (grid.py:25-26) unpacks and ``math.isfinite``s the bounds unguarded: 'not enough values
    to unpack (expected 3, got 2)' / 'must be real number, not str', naming neither the field nor the expectation."""
    with pytest.raises(exc, match=r"BEVGrid\.xbound"):
        BEVGrid(xbound=bound)
