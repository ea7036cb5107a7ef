"""bev_pool_v2 (BEVDet/mmdet3d drop-in): vs bev_pool, vs a loop written from the mmdet3d semantics, bad input."""
import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2
from dgbev_warp.ops.pool_plan import build_pool_plan

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz=4, ny=6, nx=8


def loop_bev_pool_v2(depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts, interval_lengths):
    """Plain Python loops over intervals and points (mmdet3d semantics); returns [B, C, Z, Y, X] in float64."""
    B, Z, Y, X, C = bev_feat_shape
    out = torch.zeros(B * Z * Y * X, C, dtype=torch.float64)
    d = depth.detach().cpu().double().reshape(-1)
    f = feat.detach().cpu().double().reshape(-1, C)
    rd, rf, rb = ranks_depth.cpu().tolist(), ranks_feat.cpu().tolist(), ranks_bev.cpu().tolist()
    for s, n in zip(interval_starts.cpu().tolist(), interval_lengths.cpu().tolist()):
        for p in range(s, s + n):
            out[rb[p]] += d[rd[p]] * f[rf[p]]
    return out.view(B, Z, Y, X, C).permute(0, 4, 1, 2, 3)


def make_case(device, dtype=torch.float64, shape=(2, 2, 4, 3, 4), C=5):
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, device=device, dtype=dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device, dtype=dtype)
    lo = torch.tensor([-4.0, -3.0, -2.0], device=device)
    hi = torch.tensor([4.0, 3.0, 2.0], device=device)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device) * 1.4 - 0.2)
    plan = build_pool_plan(geom, GRID)
    shape5 = (B, GRID.nz, GRID.ny, GRID.nx, C)
    ranks = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, shape5, plan.interval_starts, plan.interval_lengths)
    return depth, feat, plan, ranks


def test_matches_loop_and_bev_pool(device):
    depth, feat, plan, ranks = make_case(device)
    out = bev_pool_v2(depth, feat, *ranks)
    B, Z, Y, X, C = ranks[3]
    assert out.shape == (B, C, Z, Y, X) and out.dtype == depth.dtype
    torch.testing.assert_close(out.cpu(), loop_bev_pool_v2(depth, feat, *ranks), rtol=1e-12, atol=1e-12)
    # bev_pool stacks z-major: torch.cat(out.unbind(2), 1) (the same sums, in another order: runs, then points)
    torch.testing.assert_close(bev_pool(depth, feat, plan), torch.cat(out.unbind(2), 1), rtol=1e-12, atol=1e-12)


def test_unsorted_feature_order_and_grads(device):
    # BEVDet-style ranks: points grouped by cell but with arbitrary depth/feature order inside
    depth, feat, plan, ranks = make_case(device)
    rd, rf, rb, shape5, s, l = ranks
    perm = torch.randperm(rd.numel(), device=device)
    key = rb.long()[perm] * rd.numel() + torch.arange(rd.numel(), device=device)
    order = perm[torch.argsort(key)]  # still grouped by rb, shuffled within cells
    rd, rf, rb = rd[order].contiguous(), rf[order].contiguous(), rb[order].contiguous()
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    out = bev_pool_v2(depth, feat, rd, rf, rb, shape5, s, l)
    ref = bev_pool(depth, feat, plan)
    torch.testing.assert_close(torch.cat(out.unbind(2), 1), ref, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(out)
    gd, gf = torch.autograd.grad(out, (depth, feat), g)
    rgd, rgf = torch.autograd.grad(ref, (depth, feat), torch.cat(g.unbind(2), 1))
    torch.testing.assert_close(gd, rgd, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gf, rgf, rtol=1e-12, atol=1e-12)


def test_gradcheck(device):
    depth, feat, plan, ranks = make_case(device, shape=(1, 2, 2, 2, 2), C=2)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d, f: bev_pool_v2(d, f, *ranks), (depth, feat))


def test_empty_and_deterministic(device):
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    e = torch.zeros(0, dtype=torch.int32, device=device)
    out = bev_pool_v2(depth, feat, e, e, e, ranks[3], e, e)
    assert out.shape == (2, 5, 4, 6, 8) and torch.count_nonzero(out) == 0
    assert torch.equal(bev_pool_v2(depth, feat, *ranks), bev_pool_v2(depth, feat, *ranks))


