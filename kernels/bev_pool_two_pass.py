"""The two-pass BEV pooling kernels over a run plan, which the op runs for four-vector rows on every device (measured
faster than the one-pass kernels of :mod:`dgbev_warp.kernels.bev_pool`, whose every channel thread re-sums its runs' depths;
``python -m dgbev_warp.bench.pool_sweep`` times both): a first launch sums each run's depths into a weight array
(:func:`run_weight_kernel`), a second sums ``w[j] * row`` per interval (:func:`run_sum_vec4_kernel`); the backward
of depth is one thread per run (:func:`run_grad_depth_vec4_kernel`). Same conventions, schedule and summation order
as :mod:`dgbev_warp.kernels.bev_pool`; nothing here checks bounds.
"""
from typing import Any

import warp as wp


@wp.kernel
def run_weight_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # [P], cell order
    run_start: wp.array(dtype=wp.int32),  # [R], first point of each run (the runs in any order)
    run_len: wp.array(dtype=wp.int32),  # [R]
    w: wp.array(dtype=Any),  # [R] of the accumulator type
):
    j = wp.tid()
    s = run_start[j]
    acc = w.dtype(0.0)
    for k in range(run_len[j]):
        acc += w.dtype(depth[ranks_depth[s + k]])
    w[j] = acc


@wp.kernel
def run_sum_kernel(
    w: wp.array(dtype=Any),  # [R] run weights (accumulator type), in the order of the intervals below
    rows: wp.array(dtype=Any),  # [n_rows * C] of T: feat (forward) or grad_out (backward of feat)
    run_row: wp.array(dtype=wp.int32),  # [R], the row of `rows` each run reads (pixel, or cell)
    starts: wp.array(dtype=wp.int32),  # [M], first run of each interval
    lengths: wp.array(dtype=wp.int32),  # [M], runs per interval (>= 1)
    out_rows: wp.array(dtype=wp.int32),  # [M], the output row of each interval (or chunk number)
    channels: wp.int32,
    out: wp.array(dtype=Any),  # [n_out * C], pre-zeroed; T, or the accumulator type for chunk partials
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
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T (or vec4f partials), pre-zeroed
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
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T (or vec4f partials), pre-zeroed
):
    # the CPU's interval sum (C % 16 == 0): sixteen channels (four quads) per thread, one run per trip, so a run's
    # index and weight are read once per 16 channels instead of once per 4 (the CPU runs the threads one after
    # another). Each channel sums its runs in order (not the vec4 kernel's order).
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


@wp.kernel
def run_grad_depth_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    runs: wp.array2d(dtype=wp.int32),  # [4, R]: start, length, cell, pixel
    quads: wp.int32,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
):
    j = wp.tid()  # run_grad_depth_kernel, four quads per trip into four accumulators (eight loads in flight)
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


VEC4 = {  # element type -> (Warp scalar, Warp 4-vector) of the vec4 kernels
    "float16": (wp.float16, wp.types.vector(4, wp.float16)),
    "bfloat16": (wp.bfloat16, wp.types.vector(4, wp.bfloat16)),
    "float32": (wp.float32, wp.vec4f),
}
