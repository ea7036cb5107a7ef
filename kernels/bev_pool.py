"""Warp kernels of the BEV (voxel) pooling op: over a *run plan* (``bev_pool``; deterministic sums, no float atomics)
and over BEVDet's arrays as given (``bev_pool_v2``, the ``v2_*`` kernels at the end).

Convention:
    Inputs are flat views. ``depth`` is ``[B*N*D*fH*fW]``, ``feat`` is ``[B*N*fH*fW*C]`` (channel-last). The plan's
    points are sorted by BEV cell; ``ranks_depth[p]`` is point ``p``'s flat index into depth. A *run* is a maximal
    stretch of consecutive points with one (cell, feature pixel): its depth bins lie on one camera ray and in one
    cell, so they all multiply one feature row, and ``sum_p d_p * f = (sum_p d_p) * f``. Runs are given as
    ``run_start[j]`` / ``run_len[j]`` (into the points), ``run_cell[j]`` and ``run_pixel[j]``.

    Output layout: cell-major, channel-last: cell ``r`` and channel ``c`` live at ``r * C + c`` (``[n_cells, C]``);
    ``grad_out`` has the same layout. The torch op turns this into ``[B, C, Y, X]`` by a permuted view, as BEVDet's
    ``bev_pool_v2`` does. Writes and ``grad_out`` reads are then contiguous rows of C values per cell.

    The three computations:
      * run weights ``w[j] = sum of depth over run j's points`` (:func:`run_weight_kernel`, one thread per run);
      * forward ``out[cell] = sum over the cell's runs of w[j] * feat[run_pixel[j]]`` and backward of feat
        ``grad_feat[pixel] = sum over the pixel's runs of w[j] * grad_out[run_cell[j]]``: one interval sum
        (:func:`run_sum_kernel`) over runs grouped by output row;
      * backward of depth ``grad_depth[p] = dot(grad_out[cell], feat[pixel])`` for every point of a run (one thread
        per run).

    Interval sums read four runs per trip into four accumulators (their loads do not wait for each other), added as
    ``(a0 + a1) + (a2 + a3)`` at the end; run ``k`` of an interval goes to accumulator ``k % 4`` except a tail of
    fewer than four, which goes to ``a0``. The scalar and the four-channel (vec4) kernels use this same order, so they
    agree bit for bit (a compiler may still contract differently). On the CPU, where threads run one after another,
    the op uses ``run_sum_vec4x4_kernel`` instead when C % 16 == 0: sixteen channels per thread, runs in order.

    Chunks: intervals of more than the plan's ``max_chunk`` runs are summed in two passes, so that no thread walks a
    long chain of loads: first each chunk into a partial row (accumulator type), then each long interval's chunks in
    order (``chunk_reduce_kernel``). Deterministic, like the rest.

    Element types: ``depth``/``feat``/``out`` share one type T (float16, bfloat16, float32, float64); run weights and
    sums are in the accumulator type (float32, or float64 for float64 inputs), rounded to T once at the end.

The plan kernels do not check bounds: the torch-facing ops in ``dgbev_warp.ops.bev_pool`` validate every plan first.
The ``v2_*`` kernels (``bev_pool_v2`` on BEVDet's arrays as given) check every index they read against the array sizes
they are given, skip what is out of range and raise flags (``V2_FLAG_NAMES``) that the op reports; the forward's
per-point checks are made once, by ``v2_point_check_kernel`` before it, unless that check fails.
"""
from typing import Any

import warp as wp

# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"default_grid_stride": False})


@wp.func
def run_weight(
    depth: wp.array(dtype=Any),
    ranks_depth: wp.array(dtype=wp.int32),
    run_start: wp.array(dtype=wp.int32),
    run_len: wp.array(dtype=wp.int32),
    j: int,
    w: wp.array(dtype=Any),
):
    # w[j] = the sum of run j's depths, in point order (the accumulator type)
    s = run_start[j]
    acc = w.dtype(0.0)
    for k in range(run_len[j]):
        acc += w.dtype(depth[ranks_depth[s + k]])
    w[j] = acc


@wp.kernel
def run_weight_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order
    run_start: wp.array(dtype=wp.int32),  # [R], first point of each run (the runs in any order)
    run_len: wp.array(dtype=wp.int32),  # [R]
    w: wp.array(dtype=Any),  # [R] of the accumulator type
):
    run_weight(depth, ranks_depth, run_start, run_len, wp.tid(), w)


