"""View transform: warp vs torch backends agree, gradients flow, the pooling plan is cached for fixed cameras."""
import math

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.view_transform import ViewTransform, depth_bin_values

GRID = BEVGrid((-16.0, 16.0, 1.0), (-16.0, 16.0, 1.0), (-5.0, 3.0, 8.0))
BINS = (1.0, 33.0, 2.0)


def rig(B=2, device="cpu"):
    """Front and back cameras (OpenCV → ego), 1600×900 originals resized ×0.11 and cropped to 176×64."""
    R = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    Rz = torch.tensor([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])
    E = torch.eye(4).repeat(2, 1, 1)
    E[0, :3, :3], E[1, :3, :3] = R, Rz @ R
    E[0, :3, 3], E[1, :3, 3] = torch.tensor([1.5, 0.0, 1.5]), torch.tensor([-1.0, 0.0, 1.5])
    K = torch.tensor([[1266.0, 0, 800], [0, 1266, 450], [0, 0, 1]]).repeat(2, 1, 1)
    A = torch.tensor([[0.11, 0, 0], [0, 0.11, -35], [0, 0, 1]]).repeat(2, 1, 1)
    ang = 0.3
    bev = torch.eye(4).repeat(B, 1, 1)
    bev[-1, :2, :2] = torch.tensor([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    exp = lambda t: t[None].repeat(B, *([1] * t.dim())).to(device)  # noqa: E731
    return exp(K), exp(E), exp(A), bev.to(device)


def test_depth_bin_values():
    assert depth_bin_values((2.0, 58.0, 0.5)).numel() == 112
    assert depth_bin_values(BINS).tolist() == [1.0 + 2 * i for i in range(16)]
    with pytest.raises(ValueError, match="depth_bins"):
        depth_bin_values((3.0, 1.0, 0.5))
    with pytest.raises(ValueError, match="backend"):
        ViewTransform(GRID, BINS, backend="numpy")


def test_warp_and_torch_backends_give_same_bev(device):
    K, E, A, bev_aug = rig(device=device)
    depth = torch.randn(2, 2, 16, 4, 11, device=device).softmax(2)
    ctx = torch.randn(2, 2, 4, 11, 8, device=device)
    scale = torch.tensor([[1.0, 0.8], [1.2, 1.0]], device=device)
    outs = {}
    for backend in ("warp", "torch"):
        vt = ViewTransform(GRID, BINS, backend=backend).to(device)
        d, c = depth.clone().requires_grad_(), ctx.clone().requires_grad_()
        bev = vt(d, c, K, E, A, bev_aug, depth_scale=scale)
        (bev * torch.arange(bev.numel(), device=device).view_as(bev).sin()).sum().backward()
        outs[backend] = (bev.detach(), d.grad, c.grad)
    assert outs["warp"][0].shape == (2, 8, 32, 32)
    assert outs["warp"][0].abs().sum() > 0  # some frustum points land in the grid
    for a, b in zip(outs["warp"], outs["torch"]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)


def test_bev_mass_matches_points_inside(device):
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="torch").to(device)
    depth = torch.ones(2, 2, 16, 4, 11, device=device)
    ctx = torch.ones(2, 2, 4, 11, 1, device=device)
    bev = vt(depth, ctx, K, E, A, bev_aug)
    pts = vt.geometry(K, E, A, bev_aug, (4, 11))  # [B, N, D, fH, fW, 3]
    inside = ((pts[..., 0] >= -16) & (pts[..., 0] < 16) & (pts[..., 1] >= -16) & (pts[..., 1] < 16) & (pts[..., 2] >= -5) & (pts[..., 2] < 3))
    assert torch.allclose(bev.sum((1, 2, 3)), inside.flatten(1).sum(1).float())
    # a point at the front camera's optical axis, 9 m ahead, lands in the cell of ego x = 1.5 + 9 (sample 0: no bev_aug)
    assert torch.allclose(pts[0, 0, 4, :, :, 0].mean(), torch.tensor(10.5, device=device), atol=1e-4)


def test_plan_cache(device):
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="torch").to(device)
    depth = torch.rand(2, 2, 16, 4, 11, device=device)
    ctx = torch.rand(2, 2, 4, 11, 3, device=device)
    b0 = vt(depth, ctx, K, E, A, bev_aug)
    assert vt.plan_builds == 1
    b1 = vt(depth, ctx, K.clone(), E.clone(), A.clone(), bev_aug.clone())  # same values, new tensors: reused
    assert vt.plan_builds == 1
    def same(x, y):
        if device.type == "cpu":
            assert torch.equal(x, y)
        else:  # the torch reference pool's index_add uses float atomics on CUDA: equal up to summation order
            torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)

    same(b0, b1)
    K2 = K.clone()
    K2[..., 0, 0] *= 1.1
    b2 = vt(depth, ctx, K2, E, A, bev_aug)  # changed values: rebuilt
    assert vt.plan_builds == 2 and not torch.equal(b1, b2)
    vt(depth, ctx, K, E, A, bev_aug)  # back to the first cameras: the cache holds one plan (K2's), so rebuilt
    assert vt.plan_builds == 3
    b3 = vt(depth, ctx, K2, E, A, bev_aug, fixed_cameras=True)  # caller promises fixed cameras: no comparison, no rebuild
    assert vt.plan_builds == 3  # (the stale plan of K is used, as promised)
    same(b3, b0)
    vt(depth, ctx, K, E, A, bev_aug, depth_scale=torch.ones(2, 2, device=device))  # depth_scale appears: rebuilt
    assert vt.plan_builds == 4
    vt(depth[:1], ctx[:1], K[:1], E[:1], A[:1], bev_aug[:1], fixed_cameras=True)  # other batch shape: rebuilt
    assert vt.plan_builds == 5


