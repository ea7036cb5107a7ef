"""Forward-mode AD and ``torch.func`` transforms at the Warp ops. The oracle is torch's own forward AD / vmap through
the pure-torch references (``backend="torch"``). Property: a Warp op either gives the reference's tangent or batch,
or raises an error naming the op and the argument; it never drops a tangent (what a custom op without a forward rule
does without a word) or hands a kernel a tensor without memory."""
import pytest
import torch
import torch.autograd.forward_ad as fwAD

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2, build_frustum_plan
from dgbev_warp.ops.frustum import frustum_points
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.ops.warp_perspective import warp_perspective
from test_frustum import bins, random_cameras

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz = 4: the z-stacked layout too


def _case(device, plan_kind, dtype=torch.float64):
    g = torch.Generator(device=device).manual_seed(1)
    B, N, D, fH, fW, C = 2, 2, 3, 2, 3, 4
    lo = torch.tensor([-4.0, -3.0, -2.0], device=device, dtype=torch.float64)
    geom = lo - 2 * lo * (torch.rand(B, N, D, fH, fW, 3, device=device, generator=g, dtype=torch.float64) * 1.2 - 0.1)
    depth = torch.rand(B, N, D, fH, fW, device=device, generator=g, dtype=torch.float64).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=g, dtype=torch.float64).to(dtype)
    plan = build_frustum_plan(geom, GRID) if plan_kind == "frustum" else build_pool_plan(geom, GRID)
    return depth, feat, plan


def _ops(device, which):
    """(depth, feat, the Warp op, its torch reference) as functions of (depth, feat)."""
    depth, feat, plan = _case(device, "frustum" if which == "frustum_plan" else "pool")
    if which != "bev_pool_v2":
        return depth, feat, (lambda d, f: bev_pool(d, f, plan)), (lambda d, f: bev_pool(d, f, plan, backend="torch"))
    B, nz, ny, nx = plan.bev_shape
    C = feat.shape[-1]
    arrays = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (B, nz, ny, nx, C), plan.interval_starts,
              plan.interval_lengths)
    # BEVDet's [B, C, Z, Y, X] from the reference's z-major channel stack [B, Z*C, Y, X]
    ref = lambda d, f: bev_pool(d, f, plan, backend="torch").view(B, nz, C, ny, nx).transpose(1, 2)  # noqa: E731
    return depth, feat, (lambda d, f: bev_pool_v2(d, f, *arrays)), ref


WHICH = ["pool_plan", "frustum_plan", "bev_pool_v2"]


