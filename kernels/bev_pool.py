"""Warp kernels of the BEV (voxel) pooling op: over a run plan (``bev_pool``) and over BEVDet's arrays as given
(``bev_pool_v2``). Deterministic sums, no float atomics in the plan kernels.

Convention:
    Inputs are flat views. ``depth`` is ``[B*N*D*fH*fW]``, ``feat`` is ``[B*N*fH*fW*C]`` (channel-last). The plan's
    points are sorted by BEV cell; ``ranks_depth[p]`` is point ``p``'s flat index into depth. A *run* is a maximal
    stretch of consecutive points with one (cell, feature pixel): its depth bins lie on one camera ray and in one
    cell, so they all multiply one feature row, and ``sum_p d_p * f = (sum_p d_p) * f``. Runs are given as
    ``run_start[j]`` / ``run_len[j]`` (into the points) and the row each run reads (``run_row[j]``: its pixel in the
    forward, its cell in the backward of feat).

    Output layout: cell-major, channel-last: cell ``r`` and channel ``c`` live at ``r * C + c`` (``[n_cells, C]``);
    ``grad_out`` has the same layout. The torch op turns this into ``[B, C, Y, X]`` by a permuted view, as BEVDet's
    ``bev_pool_v2`` does. Writes and ``grad_out`` reads are then contiguous rows of C values per cell.

    One launch per pass:
      * forward ``out[cell] = sum over the cell's runs j of w_j * feat[pixel_j]``, with the run weight
        ``w_j = sum of depth over run j's points`` summed inside the same thread (:func:`pool_sum_vec4_kernel`; no
        weight array, no second launch). The backward of feat is the same sum over the runs grouped by pixel:
        ``grad_feat[pixel] = sum over the pixel's runs of w_j * grad_out[cell_j]``.
      * backward (:func:`pool_grad_vec4_kernel`): threads ``[0, n_depth_threads)`` are runs, each writing
        ``dot(grad_out[cell], feat[pixel])`` to its depth bins; the threads after them are (pixel group, channels)
        sums of the backward of feat. Both gradients in one launch.

    Interval sums read four runs per trip into four accumulators (their loads do not wait for each other), added as
    ``(a0 + a1) + (a2 + a3)`` at the end; run ``k`` of an interval goes to accumulator ``k % 4`` except a tail of
    fewer than four, which goes to ``a0``. The scalar and the four-channel (vec4) kernels use this same order, so they
    agree bit for bit (a compiler may still contract differently). On the CPU, where threads run one after another,
    the op uses the ``*_vec4x4`` kernels when C % 16 == 0: sixteen channels per thread, runs in order.

    Chunks: intervals of more than the plan's ``max_chunk`` runs are summed in two passes, so that no thread walks a
    long chain of loads: the schedule lists the direct intervals first (``i < n_direct``, written to ``out``), then
    the chunks (written to a partial row in the accumulator type); ``chunk_reduce*_kernel`` then adds each long
    interval's chunks in order. Deterministic, like the rest.

    Element types: ``depth``/``feat``/``out`` share one type T (float16, bfloat16, float32, float64); run weights and
    sums are in the accumulator type (float32, or float64 for float64 inputs), rounded to T once at the end.

The op runs the one-pass plan kernels for scalar rows (float64, C % 4 != 0); for four-vector rows it runs the
two-pass kernels of ``bev_pool_two_pass``, measured faster on CUDA and on the CPU, and the one-pass vec4 kernels
here are what ``python -m dgbev_warp.bench.pool_sweep`` compares them with.

The plan kernels do not check bounds: the torch-facing ops in ``dgbev_warp.ops.bev_pool`` validate every plan
first. The ``v2_*`` kernels check every index they read against the array sizes they are given, skip what is out of
range and raise flags (``v2_flags``) that the op reports.
"""
from typing import Any

import warp as wp


