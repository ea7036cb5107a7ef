"""Kernel-only timings of the BEV pooling op's kernels at the bench size, with the schedule and channel grouping as
parameters: what decides ``max_chunk`` and the channels per thread on a device.

    python -m dgbev_warp.bench.pool_sweep [--device cuda] [--batch 8]

Geometry and sizes are :mod:`dgbev_warp.bench.bench_pool`'s (N = 6, D = 112, 16×44 feature map, C = 80, 128×128
BEV), fp32 unless noted. Each kernel is recorded once with ``wp.launch(record_cmd=True)`` and relaunched ``ITERS``
times between two CUDA events (``time.perf_counter`` on the CPU); the median over ``REPS`` windows is printed, µs
per launch (no op layer, no validation, no host work besides the launches). Rows:

* ``memset``: the ``torch.zeros`` of the forward's output ``[B·128·128, C]``.
* ``fwd weights``: one thread per run (the depth bins of one ray in one cell) sums its depths.
* ``fwd sums, 4 ch/thread, max_chunk L``: one thread per (cell, 4 channels) over the cell's runs, cells of more
  than L runs in chunks, then each cell's chunks in order (``L = 0``: one pass); what the op launches on CUDA.
* ``fwd sums, 16 ch/thread``: the same with four quads per thread; what the op launches on the CPU.
* ``fwd sums fp16``: float16 features (half the gathered bytes), weights in float32.
* ``fwd total``: memset + weights + sums at the op's ``max_chunk`` and channel grouping for this device.
* ``bwd feat``: weights in pixel order + one thread per (pixel, 4 channels) over the pixel's runs.
* ``bwd depth``: one thread per run, a dot product over the channels.
* ``… plan order`` / ``… locality order``: the op's schedules (every cell or pixel, no memset), the cells, pixels and
  runs taken in plan order or in the op's locality order (``cell_locality_order``, ``pixel_locality_order``,
  ``runs_in_cell_order``: neighbouring threads read the same rows), and the backward's first launch as the op
  launches it; the same sums in another order, so each row must match the op's output bit for bit. ``--orders``
  times these rows only.
* ``drop-in fwd``: ``bev_pool_v2``'s forward on BEVDet's arrays (the plan's points as BEVDet's intervals, one per
  cell): the point check (every rank in range, ``ranks_bev`` non-decreasing), then the interval sums, four channels
  per thread (what the op launches for float32, C % 4 == 0) or one (other dtypes and channel counts), each as the
  op runs them after a passed point check and as it runs them for arrays that failed it (every point checked as it
  is summed); beside them BEVDet's own forward kernel (the baseline's, built with nvcc; CUDA only) on the same
  arrays. ``--dropin`` times these rows only.
* ``--frustum`` (the frustum plan's kernels) and ``--max-registers`` (kernels compiled with register caps): see
  :mod:`dgbev_warp.bench.pool_sweep_caps`.

Every row's output is checked against the op's (``max|diff|``) before it is timed.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
import warp as wp

from dgbev_warp.bench import bench_pool
from dgbev_warp.bench.pool_sweep_caps import first_bwd_launch, frustum_rows, parse_caps, plan_cap_rows
from dgbev_warp.bench.timing import device_name
from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.plan_arrays import (MAX_CHUNK, cell_intervals, cell_locality_order, cell_schedule, every_row,
                                        pixel_locality_order, runs_in_cell_order)
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.warp_runtime import init, to_warp, warp_device, warp_stream

ITERS, REPS = 100, 7  # CUDA; the CPU takes 2 x 3


def timer(dev: torch.device, iters: int, reps: int):
    def run(fn) -> float:
        for _ in range(3):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        per = []
        for _ in range(reps):
            if dev.type == "cuda":
                s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                s.record()
                for _ in range(iters):
                    fn()
                e.record()
                e.synchronize()
                per.append(s.elapsed_time(e) * 1000.0 / iters)
            else:
                t0 = time.perf_counter()
                for _ in range(iters):
                    fn()
                per.append((time.perf_counter() - t0) * 1e6 / iters)
        return statistics.median(per)
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.pool_sweep", description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=8, help="samples of the 6-camera rig (default 8)")
    ap.add_argument("--dropin", action="store_true", help="only the drop-in forward rows")
    ap.add_argument("--orders", action="store_true",
                    help="only the rows that time the op's schedules in plan order and in locality order")
    ap.add_argument("--frustum", action="store_true", help="only the frustum plan's forward and backward kernels")
    ap.add_argument("--max-registers", default="", metavar="N[,N...]",
                    help="also time the kernels compiled with these register caps (cuda_max_registers): the "
                         "frustum rows with --frustum, else the plan path's forward sums and first backward launch "
                         "only")
    a = ap.parse_args(argv)
    caps = parse_caps(a.max_registers)
    dev, B = torch.device(a.device), a.batch
    iters, reps = (ITERS, REPS) if dev.type == "cuda" else (2, 3)
    init()
    wdev, stream = warp_device(dev), (warp_stream(dev) if dev.type == "cuda" else None)
    t = timer(dev, iters, reps)
    torch.manual_seed(0)
    geom = bench_pool.geometry(B, dev)
    plan = build_pool_plan(geom, BEVGrid())
    _, nz, ny, nx = plan.bev_shape
    n_cells, C = B * nz * ny * nx, 80
    quads = C // 4
    depth = torch.rand(B, 6, 112, 16, 44, device=dev).softmax(2).contiguous().requires_grad_(True)
    feat = torch.randn(B, 6, 16, 44, C, device=dev).requires_grad_(True)
    grad_out = torch.randn(n_cells, C, device=dev)  # [n_cells, C], cell-major like the op's output rows
    out_op = bev_pool(depth, feat, plan)  # [B, C, ny, nx] (nz = 1)
    ref = out_op.permute(0, 2, 3, 1).reshape(n_cells, C).detach()
    gd_ref, gf_ref = torch.autograd.grad(out_op, (depth, feat), grad_out.view(B, ny, nx, C).permute(0, 3, 1, 2))
    depth, feat = depth.detach(), feat.detach()
    runs = plan.runs()  # [4, R]: start, length, cell, pixel
    R = runs.shape[1]
    print(f"device {dev} ({device_name(dev)}), B={B}: {plan.num_points} points in {R} runs "
          f"({plan.num_points / R:.2f} points/run), {plan.num_intervals} non-empty cells of {n_cells}; "
          f"kernel-only µs per launch, median of {reps} x {iters}", flush=True)

    def rec(kernel, dim, args):
        return wp.launch(kernel, dim=dim, inputs=args, device=wdev, stream=stream, record_cmd=True)

    def launch_all(cmds):
        for c in cmds:
            c.launch(stream=stream)

    def show(name, us, diff=None):
        print(f"  {name:52s} {us:9.1f}" + ("" if diff is None else f"   max|diff| {diff:.2e}"), flush=True)

    def diff_of(x, y) -> float:
        return float((x.float() - y.float()).abs().max())

    v4 = lambda x, vt=wp.vec4f: to_warp(x.view(-1, 4), vt)  # noqa: E731
    out = torch.empty(n_cells, C, device=dev)
    if a.dropin:
        dropin_rows(dev, plan, depth, feat, ref, n_cells, C, rec, t, show, diff_of)
        return 0
    if a.frustum:
        frustum_rows(dev, geom, BEVGrid(), depth, feat, grad_out, rec, t, show, diff_of, caps)
        return 0
    show("memset (torch.zeros of the output)", t(lambda: out.zero_()))

    w = torch.empty(R, device=dev)
    ranks_depth = to_warp(plan.ranks_depth)
    cmd_w = rec(K.run_weight_kernel, R, [to_warp(depth.view(-1)), ranks_depth, to_warp(runs[0]), to_warp(runs[1]),
                                         to_warp(w)])
    show("fwd weights (one thread per run)", t(lambda: cmd_w.launch(stream=stream)))
    cmd_w.launch(stream=stream)

    def sum_cmds(kernel, per_thread, rows, rows_t, run_row, sched, dst, dst_t, weights=w):
        """The op's launches for one interval schedule: direct intervals, chunks into partials, chunk sums."""
        direct, chunks, long = sched
        part = torch.empty(chunks.shape[1], C, device=dev)
        cmds = []
        for s, o in ((direct, v4(dst, dst_t)), (chunks, v4(part))):
            if s.shape[1]:
                cmds.append(rec(kernel, s.shape[1] * (C // per_thread),
                                [to_warp(weights), v4(rows, rows_t), to_warp(run_row), to_warp(s[0]), to_warp(s[1]),
                                 to_warp(s[2]), quads, o]))
        if long.shape[1]:
            cmds.append(rec(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                            [v4(part), to_warp(long[0]), to_warp(long[1]), to_warp(long[2]), quads, v4(dst, dst_t)]))
        return cmds

    if caps:
        plan_cap_rows(dev, plan, depth, feat, grad_out, ref, gd_ref, w, rec, t, show, diff_of, sum_cmds, caps)
        return 0
    op_kernel = (K.run_sum_vec4x4_kernel, 16) if dev.type == "cpu" else (K.run_sum_vec4_kernel, 4)
    if a.orders:
        order_rows(dev, plan, depth, feat, grad_out, ref, gf_ref, gd_ref, n_cells, C, rec, t, show, diff_of, sum_cmds,
                   op_kernel, launch_all, stream)
        return 0
    op_cmds = None
    for kernel, per, label in ((K.run_sum_vec4_kernel, 4, "4 ch/thread"), (K.run_sum_vec4x4_kernel, 16,
                                                                             "16 ch/thread")):
        for L in ((0, 16, 32, 64, 128) if per == 4 else (0, 64)):
            sched = cell_schedule(runs, L)
            cmds = sum_cmds(kernel, per, feat, wp.vec4f, runs[3], sched, out, wp.vec4f)
            out.zero_()
            launch_all(cmds)
            show(f"fwd sums, {label}, max_chunk {L} ({sched[1].shape[1]} chunks)", t(lambda: launch_all(cmds)),
                 diff_of(out, ref))
            if (kernel, per) == op_kernel and L == MAX_CHUNK:
                op_cmds = cmds
    fh = feat.half()
    oh = torch.zeros(n_cells, C, device=dev, dtype=torch.float16)
    vh = K.VEC4["float16"][1]
    cmds = sum_cmds(K.run_sum_vec4_kernel, 4, fh, vh, runs[3], cell_schedule(runs, MAX_CHUNK), oh, vh)
    launch_all(cmds)
    show(f"fwd sums fp16, 4 ch/thread, max_chunk {MAX_CHUNK}", t(lambda: launch_all(cmds)), diff_of(oh, ref))
    if op_cmds is not None:
        show(f"fwd total (memset + weights + sums, max_chunk {MAX_CHUNK})",
             t(lambda: [out.zero_(), cmd_w.launch(stream=stream), launch_all(op_cmds)]))
    feat_runs, groups = plan.feat_runs()  # [3, R] start, length, cell in pixel order; [3, M'] groups by pixel
    w_f = torch.empty(R, device=dev)
    cmd_wf = rec(K.run_weight_kernel, R, [to_warp(depth.view(-1)), ranks_depth, to_warp(feat_runs[0]),
                                          to_warp(feat_runs[1]), to_warp(w_f)])
    gf = torch.zeros_like(feat)
    no_chunks = groups[:, :0]
    cmds = [cmd_wf, *sum_cmds(op_kernel[0], op_kernel[1], grad_out, wp.vec4f, feat_runs[2],
                              (groups, no_chunks, no_chunks), gf, wp.vec4f, weights=w_f)]
    launch_all(cmds)
    show("bwd feat (weights + sums by pixel)", t(lambda: launch_all(cmds)), diff_of(gf, gf_ref))
    gd = torch.zeros_like(depth)
    cmd = rec(K.run_grad_depth_vec4_kernel, R, [v4(grad_out), v4(feat), ranks_depth, to_warp(runs), quads,
                                                to_warp(gd.view(-1))])
    cmd.launch(stream=stream)
    show("bwd depth (one thread per run)", t(lambda: cmd.launch(stream=stream)), diff_of(gd, gd_ref))
    order_rows(dev, plan, depth, feat, grad_out, ref, gf_ref, gd_ref, n_cells, C, rec, t, show, diff_of, sum_cmds,
               op_kernel, launch_all, stream)
    dropin_rows(dev, plan, depth, feat, ref, n_cells, C, rec, t, show, diff_of)
    return 0


def order_rows(dev, plan, depth, feat, grad_out, ref, gf_ref, gd_ref, n_cells, C, rec, t, show, diff_of, sum_cmds,
               op_kernel, launch_all, stream) -> None:
    """The op's schedules (every cell or pixel, no memset) with the cells, pixels and runs in plan order and in the
    op's locality order, and the backward's first launch as the op launches it."""
    runs = plan.runs()
    R = runs.shape[1]
    out = torch.empty(n_cells, C, device=dev)
    ranks_depth = to_warp(plan.ranks_depth)
    # the op's schedule: every cell (no memset), the cells in plan (row-major) order or in locality order
    direct, chunks, long = cell_schedule(runs, MAX_CHUNK)
    every = every_row(direct, n_cells)
    cells, starts, lengths = cell_intervals(runs)
    order = cell_locality_order(cells, runs[0][starts.long()], plan.ranks_depth, plan.input_shape, n_cells)
    for label, rows_sched in (("plan order", every), ("locality order (op)", every.index_select(1, order))):
        cmds = sum_cmds(op_kernel[0], op_kernel[1], feat, wp.vec4f, runs[3], (rows_sched, chunks, long), out,
                        wp.vec4f)
        out.fill_(float("nan"))
        launch_all(cmds)
        show(f"fwd sums, every cell, {label}", t(lambda: launch_all(cmds)), diff_of(out, ref))

    feat_runs, groups = plan.feat_runs()
    w_f = torch.empty(R, device=dev)
    rec(K.run_weight_kernel, R, [to_warp(depth.view(-1)), ranks_depth, to_warp(feat_runs[0]), to_warp(feat_runs[1]),
                                 to_warp(w_f)]).launch(stream=stream)
    gf = torch.empty_like(feat)
    no_chunks = groups[:, :0]
    every_pixel = every_row(groups, feat.shape[0] * feat.shape[1] * feat.shape[2] * feat.shape[3])
    pixels = pixel_locality_order(plan.input_shape, dev)
    for label, rows_sched in (("row order", every_pixel), ("column order (op)", every_pixel.index_select(1, pixels))):
        cmds = sum_cmds(op_kernel[0], op_kernel[1], grad_out, wp.vec4f, feat_runs[2],
                        (rows_sched, no_chunks, no_chunks), gf, wp.vec4f, weights=w_f)
        gf.fill_(float("nan"))
        launch_all(cmds)
        show(f"bwd feat sums, every pixel, {label}", t(lambda: launch_all(cmds)), diff_of(gf, gf_ref))
    # the op's first backward launch: depth gradient (runs in plan order or cell by cell in locality order), the
    # pixel-order run weights, zeros where no run reads
    for label, run_order in (("plan order", torch.arange(R, dtype=torch.int32, device=dev)),
                             ("locality order (op)", runs_in_cell_order(cells, starts, lengths, order, R))):
        gd = torch.full_like(depth, float("nan"))
        cmd = first_bwd_launch(rec, K.run_grad_depth_weight_vec4_kernel, plan, grad_out, feat, depth, run_order, gd,
                               w_f)
        cmd.launch(stream=stream)
        show(f"bwd launch 1 (depth grad, weights, zeros), {label}", t(lambda: cmd.launch(stream=stream)),
             diff_of(gd, gd_ref))


def dropin_rows(dev, plan, depth, feat, ref, n_cells, C, rec, t, show, diff_of) -> None:
    """The drop-in's forward kernels and BEVDet's on BEVDet's arrays of ``plan`` (outputs checked, then timed)."""
    from dgbev_warp.bench import bevpoolv2_baseline as base

    rd, rf, rb, _shape, starts, lengths = base.plan_args(plan, C)
    M = starts.shape[0]
    print(f"  drop-in: {rb.shape[0]} points in {M} intervals (BEVDet's: one per non-empty cell; longest "
          f"{int(lengths.max())} points)", flush=True)
    out = torch.zeros(n_cells, C, device=dev)
    d, f = depth.reshape(-1), feat.reshape(-1)
    sizes = [d.numel(), f.numel() // C, n_cells]
    stream = warp_stream(dev) if dev.type == "cuda" else None
    flags = torch.zeros(K.V2_FLAGS, dtype=torch.int32, device=dev)
    check = rec(K.v2_point_check_kernel, rb.shape[0], [to_warp(rd), to_warp(rf), to_warp(rb), *sizes, to_warp(flags)])
    check.launch(stream=stream)
    assert int(flags.sum()) == 0, "the plan's arrays must pass the point check"
    show("drop-in fwd, point check (one thread per point)", t(lambda: check.launch(stream=stream)))
    vec4 = lambda x: to_warp(x.view(-1, 4), wp.vec4f)  # noqa: E731
    for label, kernel, per, rows in (("4 ch/thread", K.v2_fwd_vec4_kernel, 4, vec4),
                                     ("1 ch/thread", K.v2_fwd_kernel, 1, to_warp)):
        for suspect, what in ((0, "after the point check (op)"), (1, "every point checked")):
            flags.zero_()
            flags[K.V2_SUSPECT] = suspect  # 1: the path of arrays that failed the point check
            cmd = rec(kernel, M * (C // per), [to_warp(d), rows(f), to_warp(rd), to_warp(rf), to_warp(rb),
                                                to_warp(starts), to_warp(lengths), *sizes, C // per, to_warp(flags),
                                                rows(out.view(-1))])
            out.zero_()
            cmd.launch(stream=stream)
            bad = int(flags[:K.V2_SUSPECT].sum())
            show(f"drop-in fwd, {label}, {what}", t(lambda: cmd.launch(stream=stream)),
                 diff_of(out, ref) if not bad else float("nan"))
    if dev.type == "cuda" and base.unavailable_reason(dev) is None:
        args = (C, M, d.data_ptr(), f.data_ptr(), rd.data_ptr(), rf.data_ptr(), rb.data_ptr(), starts.data_ptr(),
                lengths.data_ptr(), out.data_ptr())
        out.zero_()
        base._launch("forward", dev, *args)
        show("drop-in fwd, BEVDet's kernel (1 ch/thread, no checks)", t(lambda: base._launch("forward", dev, *args)),
             diff_of(out, ref))


if __name__ == "__main__":
    raise SystemExit(main())
