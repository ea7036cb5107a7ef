"""Frustum geometry: the augmented-ego 3-D point of every (camera, depth bin, feature cell) — the LSS "geometry".

Three layers:

* ``dgbev_warp.kernels.frustum`` — Warp kernels (forward, and two deterministic backward kernels);
* ``torch.ops.dgbev_warp.frustum_lift`` / ``frustum_lift_backward`` — custom ops with fake (meta) kernels; the
  backward is its own custom op so that AOT autograd / ``torch.compile`` can trace through it;
* :func:`frustum_points` — the public function: validates, inverts the small matrices in torch, builds the per-cell
  unit-depth rays and the camera → augmented-ego matrix, then calls the custom op.

Gradients flow to **every** tensor input: the custom op is differentiable w.r.t. the rays, the per-bin depths and the
3×4 matrix, and the torch code around it (matrix inverses, products) carries them on to ``intrinsics``, ``img_aug``,
``sensor2ego``, ``bev_aug``, ``depth_bins`` and ``depth_scale``.
"""
from __future__ import annotations

import torch

from dgbev_warp.graph_modes import jit_trace_paused, traced
from dgbev_warp.kernels import frustum as _k
from dgbev_warp.ops.forward_ad import refuse_tangents, tangents_of
from dgbev_warp.ops.mat3 import inverse_3x3
from dgbev_warp.ops.validate import FLOATS, check_choice, check_positive_int, check_size2, check_tensor, traced_sizes
from dgbev_warp.reference.frustum import cell_centres, frustum_points_reference
from dgbev_warp.warp_runtime import init, launch

__all__ = ["frustum_points", "frustum_lift"]