@wp.kernel
def run_sum_kernel(
    w: wp.array(dtype=Any),  # [R] run weights (accumulator type), in the order of the intervals below
    rows: wp.array(dtype=Any),  # [n_rows * C] of T: feat (forward) or grad_out (backward of feat)
    run_row: wp.array(dtype=wp.int32),  # [R], the row of `rows` each run reads (pixel, or cell)
    starts: wp.array(dtype=wp.int32),  # [M], first run of each interval
    lengths: wp.array(dtype=wp.int32),  # [M], runs per interval (>= 1)
    out_rows: wp.array(dtype=wp.int32),  # [M], the output row of each interval (or chunk number)
    channels: wp.int32,
    out: wp.array(dtype=Any),  # [n_out * C] of T (chunk partials: the accumulator type); unscheduled rows untouched
):
    # out[out_rows[i], c] = sum over the interval's runs j of w[j] * rows[run_row[j], c]
    # one thread per (interval, channel), channel fastest: neighbouring threads read neighbouring channels
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    s = starts[i]
    n = lengths[i]
    a0 = w.dtype(0.0)
    a1 = w.dtype(0.0)
    a2 = w.dtype(0.0)
    a3 = w.dtype(0.0)
    k = int(0)
    while k + 4 <= n:
        j = s + k
        a0 += w[j] * w.dtype(rows[run_row[j] * channels + c])
        a1 += w[j + 1] * w.dtype(rows[run_row[j + 1] * channels + c])
        a2 += w[j + 2] * w.dtype(rows[run_row[j + 2] * channels + c])
        a3 += w[j + 3] * w.dtype(rows[run_row[j + 3] * channels + c])
        k += 4
    while k < n:
        a0 += w[s + k] * w.dtype(rows[run_row[s + k] * channels + c])
        k += 1
    out[out_rows[i] * channels + c] = out.dtype((a0 + a1) + (a2 + a3))


@wp.kernel
def chunk_reduce_kernel(
    partial: wp.array(dtype=Any),  # [n_chunks * C] in the accumulator type
    out_rows: wp.array(dtype=wp.int32),  # [L]: the output row of each long interval
    first_chunk: wp.array(dtype=wp.int32),  # [L]
    n_chunks: wp.array(dtype=wp.int32),  # [L]
    channels: wp.int32,
    out: wp.array(dtype=Any),  # [n_out * C], pre-zeroed
):
    # second pass for intervals split into chunks: out[out_rows[i], c] = sum of the interval's chunk sums, in chunk
    # order (deterministic)
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    f = first_chunk[i]
    acc = partial[f * channels + c]
    for k in range(1, n_chunks[i]):
        acc += partial[(f + k) * channels + c]
    out[out_rows[i] * channels + c] = out.dtype(acc)


@wp.kernel
def run_grad_depth_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C] of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order; each depth index at most once
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel
    channels: wp.int32,
    zero: Any,  # accumulator type's zero
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
):
    # one thread per run: dot(grad_out[cell, :], feat[pixel, :]), written to each of the run's depth bins
    j = wp.tid()
    g = runs[2, j] * channels
    h = runs[3, j] * channels
    acc = zero
    for c in range(channels):
        acc += type(zero)(grad_out[g + c]) * type(zero)(feat[h + c])
    value = grad_depth.dtype(acc)
    s = runs[0, j]
    for k in range(runs[1, j]):
        grad_depth[ranks_depth[s + k]] = value


# ---- four channels per thread (C % 4 == 0; float16 / bfloat16 / float32): rows are read and written as 4-vectors ----
# (one 8- or 16-byte access instead of four scalar ones, and a quarter of the index loads and loop trips).
@wp.kernel
def run_sum_vec4_kernel(
    w: wp.array(dtype=wp.float32),  # [R]
    rows: wp.array(dtype=Any),  # [n_rows * C/4] of 4-vectors of T
    run_row: wp.array(dtype=wp.int32),  # [R]
    starts: wp.array(dtype=wp.int32),  # [M]
    lengths: wp.array(dtype=wp.int32),  # [M]
    out_rows: wp.array(dtype=wp.int32),  # [M]
    quads: wp.int32,  # C / 4
    out: wp.array(dtype=Any),  # [n_out * C/4] 4-vectors of T (or vec4f partials); unscheduled rows untouched
):
    # run_sum_kernel, four channels per thread: thread = (interval, channel quad), quad fastest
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
        a0 += w[j] * wp.vec4f(rows[run_row[j] * quads + q])
        a1 += w[j + 1] * wp.vec4f(rows[run_row[j + 1] * quads + q])
        a2 += w[j + 2] * wp.vec4f(rows[run_row[j + 2] * quads + q])
        a3 += w[j + 3] * wp.vec4f(rows[run_row[j + 3] * quads + q])
        k += 4
    while k < n:
        a0 += w[s + k] * wp.vec4f(rows[run_row[s + k] * quads + q])
        k += 1
    out[out_rows[i] * quads + q] = out.dtype((a0 + a1) + (a2 + a3))


