"""BEV pooling (plan + Warp op): forward/backward vs the pure-torch references, gradcheck, opcheck, compile, dtypes."""
import os

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_from_geometry, bev_pool_v2
from dgbev_warp.ops.pool_plan import PoolPlan, build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_cumsum, bev_pool_reference

# max |x - x_fp32| / max(1, max |x_fp32|) allowed for reduced-precision inputs (inputs are rounded first, so only the
# final rounding to the output dtype and the rounding of the products' inputs differ)
TOLERANCES = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2, torch.float32: 1e-5, torch.float64: 1e-12}

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))  # nz=1, ny=12, nx=8
GRID_Z = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz=4


def make_inputs(shape, C, device, mode="random", dtype=torch.float32, grid=GRID):
    """depth [B,N,D,fH,fW], feat [B,N,fH,fW,C], geometry [B,N,D,fH,fW,3] (different per sample and camera)."""
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, device=device).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device).to(dtype)
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], device=device)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], device=device)
    if mode == "random":  # ~half of the points outside on some axis
        geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device) * 1.6 - 0.3)
    elif mode == "outside":
        geom = hi + 1.0 + torch.rand(B, N, D, fH, fW, 3, device=device)
    elif mode == "single":
        geom = (hi + 1.0).expand(B, N, D, fH, fW, 3).clone()
        geom[B - 1, 0, D // 2, 1, 0] = lo + 0.3 * (hi - lo)
    elif mode == "dense":  # every point in one of 3 cells -> long intervals
        centres = lo + (hi - lo) * torch.tensor([[0.1, 0.2, 0.5], [0.6, 0.55, 0.5], [0.9, 0.9, 0.1]], device=device)
        geom = centres[torch.randint(0, 3, (B, N, D, fH, fW), device=device)]
    elif mode == "boundary":  # exactly on min (inside) and max (outside) planes
        geom = lo + (hi - lo) * torch.rand(B, N, D, fH, fW, 3, device=device)
        geom[..., 0, :, :, 0] = lo[0]
        geom[..., 1, :, :, 0] = hi[0]
    else:
        raise AssertionError(mode)
    return depth, feat, geom


CASES = [
    ("random", (2, 3, 4, 3, 5), 6, GRID),
    ("outside", (1, 2, 3, 2, 3), 4, GRID),
    ("single", (2, 2, 3, 2, 3), 5, GRID),
    ("dense", (2, 2, 6, 3, 4), 7, GRID),
    ("boundary", (1, 2, 3, 2, 2), 3, GRID),
    ("random", (3, 2, 5, 2, 3), 4, GRID_Z),
]


@pytest.mark.parametrize("mode,shape,C,grid", CASES, ids=[f"{c[0]}-nz{c[3].nz}" for c in CASES])
def test_forward_backward_match_reference(device, mode, shape, C, grid):
    depth, feat, geom = make_inputs(shape, C, device, mode, torch.float64, grid)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    plan = build_pool_plan(geom, grid)
    out = bev_pool(depth, feat, plan)
    ref = bev_pool_reference(depth, feat, geom, grid)
    B = shape[0]
    assert out.shape == (B, grid.nz * C, grid.ny, grid.nx) == ref.shape
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    if mode == "outside":
        assert plan.num_points == 0 and torch.count_nonzero(out) == 0
    if mode == "single":
        assert plan.num_points == 1 and torch.count_nonzero(out) == C
    if mode == "dense":
        assert plan.num_intervals <= 3 * B and int(plan.interval_lengths.max()) > 10
    g = torch.randn_like(out)
    gd, gf = torch.autograd.grad(out, (depth, feat), g)
    rd, rf = torch.autograd.grad(ref, (depth, feat), g)
    torch.testing.assert_close(gd, rd, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gf, rf, rtol=1e-12, atol=1e-12)
    # the pure-torch backend through the same plan agrees as well
    torch.testing.assert_close(bev_pool(depth, feat, plan, backend="torch"), ref, rtol=1e-12, atol=1e-12)


def test_z_major_stacking(device):
    depth, feat, geom = make_inputs((1, 2, 4, 2, 3), 3, device, "random", torch.float64, GRID_Z)
    out = bev_pool_from_geometry(depth, feat, geom, GRID_Z)  # [1, nz*C, ny, nx]
    # pool each z slab with a one-slab grid of its own: must land in channels z*C .. z*C+C-1
    for z in range(GRID_Z.nz):
        zlo = GRID_Z.zbound[0] + z * GRID_Z.zbound[2]
        slab = BEVGrid(GRID_Z.xbound, GRID_Z.ybound, (zlo, zlo + GRID_Z.zbound[2], GRID_Z.zbound[2]))
        torch.testing.assert_close(out[:, z * 3:(z + 1) * 3], bev_pool_from_geometry(depth, feat, geom, slab))


def test_samples_use_their_own_geometry(device):
    depth, feat, geom = make_inputs((3, 2, 4, 2, 3), 4, device, "random", torch.float64)
    out = bev_pool(depth, feat, build_pool_plan(geom, GRID))
    for b in range(3):
        one = bev_pool(depth[b:b + 1], feat[b:b + 1], build_pool_plan(geom[b:b + 1], GRID))
        torch.testing.assert_close(out[b:b + 1], one, rtol=0, atol=0)
    assert not torch.equal(out[0], out[1])


def test_plan_is_sorted_and_reusable(device):
    depth, feat, geom = make_inputs((2, 2, 4, 3, 3), 5, device, "random")
    plan = build_pool_plan(geom, GRID)
    assert isinstance(plan, PoolPlan) and plan.ranks_bev.dtype == torch.int32 and plan.device.type == device.type
    assert bool((plan.ranks_bev[1:] >= plan.ranks_bev[:-1]).all())
    assert int(plan.interval_lengths.sum()) == plan.num_points
    assert torch.unique(plan.ranks_bev).numel() == plan.num_intervals
    first = plan._feat_runs()
    assert plan._feat_runs() is first and plan._runs() is plan._runs()  # built once, cached
    # what the public methods hand out are copies of the cached arrays: equal, but not what the kernels read
    assert plan.runs() is not plan._runs() and torch.equal(plan.runs(), plan._runs())
    assert all(a is not b and torch.equal(a, b) for a, b in zip(plan.feat_runs(), first))
    runs = plan.runs()  # [4, R]: start, length, cell, pixel
    assert int(runs[1].sum()) == plan.num_points and bool((runs[1] >= 1).all())
    assert torch.equal(runs[0][1:], (runs[0] + runs[1])[:-1])  # consecutive stretches covering all points
    (f_start, f_len, f_cell), groups = first  # groups [3, M']: start, length, pixel
    f_pix = plan.ranks_feat[f_start.long()]
    assert bool((f_pix[1:] >= f_pix[:-1]).all()) and int(f_len.sum()) == plan.num_points
    # pixel groups: one pass (no chunks), every run, at most D runs per pixel
    assert groups.shape[0] == 3 and int(groups[1].sum()) == runs.shape[1]
    assert int(groups[1].max()) <= plan.input_shape[2] and torch.equal(f_pix[groups[0].long()], groups[2])
    with pytest.raises(Exception):
        plan.ranks_bev = plan.ranks_bev  # frozen


def test_plan_orders_each_cell_by_ray_then_depth(device):
    # "dense": many depth bins of one ray fall in one cell, so the kernels' same-pixel / same-cell runs are exercised
    depth, feat, geom = make_inputs((2, 2, 6, 3, 3), 8, device, "dense")
    plan = build_pool_plan(geom, GRID)
    B, N, D, fH, fW = plan.input_shape
    rd, rf, rb = (t.long() for t in (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev))
    d = (rd // (fH * fW)) % D
    assert bool((rf == (rd // (D * fH * fW)) * fH * fW + rd % (fH * fW)).all())  # feature row of each depth index
    key = (rb * (B * N * fH * fW) + rf) * D + d  # (cell, ray, depth bin): strictly increasing along the plan
    assert bool((key[1:] > key[:-1]).all())
    same_run = (rb[1:] == rb[:-1]) & (rf[1:] == rf[:-1])
    assert int(same_run.sum()) > 0  # runs longer than one point exist in this input
    runs = plan.runs()
    assert runs.shape[1] == plan.num_points - int(same_run.sum())  # one run per maximal (cell, pixel) stretch
    s, n = runs[0].long(), runs[1].long()
    assert torch.equal(rb[s], runs[2].long()) and torch.equal(rf[s], runs[3].long())
    last = s + n - 1  # a run's points share its cell and pixel
    assert torch.equal(rb[last], rb[s]) and torch.equal(rf[last], rf[s])
    nxt = last[:-1] + 1  # and the next point starts a new (cell, pixel)
    assert bool(((rb[nxt] != rb[s[:-1]]) | (rf[nxt] != rf[s[:-1]])).all())


def test_output_is_a_channels_last_view_for_one_z_slice(device):
    depth, feat, geom = make_inputs((1, 2, 4, 3, 3), 8, device, "random")
    out = bev_pool(depth, feat, build_pool_plan(geom, GRID))
    assert out.shape == (1, 8, GRID.ny, GRID.nx) and out.is_contiguous(memory_format=torch.channels_last)
    depth, feat, geom = make_inputs((1, 2, 4, 3, 3), 8, device, "random", grid=GRID_Z)
    out_z = bev_pool(depth, feat, build_pool_plan(geom, GRID_Z))
    assert out_z.is_contiguous()  # z-major stacking copies into plain NCHW


def test_cumsum_trick_matches_reference(device):
    for mode in ("random", "dense", "outside"):
        depth, feat, geom = make_inputs((2, 2, 4, 3, 3), 5, device, mode, torch.float64)
        plan = build_pool_plan(geom, GRID)
        torch.testing.assert_close(bev_pool_cumsum(depth, feat, plan), bev_pool_reference(depth, feat, geom, GRID))


def test_gradcheck_float64(device):
    depth, feat, geom = make_inputs((1, 2, 3, 2, 2), 3, device, "dense", torch.float64)
    plan = build_pool_plan(geom, GRID)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d, f: bev_pool(d, f, plan), (depth, feat))


@pytest.mark.parametrize("max_chunk", [64, 4], ids=["one-pass", "chunked"])
def test_opcheck_custom_ops(device, max_chunk):
    depth, feat, geom = make_inputs((1, 2, 3, 2, 3), 4, device, "dense", torch.float32)
    plan = build_pool_plan(geom, GRID, max_chunk=max_chunk)
    assert (plan.schedule()[1].shape[1] > 0) == (max_chunk == 4)  # the chunked case has chunks
    b, nz, ny, nx = plan.bev_shape
    f_runs, groups = plan.feat_runs()
    args = (depth.requires_grad_(True), feat.requires_grad_(True), plan.ranks_depth, plan.runs(), *plan.schedule(),
            f_runs, groups, b * nz * ny * nx, list(plan.input_shape))
    torch.library.opcheck(torch.ops.dgbev_warp.bev_pool_fwd.default, args)
    grad = torch.randn(b * nz * ny * nx, 4, device=device)  # [cells, C]
    bwd_args = (grad, depth.detach(), feat.detach(), plan.ranks_depth, plan.runs(), f_runs, groups, True, True)
    torch.library.opcheck(torch.ops.dgbev_warp.bev_pool_bwd.default, bwd_args)


@pytest.mark.parametrize("C,dtype", [(8, torch.float32), (20, torch.float32), (6, torch.float64), (8, torch.float16),
                                     (6, torch.bfloat16), (16, torch.float32), (32, torch.bfloat16)],
                         ids=["vec4-fp32", "vec4-C20-fp32", "scalar-fp64", "vec4-fp16", "scalar-bf16",
                              "C16-fp32", "C32-bf16"])  # C % 16 == 0: on the CPU, the 16-channels-per-thread sums
@pytest.mark.parametrize("max_chunk", [1, 3])
def test_chunked_schedule_matches_reference(device, C, dtype, max_chunk):
    # cells of more than max_chunk runs are summed in chunks, then added
    depth, feat, geom = make_inputs((2, 2, 6, 3, 4), C, device, "dense", dtype)
    plan = build_pool_plan(geom, GRID, max_chunk=max_chunk)
    direct, chunks, long = plan.schedule()
    assert chunks.shape[1] > 0 and long.shape[1] > 0 and int(chunks[1].max()) <= max_chunk
    assert int(direct[1].sum() + chunks[1].sum()) == plan.runs().shape[1]  # every run in exactly one piece
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    out = bev_pool(depth, feat, plan)
    d64 = depth.detach().double().requires_grad_(True)
    f64 = feat.detach().double().requires_grad_(True)
    ref = bev_pool_reference(d64, f64, geom, GRID)
    g = torch.randn(out.shape, device=device).to(dtype)
    got = (out,) + torch.autograd.grad(out, (depth, feat), g)
    want = (ref,) + torch.autograd.grad(ref, (d64, f64), g.double())
    tol = TOLERANCES[dtype]
    for x, y in zip(got, want):
        assert x.dtype == dtype
        err = (x.double() - y).abs().max().item()
        assert err <= tol * max(1.0, y.abs().max().item()), (dtype, err)
    again = bev_pool(depth, feat, plan)
    assert torch.equal(out, again)  # deterministic


def test_deterministic(device):
    depth, feat, geom = make_inputs((2, 3, 6, 3, 4), 8, device, "dense")
    plan = build_pool_plan(geom, GRID)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    a, b = bev_pool(depth, feat, plan), bev_pool(depth, feat, plan)
    assert torch.equal(a, b)
    g = torch.randn_like(a)
    ga = torch.autograd.grad(a, (depth, feat), g)
    gb = torch.autograd.grad(b, (depth, feat), g)
    assert torch.equal(ga[0], gb[0]) and torch.equal(ga[1], gb[1])


@pytest.mark.parametrize("C", [6, 8], ids=["C6-scalar", "C8-vec4"])
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_reduced_precision_matches_fp32(device, dtype, C):
    depth, feat, geom = make_inputs((2, 2, 5, 3, 4), C, device, "dense", dtype)
    plan = build_pool_plan(geom, GRID)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    out = bev_pool(depth, feat, plan)
    assert out.dtype == dtype
    d32 = depth.detach().double().requires_grad_(True)  # same (rounded) values, exact reference
    f32 = feat.detach().double().requires_grad_(True)
    ref = bev_pool_reference(d32, f32, geom, GRID)
    tol = TOLERANCES[dtype]

    def close(x, y):
        err = (x.double() - y).abs().max().item()
        assert err <= tol * max(1.0, y.abs().max().item()), (dtype, err)

    close(out, ref)
    g = torch.randn(out.shape, device=device)
    gd, gf = torch.autograd.grad(out, (depth, feat), g.to(dtype))
    rd, rf = torch.autograd.grad(ref, (d32, f32), g.to(dtype).double())
    assert gd.dtype == dtype and gf.dtype == dtype
    close(gd, rd)
    close(gf, rf)


def test_no_grad_path_and_single_input_grad(device):
    depth, feat, geom = make_inputs((1, 2, 3, 2, 3), 4, device, "random", torch.float64)
    plan = build_pool_plan(geom, GRID)
    with torch.no_grad():
        out = bev_pool(depth, feat, plan)
    assert "feat_runs" not in plan._cache  # inference never builds the backward's arrays
    torch.testing.assert_close(out, bev_pool_reference(depth, feat, geom, GRID))
    feat.requires_grad_(True)
    (gf,) = torch.autograd.grad(bev_pool(depth, feat, plan).sum(), (feat,))
    (rf,) = torch.autograd.grad(bev_pool_reference(depth, feat, geom, GRID).sum(), (feat,))
    torch.testing.assert_close(gf, rf)


def test_direct_call_without_graph_equals_custom_op(device):
    # no_grad calls skip the custom op (direct_call_ok) and must give exactly what the custom op gives
    depth, feat, geom = make_inputs((2, 2, 6, 3, 4), 8, device, "dense", torch.float32)
    plan = build_pool_plan(geom, GRID, max_chunk=2)  # with chunks
    b, nz, ny, nx = plan.bev_shape
    empty = torch.zeros(3, 0, dtype=torch.int32, device=device)
    via_op = torch.ops.dgbev_warp.bev_pool_fwd(depth, feat, plan.ranks_depth, plan.runs(), *plan.schedule(), empty,
                                               empty, b * nz * ny * nx, list(plan.input_shape))  # [cells, C]
    with torch.no_grad():
        direct = bev_pool(depth, feat, plan)
    torch.testing.assert_close(direct.permute(0, 2, 3, 1).reshape(-1, 8), via_op, rtol=0, atol=0)
    torch.testing.assert_close(direct, bev_pool_reference(depth, feat, geom, GRID), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("wrt", ["both", "depth", "feat"])
def test_eager_autograd_path_equals_custom_op(device, wrt):
    """With grad in eager mode bev_pool skips the custom op (``EagerProgramPool``): output and gradients must be the custom
    op's bit for bit, for each set of inputs that require grad, on a plan with chunked cells."""
    depth0, feat0, geom = make_inputs((2, 2, 6, 3, 4), 8, device, "dense", torch.float32)
    plan = build_pool_plan(geom, GRID, max_chunk=2)
    b, nz, ny, nx = plan.bev_shape
    grad = torch.randn(b * nz * ny * nx, 8, device=device, generator=torch.Generator(device).manual_seed(3))

    def run(fn):
        d = depth0.clone().requires_grad_(wrt in ("both", "depth"))
        f = feat0.clone().requires_grad_(wrt in ("both", "feat"))
        out = fn(d, f)  # [cells, C]
        wanted = [t for t in (d, f) if t.requires_grad]
        return out.detach(), torch.autograd.grad(out, wanted, grad)

    def via_op(d, f):
        return torch.ops.dgbev_warp.bev_pool_fwd(d, f, plan.ranks_depth, plan.runs(), *plan.schedule(),
                                                 *plan.feat_runs(), b * nz * ny * nx, list(plan.input_shape))

    def eager(d, f):  # the public function, back in the op's [cells, C] layout
        out = bev_pool(d, f, plan)
        nodes, todo = [], [out.grad_fn]
        while todo:  # the autograd graph of the call: the eager path's node, not the custom op's
            n = todo.pop()
            nodes.append(type(n).__name__)
            todo += [m for m, _ in n.next_functions if m is not None and len(nodes) < 20]
        assert any("EagerProgramPool" in n for n in nodes), nodes
        return out.permute(0, 2, 3, 1).reshape(-1, 8)

    (o1, g1), (o2, g2) = run(via_op), run(eager)
    torch.testing.assert_close(o2, o1, rtol=0, atol=0)
    assert len(g1) == len(g2) == (2 if wrt == "both" else 1)
    for a, c in zip(g2, g1):
        torch.testing.assert_close(a, c, rtol=0, atol=0)


def test_torch_compile_matches_eager(device):
    torch._dynamo.reset()
    depth, feat, geom = make_inputs((1, 2, 3, 2, 3), 4, device, "random")
    plan = build_pool_plan(geom, GRID)

    def f(d, x):
        return torch.relu(bev_pool(d * 2.0, x, plan)).sum(dim=1)

    compiled = torch.compile(f, fullgraph=False)
    d1 = depth.clone().requires_grad_(True)
    d2 = depth.clone().requires_grad_(True)
    eager, comp = f(d1, feat), compiled(d2, feat)
    torch.testing.assert_close(comp, eager)
    (ge,) = torch.autograd.grad(eager.sum(), (d1,))
    (gc,) = torch.autograd.grad(comp.sum(), (d2,))
    torch.testing.assert_close(gc, ge)


def _fresh_plan_case(device):
    depth, feat, geom = make_inputs((1, 2, 3, 2, 3), 4, device, "random")
    d = depth.clone().requires_grad_(True)
    want = bev_pool(d, feat, build_pool_plan(geom, GRID))
    (want_g,) = torch.autograd.grad(want.square().sum(), (d,))
    return d, feat, geom, want, want_g


def _check_compiled(fn, plan, d, feat, want, want_g):
    out = fn(d, feat)
    (g,) = torch.autograd.grad(out.square().sum(), (d,))
    torch.testing.assert_close(out, want, rtol=0, atol=0)
    torch.testing.assert_close(g, want_g, rtol=0, atol=0)
    assert plan.unprepared() == []


def test_a_new_plan_under_torch_compile_is_prepared_outside_the_trace(device):
    """A plan's first use inside a compiled function is prepared eagerly (one graph break) and pools as eager."""
    d, feat, geom, want, want_g = _fresh_plan_case(device)
    torch._dynamo.reset()
    plan = build_pool_plan(geom, GRID)
    _check_compiled(torch.compile(lambda a, b: bev_pool(a, b, plan), backend="aot_eager"), plan, d, feat, want, want_g)


@pytest.mark.skipif("MUTANT_UNDER_TEST" in os.environ,
                    reason="mutmut's trampolines (a ContextVar lookup) cannot be traced with fullgraph=True")
def test_a_new_plan_under_fullgraph_compile_says_to_prepare_it(device):
    """With ``fullgraph=True`` (no graph break allowed) the error says to prepare the plan first; after
    ``prepare()`` the same function compiles whole."""
    d, feat, geom, want, want_g = _fresh_plan_case(device)
    torch._dynamo.reset()
    plan = build_pool_plan(geom, GRID)
    fn = torch.compile(lambda a, b: bev_pool(a, b, plan), fullgraph=True, backend="aot_eager")
    with pytest.raises(Exception, match=r"call plan\.prepare\(\) before torch\.compile"):
        fn(d, feat)
    plan.prepare()
    _check_compiled(fn, plan, d, feat, want, want_g)


# ----------------------------------------------------------------------------------------------------------- bad input
def test_bad_inputs(device):
    depth, feat, geom = make_inputs((1, 2, 3, 2, 3), 4, device, "random")
    plan = build_pool_plan(geom, GRID)
    with pytest.raises(ValueError, match="backend"):
        bev_pool(depth, feat, plan, backend="cuda")
    with pytest.raises(TypeError, match="plan"):
        bev_pool(depth, feat, (plan.ranks_bev,))
    with pytest.raises(TypeError, match="depth"):
        bev_pool(depth.numpy() if device.type == "cpu" else depth.cpu().numpy(), feat, plan)
    with pytest.raises(TypeError, match="depth"):
        bev_pool(depth.int(), feat, plan)
    with pytest.raises(TypeError, match="feat"):
        bev_pool(depth, feat.double(), plan)
    with pytest.raises(ValueError, match="depth"):
        bev_pool(depth[:, :, :2], feat, plan)  # plan/input mismatch (D)
    with pytest.raises(ValueError, match="depth"):
        bev_pool(depth[0], feat, plan)  # wrong rank
    with pytest.raises(ValueError, match="feat"):
        bev_pool(depth, feat[:, :, :1], plan)
    with pytest.raises(ValueError, match="contiguous"):
        bev_pool(depth, feat.transpose(2, 3).contiguous().transpose(2, 3), plan)
    with pytest.raises(ValueError, match="contiguous"):
        bev_pool(depth.transpose(3, 4).contiguous().transpose(3, 4), feat, plan)
    if device.type == "cuda":
        with pytest.raises(ValueError, match="device"):
            bev_pool(depth.cpu(), feat.cpu(), plan)
    other = build_pool_plan(make_inputs((2, 2, 3, 2, 3), 4, device)[2], GRID)
    with pytest.raises(ValueError, match="plan"):
        bev_pool(depth, feat, other)  # plan built for another batch size


def test_bad_geometry(device):
    geom = torch.zeros(1, 2, 3, 2, 3, 3, device=device)
    with pytest.raises(ValueError, match="geometry"):
        build_pool_plan(geom[..., :2], GRID)
    with pytest.raises(ValueError, match="geometry"):
        build_pool_plan(geom[0], GRID)
    with pytest.raises(TypeError, match="geometry"):
        build_pool_plan(geom.long(), GRID)
    with pytest.raises(TypeError, match="grid"):
        build_pool_plan(geom, (-1.0, 1.0, 0.5))
    nan = geom.clone()
    nan[0, 0, 0, 0, 0] = float("nan")
    assert build_pool_plan(nan, GRID).num_points == geom[..., 0].numel() - 1  # NaN points are dropped


@pytest.mark.parametrize("axis", ["xbound", "ybound", "zbound"])
@pytest.mark.parametrize("bound,match", [
    ((-4.0, float("inf"), 1.0), "finite numbers"),
    ((float("-inf"), 4.0, 1.0), "finite numbers"),
    ((-4.0, 4.0, float("inf")), "finite numbers"),
    ((float("nan"), 4.0, 1.0), "finite numbers"),
    ((-4.0, 4.0, float("nan")), "finite numbers"),
    ((-1e308, 1e308, 1e-300), "finite cell count"),  # finite bounds, but (max - min) / step overflows
], ids=["max-inf", "min-inf", "step-inf", "min-nan", "step-nan", "count-overflow"])
def test_grid_rejects_non_finite_bounds(axis, bound, match):
    with pytest.raises(ValueError, match=rf"BEVGrid\.{axis} must .*{match}"):
        BEVGrid(**{axis: bound})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("mode,shape,grid", [(c[0], c[1], c[3]) for c in CASES], ids=[f"{c[0]}-nz{c[3].nz}" for c in CASES])
def test_vec4_kernels_match_scalar_kernels(device, monkeypatch, mode, shape, grid, dtype):
    """C % 4 == 0 runs the four-channels-per-thread kernels; they agree with the one-channel kernels."""
    import importlib

    op = importlib.import_module("dgbev_warp.ops.bev_pool")  # the module (the package re-exports the function)

    depth, feat, geom = make_inputs(shape, 8, device, mode, dtype, grid)
    plan = build_pool_plan(geom, grid)
    g = torch.randn(shape[0], 8 * grid.nz, grid.ny, grid.nx, device=device).to(dtype)

    def run():
        d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
        out = bev_pool(d, f, plan)
        return (out, *torch.autograd.grad(out, (d, f), g))

    assert op._vec4(dtype, 8) is not None and op._vec4(dtype, 6) is None and op._vec4(torch.float64, 8) is None
    vec = run()
    monkeypatch.setattr(op, "_vec4", lambda dtype, channels: None)
    scalar = run()
    tol = TOLERANCES[dtype] if dtype != torch.float32 else 1e-6
    for name, a, b in zip(("out", "grad_depth", "grad_feat"), vec, scalar):
        if device.type == "cpu" and name != "grad_depth":  # same sums in the same order
            assert torch.equal(a, b), name
        err = (a.double() - b.double()).abs().max().item() if a.numel() else 0.0
        assert err <= tol * max(1.0, b.double().abs().max().item() if b.numel() else 0.0), (name, err)



def test_backward_reads_a_channels_last_gradient_as_it_is(device):
    """The recorded path's backward reads a channels_last gradient's memory as cell rows and copies any other layout
    first: both give the same gradients, bit for bit, and the reference's."""
    depth, feat, geom = make_inputs((1, 2, 4, 3, 3), 8, device, "random")
    plan = build_pool_plan(geom, GRID)
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = bev_pool(d, f, plan)
    g = torch.randn(out.shape, device=device)  # contiguous NCHW
    g_cl = g.contiguous(memory_format=torch.channels_last)
    assert not g.is_contiguous(memory_format=torch.channels_last) and g_cl.is_contiguous(memory_format=torch.channels_last)
    want = torch.autograd.grad(bev_pool(d, f, plan, backend="torch"), (d, f), g)
    for grad in (g, g_cl, g.transpose(2, 3).contiguous().transpose(2, 3)):
        got = torch.autograd.grad(bev_pool(d, f, plan), (d, f), grad)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    a = torch.autograd.grad(bev_pool(d, f, plan), (d, f), g)
    b = torch.autograd.grad(bev_pool(d, f, plan), (d, f), g_cl)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def _shifted(t: torch.Tensor, channels_last: bool = False) -> torch.Tensor:
    """A dense copy of ``t`` (contiguous, or channels_last for a 4-D ``t``) that starts 4 bytes into its storage (not
    16-byte aligned), as ``x[1:]`` of a flat buffer does."""
    flat = torch.empty(t.numel() + 1, dtype=t.dtype, device=t.device)
    if channels_last:
        b, c, h, w = t.shape
        out = flat[1:].view(b, h, w, c).permute(0, 3, 1, 2)
        assert out.is_contiguous(memory_format=torch.channels_last)
    else:
        out = flat[1:].view(t.shape)
        assert out.is_contiguous()
    out.copy_(t)
    assert out.data_ptr() % 16 != 0
    return out


@pytest.mark.parametrize("kind", ["pool_plan", "frustum_plan", "bev_pool_v2"])
def test_rows_that_start_off_a_16_byte_boundary(device, kind):
    """The four-channel kernels read 16-byte rows, which CUDA needs aligned: features and gradients that start 4 bytes
    into their storage give the aligned inputs' results, bit for bit (on every device; on CUDA a misaligned read would
    fail the launch)."""
    from dgbev_warp.ops.bev_pool import build_frustum_plan

    depth, feat, geom = make_inputs((1, 2, 4, 3, 3), 8, device, "random")
    if kind == "bev_pool_v2":
        plan = build_pool_plan(geom, GRID)
        ranks = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (1, GRID.nz, GRID.ny, GRID.nx, 8),
                 plan.interval_starts, plan.interval_lengths)
        op = lambda d, f: bev_pool_v2(d, f, *ranks)  # noqa: E731
    else:
        plan = build_pool_plan(geom, GRID) if kind == "pool_plan" else build_frustum_plan(geom, GRID)
        op = lambda d, f: bev_pool(d, f, plan)  # noqa: E731
    results = []
    for shift in (False, True):
        f = (_shifted(feat) if shift else feat.clone()).requires_grad_(True)
        d = depth.clone().requires_grad_(True)
        out = op(d, f)
        g = torch.randn(out.shape, device=device, generator=torch.Generator(device=device).manual_seed(0))
        g = _shifted(g, channels_last=out.dim() == 4) if shift else g
        results.append((out.detach(), *torch.autograd.grad(out, (d, f), g)))
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("max_chunk", [0, 1, 3, 64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interval_schedule_is_the_loop_over_intervals(max_chunk, seed):
    """``interval_schedule`` against a loop over the intervals in order: a short one (≤ max_chunk items) is one
    direct row, a long one is split into chunks of max_chunk items numbered in order, plus its row in ``long``."""
    from dgbev_warp.ops.pool_plan import interval_schedule

    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, 12, (int(torch.randint(0, 30, (1,), generator=g)),), generator=g)
    starts = torch.cumsum(lengths, 0) - lengths
    keys = torch.repeat_interleave(torch.randperm(lengths.shape[0], generator=g) * 3 + 1, lengths)
    direct, chunks, long = interval_schedule(starts.to(torch.int32), lengths.to(torch.int32), keys.to(torch.int32),
                                             max_chunk)
    want_d, want_c, want_l = [], [], []
    for s0, n in zip(starts.tolist(), lengths.tolist()):
        row = int(keys[s0])
        if max_chunk <= 0 or n <= max_chunk:
            want_d.append((s0, n, row))
            continue
        first = len(want_c)
        for off in range(0, n, max_chunk):
            want_c.append((s0 + off, min(max_chunk, n - off), len(want_c)))
        want_l.append((row, first, len(want_c) - first))
    for got, want in ((direct, want_d), (chunks, want_c), (long, want_l)):
        assert got.dtype == torch.int32 and got.shape == (3, len(want))
        assert [tuple(c) for c in got.T.tolist()] == want


@pytest.mark.parametrize("kind", ["built", "from_bevdet"])
@pytest.mark.parametrize("shape", [(1, 1, 4, 3, 5), (2, 2, 6, 8, 9)])
def test_depth_gradient_is_zero_where_no_point_is_kept(device, shape, kind):
    """The eager backward writes every depth entry without a fill first (a zero wherever no run reads): entries of
    points outside the grid must come back exactly zero however the gradient's memory was used before. The memory of
    a NaN-filled tensor of the gradient's size is freed just before each backward, so that an entry left unwritten
    would show NaN (or the earlier call's values)."""
    torch.manual_seed(5)
    C = 8
    depth0, feat0, geom = make_inputs(shape, C, device, "random")
    plan = build_pool_plan(geom, GRID)
    if kind == "from_bevdet":  # the same arrays through BEVDet's entry (its covered entries derived from the ranks)
        from dgbev_warp.ops.bev_pool import plan_from_bevdet
        b, nz, ny, nx = plan.bev_shape
        plan = plan_from_bevdet(shape, plan.ranks_depth.clone(), plan.ranks_feat.clone(), plan.ranks_bev.clone(),
                                (b, nz, ny, nx, C), plan.interval_starts.clone(), plan.interval_lengths.clone())
    kept = torch.zeros(depth0.numel(), dtype=torch.bool, device=device)
    kept[plan.ranks_depth.long()] = True
    assert 0 < int(kept.sum()) < depth0.numel()  # some points outside: entries no run covers
    for trial in range(3):
        d, f = depth0.clone().requires_grad_(), feat0.clone().requires_grad_()
        out = bev_pool(d, f, plan)
        g = torch.randn_like(out) * (trial + 1)
        poison = torch.full_like(depth0, float("nan"))
        del poison
        gd, gf = torch.autograd.grad(out, (d, f), g)
        assert torch.isfinite(gd).all() and torch.isfinite(gf).all()
        assert torch.count_nonzero(gd.reshape(-1)[~kept]) == 0
        d2, f2 = depth0.clone().requires_grad_(), feat0.clone().requires_grad_()
        ref = bev_pool_reference(d2, f2, geom, GRID)
        rd, rf = torch.autograd.grad(ref, (d2, f2), g)
        torch.testing.assert_close(gd, rd, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(gf, rf, rtol=1e-5, atol=1e-5)


def test_backward_too_large_for_one_launch_goes_through_the_ops_body(device, monkeypatch):
    """A plan whose backward would need more than 2**31-1 items in its first launch (two per run and one per depth
    entry) takes the custom op's body instead: the same gradients bit for bit. The limit is lowered here so that a
    small plan crosses it."""
    import importlib

    bp = importlib.import_module("dgbev_warp.ops.bev_pool")  # (the package's bev_pool attribute is the function)
    torch.manual_seed(2)
    depth0, feat0, geom = make_inputs((2, 2, 5, 3, 4), 8, device, "random")
    g = None
    grads = []
    for limit in (bp._MAX_ITEMS, 10):
        monkeypatch.setattr(bp, "_MAX_ITEMS", limit)
        plan = build_pool_plan(geom, GRID)
        d, f = depth0.clone().requires_grad_(), feat0.clone().requires_grad_()
        out = bev_pool(d, f, plan)
        g = torch.randn_like(out) if g is None else g
        grads.append(torch.autograd.grad(out, (d, f), g))
        prog = bp._program(plan, torch.float32, 8, depth0.device)
        assert prog.fused_bwd == (limit > 10) and (prog._bwd is not None) == (limit > 10)
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def test_plans_on_grids_built_alternately_use_their_own_bounds(device):
    """Plan builds keep each grid's bounds on the device between builds (no host-to-device copy per build): grids
    that differ only in one bound, built in turn, must each pool as the reference does on its own grid."""
    grids = [BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0)),
             BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-1.0, 3.0, 4.0)),  # z shifted: other points inside
             BEVGrid((-2.0, 6.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))]  # x shifted
    torch.manual_seed(9)
    depth, feat, geom = make_inputs((1, 2, 4, 3, 5), 4, device, "random")
    for _ in range(2):
        for grid in grids:
            got = bev_pool(depth, feat, build_pool_plan(geom, grid))
            torch.testing.assert_close(got.contiguous(), bev_pool_reference(depth, feat, geom, grid).contiguous(),
                                       rtol=1e-5, atol=1e-5)