@wp.func
def run_weight(depth: wp.array(dtype=Any), ranks_depth: wp.array(dtype=wp.int32), s: wp.int32, n: wp.int32):
    # float32 sum of a run's depths (the vec4 kernels' accumulator type)
    acc = wp.float32(0.0)
    for k in range(n):
        acc += wp.float32(depth[ranks_depth[s + k]])
    return acc


@wp.kernel
def pool_sum_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel (cell order)
    rows: wp.array(dtype=Any),  # [n_pixels * C] of T: feat
    direct: wp.array2d(dtype=wp.int32),  # [3, Md]: first run, runs, output row of the one-pass intervals
    chunks: wp.array2d(dtype=wp.int32),  # [3, Mc]: first run, runs, partial row of the chunks of long intervals
    channels: wp.int32,
    out: wp.array(dtype=Any),  # [n_out * C] of T, pre-zeroed
    partial: wp.array(dtype=Any),  # [n_chunks * C] of the accumulator type (also fixes that type)
):
    # out[row_i, c] = sum over the interval's runs j of w_j * rows[pixel_j, c]; one thread per (interval, channel),
    # channel fastest: neighbouring threads read neighbouring channels (and the same depths). Threads [0, Md) are the
    # direct intervals (written to out), the rest the chunks (written to partial).
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    n_direct = direct.shape[1]
    s = int(0)
    n = int(0)
    o = int(0)
    if i < n_direct:
        s = direct[0, i]
        n = direct[1, i]
        o = direct[2, i]
    else:
        s = chunks[0, i - n_direct]
        n = chunks[1, i - n_direct]
        o = chunks[2, i - n_direct]
    a0 = partial.dtype(0.0)
    a1 = partial.dtype(0.0)
    a2 = partial.dtype(0.0)
    a3 = partial.dtype(0.0)
    k = int(0)
    while k + 4 <= n:
        j = s + k
        w0 = partial.dtype(0.0)
        w1 = partial.dtype(0.0)
        w2 = partial.dtype(0.0)
        w3 = partial.dtype(0.0)
        for m in range(runs[1, j]):
            w0 += partial.dtype(depth[ranks_depth[runs[0, j] + m]])
        for m in range(runs[1, j + 1]):
            w1 += partial.dtype(depth[ranks_depth[runs[0, j + 1] + m]])
        for m in range(runs[1, j + 2]):
            w2 += partial.dtype(depth[ranks_depth[runs[0, j + 2] + m]])
        for m in range(runs[1, j + 3]):
            w3 += partial.dtype(depth[ranks_depth[runs[0, j + 3] + m]])
        a0 += w0 * partial.dtype(rows[runs[3, j] * channels + c])
        a1 += w1 * partial.dtype(rows[runs[3, j + 1] * channels + c])
        a2 += w2 * partial.dtype(rows[runs[3, j + 2] * channels + c])
        a3 += w3 * partial.dtype(rows[runs[3, j + 3] * channels + c])
        k += 4
    while k < n:
        j = s + k
        wt = partial.dtype(0.0)
        for m in range(runs[1, j]):
            wt += partial.dtype(depth[ranks_depth[runs[0, j] + m]])
        a0 += wt * partial.dtype(rows[runs[3, j] * channels + c])
        k += 1
    total = (a0 + a1) + (a2 + a3)
    if i < n_direct:
        out[o * channels + c] = out.dtype(total)
    else:
        partial[o * channels + c] = total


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
def pool_grad_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C] of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order; each depth index at most once
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel (cell order)
    feat_runs: wp.array2d(dtype=wp.int32),  # [3, R]: start, length, cell (pixel order)
    groups: wp.array2d(dtype=wp.int32),  # [3, M']: start, length, pixel of the pixel-ordered runs
    n_depth_threads: wp.int32,  # R (depth gradient wanted) or 0
    channels: wp.int32,
    zero: Any,  # the accumulator type's zero
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
    grad_feat: wp.array(dtype=Any),  # [B*N*fH*fW*C] of T, pre-zeroed
):
    tid = wp.tid()
    if tid < n_depth_threads:
        # one thread per run: dot(grad_out[cell, :], feat[pixel, :]), written to each of the run's depth bins
        g = runs[2, tid] * channels
        h = runs[3, tid] * channels
        acc = zero
        for c in range(channels):
            acc += type(zero)(grad_out[g + c]) * type(zero)(feat[h + c])
        value = grad_depth.dtype(acc)
        s = runs[0, tid]
        for k in range(runs[1, tid]):
            grad_depth[ranks_depth[s + k]] = value
        return
    # one thread per (pixel, channel): sum over the pixel's runs of w_j * grad_out[cell_j, c]
    t = tid - n_depth_threads
    i = t // channels
    c = t - i * channels
    s = groups[0, i]
    n = groups[1, i]
    a0 = zero
    a1 = zero
    a2 = zero
    a3 = zero
    k = int(0)
    while k + 4 <= n:
        j = s + k
        w0 = zero
        w1 = zero
        w2 = zero
        w3 = zero
        for m in range(feat_runs[1, j]):
            w0 += type(zero)(depth[ranks_depth[feat_runs[0, j] + m]])
        for m in range(feat_runs[1, j + 1]):
            w1 += type(zero)(depth[ranks_depth[feat_runs[0, j + 1] + m]])
        for m in range(feat_runs[1, j + 2]):
            w2 += type(zero)(depth[ranks_depth[feat_runs[0, j + 2] + m]])
        for m in range(feat_runs[1, j + 3]):
            w3 += type(zero)(depth[ranks_depth[feat_runs[0, j + 3] + m]])
        a0 += w0 * type(zero)(grad_out[feat_runs[2, j] * channels + c])
        a1 += w1 * type(zero)(grad_out[feat_runs[2, j + 1] * channels + c])
        a2 += w2 * type(zero)(grad_out[feat_runs[2, j + 2] * channels + c])
        a3 += w3 * type(zero)(grad_out[feat_runs[2, j + 3] * channels + c])
        k += 4
    while k < n:
        j = s + k
        wt = zero
        for m in range(feat_runs[1, j]):
            wt += type(zero)(depth[ranks_depth[feat_runs[0, j] + m]])
        a0 += wt * type(zero)(grad_out[feat_runs[2, j] * channels + c])
        k += 1
    grad_feat[groups[2, i] * channels + c] = grad_feat.dtype((a0 + a1) + (a2 + a3))


