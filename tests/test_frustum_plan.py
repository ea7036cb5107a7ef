"""The frustum plan (every frustum point kept, no host read): bev_pool through it against the geometry reference
(lift-splat straight from the points, no plan), gradients, dtypes, opcheck, compile, and what it refuses."""
import dataclasses

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, build_frustum_plan
from dgbev_warp.ops.frustum_plan import FrustumPlan
from dgbev_warp.reference.bev_pool import bev_pool_reference

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))  # nz=1, ny=12, nx=8
GRID_Z = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz=4
TOL = {torch.float16: 4e-3, torch.bfloat16: 3e-2, torch.float32: 1e-5, torch.float64: 1e-12}


def inputs(device, C, dtype, grid=GRID, shape=(2, 2, 6, 3, 4), seed=0):
    B, N, D, fH, fW = shape
    g = torch.Generator(device=device).manual_seed(seed)
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], device=device)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], device=device)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device, generator=g) * 1.6 - 0.3)
    geom[0, 0, 0, 0, 0] = float("nan")  # outside, whatever the comparison
    geom[-1, -1, 1, -1, -1] = torch.tensor([grid.xbound[1], 0.0, 0.0])  # exactly at the max: outside
    geom[-1, -1, 2, -1, -1] = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]])  # the min: inside
    depth = torch.rand(shape, device=device, generator=g).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=g).to(dtype)
    return depth, feat, geom


def err(a, b):
    return float((a.detach().double() - b.detach().double()).abs().max()) / max(1.0, float(b.detach().abs().max()))


@pytest.mark.parametrize("C,dtype", [(8, torch.float32), (5, torch.float32), (6, torch.float64), (8, torch.float16),
                                     (16, torch.bfloat16)], ids=["vec4", "scalar-C5", "fp64", "fp16", "bf16"])
@pytest.mark.parametrize("grid", [GRID, GRID_Z], ids=["nz1", "nz4"])
def test_matches_the_geometry_reference(device, C, dtype, grid):
    depth, feat, geom = inputs(device, C, dtype, grid)
    plan = build_frustum_plan(geom, grid)
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = bev_pool(d, f, plan)
    d64, f64 = depth.double().requires_grad_(True), feat.double().requires_grad_(True)
    ref = bev_pool_reference(d64, f64, geom.double(), grid)
    assert out.shape == ref.shape and out.dtype == dtype
    assert err(out, ref) < TOL[dtype]
    up = torch.randn(ref.shape, device=device, dtype=torch.float64)
    gd, gf = torch.autograd.grad(out, (d, f), up.to(dtype))
    rgd, rgf = torch.autograd.grad(ref, (d64, f64), up)
    assert gd.dtype == dtype and gf.dtype == dtype
    assert err(gd, rgd) < TOL[dtype] * 4 and err(gf, rgf) < TOL[dtype] * 4
    # the torch backend through the same plan
    assert err(bev_pool(depth, feat, plan, backend="torch"), ref) < TOL[dtype]


@pytest.mark.parametrize("shape", [(2, 2, 6, 3, 4), (1, 3, 7, 2, 5)], ids=["B2N2D6", "B1N3D7"])
def test_the_sorted_points_rays_and_depth_entries_are_their_indices_in_the_input_layouts(device, shape):
    """``_order [2, P]``: for the points sorted by cell (stable), each one's ray (its row of ``feat`` viewed
    ``[B*N*fH*fW, C]``) and its flat index into ``depth [B, N, D, fH, fW]``. The oracle enumerates the frustum with
    ``torch.meshgrid`` in ``depth``'s own layout and sorts by the plan's keys with torch."""
    B, N, D, fH, fW = shape
    _, _, geom = inputs(device, 4, torch.float32, shape=shape)
    plan = build_frustum_plan(geom, GRID)
    b, n, d, h, w = torch.meshgrid(*(torch.arange(s, device=device) for s in shape), indexing="ij")  # depth's layout
    depth_entry = torch.arange(B * N * D * fH * fW, device=device).view(shape)
    ray = ((b * N + n) * fH + h) * fW + w  # [B, N, D, fH, fW]
    # the plan's points are in ray order (p = ray * D + d): the same points, enumerated that way
    ray_order = lambda t: t.permute(0, 1, 3, 4, 2).reshape(-1)  # noqa: E731
    _, idx = torch.sort(plan._keys, stable=True)
    expected = torch.stack([ray_order(ray)[idx], ray_order(depth_entry)[idx]]).to(torch.int32)
    assert plan._order.shape == (2, B * N * D * fH * fW) and plan._order.dtype == torch.int32
    assert torch.equal(plan._order, expected)