# ----------------------------------------------------------------------------------------------------------------------
# custom ops
# ----------------------------------------------------------------------------------------------------------------------
@torch.library.custom_op("dgbev_warp::frustum_lift", mutates_args=())
def frustum_lift(rays: torch.Tensor, depth: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
    """``out[b,n,k,i,j] = mat[b,n,:,:3] @ (depth[b,n,k] * rays[b,n,i,j]) + mat[b,n,:,3]``.

    Convention: see ``dgbev_warp.kernels.frustum``. rays ``[B, N, fH, fW, 3]``, depth ``[B, N, D]``, mat ``[B, N, 3, 4]``
    (one float dtype, one device) → ``[B, N, D, fH, fW, 3]``. Types, shapes and devices are checked (host metadata
    only, :func:`_check_lift`), values are not: :func:`frustum_points` is the checked public function.
    """
    _check_lift(rays=rays, depth=depth, mat=mat)
    init()  # to_warp needs an initialised Warp runtime
    rays, depth, mat = rays.contiguous(), depth.contiguous(), mat.contiguous()
    b, n, fh, fw, _ = rays.shape
    d = depth.shape[2]
    out = torch.empty((b, n, d, fh, fw, 3), dtype=rays.dtype, device=rays.device)  # [B, N, D, fH, fW, 3]
    if out.numel():
        bn, cells = b * n, fh * fw
        launch(
            _k.frustum_lift_fwd,
            dim=(bn, d, cells),
            inputs=[
                rays.view(bn, cells, 3),
                depth.view(bn, d),
                mat.view(bn, 3, 4),
                out.view(bn, d, cells, 3),
            ],
            device=rays.device,
        )
    return out


def _check_lift(rays, depth, mat, grad=None) -> None:
    """The kernels index ``depth``, ``mat`` and ``grad`` with the sizes of ``rays``: the shapes must agree, and the
    kernels are compiled for one float dtype (``TypeError`` / ``ValueError`` naming the argument)."""
    dims: dict[str, int] = {}
    check_tensor("rays", rays, ("B", "N", "fH", "fW", 3), dtypes=FLOATS, contiguous=False, dims=dims)
    kw = dict(device=rays.device, contiguous=False, dims=dims)
    for name, t in (("depth", depth), ("mat", mat), ("grad", grad)):
        if isinstance(t, torch.Tensor) and t.dtype != rays.dtype:
            raise TypeError(f"frustum_lift: {name} has dtype {str(t.dtype).replace('torch.', '')} but rays has "
                            f"{str(rays.dtype).replace('torch.', '')}: rays, depth and mat must share one float dtype")
    check_tensor("depth", depth, ("B", "N", "D"), **kw)
    check_tensor("mat", mat, ("B", "N", 3, 4), **kw)
    if grad is not None:
        check_tensor("grad", grad, ("B", "N", "D", "fH", "fW", 3), **kw)


@frustum_lift.register_fake
def _frustum_lift_fake(rays, depth, mat):
    b, n, fh, fw, _ = rays.shape
    return rays.new_empty((b, n, depth.shape[2], fh, fw, 3))


@torch.library.custom_op("dgbev_warp::frustum_lift_backward", mutates_args=())
def frustum_lift_backward(
    grad: torch.Tensor, rays: torch.Tensor, depth: torch.Tensor, mat: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of :func:`frustum_lift` w.r.t. ``(rays, depth, mat)`` from ``grad`` ``[B, N, D, fH, fW, 3]``.

    Deterministic: the ray gradient is a gather over bins; depth/matrix gradients come from per-row partial sums
    (Warp) reduced in torch. No atomics.
    """
    _check_lift(rays=rays, depth=depth, mat=mat, grad=grad)
    init()  # to_warp needs an initialised Warp runtime
    grad, rays, depth, mat = grad.contiguous(), rays.contiguous(), depth.contiguous(), mat.contiguous()
    b, n, fh, fw, _ = rays.shape
    d = depth.shape[2]
    grad_rays = torch.zeros_like(rays)  # [B, N, fH, fW, 3]
    partials = torch.zeros((b, n, d, fh, 12), dtype=rays.dtype, device=rays.device)  # [B, N, D, fH, 12]
    if grad.numel():
        dev, bn, cells = rays.device, b * n, fh * fw
        grad_w = grad.view(bn, d, cells, 3)
        launch(
            _k.frustum_lift_bwd_rays,
            dim=(bn, cells),
            inputs=[grad_w, depth.view(bn, d), mat.view(bn, 3, 4), d, grad_rays.view(bn, cells, 3)],
            device=dev,
        )
        launch(
            _k.frustum_lift_bwd_partials,
            dim=(bn, d, fh),
            inputs=[grad_w, rays.view(bn, cells, 3), fw, partials.view(bn, d, fh, 12)],
            device=dev,
        )
    sums = partials.sum(dim=3)  # [B, N, D, 12]
    s_g = sums[..., :3]  # [B, N, D, 3]      sum over cells of g
    s_gr = sums[..., 3:].reshape(b, n, d, 3, 3)  # [B, N, D, 3, 3]  sum over cells of g ⊗ ray
    grad_depth = (s_gr * mat[:, :, None, :, :3]).sum(dim=(-1, -2))  # [B, N, D]
    grad_lin = torch.einsum("bnk,bnkce->bnce", depth, s_gr)  # [B, N, 3, 3]
    grad_mat = torch.cat([grad_lin, s_g.sum(dim=2)[..., None]], dim=-1)  # [B, N, 3, 4]
    return grad_rays, grad_depth, grad_mat


@frustum_lift_backward.register_fake
def _frustum_lift_backward_fake(grad, rays, depth, mat):
    return torch.empty_like(rays), torch.empty_like(depth), torch.empty_like(mat)


def _setup_context(ctx, inputs, output):
    rays, depth, mat = inputs
    ctx.save_for_backward(rays, depth, mat)


def _backward(ctx, grad):
    rays, depth, mat = ctx.saved_tensors
    return frustum_lift_backward(grad, rays, depth, mat)


frustum_lift.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------------------------------------------------
# public function
# ----------------------------------------------------------------------------------------------------------------------
def _check_inputs(intrinsics, sensor2ego, img_aug, bev_aug, feat_size, stride, depth_bins, depth_scale, backend):
    dims: dict[str, int] = {}
    check_tensor("intrinsics", intrinsics, ("B", "N", 3, 3), dtypes=FLOATS, dims=dims)
    for name, t in (("sensor2ego", sensor2ego), ("img_aug", img_aug), ("bev_aug", bev_aug),
                    ("depth_bins", depth_bins), ("depth_scale", depth_scale)):
        if isinstance(t, torch.Tensor) and t.dtype in FLOATS and t.dtype != intrinsics.dtype:
            raise TypeError(f"{name} has dtype {str(t.dtype).replace('torch.', '')} but intrinsics has "
                            f"{str(intrinsics.dtype).replace('torch.', '')}: the float inputs must share one dtype")
    kw = dict(dtypes=(intrinsics.dtype,), device=intrinsics.device, dims=dims)
    check_tensor("sensor2ego", sensor2ego, ("B", "N", 4, 4), **kw)
    check_tensor("img_aug", img_aug, ("B", "N", 3, 3), **kw)
    check_tensor("bev_aug", bev_aug, ("B", 4, 4), **kw)
    fh, fw = check_size2("feat_size", feat_size)
    stride = check_positive_int("stride", stride)
    check_tensor("depth_bins", depth_bins, ("D",), **kw)
    if depth_bins.shape[0] == 0:
        raise ValueError("depth_bins must hold at least one depth, got an empty tensor")
    if depth_scale is not None:
        check_tensor("depth_scale", depth_scale, ("B", "N"), **kw)
    check_choice("backend", backend, ("warp", "torch"))
    return (fh, fw), stride


def frustum_points(
    intrinsics: torch.Tensor,  # [B, N, 3, 3]
    sensor2ego: torch.Tensor,  # [B, N, 4, 4]
    img_aug: torch.Tensor,  # [B, N, 3, 3]
    bev_aug: torch.Tensor,  # [B, 4, 4]
    feat_size: tuple[int, int],
    stride: int,
    depth_bins: torch.Tensor,  # [D]
    depth_scale: torch.Tensor | None = None,  # [B, N]
    backend: str = "warp",
    check_values: bool = True,
) -> torch.Tensor:
    """Augmented-ego 3-D point of every camera, depth bin and feature cell: ``[B, N, D, fH, fW, 3]``.

    Convention:
        * Feature cell ``(i, j)`` is centred on network-input pixel ``(u, v) = ((j+0.5)·stride−0.5, (i+0.5)·stride−0.5)``
          (integer pixel coordinates are pixel centres, OpenCV).
        * ``img_aug`` maps original-image pixels → network-input pixels (any invertible homography):
          ``p = img_aug⁻¹ [u, v, 1]``, ``p /= p_z``; the camera point (OpenCV frame: x right, y down, z forward) is
          ``d · K⁻¹ p`` with ``d = depth_bins[k] · depth_scale[b, n]`` (``depth_scale=None`` means 1), so its camera z
          is ``d`` — depth bins are camera-z depth, not ray length.
        * ``sensor2ego`` maps camera → ego (x forward, y left, z up), ``bev_aug`` maps ego → augmented ego; both are
          applied as affine maps (their last row is not read; it should be ``[0, 0, 0, 1]``).

    All tensors share one float dtype (float32 or float64) and one device; they must be contiguous. Gradients reach
    every tensor input. ``backend="torch"`` runs the pure-torch reference instead of the Warp kernel.
    Raises ``TypeError``/``ValueError`` naming the bad argument (wrong type, dtype, shape, device, layout, a non-positive
    size or stride, an unknown backend, a NaN or inf in a tensor input, a singular ``intrinsics``/``img_aug``, an
    ``img_aug`` whose inverse sends a feature-cell centre to infinity, finite inputs whose geometry overflows the
    dtype). The value checks cost one host read (on CUDA one sync; ``backend="torch"``: two, one before the reference
    and one for its result); they are skipped while ``torch.compile`` or ``torch.jit.trace`` records the call, and
    with ``check_values=False``, for a caller that has checked the same values on the host (the detector, given a
    :func:`~dgbev_warp.pipeline.camera_digest.camera_digest` of its batch): then non-finite or singular inputs give
    non-finite points instead of an error. The shape, dtype and device checks always run.
    """
    if torch.jit.is_tracing():  # every check on the trace-time inputs, unrecorded; the graph records the lift
        with jit_trace_paused(), torch.no_grad():
            feat_size, stride = traced_sizes(feat_size), traced_sizes(stride)  # (sizes read off traced shapes)
            frustum_points(intrinsics, sensor2ego, img_aug, bev_aug, feat_size, stride, depth_bins, depth_scale,
                           backend, check_values)
    else:
        feat_size, stride = _check_inputs(
            intrinsics, sensor2ego, img_aug, bev_aug, feat_size, stride, depth_bins, depth_scale, backend
        )
    k_inv, k_det = inverse_3x3(intrinsics)  # [B, N, 3, 3], [B, N]: closed form, differentiable
    a_inv, a_det = inverse_3x3(img_aug)
    if not isinstance(check_values, bool):
        raise TypeError(f"check_values must be a bool, got {type(check_values).__name__}")
    checking = check_values and not traced() and intrinsics.numel() > 0
    named = [(name, t) for name, t in (("intrinsics", intrinsics), ("sensor2ego", sensor2ego), ("img_aug", img_aug),
                                       ("bev_aug", bev_aug), ("depth_bins", depth_bins), ("depth_scale", depth_scale))
             if t is not None]
    if backend == "torch":  # the reference inverts with torch.linalg.inv: its inputs are checked first
        if checking:
            with torch.no_grad():  # the lift's arguments serve the check only
                lift = _lift_args(k_inv, a_inv, sensor2ego, bev_aug, feat_size, stride, depth_bins, depth_scale)
            _check_finite(named, k_inv, k_det, a_inv, a_det, lift, None)
        out = frustum_points_reference(
            intrinsics, sensor2ego, img_aug, bev_aug, feat_size, stride, depth_bins, depth_scale
        )
    else:
        refuse_tangents("frustum_points", tangents_of(**dict(named)))
        lift = _lift_args(k_inv, a_inv, sensor2ego, bev_aug, feat_size, stride, depth_bins, depth_scale)
        out = frustum_lift(*lift[1:])
    if checking:
        _check_finite(named, k_inv, k_det, a_inv, a_det, lift, out)
    return out


def _lift_args(k_inv, a_inv, sensor2ego, bev_aug, feat_size, stride, depth_bins, depth_scale):
    """``(p, rays, depth, mat)``: the original-image pixels of the cell centres ``[B, N, fH, fW, 3]`` (``p_z = 1``),
    the camera rays ``[B, N, fH, fW, 3]`` (z = 1), the per-bin depths ``[B, N, D]`` and the camera → augmented-ego
    affine matrix ``[B, N, 3, 4]``; the last three contiguous, :func:`frustum_lift`'s arguments."""
    b, n = k_inv.shape[:2]
    pix = cell_centres(feat_size, stride, k_inv.dtype, k_inv.device)  # [fH, fW, 3]
    p = torch.einsum("bnxy,hwy->bnhwx", a_inv, pix)  # [B, N, fH, fW, 3] original-image pixels
    p = p / p[..., 2:3]
    rays = torch.einsum("bnxy,bnhwy->bnhwx", k_inv, p).contiguous()  # [B, N, fH, fW, 3] camera rays, z = 1
    depth = depth_bins.view(1, 1, -1).expand(b, n, -1)  # [B, N, D]
    if depth_scale is not None:
        depth = depth * depth_scale[..., None]
    depth = depth.contiguous()
    bev_r, bev_t = bev_aug[:, None, :3, :3], bev_aug[:, None, :3, 3:]  # [B, 1, 3, 3], [B, 1, 3, 1]
    rot = torch.matmul(bev_r, sensor2ego[:, :, :3, :3])  # [B, N, 3, 3]
    trans = torch.matmul(bev_r, sensor2ego[:, :, :3, 3:]) + bev_t  # [B, N, 3, 1]
    mat = torch.cat([rot, trans], dim=-1).contiguous()  # [B, N, 3, 4] camera → augmented ego (affine)
    return p, rays, depth, mat


def _check_finite(named, k_inv, k_det, a_inv, a_det, lift, out) -> None:
    """One host read (on CUDA one sync): every input entry, 1 / det and the inverse of intrinsics and img_aug finite
    (1 / det is inf or NaN for a singular or non-finite matrix; entries so large that det or the adjugate overflow,
    f = 1e20 in float32, give a finite 1 / det of 0 but an inverse of inf / NaN), and the geometry ``out`` finite (or,
    with ``out=None``, the arguments of :func:`frustum_lift` in ``lift``). Only when that fails, a look at each
    argument and each step to name the bad one (``ValueError``)."""
    p, rays, depth, mat = lift
    with torch.no_grad():
        inv_det = torch.reciprocal(torch.stack((k_det, a_det)))  # [2, B, N]
        inv = torch.stack((k_inv, a_inv))  # [2, B, N, 3, 3]
        results = (rays, depth, mat) if out is None else (out,)
        flags = [torch.isfinite(torch.cat([t.reshape(-1) for _, t in named] + [inv_det.reshape(-1), inv.reshape(-1)]))
                 .all()] + [torch.isfinite(t).all() for t in results]
        if bool(torch.stack(flags).all()):
            return
        for name, t in named:
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be finite, got a tensor with NaN or inf entries")
        dtype = str(k_inv.dtype).removeprefix("torch.")
        bad = ~(torch.isfinite(inv_det) & torch.isfinite(inv).flatten(3).all(dim=3))  # [2, B, N]
        if bool(bad.any()):
            which = 0 if bool(bad[0].any()) else 1
            name = ("intrinsics", "img_aug")[which]
            b_i, n_i = (int(i) for i in torch.nonzero(bad[which])[0])
            det = float((k_det, a_det)[which][b_i, n_i])
            raise ValueError(f"{name} must be invertible with a finite inverse in {dtype}, got a singular or badly "
                             f"scaled 3×3 matrix at [{b_i}, {n_i}] (determinant {det:.3g})")

        def first_bad(t, dims):  # index of the first camera (and cell) with a non-finite entry
            return tuple(int(i) for i in torch.nonzero(~torch.isfinite(t).flatten(dims).all(dim=-1))[0])

        if not bool(torch.isfinite(p).all()):
            b_i, n_i, i, j = first_bad(p, 4)
            raise ValueError(f"img_aug must map every feature-cell centre to a finite original-image pixel, got camera "
                             f"[{b_i}, {n_i}] cell [{i}, {j}] sent to infinity (img_aug⁻¹ [u, v, 1] has homogeneous w "
                             f"0, or the divide by it overflows {dtype})")
        if not bool(torch.isfinite(rays).all()):
            b_i, n_i, i, j = first_bad(rays, 4)
            raise ValueError(f"intrinsics and img_aug must give finite camera rays K⁻¹ p in {dtype}, got camera "
                             f"[{b_i}, {n_i}] cell [{i}, {j}] overflowing (finite inverses, non-finite ray)")
        if not bool(torch.isfinite(depth).all()):
            b_i, n_i = first_bad(depth, 2)
            raise ValueError(f"depth_bins · depth_scale must be finite in {dtype}, got camera [{b_i}, {n_i}] "
                             "overflowing (finite inputs, non-finite depths)")
        if not bool(torch.isfinite(mat).all()):
            b_i, n_i = first_bad(mat, 2)
            raise ValueError(f"sensor2ego and bev_aug must compose to a finite camera → augmented-ego matrix in "
                             f"{dtype}, got camera [{b_i}, {n_i}] overflowing (finite inputs, non-finite product)")
        b_i, n_i = first_bad(out, 2)
        raise ValueError(f"the geometry must be finite in {dtype}, got camera [{b_i}, {n_i}] overflowing although "
                         "every input is finite: depth_bins · depth_scale times the rays, rotated and translated by "
                         "sensor2ego and bev_aug, exceeds the dtype's range")
