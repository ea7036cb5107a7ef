"""Memory safety of bev_pool with a PoolPlan: hand-built, dataclasses.replace'd and in-place-modified plans, and inputs
that do not match their plan, are rejected with an error naming the field or argument (or re-validated and pooled
correctly) before any index reaches a Warp kernel.

Every bad case runs in a child interpreter (one per device type, all cases in a row, each reported as one JSON line as
soon as it finishes): a missing check would let the kernels read or write out of bounds, which can kill the
interpreter (rc 139) or corrupt its heap, and then shows here as a failed test, not a crashed suite. After the cases
the child pools a fresh plan and compares it with the reference, so heap damage left by a case shows too.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import PoolPlan, build_pool_plan, intervals_of
from dgbev_warp.reference.bev_pool import bev_pool_reference

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))  # nz=1, ny=12, nx=8: 96 cells per sample
SHAPE = (2, 2, 3, 2, 3)  # (B, N, D, fH, fW)
C = 4
# an index far outside every buffer here, so that an access there faults rather than passing unnoticed; small enough
# that FAR * C stays below 2**31 (the kernels' int32 offsets would wrap around to a valid row)
FAR = 2**28 + 1


def inputs(device, shape=SHAPE, channels=C, grid=GRID, empty_sample=None):
    """depth [B, N, D, fH, fW], feat [B, N, fH, fW, C], geometry [B, N, D, fH, fW, 3] (~half the points inside);
    ``empty_sample``: that sample's points all lie outside the grid."""
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, device=device, dtype=torch.float64)
    feat = torch.randn(B, N, fH, fW, channels, device=device, dtype=torch.float64)
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], device=device, dtype=torch.float64)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], device=device, dtype=torch.float64)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device, dtype=torch.float64) * 1.6 - 0.3)
    if empty_sample is not None:
        geom[empty_sample] = hi + 1.0
    return depth, feat, geom


def hand_built(plan: PoolPlan, ranks=None, intervals=None, **fields) -> PoolPlan:
    """A PoolPlan made with the constructor from ``plan``'s fields (copies), some replaced."""
    ranks = plan.ranks.clone() if ranks is None else ranks
    if intervals is None:
        intervals = torch.stack(intervals_of(ranks[2].contiguous())) if isinstance(ranks, torch.Tensor) \
            and ranks.ndim == 2 and ranks.shape[0] == 3 else plan.intervals.clone()
    kw = dict(input_shape=plan.input_shape, bev_shape=plan.bev_shape, max_chunk=plan.max_chunk)
    kw.update(fields)
    return PoolPlan(ranks=ranks, intervals=intervals, **kw)


def same_as_reference(out, depth, feat, geom, grid=GRID) -> bool:
    return bool(torch.allclose(out, bev_pool_reference(depth, feat, geom, grid), rtol=1e-12, atol=1e-12))


# ------------------------------------------------------------------------------------------------------ the bad cases
# Each case does one call that must raise (or, where EXPECT says None, must return True: pooled correctly).
def case_handmade_ranks_bev_out_of_range(dev):
    depth, feat, geom = inputs(dev)
    ranks = build_pool_plan(geom, GRID).ranks.clone()
    ranks[2, -1] = FAR  # still sorted
    bev_pool(depth, feat, hand_built(build_pool_plan(geom, GRID), ranks))