def test_view_transform_validates(device):
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="torch").to(device)
    with pytest.raises(ValueError, match="depth must be"):
        vt(torch.rand(2, 2, 15, 4, 11, device=device), torch.rand(2, 2, 4, 11, 3, device=device), K, E, A, bev_aug)
    with pytest.raises(ValueError, match="context must be"):
        vt(torch.rand(2, 2, 16, 4, 11, device=device), torch.rand(2, 2, 4, 10, 3, device=device), K, E, A, bev_aug)


def test_plan_passed_in(device):
    """The detector gets the plan before its backbone and passes it in: same BEV, no second build; a plan of
    another depth shape is rejected."""
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="torch").to(device)
    depth = torch.rand(2, 2, 16, 4, 11, device=device)
    ctx = torch.rand(2, 2, 4, 11, 3, device=device)
    plan = vt.plan(K, E, A, bev_aug, (4, 11))
    got = vt(depth, ctx, K, E, A, bev_aug, plan=plan)
    assert vt.plan_builds == 1
    fresh = ViewTransform(GRID, BINS, backend="torch").to(device)(depth, ctx, K, E, A, bev_aug)
    torch.testing.assert_close(got, fresh, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="plan was built for depth"):
        vt(depth[:1], ctx[:1], K[:1], E[:1], A[:1], bev_aug[:1], plan=plan)


def test_plan_kind_by_device_reuse_and_override(monkeypatch):
    from dgbev_warp.model.view_transform import plan_kind
    from dgbev_warp.ops.frustum_plan import FrustumPlan
    from dgbev_warp.ops.pool_plan import PoolPlan

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.delenv("DGBEV_WARP_POOL_PLAN", raising=False)
    assert plan_kind("warp", cuda) == "frustum" and plan_kind("warp", cuda, reused=True) == "sorted"
    assert plan_kind("warp", cpu) == "sorted" == plan_kind("warp", cpu, reused=True)
    assert plan_kind("torch", cuda) == "sorted" == plan_kind("torch", cuda, reused=True)
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "frustum")
    assert plan_kind("warp", cpu) == "frustum" == plan_kind("warp", cuda, reused=True)
    assert plan_kind("torch", cpu) == "sorted"
    vt = ViewTransform(GRID, BINS)
    K, E, A, bev_aug = rig()
    assert isinstance(vt.plan(K, E, A, bev_aug, (4, 11)), FrustumPlan)
    assert isinstance(vt.plan(K, E, A, bev_aug, (4, 11)), FrustumPlan) and vt.plan_upgrades == 0
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "sorted")
    assert plan_kind("warp", cuda) == "sorted" == plan_kind("warp", cuda, reused=True)
    vt.clear_cache()
    assert isinstance(vt.plan(K, E, A, bev_aug, (4, 11)), PoolPlan)
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "fast")
    with pytest.raises(ValueError, match="DGBEV_WARP_POOL_PLAN must be one of"):
        plan_kind("warp", cpu)