@wp.kernel
def run_sum_vec4x4_kernel(
    w: wp.array(dtype=wp.float32),  # [R]
    rows: wp.array(dtype=Any),  # [n_rows * C/4] of 4-vectors of T
    run_row: wp.array(dtype=wp.int32),  # [R]
    starts: wp.array(dtype=wp.int32),  # [M]
    lengths: wp.array(dtype=wp.int32),  # [M]
    out_rows: wp.array(dtype=wp.int32),  # [M]
    quads: wp.int32,  # C / 4, a multiple of 4
    out: wp.array(dtype=Any),  # [n_out * C/4] 4-vectors of T (or vec4f partials); unscheduled rows untouched
):
    # the CPU's interval sum (C % 16 == 0): sixteen channels (four quads) per thread, one run per trip, so a run's
    # index and weight are read once per 16 channels instead of once per 4 (the CPU runs the threads one after
    # another; this VM: 8.7 → 5.9 ms at B = 1). Each channel sums its runs in order (not the vec4 kernel's order).
    tid = wp.tid()
    groups = quads // 4
    i = tid // groups
    q = (tid - i * groups) * 4
    s = starts[i]
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    for k in range(lengths[i]):
        r = run_row[s + k] * quads + q
        wk = w[s + k]
        a0 += wk * wp.vec4f(rows[r])
        a1 += wk * wp.vec4f(rows[r + 1])
        a2 += wk * wp.vec4f(rows[r + 2])
        a3 += wk * wp.vec4f(rows[r + 3])
    o = out_rows[i] * quads + q
    out[o] = out.dtype(a0)
    out[o + 1] = out.dtype(a1)
    out[o + 2] = out.dtype(a2)
    out[o + 3] = out.dtype(a3)


@wp.kernel
def chunk_reduce_vec4_kernel(
    partial: wp.array(dtype=wp.vec4f),  # [n_chunks * C/4]
    out_rows: wp.array(dtype=wp.int32),
    first_chunk: wp.array(dtype=wp.int32),
    n_chunks: wp.array(dtype=wp.int32),
    quads: wp.int32,
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T
):
    tid = wp.tid()  # chunk_reduce_kernel, four channels per thread
    i = tid // quads
    q = tid - i * quads
    f = first_chunk[i]
    acc = partial[f * quads + q]
    for k in range(1, n_chunks[i]):
        acc += partial[(f + k) * quads + q]
    out[out_rows[i] * quads + q] = out.dtype(acc)


@wp.func
def run_grad_depth_vec4(
    grad_out: wp.array(dtype=Any),
    feat: wp.array(dtype=Any),
    ranks_depth: wp.array(dtype=wp.int32),
    runs: wp.array2d(dtype=wp.int32),
    quads: wp.int32,
    j: int,
    grad_depth: wp.array(dtype=Any),
):
    # run j's depth gradient <grad_out[cell], feat[pixel]> into its depth bins: run_grad_depth_kernel, four quads per
    # trip into four accumulators (eight loads in flight)
    g = runs[2, j] * quads
    h = runs[3, j] * quads
    a0 = wp.float32(0.0)
    a1 = wp.float32(0.0)
    a2 = wp.float32(0.0)
    a3 = wp.float32(0.0)
    q = int(0)
    while q + 4 <= quads:
        a0 += wp.dot(wp.vec4f(grad_out[g + q]), wp.vec4f(feat[h + q]))
        a1 += wp.dot(wp.vec4f(grad_out[g + q + 1]), wp.vec4f(feat[h + q + 1]))
        a2 += wp.dot(wp.vec4f(grad_out[g + q + 2]), wp.vec4f(feat[h + q + 2]))
        a3 += wp.dot(wp.vec4f(grad_out[g + q + 3]), wp.vec4f(feat[h + q + 3]))
        q += 4
    while q < quads:
        a0 += wp.dot(wp.vec4f(grad_out[g + q]), wp.vec4f(feat[h + q]))
        q += 1
    value = grad_depth.dtype((a0 + a1) + (a2 + a3))
    s = runs[0, j]
    for k in range(runs[1, j]):
        grad_depth[ranks_depth[s + k]] = value


@wp.kernel
def run_grad_depth_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel
    quads: wp.int32,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
):
    run_grad_depth_vec4(grad_out, feat, ranks_depth, runs, quads, wp.tid(), grad_depth)


