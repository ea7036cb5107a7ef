"""Closed-form 3×3 inverse (adjugate / determinant) in torch ops: differentiable, traceable, no LAPACK/cuSOLVER.

For the tiny batched 3×3 matrices of camera geometry (intrinsics, image-augmentation homographies) this is a dozen
elementwise kernels instead of an LU factorisation per call (``torch.linalg.inv`` / ``det``: several launches each and,
for ``inv``, a device sync for its error check on CUDA; on the CPU, MKL's OpenMP threads that keep spinning after it).

Convention: ``m`` is ``[..., 3, 3]`` (row-major, as torch stores it); returns ``(inverse [..., 3, 3], det [...])``.
A singular matrix gives ``det == 0`` and a non-finite inverse: callers check ``det`` first.
"""
from __future__ import annotations

import torch


def inverse_3x3(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # rows r0, r1, r2: the cofactor rows are r1×r2, r2×r0, r0×r1; det = r0·(r1×r2); inverse = cofactorsᵀ / det
    cof = torch.linalg.cross(m.roll(-1, dims=-2), m.roll(-2, dims=-2), dim=-1)  # [..., 3, 3]
    det = (m[..., 0, :] * cof[..., 0, :]).sum(-1)  # [...]
    return cof.transpose(-1, -2) / det[..., None, None], det


def scaled_inverse_3x3(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of ``m [..., 3, 3]`` up to scale, for homographies (``H`` and ``s·H`` act alike): the plain inverse
    (:func:`inverse_3x3`) where its largest ``|entry|`` lies in ``[1e-12, 1e12]``, else the inverse of ``m`` divided
    by its largest ``|entry|``, scaled to largest ``|entry|`` 1 (the sign of ``1 / det`` kept), so that it fits
    float32 for any scale of ``m``. Returns ``(inverse [..., 3, 3], ok [...])``: ``ok`` is False for a zero,
    non-finite or singular matrix (``|det| <= 1e-12 · perm(|m|)``, :func:`abs_permanent_3x3`: the determinant lost to
    the cancellation of its terms; invariant to the scale, and passed by a large translation), whose inverse is not
    meaningful."""
    plain, _ = inverse_3x3(m)
    s = m.abs().amax(dim=(-1, -2), keepdim=True)  # [..., 1, 1]
    a = m / s
    inv, det = inverse_3x3(a)
    bound = 1e-12 * abs_permanent_3x3(a)  # [...]
    finite = torch.isfinite(m).flatten(-2).all(dim=-1)  # [...]
    ok = finite & (s[..., 0, 0] > 0) & torch.isfinite(det) & (det.abs() > bound)
    big = plain.abs().amax(dim=(-1, -2))  # [...]
    use_plain = torch.isfinite(big) & (big >= 1e-12) & (big <= 1e12)
    scaled = inv / inv.abs().amax(dim=(-1, -2), keepdim=True)
    return torch.where(use_plain[..., None, None], plain, scaled), ok


def abs_permanent_3x3(m: torch.Tensor) -> torch.Tensor:
    """``perm(|m|)`` of ``m [..., 3, 3]``: the sum of the magnitudes of the six terms of ``det(m)`` ``[...]``, which
    bounds the determinant (and its rounding error) and equals ``|det|`` when no terms cancel (a translation)."""
    p = m.abs()
    p0, p1, p2 = p[..., 0, :], p[..., 1, :], p[..., 2, :]
    return (p0[..., 0] * (p1[..., 1] * p2[..., 2] + p1[..., 2] * p2[..., 1])
            + p0[..., 1] * (p1[..., 0] * p2[..., 2] + p1[..., 2] * p2[..., 0])
            + p0[..., 2] * (p1[..., 0] * p2[..., 1] + p1[..., 1] * p2[..., 0]))