def test_each_rays_range_spans_its_bins_inside_the_grid(device):
    """``_ray_range [2, rays]``: a ray's first bin inside the grid and one past its last, (0, 0) for a ray wholly
    outside; the oracle is the points' own in-grid test, bin by bin (the random geometry puts gaps inside rays too)."""
    B, N, D, fH, fW = shape = (2, 2, 6, 3, 4)
    _, _, geom = inputs(device, 4, torch.float32, shape=shape)
    geom[1, 0, :, 2, 3] = float("nan")  # one ray wholly outside
    plan = build_frustum_plan(geom, GRID)
    lo = torch.tensor([GRID.xbound[0], GRID.ybound[0], GRID.zbound[0]], device=device)
    hi = torch.tensor([GRID.xbound[1], GRID.ybound[1], GRID.zbound[1]], device=device)
    inside = ((geom >= lo) & (geom < hi)).all(-1).permute(0, 1, 3, 4, 2).reshape(-1, D)  # [rays, D], ray order
    assert bool(inside.any(1).all()) is False and bool((~inside[:, 1:-1]).any())  # (a ray outside; gaps)
    want = []
    for row in inside.tolist():
        bins = [d for d, v in enumerate(row) if v]
        want.append((bins[0], bins[-1] + 1) if bins else (0, 0))
    assert plan._ray_range.dtype == torch.int32
    assert plan._ray_range.t().tolist() == [list(w) for w in want]


@pytest.mark.parametrize("C,dtype", [(8, torch.float64), (4, torch.float32), (3, torch.float64)],
                         ids=["vec4-fp64", "vec4-fp32", "scalar-fp64"])
