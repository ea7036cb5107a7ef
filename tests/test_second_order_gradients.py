"""Second-order gradients through the Warp ops. Their Warp backwards are first-order only, so a gradient of their
gradient must be refused with an error that names the op, never returned without the op's part. The property, for
every op and call path (eager, and the custom op that a tensor subclass takes): a second-order gradient either
raises or equals the torch reference's. The references' own second-order gradients pass torch's gradgradcheck (what
the error message recommends), and a backward run with ``create_graph=True`` still gives the plain first-order
gradients and keeps the second-order gradients of everything else."""
import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2, build_frustum_plan
from dgbev_warp.ops.frustum import frustum_points
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.ops.warp_perspective import warp_perspective
from test_frustum import bins, random_cameras

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 4.0))  # nz = 1, ny = 6, nx = 8


class _Tagged(torch.Tensor):
    """A tensor subclass with no behaviour of its own: the ops then run as their custom ops."""


def _pool_case(device, plan_kind: str, seed: int = 0):
    g = torch.Generator(device=device).manual_seed(seed)
    B, N, D, fH, fW, C = 1, 2, 3, 2, 3, 4
    lo = torch.tensor([-4.0, -3.0, -2.0], device=device, dtype=torch.float64)
    hi = -lo
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device, generator=g, dtype=torch.float64) * 1.2
                             - 0.1)
    depth = torch.rand(B, N, D, fH, fW, device=device, generator=g, dtype=torch.float64)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=g, dtype=torch.float64)
    plan = build_frustum_plan(geom, GRID) if plan_kind == "frustum" else build_pool_plan(geom, GRID)
    return depth, feat, plan


def _second_order(op, depth, feat):
    """The gradient w.r.t. depth and feat of the sum of the first-order gradients of a loss with the op's output
    squared and a second-order part of its own (cubes of the inputs)."""
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    loss = op(d, f).pow(2).sum() + d.pow(3).sum() + f.pow(3).sum()
    gd, gf = torch.autograd.grad(loss, (d, f), create_graph=True)
    return torch.autograd.grad(gd.sum() + gf.sum(), (d, f))


def _pool_ops(device, plan_kind):
    depth, feat, plan = _pool_case(device, plan_kind)
    warp = lambda d, f: bev_pool(d, f, plan)  # noqa: E731
    ref = lambda d, f: bev_pool(d, f, plan, backend="torch")  # noqa: E731
    return depth, feat, warp, ref


def _v2_ops(device):
    depth, feat, plan = _pool_case(device, "pool")
    B, nz, ny, nx = plan.bev_shape
    arrays = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (B, nz, ny, nx, feat.shape[-1]),
              plan.interval_starts, plan.interval_lengths)
    warp = lambda d, f: bev_pool_v2(d, f, *arrays)  # noqa: E731
    return depth, feat, warp, None


@pytest.mark.parametrize("path", ["eager", "custom_op"])
@pytest.mark.parametrize("which", ["pool_plan", "frustum_plan", "bev_pool_v2"])
def test_a_second_order_gradient_through_a_warp_pooling_op_is_refused_naming_it(device, which, path):
    depth, feat, warp, _ = _v2_ops(device) if which == "bev_pool_v2" else _pool_ops(device, which.split("_")[0])
    if path == "custom_op":
        depth = depth.as_subclass(_Tagged)
    name = "bev_pool_v2" if which == "bev_pool_v2" else "bev_pool"
    # eager: this op's own message; the custom op: torch's, which names the op's backward custom op
    inner = {"pool_plan": "bev_pool_bwd", "frustum_plan": "frustum_pool_bwd", "bev_pool_v2": "bev_pool_v2_bwd"}[which]
    match = rf"{name}: its Warp backward is first-order only" if path == "eager" else rf"dgbev_warp\.{inner}\b"
    with pytest.raises(RuntimeError, match=match):
        _second_order(warp, depth, feat)


@pytest.mark.parametrize("which", ["pool_plan", "frustum_plan"])
def test_the_references_second_order_gradients_pass_gradgradcheck(device, which):
    depth, feat, _, ref = _pool_ops(device, which.split("_")[0])
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    assert torch.autograd.gradgradcheck(ref, (d, f))


@pytest.mark.parametrize("which", ["pool_plan", "frustum_plan", "bev_pool_v2"])
def test_create_graph_keeps_first_order_gradients_and_other_second_order_ones(device, which):
    depth, feat, warp, _ = _v2_ops(device) if which == "bev_pool_v2" else _pool_ops(device, which.split("_")[0])
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = warp(d, f)
    grad_out = torch.randn_like(out)
    plain = torch.autograd.grad(out, (d, f), grad_out, retain_graph=True)
    w = torch.rand(5, device=device, dtype=torch.float64, requires_grad=True)  # a parameter outside the op
    loss = (out * grad_out).sum() + w.pow(3).sum()
    gd, gf, gw = torch.autograd.grad(loss, (d, f, w), create_graph=True)
    assert torch.equal(gd.detach(), plain[0]) and torch.equal(gf.detach(), plain[1])
    (hw,) = torch.autograd.grad(gw.sum(), w)  # the second order of w alone: 6 w, the op not reached
    torch.testing.assert_close(hw, 6 * w.detach(), rtol=0, atol=0)
    # and the first-order gradients of the wrapped ones are usable as values (e.g. a gradient norm to log)
    assert torch.isfinite(gd.detach().norm() + gf.detach().norm())


def test_second_order_through_the_frustum_and_the_image_warp_is_refused(device):
    B, N, D, fH, fW, stride = 1, 2, 3, 2, 3, 4
    K, E, A, bev, scale = random_cameras(B, N, device=device)
    Ek = E.clone().requires_grad_(True)
    pts = frustum_points(K, Ek, A, bev, (fH, fW), stride, bins(D, torch.float64, device), scale)
    (gE,) = torch.autograd.grad(pts.pow(2).sum(), Ek, create_graph=True)
    with pytest.raises(RuntimeError, match=r"dgbev_warp.*frustum"):
        torch.autograd.grad(gE.sum(), Ek)

    img = torch.rand(1, 2, 6, 7, device=device, dtype=torch.float64, requires_grad=True)
    hom = torch.eye(3, device=device, dtype=torch.float64)[None].clone()
    hom[0, 0, 2] = 0.5
    (gi,) = torch.autograd.grad(warp_perspective(img, hom, (6, 7)).pow(2).sum(), img, create_graph=True)
    with pytest.raises(RuntimeError, match=r"dgbev_warp.*warp_perspective"):
        torch.autograd.grad(gi.sum(), img)
