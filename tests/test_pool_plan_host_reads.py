"""How often a plan's build and preparation read values back to the host (each read is a device sync on CUDA),
counted on the CPU for both of the builders' algorithms (``plan_arrays.COUNTS_FIRST``): every torch call that hands a
value to Python (``tolist``, ``item``, ``bool``/``int``/``float`` of a tensor) and every op whose output size depends
on values (``nonzero``, ``unique``, boolean-mask indexing, ``repeat_interleave`` without ``output_size``,
``masked_select``), which on CUDA reads that size back. Counting first, a build is one read and a preparation one
more; reading per array (the default), the bench rig's build and preparation read six times; a pooling call with the
prepared plan reads nothing either way. And the two algorithms build the same arrays."""
from __future__ import annotations

import contextlib

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from dgbev_warp.bench import bench_pool
from dgbev_warp.grid import BEVGrid
import dgbev_warp.ops.plan_arrays as PA
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
from test_bev_pool import GRID, make_inputs

aten = torch.ops.aten
_SIZED_BY_VALUES = {aten.nonzero.default, aten.unique_consecutive.default, aten._unique2.default,
                    aten.unique_dim.default, aten.masked_select.default, aten._local_scalar_dense.default}


class _Reads(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _SIZED_BY_VALUES:
            self.ops.append(str(func))
        elif func in (aten.index.Tensor, aten.index_put_.default, aten.index_put.default) and any(
                isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or ())):
            self.ops.append(f"{func} with a boolean mask")
        elif func is aten.repeat_interleave.Tensor and kwargs.get("output_size") is None:
            self.ops.append(f"{func} without output_size")
        return func(*args, **kwargs)


@contextlib.contextmanager
def counted(monkeypatch, counts_first: bool = True):
    """Count the host reads inside the block, the builders counting first (or not): ``reads.ops`` lists each read
    with what made it."""
    reads = _Reads()
    monkeypatch.setattr(PA, "COUNTS_FIRST", counts_first)
    for name in ("tolist", "item", "__bool__", "__int__", "__float__", "__index__"):
        original = getattr(torch.Tensor, name)

        def counting(self, *a, _original=original, _name=name, **k):
            reads.ops.append(f"Tensor.{_name}")
            return _original(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, name, counting)
    with reads:
        yield reads
    monkeypatch.undo()


@pytest.mark.parametrize("mode,max_chunk", [("random", 64), ("dense", 2), ("dense", 0), ("outside", 64)])
def test_a_build_reads_once_and_a_preparation_once_more(monkeypatch, mode, max_chunk):
    torch.manual_seed(2)
    depth, feat, geom = make_inputs((2, 3, 6, 3, 5), 8, torch.device("cpu"), mode)
    with counted(monkeypatch) as reads:
        plan = build_pool_plan(geom, GRID, max_chunk=max_chunk)
    assert reads.ops == ["Tensor.tolist"], reads.ops
    with counted(monkeypatch) as reads:
        plan.prepare(backward=True)
    # (a plan without points has nothing to prepare: no read)
    assert reads.ops == (["Tensor.tolist"] if plan.num_points else []), reads.ops
    d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    with counted(monkeypatch) as reads:
        out = bev_pool(d, f, plan)
        torch.autograd.grad(out, (d, f), torch.ones_like(out))
    assert reads.ops == [], reads.ops


def test_the_bench_rigs_plan_reads_twice_in_all():
    """The six-camera rig of the bench (many cells, chunked ones among them): build and preparation, two reads."""
    geom = bench_pool.geometry(1, torch.device("cpu"))
    mp = pytest.MonkeyPatch()
    try:
        with counted(mp) as reads:
            build_pool_plan(geom, BEVGrid()).prepare(backward=True)
    finally:
        mp.undo()
    assert reads.ops == ["Tensor.tolist", "Tensor.tolist"], reads.ops


@pytest.mark.parametrize("counts_first", [False, True])
def test_a_pooling_call_with_a_prepared_plan_reads_nothing(monkeypatch, counts_first):
    torch.manual_seed(3)
    depth, feat, geom = make_inputs((2, 3, 6, 3, 5), 8, torch.device("cpu"), "random")
    monkeypatch.setattr(PA, "COUNTS_FIRST", counts_first)
    plan = build_pool_plan(geom, GRID).prepare(backward=True)
    d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
    with counted(monkeypatch, counts_first) as reads:
        out = bev_pool(d, f, plan)
        torch.autograd.grad(out, (d, f), torch.ones_like(out))
    assert reads.ops == [], reads.ops


