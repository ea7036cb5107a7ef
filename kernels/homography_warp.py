"""Warp kernels of the batched homography warp (bilinear ``warpPerspective``) and its image gradient.

Convention:
    image pixel ``(x, y)`` = (column, row); integer coordinates are pixel centres (OpenCV). ``hinv[b]`` maps
    **destination → source** pixels (the inverse of the user's source → destination homography). Destination pixel
    ``(x, y)`` samples the source at ``(sx, sy) = (hinv · [x, y, 1])`` after the homogeneous divide, bilinearly from
    the four source pixels around it. ``border == 0``: taps outside the source are zero; ``border == 1``: taps are
    clamped to the nearest edge pixel (replicate). A destination pixel whose homogeneous ``w`` is zero samples the
    point ``(-2, -2)`` (zero, or the corner pixel with replicate).

Two forward kernels compute the same thing with the same arithmetic (bit-identical results):

* ``warp_perspective_fwd`` — one thread per destination pixel ``(b, y, x)``: the CUDA path;
* ``warp_perspective_fwd_rows`` — the CPU path, where Warp runs a launch's threads one after another on the calling
  thread and per-thread overhead counts: one thread per destination row, looping over ``x`` with the row's part of
  the homography (``hinv[:, 1] · y + hinv[:, 2]``) hoisted; a short path for interior sample points (all four taps
  inside: no clamping or zeroing, which would change nothing there); flat 1-D arrays (Warp then specialises them to
  unit strides; int32 offsets, so fewer than 2^31 elements); uint8 → float by table look-up; ``C == 3`` unrolled. It
  covers rows ``row_start … row_start + launch_dim − 1`` of the flattened ``B × H_out`` rows so that the caller can
  run disjoint row ranges concurrently (one launch per core). For uint8/float32 sources and outputs in float32 the
  caller uses ``homography_warp_cpu``'s native C++ version of this kernel instead (same results, ~3× faster).

Both read the source in its own dtype (uint8, float16, float32, float64; no float copy of the input) and handle all
``C`` channels per pixel. The coordinate/weight arithmetic runs in ``hinv``'s dtype; each homogeneous coordinate is
evaluated as ``hinv[i, 0] · x + (hinv[i, 1] · y + hinv[i, 2])`` in both kernels. Nothing here validates its inputs:
``dgbev_warp.ops.warp_perspective`` does.
"""
from typing import Any

import warp as wp

# hand-written backward kernels below: no Warp adjoints (halves the compile time)
wp.set_module_options({"enable_backward": False})


@wp.func
def _taps_at(
    a0: Any, a1: Any, a2: Any, kx: Any, ky: Any, kw: Any, fx: Any, h: int, w: int, border: int
):
    """Clamped integer taps and bilinear weights of destination column ``fx`` of a row.

    ``a0, a1, a2`` = ``hinv[b, 0:3, 0]`` (the x column), ``kx, ky, kw`` = ``hinv[b, 0:3, 1] · y + hinv[b, 0:3, 2]``.
    Off-image taps get weight 0 when ``border == 0``.
    """
    zero = fx - fx
    one = zero + type(fx)(1.0)
    sw = a2 * fx + kw
    sx = type(fx)(-2.0)
    sy = type(fx)(-2.0)
    if sw != zero:
        sx = (a0 * fx + kx) / sw
        sy = (a1 * fx + ky) / sw
    if not (sx == sx and sy == sy):  # NaN (0/0, inf/inf): treat as off-image
        sx = type(fx)(-2.0)
        sy = type(fx)(-2.0)
    # keep the integer conversion in range; every tap beyond this band is off-image (or clamps to the same edge)
    sx = wp.clamp(sx, type(fx)(-2.0), type(fx)(w + 1))
    sy = wp.clamp(sy, type(fx)(-2.0), type(fx)(h + 1))
    x0f = wp.floor(sx)
    y0f = wp.floor(sy)
    ax = sx - x0f
    ay = sy - y0f
    x0 = int(x0f)
    y0 = int(y0f)
    x1 = x0 + 1
    y1 = y0 + 1
    wx0 = one - ax
    wx1 = ax
    wy0 = one - ay
    wy1 = ay
    if border == 0:
        if x0 < 0 or x0 >= w:
            wx0 = zero
        if x1 < 0 or x1 >= w:
            wx1 = zero
        if y0 < 0 or y0 >= h:
            wy0 = zero
        if y1 < 0 or y1 >= h:
            wy1 = zero
    x0 = wp.clamp(x0, 0, w - 1)
    x1 = wp.clamp(x1, 0, w - 1)
    y0 = wp.clamp(y0, 0, h - 1)
    y1 = wp.clamp(y1, 0, h - 1)
    return x0, x1, y0, y1, wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1