@wp.kernel
def run_grad_depth_weight_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel (cell order)
    run_order: wp.array(dtype=wp.int32),  # [R], the order the depth gradient takes the runs in (a permutation)
    feat_start: wp.array(dtype=wp.int32),  # [R], first point of each run in pixel order
    feat_len: wp.array(dtype=wp.int32),  # [R]
    covered: wp.array(dtype=wp.uint8),  # [B*N*D*fH*fW], 1 where a point of some run reads that depth entry
    quads: wp.int32,
    n_runs: wp.int32,
    offset: wp.int32,  # the first item of this launch (a CPU part's range starts there)
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, every entry written
    w: wp.array(dtype=Any),  # [R] run weights in pixel order (accumulator type)
):
    # The backward's first launch, three item ranges: [0, R) the depth gradient of run run_order[t]
    # (run_grad_depth_vec4; runs whose feature and gradient rows neighbouring items also read, side by side),
    # [R, 2R) the weight of pixel-order run t - R (run_weight), [2R, 2R + n_depth) a zero for every depth entry
    # no run covers (so grad_depth needs no fill). The ranges write disjoint entries.
    t = wp.tid() + offset
    if t < n_runs:
        run_grad_depth_vec4(grad_out, feat, ranks_depth, runs, quads, run_order[t], grad_depth)
    elif t < 2 * n_runs:
        run_weight(depth, ranks_depth, feat_start, feat_len, t - n_runs, w)
    else:
        e = t - 2 * n_runs
        if covered[e] == wp.uint8(0):
            grad_depth[e] = grad_depth.dtype(0.0)


# ---- bev_pool_v2 on BEVDet's arrays as given: every index checked in the kernel, flags instead of out-of-range access ----
# v2_flags slots (int32, set to 1 by any thread that finds the violation; the op names the array of each slot):
V2_FLAG_NAMES = (
    "interval_starts/interval_lengths: an interval must lie in [0, len(ranks)) and interval_lengths must all be >= 1",
    "interval_starts/interval_lengths must partition [0, len(ranks)) in order (each start = previous end)",
    "ranks_bev must lie in [0, B*Z*Y*X) (flat cells of bev_feat_shape[:4])",
    "ranks_bev must be constant within each interval (intervals group points of one BEV cell)",
    "ranks_bev must increase from one interval to the next (a BEV cell in more than one interval, or points not "
    "sorted by ranks_bev)",
    "ranks_depth must lie in [0, depth.numel()) (flat indices into depth)",
    "ranks_feat must lie in [0, feat.numel() // C) (rows of feat.view(-1, C))",
)
V2_SUSPECT = wp.constant(len(V2_FLAG_NAMES))  # slot set by v2_point_check_kernel: some point's ranks break the contract
V2_FLAGS = V2_SUSPECT + 1


@wp.func
def v2_interval_place(
    i: int,
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    n_cells: int,
    flags: wp.array(dtype=wp.int32),
):
    # interval i's place in the partition of [0, P), checked: (start, length, cell, bad). cell is -1 when the interval
    # cannot be summed (out of range, or its cell out of range: flag 0 or 2 raised); bad is 1 when it can be but breaks
    # the partition (flags 1 and 4) or its cell goes on into the next interval, so that its cell gets NaN
    # (loads issued together where they do not depend on each other: this runs before every thread's loop)
    P = ranks_bev.shape[0]
    M = interval_starts.shape[0]
    h = wp.max(i - 1, 0)
    s = interval_starts[i]
    n = interval_lengths[i]
    expected = interval_starts[h] + interval_lengths[h]  # where the previous interval ends (i > 0)
    if s < 0 or n < 1 or s > P - n:
        flags[0] = 1
        return s, n, -1, 1
    bad = int(0)
    if i == 0:
        expected = 0
    if s != expected or (i == M - 1 and s + n != P):
        flags[1] = 1
        bad = 1
    cell = ranks_bev[s]
    before = ranks_bev[wp.max(s - 1, 0)]  # the previous point's cell (s > 0)
    after = ranks_bev[wp.min(s + n, P - 1)]  # the next point's cell (s + n < P)
    if cell < 0 or cell >= n_cells:
        flags[2] = 1
        return s, n, -1, 1
    if s > 0 and before >= cell:
        flags[4] = 1
        bad = 1
    # a cell that goes on after this interval is written by the next one too, which raises flag 4: NaN from both,
    # so that the cell holds NaN whichever write lands last (CUDA orders neither)
    if s + n < P and after == cell:
        bad = 1
    return s, n, cell, bad


@wp.func
def v2_point_flags(bad: int, bad_cell: int, bad_depth: int, bad_feat: int, flags: wp.array(dtype=wp.int32)):
    # an interval's point checks raised as flags 3 (a point of another cell), 5 (a depth rank out of range) and 6 (a
    # feature rank out of range); returns bad, set when any was (the interval's cell then gets NaN)
    if bad_cell != 0:
        flags[3] = 1
        bad = 1
    if bad_depth != 0:
        flags[5] = 1
        bad = 1
    if bad_feat != 0:
        flags[6] = 1
        bad = 1
    return bad