@pytest.mark.parametrize("seed", range(3))
def test_crowded_cells_of_rays_match_the_geometry_reference(device, C, dtype, seed):
    """Rays through a 2 x 2 grid of large cells: tens of points per cell, in runs of every length (the forward kernel
    takes four points a trip, so a run may start at any place of a trip and span several), some rays leaving the grid
    mid-way. Forward and both gradients against the geometry reference."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    grid = BEVGrid((-2.0, 2.0, 2.0), (-2.0, 2.0, 2.0), (-1.0, 1.0, 2.0))
    B, N, D, fH, fW = 2, 2, 13, 3, 5
    ang = torch.rand(B, N, 1, fH, fW, generator=g) * 6.2832
    steps = torch.rand(B, N, D, fH, fW, generator=g) * 0.4 + 0.05  # uneven bins: runs of uneven length
    t = steps.cumsum(2) - 0.2  # [B, N, D, fH, fW], along each ray (a few bins behind the origin)
    start = (torch.rand(B, N, 1, fH, fW, 2, generator=g) - 0.5) * 1.5
    xy = start + t[..., None] * torch.stack([ang.cos(), ang.sin()], -1)
    geom = torch.cat([xy, torch.zeros_like(t)[..., None]], -1).to(device)  # [B, N, D, fH, fW, 3]
    plan = build_frustum_plan(geom, grid)
    counts = plan._cell_start.diff()
    assert int(counts.max()) >= 12 and int((counts >= 5).sum()) >= 6  # (crowded: the four-point trips are taken)
    depth = torch.rand(B, N, D, fH, fW, generator=g).to(device, dtype).requires_grad_(True)
    feat = torch.randn(B, N, fH, fW, C, generator=g).to(device, dtype).requires_grad_(True)
    out = bev_pool(depth, feat, plan)
    d64, f64 = depth.detach().double().requires_grad_(True), feat.detach().double().requires_grad_(True)
    ref = bev_pool_reference(d64, f64, geom.double(), grid)
    assert err(out, ref) < TOL[dtype]
    up = torch.randn(ref.shape, generator=g).to(device, torch.float64)
    gd, gf = torch.autograd.grad(out, (depth, feat), up.to(dtype))
    rgd, rgf = torch.autograd.grad(ref, (d64, f64), up)
    assert err(gd, rgd) < TOL[dtype] * 4 and err(gf, rgf) < TOL[dtype] * 4


def test_points_outside_get_zero_gradient_and_empty_cells_zero(device):
    depth, feat, geom = inputs(device, 8, torch.float32)
    geom[:, :, 3:] = 100.0  # bins 3.. of every ray far outside the grid
    plan = build_frustum_plan(geom, GRID)
    d = depth.clone().requires_grad_(True)
    out = bev_pool(d, feat, plan)
    (gd,) = torch.autograd.grad(out, (d,), torch.ones_like(out))
    assert torch.count_nonzero(gd[:, :, 3:]) == 0 and torch.count_nonzero(gd[:, :, :3]) > 0
    all_out = build_frustum_plan(torch.full_like(geom, 100.0), GRID)
    assert torch.count_nonzero(bev_pool(depth, feat, all_out)) == 0  # the output is written by the kernel: zeros


def test_deterministic_and_gradcheck(device):
    depth, feat, geom = inputs(device, 4, torch.float64, shape=(1, 2, 3, 2, 2))
    plan = build_frustum_plan(geom, GRID)
    assert torch.equal(bev_pool(depth, feat, plan), bev_pool(depth, feat, plan))
    d, f = depth.requires_grad_(True), feat.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: bev_pool(a, b, plan), (d, f))


def test_opcheck_and_compile(device):
    depth, feat, geom = inputs(device, 8, torch.float32, shape=(1, 2, 3, 2, 3))
    plan = build_frustum_plan(geom, GRID)
    args = (depth.requires_grad_(True), feat.requires_grad_(True), plan._keys, plan._order, plan._cell_start,
            plan._ray_range, plan.num_cells)
    torch.library.opcheck(torch.ops.dgbev_warp.frustum_pool_fwd.default, args)
    grad = torch.randn(plan.num_cells, 8, device=device)
    torch.library.opcheck(torch.ops.dgbev_warp.frustum_pool_bwd.default,
                          (grad, depth.detach(), feat.detach(), plan._keys, plan._ray_range, True, True))
    compiled = torch.compile(lambda a, b: bev_pool(a, b, plan), backend="aot_eager")
    d, f = depth.detach().clone().requires_grad_(True), feat.detach().clone().requires_grad_(True)
    out_c = compiled(d, f)
    out_e = bev_pool(depth, feat, plan)
    torch.testing.assert_close(out_c, out_e, rtol=0, atol=0)
    g = torch.randn_like(out_c)
    gd, gf = torch.autograd.grad(out_c, (d, f), g)
    rgd, rgf = torch.autograd.grad(out_e, (depth, feat), g)
    torch.testing.assert_close(gd, rgd, rtol=0, atol=0)
    torch.testing.assert_close(gf, rgf, rtol=0, atol=0)


def test_one_sided_gradients(device):
    depth, feat, geom = inputs(device, 8, torch.float32)
    plan = build_frustum_plan(geom, GRID)
    d = depth.clone().requires_grad_(True)
    f = feat.clone().requires_grad_(True)
    (gd,) = torch.autograd.grad(bev_pool(d, feat, plan).sum(), (d,))
    (gf,) = torch.autograd.grad(bev_pool(depth, f, plan).sum(), (f,))
    rgd, rgf = torch.autograd.grad(bev_pool_reference(d, f, geom, GRID).sum(), (d, f))
    assert err(gd, rgd) < 1e-5 and err(gf, rgf) < 1e-5


@pytest.mark.parametrize("C", [8, 5], ids=["vec4", "scalar-C5"])
def test_backward_op_writes_zeros_for_the_gradient_not_asked_for(device, C):
    """The backward custom op's contract (what ``torch.compile`` and ``opcheck`` call): the wanted gradient as the
    reference's, the other all zeros (its launch skips those threads), whichever one is asked for."""
    from dgbev_warp.ops.frustum_plan import _frustum_pool_bwd

    depth, feat, geom = inputs(device, C, torch.float32)
    plan = build_frustum_plan(geom, GRID)
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    ref = bev_pool_reference(d, f, geom, GRID)  # [B, C, ny, nx]
    g = torch.randn_like(ref)
    rgd, rgf = torch.autograd.grad(ref, (d, f), g)
    rows = g.permute(0, 2, 3, 1).reshape(-1, C).contiguous()  # [B*ny*nx, C] the cells' rows (nz = 1)
    for need_depth, need_feat in ((True, False), (False, True)):
        gd, gf = _frustum_pool_bwd(rows, depth, feat, plan._keys, plan._ray_range, need_depth, need_feat)
        wanted, other, ref_wanted = (gd, gf, rgd) if need_depth else (gf, gd, rgf)
        assert err(wanted, ref_wanted) < 1e-5, (need_depth, need_feat)
        assert torch.count_nonzero(other) == 0, (need_depth, need_feat)


