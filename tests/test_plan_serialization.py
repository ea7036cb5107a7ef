"""Plans saved and copied: pickle, ``copy``, ``copy.deepcopy`` and ``torch.save`` of a plan that has been used (its
recorded launches hold ctypes pointers, which do not pickle) give a plan that pools bit for bit as the original, and
a loaded plan is trusted no more than a hand-made one: a ``FrustumPlan``'s cells are checked as it loads, a
``PoolPlan`` is validated in full on its first use. A ``dataclasses.replace`` copy of a ``FrustumPlan`` is refused
(its arrays would reach the kernels unchecked)."""
import copy
import dataclasses
import io
import pickle

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool, build_frustum_plan
from dgbev_warp.ops.pool_plan import build_pool_plan

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 4.0))


def _case(device, kind):
    g = torch.Generator(device=device).manual_seed(3)
    B, N, D, fH, fW, C = 2, 2, 3, 2, 3, 8
    lo = torch.tensor([-4.0, -3.0, -2.0], device=device)
    geom = lo - 2 * lo * (torch.rand(B, N, D, fH, fW, 3, device=device, generator=g) * 1.2 - 0.1)
    depth = torch.rand(B, N, D, fH, fW, device=device, generator=g)
    feat = torch.randn(B, N, fH, fW, C, device=device, generator=g)
    plan = build_frustum_plan(geom, GRID) if kind == "frustum" else build_pool_plan(geom, GRID)
    return depth, feat, plan


def _pool_and_grads(depth, feat, plan):
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    out = bev_pool(d, f, plan)
    gd, gf = torch.autograd.grad(out, (d, f), torch.ones_like(out))
    return out.detach(), gd, gf


def _torch_save_load(plan):
    buf = io.BytesIO()
    torch.save(plan, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=False)


COPIES = {"pickle": lambda p: pickle.loads(pickle.dumps(p)), "deepcopy": copy.deepcopy, "copy": copy.copy,
          "torch.save": _torch_save_load}


@pytest.mark.parametrize("how", list(COPIES))
@pytest.mark.parametrize("kind", ["pool", "frustum"])
def test_a_used_plan_saved_or_copied_pools_as_the_original(device, kind, how):
    depth, feat, plan = _case(device, kind)
    want = _pool_and_grads(depth, feat, plan)  # the plan used: its derived arrays and recorded launches made
    loaded = COPIES[how](plan)
    got = _pool_and_grads(depth, feat, loaded)
    again = _pool_and_grads(depth, feat, plan)  # and the original is unchanged by the copy
    for w, g, a in zip(want, got, again):
        assert torch.equal(w, g) and torch.equal(w, a)


def test_a_loaded_frustum_plan_with_bad_cells_or_shapes_is_refused_naming_them(device):
    _, _, plan = _case(device, "frustum")
    load, (input_shape, bev_shape, keys) = plan.__reduce__()  # what unpickling calls
    n_cells = plan.num_cells
    bad_keys = {
        "above": keys.clone().index_fill_(0, torch.tensor([5], device=device), n_cells + 1),
        "negative": keys.clone().index_fill_(0, torch.tensor([0], device=device), -1),
        "int64": keys.long(),
        "short": keys[1:].clone(),
    }
    for name, k in bad_keys.items():
        with pytest.raises(ValueError, match=r"a loaded FrustumPlan's keys must"):
            load(input_shape, bev_shape, k)
    with pytest.raises(ValueError, match=r"a loaded FrustumPlan's input_shape must be a tuple of 5 positive ints"):
        load(input_shape[:4], bev_shape, keys)
    with pytest.raises(ValueError, match=r"a loaded FrustumPlan's bev_shape .* batch size"):
        load(input_shape, (1,) + bev_shape[1:], keys)
    ok = load(input_shape, bev_shape, keys.clone())  # in range (every outside point at n_cells): accepted
    assert torch.equal(ok._order, plan._order) and torch.equal(ok._cell_start, plan._cell_start)
    assert torch.equal(ok._ray_range, plan._ray_range)


def test_a_loaded_pool_plan_is_validated_on_first_use(device):
    depth, feat, plan = _case(device, "pool")
    bev_pool(depth, feat, plan)
    loaded = pickle.loads(pickle.dumps(plan))
    loaded.ranks[2, 0] = 10**6  # a cell past the grid, written before the loaded plan's first call
    with pytest.raises(ValueError, match=r"plan\.ranks_bev must lie in"):
        bev_pool(depth, feat, loaded)


def test_a_replaced_frustum_plan_is_refused_whatever_it_replaces(device):
    depth, feat, plan = _case(device, "frustum")
    for changes in ({}, {"_order": torch.full_like(plan._order, 10**7)}, {"_cell_start": plan._cell_start.flip(0)}):
        with pytest.raises(TypeError, match="must come from build_frustum_plan"):
            bev_pool(depth, feat, dataclasses.replace(plan, **changes))