@wp.kernel
def v2_point_check_kernel(
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    n_depth: wp.int32,
    n_rows: wp.int32,
    n_cells: wp.int32,
    flags: wp.array(dtype=wp.int32),  # [V2_FLAGS]
):
    # one thread per point, before the forward: flags[V2_SUSPECT] = 1 when a rank is out of range or ranks_bev
    # decreases at the point. When no point raises it, every rank is in range and ranks_bev is non-decreasing, so
    # an interval inside [0, P) is constant exactly when its first and last cells agree: the forward then sums
    # without per-point checks. Any point that raises it also breaks a named check (a rank out of range, a cell
    # change inside an interval, a cell repeated after an interval, or a point no interval covers), which the
    # checked forward then reports.
    p = wp.tid()
    rd = ranks_depth[p]
    rf = ranks_feat[p]
    rb = ranks_bev[p]
    before = ranks_bev[wp.max(p - 1, 0)]
    if rd < 0 or rd >= n_depth or rf < 0 or rf >= n_rows or rb < 0 or rb >= n_cells or rb < before:
        flags[V2_SUSPECT] = 1


@wp.kernel
def v2_fwd_kernel(
    depth: wp.array(dtype=Any),  # [n_depth]
    feat: wp.array(dtype=Any),  # [n_rows * C]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    interval_starts: wp.array(dtype=wp.int32),  # [M]
    interval_lengths: wp.array(dtype=wp.int32),  # [M]
    n_depth: wp.int32,
    n_rows: wp.int32,
    n_cells: wp.int32,
    channels: wp.int32,
    flags: wp.array(dtype=wp.int32),  # [V2_FLAGS]
    out: wp.array(dtype=Any),  # [n_cells * C], pre-zeroed
):
    # one thread per (interval, channel) (float32 or float64 arrays): out[ranks_bev[start], c] = sum over the interval's points of
    # depth[ranks_depth[p]] * feat[ranks_feat[p], c], in point order; each thread also checks the interval's place
    # in the partition. A violation raises its flag and the interval's cell gets NaN in every channel (when the cell
    # is in range).
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    s, n, cell, bad = v2_interval_place(i, interval_starts, interval_lengths, ranks_bev, n_cells, flags)
    if cell < 0:
        return
    acc = out.dtype(0.0)
    if flags[V2_SUSPECT] == 0:  # every point's ranks checked by v2_point_check_kernel: no per-point checks
        if ranks_bev[s + n - 1] != cell:
            flags[3] = 1
            bad = 1
        for k in range(n):
            acc += depth[ranks_depth[s + k]] * feat[ranks_feat[s + k] * channels + c]
        if bad != 0:
            acc = out.dtype(wp.nan)
        out[cell * channels + c] = acc
        return
    # the checked loop stores nothing and branches on nothing, so that its loads overlap across points (an index out
    # of range reads entry 0 and adds zero; the flags are written after the loop)
    bad_depth = int(0)
    bad_feat = int(0)
    bad_cell = int(0)
    for k in range(n):
        p = s + k
        rd = ranks_depth[p]
        rf = ranks_feat[p]
        ok_d = rd >= 0 and rd < n_depth
        ok_f = rf >= 0 and rf < n_rows
        bad_depth = wp.where(ok_d, bad_depth, 1)
        bad_feat = wp.where(ok_f, bad_feat, 1)
        bad_cell = wp.where(ranks_bev[p] == cell, bad_cell, 1)
        # (the depth factor is zeroed, not the product: `acc += d * f` as in the loop above, so that a compiler that
        # fuses the multiply-add (nvcc does) fuses both loops alike and they give the same bits)
        acc += wp.where(ok_d and ok_f, depth[wp.where(ok_d, rd, 0)], out.dtype(0.0)) * feat[
            wp.where(ok_f, rf, 0) * channels + c]
    bad = v2_point_flags(bad, bad_cell, bad_depth, bad_feat, flags)
    if bad != 0:
        acc = out.dtype(wp.nan)
    out[cell * channels + c] = acc