# ---- four channels per thread (C % 4 == 0; float16 / bfloat16 / float32): rows are read and written as 4-vectors ----
# (one 8- or 16-byte access instead of four scalar ones, and a quarter of the index loads and loop trips).
@wp.kernel
def pool_sum_vec4_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel
    rows: wp.array(dtype=Any),  # [n_pixels * C/4] of 4-vectors of T
    direct: wp.array2d(dtype=wp.int32),  # [3, Md]
    chunks: wp.array2d(dtype=wp.int32),  # [3, Mc]
    quads: wp.int32,  # C / 4
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T, pre-zeroed
    partial: wp.array(dtype=wp.vec4f),  # [n_chunks * C/4]
):
    # pool_sum_kernel, four channels per thread: thread = (interval, channel quad), quad fastest
    tid = wp.tid()
    i = tid // quads
    q = tid - i * quads
    n_direct = direct.shape[1]
    s = int(0)
    n = int(0)
    o = int(0)
    if i < n_direct:
        s = direct[0, i]
        n = direct[1, i]
        o = direct[2, i]
    else:
        s = chunks[0, i - n_direct]
        n = chunks[1, i - n_direct]
        o = chunks[2, i - n_direct]
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    k = int(0)
    while k + 4 <= n:
        j = s + k
        a0 += run_weight(depth, ranks_depth, runs[0, j], runs[1, j]) * wp.vec4f(rows[runs[3, j] * quads + q])
        a1 += run_weight(depth, ranks_depth, runs[0, j + 1], runs[1, j + 1]) * wp.vec4f(
            rows[runs[3, j + 1] * quads + q])
        a2 += run_weight(depth, ranks_depth, runs[0, j + 2], runs[1, j + 2]) * wp.vec4f(
            rows[runs[3, j + 2] * quads + q])
        a3 += run_weight(depth, ranks_depth, runs[0, j + 3], runs[1, j + 3]) * wp.vec4f(
            rows[runs[3, j + 3] * quads + q])
        k += 4
    while k < n:
        j = s + k
        a0 += run_weight(depth, ranks_depth, runs[0, j], runs[1, j]) * wp.vec4f(rows[runs[3, j] * quads + q])
        k += 1
    total = (a0 + a1) + (a2 + a3)
    if i < n_direct:
        out[o * quads + q] = out.dtype(total)
    else:
        partial[o * quads + q] = total


