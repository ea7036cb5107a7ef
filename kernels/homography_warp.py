"""Warp kernels of the batched homography warp (bilinear ``warpPerspective``) and its image gradient.

Convention:
    image pixel ``(x, y)`` = (column, row); integer coordinates are pixel centres (OpenCV). ``hinv[b]`` maps
    **destination → source** pixels (the inverse of the user's source → destination homography). Destination pixel
    ``(x, y)`` samples the source at ``(sx, sy) = (hinv · [x, y, 1])`` after the homogeneous divide, bilinearly from
    the four source pixels around it. ``border == 0``: taps outside the source are zero; ``border == 1``: taps are
    clamped to the nearest edge pixel (replicate). A destination pixel whose homogeneous ``w`` is zero samples the
    point ``(-2, -2)`` (zero, or the corner pixel with replicate).

One thread per destination pixel handles all ``C`` channels and reads the source in its own dtype (uint8, float16,
float32, float64): no float copy of the input. The coordinate/weight arithmetic runs in ``hinv``'s dtype; each
homogeneous coordinate is evaluated as ``hinv[i, 0] · x + (hinv[i, 1] · y + hinv[i, 2])``. The CPU forward is
``homography_warp_cpu``'s row kernel (same arithmetic, bit-identical); this per-pixel one is the CUDA path.
Nothing here validates its inputs: ``dgbev_warp.ops.warp_perspective`` does.
"""
from typing import Any

import warp as wp

# hand-written backward kernels below: no Warp adjoints (halves the compile time)
# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"enable_backward": False, "default_grid_stride": False})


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
for _c in (wp.float32, wp.float64):
    wp.overload(
        warp_perspective_bwd,
        {
            "grad_out": wp.array(dtype=_c, ndim=4),
            "hinv": wp.array(dtype=_c, ndim=3),
            "grad_src": wp.array(dtype=_c, ndim=4),
        },
    )


