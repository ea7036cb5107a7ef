"""``torch.jit.trace`` (and so ``torch.onnx.export``'s TorchScript exporter) and ``torch.export`` through the Warp
ops. A trace records torch ops only: a Warp kernel launched directly would be replayed as its trace-time result, a
constant, and the traced function would answer every later call with the traced call's output. The properties: a
traced or exported function called with other inputs returns what the eager op returns for them (a trace also with
the same gradients), and its graph holds the project's custom op; a plan builder inside either is refused (the
plan's sizes come from its inputs' values, which a graph would fix), and so is an unprepared plan inside
``torch.export``, each naming what to do instead."""
from __future__ import annotations

import os
import warnings

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops import (bev_pool, bev_pool_v2, build_frustum_plan, build_pool_plan, frustum_points,
                            plan_from_bevdet, warp_perspective)
from test_frustum import bins, random_cameras

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 4.0))  # nz = 1, ny = 6, nx = 8
SHAPE = (2, 2, 3, 2, 3)  # B, N, D, fH, fW
C = 8


def _geometry(device, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-4.0, -3.0, -2.0], dtype=torch.float64)
    return (lo + (-2 * lo) * (torch.rand(*SHAPE, 3, generator=g, dtype=torch.float64) * 1.3 - 0.15)).to(device)


def _inputs(device, seed):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(SHAPE, generator=g).to(device)
    feat = torch.randn(SHAPE[0], SHAPE[1], SHAPE[3], SHAPE[4], C, generator=g).to(device)
    return depth, feat