def test_auto_plans_new_cameras_by_frustum_and_repeated_cameras_by_sorting(device, monkeypatch):
    """``auto`` on CUDA: a frustum plan for cameras seen once (a training step's), replaced by a sorted plan when the same
    cameras come back (by value, or promised with ``fixed_cameras``), which is then kept; new cameras start over.
    Each plan pools as the torch reference does."""
    from dgbev_warp.ops.frustum_plan import FrustumPlan
    from dgbev_warp.ops.pool_plan import PoolPlan

    import dgbev_warp.model.view_transform as vt_module

    monkeypatch.delenv("DGBEV_WARP_POOL_PLAN", raising=False)
    if device.type != "cuda":  # (auto's CUDA choice, made on this device: the rule itself is the test above)
        real = vt_module.plan_kind
        monkeypatch.setattr(vt_module, "plan_kind", lambda b, d, reused=False: real(b, torch.device("cuda"), reused))
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="warp").to(device)
    ref = ViewTransform(GRID, BINS, backend="torch").to(device)
    g = torch.Generator(device="cpu").manual_seed(3)
    depth = torch.rand(2, 2, 16, 4, 11, generator=g).softmax(2).to(device)
    ctx = torch.randn(2, 2, 4, 11, 4, generator=g).to(device)
    kinds = []
    for cams, fixed in (((K, E, A, bev_aug), False), ((K.clone(), E, A, bev_aug), False),
                        ((K, E, A, bev_aug), True), ((K * 1.1, E, A, bev_aug), False), ((K * 1.1, E, A, bev_aug), True)):
        plan = vt.plan(*cams, (4, 11), fixed_cameras=fixed)
        kinds.append(type(plan))
        torch.testing.assert_close(vt(depth, ctx, *cams, plan=plan), ref(depth, ctx, *cams), rtol=1e-5, atol=1e-5)
    assert kinds == [FrustumPlan, PoolPlan, PoolPlan, FrustumPlan, PoolPlan]
    # a promise of fixed cameras keeps the cached plan's cameras, also when it is replaced
    vt.clear_cache()
    vt.plan(K, E, A, bev_aug, (4, 11))
    plan = vt.plan(K * 1.1, E, A, bev_aug, (4, 11), fixed_cameras=True)
    assert isinstance(plan, PoolPlan)
    torch.testing.assert_close(vt(depth, ctx, K, E, A, bev_aug, plan=plan), ref(depth, ctx, K, E, A, bev_aug),
                               rtol=1e-5, atol=1e-5)
    assert vt.plan(K, E, A, bev_aug, (4, 11)) is plan and plan.unprepared(backward=True) == []  # prepared as built
    assert (vt.plan_builds, vt.plan_upgrades) == (3, 3)


def test_a_new_plan_is_prepared_before_the_pooling(device, monkeypatch):
    """The view transform builds a new Warp plan's derived arrays (the host reads of a first pooling call) where it
    builds the plan, before the detector queues its backbone: the pooling that follows reads nothing back. Under
    no_grad the backward's arrays are left out."""
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "sorted")  # (a sorted plan: the kind with derived arrays)
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(GRID, BINS, backend="warp").to(device)
    plan = vt.plan(K, E, A, bev_aug, (4, 11))
    assert plan.unprepared(backward=True) == []
    with torch.no_grad():
        K2 = K.clone()
        K2[..., 0, 0] *= 1.1
        plan = vt.plan(K2, E, A, bev_aug, (4, 11))
    assert plan.unprepared(backward=False) == [] and plan.unprepared(backward=True) == ["feat_runs"]
    depth = torch.rand(2, 2, 16, 4, 11, device=device)
    ctx = torch.rand(2, 2, 4, 11, 8, device=device)
    with torch.no_grad():
        out = vt(depth, ctx, K2, E, A, bev_aug, plan=plan)
    ref = ViewTransform(GRID, BINS, backend="torch").to(device)(depth, ctx, K2, E, A, bev_aug)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_the_plan_places_the_points_at_the_scaled_depths(device, backend):
    """With ``depth_scale`` (DG-BEV's intrinsics-decoupled depth) the pooled mass lands where the scaled frustum
    points lie: the BEV mass per sample equals the number of scaled points inside the grid (and not the unscaled
    count, which differs for these scales)."""
    K, E, A, bev_aug = rig(device=device)
    scale = torch.tensor([[0.5, 0.7], [1.6, 0.6]], device=device)
    vt = ViewTransform(GRID, BINS, backend=backend).to(device)
    depth = torch.ones(2, 2, 16, 4, 11, device=device)
    ctx = torch.ones(2, 2, 4, 11, 1, device=device)
    bev = vt(depth, ctx, K, E, A, bev_aug, depth_scale=scale)

    def inside(pts):
        return ((pts[..., 0] >= -16) & (pts[..., 0] < 16) & (pts[..., 1] >= -16) & (pts[..., 1] < 16)
                & (pts[..., 2] >= -5) & (pts[..., 2] < 3)).flatten(1).sum(1).float()

    scaled = inside(vt.geometry(K, E, A, bev_aug, (4, 11), depth_scale=scale))
    unscaled = inside(vt.geometry(K, E, A, bev_aug, (4, 11)))
    assert not torch.equal(scaled, unscaled)
    assert torch.allclose(bev.sum((1, 2, 3)), scaled)