@wp.kernel
def invert_homographies(
    h: wp.array(dtype=wp.float64, ndim=3),  # [B, 3, 3] source -> destination
    hinv: wp.array(dtype=wp.float64, ndim=3),  # [B, 3, 3] destination -> source (up to scale, see below)
    bad: wp.array(dtype=wp.int32),  # [1], set to 1 if any matrix is non-finite or singular
):
    # closed-form adjugate / determinant, one thread per matrix (a single launch instead of ~30 tiny torch ops).
    # Singular: a zero or non-finite matrix, or |det| <= 1e-12 * perm(|H|), the sum of the magnitudes of det's six
    # terms (det lost to cancellation; invariant to the scale of H, and a translation's terms do not cancel, so a
    # large translation passes). The inverse is adj / det; a homography is defined up to scale, and where the
    # largest |entry| of adj / det lies outside [1e-12, 1e12] (H * 1e50, H * 1e-40: it would under- or overflow
    # float32) the inverse of H / max|H| scaled to largest |entry| 1 (sign of det kept) is returned instead.
    b = wp.tid()
    a00, a01, a02 = h[b, 0, 0], h[b, 0, 1], h[b, 0, 2]
    a10, a11, a12 = h[b, 1, 0], h[b, 1, 1], h[b, 1, 2]
    a20, a21, a22 = h[b, 2, 0], h[b, 2, 1], h[b, 2, 2]
    scale = wp.max(wp.max(wp.max(wp.abs(a00), wp.abs(a01)), wp.max(wp.abs(a02), wp.abs(a10))),
                   wp.max(wp.max(wp.abs(a11), wp.abs(a12)), wp.max(wp.max(wp.abs(a20), wp.abs(a21)), wp.abs(a22))))
    finite = (wp.isfinite(a00) and wp.isfinite(a01) and wp.isfinite(a02) and wp.isfinite(a10) and wp.isfinite(a11)
              and wp.isfinite(a12) and wp.isfinite(a20) and wp.isfinite(a21) and wp.isfinite(a22))
    ok = finite and scale > wp.float64(0.0)
    s = wp.float64(1.0)
    if ok:
        s = scale
    # the matrix scaled to largest |entry| 1 (a division: 1 / scale overflows for a subnormal scale): the
    # singularity test and the fallback inverse
    n00, n01, n02 = a00 / s, a01 / s, a02 / s
    n10, n11, n12 = a10 / s, a11 / s, a12 / s
    n20, n21, n22 = a20 / s, a21 / s, a22 / s
    d00 = n11 * n22 - n12 * n21
    d01 = n02 * n21 - n01 * n22
    d02 = n01 * n12 - n02 * n11
    d10 = n12 * n20 - n10 * n22
    d11 = n00 * n22 - n02 * n20
    d12 = n02 * n10 - n00 * n12
    d20 = n10 * n21 - n11 * n20
    d21 = n01 * n20 - n00 * n21
    d22 = n00 * n11 - n01 * n10
    ndet = n00 * d00 + n01 * d10 + n02 * d20
    p00, p01, p02 = wp.abs(n00), wp.abs(n01), wp.abs(n02)
    p10, p11, p12 = wp.abs(n10), wp.abs(n11), wp.abs(n12)
    p20, p21, p22 = wp.abs(n20), wp.abs(n21), wp.abs(n22)
    perm = (p00 * (p11 * p22 + p12 * p21) + p01 * (p10 * p22 + p12 * p20) + p02 * (p10 * p21 + p11 * p20))
    ok = ok and wp.isfinite(ndet) and wp.abs(ndet) > wp.float64(1e-12) * perm
    # the plain inverse of H: its own cofactors, not d / s² (adj(sH) = s² adj(H)), so that at ordinary scales the
    # inverse rounds exactly as adj(H) / det(H) does; the scaled cofactors serve only the singularity test and the
    # extreme-scale fallback (nine more products per matrix, one thread each)
    c00 = a11 * a22 - a12 * a21
    c01 = a02 * a21 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c10 = a12 * a20 - a10 * a22
    c11 = a00 * a22 - a02 * a20
    c12 = a02 * a10 - a00 * a12
    c20 = a10 * a21 - a11 * a20
    c21 = a01 * a20 - a00 * a21
    c22 = a00 * a11 - a01 * a10
    det = a00 * c00 + a01 * c10 + a02 * c20
    plain = wp.isfinite(det) and det != wp.float64(0.0)
    k = wp.float64(1.0)
    if plain:
        k = wp.float64(1.0) / det
        big = wp.max(wp.max(wp.max(wp.abs(c00), wp.abs(c01)), wp.max(wp.abs(c02), wp.abs(c10))),
                     wp.max(wp.max(wp.abs(c11), wp.abs(c12)), wp.max(wp.max(wp.abs(c20), wp.abs(c21)), wp.abs(c22))))
        big = big * wp.abs(k)
        plain = wp.isfinite(big) and big >= wp.float64(1e-12) and big <= wp.float64(1e12)
    if not plain:
        c00, c01, c02 = d00, d01, d02
        c10, c11, c12 = d10, d11, d12
        c20, c21, c22 = d20, d21, d22
        dmax = wp.max(wp.max(wp.max(wp.abs(d00), wp.abs(d01)), wp.max(wp.abs(d02), wp.abs(d10))),
                      wp.max(wp.max(wp.abs(d11), wp.abs(d12)), wp.max(wp.max(wp.abs(d20), wp.abs(d21)), wp.abs(d22))))
        k = wp.float64(1.0)
        if dmax > wp.float64(0.0) and wp.isfinite(dmax):
            k = wp.float64(1.0) / dmax
        if ndet < wp.float64(0.0):
            k = -k
    if not ok:
        bad[0] = 1  # the caller raises
        k = wp.float64(0.0)
    hinv[b, 0, 0] = c00 * k
    hinv[b, 0, 1] = c01 * k
    hinv[b, 0, 2] = c02 * k
    hinv[b, 1, 0] = c10 * k
    hinv[b, 1, 1] = c11 * k
    hinv[b, 1, 2] = c12 * k
    hinv[b, 2, 0] = c20 * k
    hinv[b, 2, 1] = c21 * k
    hinv[b, 2, 2] = c22 * k