@wp.kernel
def v2_grad_depth_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C]
    feat: wp.array(dtype=Any),  # [n_rows * C]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    n_depth: wp.int32,
    n_rows: wp.int32,
    n_cells: wp.int32,
    channels: wp.int32,
    grad_depth: wp.array(dtype=Any),  # [n_depth], pre-zeroed
):
    # one thread per point: grad_depth[ranks_depth[p]] += dot(grad_out[ranks_bev[p]], feat[ranks_feat[p]]); an atomic
    # add, so that a repeated depth index gets the sum of its points' gradients (one add per entry otherwise:
    # deterministic). Points with an index out of range are skipped (the forward raised their flags).
    p = wp.tid()
    rd = ranks_depth[p]
    rf = ranks_feat[p]
    rb = ranks_bev[p]
    if rd < 0 or rd >= n_depth or rf < 0 or rf >= n_rows or rb < 0 or rb >= n_cells:
        return
    acc = grad_depth.dtype(0.0)
    for c in range(channels):
        acc += grad_out[rb * channels + c] * feat[rf * channels + c]
    wp.atomic_add(grad_depth, rd, acc)


@wp.kernel
def v2_grad_feat_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C]
    depth: wp.array(dtype=Any),  # [n_depth]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    order: wp.array(dtype=wp.int64),  # [P]: the points sorted by ranks_feat (stable)
    row_start: wp.array(dtype=wp.int64),  # [n_rows + 1]: row r's points are order[row_start[r] : row_start[r + 1]]
    n_depth: wp.int32,
    n_cells: wp.int32,
    channels: wp.int32,
    grad_feat: wp.array(dtype=Any),  # [n_rows * C]
):
    # one thread per (feature row, channel): the sum over the row's points, in point order (deterministic)
    tid = wp.tid()
    r = tid // channels
    c = tid - r * channels
    acc = grad_feat.dtype(0.0)
    for o in range(wp.int32(row_start[r]), wp.int32(row_start[r + 1])):
        p = wp.int32(order[o])
        rd = ranks_depth[p]
        rb = ranks_bev[p]
        if rd >= 0 and rd < n_depth and rb >= 0 and rb < n_cells:
            acc += depth[rd] * grad_out[rb * channels + c]
    grad_feat[tid] = acc


# ---- bev_pool_v2, four channels per thread (float32, C % 4 == 0): the same checks and flags as the kernels above ----
@wp.func
def v2_sum_vec4(
    depth: wp.array(dtype=wp.float32),
    feat: wp.array(dtype=wp.vec4f),
    ranks_depth: wp.array(dtype=wp.int32),
    ranks_feat: wp.array(dtype=wp.int32),
    s: int,
    n: int,
    quads: int,
    q: int,
):
    # points [s, s + n) of quad q, ranks known to be in range: four points per trip into four accumulators, added as
    # (a0 + a1) + (a2 + a3), the tail into a0 (the checked loop of v2_fwd_vec4_kernel sums in this same order)
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    k = int(0)
    while k + 4 <= n:
        p = s + k
        d0 = ranks_depth[p]
        d1 = ranks_depth[p + 1]
        d2 = ranks_depth[p + 2]
        d3 = ranks_depth[p + 3]
        f0 = ranks_feat[p]
        f1 = ranks_feat[p + 1]
        f2 = ranks_feat[p + 2]
        f3 = ranks_feat[p + 3]
        a0 += depth[d0] * feat[f0 * quads + q]
        a1 += depth[d1] * feat[f1 * quads + q]
        a2 += depth[d2] * feat[f2 * quads + q]
        a3 += depth[d3] * feat[f3 * quads + q]
        k += 4
    while k < n:
        a0 += depth[ranks_depth[s + k]] * feat[ranks_feat[s + k] * quads + q]
        k += 1
    return (a0 + a1) + (a2 + a3)