def case_handmade_ranks_depth_out_of_range(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = plan.ranks.clone()
    ranks[0, 0] = FAR
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_ranks_feat_negative(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = plan.ranks.clone()
    ranks[1, 0] = -FAR
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_out_of_range_torch_backend(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = plan.ranks.clone()
    ranks[2, -1] = FAR
    bev_pool(depth, feat, hand_built(plan, ranks), backend="torch")


def case_handmade_int64_ranks(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, hand_built(plan, plan.ranks.long(), plan.intervals.clone()))


def case_handmade_ranks_not_a_tensor(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, hand_built(plan, plan.ranks.tolist(), plan.intervals.clone()))


def case_handmade_ranks_wrong_rows(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, hand_built(plan, plan.ranks[:2].clone(), plan.intervals.clone()))


def case_handmade_input_shape_list(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, hand_built(plan, input_shape=list(plan.input_shape)))


def case_handmade_unsorted(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = plan.ranks.flip(1).contiguous()  # cells in decreasing order
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_repeated_depth(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = torch.cat([plan.ranks[:, :1], plan.ranks], 1).contiguous()  # point 0 twice
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_feat_not_the_depth_pixel(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    ranks = plan.ranks.clone()
    ranks[1] = (ranks[1] + 1) % (SHAPE[0] * SHAPE[1] * SHAPE[3] * SHAPE[4])  # in range, wrong pixel
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_point_in_other_sample(dev):
    # sample 0 has no points; sample 1's points are moved to sample 0's depth/feature entries, keeping their cells
    # (all in sample 1): in range, sorted, no repeats, consistent rows, only the sample is wrong
    depth, feat, geom = inputs(dev, empty_sample=0)
    plan = build_pool_plan(geom, GRID)
    B, N, D, fH, fW = SHAPE
    ranks = plan.ranks.clone()
    ranks[0] -= N * D * fH * fW
    ranks[1] -= N * fH * fW
    bev_pool(depth, feat, hand_built(plan, ranks))


def case_handmade_wrong_intervals(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    intervals = plan.intervals.clone()
    intervals[1, 0] += 1  # lengths no longer the runs of equal cells
    bev_pool(depth, feat, hand_built(plan, plan.ranks.clone(), intervals))


def case_replace_bev_shape_fewer_cells(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, dataclasses.replace(plan, bev_shape=(2, 1, 6, 8)))  # half the cells


def case_replace_bev_shape_other_batch(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, dataclasses.replace(plan, bev_shape=(1,) + plan.bev_shape[1:]))


def case_b2_plan_b1_inputs(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)  # B = 2
    bev_pool(depth[:1].contiguous(), feat[:1].contiguous(), plan)


def case_b2_plan_replaced_to_b1(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)  # B = 2, relabelled B = 1: sample 1's indices are out of range
    one = dataclasses.replace(plan, input_shape=(1,) + plan.input_shape[1:], bev_shape=(1,) + plan.bev_shape[1:])
    bev_pool(depth[:1].contiguous(), feat[:1].contiguous(), one)


def case_replace_input_shape_fewer_bins(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    B, N, D, fH, fW = plan.input_shape
    bev_pool(depth[:, :, :D - 1].contiguous(), feat, dataclasses.replace(plan, input_shape=(B, N, D - 1, fH, fW)))


def case_wrong_d(dev):
    depth, feat, geom = inputs(dev)
    bev_pool(depth[:, :, :2].contiguous(), feat, build_pool_plan(geom, GRID))


def case_wrong_fh(dev):
    depth, feat, geom = inputs(dev)
    bev_pool(depth[:, :, :, :1].contiguous(), feat[:, :, :1].contiguous(), build_pool_plan(geom, GRID))


def case_wrong_fw(dev):
    depth, feat, geom = inputs(dev)
    bev_pool(depth[..., :2].contiguous(), feat[:, :, :, :2].contiguous(), build_pool_plan(geom, GRID))


def case_wrong_n(dev):
    depth, feat, geom = inputs(dev)
    bev_pool(depth, feat[:, :1].contiguous(), build_pool_plan(geom, GRID))


def case_wrong_feat_fh(dev):
    depth, feat, geom = inputs(dev)
    bev_pool(depth, feat[:, :, :1].contiguous(), build_pool_plan(geom, GRID))


def case_c_overflows_output(dev):
    big = BEVGrid((-4.0, 4.0, 8 / 4096), (-4.0, 4.0, 8 / 4096), (-2.0, 2.0, 4.0))  # 4096 x 4096 cells
    depth, feat, geom = inputs(dev, shape=(1, 1, 3, 2, 3), channels=200, grid=big)  # 200 * 4096**2 > 2**31 - 1
    bev_pool(depth, feat, build_pool_plan(geom, big))


def case_sealed_ranks_written_in_place(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    plan.ranks[2, -1] = FAR
    bev_pool(depth, feat, plan)


def case_sealed_ranks_data_swapped(dev):
    # writes through .data do not bump the version counter; a new storage is still seen (its pointer)
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    bad = plan.ranks.clone()
    bad[0, 0] = FAR
    plan.ranks.data = bad
    bev_pool(depth, feat, plan)


def case_sealed_ranks_written_around_the_version_counter(dev):
    # writes that torch cannot see (a NumPy view on the CPU, .data elsewhere) after a first call: the kernels read the
    # plan's sealed copy of its ranks, so they pool what the plan was sealed with and never the written index
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    if dev.type == "cpu":
        plan.ranks.numpy()[0, 0] = FAR
        plan.ranks.numpy()[2, -1] = FAR
    else:
        plan.ranks.data[0, 0] = FAR
        plan.ranks.data[2, -1] = FAR
    d = depth.clone().requires_grad_(True)
    out = bev_pool(d, feat, plan)
    (g,) = torch.autograd.grad(out, (d,), torch.ones_like(out))
    return same_as_reference(out, depth, feat, geom) and bool(torch.isfinite(g).all())


def case_numpy_write_before_the_first_call(dev):
    # the same before any call: the runs are built later, from the sealed copy as well
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    (plan.ranks.numpy() if dev.type == "cpu" else plan.ranks.data)[1, :] = FAR
    return same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)


def case_cached_runs_written_in_place(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    plan.runs()[2].fill_(FAR)  # the cached runs' cells: rebuilt from the sealed ranks before the kernels run
    return same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)


def case_cached_schedule_written_in_place(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    plan.schedule()[0][2].fill_(FAR)  # output rows of the one-pass intervals
    return same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)


def case_cached_feat_runs_written_in_place(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    plan.feat_runs()[0][2].fill_(FAR)  # cells the backward of feat reads
    f = feat.clone().requires_grad_(True)
    out = bev_pool(depth, f, plan)
    up = torch.randn_like(out)  # [B, C, ny, nx], different per cell
    (g,) = torch.autograd.grad(out, (f,), up)
    f2 = feat.clone().requires_grad_(True)
    (want,) = torch.autograd.grad(bev_pool_reference(depth, f2, geom, GRID), (f2,), up)
    return bool(torch.allclose(g, want, rtol=1e-12, atol=1e-12))


def case_schedule_item_replaced(dev):
    # what a plan hands out cannot change it: an item of its schedule cannot be swapped for out-of-range rows
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    s = plan.schedule()
    bad = s[0].clone()
    bad[2].fill_(FAR)
    s[0] = bad
    bev_pool(depth, feat, plan)


def case_schedule_item_replaced_valid_but_wrong(dev):
    # a well-formed replacement that pools only the first cells does not reach the kernels either
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    s = plan.schedule()
    try:
        s[0] = s[0][:, :3].contiguous()
    except TypeError:
        pass
    return plan.unprepared() == ["feat_runs"] and same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)


def case_feat_runs_item_replaced(dev):
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    fr = plan.feat_runs()
    fr[0] = torch.full_like(fr[0], FAR)


def case_ranks_repaired_in_place(dev):
    # a plan written to a bad state and back is validated again and pools correctly
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    good = plan.ranks[2, -1].item()
    plan.ranks[2, -1] = FAR
    try:
        bev_pool(depth, feat, plan)
        return False
    except ValueError:
        pass
    plan.ranks[2, -1] = good
    return same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)


CASES = {name[len("case_"):]: fn for name, fn in globals().items() if name.startswith("case_")}

# case -> (exception type name, fragments the message must contain); None: no exception, the case returns True
EXPECT = {
    "handmade_ranks_bev_out_of_range": ("ValueError", ["plan.ranks_bev must lie in [0, 192)", "plan.bev_shape (2, 1, 12, 8)",
                                                       f"{FAR}"]),
    "handmade_ranks_depth_out_of_range": ("ValueError", ["plan.ranks_depth must lie in [0, 72)",
                                                         "plan.input_shape (2, 2, 3, 2, 3)"]),
    "handmade_ranks_feat_negative": ("ValueError", ["plan.ranks_feat must lie in [0, 24)", f"-{FAR}"]),
    "handmade_out_of_range_torch_backend": ("ValueError", ["plan.ranks_bev must lie in [0, 192)"]),
    "handmade_int64_ranks": ("TypeError", ["plan.ranks must be int32"]),
    "handmade_ranks_not_a_tensor": ("TypeError", ["plan.ranks must be a torch.Tensor [3, P]"]),
    "handmade_ranks_wrong_rows": ("ValueError", ["plan.ranks must have shape [3, P]"]),
    "handmade_input_shape_list": ("ValueError", ["plan.input_shape must be a tuple of 5 positive ints (B, N, D, fH, fW)"]),
    "handmade_unsorted": ("ValueError", ["plan.ranks_bev must be sorted"]),
    "handmade_repeated_depth": ("ValueError", ["plan.ranks_depth must not repeat"]),
    "handmade_feat_not_the_depth_pixel": ("ValueError", ["plan.ranks_feat must be the feature row"]),
    "handmade_point_in_other_sample": ("ValueError", ["plan.ranks_bev must put each point into its own sample's cells"]),
    "handmade_wrong_intervals": ("ValueError", ["plan.intervals must be the runs of equal plan.ranks_bev"]),
    "replace_bev_shape_fewer_cells": ("ValueError", ["plan.ranks_bev must lie in [0, 96)", "plan.bev_shape (2, 1, 6, 8)"]),
    "replace_bev_shape_other_batch": ("ValueError", ["plan.bev_shape[0] must be the batch size B=2"]),
    "b2_plan_b1_inputs": ("ValueError", ["depth must have the plan's shape [B, N, D, fH, fW] = [2, 2, 3, 2, 3]",
                                         "B is 1, not 2"]),
    "b2_plan_replaced_to_b1": ("ValueError", ["plan.ranks_depth must lie in [0, 36)", "plan.input_shape (1, 2, 3, 2, 3)"]),
    "replace_input_shape_fewer_bins": ("ValueError", ["plan.ranks_depth must lie in [0, 48)",
                                                      "plan.input_shape (2, 2, 2, 2, 3)"]),
    "wrong_d": ("ValueError", ["depth must have the plan's shape", "D is 2, not 3"]),
    "wrong_fh": ("ValueError", ["depth must have the plan's shape", "fH is 1, not 2"]),
    "wrong_fw": ("ValueError", ["depth must have the plan's shape", "fW is 2, not 3"]),
    "wrong_n": ("ValueError", ["feat must have shape [B, N, fH, fW, C] = [2, 2, 2, 3, C]", "N is 1, not 2"]),
    "wrong_feat_fh": ("ValueError", ["feat must have shape [B, N, fH, fW, C]", "fH is 1, not 2"]),
    "c_overflows_output": ("ValueError", ["feat has C=200 channels", "more than 2**31-1 elements"]),
    "sealed_ranks_written_in_place": ("ValueError", ["plan.ranks_bev must lie in [0, 192)"]),
    "sealed_ranks_data_swapped": ("ValueError", ["plan.ranks_depth must lie in [0, 72)"]),
    "sealed_ranks_written_around_the_version_counter": (None, []),
    "numpy_write_before_the_first_call": (None, []),
    "cached_runs_written_in_place": (None, []),
    "cached_schedule_written_in_place": (None, []),
    "cached_feat_runs_written_in_place": (None, []),
    "ranks_repaired_in_place": (None, []),
    "schedule_item_replaced": ("TypeError", ["does not support item assignment"]),
    "schedule_item_replaced_valid_but_wrong": (None, []),
    "feat_runs_item_replaced": ("TypeError", ["does not support item assignment"]),
}


def _child(device: str) -> None:
    """Run every case on ``device``, one JSON line each, then pool a fresh plan (heap still sound?)."""
    dev = torch.device(device)
    for name, fn in CASES.items():
        torch.manual_seed(0)
        rec = {"case": name, "exc": None, "msg": "", "value": None}
        try:
            rec["value"] = fn(dev)
        except Exception as e:  # noqa: BLE001 - reported to the parent, which checks the type
            rec["exc"], rec["msg"] = type(e).__name__, str(e)
        print(json.dumps(rec), flush=True)
    torch.manual_seed(1)
    depth, feat, geom = inputs(dev)
    ok = same_as_reference(bev_pool(depth, feat, build_pool_plan(geom, GRID)), depth, feat, geom)
    print(json.dumps({"case": "_after", "exc": None, "msg": "", "value": ok}), flush=True)


_RESULTS: dict[str, tuple[dict, str]] = {}


def _results(device: torch.device) -> tuple[dict, str]:
    """Run the child for this device type once per session: ``({case: record}, what it printed to stderr / its rc)``."""
    key = device.type
    if key not in _RESULTS:
        here = os.path.dirname(os.path.abspath(__file__))
        code = f"import sys; sys.path.insert(0, {here!r}); import test_pool_plan_safety as t; t._child({key!r})"
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                              cwd=os.path.dirname(here))
        records = {}
        for line in proc.stdout.splitlines():
            if line.startswith("{"):
                rec = json.loads(line)
                records[rec["case"]] = rec
        _RESULTS[key] = (records, f"child rc={proc.returncode}; stderr tail:\n{proc.stderr[-3000:]}")
    return _RESULTS[key]


def test_every_case_has_an_expectation():
    assert set(CASES) == set(EXPECT)


@pytest.mark.parametrize("case", list(EXPECT))
def test_bad_plan_or_input_is_caught(device, case):
    records, tail = _results(device)
    assert case in records, f"the child died before reporting {case!r} (a crash in this case?); {tail}"
    rec = records[case]
    exc, fragments = EXPECT[case]
    if exc is None:
        assert rec["exc"] is None, f"{case}: raised {rec['exc']}: {rec['msg']}"
        assert rec["value"] is True, f"{case}: pooled a wrong result"
        return
    assert rec["exc"] == exc, f"{case}: expected {exc}, got {rec['exc']}: {rec['msg']!r}"
    for frag in fragments:
        assert frag in rec["msg"], f"{case}: {frag!r} not in the message {rec['msg']!r}"


def test_child_survives_all_cases(device):
    records, tail = _results(device)
    assert "_after" in records, f"the child did not finish; {tail}"
    assert records["_after"]["value"] is True, "a fresh plan pooled wrongly after the bad cases (heap damaged?)"


# ------------------------------------------------------------------------------------------- good plans, in process
def test_built_plans_pass_the_full_validation(device):
    for grid in (GRID, BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))):  # nz = 1, nz = 4
        for empty in (None, 0):
            depth, feat, geom = inputs(device, grid=grid, empty_sample=empty)
            plan = build_pool_plan(geom, grid)
            plan.validate()  # the builder's output satisfies every invariant the validation checks
    outside = build_pool_plan(torch.full((1, 2, 3, 2, 3, 3), 100.0, device=device), GRID)
    assert outside.num_points == 0
    outside.validate()


def test_hand_built_copy_is_validated_once_and_pools_like_the_original(device):
    depth, feat, geom = inputs(device)
    plan = build_pool_plan(geom, GRID)
    copy = hand_built(plan)
    assert "seal" not in copy._cache
    out = bev_pool(depth, feat, copy)
    seal = copy._cache["seal"]
    assert torch.equal(out, bev_pool(depth, feat, plan)) and same_as_reference(out, depth, feat, geom)
    for _ in range(3):
        bev_pool(depth, feat, copy)
    assert copy._cache["seal"] is seal  # validated once: later calls only compare the seal


def test_sealed_plan_is_not_validated_again(device):
    depth, feat, geom = inputs(device)
    plan = build_pool_plan(geom, GRID)
    seal = plan._cache["seal"]
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    for _ in range(3):
        torch.autograd.grad(bev_pool(d, f, plan).sum(), (d, f))
        with torch.no_grad():
            bev_pool(depth, feat, plan)
    assert plan._cache["seal"] is seal


def test_replace_copy_has_its_own_cache(device):
    # the copy of a plan whose schedule is cached builds its own (here: with chunks), instead of the original's
    depth, feat, geom = inputs(device, shape=(2, 2, 6, 3, 4))
    plan = build_pool_plan(geom, GRID)
    bev_pool(depth, feat, plan)
    assert plan.schedule()[1].shape[1] == 0  # no cell of more than 64 runs
    chunked = dataclasses.replace(plan, max_chunk=1)
    assert chunked._cache is not plan._cache and "schedule" not in chunked._cache
    out = bev_pool(depth, feat, chunked)
    assert chunked.schedule()[1].shape[1] > 0 and plan.schedule()[1].shape[1] == 0
    torch.testing.assert_close(out, bev_pool(depth, feat, plan), rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="device syncs are a CUDA matter")
def test_sealed_plan_calls_do_not_sync():
    dev = torch.device("cuda")
    depth, feat, geom = inputs(dev)
    plan = build_pool_plan(geom, GRID)
    copy = hand_built(plan)
    d, f = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True)
    for p in (plan, copy):  # first calls: validation (the copy) and the runs / schedule / backward arrays, which sync
        torch.autograd.grad(bev_pool(d, f, p).sum(), (d, f))
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for p in (plan, copy):
            with torch.no_grad():
                bev_pool(depth, feat, p)
            bev_pool(d, f, p)
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_plans_built_and_used_under_inference_mode(device):
    depth, feat, geom = inputs(device)
    with torch.inference_mode():
        plan = build_pool_plan(geom, GRID)  # its arrays keep version counters: the seal still sees in-place writes
        assert same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)
        plan.ranks[2, -1] = FAR
        with pytest.raises(ValueError, match=r"plan.ranks_bev must lie in \[0, 192\)"):
            bev_pool(depth, feat, plan)
    plan = build_pool_plan(geom, GRID)
    with torch.inference_mode():  # a plan built outside, its derived arrays first built inside
        assert same_as_reference(bev_pool(depth, feat, plan), depth, feat, geom)
        hand = hand_built(plan)  # its tensors made here are inference tensors: refused by name
        with pytest.raises(ValueError, match="plan.ranks must not be an inference tensor"):
            bev_pool(depth, feat, hand)


@pytest.mark.parametrize("max_chunk", [0, 2, 64])
@pytest.mark.parametrize("seed", range(6))
def test_the_built_plan_is_the_loop_over_the_points_and_the_validated_path_agrees(seed, max_chunk):
    """``build_pool_plan``'s plan is the one a loop over the points builds (kept points sorted by cell, ties in
    (b, n, hw, d) order; the cells' intervals), and its runs, schedule and pixel-sorted runs are those that the same
    ranks give through the validated path (a hand-made copy: validated in full, its arrays built anew)."""
    import dataclasses

    import numpy as np

    g = torch.Generator().manual_seed(seed)
    B, N, D, fH, fW = 2, 2, 5, 6, 8  # about 7 kept points a cell: cells of many runs, chunked at max_chunk = 2
    grid = BEVGrid((-4.0, 4.0, 2.0), (-4.0, 4.0, 1.0), (-2.0, 2.0, 2.0))
    geom = torch.rand(B, N, D, fH, fW, 3, generator=g) * 12 - 6  # about half outside the grid
    if seed % 2:  # rays: depth bins along a line, so that runs are longer than one point
        base, step = torch.rand(B, N, 1, fH, fW, 3, generator=g) * 8 - 4, torch.rand(B, N, 1, fH, fW, 3, generator=g)
        geom = base + step * torch.arange(D, dtype=torch.float32).view(1, 1, D, 1, 1, 1) * 0.3
    geom.view(-1, 3)[:: 7] = float("nan")
    geom.view(-1, 3)[3:: 11, 1] = 4.0  # on the upper bound: outside
    geom.view(-1, 3)[5:: 13, 0] = -4.0  # on the lower bound: inside
    plan = build_pool_plan(geom, grid, max_chunk=max_chunk)
    # the loop: each point of (b, n, hw, d) order, kept if inside, then a stable sort by cell
    pts = geom.reshape(B * N, D, fH * fW, 3).transpose(1, 2).reshape(-1, 3).numpy().astype(np.float64)
    lo = np.array([grid.xbound[0], grid.ybound[0], grid.zbound[0]])
    hi = np.array([grid.xbound[1], grid.ybound[1], grid.zbound[1]])
    dx = np.array([grid.xbound[2], grid.ybound[2], grid.zbound[2]])
    nz, ny, nx = grid.shape_zyx
    rows = []
    for p0, q in enumerate(pts):
        if not (np.all(q >= lo) and np.all(q < hi)):
            continue
        ix, iy, iz = np.minimum(np.floor((q - lo) / dx).astype(int), [nx - 1, ny - 1, nz - 1])
        ray, d = divmod(p0, D)
        bn, hw = divmod(ray, fH * fW)
        cell = ((bn // N * nz + iz) * ny + iy) * nx + ix
        rows.append((cell, p0, (bn * D + d) * fH * fW + hw, ray))
    rows.sort(key=lambda r: (r[0], r[1]))
    want = np.array([[r[2] for r in rows], [r[3] for r in rows], [r[0] for r in rows]]).reshape(3, -1)
    assert np.array_equal(plan.ranks.numpy(), want)
    cells = want[2]
    starts = [i for i in range(len(cells)) if i == 0 or cells[i] != cells[i - 1]]
    lengths = np.diff(starts + [len(cells)])
    assert plan.intervals.tolist() == [starts, lengths.tolist()] or (not starts and plan.intervals.shape == (2, 0))
    # the same ranks through the validated path (no counts from the build)
    other = dataclasses.replace(plan, ranks=plan.ranks.clone(), intervals=plan.intervals.clone())
    other.validate()
    assert torch.equal(plan.runs(), other.runs())
    for a, b in zip(plan.schedule() + plan.feat_runs(), other.schedule() + other.feat_runs()):
        assert a.dtype == b.dtype == torch.int32 and torch.equal(a, b)
    assert torch.equal(plan._cell_rows(), other._cell_rows()) and torch.equal(plan._pixel_rows(), other._pixel_rows())


def test_device_constants_are_made_once_per_key(device):
    """The grid's bounds and the aranges the ops search in stay on the device between calls (on CUDA each made anew
    would be a copy or a launch per call): the same tensors for the same key, new ones for another key, and the
    values asked for."""
    from dgbev_warp.ops.pool_plan import arange_int32, grid_bounds

    grid = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 0.5), (-2.0, 2.0, 4.0))
    first = grid_bounds(grid, torch.float32, device)
    again = grid_bounds(grid, torch.float32, device)
    assert all(a is b for a, b in zip(first, again))
    lo, hi, step, upper = first
    assert lo.tolist() == [-4.0, -3.0, -2.0] and hi.tolist() == [4.0, 3.0, 2.0] and step.tolist() == [1.0, 0.5, 4.0]
    assert upper.tolist() == [7, 11, 0] and lo.device.type == torch.device(device).type
    other = grid_bounds(grid, torch.float64, device)
    assert other[0].dtype == torch.float64 and other[0] is not first[0]
    assert arange_int32(5, device) is arange_int32(5, device)
    assert arange_int32(5, device).tolist() == list(range(5)) and arange_int32(6, device).shape == (6,)