@wp.kernel
def pool_sum_vec4x4_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P]
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel
    rows: wp.array(dtype=Any),  # [n_pixels * C/4] of 4-vectors of T
    direct: wp.array2d(dtype=wp.int32),  # [3, Md]
    chunks: wp.array2d(dtype=wp.int32),  # [3, Mc]
    quads: wp.int32,  # C / 4, a multiple of 4
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T, pre-zeroed
    partial: wp.array(dtype=wp.vec4f),  # [n_chunks * C/4]
):
    # the CPU's interval sum (C % 16 == 0): sixteen channels (four quads) per thread, one run per trip, so a run's
    # weight and index are computed once per 16 channels (the CPU runs the threads one after another). Each channel
    # sums its runs in order (not the vec4 kernel's order).
    tid = wp.tid()
    groups = quads // 4
    i = tid // groups
    q = (tid - i * groups) * 4
    n_direct = direct.shape[1]
    s = int(0)
    n = int(0)
    o = int(0)
    if i < n_direct:
        s = direct[0, i]
        n = direct[1, i]
        o = direct[2, i]
    else:
        s = chunks[0, i - n_direct]
        n = chunks[1, i - n_direct]
        o = chunks[2, i - n_direct]
    a0 = wp.vec4f()
    a1 = wp.vec4f()
    a2 = wp.vec4f()
    a3 = wp.vec4f()
    for k in range(n):
        j = s + k
        r = runs[3, j] * quads + q
        wk = run_weight(depth, ranks_depth, runs[0, j], runs[1, j])
        a0 += wk * wp.vec4f(rows[r])
        a1 += wk * wp.vec4f(rows[r + 1])
        a2 += wk * wp.vec4f(rows[r + 2])
        a3 += wk * wp.vec4f(rows[r + 3])
    o = o * quads + q
    if i < n_direct:
        out[o] = out.dtype(a0)
        out[o + 1] = out.dtype(a1)
        out[o + 2] = out.dtype(a2)
        out[o + 3] = out.dtype(a3)
    else:
        partial[o] = a0
        partial[o + 1] = a1
        partial[o + 2] = a2
        partial[o + 3] = a3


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
def run_dot_vec4(grad_out: wp.array(dtype=Any), feat: wp.array(dtype=Any), g: wp.int32, h: wp.int32,
                 quads: wp.int32):
    # dot(grad_out[g : g + quads], feat[h : h + quads]) over 4-vectors, four quads per trip into four accumulators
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
    return (a0 + a1) + (a2 + a3)