@wp.func
def _taps(hinv: wp.array(dtype=Any, ndim=3), b: int, x: int, y: int, h: int, w: int, border: int):
    """``_taps_at`` of destination pixel ``(x, y)`` of image ``b``, reading ``hinv`` directly."""
    fy = hinv.dtype(y)
    kx = hinv[b, 0, 1] * fy + hinv[b, 0, 2]
    ky = hinv[b, 1, 1] * fy + hinv[b, 1, 2]
    kw = hinv[b, 2, 1] * fy + hinv[b, 2, 2]
    return _taps_at(hinv[b, 0, 0], hinv[b, 1, 0], hinv[b, 2, 0], kx, ky, kw, hinv.dtype(x), h, w, border)


@wp.func
def _finish(v: Any, to_u8: int):
    """``v``, rounded half up and clamped to ``[0, 255]`` when ``to_u8`` (before a uint8 store)."""
    if to_u8 != 0:
        v = wp.clamp(wp.floor(v + type(v)(0.5)), type(v)(0.0), type(v)(255.0))
    return v


@wp.kernel
def warp_perspective_fwd(
    src: wp.array(dtype=Any, ndim=4),  # [B, C, H, W]
    hinv: wp.array(dtype=Any, ndim=3),  # [B, 3, 3] destination -> source
    border: int,  # 0 zeros, 1 replicate
    to_u8: int,  # 1: round half up and clamp to [0, 255] before the store
    dst: wp.array(dtype=Any, ndim=4),  # [B, C, H_out, W_out]
):
    b, y, x = wp.tid()
    h = src.shape[2]
    w = src.shape[3]
    x0, x1, y0, y1, w00, w01, w10, w11 = _taps(hinv, b, x, y, h, w, border)
    for c in range(src.shape[1]):
        v = (
            w00 * hinv.dtype(src[b, c, y0, x0])
            + w01 * hinv.dtype(src[b, c, y0, x1])
            + w10 * hinv.dtype(src[b, c, y1, x0])
            + w11 * hinv.dtype(src[b, c, y1, x1])
        )
        dst[b, c, y, x] = dst.dtype(_finish(v, to_u8))


# ---- CPU row kernel --------------------------------------------------------------------------------------------------
_MASK = wp.constant(0x7FFFFFFF)  # offsets are masked with it (a no-op for valid ones) so LLVM drops the index wrap


