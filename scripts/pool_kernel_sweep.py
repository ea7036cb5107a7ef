"""Kernel-only timings of the BEV pooling kernels and of candidate variants, at the bench size, in one process.

    python scripts/pool_kernel_sweep.py [DEVICE] [B]        # defaults: cuda 8

What is timed (no op layer, no validation, no host work besides the launch itself): each kernel is recorded once
with ``wp.launch(record_cmd=True)`` and relaunched ``ITERS`` times between two CUDA events (``time.perf_counter``
on the CPU); median over ``REPS`` windows, µs per launch. fp32 unless noted, N=6, D=112, 16x44, C=80, 128x128 BEV
(``dgbev_warp.bench.bench_pool``'s geometry). Rows:

* ``memset``: the ``torch.zeros`` of the forward's output ``[B*128*128, 80]`` that the op does before the kernel.
* ``fwd interval`` (what ``bev_pool`` launches): one thread per (non-empty cell, 4 channels), intervals in cell order;
  per launch ``block_dim``.
* ``fwd interval morton``: the same intervals processed in Z-order of their cells (so a thread block covers a compact
  patch of cells, whose rays overlap: more of the feature-row gathers may hit L1).
* ``fwd chunked L``: the op's schedule (``interval_schedule``, ``max_chunk = L``; the op's default is 64): cells of
  more than L points summed in chunks, then each cell's chunks in order: shorter per-thread chains of dependent loads.
* ``fwd dense`` / ``fwd dense morton``: one thread per (cell, 4 channels) over *all* cells (an int32 cell -> interval map,
  -1 for empty cells, written as zeros), so no memset is needed: the output is written once, in full.
* ``bwd feat`` / ``bwd depth``: the two backward kernels the op launches, per ``block_dim``.
* ``bwd fused`` (CUDA only): an experiment, both gradients in one pass (one block per feature pixel, a block-wide
  dot product per run), against the two separate kernels launched back to back. Session 6, H100: 606 µs against
  397 µs, so the op keeps the separate kernels.
* ``bwd depth unrolled``: the depth-gradient kernel with C/4 a compile-time constant (loop unrolled; the op's kernel
  takes four quads per trip); ``bwd feat chunked L``: the op's schedule for grad_feat.
* ``fwd interval fp16``: the forward on float16 depth and features (half the gather bytes).

The rows above time session 6's point kernels (``scripts/pool_kernels_s6.py``: one thread per (interval of
points, 4 channels)), the baseline. The ``runs:`` rows time session 7's run plan (``dgbev_warp.kernels.bev_pool``,
what ``bev_pool`` launches now): ``weights`` (one thread per run), ``fwd sum 4/trip`` (the op's CUDA sums, at
``max_chunk`` L in runs) and ``1/trip`` (no unrolling), ``inline weights`` (depths summed inside the channel
threads), ``8`` / ``16 channels/thread`` (the latter is the op's CPU kernel), ``fwd total`` (memset + weights +
sums, as the op's forward), fp16 rows, and the two backward kernels over runs.

Every variant's output is checked against the op's (fp32: max abs diff printed) before it is timed.
"""
from __future__ import annotations

import statistics
import sys
import time
from typing import Any

import torch
import warp as wp

from dgbev_warp.bench import bench_pool
from dgbev_warp.grid import BEVGrid
from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan, gather_rows, interval_schedule, intervals_of

import pool_kernels_s6 as S6  # the session-6 op's point-level kernels (this script's folder is on sys.path)
from dgbev_warp.warp_runtime import init, to_warp, warp_device, warp_stream

ITERS, REPS = 100, 7