def _call(depth, feat, ranks, **over):
    names = ["ranks_depth", "ranks_feat", "ranks_bev", "bev_feat_shape", "interval_starts", "interval_lengths"]
    kw = dict(zip(names, ranks))
    kw.update(over)
    # check="sync": the call itself raises on CUDA too (the default defers the report to a later call there)
    return bev_pool_v2(depth, feat, kw["ranks_depth"], kw["ranks_feat"], kw["ranks_bev"], kw["bev_feat_shape"],
                       kw["interval_starts"], kw["interval_lengths"], check="sync")


def test_bad_inputs(device):
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    bad = lambda t, i, v: torch.cat([t[:i], torch.tensor([v], dtype=t.dtype, device=device), t[i + 1:]])  # noqa: E731
    cases = [
        (ValueError, "ranks_depth", dict(ranks_depth=bad(rd, 0, depth.numel()))),
        (ValueError, "ranks_depth", dict(ranks_depth=bad(rd, 1, -1))),
        (ValueError, "ranks_feat", dict(ranks_feat=bad(rf, 0, feat.numel() // 5))),
        (ValueError, "ranks_bev", dict(ranks_bev=bad(rb, 2, 2 * 4 * 6 * 8))),
        (ValueError, "ranks_bev", dict(ranks_bev=bad(rb, 0, -3))),
        (ValueError, "interval_starts", dict(interval_lengths=bad(l, l.numel() - 1, int(l[-1]) + 1))),
        (ValueError, "interval_starts", dict(interval_starts=bad(s, 0, -1))),
        (ValueError, "interval_lengths", dict(interval_lengths=bad(l, 0, 0))),
        (ValueError, "interval_lengths", dict(interval_lengths=l[:-1])),
        (ValueError, "ranks_depth, ranks_feat", dict(ranks_feat=rf[:-1])),
        (TypeError, "ranks_bev", dict(ranks_bev=rb.float())),
        (TypeError, "interval_starts", dict(interval_starts=s.float())),
        (TypeError, "ranks_depth", dict(ranks_depth=rd.short())),
        (ValueError, "ranks_feat", dict(ranks_feat=rf.view(1, -1))),
        # int64 values that int32 would wrap into range are refused before any conversion
        (ValueError, "ranks_depth", dict(ranks_depth=bad(rd.long(), 0, 2**32 + 1))),
        (ValueError, "bev_feat_shape", dict(bev_feat_shape=shape5[:4])),
        (ValueError, "C=", dict(bev_feat_shape=shape5[:4] + (6,))),
        (ValueError, "ranks_bev", dict(bev_feat_shape=(1,) + shape5[1:])),  # cells now out of range
        (TypeError, r"bev_feat_shape must be a sequence of 5 ints \(B, Z, Y, X, C\)", dict(bev_feat_shape=None)),
        # integers only: a float is not truncated (5.7 -> 5 would give a shape that silently fits), bools refused
        (TypeError, "bev_feat_shape", dict(bev_feat_shape=shape5[:4] + (5.7,))),
        (TypeError, "bev_feat_shape", dict(bev_feat_shape=(2.0,) + shape5[1:])),
        (TypeError, "bev_feat_shape", dict(bev_feat_shape=(True,) + shape5[1:])),
        (TypeError, "bev_feat_shape", dict(bev_feat_shape=(torch.tensor(True),) + shape5[1:])),
    ]
    for exc, msg, over in cases:
        with pytest.raises(exc, match=msg):
            _call(depth, feat, ranks, **over)
    # integer types other than int are fine: 0-d int tensors, torch.Size
    B, Z, Y, X, C = shape5
    want = _call(depth, feat, ranks)
    assert torch.equal(_call(depth, feat, ranks, bev_feat_shape=(torch.tensor(B),) + shape5[1:]), want)
    assert torch.equal(_call(depth, feat, ranks, bev_feat_shape=torch.Size(shape5)), want)
    with pytest.raises(TypeError, match="depth"):
        _call(depth.long(), feat, ranks)
    with pytest.raises(TypeError, match="feat"):
        _call(depth, feat.int(), ranks)
    if device.type == "cuda":
        with pytest.raises(ValueError, match="device"):
            _call(depth, feat, ranks, ranks_bev=rb.cpu())
        with pytest.raises(ValueError, match="feat"):
            _call(depth, feat.cpu(), ranks)


def test_inconsistent_intervals_rejected(device):
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    # merge the first two intervals: the merged interval mixes two cells
    ms = torch.cat([s[:1], s[2:]])
    ml = torch.cat([l[:1] + l[1:2], l[2:]])
    with pytest.raises(ValueError, match="constant within each interval"):
        _call(depth, feat, ranks, interval_starts=ms, interval_lengths=ml)
    # drop the last interval: points not covered
    with pytest.raises(ValueError, match="partition"):
        _call(depth, feat, ranks, interval_starts=s[:-1].contiguous(), interval_lengths=l[:-1].contiguous())
    # one cell split into two intervals
    i = int(torch.nonzero(l > 1)[0])
    ss = torch.cat([s[:i + 1], s[i:i + 1] + 1, s[i + 1:]])
    sl = torch.cat([l[:i], torch.ones_like(l[:1]), l[i:i + 1] - 1, l[i + 1:]])
    with pytest.raises(ValueError, match="more than one interval"):
        _call(depth, feat, ranks, interval_starts=ss, interval_lengths=sl)
    # a repeated depth rank: both points' products in the forward, the sum of their gradients in the backward
    rd2 = rd.clone()
    rd2[1] = rd2[0]
    d = depth.detach().double().requires_grad_(True)
    f = feat.detach().double().requires_grad_(True)
    out = _call(d, f, ranks, ranks_depth=rd2)
    torch.testing.assert_close(out.cpu(), loop_bev_pool_v2(d, f, rd2, rf, rb, shape5, s, l))
    assert torch.autograd.gradcheck(lambda d, f: _call(d, f, ranks, ranks_depth=rd2), (d, f))


@pytest.mark.parametrize("C", [4, 5])
def test_a_cell_split_into_two_intervals_is_nan_from_each_of_them(device, C):
    """Both intervals of a split cell write that cell, and CUDA orders neither write: the first must write NaN too,
    not only the second (which raises the flag). The threads of the intervals up to the first are launched without
    the second's, so the cell holds what the first wrote."""
    import warp as wp

    from dgbev_warp.kernels import bev_pool as K
    from dgbev_warp.warp_runtime import init, to_warp, warp_device

    depth, feat, ranks = make_dense_case(device, C)
    rd, rf, rb, (B, Z, Y, X, _), s, l = ranks
    i = int(torch.nonzero(l > 1)[0])
    cell = int(rb[s[i]])
    ss = torch.cat([s[:i + 1], s[i:i + 1] + 1, s[i + 1:]]).contiguous()  # interval i split after its first point
    sl = torch.cat([l[:i], torch.ones_like(l[:1]), l[i:i + 1] - 1, l[i + 1:]]).contiguous()
    n_cells = B * Z * Y * X
    v4 = C % 4 == 0
    per = C // 4 if v4 else C
    kernel = K.v2_fwd_vec4_kernel if v4 else K.v2_fwd_kernel
    rows = (lambda x: to_warp(x.reshape(-1, 4), wp.vec4f)) if v4 else (lambda x: to_warp(x.reshape(-1)))
    init()
    for suspect in (0, 1):  # the sums after a passed point check, and every point checked
        flags = torch.zeros(K.V2_FLAGS, dtype=torch.int32, device=device)
        flags[K.V2_SUSPECT] = suspect
        out = torch.zeros(n_cells, C, device=device)
        wp.launch(kernel, dim=(i + 1) * per, device=warp_device(device), inputs=[  # intervals 0 .. i only
            to_warp(depth.reshape(-1)), rows(feat), to_warp(rd), to_warp(rf), to_warp(rb), to_warp(ss), to_warp(sl),
            depth.numel(), feat.numel() // C, n_cells, per, to_warp(flags), rows(out)])
        if device.type == "cuda":
            torch.cuda.synchronize()
        assert flags[:K.V2_SUSPECT].tolist() == [0] * K.V2_SUSPECT  # (the flag is the second interval's to raise)
        assert torch.isnan(out[cell]).all(), suspect
        assert not torch.isnan(out[torch.arange(n_cells, device=device) != cell]).any()


def test_bad_values_are_flagged_without_a_host_read_and_reported(device):
    """The default (deferred) check on CUDA: the bad call returns NaN in the cells concerned and the error comes at
    the next call or at check_bev_pool_v2(); on the CPU at once. check="sync" raises in the call itself."""
    from dgbev_warp.ops.bev_pool_v2 import BevPoolV2IndexError, check_bev_pool_v2

    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    rd_bad = rd.clone()
    rd_bad[0] = depth.numel() + 7
    for check in ("sync", "deferred"):
        # the message says which call: this one (the CPU, check="sync"), or an earlier one on CUDA (deferred)
        with pytest.raises(BevPoolV2IndexError,
                           match=r"^bev_pool_v2 \((this call|an earlier call on cuda:\d+)\): ranks_depth must lie"):
            out = bev_pool_v2(depth, feat, rd_bad, rf, rb, shape5, s, l, check=check)
            assert device.type == "cuda" and check == "deferred"  # only there does the call return
            cell = int(rb[0])
            B, Z, Y, X, C = shape5
            assert torch.isnan(out.permute(0, 2, 3, 4, 1).reshape(-1, C)[cell]).all()  # the bad interval's cell
            assert not torch.isnan(out).all()  # the others are summed
            check_bev_pool_v2(device)
        good = bev_pool_v2(depth, feat, *ranks)  # the report is cleared: later calls are fine
        torch.testing.assert_close(good.cpu(), loop_bev_pool_v2(depth, feat, *ranks).float())
    with pytest.raises(ValueError, match="check must be one of"):
        bev_pool_v2(depth, feat, *ranks, check="none")


def test_takes_what_bevdet_passes(device):
    """BEVDet's voxel_pooling_v2 passes feat.permute(0, 1, 3, 4, 2) (non-contiguous), features of the autocast dtype
    with float32 depth, and int64 or int32 ranks; its op casts to float32 and int32 itself and returns float32."""
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    want = loop_bev_pool_v2(depth, feat, *ranks).float()  # [B, C, Z, Y, X]
    feat_nchw = feat.permute(0, 1, 4, 2, 3).contiguous()  # [B, N, C, fH, fW], BEVDet's image features
    passed = feat_nchw.permute(0, 1, 3, 4, 2)  # what voxel_pooling_v2 passes: [B, N, fH, fW, C], not contiguous
    assert not passed.is_contiguous()
    depth_strided = depth.transpose(3, 4).contiguous().transpose(3, 4)  # the same values, other strides
    longs = tuple(t.long() for t in (rd, rf, rb)) + (shape5, s.long(), l.long())
    for d, f, r, tol in ((depth, passed, ranks, 1e-6), (depth_strided, passed, longs, 1e-6),
                         (depth, passed.half(), ranks, 2e-3), (depth.half(), passed.half(), longs, 2e-3),
                         (depth, passed.bfloat16(), ranks, 2e-2), (depth.double(), passed, ranks, 1e-6)):
        out = _call(d, f, r)
        assert out.dtype == torch.float32 and out.is_contiguous(), (d.dtype, f.dtype)
        ref = loop_bev_pool_v2(d, f, *ranks).float()
        torch.testing.assert_close(out.cpu(), ref, rtol=tol, atol=tol)
        if tol == 1e-6:
            torch.testing.assert_close(out.cpu(), want, rtol=1e-5, atol=1e-5)
    # gradients come back in each input's dtype, equal to the float32 gradients
    d16 = depth.half().requires_grad_(True)
    f32 = passed.detach().clone().requires_grad_(True)
    g = torch.randn(shape5[0], shape5[4], *shape5[1:4], device=device)
    gd, gf = torch.autograd.grad(_call(d16, f32, longs), (d16, f32), g)
    assert gd.dtype == torch.float16 and gf.dtype == torch.float32 and gf.shape == passed.shape
    d32 = d16.detach().float().requires_grad_(True)
    rgd, rgf = torch.autograd.grad(_call(d32, f32, ranks), (d32, f32), g)
    torch.testing.assert_close(gd.float(), rgd, rtol=2e-3, atol=2e-3)
    torch.testing.assert_close(gf, rgf, rtol=1e-6, atol=1e-6)


def test_plan_from_bevdet_is_the_same_pooling(device):
    from dgbev_warp.ops.bev_pool import plan_from_bevdet

    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    fast = plan_from_bevdet(depth.shape, rd.long(), rf.long(), rb.long(), shape5, s.long(), l.long())
    out = bev_pool_v2(depth, feat, *ranks)  # [B, C, Z, Y, X]
    torch.testing.assert_close(bev_pool(depth, feat, fast), torch.cat(out.unbind(2), 1), rtol=1e-6, atol=1e-6)
    wrong = plan_from_bevdet((2, 2, 4, 3, 2), rd, rf, rb, shape5, s, l)  # not the depth these arrays index
    with pytest.raises(ValueError, match="ranks_depth|ranks_feat|input_shape"):
        bev_pool(depth[..., :2].contiguous(), feat[..., :2, :].contiguous(), wrong)


def test_opcheck_v2_custom_ops(device):
    """The drop-in's custom ops (what torch.compile and fake tensors get) pass opcheck, forward and backward."""
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32, shape=(1, 2, 3, 2, 3), C=4)
    rd, rf, rb, shape5, s, l = ranks
    B, Z, Y, X, C = shape5
    args = (depth.requires_grad_(True), feat.requires_grad_(True), rd, rf, rb, s, l, B * Z * Y * X)
    torch.library.opcheck(torch.ops.dgbev_warp.bev_pool_v2_fwd.default, args)
    grad = torch.randn(B * Z * Y * X, C, device=device)
    torch.library.opcheck(torch.ops.dgbev_warp.bev_pool_v2_bwd.default,
                          (grad, depth.detach(), feat.detach(), rd, rf, rb, True, True))


def test_v2_compiled_matches_eager(device):
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    d = depth.clone().requires_grad_(True)
    f = feat.clone().requires_grad_(True)
    compiled = torch.compile(lambda a, b: bev_pool_v2(a, b, *ranks), backend="aot_eager", fullgraph=False)
    out_c = compiled(d, f)
    out_e = bev_pool_v2(depth, feat, *ranks)
    torch.testing.assert_close(out_c, out_e, rtol=0, atol=0)
    g = torch.randn_like(out_c)
    gd, gf = torch.autograd.grad(out_c, (d, f), g)
    d2, f2 = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    rgd, rgf = torch.autograd.grad(bev_pool_v2(d2, f2, *ranks), (d2, f2), g)
    torch.testing.assert_close(gd, rgd, rtol=0, atol=0)
    torch.testing.assert_close(gf, rgf, rtol=0, atol=0)


def test_plan_from_bevdet_refuses_int64_values_that_int32_would_wrap(device):
    """-(2**32) + 5 and 2**32 + 5 wrap to the valid int32 value 5: they must be refused, naming the array."""
    from dgbev_warp.ops.bev_pool import plan_from_bevdet

    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    rd, rf, rb, shape5, s, l = ranks
    for wrapped in (-(2**32) + 5, 2**32 + 5):
        assert torch.tensor([wrapped]).to(torch.int32).item() in range(0, depth.numel())  # what a plain cast gives
        bad = rd.long().clone()
        bad[0] = wrapped
        fast = plan_from_bevdet(depth.shape, bad, rf.long(), rb.long(), shape5, s.long(), l.long())
        with pytest.raises(ValueError, match="plan.ranks_depth must lie in"):
            bev_pool(depth, feat, fast)


def make_dense_case(device, C, shape=(2, 2, 9, 3, 4)):
    """Like make_case, with the points in a few cells (intervals of tens of points)."""
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, device=device)
    feat = torch.randn(B, N, fH, fW, C, device=device)
    geom = (torch.rand(B, N, D, fH, fW, 3, device=device) * 2 - 1) * torch.tensor([1.9, 1.9, 1.9], device=device)
    plan = build_pool_plan(geom, GRID)
    shape5 = (B, GRID.nz, GRID.ny, GRID.nx, C)
    return depth, feat, (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, shape5, plan.interval_starts,
                         plan.interval_lengths)


def index_add_bev_pool_v2(depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape):
    """The op as torch index ops (differentiable; a reference independent of the kernels): [B, C, Z, Y, X]."""
    B, Z, Y, X, C = bev_feat_shape
    terms = depth.reshape(-1)[ranks_depth.long()][:, None] * feat.reshape(-1, C)[ranks_feat.long()]  # [P, C]
    out = torch.zeros(B * Z * Y * X, C, dtype=terms.dtype, device=terms.device).index_add(0, ranks_bev.long(), terms)
    return out.view(B, Z, Y, X, C).permute(0, 4, 1, 2, 3)


@pytest.mark.parametrize("C", [4, 12, 5])
def test_float32_forward_and_backward_match_index_add(device, C):
    """float32 with C % 4 == 0 runs the four-channel kernels, C = 5 the one-channel ones; intervals of many points
    (nine depth bins) run the four-point trips of the forward."""
    depth, feat, ranks = make_dense_case(device, C)
    assert int(ranks[5].min()) < 4 and int(ranks[5].max()) >= 8
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = bev_pool_v2(d, f, *ranks)
    d64, f64 = depth.double().requires_grad_(True), feat.double().requires_grad_(True)
    ref = index_add_bev_pool_v2(d64, f64, *ranks[:4])
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(out)
    gd, gf = torch.autograd.grad(out, (d, f), g)
    rd64, rf64 = torch.autograd.grad(ref, (d64, f64), g.double())
    torch.testing.assert_close(gd.double(), rd64, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gf.double(), rf64, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("C", [4, 5])
def test_a_cell_change_inside_an_interval_nans_every_channel_of_that_cell(device, C):
    from dgbev_warp.kernels.bev_pool import V2_FLAGS
    from dgbev_warp.ops.bev_pool_v2 import _fwd_impl

    depth, feat, ranks = make_dense_case(device, C)
    rd, rf, rb, (B, Z, Y, X, _), s, l = ranks
    i = int(torch.nonzero(l >= 6)[0])
    start, n = int(s[i]), int(l[i])
    cell = int(rb[start])
    rb2 = rb.clone()
    rb2[start + n - 2] = cell + 1 if cell + 1 < B * Z * Y * X else cell - 1  # inside the interval, not at its ends
    flags = torch.zeros(V2_FLAGS, dtype=torch.int32, device=device)
    out = _fwd_impl(depth, feat, rd, rf, rb2, s, l, B * Z * Y * X, flags)  # [cells, C]
    assert flags.tolist() == [0, 0, 0, 1, 0, 0, 0, 1]  # (ranks_bev decreases after the changed point: suspect)
    assert torch.isnan(out[cell]).all()
    want = index_add_bev_pool_v2(depth.double(), feat.double(), rd, rf, rb, ranks[3])
    want = want.permute(0, 2, 3, 4, 1).reshape(-1, C)
    others = torch.ones(out.shape[0], dtype=torch.bool, device=device)
    others[cell] = False
    torch.testing.assert_close(out[others].double(), want[others], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("C", [4, 8, 5])
def test_forward_without_point_checks_sums_as_the_checked_forward(device, C):
    """Valid arrays pass the point check and are summed without per-point checks; the same call with the point
    check's flag already raised sums every point checked. Both must give the same bits (and the index-add sums)."""
    from dgbev_warp.kernels.bev_pool import V2_FLAGS, V2_SUSPECT
    from dgbev_warp.ops.bev_pool_v2 import _fwd_impl

    depth, feat, ranks = make_dense_case(device, C)
    rd, rf, rb, (B, Z, Y, X, _), s, l = ranks
    fast_flags = torch.zeros(V2_FLAGS, dtype=torch.int32, device=device)
    fast = _fwd_impl(depth, feat, rd, rf, rb, s, l, B * Z * Y * X, fast_flags)
    assert fast_flags.tolist() == [0] * V2_FLAGS
    checked_flags = torch.zeros(V2_FLAGS, dtype=torch.int32, device=device)
    checked_flags[V2_SUSPECT] = 1
    checked = _fwd_impl(depth, feat, rd, rf, rb, s, l, B * Z * Y * X, checked_flags)
    assert checked_flags[:V2_SUSPECT].tolist() == [0] * V2_SUSPECT
    assert torch.equal(fast, checked)
    want = index_add_bev_pool_v2(depth.double(), feat.double(), rd, rf, rb, ranks[3]).permute(0, 2, 3, 4, 1)
    torch.testing.assert_close(fast.double(), want.reshape(-1, C), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("C", [4, 5])
def test_a_cell_change_at_an_intervals_last_point_that_keeps_the_order_is_found(device, C):
    """The last point of an interval moved to the next cell, which no interval holds: ranks_bev stays non-decreasing
    and in range, so the point check passes and the forward sums without per-point checks; it must still find the
    interval not constant (its first and last cells differ), NaN that cell and raise the flag."""
    from dgbev_warp.kernels.bev_pool import V2_FLAGS
    from dgbev_warp.ops.bev_pool_v2 import BevPoolV2IndexError, _fwd_impl

    torch.manual_seed(5)
    depth, feat, ranks = make_dense_case(device, C)
    rd, rf, rb, (B, Z, Y, X, _), s, l = ranks
    cells = rb[s.long()]  # [M], increasing
    following = torch.cat([cells[1:], cells.new_tensor([B * Z * Y * X])])  # the next interval's cell (or the end)
    room = torch.nonzero((l >= 2) & (following >= cells + 2)).flatten()
    assert room.numel(), "the case needs an interval of two points followed by an empty cell"
    j = int(room[0])
    cell = int(cells[j])
    rb2 = rb.clone()
    rb2[int(s[j]) + int(l[j]) - 1] = cell + 1
    flags = torch.zeros(V2_FLAGS, dtype=torch.int32, device=device)
    out = _fwd_impl(depth, feat, rd, rf, rb2, s, l, B * Z * Y * X, flags)
    assert flags.tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
    assert torch.isnan(out[cell]).all() and not torch.isnan(out[cell + 1]).any()
    with pytest.raises(BevPoolV2IndexError, match="constant within each interval"):
        bev_pool_v2(depth, feat, rd, rf, rb2, ranks[3], s, l, check="sync")


def test_empty_depth_or_feat_with_ranks_is_refused(device):
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32, C=4)
    with pytest.raises(ValueError, match="depth is empty"):
        bev_pool_v2(depth.new_zeros(0), feat, *ranks)
    with pytest.raises(ValueError, match="feat is empty"):
        bev_pool_v2(depth, feat.new_zeros(0, 4), *ranks)


@pytest.mark.parametrize("dtype,C", [(torch.float32, 8), (torch.float32, 5), (torch.float64, 4)])
def test_feature_gradient_is_zero_for_rows_no_point_reads(device, dtype, C):
    """The feature gradient is written row by row without a fill first: a feature row that no point reads (all of
    its depth bins outside the grid) must come back exactly zero however its memory was used before. The memory of a
    NaN-filled tensor of the gradient's size is freed just before each backward."""
    torch.manual_seed(11)
    depth0, feat0, plan, ranks = make_case(device, dtype, shape=(1, 2, 2, 3, 4), C=C)
    B, N, D, fH, fW = depth0.shape
    read = torch.zeros(B * N * fH * fW, dtype=torch.bool, device=device)
    read[plan.ranks_feat.long()] = True
    assert 0 < int(read.sum()) < read.numel(), "the case needs rows read and rows not read"
    for trial in range(3):
        d, f = depth0.clone().requires_grad_(), feat0.clone().requires_grad_()
        out = bev_pool_v2(d, f, *ranks)
        g = torch.randn_like(out) * (trial + 1)
        poison = torch.full_like(feat0, float("nan"))
        del poison
        gd, gf = torch.autograd.grad(out, (d, f), g)
        rows = gf.reshape(-1, C)
        assert torch.isfinite(rows).all()
        assert torch.count_nonzero(rows[~read]) == 0
        # by hand, per point p: grad_feat[rf] += depth[rd] * g[rb], grad_depth[rd] += <feat[rf], g[rb]> (float64)
        gc = g.double().permute(0, 2, 3, 4, 1).reshape(-1, C)  # [cells, C]
        rd_, rf_, rb_ = (plan.ranks_depth.long(), plan.ranks_feat.long(), plan.ranks_bev.long())
        dd, ff = depth0.double().reshape(-1), feat0.double().reshape(-1, C)
        want_f = torch.zeros_like(ff).index_add_(0, rf_, dd[rd_, None] * gc[rb_])
        want_d = torch.zeros_like(dd).index_add_(0, rd_, (ff[rf_] * gc[rb_]).sum(1))
        torch.testing.assert_close(rows.double(), want_f, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(gd.double().reshape(-1), want_d, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------ the forward's two paths agree on every input
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_N_CELLS, _N_DEPTH, _N_ROWS = 12, 30, 6
_MUTATIONS = ("none", "cell", "inner_cell", "cell_swap", "depth", "feat", "start", "length", "drop")


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(st.integers(0, _N_CELLS - 1), min_size=1, max_size=40), st.sampled_from((4, 5)),
       st.sampled_from(_MUTATIONS), st.integers(0, 10**6), st.integers(-3, _N_CELLS + 2))
def test_forward_paths_agree_on_valid_and_broken_arrays(cells, C, mutation, seed, value):
    """For any arrays (BEVDet's, or one of them broken in one place) the op's forward (the point check, then sums
    without per-point checks where it passes) and the forward that checks every point as it sums give the same cells,
    NaN cells and flags: the point check may only choose the path, never change the result."""
    from dgbev_warp.kernels.bev_pool import V2_FLAGS, V2_SUSPECT
    from dgbev_warp.ops.bev_pool_v2 import _fwd_impl

    g = torch.Generator().manual_seed(seed)
    rb = torch.tensor(sorted(cells), dtype=torch.int32)
    P = rb.numel()
    rd = torch.randint(0, _N_DEPTH, (P,), generator=g, dtype=torch.int32)
    rf = torch.randint(0, _N_ROWS, (P,), generator=g, dtype=torch.int32)
    new = torch.ones(P, dtype=torch.bool)
    new[1:] = rb[1:] != rb[:-1]
    starts = torch.nonzero(new).flatten().int()
    lengths = torch.diff(torch.cat([starts, torch.tensor([P], dtype=torch.int32)])).int()
    p = int(torch.randint(0, P, (1,), generator=g))
    i = int(torch.randint(0, starts.numel(), (1,), generator=g))
    if mutation == "cell":
        rb[p] = value
    elif mutation == "inner_cell" and int(lengths.max()) >= 3:  # a point strictly inside an interval
        j = int(torch.nonzero(lengths >= 3)[0])
        rb[int(starts[j]) + 1] = value
    elif mutation == "cell_swap" and P > 1:
        q = int(torch.randint(0, P, (1,), generator=g))
        rb[p], rb[q] = int(rb[q]), int(rb[p])
    elif mutation == "depth":
        rd[p] = value * 3  # in or out of [0, 30)
    elif mutation == "feat":
        rf[p] = value - 3  # in or out of [0, 6)
    elif mutation == "start":
        starts[i] += 1 if value % 2 else -1
    elif mutation == "length":
        lengths[i] += 1 if value % 2 else -1
    elif mutation == "drop" and starts.numel() > 1:
        keep = torch.arange(starts.numel()) != i
        starts, lengths = starts[keep].contiguous(), lengths[keep].contiguous()
    depth = torch.rand(_N_DEPTH, generator=g)
    feat = torch.randn(_N_ROWS, C, generator=g)
    op_flags = torch.zeros(V2_FLAGS, dtype=torch.int32)
    op = _fwd_impl(depth, feat, rd, rf, rb, starts, lengths, _N_CELLS, op_flags)
    checked_flags = torch.zeros(V2_FLAGS, dtype=torch.int32)
    checked_flags[V2_SUSPECT] = 1
    checked = _fwd_impl(depth, feat, rd, rf, rb, starts, lengths, _N_CELLS, checked_flags)
    assert op_flags[:V2_SUSPECT].tolist() == checked_flags[:V2_SUSPECT].tolist()
    assert torch.equal(torch.isnan(op), torch.isnan(checked))
    assert torch.equal(op.nan_to_num(0.0), checked.nan_to_num(0.0))
    if mutation == "none":
        assert op_flags.tolist() == [0] * V2_FLAGS


class _Tagged(torch.Tensor):
    """A tensor subclass (no behaviour of its own): what a user's wrapper type looks like to the ops."""


def test_a_tensor_subclass_in_either_input_goes_through_the_custom_op(device):
    # A subclass input is not a plain tensor: the op runs as its custom op (torch's dispatch, which keeps the
    # subclass in the output, as torch's own ops do) and gives the plain call's values, for either input.
    depth, feat, plan, ranks = make_case(device, dtype=torch.float32)
    want_v2, want_plan = bev_pool_v2(depth, feat, *ranks), bev_pool(depth, feat, plan)
    for d, f in ((depth.as_subclass(_Tagged), feat), (depth, feat.as_subclass(_Tagged))):
        out = bev_pool_v2(d, f, *ranks)
        assert type(out) is _Tagged
        assert torch.equal(out.as_subclass(torch.Tensor), want_v2)
        out = bev_pool(d, f, plan)
        assert type(out) is _Tagged
        assert torch.equal(out.as_subclass(torch.Tensor), want_plan)