@pytest.mark.parametrize("tangent_of", ["depth", "feat", "both"])
@pytest.mark.parametrize("which", WHICH)
def test_pooling_tangents_are_the_references(device, which, tangent_of):
    depth, feat, op, ref = _ops(device, which)
    td = torch.randn_like(depth) if tangent_of in ("depth", "both") else torch.zeros_like(depth)
    tf = torch.randn_like(feat) if tangent_of in ("feat", "both") else torch.zeros_like(feat)
    want_out, want_t = torch.func.jvp(ref, (depth, feat), (td, tf))
    out, t = torch.func.jvp(op, (depth, feat), (td, tf))  # torch.func.jvp
    torch.testing.assert_close(out, want_out, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(t, want_t, rtol=1e-12, atol=1e-12)
    with fwAD.dual_level():  # the forward_ad API, a tangent on one input only
        d = fwAD.make_dual(depth, td) if tangent_of != "feat" else depth
        f = fwAD.make_dual(feat, tf) if tangent_of != "depth" else feat
        t2 = fwAD.unpack_dual(op(d, f)).tangent
    assert t2 is not None
    torch.testing.assert_close(t2, want_t, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("which", WHICH)
def test_pooling_under_vmap_is_the_per_sample_calls(device, which):
    depth, feat, op, _ = _ops(device, which)
    ds = torch.stack([depth, 2 * depth, depth.flip(-1)])  # [3, B, N, D, fH, fW]
    got = torch.func.vmap(lambda d: op(d, feat))(ds)
    want = torch.stack([op(d.contiguous(), feat) for d in ds])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_a_tangent_into_the_frustum_op_is_refused_naming_it(device):
    B, N, fH, fW, stride = 1, 2, 2, 3, 4
    K, E, A, bev, scale = random_cameras(B, N, device=device)
    db = bins(3, torch.float64, device)
    lift = lambda backend: (lambda e: frustum_points(K, e, A, bev, (fH, fW), stride, db, scale,  # noqa: E731
                                                    backend=backend))
    tE = torch.randn_like(E)
    _, want = torch.func.jvp(lift("torch"), (E,), (tE,))  # the reference has its tangent
    assert torch.count_nonzero(want) > 0
    with pytest.raises(RuntimeError, match=r"frustum_points: sensor2ego carries a forward-mode tangent"):
        torch.func.jvp(lift("warp"), (E,), (tE,))


def test_the_image_warp_has_the_references_image_tangent_and_refuses_a_homography_tangent(device):
    img = torch.rand(2, 3, 6, 7, device=device, dtype=torch.float64)
    hom = torch.eye(3, device=device, dtype=torch.float64).repeat(2, 1, 1)
    hom[:, 0, 2] = torch.tensor([0.5, -1.25])
    hom[1, 0, 1] = 0.1
    timg = torch.randn_like(img)
    for padding in ("zeros", "border"):
        ref = lambda i: warp_perspective(i, hom, (5, 8), padding, torch.float64, backend="torch")  # noqa: E731
        op = lambda i: warp_perspective(i, hom, (5, 8), padding, torch.float64)  # noqa: E731
        want_out, want_t = torch.func.jvp(ref, (img,), (timg,))
        out, t = torch.func.jvp(op, (img,), (timg,))
        torch.testing.assert_close(out, want_out, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(t, want_t, rtol=1e-9, atol=1e-9)
    with pytest.raises(RuntimeError, match=r"warp_perspective: homographies carries a forward-mode tangent"):
        torch.func.jvp(lambda h: warp_perspective(img, h, (5, 8), out_dtype=torch.float64), (hom,),
                       (torch.randn_like(hom),))


def test_the_image_warp_under_vmap_is_the_per_sample_calls(device):
    imgs = torch.rand(4, 2, 3, 6, 7, device=device)
    homs = torch.eye(3, device=device).repeat(4, 2, 1, 1)  # [4, 2, 3, 3]: a batch of homography stacks
    homs[:, :, 0, 2] = torch.arange(4.0, device=device)[:, None]
    homs[:, 1, 1, 0] = 0.05
    for backend in ("warp", "torch"):
        want = torch.stack([warp_perspective(i, h, (6, 7), backend=backend) for i, h in zip(imgs, homs)])
        got = torch.func.vmap(lambda i, h: warp_perspective(i, h, (6, 7), backend=backend))(imgs, homs)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_a_transformed_tensor_that_reaches_a_warp_launch_is_refused_naming_the_remedy(device):
    from dgbev_warp.warp_runtime import to_warp

    with pytest.raises(RuntimeError, match=r"torch\.func transform.*backend='torch'"):
        torch.func.vmap(to_warp)(torch.rand(3, 4, device=device))


@pytest.mark.parametrize("which", WHICH)
def test_func_grad_through_a_pooling_op_raises_or_is_the_references(device, which):
    # torch.func.grad reaches the custom op's autograd, which torch's functorch refuses today; whatever it does, it
    # must not return a gradient other than the reference's
    depth, feat, op, ref = _ops(device, which)
    want = torch.func.grad(lambda d: ref(d, feat).square().sum())(depth)
    try:
        got = torch.func.grad(lambda d: op(d, feat).square().sum())(depth)
    except RuntimeError as e:
        assert "functorch" in str(e) or "torch.func" in str(e) or "autograd" in str(e), e
    else:
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