def test_reading_per_array_the_bench_rigs_plan_reads_six_times():
    """The default algorithm on the bench rig: the build reads the kept points' and the cells' counts where
    ``nonzero`` and ``unique_consecutive`` make them, the preparation the runs', the schedule's and the pixel groups'
    (a sync each on CUDA; a regression that adds one shows here)."""
    geom = bench_pool.geometry(1, torch.device("cpu"))
    mp = pytest.MonkeyPatch()
    try:
        with counted(mp, counts_first=False) as reads:
            plan = build_pool_plan(geom, BEVGrid())
        assert len(reads.ops) == 2, reads.ops
        with counted(mp, counts_first=False) as reads:
            plan.prepare(backward=True)
        assert len(reads.ops) == 4, reads.ops
    finally:
        mp.undo()


def test_the_counter_sees_the_reads_it_is_meant_to(monkeypatch):
    """The counter itself: each kind of read it claims to see, seen."""
    x = torch.tensor([0, 1, 1, 3])
    with counted(monkeypatch) as reads:
        x.tolist()
        bool(x[0])
        torch.nonzero(x)
        torch.unique_consecutive(x)
        x[x > 0]
        torch.repeat_interleave(x, x)
    kinds = " | ".join(reads.ops)
    for what in ("Tensor.tolist", "Tensor.__bool__", "nonzero", "unique_consecutive", "boolean mask",
                 "without output_size"):
        assert what in kinds, (what, reads.ops)


def _plan_arrays(plan):
    plan.prepare(backward=True)
    return [plan.ranks, plan.intervals, plan._runs(), *plan._schedule(), *plan._feat_runs(), plan._cell_rows(),
            plan._pixel_rows(), plan._run_order(), plan._covered()]


@pytest.mark.parametrize("mode", ["random", "dense", "single", "outside", "boundary"])
@pytest.mark.parametrize("max_chunk", [0, 1, 3, 64])
def test_both_algorithms_build_the_same_plan(monkeypatch, mode, max_chunk):
    torch.manual_seed(11)
    _, _, geom = make_inputs((2, 3, 5, 3, 4), 4, torch.device("cpu"), mode)
    monkeypatch.setattr(PA, "COUNTS_FIRST", False)
    plain = _plan_arrays(build_pool_plan(geom, GRID, max_chunk=max_chunk))
    monkeypatch.setattr(PA, "COUNTS_FIRST", True)
    scanned = _plan_arrays(build_pool_plan(geom, GRID, max_chunk=max_chunk))
    for a, b in zip(plain, scanned, strict=True):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_both_algorithms_build_the_same_plan_of_the_bench_rig(monkeypatch):
    geom = bench_pool.geometry(1, torch.device("cpu"))
    monkeypatch.setattr(PA, "COUNTS_FIRST", False)
    plain = _plan_arrays(build_pool_plan(geom, BEVGrid()))
    monkeypatch.setattr(PA, "COUNTS_FIRST", True)
    scanned = _plan_arrays(build_pool_plan(geom, BEVGrid()))
    assert plain[4].shape[1] > 0  # (chunked cells among them)
    for a, b in zip(plain, scanned, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("n,seed", [(0, 0), (1, 1), (7, 2), (1000, 3)])
def test_where_true_is_nonzero(n, seed):
    flags = torch.rand(n, generator=torch.Generator().manual_seed(seed)) < 0.3
    assert torch.equal(PA.where_true(flags, int(flags.sum())), torch.nonzero(flags).squeeze(1))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="device syncs are a CUDA matter")
def test_on_cuda_a_build_and_a_preparation_sync_as_counted_on_the_cpu():
    """The same counts on CUDA, by torch's sync debug mode (each synchronising call, wherever torch makes it):
    counting first one and one, reading per array two and four."""
    from dgbev_warp.bench.timing import sync_sites

    dev = torch.device("cuda")
    geom = bench_pool.geometry(1, dev)
    build_pool_plan(geom, BEVGrid()).prepare()  # (warm-up: Warp and torch initialised, kernels loaded)
    for counts_first, want in ((True, (1, 1)), (False, (2, 4))):
        PA.COUNTS_FIRST = counts_first
        try:
            plans = []
            got = (sum(sync_sites(lambda: plans.append(build_pool_plan(geom, BEVGrid())), dev).values()),
                   sum(sync_sites(lambda: plans[0].prepare(backward=True), dev).values()))
        finally:
            PA.COUNTS_FIRST = False
        assert got == want, (counts_first, got)
