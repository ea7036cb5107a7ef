"""Warp kernels of the BEV (voxel) pooling op: deterministic interval sums, no float atomics.

Convention:
    Inputs are flat views. ``depth`` is ``[B*N*D*fH*fW]``, ``feat`` is ``[B*N*fH*fW*C]`` (channel-last),
    ``ranks_depth[p]`` / ``ranks_feat[p]`` / ``ranks_bev[p]`` give, for point ``p``, its flat index into depth, its
    feature-pixel index (row of ``feat`` viewed ``[-1, C]``) and its flat BEV cell index. Intervals
    (``interval_starts[i]``, ``interval_lengths[i]`` >= 1) are runs of consecutive points that share one cell (forward)
    or one feature pixel (backward of ``feat``).

    Output layout: cell ``r`` and channel ``c`` live at ``(r // inner) * C * inner + c * inner + r % inner``, i.e. the
    output is ``[r // inner, C, inner]``. With ``inner = Z*Y*X`` this is BEVDet's ``[B, C, Z, Y, X]``; with
    ``inner = Y*X`` it is ``[B, Z, C, Y, X]`` (z-major channel stacking).

    Element types: ``depth``/``feat``/``out`` share one type T (float16, bfloat16, float32, float64); sums run in the
    type of ``zero`` (float32, or float64 for float64 inputs) and are rounded to T once at the end.

Nothing here checks bounds: the torch-facing ops in ``dgbev_warp.ops.bev_pool`` validate every index first.
"""
from typing import Any

