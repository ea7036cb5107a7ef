"""The order the pooling kernels can take cells, pixels and runs in (``plan_arrays.LOCALITY_ORDER``:
cell_locality_order, pixel_locality_order, runs_in_cell_order): permutations that follow the image columns' rays,
checked against loops written here, and the op's results, which must not depend on them (the same bits as in plan
order, the default)."""
from __future__ import annotations

import itertools

import pytest
import torch

import dgbev_warp.ops.plan_arrays as PA
import dgbev_warp.ops.pool_plan as PP
from dgbev_warp.bench import bench_pool
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from test_bev_pool import GRID, make_inputs


def test_ray_major_key_numbers_camera_column_depth_row():
    shape = (2, 3, 4, 2, 5)  # B, N, D, fH, fW
    B, N, D, fH, fW = shape
    flat, want = [], []
    for b, n, d, h, w in itertools.product(range(B), range(N), range(D), range(fH), range(fW)):
        flat.append((((b * N + n) * D + d) * fH + h) * fW + w)  # depth's own layout [B, N, D, fH, fW]
        want.append((((b * N + n) * fW + w) * D + d) * fH + h)
    got = PA.ray_major_key(torch.tensor(flat, dtype=torch.int32), shape)
    assert got.tolist() == want
    assert sorted(want) == list(range(B * N * D * fH * fW))  # a renumbering: every key once


def test_pixel_locality_order_goes_column_by_column():
    shape = (2, 2, 3, 4, 5)
    B, N, _, fH, fW = shape
    want = [(bn * fH + h) * fW + w for bn in range(B * N) for w in range(fW) for h in range(fH)]
    assert PA.pixel_locality_order(shape).tolist() == want


def _plan(seed=0, mode="random", shape=(2, 3, 4, 3, 5)):
    torch.manual_seed(seed)
    _, _, geom = make_inputs(shape, 4, torch.device("cpu"), mode)
    return PP.build_pool_plan(geom, GRID).prepare()


@pytest.mark.parametrize("mode", ["random", "dense", "single", "outside"])
def test_cell_order_puts_cells_by_their_first_points_key_then_the_empty_ones(mode):
    plan = _plan(mode=mode)
    runs, rd = plan.runs(), plan.ranks_depth
    b, nz, ny, nx = plan.bev_shape
    n_cells = b * nz * ny * nx
    cells, starts, lengths = PA.cell_intervals(runs)
    order = PA.cell_locality_order(cells, runs[0][starts.long()], rd, plan.input_shape, n_cells).tolist()
    # oracle: each non-empty cell's first point (the first point of its first run, runs sorted by cell)
    first_point = {}
    for j in range(runs.shape[1]):
        first_point.setdefault(int(runs[2, j]), int(runs[0, j]))
    keys = PA.ray_major_key(rd, plan.input_shape).tolist()
    full = sorted(first_point, key=lambda c: keys[first_point[c]]) + [c for c in range(n_cells) if c not in first_point]
    assert order == full


@pytest.mark.parametrize("mode", ["random", "dense"])
def test_runs_in_cell_order_walks_each_cell_in_turn(mode):
    plan = _plan(seed=3, mode=mode)
    runs = plan.runs()
    R = runs.shape[1]
    b, nz, ny, nx = plan.bev_shape
    n_cells = b * nz * ny * nx
    cells, starts, lengths = PA.cell_intervals(runs)
    order = torch.randperm(n_cells, generator=torch.Generator().manual_seed(1))
    got = PA.runs_in_cell_order(cells, starts, lengths, order, R).tolist()
    by_cell = {}
    for j in range(R):
        by_cell.setdefault(int(runs[2, j]), []).append(j)
    assert got == [j for c in order.tolist() for j in by_cell.get(c, [])]
    assert sorted(got) == list(range(R))


@pytest.mark.parametrize("mode,C", [("random", 8), ("dense", 8), ("random", 16), ("random", 5)])
def test_results_do_not_depend_on_the_order_bit_for_bit(device, monkeypatch, mode, C):
    shape = (2, 3, 6, 3, 5)
    torch.manual_seed(7)
    depth, feat, geom = make_inputs(shape, C, device, mode)
    with monkeypatch.context() as m:
        m.setattr(PA, "LOCALITY_ORDER", True)
        plans = {"locality": PP.build_pool_plan(geom, GRID, max_chunk=4).prepare()}
    plans["plain"] = PP.build_pool_plan(geom, GRID, max_chunk=4).prepare()  # (the default: plan order)
    # the two plans really take their cells in different orders
    assert not torch.equal(plans["locality"]._cell_rows(), plans["plain"]._cell_rows())
    results = {}
    for name, plan in plans.items():
        d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
        out = bev_pool(d, f, plan)
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(5)).to(device)
        results[name] = (out.detach().contiguous(), *torch.autograd.grad(out, (d, f), g))
    for a, b in zip(results["locality"], results["plain"]):
        assert torch.equal(a, b)


def test_the_order_groups_cells_that_read_the_same_feature_rows():
    """What the order is for: on the bench's six-camera rig, a window of consecutive cells (about what one block of
    GPU threads sums together) reads far fewer distinct feature rows in the locality order than in the plan's."""
    plan = PP.build_pool_plan(bench_pool.geometry(1, torch.device("cpu")), BEVGrid()).prepare()
    runs = plan.runs()
    b, nz, ny, nx = plan.bev_shape
    n_cells = b * nz * ny * nx
    cells, starts, lengths = PA.cell_intervals(runs)
    order = PA.cell_locality_order(cells, runs[0][starts.long()], plan.ranks_depth, plan.input_shape, n_cells)
    pixels_of = [set() for _ in range(n_cells)]
    for cell, pixel in zip(runs[2].tolist(), runs[3].tolist()):
        pixels_of[cell].add(pixel)

    def distinct_per_window(cell_list, window=12):
        nonempty = [c for c in cell_list if pixels_of[c]]
        counts = [len(set().union(*(pixels_of[c] for c in nonempty[i:i + window])))
                  for i in range(0, len(nonempty) - window, window)]
        return sum(counts) / len(counts)

    plain, local = distinct_per_window(list(range(n_cells))), distinct_per_window(order.tolist())
    assert local < 0.5 * plain, (local, plain)