@wp.kernel
def dense_cell_sum_vec4_kernel(
    depth: wp.array(dtype=float),  # [B*N*D*fH*fW]
    rows: wp.array(dtype=wp.vec4f),  # [n_rows * C/4]
    ranks_depth: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
    cell_order: wp.array(dtype=wp.int32),  # [n_cells]: the cell each group of `quads` threads writes
    cell_interval: wp.array(dtype=wp.int32),  # [n_cells]: interval of a cell, -1 when empty
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    quads: wp.int32,
    out: wp.array(dtype=wp.vec4f),  # [n_cells * C/4], not pre-zeroed
):
    tid = wp.tid()
    j = tid // quads
    q = tid - j * quads
    cell = cell_order[j]
    i = cell_interval[cell]
    acc = wp.vec4f()
    if i >= 0:
        start = interval_starts[i]
        count = interval_lengths[i]
        row = row_of[start]
        w = float(0.0)
        for k in range(count):
            p = start + k
            r = row_of[p]
            if r != row:
                acc += rows[row * quads + q] * w
                w = float(0.0)
                row = r
            w += depth[ranks_depth[p]]
        acc += rows[row * quads + q] * w
    out[cell * quads + q] = acc



@wp.kernel
def fused_bwd_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    feat: wp.array(dtype=Any),  # [n_pixels * C/4] of 4-vectors of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], feature order: grouped by pixel, within a pixel by cell
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    interval_starts: wp.array(dtype=wp.int32),  # [M'], one per feature pixel that has points
    interval_lengths: wp.array(dtype=wp.int32),
    quads: wp.int32,  # C / 4 <= block width
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
    grad_feat: wp.array(dtype=Any),  # [n_pixels * C/4] of 4-vectors of T, pre-zeroed
):
    # (Measured slower than the two separate kernels on an H100, session 6: kept here as a record, not in the op.)
    # Both gradients in one pass over the feature-sorted plan (launched tiled: one block per feature pixel, block
    # width >= quads). Lane q holds quad q of the pixel's feature row and of its grad_feat sum. For each run of the
    # pixel's points in one cell, the cell's grad_out row is read once and serves both: grad_feat += (sum of the
    # run's depths) * g, and grad_depth of the run's points = dot(g, feat row), a block-wide sum (tile_sum, in a
    # fixed order for a given block width: deterministic). The two separate kernels read each run's grad_out row
    # twice and its feat row once; this reads grad_out once and feat once per pixel.
    i, lane = wp.tid()
    start = interval_starts[i]
    count = interval_lengths[i]
    pix = ranks_feat[start]
    fq = wp.vec4f()
    if lane < quads:
        fq = wp.vec4f(feat[pix * quads + lane])
    acc = wp.vec4f()
    k = int(0)
    while k < count:
        cell = ranks_bev[start + k]
        w = wp.float32(0.0)
        j = k
        while j < count:
            if ranks_bev[start + j] != cell:
                break
            w += wp.float32(depth[ranks_depth[start + j]])
            j += 1
        part = wp.float32(0.0)
        if lane < quads:
            g = wp.vec4f(grad_out[cell * quads + lane])
            acc += g * w
            part = wp.dot(g, fq)
        total = wp.tile_sum(wp.tile(part))[0]  # every lane of the block reaches this (same trip count)
        if lane == 0:
            value = grad_depth.dtype(total)
            for jj in range(k, j):
                grad_depth[ranks_depth[start + jj]] = value
        k = j
    if lane < quads:
        grad_feat[pix * quads + lane] = grad_feat.dtype(acc)


# ---- run plan (experiment): a "run" is a maximal stretch of consecutive plan points with one (cell, pixel). Its
# depths are summed once into a run weight (one thread per run), and the interval sums then go over runs, reading
# one weight and one feature row per run, four runs per trip into four accumulators (independent loads in flight).
@wp.kernel
def run_sum1_vec4_kernel(
    w: wp.array(dtype=wp.float32),
    rows: wp.array(dtype=Any),
    run_row: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    lengths: wp.array(dtype=wp.int32),
    out_rows: wp.array(dtype=wp.int32),
    quads: wp.int32,
    out: wp.array(dtype=Any),
):
    # K.run_sum_vec4_kernel with one run per trip (to separate the effect of the run weights from the unrolling)
    tid = wp.tid()
    i = tid // quads
    q = tid - i * quads
    s = starts[i]
    acc = wp.vec4f()
    for k in range(lengths[i]):
        acc += wp.vec4f(rows[run_row[s + k] * quads + q]) * w[s + k]
    out[out_rows[i] * quads + q] = out.dtype(acc)