def _trace(fn, example):
    """``torch.jit.trace`` of ``fn`` as a user calls it (with its check, which traces again under ``no_grad`` and
    compares the graphs), failing on any ``TracerWarning`` (a value read back into Python while tracing is one the
    trace would fix)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", torch.jit.TracerWarning)
        return torch.jit.trace(fn, example)


def _out_and_grads(fn, depth, feat):
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = fn(d, f)
    up = torch.linspace(-1, 1, out.numel(), device=out.device).view(out.shape)
    return (out.detach(), *torch.autograd.grad(out, (d, f), up))


@pytest.mark.parametrize("plan_kind", ["pool", "pool_prepared", "frustum"])
@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_a_traced_bev_pool_follows_new_inputs(device, plan_kind, grad):
    geom = _geometry(device)
    plan = build_frustum_plan(geom, GRID) if plan_kind == "frustum" else build_pool_plan(geom, GRID)
    if plan_kind == "pool_prepared":
        plan.prepare()
    fn = lambda d, f: bev_pool(d, f, plan)  # noqa: E731
    example = tuple(t.requires_grad_(grad) for t in _inputs(device, 1))
    with torch.set_grad_enabled(grad):
        traced = _trace(fn, example)
    assert "dgbev_warp::" in str(traced.graph)
    for seed in (2, 3):
        depth, feat = _inputs(device, seed)
        if grad:
            for got, want, what in zip(_out_and_grads(traced, depth, feat), _out_and_grads(fn, depth, feat),
                                       ("output", "grad depth", "grad feat")):
                torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5, msg=what)
        else:
            with torch.no_grad():
                torch.testing.assert_close(traced(depth, feat), fn(depth, feat), rtol=1e-5, atol=1e-5)


def test_a_traced_bev_pool_v2_follows_new_inputs(device):
    plan = build_pool_plan(_geometry(device), GRID)
    B, nz, ny, nx = plan.bev_shape

    def fn(d, f):  # as BEVDet's voxel_pooling_v2 calls it: B and C read off the tensors' shapes
        return bev_pool_v2(d, f, plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (d.shape[0], nz, ny, nx, f.shape[-1]),
                           plan.interval_starts, plan.interval_lengths)

    traced = _trace(fn, tuple(t.requires_grad_(True) for t in _inputs(device, 1)))
    assert "dgbev_warp::bev_pool_v2_fwd" in str(traced.graph)
    depth, feat = _inputs(device, 4)
    for got, want, what in zip(_out_and_grads(traced, depth, feat), _out_and_grads(fn, depth, feat),
                               ("output", "grad depth", "grad feat")):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5, msg=what)


def _homographies(device, seed):
    g = torch.Generator().manual_seed(seed)
    h = torch.eye(3).repeat(2, 1, 1)
    h[:, :2, :2] += 0.1 * torch.randn(2, 2, 2, generator=g)
    h[:, :2, 2] = 3 * torch.randn(2, 2, generator=g)
    return h.to(device)


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_a_traced_warp_perspective_follows_new_images_and_homographies(device, dtype):
    def images(seed):
        g = torch.Generator().manual_seed(seed)
        return torch.randint(0, 256, (2, 3, 12, 16), generator=g).to(device=device, dtype=dtype)

    fn = lambda img, h: warp_perspective(img, h, (img.shape[2] - 2, img.shape[3] - 2))  # noqa: E731 (10 × 14)
    example = (images(0).requires_grad_(dtype.is_floating_point), _homographies(device, 0))
    traced = _trace(fn, example)
    assert "dgbev_warp::warp_perspective_fwd" in str(traced.graph)
    img, h = images(1), _homographies(device, 1)
    want = fn(img, h)
    assert not torch.equal(want, fn(img, _homographies(device, 0)))  # the homography matters to the answer
    torch.testing.assert_close(traced(img, h), want, rtol=1e-5, atol=1e-5)
    if dtype.is_floating_point:
        x = img.clone().requires_grad_(True)
        up = torch.rand(want.shape, device=device)
        got_grad, = torch.autograd.grad(traced(x, h), x, up)
        want_grad, = torch.autograd.grad(fn(x, h), x, up)
        torch.testing.assert_close(got_grad, want_grad, rtol=1e-5, atol=1e-5)


def test_a_traced_frustum_points_follows_new_cameras(device):
    def cameras(seed):
        K, E, A, bev, _ = random_cameras(2, 3, dtype=torch.float32, seed=seed)
        return tuple(t.to(device) for t in (K, E, A, bev))

    d_bins = bins(4, torch.float32, device)
    fn = lambda K, E, A, bev: frustum_points(K, E, A, bev, (3, 5), 16, d_bins)  # noqa: E731
    traced = _trace(fn, cameras(0))
    assert "dgbev_warp::frustum_lift" in str(traced.graph)
    new = cameras(1)
    torch.testing.assert_close(traced(*new), fn(*new), rtol=1e-5, atol=1e-4)


def test_plan_builders_inside_a_trace_are_refused(device):
    geom = _geometry(device)
    plan = build_pool_plan(geom, GRID)
    depth, feat = _inputs(device, 0)
    B, nz, ny, nx = plan.bev_shape
    builders = {
        "build_pool_plan": lambda g: bev_pool(depth, feat, build_pool_plan(g, GRID)),
        "build_frustum_plan": lambda g: bev_pool(depth, feat, build_frustum_plan(g, GRID)),
        "plan_from_bevdet": lambda g: bev_pool(depth, feat, plan_from_bevdet(
            SHAPE, plan.ranks_depth, plan.ranks_feat, (g[..., 0] > 1e9).sum().to(torch.int32) + plan.ranks_bev,
            (B, nz, ny, nx, C), plan.interval_starts, plan.interval_lengths)),
    }
    for name, fn in builders.items():
        fn(geom)  # eager: fine
        with pytest.raises(RuntimeError, match=rf"^{name} cannot be recorded by torch.jit.trace: .*Build the plan "
                                               "outside the traced function"):
            torch.jit.trace(fn, (geom,), check_trace=False)


def test_a_traced_detector_is_refused_at_its_plan_build():
    """What a user who traces the whole model meets: the view transform builds its plan from the cameras each call,
    so the trace is refused there, naming the builder (on the CPU the model builds PoolPlans)."""
    from test_model_detector import batch, tiny

    from dgbev_warp.model.detector import BEVDepthDetector

    model = BEVDepthDetector(*tiny()).eval()
    inputs, _, _ = batch(torch.device("cpu"))
    with torch.no_grad(), pytest.raises(RuntimeError, match=r"^build_pool_plan cannot be recorded by torch.jit.trace"):
        torch.jit.trace(model, inputs, check_trace=False, strict=False)


@pytest.mark.parametrize("plan_kind", ["pool", "frustum"])
def test_a_traced_bev_pool_called_with_another_shape_is_refused(device, plan_kind):
    """A replay runs the custom op without bev_pool's Python checks: the op checks the shapes itself, or the plan's
    indices would reach past the smaller inputs (Warp does no bounds checks). The TorchScript interpreter hands the
    op's ValueError on as a RuntimeError with its message."""
    geom = _geometry(device)
    plan = build_frustum_plan(geom, GRID) if plan_kind == "frustum" else build_pool_plan(geom, GRID)
    traced = _trace(lambda d, f: bev_pool(d, f, plan), _inputs(device, 1))
    depth, feat = _inputs(device, 2)
    for d, f in ((depth[:1], feat[:1]), (depth[:, :, :2], feat), (depth, feat[:, :, :1])):
        with pytest.raises(RuntimeError, match=r"ValueError: bev_pool: depth .* and feat .* do not fit the"):
            traced(d.contiguous(), f.contiguous())


def _export(fn, example):
    class Wrapped(torch.nn.Module):
        def forward(self, *args):
            return fn(*args)

    return torch.export.export(Wrapped(), example).module()