@wp.kernel
def pool_grad_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel (cell order)
    feat_runs: wp.array2d(dtype=wp.int32),  # [3, R]: start, length, cell (pixel order)
    groups: wp.array2d(dtype=wp.int32),  # [3, M']: start, length, pixel
    n_depth_threads: wp.int32,  # R or 0
    quads: wp.int32,
    per_thread: wp.int32,  # quads per feat thread: 1, or 4 (the CPU, quads % 4 == 0)
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
    grad_feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T, pre-zeroed
):
    tid = wp.tid()
    if tid < n_depth_threads:
        value = grad_depth.dtype(run_dot_vec4(grad_out, feat, runs[2, tid] * quads, runs[3, tid] * quads, quads))
        s = runs[0, tid]
        for k in range(runs[1, tid]):
            grad_depth[ranks_depth[s + k]] = value
        return
    t = tid - n_depth_threads
    per_row = quads // per_thread
    i = t // per_row
    q0 = (t - i * per_row) * per_thread
    s = groups[0, i]
    n = groups[1, i]
    for qq in range(per_thread):
        q = q0 + qq
        a0 = wp.vec4f()
        a1 = wp.vec4f()
        a2 = wp.vec4f()
        a3 = wp.vec4f()
        k = int(0)
        while k + 4 <= n:
            j = s + k
            a0 += run_weight(depth, ranks_depth, feat_runs[0, j], feat_runs[1, j]) * wp.vec4f(
                grad_out[feat_runs[2, j] * quads + q])
            a1 += run_weight(depth, ranks_depth, feat_runs[0, j + 1], feat_runs[1, j + 1]) * wp.vec4f(
                grad_out[feat_runs[2, j + 1] * quads + q])
            a2 += run_weight(depth, ranks_depth, feat_runs[0, j + 2], feat_runs[1, j + 2]) * wp.vec4f(
                grad_out[feat_runs[2, j + 2] * quads + q])
            a3 += run_weight(depth, ranks_depth, feat_runs[0, j + 3], feat_runs[1, j + 3]) * wp.vec4f(
                grad_out[feat_runs[2, j + 3] * quads + q])
            k += 4
        while k < n:
            j = s + k
            a0 += run_weight(depth, ranks_depth, feat_runs[0, j], feat_runs[1, j]) * wp.vec4f(
                grad_out[feat_runs[2, j] * quads + q])
            k += 1
        grad_feat[groups[2, i] * quads + q] = grad_feat.dtype((a0 + a1) + (a2 + a3))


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
V2_FLAGS = len(V2_FLAG_NAMES)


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
    # in the partition. A violation raises its flag and the interval's cell gets NaN (when the cell is in range).
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    P = ranks_bev.shape[0]
    M = interval_starts.shape[0]
    s = interval_starts[i]
    n = interval_lengths[i]
    if s < 0 or n < 1 or s > P - n:
        flags[0] = 1
        return
    bad = int(0)
    expected = int(0)
    if i > 0:
        expected = interval_starts[i - 1] + interval_lengths[i - 1]
    if s != expected or (i == M - 1 and s + n != P):
        flags[1] = 1
        bad = 1
    cell = ranks_bev[s]
    if cell < 0 or cell >= n_cells:
        flags[2] = 1
        return
    if s > 0:
        if ranks_bev[s - 1] >= cell:
            flags[4] = 1
            bad = 1
    # the loop stores nothing and branches on nothing, so that its loads overlap across points (an index out of
    # range reads entry 0 and adds zero; the flags are written after the loop)
    acc = out.dtype(0.0)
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
        if c == 0:  # (a check of the result only: one thread per interval)
            bad_cell = wp.where(ranks_bev[p] == cell, bad_cell, 1)
        term = depth[wp.where(ok_d, rd, 0)] * feat[wp.where(ok_f, rf, 0) * channels + c]
        acc += wp.where(ok_d and ok_f, term, out.dtype(0.0))
    if bad_cell != 0:
        flags[3] = 1
        bad = 1
    if bad_depth != 0:
        flags[5] = 1
        bad = 1
    if bad_feat != 0:
        flags[6] = 1
        bad = 1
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


VEC4 = {  # element type -> (Warp scalar, Warp 4-vector) of the vec4 kernels
    "float16": (wp.float16, wp.types.vector(4, wp.float16)),
    "bfloat16": (wp.bfloat16, wp.types.vector(4, wp.bfloat16)),
    "float32": (wp.float32, wp.vec4f),
}