def test_refuses_what_it_cannot_check(device):
    depth, feat, geom = inputs(device, 8, torch.float32)
    plan = build_frustum_plan(geom, GRID)
    forged = FrustumPlan(plan.input_shape, plan.bev_shape, plan._keys, plan._order, plan._cell_start, plan._ray_range)
    with pytest.raises(TypeError, match="must come from build_frustum_plan"):
        bev_pool(depth, feat, forged)
    # a dataclasses.replace copy, whatever it replaces, is not a plan build_frustum_plan made (arrays out of range
    # there would be read unchecked)
    for changes in ({}, {"_order": torch.full_like(plan._order, 10**7)}, {"_keys": plan._keys.flip(0)}):
        with pytest.raises(TypeError, match="must come from build_frustum_plan"):
            bev_pool(depth, feat, dataclasses.replace(plan, **changes))
    with pytest.raises(ValueError, match="depth must have the plan's shape"):
        bev_pool(depth[:, :, :4].contiguous(), feat, plan)
    with pytest.raises(ValueError, match=r"geometry must have shape \[B, N, D, fH, fW, 3\]"):
        build_frustum_plan(geom[..., :2], GRID)
    with pytest.raises(TypeError, match="geometry must be float32 or float64"):
        build_frustum_plan(geom.half(), GRID)
    with pytest.raises(TypeError, match="grid must be a dgbev_warp.grid.BEVGrid"):
        build_frustum_plan(geom, (1, 2, 3))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="device syncs are a CUDA matter")
def test_build_and_calls_do_not_sync():
    """Building the plan and pooling through it (forward and backward) read nothing back to the host."""
    dev = torch.device("cuda")
    depth, feat, geom = inputs(dev, 8, torch.float32)
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    torch.autograd.grad(bev_pool(d, f, build_frustum_plan(geom, GRID)).sum(), (d, f))  # warm-up
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        plan = build_frustum_plan(geom, GRID)
        out = bev_pool(d, f, plan)
        torch.autograd.grad(out, (d, f), torch.ones_like(out))
    finally:
        torch.cuda.set_sync_debug_mode("default")