import warp as wp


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
    inner: wp.int32,
    zero: Any,  # accumulator type's zero
    out: wp.array(dtype=Any),  # [n_outer * C * inner], pre-zeroed
):
    # one thread per (interval, channel), channel fastest: neighbouring threads read neighbouring feature channels
    tid = wp.tid()
    i = tid // channels
    c = tid - i * channels
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = zero
    for k in range(count):
        p = start + k
        acc += type(zero)(depth[ranks_depth[p]]) * type(zero)(feat[ranks_feat[p] * channels + c])
    r = ranks_bev[start]
    out[(r // inner) * channels * inner + c * inner + r % inner] = out.dtype(acc)


@wp.kernel
def bev_pool_bwd_depth_kernel(
    grad_out: wp.array(dtype=Any),  # [n_outer * C * inner]
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C]
    ranks_depth: wp.array(dtype=wp.int32),  # [P], each depth index at most once
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    channels: wp.int32,
    inner: wp.int32,
    zero: Any,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW], pre-zeroed
):
    # one thread per point: grad_depth = dot(grad_out[cell, :], feat[pixel, :])
    p = wp.tid()
    r = ranks_bev[p]
    base = (r // inner) * channels * inner + r % inner
    fbase = ranks_feat[p] * channels
    acc = zero
    for c in range(channels):
        acc += type(zero)(grad_out[base + c * inner]) * type(zero)(feat[fbase + c])
    grad_depth[ranks_depth[p]] = grad_depth.dtype(acc)


@wp.kernel
def bev_pool_bwd_feat_kernel(
    grad_out: wp.array(dtype=Any),  # [n_outer * C * inner]
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW]
    ranks_depth: wp.array(dtype=wp.int32),  # [P], sorted by feature pixel
    ranks_feat: wp.array(dtype=wp.int32),  # [P]
    ranks_bev: wp.array(dtype=wp.int32),  # [P]
    interval_starts: wp.array(dtype=wp.int32),  # [M'], one run per feature pixel
    interval_lengths: wp.array(dtype=wp.int32),  # [M']
    channels: wp.int32,
    inner: wp.int32,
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
    for k in range(count):
        p = start + k
        r = ranks_bev[p]
        acc += type(zero)(grad_out[(r // inner) * channels * inner + c * inner + r % inner]) * type(zero)(
            depth[ranks_depth[p]]
        )
    grad_feat[ranks_feat[start] * channels + c] = grad_feat.dtype(acc)


# ---- four channels per thread (C % 4 == 0; float16 / bfloat16 / float32): the features are read as 4-vectors ----
# (one 8- or 16-byte load instead of four scalar ones, and a quarter of the index loads and loop trips). Same sums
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
    inner: wp.int32,
    out: wp.array(dtype=Any),  # [n_outer * C * inner] of T, pre-zeroed
):
    tid = wp.tid()  # (interval, channel quad), quad fastest
    i = tid // quads
    q = tid - i * quads
    start = interval_starts[i]
    count = interval_lengths[i]
    acc = wp.vec4f()
    for k in range(count):
        p = start + k
        acc += wp.vec4f(feat[ranks_feat[p] * quads + q]) * wp.float32(depth[ranks_depth[p]])
    r = ranks_bev[start]
    channels = quads * 4
    base = (r // inner) * channels * inner + (q * 4) * inner + r % inner
    out[base] = out.dtype(acc[0])
    out[base + inner] = out.dtype(acc[1])
    out[base + 2 * inner] = out.dtype(acc[2])
    out[base + 3 * inner] = out.dtype(acc[3])


@wp.kernel
def bev_pool_bwd_depth_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_outer * C * inner] of T
    feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T
    ranks_depth: wp.array(dtype=wp.int32),
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    quads: wp.int32,
    inner: wp.int32,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T, pre-zeroed
):
    p = wp.tid()  # one thread per point
    r = ranks_bev[p]
    base = (r // inner) * quads * 4 * inner + r % inner
    fbase = ranks_feat[p] * quads
    acc = wp.float32(0.0)
    for q in range(quads):
        f = wp.vec4f(feat[fbase + q])
        c = base + q * 4 * inner
        g = wp.vec4f(wp.float32(grad_out[c]), wp.float32(grad_out[c + inner]), wp.float32(grad_out[c + 2 * inner]),
                     wp.float32(grad_out[c + 3 * inner]))
        acc += wp.dot(g, f)
    grad_depth[ranks_depth[p]] = grad_depth.dtype(acc)


@wp.kernel
def bev_pool_bwd_feat_vec4_kernel(
    grad_out: wp.array(dtype=Any),  # [n_outer * C * inner] of T
    depth: wp.array(dtype=Any),  # [B*N*D*fH*fW] of T
    ranks_depth: wp.array(dtype=wp.int32),  # sorted by feature pixel
    ranks_feat: wp.array(dtype=wp.int32),
    ranks_bev: wp.array(dtype=wp.int32),
    interval_starts: wp.array(dtype=wp.int32),
    interval_lengths: wp.array(dtype=wp.int32),
    quads: wp.int32,
    inner: wp.int32,
    grad_feat: wp.array(dtype=Any),  # [B*N*fH*fW*C/4] of 4-vectors of T, pre-zeroed
):
    tid = wp.tid()  # (feature pixel, channel quad)
    j = tid // quads
    q = tid - j * quads
    start = interval_starts[j]
    count = interval_lengths[j]
    channels = quads * 4
    acc = wp.vec4f()
    for k in range(count):
        p = start + k
        r = ranks_bev[p]
        c = (r // inner) * channels * inner + (q * 4) * inner + r % inner
        g = wp.vec4f(wp.float32(grad_out[c]), wp.float32(grad_out[c + inner]), wp.float32(grad_out[c + 2 * inner]),
                     wp.float32(grad_out[c + 3 * inner]))
        acc += g * wp.float32(depth[ranks_depth[p]])
    grad_feat[ranks_feat[start] * quads + q] = grad_feat.dtype(acc)


VEC4 = {  # element type -> (Warp scalar, Warp 4-vector) of the vec4 kernels
    "float16": (wp.float16, wp.types.vector(4, wp.float16)),
    "bfloat16": (wp.bfloat16, wp.types.vector(4, wp.bfloat16)),
    "float32": (wp.float32, wp.vec4f),
}


def _declare_overloads():
    # explicit instances so that one module build covers every supported dtype
    for t, a in ((wp.float16, wp.float32), (wp.bfloat16, wp.float32), (wp.float32, wp.float32), (wp.float64, wp.float64)):
        ta, ia = wp.array(dtype=t), wp.array(dtype=wp.int32)
        wp.overload(bev_pool_fwd_kernel, [ta, ta, ia, ia, ia, ia, ia, wp.int32, wp.int32, a, ta])
        wp.overload(bev_pool_bwd_depth_kernel, [ta, ta, ia, ia, ia, wp.int32, wp.int32, a, ta])
        wp.overload(bev_pool_bwd_feat_kernel, [ta, ta, ia, ia, ia, ia, ia, wp.int32, wp.int32, a, ta])
    for t, v in VEC4.values():
        ta, va, ia = wp.array(dtype=t), wp.array(dtype=v), wp.array(dtype=wp.int32)
        wp.overload(bev_pool_fwd_vec4_kernel, [ta, va, ia, ia, ia, ia, ia, wp.int32, wp.int32, ta])
        wp.overload(bev_pool_bwd_depth_vec4_kernel, [ta, va, ia, ia, ia, wp.int32, wp.int32, ta])
        wp.overload(bev_pool_bwd_feat_vec4_kernel, [ta, ta, ia, ia, ia, ia, ia, wp.int32, wp.int32, va])


_declare_overloads()
