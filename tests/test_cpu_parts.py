"""CPU launches in concurrent parts (warp_runtime.PartedLaunch): the plan path's kernels split over item ranges on
several threads give the single launch's results bit for bit, and the ranges cover every item once."""
from __future__ import annotations

import pytest
import torch

import dgbev_warp.warp_runtime as wr
from dgbev_warp.ops.bev_pool import _program, bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_reference
from test_bev_pool import GRID, GRID_Z, make_inputs


@pytest.mark.parametrize("n,parts", [(1, 1), (5, 2), (7, 7), (3, 8), (1000, 3), (10, 4)])
def test_balanced_ranges_cover_every_item_once(n, parts):
    g = torch.Generator().manual_seed(n * 31 + parts)
    for work in (None, torch.rand(n, generator=g), torch.zeros(n), (torch.rand(n, generator=g) < 0.1).float() * 50):
        ranges = wr.balanced_ranges(n, parts, work)
        assert ranges[0][0] == 0 and ranges[-1][1] == n
        assert all(a < b for a, b in ranges), ranges  # non-empty
        assert all(ranges[k][1] == ranges[k + 1][0] for k in range(len(ranges) - 1))  # consecutive
        assert len(ranges) == min(parts, n)
        if work is not None and len(ranges) > 1 and float(work.sum()) > 0:
            # about equal work: no part holds more than its share plus the largest single item
            share = float(work.sum()) / len(ranges)
            assert max(float(work[a:b].sum()) for a, b in ranges) <= share + float(work.max()) + 1e-9


def test_cpu_parts_follow_the_threads_and_the_minimum(monkeypatch):
    n = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        assert wr.cpu_parts(10 * wr.MIN_ITEMS_PER_PART, torch.device("cpu")) == 3
        assert wr.cpu_parts(2 * wr.MIN_ITEMS_PER_PART, torch.device("cpu")) == 2
        assert wr.cpu_parts(wr.MIN_ITEMS_PER_PART - 1, torch.device("cpu")) == 1
        assert wr.cpu_parts(10 ** 9, torch.device("cuda")) == 1
    finally:
        torch.set_num_threads(n)


def test_side_by_side_runs_everything_and_raises_the_first_error():
    seen = []
    wr.run_side_by_side([lambda i=i: seen.append(i) for i in range(4)])
    assert sorted(seen) == [0, 1, 2, 3]

    def boom():
        raise ValueError("part 2 failed")

    done = []
    with pytest.raises(ValueError, match="part 2 failed"):
        wr.run_side_by_side([lambda: done.append(0), lambda: done.append(1), boom])
    assert sorted(done) == [0, 1]  # the other parts still ran to the end


def _grads(depth, feat, plan, g):
    d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    out = bev_pool(d, f, plan)
    dd, ff = torch.autograd.grad(out, (d, f), g)
    return out.detach().contiguous(), dd, ff


@pytest.mark.parametrize("threads", [2, 3])
@pytest.mark.parametrize("case", ["random", "dense", "nz4", "chunks"])
def test_parts_give_the_single_launch_results_bit_for_bit(monkeypatch, threads, case):
    torch.manual_seed(threads)
    shape, C, grid, chunk = (3, 2, 6, 4, 5), 8, GRID, 64
    mode = "dense" if case == "dense" else "random"
    if case == "nz4":
        grid = GRID_Z
    if case == "chunks":
        mode, chunk = "dense", 4  # long cells in chunks, then the chunk reduction
    depth, feat, geom = make_inputs(shape, C, "cpu", mode, grid=grid)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        monkeypatch.setattr(wr, "MIN_ITEMS_PER_PART", 10 ** 9)
        one = build_pool_plan(geom, grid, max_chunk=chunk)
        g = torch.randn(bev_pool(depth, feat, one).shape)
        single = _grads(depth, feat, one, g)
        monkeypatch.setattr(wr, "MIN_ITEMS_PER_PART", 1)
        parted = build_pool_plan(geom, grid, max_chunk=chunk)
        split = _grads(depth, feat, parted, g)
    finally:
        torch.set_num_threads(n)
    prog = _program(parted, torch.float32, C, torch.device("cpu"))
    launches = [prog.weights, *(s for s, _ in prog.sums), *prog._bwd]
    assert all(isinstance(x, wr.PartedLaunch) and len(x.parts) > 1 for x in launches), "the launches were not split"
    for a, b, name in zip(single, split, ("out", "grad_depth", "grad_feat")):
        assert torch.equal(a, b), name
    ref = bev_pool_reference(depth, feat, geom, grid)
    torch.testing.assert_close(split[0], ref.contiguous(), rtol=1e-5, atol=1e-5)


def _parts_in_a_child(q):
    seen = []
    wr.run_side_by_side([lambda i=i: seen.append(i) for i in range(2)])  # one pool thread: the size the parent made
    q.put(sorted(seen))


def test_a_forked_child_runs_its_parts():
    """A process forked after the pool was made (a DataLoader worker, a fork-started helper) runs parts on a pool of
    its own: the parent's pool threads do not exist in the child, and a task given to them would never run."""
    import multiprocessing as mp

    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork start method on this platform")
    wr.run_side_by_side([lambda: None, lambda: None])  # the parent's pool exists, its one thread started
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_parts_in_a_child, args=(q,))
    p.start()
    p.join(30)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive, "the child hung on its parts"
    assert p.exitcode == 0 and q.get(timeout=5) == [0, 1]