@wp.func
def _row_taps(
    a0: Any, a1: Any, a2: Any, kx: Any, ky: Any, kw: Any, fx: Any, sbase: int, h: int, w: int, border: int
):
    """Flat source offsets (``sbase`` + row · w + column) and bilinear weights of the four taps of column ``fx``.

    Interior sample points (all four taps inside; false for NaN/inf) take a short path with the same arithmetic as
    ``_taps_at`` minus its range handling, which would change nothing there: the results are bit-identical.
    """
    sw = a2 * fx + kw
    sx = (a0 * fx + kx) / sw
    sy = (a1 * fx + ky) / sw
    zero = fx - fx
    o00 = int(0)
    o01 = int(0)
    o10 = int(0)
    o11 = int(0)
    w00 = zero
    w01 = zero
    w10 = zero
    w11 = zero
    if sx >= zero and sx < type(fx)(w - 1) and sy >= zero and sy < type(fx)(h - 1):
        x0f = wp.floor(sx)
        y0f = wp.floor(sy)
        ax = sx - x0f
        ay = sy - y0f
        wx0 = type(fx)(1.0) - ax
        wy0 = type(fx)(1.0) - ay
        w00 = wy0 * wx0
        w01 = wy0 * ax
        w10 = ay * wx0
        w11 = ay * ax
        o00 = (sbase + int(y0f) * w + int(x0f)) & _MASK
        o01 = o00 + 1
        o10 = o00 + w
        o11 = o10 + 1
    else:
        x0, x1, y0, y1, v00, v01, v10, v11 = _taps_at(a0, a1, a2, kx, ky, kw, fx, h, w, border)
        w00 = v00
        w01 = v01
        w10 = v10
        w11 = v11
        o00 = (sbase + y0 * w + x0) & _MASK
        o01 = (sbase + y0 * w + x1) & _MASK
        o10 = (sbase + y1 * w + x0) & _MASK
        o11 = (sbase + y1 * w + x1) & _MASK
    return o00, o01, o10, o11, w00, w01, w10, w11


# _fetch(src, lut, o): source element o in the compute dtype (lut's): a table look-up for uint8 (cheaper than the
# int -> float conversion on CPU, same value), a conversion for float sources (lut unused).
@wp.func
def _fetch(src: wp.array(dtype=wp.uint8), lut: wp.array(dtype=Any), o: int):
    return lut[int(src[o])]


@wp.func
def _fetch(src: wp.array(dtype=wp.float16), lut: wp.array(dtype=Any), o: int):
    return lut.dtype(src[o])


@wp.func
def _fetch(src: wp.array(dtype=wp.float32), lut: wp.array(dtype=Any), o: int):
    return lut.dtype(src[o])


@wp.func
def _fetch(src: wp.array(dtype=wp.float64), lut: wp.array(dtype=Any), o: int):
    return lut.dtype(src[o])


@wp.func
def _bilerp(
    src: wp.array(dtype=Any),
    lut: wp.array(dtype=Any),
    o00: int,
    o01: int,
    o10: int,
    o11: int,
    w00: Any,
    w01: Any,
    w10: Any,
    w11: Any,
):
    """``w00·src[o00] + w01·src[o01] + w10·src[o10] + w11·src[o11]`` in the weights' dtype (the forward's order)."""
    return (
        w00 * _fetch(src, lut, o00)
        + w01 * _fetch(src, lut, o01)
        + w10 * _fetch(src, lut, o10)
        + w11 * _fetch(src, lut, o11)
    )


@wp.kernel
def warp_perspective_fwd_rows(
    src: wp.array(dtype=Any),  # [B*C*H*W] flat view of [B, C, H, W] (< 2^31 elements)
    hinv: wp.array(dtype=Any),  # [B*9] flat view of [B, 3, 3] destination -> source
    lut: wp.array(dtype=Any),  # [256] float(i) in hinv's dtype (read for uint8 sources only)
    c: int,  # channels
    h: int,  # source height
    w: int,  # source width
    ho: int,  # destination height
    wo: int,  # destination width
    border: int,  # 0 zeros, 1 replicate
    to_u8: int,  # 1: round half up and clamp to [0, 255] before the store
    row_start: int,  # first flattened destination row (b * ho + y) of this launch
    dst: wp.array(dtype=Any),  # [B*C*ho*wo] flat view of [B, C, ho, wo] (< 2^31 elements)
):
    # 1-D arrays and a 1-D launch: Warp's CPU backend then specialises contiguous arrays to unit strides.
    r = row_start + wp.tid()
    b = r // ho
    y = r - b * ho
    fy = hinv.dtype(y)
    m = b * 9
    a0 = hinv[m + 0]
    a1 = hinv[m + 3]
    a2 = hinv[m + 6]
    kx = hinv[m + 1] * fy + hinv[m + 2]
    ky = hinv[m + 4] * fy + hinv[m + 5]
    kw = hinv[m + 7] * fy + hinv[m + 8]
    plane = h * w
    oplane = ho * wo
    sbase = b * c * plane
    dbase = (b * c * ho + y) * wo
    x = int(0)
    while x < wo:
        o00, o01, o10, o11, w00, w01, w10, w11 = _row_taps(
            a0, a1, a2, kx, ky, kw, hinv.dtype(x), sbase, h, w, border
        )
        o = (dbase + x) & _MASK
        if c == 3:  # the common case, unrolled
            p2 = plane + plane
            v0 = _bilerp(src, lut, o00, o01, o10, o11, w00, w01, w10, w11)
            v1 = _bilerp(src, lut, o00 + plane, o01 + plane, o10 + plane, o11 + plane, w00, w01, w10, w11)
            v2 = _bilerp(src, lut, o00 + p2, o01 + p2, o10 + p2, o11 + p2, w00, w01, w10, w11)
            dst[o] = dst.dtype(_finish(v0, to_u8))
            dst[o + oplane] = dst.dtype(_finish(v1, to_u8))
            dst[o + oplane + oplane] = dst.dtype(_finish(v2, to_u8))
        else:
            ci = int(0)
            while ci < c:
                dst[o] = dst.dtype(_finish(_bilerp(src, lut, o00, o01, o10, o11, w00, w01, w10, w11), to_u8))
                o00 += plane
                o01 += plane
                o10 += plane
                o11 += plane
                o += oplane
                ci += 1
        x += 1