@wp.kernel
def v2_fwd_vec4_kernel(
    depth: wp.array(dtype=wp.float32),  # [n_depth]
    feat: wp.array(dtype=wp.vec4f),  # [n_rows * C/4]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    interval_starts: wp.array(dtype=wp.int32),  # [M]
    interval_lengths: wp.array(dtype=wp.int32),  # [M]
    n_depth: wp.int32,
    n_rows: wp.int32,
    n_cells: wp.int32,
    quads: wp.int32,  # C / 4
    flags: wp.array(dtype=wp.int32),  # [V2_FLAGS]
    out: wp.array(dtype=wp.vec4f),  # [n_cells * C/4], pre-zeroed
):
    # v2_fwd_kernel with one thread per (interval, channel quad): four points per trip into four accumulators (their
    # loads do not wait for each other), added as (a0 + a1) + (a2 + a3); every thread checks every point, so a
    # violation turns all the interval's channels to NaN
    tid = wp.tid()
    i = tid // quads
    q = tid - i * quads
    s, n, cell, bad = v2_interval_place(i, interval_starts, interval_lengths, ranks_bev, n_cells, flags)
    if cell < 0:
        return
    if flags[V2_SUSPECT] == 0:  # every point's ranks checked by v2_point_check_kernel (see there)
        if ranks_bev[s + n - 1] != cell:
            flags[3] = 1
            bad = 1
        acc = v2_sum_vec4(depth, feat, ranks_depth, ranks_feat, s, n, quads, q)
        if bad != 0:
            acc = wp.vec4f(wp.nan)
        out[cell * quads + q] = acc
        return
    bad_cell = int(0)
    # (an index out of range reads entry 0 and adds zero; no branch in the loop, the flags after it)
    bad_depth = int(0)
    bad_feat = int(0)
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    k = int(0)
    while k + 4 <= n:
        p = s + k
        d0 = ranks_depth[p]
        d1 = ranks_depth[p + 1]
        d2 = ranks_depth[p + 2]
        d3 = ranks_depth[p + 3]
        f0 = ranks_feat[p]
        f1 = ranks_feat[p + 1]
        f2 = ranks_feat[p + 2]
        f3 = ranks_feat[p + 3]
        ok0 = d0 >= 0 and d0 < n_depth and f0 >= 0 and f0 < n_rows
        ok1 = d1 >= 0 and d1 < n_depth and f1 >= 0 and f1 < n_rows
        ok2 = d2 >= 0 and d2 < n_depth and f2 >= 0 and f2 < n_rows
        ok3 = d3 >= 0 and d3 < n_depth and f3 >= 0 and f3 < n_rows
        # the four cells loaded before they are compared: inside one `and` chain each load would wait for the last
        # comparison (short-circuit), four dependent loads a trip
        e0 = ranks_bev[p]
        e1 = ranks_bev[p + 1]
        e2 = ranks_bev[p + 2]
        e3 = ranks_bev[p + 3]
        bad_cell = wp.where(e0 == cell and e1 == cell and e2 == cell and e3 == cell, bad_cell, 1)
        bad_depth = wp.where(d0 >= 0 and d0 < n_depth and d1 >= 0 and d1 < n_depth and d2 >= 0 and d2 < n_depth
                             and d3 >= 0 and d3 < n_depth, bad_depth, 1)
        bad_feat = wp.where(f0 >= 0 and f0 < n_rows and f1 >= 0 and f1 < n_rows and f2 >= 0 and f2 < n_rows
                            and f3 >= 0 and f3 < n_rows, bad_feat, 1)
        a0 += wp.where(ok0, depth[wp.where(ok0, d0, 0)], 0.0) * feat[wp.where(ok0, f0, 0) * quads + q]
        a1 += wp.where(ok1, depth[wp.where(ok1, d1, 0)], 0.0) * feat[wp.where(ok1, f1, 0) * quads + q]
        a2 += wp.where(ok2, depth[wp.where(ok2, d2, 0)], 0.0) * feat[wp.where(ok2, f2, 0) * quads + q]
        a3 += wp.where(ok3, depth[wp.where(ok3, d3, 0)], 0.0) * feat[wp.where(ok3, f3, 0) * quads + q]
        k += 4
    while k < n:
        d0 = ranks_depth[s + k]
        f0 = ranks_feat[s + k]
        ok_d = d0 >= 0 and d0 < n_depth
        ok_f = f0 >= 0 and f0 < n_rows
        ok0 = ok_d and ok_f
        bad_cell = wp.where(ranks_bev[s + k] == cell, bad_cell, 1)
        bad_depth = wp.where(ok_d, bad_depth, 1)
        bad_feat = wp.where(ok_f, bad_feat, 1)
        a0 += wp.where(ok0, depth[wp.where(ok0, d0, 0)], 0.0) * feat[wp.where(ok0, f0, 0) * quads + q]
        k += 1
    bad = v2_point_flags(bad, bad_cell, bad_depth, bad_feat, flags)
    acc = (a0 + a1) + (a2 + a3)
    if bad != 0:
        acc = wp.vec4f(wp.nan)
    out[cell * quads + q] = acc