def test_exported_ops_follow_new_inputs(device):
    geom = _geometry(device)
    plan, fplan = build_pool_plan(geom, GRID), build_frustum_plan(geom, GRID)
    plan.prepare(backward=False)
    B, nz, ny, nx = plan.bev_shape
    pools = {
        "bev_pool, PoolPlan": lambda d, f: bev_pool(d, f, plan),
        "bev_pool, FrustumPlan": lambda d, f: bev_pool(d, f, fplan),
        "bev_pool_v2": lambda d, f: bev_pool_v2(d, f, plan.ranks_depth, plan.ranks_feat, plan.ranks_bev,
                                                (B, nz, ny, nx, C), plan.interval_starts, plan.interval_lengths),
    }
    for what, fn in pools.items():
        exported = _export(fn, _inputs(device, 1))
        new = _inputs(device, 2)
        torch.testing.assert_close(exported(*new), fn(*new), rtol=1e-5, atol=1e-5, msg=what)
    img = lambda s: torch.randint(0, 256, (2, 3, 12, 16), generator=torch.Generator().manual_seed(s)).to(device)  # noqa: E731
    warp = lambda i, h: warp_perspective(i.to(torch.uint8), h, (10, 14))  # noqa: E731
    exported = _export(warp, (img(0), _homographies(device, 0)))
    torch.testing.assert_close(exported(img(1), _homographies(device, 1)), warp(img(1), _homographies(device, 1)))

    def cameras(seed):
        return tuple(t.to(device) for t in random_cameras(2, 3, dtype=torch.float32, seed=seed)[:4])

    d_bins = bins(4, torch.float32, device)
    lift = lambda K, E, A, bev: frustum_points(K, E, A, bev, (3, 5), 16, d_bins)  # noqa: E731
    exported = _export(lift, cameras(0))
    torch.testing.assert_close(exported(*cameras(1)), lift(*cameras(1)), rtol=1e-5, atol=1e-4)


def test_export_refuses_an_unprepared_plan_and_the_plan_builders(device):
    geom = _geometry(device)
    plan = build_pool_plan(geom, GRID)
    with pytest.raises(RuntimeError, match=r"^plan: bev_pool is being exported by torch.export, but the plan still "
                                           r"needs .*call plan.prepare\(backward=False\) before torch.export.export"):
        _export(lambda d, f: bev_pool(d, f, plan), _inputs(device, 1))
    plan.prepare(backward=False)  # what the message says: then it exports
    exported = _export(lambda d, f: bev_pool(d, f, plan), _inputs(device, 1))
    torch.testing.assert_close(exported(*_inputs(device, 2)), bev_pool(*_inputs(device, 2), plan), rtol=1e-5, atol=1e-5)
    depth, feat = _inputs(device, 0)
    for name, build in (("build_pool_plan", build_pool_plan), ("build_frustum_plan", build_frustum_plan)):
        with pytest.raises(RuntimeError, match=rf"^{name} cannot be recorded by torch.export: "):
            _export(lambda g: bev_pool(depth, feat, build(g, GRID)), (geom,))


@pytest.mark.skipif("MUTANT_UNDER_TEST" in os.environ,
                    reason="mutmut's trampolines (a ContextVar lookup) cannot be traced with fullgraph=True")
@pytest.mark.parametrize("answer", ["torch", "dynamo_before_2_14"])
def test_torch_compile_is_not_taken_for_an_export(device, monkeypatch, answer):
    """Before torch 2.14 dynamo answers ``torch.compiler.is_exporting()`` with True under ``torch.compile`` too
    (pytorch/pytorch#176347); emulated here by an ``is_exporting`` that is True exactly inside dynamo. Under
    ``torch.compile`` either way: a new plan gets the compile advice (not the export refusal), and plan builders
    inside a compiled function build and pool as eager."""
    if answer == "dynamo_before_2_14":
        monkeypatch.setattr(torch.compiler, "is_exporting", lambda: torch.compiler.is_dynamo_compiling())
    torch._dynamo.reset()
    geom = _geometry(device)
    depth, feat = _inputs(device, 3)
    plan = build_pool_plan(geom, GRID)
    fn = torch.compile(lambda d, f: bev_pool(d, f, plan), fullgraph=True, backend="aot_eager")
    with pytest.raises(Exception, match=r"call plan\.prepare\(\) before torch\.compile") as caught:
        fn(depth, feat)
    assert "torch.export" not in str(caught.value).split("from user code")[0]
    for build in (build_pool_plan, build_frustum_plan):
        torch._dynamo.reset()
        compiled = torch.compile(lambda g, d, f: bev_pool(d, f, build(g, GRID)), backend="aot_eager")
        torch.testing.assert_close(compiled(geom, depth, feat), bev_pool(depth, feat, build(geom, GRID)),
                                   rtol=1e-5, atol=1e-5)