@wp.kernel
def warp_perspective_bwd(
    grad_out: wp.array(dtype=Any, ndim=4),  # [B, C, H_out, W_out] dL/dout
    hinv: wp.array(dtype=Any, ndim=3),  # [B, 3, 3] destination -> source
    border: int,
    grad_src: wp.array(dtype=Any, ndim=4),  # [B, C, H, W] dL/dsrc, zero-initialised, accumulated atomically
):
    # Scatter of the bilinear weights: each destination pixel adds w·g to its four source taps (atomics: the order
    # of the float additions, hence the last bits, may vary between runs on CUDA).
    b, y, x = wp.tid()
    h = grad_src.shape[2]
    w = grad_src.shape[3]
    x0, x1, y0, y1, w00, w01, w10, w11 = _taps(hinv, b, x, y, h, w, border)
    zero = hinv.dtype(0.0)
    for c in range(grad_out.shape[1]):
        g = grad_out[b, c, y, x]
        if w00 != zero:
            wp.atomic_add(grad_src, b, c, y0, x0, w00 * g)
        if w01 != zero:
            wp.atomic_add(grad_src, b, c, y0, x1, w01 * g)
        if w10 != zero:
            wp.atomic_add(grad_src, b, c, y1, x0, w10 * g)
        if w11 != zero:
            wp.atomic_add(grad_src, b, c, y1, x1, w11 * g)


# Explicit overloads (compiled together, once): sources of every dtype, outputs uint8/float16/float32/float64; the
# arithmetic type is float64 when the source or the output is float64, else float32.
_SRC = (wp.uint8, wp.float16, wp.float32, wp.float64)
_DST = (wp.uint8, wp.float16, wp.float32, wp.float64)
for _s in _SRC:
    for _d in _DST:
        _c = wp.float64 if wp.float64 in (_s, _d) else wp.float32
        wp.overload(
            warp_perspective_fwd,
            {"src": wp.array(dtype=_s, ndim=4), "hinv": wp.array(dtype=_c, ndim=3), "dst": wp.array(dtype=_d, ndim=4)},
        )
        wp.overload(
            warp_perspective_fwd_rows,
            {
                "src": wp.array(dtype=_s),
                "hinv": wp.array(dtype=_c),
                "lut": wp.array(dtype=_c),
                "dst": wp.array(dtype=_d),
            },
        )
for _c in (wp.float32, wp.float64):
    wp.overload(
        warp_perspective_bwd,
        {
            "grad_out": wp.array(dtype=_c, ndim=4),
            "hinv": wp.array(dtype=_c, ndim=3),
            "grad_src": wp.array(dtype=_c, ndim=4),
        },
    )
