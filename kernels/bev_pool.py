"""Warp kernels of the BEV (voxel) pooling op: deterministic interval sums, no float atomics.

Convention:
    Inputs are flat views. ``depth`` is ``[B*N*D*fH*fW]``, ``feat`` is ``[B*N*fH*fW*C]`` (channel-last),
    ``ranks_depth[p]`` / ``ranks_feat[p]`` / ``ranks_bev[p]`` give, for point ``p``, its flat index into depth, its
    feature-pixel index (row of ``feat`` viewed ``[-1, C]``) and its flat BEV cell index. Intervals
    (``interval_starts[i]``, ``interval_lengths[i]`` >= 1) are runs of consecutive points that share one cell (forward)
    or one feature pixel (backward of ``feat``).

    Output layout: cell-major, channel-last: cell ``r`` and channel ``c`` live at ``r * C + c`` (``[n_cells, C]``);
    ``grad_out`` has the same layout. The torch op turns this into ``[B, C, Y, X]`` by a permuted view, as
    BEVDet's ``bev_pool_v2`` does. Writes and ``grad_out`` reads are then contiguous rows of C values per cell.

    Runs: within one interval, points that repeat the previous point's feature pixel (forward) or cell (backward of
    ``feat``) are summed as scalars first and their shared row is read once: ``sum_p d_p * f = (sum_p d_p) * f``.
    :func:`~dgbev_warp.ops.pool_plan.build_pool_plan` orders each cell's points by pixel, then depth, so that the
    depth bins of one ray that fall into one cell are consecutive. Any order is correct; this one reads less.

    Element types: ``depth``/``feat``/``out`` share one type T (float16, bfloat16, float32, float64); sums run in the
    type of ``zero`` (float32, or float64 for float64 inputs) and are rounded to T once at the end.

Nothing here checks bounds: the torch-facing ops in ``dgbev_warp.ops.bev_pool`` validate every index first.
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
def bev_pool_fwd_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW]
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C]
    ranks_depth: wp.array(dtype=wp.int32),  # [P], sorted by cell
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    interval_starts: wp.array(dtype=wp.int32),  # [M]
    interval_lengths: wp.array(dtype=wp.int32),  # [M]
    channels: wp.int32,
    zero: Any,  # accumulator type's zero
    out: wp.array(dtype=Any),  # [n_cells * C], pre-zeroed
):
    # one thread per (interval, channel), channel fastest: neighbouring threads read neighbouring feature channels
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = zero
    pix = ranks_feat[start]
    w = zero  # depth summed over the current run of points of pixel `pix`
    for k in range(count):
        p = start + k
        f = ranks_feat[p]
        if f != pix:
            acc += w * type(zero)(feat[pix * channels + c])
            w = zero
            pix = f
        w += type(zero)(depth[ranks_depth[p]])
    acc += w * type(zero)(feat[pix * channels + c])
    out[ranks_bev[start] * channels + c] = out.dtype(acc)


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


@wp.kernel
def bev_pool_bwd_feat_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C]
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW]
    ranks_depth: wp.array(dtype=wp.int32),  # [P], sorted by feature pixel
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    interval_starts: wp.array(dtype=wp.int32),  # [M'], one run per feature pixel
    interval_lengths: wp.array(dtype=wp.int32),  # [M']
    channels: wp.int32,
    zero: Any,
    grad_feat: wp.array(dtype=Any),  # [B*N*fH*fW*C], pre-zeroed
):
    # one thread per (feature pixel, channel): gather grad_out of every cell its depth points fell in
    tid = wp.tid()
    j = tid // channels
    c = tid - j * channels
    start = interval_starts[j]
    count = interval_lengths[j]
    acc = zero
    cell = ranks_bev[start]
    w = zero  # depth summed over the current run of points in cell `cell`
    for k in range(count):
        p = start + k
        r = ranks_bev[p]
        if r != cell:
            acc += w * type(zero)(grad_out[cell * channels + c])
            w = zero
            cell = r
        w += type(zero)(depth[ranks_depth[p]])
    acc += w * type(zero)(grad_out[cell * channels + c])
    grad_feat[ranks_feat[start] * channels + c] = grad_feat.dtype(acc)


# ---- four channels per thread (C % 4 == 0; float16 / bfloat16 / float32): rows are read and written as 4-vectors ----
# (one 8- or 16-byte access instead of four scalar ones, and a quarter of the index loads and loop trips). Same sums
# per channel in the same point order as the scalar kernels (so the forward and grad_feat match them bit for bit on
# the CPU; a compiler may still contract differently); grad_depth sums each 4-channel group first.
@wp.kernel
def bev_pool_fwd_vec4_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    quads: wp.int32,  # C / 4
    out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T, pre-zeroed
):
    tid = wp.tid()  # (interval, channel quad), quad fastest
    i = tid // quads
    q = tid - i * quads
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = wp.vec4f()
    pix = ranks_feat[start]
    w = wp.float32(0.0)
    for k in range(count):
        p = start + k
        f = ranks_feat[p]
        if f != pix:
            acc += wp.vec4f(feat[pix * quads + q]) * w
            w = wp.float32(0.0)
            pix = f
        w += wp.float32(depth[ranks_depth[p]])
    acc += wp.vec4f(feat[pix * quads + q]) * w
    out[ranks_bev[start] * quads + q] = out.dtype(acc)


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
    acc = wp.float32(0.0)
    for q in range(quads):
        acc += wp.dot(wp.vec4f(grad_out[r * quads + q]), wp.vec4f(feat[f * quads + q]))
    write_run(grad_depth, ranks_depth, ranks_bev, ranks_feat, p, grad_depth.dtype(acc))


@wp.kernel
def bev_pool_bwd_feat_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * C/4] of 4-vectors of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # sorted by feature pixel
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    quads: wp.int32,
    grad_feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T, pre-zeroed
):
    tid = wp.tid()  # (feature pixel, channel quad)
    j = tid // quads
    q = tid - j * quads
    start = interval_starts[j]
    count = interval_lengths[j]
    acc = wp.vec4f()
    cell = ranks_bev[start]
    w = wp.float32(0.0)
    for k in range(count):
        p = start + k
        r = ranks_bev[p]
        if r != cell:
            acc += wp.vec4f(grad_out[cell * quads + q]) * w
            w = wp.float32(0.0)
            cell = r
        w += wp.float32(depth[ranks_depth[p]])
    acc += wp.vec4f(grad_out[cell * quads + q]) * w
    grad_feat[ranks_feat[start] * quads + q] = grad_feat.dtype(acc)


VEC4 = {  # element type -> (Warp scalar, Warp 4-vector) of the vec4 kernels
    "float16": (wp.float16, wp.types.vector(4, wp.float16)),
    "bfloat16": (wp.bfloat16, wp.types.vector(4, wp.bfloat16)),
    "float32": (wp.float32, wp.vec4f),
}
