"""A pooling plan is freed as soon as nothing refers to it, by reference counting alone (Python's cycle collector
off): a plan holds the launches it recorded, and they must not hold it back, or every plan of a training step (a new
one per step: the cameras move) would stay in memory, its device arrays with it, until a collection found the cycle.
The autograd node of a call keeps its plan alive for the backward, so a plan built inline (``bev_pool(d, f,
build_pool_plan(...))``) still has its backward."""
from __future__ import annotations

import contextlib
import gc
import importlib
import math
import weakref

import pytest
import torch

from dgbev_warp.model.view_transform import ViewTransform
from dgbev_warp.ops.bev_pool import bev_pool, build_frustum_plan
from dgbev_warp.ops.pool_plan import build_pool_plan
from test_bev_pool import GRID, make_inputs
from test_model_view_transform import BINS
from test_model_view_transform import GRID as VT_GRID
from test_model_view_transform import rig

bp = importlib.import_module("dgbev_warp.ops.bev_pool")  # (the package's bev_pool attribute is the function)
SHAPE = (2, 3, 6, 3, 5)
BUILDERS = {"sorted": build_pool_plan, "frustum": build_frustum_plan}


@contextlib.contextmanager
def collector_off():
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def calls(depth, feat, plan):
    """What a user does with a plan: a forward without grad, and a forward + backward."""
    with torch.no_grad():
        bev_pool(depth, feat, plan)
    d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    out = bev_pool(d, f, plan)
    torch.autograd.grad(out, (d, f), torch.ones_like(out))


@pytest.mark.parametrize("C", [8, 6])  # the recorded four-channel launches, and the other path
@pytest.mark.parametrize("kind", ["sorted", "frustum"])
def test_a_used_plan_is_freed_without_the_cycle_collector(device, kind, C):
    depth, feat, geom = make_inputs(SHAPE, C, device)
    with collector_off():
        plan = BUILDERS[kind](geom, GRID)
        if kind == "sorted":
            plan.prepare(backward=True)
        calls(depth, feat, plan)
        calls(depth.double(), feat.double(), plan)  # a second program (float64) in the plan's cache
        assert len(plan._cache) > 0
        ref = weakref.ref(plan)
        del plan
        assert ref() is None, [type(r).__name__ for r in gc.get_referrers(ref())]


def test_the_plan_of_a_parted_cpu_launch_is_freed_too(monkeypatch):
    """On the CPU a launch of enough items runs in parts (``PartedLaunch``): its parts must not hold the plan."""
    monkeypatch.setattr(bp, "cpu_parts", lambda n, dev: 2 if dev.type == "cpu" and n >= 2 else 1)
    depth, feat, geom = make_inputs(SHAPE, 8, torch.device("cpu"))
    with collector_off():
        plan = build_pool_plan(geom, GRID)
        calls(depth, feat, plan)
        prog = bp._program(plan, torch.float32, 8, torch.device("cpu"))
        assert any(isinstance(x, bp.PartedLaunch) for x in (prog.weights, *(s for s, _ in prog.sums)))
        ref = weakref.ref(plan)
        del plan, prog
        assert ref() is None


@pytest.mark.parametrize("kind", ["sorted", "frustum"])
def test_a_plan_built_inline_lives_until_its_backward(device, kind):
    depth, feat, geom = make_inputs(SHAPE, 8, device)
    d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    with collector_off():
        out = bev_pool(d, f, BUILDERS[kind](geom, GRID))  # nothing but the autograd node holds the plan
        node = out.grad_fn
        gc.collect()
        got = torch.autograd.grad(out, (d, f), torch.ones_like(out))
        del node
    d2, f2 = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    ref = bev_pool(d2, f2, BUILDERS[kind](geom, GRID), backend="torch")
    want = torch.autograd.grad(ref, (d2, f2), torch.ones_like(ref))
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", ["sorted", "frustum"])
def test_a_program_kept_past_its_plan_says_so(kind):
    depth, feat, geom = make_inputs(SHAPE, 8, torch.device("cpu"))
    plan = BUILDERS[kind](geom, GRID)
    module = bp if kind == "sorted" else importlib.import_module("dgbev_warp.ops.frustum_plan")
    prog = module._program(plan, torch.float32, 8, torch.device("cpu"))
    assert prog.plan is plan
    del plan
    gc.collect()
    with pytest.raises(RuntimeError, match="used after its plan was freed"):
        prog.plan


@pytest.mark.parametrize("kind", ["sorted", "frustum"])
def test_a_training_view_transform_holds_one_plan_at_a_time(device, kind, monkeypatch):
    """The view transform of a training step: new cameras every step, a new plan each time; the one it replaces is
    freed at once (the transform keeps the last plan only)."""
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", kind)
    K, E, A, bev_aug = rig(device=device)
    vt = ViewTransform(VT_GRID, BINS, backend="warp").to(device)
    D = int(math.ceil((BINS[1] - BINS[0]) / BINS[2]))
    refs = []
    with collector_off():
        for step in range(3):
            aug = bev_aug.clone()
            aug[:, 0, 3] += 0.25 * step  # the BEV augmentation moves the cameras
            depth = torch.rand(2, 2, D, 4, 11, device=device).softmax(2).requires_grad_()
            ctx = torch.randn(2, 2, 4, 11, 8, device=device, requires_grad=True)
            vt(depth, ctx, K, E, A, aug).sum().backward()
            refs.append(weakref.ref(vt._cache_plan))
        assert vt.plan_builds == 3
        assert [r() is None for r in refs] == [True, True, False]


def test_training_steps_leave_nothing_for_the_cycle_collector(tmp_path):
    """Whole DG-BEV training steps (the trainer's own, cpu_smoke at a small size): everything a step makes is freed by
    reference counting. A reference cycle per step would hold its tensors (a step's plan alone is tens of MB at the
    GPU presets) until Python's cycle collector happens to run."""
    from dgbev_warp.config import apply_method, apply_override, get_preset
    from dgbev_warp.training.trainer import Trainer

    cfg = apply_method(get_preset("cpu_smoke"), "dgbev")
    for o in (f"data.synth_dir={tmp_path / 'synth'}", "data.synth_scenes=1", "data.synth_val_scenes=1",
              "data.synth_samples_per_scene=4", "data.input_scale=0.25", "train.batch_size=2"):
        apply_override(cfg, o)
    tr = Trainer(cfg, tmp_path / "run", log=lambda *a, **k: None)
    tr.train_step()
    tr.train_step()  # (first-use caches: recorded launches, Warp modules)
    flags = gc.get_debug()
    with collector_off():
        gc.set_debug(gc.DEBUG_SAVEALL)  # what a collection finds unreachable is kept in gc.garbage, to be named
        try:
            for _ in range(3):
                tr.train_step()
            gc.collect()
            found = list(gc.garbage)
        finally:
            gc.set_debug(flags)
            gc.garbage.clear()
    kinds = sorted({type(o).__name__ for o in found})
    tensors = [o for o in found if isinstance(o, torch.Tensor)]
    assert not found, f"{len(found)} objects in reference cycles after 3 steps ({len(tensors)} tensors): {kinds}"