QUADS = wp.constant(20)  # C / 4 at the bench size, a compile-time constant: the loop below can be unrolled
wp.set_module_options({"max_unroll": 32})


@wp.func
def run_depth_sum(depth: wp.array(dtype=float), ranks_depth: wp.array(dtype=wp.int32),
                  run_start: wp.array(dtype=wp.int32), run_len: wp.array(dtype=wp.int32), j: wp.int32):
    s = run_start[j]
    acc = float(0.0)
    for k in range(run_len[j]):
        acc += depth[ranks_depth[s + k]]
    return acc


@wp.kernel
def run_sum_inline_vec4_kernel(
    depth: wp.array(dtype=float),
    ranks_depth: wp.array(dtype=wp.int32),
    run_start: wp.array(dtype=wp.int32),
    run_len: wp.array(dtype=wp.int32),
    rows: wp.array(dtype=wp.vec4f),
    run_row: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    lengths: wp.array(dtype=wp.int32),
    out_rows: wp.array(dtype=wp.int32),
    quads: wp.int32,
    out: wp.array(dtype=wp.vec4f),
):
    # K.run_sum_vec4_kernel with each run's weight summed inside the loop (no weights kernel, no [R] buffer; every
    # channel thread of a cell re-reads the run's depths)
    tid = wp.tid()
    i = tid // quads
    q = tid - i * quads
    s = starts[i]
    n = lengths[i]
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    k = int(0)
    while k + 4 <= n:
        j = s + k
        a0 += run_depth_sum(depth, ranks_depth, run_start, run_len, j) * rows[run_row[j] * quads + q]
        a1 += run_depth_sum(depth, ranks_depth, run_start, run_len, j + 1) * rows[run_row[j + 1] * quads + q]
        a2 += run_depth_sum(depth, ranks_depth, run_start, run_len, j + 2) * rows[run_row[j + 2] * quads + q]
        a3 += run_depth_sum(depth, ranks_depth, run_start, run_len, j + 3) * rows[run_row[j + 3] * quads + q]
        k += 4
    while k < n:
        a0 += run_depth_sum(depth, ranks_depth, run_start, run_len, s + k) * rows[run_row[s + k] * quads + q]
        k += 1
    out[out_rows[i] * quads + q] = (a0 + a1) + (a2 + a3)


@wp.kernel
def run_sum_oct_kernel(
    w: wp.array(dtype=wp.float32),
    rows: wp.array(dtype=wp.vec4f),
    run_row: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    lengths: wp.array(dtype=wp.int32),
    out_rows: wp.array(dtype=wp.int32),
    quads: wp.int32,
    out: wp.array(dtype=wp.vec4f),
):
    # K.run_sum_vec4_kernel with eight channels (two quads) per thread: half the threads, two row loads per run
    tid = wp.tid()
    octs = quads // 2
    i = tid // octs
    q = (tid - i * octs) * 2
    s = starts[i]
    n = lengths[i]
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    b0 = wp.vec4f()
    b1 = wp.vec4f()
    k = int(0)
    while k + 2 <= n:
        j = s + k
        r0 = run_row[j] * quads + q
        r1 = run_row[j + 1] * quads + q
        a0 += w[j] * rows[r0]
        b0 += w[j] * rows[r0 + 1]
        a1 += w[j + 1] * rows[r1]
        b1 += w[j + 1] * rows[r1 + 1]
        k += 2
    if k < n:
        r0 = run_row[s + k] * quads + q
        a0 += w[s + k] * rows[r0]
        b0 += w[s + k] * rows[r0 + 1]
    o = out_rows[i] * quads + q
    out[o] = a0 + a1
    out[o + 1] = b0 + b1


