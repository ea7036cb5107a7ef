"""Warp kernels of the frustum-geometry op: lift per-cell camera rays to depth bins and map them to the BEV frame.

Convention:
    Arrays are flattened to Warp's four dimensions: camera ``c = b·N + n``, cell ``p = i·fW + j``.
    ``rays[c, p]`` is the camera-frame point (OpenCV: x right, y down, z forward) of feature cell ``(i, j)`` at
    unit camera depth (``z = 1``); ``depth[c, k]`` is the metric camera-z depth of bin ``k``; ``mat[c]`` is the
    affine 3×4 map camera → augmented ego (``bev_aug @ sensor2ego``, top three rows). The lifted point is
    ``out[c, k, p] = mat[c, :, :3] @ (depth[c, k] * rays[c, p]) + mat[c, :, 3]``.

The kernels are generic over the float type (float32 / float64 overloads below). Nothing here validates its inputs:
the torch op in ``dgbev_warp.ops.frustum`` does.
"""
from typing import Any

import warp as wp

# hand-written backward kernels below: no Warp adjoints (halves the compile time)
# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"enable_backward": False, "default_grid_stride": False})


@wp.kernel
def frustum_lift_fwd(
    rays: wp.array(dtype=Any, ndim=3),  # [B*N, fH*fW, 3]
    depth: wp.array(dtype=Any, ndim=2),  # [B*N, D]
    mat: wp.array(dtype=Any, ndim=3),  # [B*N, 3, 4]
    out: wp.array(dtype=Any, ndim=4),  # [B*N, D, fH*fW, 3]
):
    c, k, p = wp.tid()
    d = depth[c, k]
    x = rays[c, p, 0] * d
    y = rays[c, p, 1] * d
    z = rays[c, p, 2] * d
    for r in range(3):
        out[c, k, p, r] = mat[c, r, 0] * x + mat[c, r, 1] * y + mat[c, r, 2] * z + mat[c, r, 3]


@wp.kernel
def frustum_lift_bwd_rays(
    grad: wp.array(dtype=Any, ndim=4),  # [B*N, D, fH*fW, 3] dL/dout
    depth: wp.array(dtype=Any, ndim=2),  # [B*N, D]
    mat: wp.array(dtype=Any, ndim=3),  # [B*N, 3, 4]
    nd: int,
    grad_rays: wp.array(dtype=Any, ndim=3),  # [B*N, fH*fW, 3] dL/drays
):
    # dL/drays[c, p] = R^T · sum_k depth[c, k] · grad[c, k, p]  (R = mat[c, :, :3]); a gather over k, deterministic.
    c, p = wp.tid()
    a0 = grad.dtype(0.0)
    a1 = grad.dtype(0.0)
    a2 = grad.dtype(0.0)
    for k in range(nd):
        d = depth[c, k]
        a0 += d * grad[c, k, p, 0]
        a1 += d * grad[c, k, p, 1]
        a2 += d * grad[c, k, p, 2]
    for e in range(3):
        grad_rays[c, p, e] = mat[c, 0, e] * a0 + mat[c, 1, e] * a1 + mat[c, 2, e] * a2


@wp.kernel
def frustum_lift_bwd_partials(
    grad: wp.array(dtype=Any, ndim=4),  # [B*N, D, fH*fW, 3] dL/dout
    rays: wp.array(dtype=Any, ndim=3),  # [B*N, fH*fW, 3]
    fw: int,
    partials: wp.array(dtype=Any, ndim=4),  # [B*N, D, fH, 12]
):
    # Per feature row i of bin k: sum_j g (3 values) and sum_j g ⊗ ray (3×3, row-major), g = grad[c, k, i·fW + j].
    # The caller reduces over rows in torch (deterministic: no atomics).
    c, k, i = wp.tid()
    g0s = grad.dtype(0.0)
    g1s = grad.dtype(0.0)
    g2s = grad.dtype(0.0)
    m00 = grad.dtype(0.0)
    m01 = grad.dtype(0.0)
    m02 = grad.dtype(0.0)
    m10 = grad.dtype(0.0)
    m11 = grad.dtype(0.0)
    m12 = grad.dtype(0.0)
    m20 = grad.dtype(0.0)
    m21 = grad.dtype(0.0)
    m22 = grad.dtype(0.0)
    for j in range(fw):
        p = i * fw + j
        g0 = grad[c, k, p, 0]
        g1 = grad[c, k, p, 1]
        g2 = grad[c, k, p, 2]
        r0 = rays[c, p, 0]
        r1 = rays[c, p, 1]
        r2 = rays[c, p, 2]
        g0s += g0
        g1s += g1
        g2s += g2
        m00 += g0 * r0
        m01 += g0 * r1
        m02 += g0 * r2
        m10 += g1 * r0
        m11 += g1 * r1
        m12 += g1 * r2
        m20 += g2 * r0
        m21 += g2 * r1
        m22 += g2 * r2
    partials[c, k, i, 0] = g0s
    partials[c, k, i, 1] = g1s
    partials[c, k, i, 2] = g2s
    partials[c, k, i, 3] = m00
    partials[c, k, i, 4] = m01
    partials[c, k, i, 5] = m02
    partials[c, k, i, 6] = m10
    partials[c, k, i, 7] = m11
    partials[c, k, i, 8] = m12
    partials[c, k, i, 9] = m20
    partials[c, k, i, 10] = m21
    partials[c, k, i, 11] = m22


for _t in (wp.float32, wp.float64):
    wp.overload(
        frustum_lift_fwd,
        {
            "rays": wp.array(dtype=_t, ndim=3),
            "depth": wp.array(dtype=_t, ndim=2),
            "mat": wp.array(dtype=_t, ndim=3),
            "out": wp.array(dtype=_t, ndim=4),
        },
    )
    wp.overload(
        frustum_lift_bwd_rays,
        {
            "grad": wp.array(dtype=_t, ndim=4),
            "depth": wp.array(dtype=_t, ndim=2),
            "mat": wp.array(dtype=_t, ndim=3),
            "grad_rays": wp.array(dtype=_t, ndim=3),
        },
    )
    wp.overload(
        frustum_lift_bwd_partials,
        {
            "grad": wp.array(dtype=_t, ndim=4),
            "rays": wp.array(dtype=_t, ndim=3),
            "partials": wp.array(dtype=_t, ndim=4),
        },
    )
