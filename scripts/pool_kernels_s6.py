"""The BEV pooling kernels of sessions 5-6 (one thread per (interval of *points*, channels)), kept as the A/B baseline
of ``scripts/pool_kernel_sweep.py`` after the op moved to the run plan (``dgbev_warp.kernels.bev_pool``).

Each point's depth is read inside the channel threads' loop (a run of points with one pixel sums its depths first);
the backward of depth runs one thread per point, the first of a (cell, pixel) run writing the whole run.
"""
from typing import Any

import warp as wp

@wp.func
def continues_run(ranks_bev: wp.array(dtype=wp.int32), ranks_feat: wp.array(dtype=wp.int32), p: wp.int32):
    """True when point ``p`` has the previous point's cell and pixel (it is not the first of its run)."""
    if p == 0:
        return False
    return ranks_bev[p - 1] == ranks_bev[p] and ranks_feat[p - 1] == ranks_feat[p]


@wp.func
def write_run(grad_depth: wp.array(dtype=Any), ranks_depth: wp.array(dtype=wp.int32),
              ranks_bev: wp.array(dtype=wp.int32), ranks_feat: wp.array(dtype=wp.int32), p: wp.int32, value: Any):
    """Write ``value`` to the depth gradient of point ``p`` and of every following point of its (cell, pixel) run."""
    r = ranks_bev[p]
    f = ranks_feat[p]
    grad_depth[ranks_depth[p]] = value
    n = ranks_bev.shape[0]
    k = p + 1
    while k < n:
        if ranks_bev[k] != r or ranks_feat[k] != f:
            break
        grad_depth[ranks_depth[k]] = value
        k += 1


@wp.kernel
def interval_sum_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW]
    rows: wp.array(dtype=Any),  # [n_rows * C]: feat (forward) or grad_out (backward of feat)
    ranks_depth: wp.array(dtype=wp.int32),  # [P], grouped into intervals
    row_of: wp.array(dtype=wp.int32),  # [P], the row of `rows` each point reads
    interval_starts: wp.array(dtype=wp.int32),  # [M]
    interval_lengths: wp.array(dtype=wp.int32),  # [M]
    out_rows: wp.array(dtype=wp.int32),  # [M], the output row of each interval
    channels: wp.int32,
    zero: Any,  # accumulator type's zero
    out: wp.array(dtype=Any),  # [n_out * C], pre-zeroed
):
    # out[out_rows[i], c] = sum over the interval's points p of depth[ranks_depth[p]] * rows[row_of[p], c]:
    #   forward:         rows = feat,     row_of = ranks_feat, out_rows = cells   (intervals: cells)
    #   backward (feat): rows = grad_out, row_of = ranks_bev,  out_rows = pixels  (intervals: feature pixels)
    #   chunks of long intervals: out = the partial sums, out_rows = chunk numbers (then chunk_reduce_kernel)
    # one thread per (interval, channel), channel fastest: neighbouring threads read neighbouring channels; a run of
    # points with one row sums its depths first and reads the row once
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = zero
    row = row_of[start]
    w = zero  # depth summed over the current run of points that read `row`
    for k in range(count):
        p = start + k
        r = row_of[p]
        if r != row:
            acc += w * type(zero)(rows[row * channels + c])
            w = zero
            row = r
        w += type(zero)(depth[ranks_depth[p]])
    acc += w * type(zero)(rows[row * channels + c])
    out[out_rows[i] * channels + c] = out.dtype(acc)


@wp.kernel
def bev_pool_bwd_depth_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C]
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C]
    ranks_depth: wp.array(dtype=wp.int32),  # [P], each depth index at most once
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    channels: wp.int32,
    zero: Any,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW], pre-zeroed
):
    # grad_depth[p] = dot(grad_out[cell, :], feat[pixel, :]): one thread per point, but only the first point of a
    # run of equal (cell, pixel) computes it and writes it to the whole run (the others return at once)
    p = wp.tid()
    if continues_run(ranks_bev, ranks_feat, p):
        return
    r = ranks_bev[p]
    f = ranks_feat[p]
    acc = zero
    for c in range(channels):
        acc += type(zero)(grad_out[r * channels + c]) * type(zero)(feat[f * channels + c])
    write_run(grad_depth, ranks_depth, ranks_bev, ranks_feat, p, grad_depth.dtype(acc))


# ---- four channels per thread (C % 4 == 0; float16 / bfloat16 / float32): rows are read and written as 4-vectors ----
# (one 8- or 16-byte access instead of four scalar ones, and a quarter of the index loads and loop trips). Same sums
# per channel in the same point order as the scalar kernels (so the forward and grad_feat match them bit for bit on
# the CPU; a compiler may still contract differently); grad_depth sums each 4-channel group first.
@wp.kernel
def interval_sum_vec4_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    rows: wp.array(dtype=Any),  # [n_rows * C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    out_rows: wp.array(dtype=wp.int32),
    quads: wp.int32,  # C / 4
    out: wp.array(dtype=Any),  # [n_out * C/4] of 4-vectors of T, pre-zeroed
):
    # interval_sum_kernel, four channels per thread: thread = (interval, channel quad), quad fastest
    tid = wp.tid()
    i = tid // quads
    q = tid - i * quads
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = wp.vec4f()
    row = row_of[start]
    w = wp.float32(0.0)
    for k in range(count):
        p = start + k
        r = row_of[p]
        if r != row:
            acc += wp.vec4f(rows[row * quads + q]) * w
            w = wp.float32(0.0)
            row = r
        w += wp.float32(depth[ranks_depth[p]])
    acc += wp.vec4f(rows[row * quads + q]) * w
    out[out_rows[i] * quads + q] = out.dtype(acc)


@wp.kernel
def bev_pool_bwd_depth_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    quads: wp.int32,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
):
    p = wp.tid()  # one thread per point; the first of a (cell, pixel) run writes the whole run
    if continues_run(ranks_bev, ranks_feat, p):
        return
    r = ranks_bev[p]
    f = ranks_feat[p]
    # four quads per trip into four accumulators: the eight loads of a trip do not wait for each other (a loop of
    # one quad per trip keeps two loads in flight; the H100 sweep had this kernel at ≈ 196 µs for B = 8)
    a0 = wp.float32(0.0)
    a1 = wp.float32(0.0)
    a2 = wp.float32(0.0)
    a3 = wp.float32(0.0)
    g = r * quads
    h = f * quads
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
    write_run(grad_depth, ranks_depth, ranks_bev, ranks_feat, p, grad_depth.dtype((a0 + a1) + (a2 + a3)))
