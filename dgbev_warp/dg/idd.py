"""Intrinsics-decoupled depth (IDD, DG-BEV Sec. 3.3.1): depth bins in scale-invariant units, one metric scale per camera.

The paper (eqs. 2-3): scale-invariant depth ``d = (s / c) · d_m`` with ``s = sqrt(1/fx² + 1/fy²)`` the pixel size of
the camera and ``c`` the pixel size at a reference focal length. Hence the metric depth of scale-invariant bin value
``d`` is ``d_m = d · depth_scale`` with ``depth_scale = c / s``.

Convention:
    * ``c = sqrt(2) / f_ref`` — the pixel size of a square-pixel camera of focal length ``f_ref`` — so that for
      ``fx = fy = f`` the scale is ``depth_scale = f / f_ref``: a camera with twice the reference focal length sees an
      object at 2·d metres as large as the reference camera sees it at d.
    * Focal lengths are measured in pixels of the paper's 704-wide input (:data:`REFERENCE_WIDTH`): a network input
      ``W_in`` pixels wide has its focal lengths multiplied by ``704 / W_in`` (:func:`reference_focal`), so ``f_ref``,
      the bins and DIFL's thresholds mean the same at any input scale.
    * ``f_ref`` defaults to :data:`DEFAULT_F_REF` = 400 px (704-wide pixels), reasoned in ``docs/method.md``: with it
      every preset's bins ([1, 60] Waymo, [1, 90] Lyft, [2, 90] nuScenes) reach beyond the 50 m evaluation range for
      every camera of the three rigs, the widest (nuScenes CAM_BACK, 356 px at 704 wide) included.
    * ``s`` is computed from the effective projection of the network input, ``P = img_aug @ K`` (``img_aug``: original
      → network-input pixels). Any invertible ``P`` equals ``U · Q`` (RQ decomposition: ``U`` upper triangular
      intrinsics, ``Q`` a rotation), i.e. the network input is *exactly* the image of a pinhole camera with intrinsics
      ``U`` at the same centre. ``s`` is the pixel size of ``U``: with ``ω = P Pᵀ / (P Pᵀ)[2, 2] = U Uᵀ / U₂₂²``,
      ``c = ω[:2, 2]`` and ``W = ω[:2, :2] − c cᵀ = L Lᵀ`` (``L`` = the 2×2 linear part of the normalised ``U``),
      ``s² = tr(W) / det(W) = ‖L⁻¹‖²_F``. For an axis-aligned resize ``(r_x, r_y)`` this is exactly
      ``1/(r_x f_x)² + 1/(r_y f_y)²`` (paper eq. 1 and 3); it is invariant to crops, flips, in-plane image rotation
      and to the rotation homography of DPA (which changes ``Q`` but not ``U``), so the same number comes out whether
      a DPA-augmented camera is described as (perturbed sensor2ego, affine img_aug) or (original sensor2ego,
      projective img_aug).
    * Bins: ``DepthBins(lo, hi, step)``: bin ``k`` has value ``lo + k·step``, ``k = 0 … D−1``, ``D = round((hi −
      lo)/step)`` (``arange(lo, hi, step)``, ``hi`` exclusive, as BEVDet/BEVDepth and ``model.view_transform``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from dgbev_warp.constants import DEFAULT_F_REF, REFERENCE_WIDTH
from dgbev_warp.ops.validate import FLOATS, check_tensor, raise_first

__all__ = [
    "DEFAULT_F_REF",
    "REFERENCE_WIDTH",
    "reference_focal",
    "DepthBins",
    "effective_pixel_size",
    "equivalent_focal",
    "depth_scale_from_intrinsics",
]



@dataclass(frozen=True)
class DepthBins:
    """Uniform depth bins ``lo + k·step`` for ``k < D``, ``D = round((hi − lo)/step)`` (``hi`` exclusive)."""

    lo: float
    hi: float
    step: float = 0.5

    def __post_init__(self):
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and math.isfinite(self.step)):
            raise ValueError(f"DepthBins(lo, hi, step) must be finite, got {(self.lo, self.hi, self.step)}")
        if not (self.step > 0 and self.hi > self.lo and self.lo > 0):
            raise ValueError(f"DepthBins needs 0 < lo < hi and step > 0, got lo={self.lo}, hi={self.hi}, step={self.step}")
        if self.num_bins < 1:
            raise ValueError(f"DepthBins(lo={self.lo}, hi={self.hi}, step={self.step}) has no bin")

    @property
    def num_bins(self) -> int:
        return int(round((self.hi - self.lo) / self.step))

    def values(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """``[D]`` bin values ``lo + k·step``."""
        k = torch.arange(self.num_bins, dtype=torch.float64, device=device)
        return (self.lo + k * self.step).to(dtype)


def _effective_projection(intrinsics: torch.Tensor, img_aug: torch.Tensor | None) -> torch.Tensor:
    if not isinstance(intrinsics, torch.Tensor) or intrinsics.dim() < 2:
        raise TypeError(f"intrinsics must be a torch.Tensor of shape [..., 3, 3], got {type(intrinsics).__name__}")
    check_tensor("intrinsics", intrinsics, (None,) * (intrinsics.dim() - 2) + (3, 3), dtypes=FLOATS, contiguous=False)
    if img_aug is None:
        return intrinsics
    check_tensor("img_aug", img_aug, tuple(intrinsics.shape), dtypes=(intrinsics.dtype,), device=intrinsics.device,
                 contiguous=False)
    return img_aug @ intrinsics


def effective_pixel_size(intrinsics: torch.Tensor, img_aug: torch.Tensor | None = None) -> torch.Tensor:
    """Pixel size ``s`` (paper eq. 3) of the network input: ``[...]`` from intrinsics and img_aug ``[..., 3, 3]``.

    Convention: see the module docstring (``s = ‖L⁻¹‖_F`` of the RQ intrinsics of ``img_aug @ K``; exactly
    ``sqrt(1/fx² + 1/fy²)`` of ``img_aug @ K`` when that is upper triangular). Computed in float64, returned in the
    input dtype. Raises ``ValueError`` if the projection is singular or not finite.
    """
    p = _effective_projection(intrinsics, img_aug).double()  # [..., 3, 3]
    omega = p @ p.transpose(-1, -2)  # [..., 3, 3]  dual image of the absolute conic, up to scale
    w33 = omega[..., 2, 2]
    omega = omega / w33[..., None, None]
    c = omega[..., :2, 2]  # [..., 2] principal point
    w = omega[..., :2, :2] - c[..., :, None] * c[..., None, :]  # [..., 2, 2] = L Lᵀ
    det = w[..., 0, 0] * w[..., 1, 1] - w[..., 0, 1] * w[..., 1, 0]
    tr = w[..., 0, 0] + w[..., 1, 1]
    raise_first({  # in this order, read back in one go
        "intrinsics / img_aug must be finite, got NaN or inf entries": ~torch.isfinite(p).all(),
        "img_aug @ intrinsics must be an invertible projection (its last row is zero)": (w33 <= 0).any(),
        "img_aug @ intrinsics must be an invertible projection, got a singular one": (det <= 1e-12 * tr * tr).any(),
    })
    return torch.sqrt(tr / det).to(intrinsics.dtype)


def equivalent_focal(intrinsics: torch.Tensor, img_aug: torch.Tensor | None = None) -> torch.Tensor:
    """Focal length (network-input pixels) of the square-pixel camera with the same pixel size: ``sqrt(2) / s``.

    Equals ``f`` when ``fx = fy = f`` after augmentation. ``[...]`` from ``[..., 3, 3]``. DIFL's pseudo-domain
    labels are computed from this value.
    """
    return math.sqrt(2.0) / effective_pixel_size(intrinsics, img_aug)


def _check_input_width(input_width) -> float:
    if isinstance(input_width, bool) or not isinstance(input_width, (int, float)) or not math.isfinite(input_width) \
            or input_width <= 0:
        raise ValueError(f"input_width must be a positive number of pixels, got {input_width!r}")
    return float(input_width)


def reference_focal(intrinsics: torch.Tensor, img_aug: torch.Tensor | None = None,
                    input_width: float = REFERENCE_WIDTH) -> torch.Tensor:
    """:func:`equivalent_focal` in pixels of the paper's 704-wide input: ``f · 704 / input_width`` ``[...]``.

    ``input_width`` is the width of the network input that ``img_aug`` maps to. DIFL's thresholds and IDD's ``f_ref``
    are compared with this value, so a preset at half the paper's input size labels and scales like the paper's.
    """
    return equivalent_focal(intrinsics, img_aug) * (REFERENCE_WIDTH / _check_input_width(input_width))


def depth_scale_from_intrinsics(intrinsics: torch.Tensor, img_aug: torch.Tensor | None = None,
                                f_ref: float = DEFAULT_F_REF, input_width: float = REFERENCE_WIDTH) -> torch.Tensor:
    """Metric depth per scale-invariant unit, ``depth_scale = c / s`` with ``c = sqrt(2)/f_ref``: ``[B, N]``.

    Args:
        intrinsics: ``[B, N, 3, 3]`` original-image intrinsics (or already-effective ones with ``img_aug=None``).
        img_aug: ``[B, N, 3, 3]`` original → network-input pixels, or ``None``.
        f_ref: reference focal length in pixels of a :data:`REFERENCE_WIDTH` (704) wide input (> 0).
        input_width: width of the network input in pixels; ``f_ref`` is ``f_ref · input_width / 704`` of its pixels.

    Convention: metric depth = bin value × depth_scale (what the frustum op lifts); the inverse (metric → bin) is
    :func:`dgbev_warp.model.depth_target.lidar_depth_targets`. ``depth_scale = reference_focal / f_ref`` for square
    pixels.
    """
    if isinstance(f_ref, bool) or not isinstance(f_ref, (int, float)) or not math.isfinite(f_ref) or f_ref <= 0:
        raise ValueError(f"f_ref must be a positive finite number of pixels, got {f_ref!r}")
    f_in = float(f_ref) * _check_input_width(input_width) / REFERENCE_WIDTH  # f_ref in network-input pixels
    s = effective_pixel_size(intrinsics, img_aug)
    return (math.sqrt(2.0) / f_in) / s