@wp.kernel
def v2_grad_depth_vec4_kernel(
    grad_out: wp.array(dtype=wp.vec4f),  # [n_cells * C/4]
    feat: wp.array(dtype=wp.vec4f),  # [n_rows * C/4]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    n_depth: wp.int32,
    n_rows: wp.int32,
    n_cells: wp.int32,
    quads: wp.int32,
    grad_depth: wp.array(dtype=wp.float32),  # [n_depth], pre-zeroed
):
    # v2_grad_depth_kernel, four quads per trip into four accumulators
    p = wp.tid()
    rd = ranks_depth[p]
    rf = ranks_feat[p]
    rb = ranks_bev[p]
    if rd < 0 or rd >= n_depth or rf < 0 or rf >= n_rows or rb < 0 or rb >= n_cells:
        return
    g = rb * quads
    h = rf * quads
    a0 = float(0.0)
    a1 = float(0.0)
    a2 = float(0.0)
    a3 = float(0.0)
    q = int(0)
    while q + 4 <= quads:
        a0 += wp.dot(grad_out[g + q], feat[h + q])
        a1 += wp.dot(grad_out[g + q + 1], feat[h + q + 1])
        a2 += wp.dot(grad_out[g + q + 2], feat[h + q + 2])
        a3 += wp.dot(grad_out[g + q + 3], feat[h + q + 3])
        q += 4
    while q < quads:
        a0 += wp.dot(grad_out[g + q], feat[h + q])
        q += 1
    wp.atomic_add(grad_depth, rd, (a0 + a1) + (a2 + a3))


@wp.kernel
def v2_grad_feat_vec4_kernel(
    grad_out: wp.array(dtype=wp.vec4f),  # [n_cells * C/4]
    depth: wp.array(dtype=wp.float32),  # [n_depth]
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    order: wp.array(dtype=wp.int64),  # [P]: the points sorted by ranks_feat (stable)
    row_start: wp.array(dtype=wp.int64),  # [n_rows + 1]
    n_depth: wp.int32,
    n_cells: wp.int32,
    quads: wp.int32,
    grad_feat: wp.array(dtype=wp.vec4f),  # [n_rows * C/4]
):
    # v2_grad_feat_kernel with one thread per (feature row, channel quad), the row's points in order. Four points'
    # loads per trip are issued before any of their terms is added (the chain of three dependent loads per point
    # overlaps across the four); the terms are still added one by one in point order, so the sum is the loop's. A
    # point with an index out of range reads entry 0 and adds zero.
    tid = wp.tid()
    r = tid // quads
    q = tid - r * quads
    acc = wp.vec4f()
    zero = wp.vec4f()
    o = wp.int32(row_start[r])
    end = wp.int32(row_start[r + 1])
    while o + 4 <= end:
        p0 = wp.int32(order[o])
        p1 = wp.int32(order[o + 1])
        p2 = wp.int32(order[o + 2])
        p3 = wp.int32(order[o + 3])
        d0 = ranks_depth[p0]
        d1 = ranks_depth[p1]
        d2 = ranks_depth[p2]
        d3 = ranks_depth[p3]
        b0 = ranks_bev[p0]
        b1 = ranks_bev[p1]
        b2 = ranks_bev[p2]
        b3 = ranks_bev[p3]
        ok0 = d0 >= 0 and d0 < n_depth and b0 >= 0 and b0 < n_cells
        ok1 = d1 >= 0 and d1 < n_depth and b1 >= 0 and b1 < n_cells
        ok2 = d2 >= 0 and d2 < n_depth and b2 >= 0 and b2 < n_cells
        ok3 = d3 >= 0 and d3 < n_depth and b3 >= 0 and b3 < n_cells
        t0 = depth[wp.where(ok0, d0, 0)] * grad_out[wp.where(ok0, b0, 0) * quads + q]
        t1 = depth[wp.where(ok1, d1, 0)] * grad_out[wp.where(ok1, b1, 0) * quads + q]
        t2 = depth[wp.where(ok2, d2, 0)] * grad_out[wp.where(ok2, b2, 0) * quads + q]
        t3 = depth[wp.where(ok3, d3, 0)] * grad_out[wp.where(ok3, b3, 0) * quads + q]
        acc += wp.where(ok0, t0, zero)
        acc += wp.where(ok1, t1, zero)
        acc += wp.where(ok2, t2, zero)
        acc += wp.where(ok3, t3, zero)
        o += 4
    while o < end:
        p = wp.int32(order[o])
        rd = ranks_depth[p]
        rb = ranks_bev[p]
        if rd >= 0 and rd < n_depth and rb >= 0 and rb < n_cells:
            acc += depth[rd] * grad_out[rb * quads + q]
        o += 1
    grad_feat[tid] = acc


VEC4 = {  # element type -> (Warp scalar, Warp 4-vector) of the vec4 kernels
    "float16": (wp.float16, wp.types.vector(4, wp.float16)),
    "bfloat16": (wp.bfloat16, wp.types.vector(4, wp.bfloat16)),
    "float32": (wp.float32, wp.vec4f),
}


def vec4_type(dtype, channels: int):
    """The Warp 4-vector type of the four-channels-per-thread kernels for a torch dtype, or None (C % 4 != 0, or a
    dtype without them: float64)."""
    if channels <= 0 or channels % 4:
        return None
    entry = VEC4.get(str(dtype).removeprefix("torch."))
    return entry[1] if entry else None