@wp.kernel
def bwd_depth_unrolled_vec4_kernel(
    grad_out: wp.array(dtype=wp.vec4f),
    feat: wp.array(dtype=wp.vec4f),
    ranks_depth: wp.array(dtype=wp.int32),
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    grad_depth: wp.array(dtype=float),
):
    # bev_pool_bwd_depth_vec4_kernel with C/4 a compile-time constant (unrolled: all 40 loads can be in flight)
    p = wp.tid()
    if S6.continues_run(ranks_bev, ranks_feat, p):
        return
    r = ranks_bev[p]
    f = ranks_feat[p]
    acc = float(0.0)
    for q in range(QUADS):
        acc += wp.dot(grad_out[r * QUADS + q], feat[f * QUADS + q])
    S6.write_run(grad_depth, ranks_depth, ranks_bev, ranks_feat, p, acc)


def point_feat_sorted(plan):
    """Session 6's backward arrays: the points re-sorted by feature pixel, ``(ranks [3, P], (starts, lengths))``."""
    order = torch.argsort(plan.ranks_feat, stable=True)
    ranks = gather_rows((plan.ranks_depth, plan.ranks_feat, plan.ranks_bev), order)
    return ranks, intervals_of(ranks[1])


def morton_key(cell: torch.Tensor, nx: int, ny: int) -> torch.Tensor:
    """Z-order key of flat cells ``(b*ny + y)*nx + x`` (nz = 1): batch first, then interleaved y/x bits."""
    x, y, b = cell % nx, (cell // nx) % ny, cell // (nx * ny)
    key = torch.zeros_like(cell)
    for bit in range(16):
        key |= ((x >> bit) & 1) << (2 * bit) | ((y >> bit) & 1) << (2 * bit + 1)
    return b * (1 << 32) + key


def timer(dev: torch.device):
    def run(fn) -> float:
        for _ in range(5):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        per = []
        for _ in range(REPS):
            if dev.type == "cuda":
                s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                s.record()
                for _ in range(ITERS):
                    fn()
                e.record()
                e.synchronize()
                per.append(s.elapsed_time(e) * 1000.0 / ITERS)
            else:
                t0 = time.perf_counter()
                for _ in range(ITERS):
                    fn()
                per.append((time.perf_counter() - t0) * 1e6 / ITERS)
        return statistics.median(per)
    return run


def main() -> None:
    global ITERS, REPS
    dev = torch.device(sys.argv[1] if len(sys.argv) > 1 else "cuda")
    B = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    if dev.type == "cpu":
        ITERS, REPS = 2, 3
    init()
    wdev = warp_device(dev)
    stream = warp_stream(dev) if dev.type == "cuda" else None
    t = timer(dev)
    torch.manual_seed(0)
    grid = BEVGrid()
    plan = build_pool_plan(bench_pool.geometry(B, dev), grid)
    _, nz, ny, nx = plan.bev_shape
    n_cells, C, quads = B * nz * ny * nx, 80, 20
    depth = torch.rand(B, 6, 112, 16, 44, device=dev).softmax(2).contiguous()  # [B, N, D, fH, fW]
    feat = torch.randn(B, 6, 16, 44, C, device=dev)  # [B, N, fH, fW, C]
    grad_out = torch.randn(n_cells, C, device=dev)  # [n_cells, C]
    ref = bev_pool(depth, feat, plan).permute(0, 2, 3, 1).reshape(n_cells, C)  # [n_cells, C] (nz = 1)
    m = plan.num_intervals
    print(f"device {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}), B={B}: "
          f"{plan.num_points} points, {m} non-empty cells of {n_cells}; kernel-only µs per launch, median of {REPS} x {ITERS}")

    def rec(kernel, dim, args, block_dim=None):
        return wp.launch(kernel, dim=dim, inputs=args, device=wdev, stream=stream, record_cmd=True, block_dim=block_dim)

    def show(name, us, diff=None):
        print(f"  {name:34s} {us:9.1f}" + ("" if diff is None else f"   max|diff| {diff:.2e}"), flush=True)

    out = torch.empty(n_cells, C, device=dev)
    show("memset (torch.zeros of the output)", t(lambda: out.zero_()))
    wd, wf, wo = to_warp(depth.view(-1)), to_warp(feat.view(-1, 4), wp.vec4f), to_warp(out.view(-1, 4), wp.vec4f)
    base = [to_warp(plan.ranks_depth), to_warp(plan.ranks_feat), to_warp(plan.ranks_bev)]

    starts, lengths = plan.interval_starts, plan.interval_lengths
    cells = plan.ranks_bev[starts.long()].long()  # [M]
    perm = torch.argsort(morton_key(cells, nx, ny))
    m_starts, m_lengths = starts[perm].contiguous(), lengths[perm].contiguous()
    for label, (s, l) in (("", (starts, lengths)), (" morton", (m_starts, m_lengths))):
        ws, wl = to_warp(s), to_warp(l)
        wr = to_warp(plan.ranks_bev[s.long()].contiguous())  # each interval's output row (its cell)
        for bd in (64, 128, 256, 512, 1024):
            cmd = rec(S6.interval_sum_vec4_kernel, m * quads, [wd, wf, base[0], base[1], ws, wl, wr, quads, wo], bd)
            out.zero_()
            cmd.launch(stream=stream)
            diff = float((out - ref).abs().max())
            show(f"fwd interval{label} bd={bd}", t(lambda: cmd.launch(stream=stream)), diff)

    ws, wl = to_warp(starts), to_warp(lengths)

    def schedule_cmds(sched, rows_w, ranks_depth_w, row_of_w, dst):
        """The op's three launches for an interval_schedule: direct intervals, chunks into partials, chunk sums."""
        direct, chunks, long = sched
        part = torch.empty(chunks.shape[1], C, device=dev)
        d4, p4 = to_warp(dst.view(-1, 4), wp.vec4f), to_warp(part.view(-1, 4), wp.vec4f)
        cmds = []
        for sch, o in ((direct, d4), (chunks, p4)):
            if sch.shape[1]:
                cmds.append(rec(S6.interval_sum_vec4_kernel, sch.shape[1] * quads,
                                [wd, rows_w, ranks_depth_w, row_of_w, *(to_warp(sch[r]) for r in range(3)), quads, o]))
        if long.shape[1]:
            cmds.append(rec(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                            [p4, *(to_warp(long[r]) for r in range(3)), quads, d4]))
        return cmds

    for L in (8, 16, 32, 64, 128):  # the op's schedule (max_chunk = L) over the cells
        sched = interval_schedule(starts, lengths, plan.ranks_bev, L)
        cmds = schedule_cmds(sched, wf, base[0], base[1], out)
        out.zero_()
        for c in cmds:
            c.launch(stream=stream)
        diff = float((out - ref).abs().max())
        show(f"fwd chunked L={L} ({sched[1].shape[1]} chunks)", t(lambda: [c.launch(stream=stream) for c in cmds]), diff)

    # session 4's point order within a cell (flat depth index: depth bin, then pixel) instead of (pixel, depth bin)
    o = torch.argsort(plan.ranks_bev.long() * depth.numel() + plan.ranks_depth.long())
    old_order = [to_warp(plan.ranks[r][o].contiguous()) for r in range(3)]
    cmd = rec(S6.interval_sum_vec4_kernel, m * quads,
              [wd, wf, old_order[0], old_order[1], ws, wl, to_warp(cells.to(torch.int32)), quads, wo])
    out.zero_()
    cmd.launch(stream=stream)
    show("fwd interval, depth-major order", t(lambda: cmd.launch(stream=stream)), float((out - ref).abs().max()))
    cmds = schedule_cmds(interval_schedule(starts, lengths, plan.ranks_bev, 64), wf, old_order[0],
                         old_order[1], out)  # the same cells, so the same schedule; only the order within differs
    out.zero_()
    for c in cmds:
        c.launch(stream=stream)
    show("fwd chunked L=64, depth-major order", t(lambda: [c.launch(stream=stream) for c in cmds]),
         float((out - ref).abs().max()))

    cell_interval = torch.full((n_cells,), -1, dtype=torch.int32, device=dev)
    cell_interval[cells] = torch.arange(m, dtype=torch.int32, device=dev)
    ident = torch.arange(n_cells, dtype=torch.int32, device=dev)
    all_cells = torch.arange(n_cells, device=dev)
    morton_cells = torch.argsort(morton_key(all_cells, nx, ny)).to(torch.int32)
    for label, order in (("", ident), (" morton", morton_cells)):
        for bd in (128, 256, 512):
            cmd = rec(dense_cell_sum_vec4_kernel, n_cells * quads,
                      [wd, wf, base[0], base[1], to_warp(order), to_warp(cell_interval), to_warp(starts),
                       to_warp(lengths), quads, wo], bd)
            out.fill_(float("nan"))
            cmd.launch(stream=stream)
            diff = float((out - ref).abs().max())
            show(f"fwd dense{label} bd={bd}", t(lambda: cmd.launch(stream=stream)), diff)

    wg_ = to_warp(grad_out.view(-1, 4), wp.vec4f)

    # ---- the run plan (experiment; see run_weight_kernel)
    runs4 = plan.runs()  # [4, R]: start, length, cell, pixel
    run_start, run_len, run_cell, run_feat = runs4.long()
    R = int(run_start.shape[0])
    i32 = lambda t: to_warp(t.to(torch.int32).contiguous())  # noqa: E731
    w_runs = torch.empty(R, device=dev)
    cmd_w = rec(K.run_weight_kernel, R, [wd, base[0], i32(run_start), i32(run_len), to_warp(w_runs)])
    show(f"runs: weights ({R} runs, {plan.num_points / R:.2f} points/run)", t(lambda: cmd_w.launch(stream=stream)))
    cmd_w.launch(stream=stream)
    cs, cl = intervals_of(run_cell)  # cell intervals over runs

    def run_cmds(kernel, w_arr, rows_w, run_row, starts_, lengths_, keys, L, dst):
        direct, chunks, long = interval_schedule(starts_, lengths_, keys, L)
        part = torch.empty(chunks.shape[1], C, device=dev)
        d4, p4 = to_warp(dst.view(-1, 4), wp.vec4f), to_warp(part.view(-1, 4), wp.vec4f)
        cmds = []
        for sch, o in ((direct, d4), (chunks, p4)):
            if sch.shape[1]:
                cmds.append(rec(kernel, sch.shape[1] * quads,
                                [to_warp(w_arr), rows_w, i32(run_row), *(to_warp(sch[r]) for r in range(3)), quads, o]))
        if long.shape[1]:
            cmds.append(rec(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                            [p4, *(to_warp(long[r]) for r in range(3)), quads, d4]))
        return cmds

    for kname, kernel in (("4/trip", K.run_sum_vec4_kernel), ("1/trip", run_sum1_vec4_kernel)):
        for L in (0, 16, 32, 64):
            cmds = run_cmds(kernel, w_runs, wf, run_feat, cs, cl, run_cell.to(torch.int32), L, out)
            out.zero_()
            for c in cmds:
                c.launch(stream=stream)
            diff = float((out - ref).abs().max())
            show(f"runs: fwd sum {kname} L={L}", t(lambda: [c.launch(stream=stream) for c in cmds]), diff)
            if kname == "4/trip" and L == 64:
                best = cmds
    for L in (0, 64):
        direct, chunks, long = interval_schedule(cs, cl, run_cell.to(torch.int32), L)
        part = torch.empty(chunks.shape[1], C, device=dev)
        d4, p4 = to_warp(out.view(-1, 4), wp.vec4f), to_warp(part.view(-1, 4), wp.vec4f)
        cmds = [rec(run_sum_inline_vec4_kernel, sch.shape[1] * quads,
                    [wd, base[0], i32(run_start), i32(run_len), wf, i32(run_feat), *(to_warp(sch[r]) for r in range(3)),
                     quads, o]) for sch, o in ((direct, d4), (chunks, p4)) if sch.shape[1]]
        if long.shape[1]:
            cmds.append(rec(K.chunk_reduce_vec4_kernel, long.shape[1] * quads,
                            [p4, *(to_warp(long[r]) for r in range(3)), quads, d4]))
        out.zero_()
        for c in cmds:
            c.launch(stream=stream)
        show(f"runs: fwd inline weights 4/trip L={L}", t(lambda: [c.launch(stream=stream) for c in cmds]),
             float((out - ref).abs().max()))
    direct, chunks, long = interval_schedule(cs, cl, run_cell.to(torch.int32), 0)
    cmd = rec(run_sum_oct_kernel, direct.shape[1] * (quads // 2),
              [to_warp(w_runs), wf, i32(run_feat), *(to_warp(direct[r]) for r in range(3)), quads, wo])
    out.zero_()
    cmd.launch(stream=stream)
    show("runs: fwd sum 8 channels/thread L=0", t(lambda: cmd.launch(stream=stream)), float((out - ref).abs().max()))
    cmd = rec(K.run_sum_vec4x4_kernel, direct.shape[1] * (quads // 4),  # the op's CPU kernel
              [to_warp(w_runs), wf, i32(run_feat), *(to_warp(direct[r]) for r in range(3)), quads, wo])
    out.zero_()
    cmd.launch(stream=stream)
    show("runs: fwd sum 16 channels/thread L=0", t(lambda: cmd.launch(stream=stream)), float((out - ref).abs().max()))
    show("runs: fwd total (memset+weights+sum 4/trip L=64)",
         t(lambda: [out.zero_(), cmd_w.launch(stream=stream), *[c.launch(stream=stream) for c in best]]))
    # fp16 rows (weights still fp32)
    fh16 = feat.half()
    oh16 = torch.zeros(n_cells, C, device=dev, dtype=torch.float16)
    v4h_ = K.VEC4["float16"][1]
    direct, chunks, long = interval_schedule(cs, cl, run_cell.to(torch.int32), 0)
    cmd = rec(K.run_sum_vec4_kernel, direct.shape[1] * quads,
              [to_warp(w_runs), to_warp(fh16.view(-1, 4), v4h_), i32(run_feat), *(to_warp(direct[r]) for r in range(3)),
               quads, to_warp(oh16.view(-1, 4), v4h_)])
    cmd.launch(stream=stream)
    show("runs: fwd sum 4/trip fp16 rows L=0", t(lambda: cmd.launch(stream=stream)),
         float((oh16.float() - ref).abs().max()))
    # backward of feat over runs sorted by pixel: weights recomputed in that order, then the same sum kernel
    perm = torch.argsort(run_feat, stable=True)
    f_start, f_len, f_cell, f_pix = run_start[perm], run_len[perm], run_cell[perm], run_feat[perm]
    w_f = torch.empty(R, device=dev)
    cmd_wf = rec(K.run_weight_kernel, R, [wd, base[0], i32(f_start), i32(f_len), to_warp(w_f)])
    cmd_wf.launch(stream=stream)
    ps, pl = intervals_of(f_pix)
    gf_ref = torch.zeros_like(feat)
    (f_rd0, f_rf0, f_rb0), (f_s0, f_l0) = point_feat_sorted(plan)
    rec(S6.interval_sum_vec4_kernel, f_s0.shape[0] * quads,
        [wd, wg_, to_warp(f_rd0), to_warp(f_rb0), to_warp(f_s0), to_warp(f_l0), to_warp(f_rf0[f_s0.long()].contiguous()),
         quads, to_warp(gf_ref.view(-1, 4), wp.vec4f)]).launch(stream=stream)
    for L in (0, 32, 64):
        gfr = torch.zeros_like(feat)
        cmds = run_cmds(K.run_sum_vec4_kernel, w_f, wg_, f_cell, ps, pl, f_pix.to(torch.int32), L, gfr)
        for c in cmds:
            c.launch(stream=stream)
        show(f"runs: bwd feat (weights+sum) L={L}",
             t(lambda: [cmd_wf.launch(stream=stream), *[c.launch(stream=stream) for c in cmds]]),
             float((gfr - gf_ref).abs().max()))
    gd_r, gd_ref = torch.zeros_like(depth), torch.zeros_like(depth)
    rec(S6.bev_pool_bwd_depth_vec4_kernel, plan.num_points, [wg_, wf, *base, quads, to_warp(gd_ref.view(-1))]).launch(stream=stream)
    cmd = rec(K.run_grad_depth_vec4_kernel, R, [wg_, wf, base[0], to_warp(runs4), quads, to_warp(gd_r.view(-1))])
    cmd.launch(stream=stream)
    show("runs: bwd depth (thread per run)", t(lambda: cmd.launch(stream=stream)), float((gd_r - gd_ref).abs().max()))

    (f_rd, f_rf, f_rb), (f_s, f_l) = point_feat_sorted(plan)
    gf = torch.zeros_like(feat)
    gd = torch.zeros_like(depth)
    wg = to_warp(grad_out.view(-1, 4), wp.vec4f)
    for bd in (128, 256, 512):
        cmd = rec(S6.interval_sum_vec4_kernel, f_s.shape[0] * quads,
                  [wd, wg, to_warp(f_rd), to_warp(f_rb), to_warp(f_s), to_warp(f_l),
                   to_warp(f_rf[f_s.long()].contiguous()), quads, to_warp(gf.view(-1, 4), wp.vec4f)], bd)
        show(f"bwd feat bd={bd}", t(lambda: cmd.launch(stream=stream)))
        if bd == 256:
            sep = [cmd]
    for bd in (128, 256, 512):
        cmd = rec(S6.bev_pool_bwd_depth_vec4_kernel, plan.num_points,
                  [wg, wf, *base, quads, to_warp(gd.view(-1))], bd)
        show(f"bwd depth bd={bd}", t(lambda: cmd.launch(stream=stream)))
        if bd == 256:
            sep.append(cmd)
    cmd.launch(stream=stream)
    gd_u = torch.zeros_like(depth)
    cmd = rec(bwd_depth_unrolled_vec4_kernel, plan.num_points, [wg, wf, *base, to_warp(gd_u.view(-1))])
    cmd.launch(stream=stream)
    show("bwd depth unrolled (C/4 constant)", t(lambda: cmd.launch(stream=stream)), float((gd_u - gd).abs().max()))
    for L in (16, 32, 64):  # the op's schedule for grad_feat (intervals: feature pixels)
        gf_c = torch.zeros_like(feat)
        sched = interval_schedule(f_s, f_l, f_rf, L)
        cmds = schedule_cmds(sched, wg, to_warp(f_rd), to_warp(f_rb), gf_c)
        for c in cmds:
            c.launch(stream=stream)
        sep[0].launch(stream=stream)
        show(f"bwd feat chunked L={L}", t(lambda: [c.launch(stream=stream) for c in cmds]), float((gf_c - gf).abs().max()))

    if dev.type == "cuda":  # needs blocks of >= quads lanes (CPU blocks are one lane unless enabled)
        for width in (32, 64):
            gd2, gf2 = torch.zeros_like(depth), torch.zeros_like(feat)
            cmd = rec(fused_bwd_vec4_kernel, (f_s.shape[0], width),
                      [wg, wf, wd, to_warp(f_rd), to_warp(f_rf), to_warp(f_rb), to_warp(f_s), to_warp(f_l), quads,
                       to_warp(gd2.view(-1)), to_warp(gf2.view(-1, 4), wp.vec4f)], width)
            cmd.launch(stream=stream)
            gd.zero_(), gf.zero_()
            for c in sep:
                c.launch(stream=stream)
            diff = max(float((gd2 - gd).abs().max()), float((gf2 - gf).abs().max()))
            show(f"bwd fused (both grads) width={width}", t(lambda: cmd.launch(stream=stream)), diff)
        show("bwd separate (both, bd=256)", t(lambda: [c.launch(stream=stream) for c in sep]))

    v4h = K.VEC4["float16"][1]
    dh, fh, oh = depth.half(), feat.half(), out.half()
    cmd = rec(S6.interval_sum_vec4_kernel, m * quads,
              [to_warp(dh.view(-1)), to_warp(fh.view(-1, 4), v4h), base[0], base[1], to_warp(starts),
               to_warp(lengths), to_warp(cells.to(torch.int32)), quads, to_warp(oh.view(-1, 4), v4h)])
    show("fwd interval fp16 bd=256", t(lambda: cmd.launch(stream=stream)))


if __name__ == "__main__":
    main()
