"""Pure-torch reference of the batched homography warp (bilinear, like ``cv2.warpPerspective``).

Convention:
    * image pixel ``(x, y)`` = (column, row); **integer coordinates are pixel centres** (OpenCV).
    * ``homographies[b]`` maps **source pixels → destination pixels** (``cv2.warpPerspective`` without
      ``WARP_INVERSE_MAP``): destination pixel ``(x, y)`` samples the source at ``H⁻¹ [x, y, 1]`` (homogeneous divide),
      bilinearly from the four surrounding source pixels.
    * ``padding="zeros"``: source taps outside the image are 0; ``"border"``: taps clamp to the nearest edge pixel.
    * ``out_dtype=torch.uint8``: round half up, then clamp to ``[0, 255]``.
    * Arithmetic in float64 when the image or the output is float64, else float32; a destination pixel whose
      homogeneous ``w`` is 0 (or whose sample point is NaN) samples ``(-2, -2)``.
"""
from __future__ import annotations

import torch


def compute_dtype(image_dtype: torch.dtype, out_dtype: torch.dtype) -> torch.dtype:
    """Arithmetic type of the warp: float64 if the image or the output is float64, else float32."""
    return torch.float64 if torch.float64 in (image_dtype, out_dtype) else torch.float32


def sample_points(hinv: torch.Tensor, out_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Source sample point ``(sx, sy)`` of every destination pixel centre: two ``[B, H_out, W_out]`` tensors."""
    ho, wo = out_size
    y, x = torch.meshgrid(
        torch.arange(ho, dtype=hinv.dtype, device=hinv.device),
        torch.arange(wo, dtype=hinv.dtype, device=hinv.device),
        indexing="ij",
    )  # [H_out, W_out]
    pts = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # [H_out, W_out, 3]
    src = torch.einsum("bij,hwj->bhwi", hinv, pts)  # [B, H_out, W_out, 3]
    w = src[..., 2]
    ok = w != 0
    safe_w = torch.where(ok, w, torch.ones_like(w))
    sx = torch.where(ok, src[..., 0] / safe_w, torch.full_like(w, -2.0))
    sy = torch.where(ok, src[..., 1] / safe_w, torch.full_like(w, -2.0))
    bad = torch.isnan(sx) | torch.isnan(sy)
    sx = torch.where(bad, torch.full_like(sx, -2.0), sx)
    sy = torch.where(bad, torch.full_like(sy, -2.0), sy)
    return sx, sy


def warp_perspective_reference(
    images: torch.Tensor,  # [B, C, H, W]
    homographies: torch.Tensor,  # [B, 3, 3] source -> destination
    out_size: tuple[int, int],
    padding: str = "zeros",
    out_dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Warp each image by its homography: ``[B, C, H_out, W_out]`` of ``out_dtype``. Differentiable w.r.t. float images."""
    b, c, h, w = images.shape
    ho, wo = out_size
    ct = compute_dtype(images.dtype, out_dtype)
    # [B, 3, 3] destination -> source; up to scale where the plain inverse would under- or overflow float32 (largest
    # |entry| outside [1e-12, 1e12]: H * 1e50, H * 1e-40): then the inverse of H / max|H|, scaled to largest |entry| 1
    h64 = homographies.to(torch.float64)
    plain = torch.linalg.inv(h64)
    scaled = torch.linalg.inv(h64 / h64.abs().amax(dim=(1, 2), keepdim=True))
    scaled = scaled / scaled.abs().amax(dim=(1, 2), keepdim=True)
    big = plain.abs().amax(dim=(1, 2))
    use_plain = (torch.isfinite(big) & (big >= 1e-12) & (big <= 1e12))[:, None, None]
    hinv = torch.where(use_plain, plain, scaled).to(ct)
    sx, sy = sample_points(hinv, out_size)  # [B, H_out, W_out]
    sx = sx.clamp(-2.0, w + 1.0)
    sy = sy.clamp(-2.0, h + 1.0)
    x0f, y0f = torch.floor(sx), torch.floor(sy)
    ax, ay = sx - x0f, sy - y0f
    x0, y0 = x0f.long(), y0f.long()
    src = images.to(ct).reshape(b, c, h * w)  # [B, C, H*W]
    out = torch.zeros((b, c, ho, wo), dtype=ct, device=images.device)
    for dy, wy in ((0, 1 - ay), (1, ay)):
        for dx, wx in ((0, 1 - ax), (1, ax)):
            xi, yi = x0 + dx, y0 + dy  # [B, H_out, W_out]
            weight = wy * wx
            if padding == "zeros":
                inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                weight = weight * inside.to(ct)
            idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).reshape(b, 1, ho * wo).expand(b, c, ho * wo)
            vals = torch.gather(src, 2, idx).reshape(b, c, ho, wo)  # [B, C, H_out, W_out]
            out = out + weight[:, None] * vals
    if out_dtype == torch.uint8:
        return torch.floor(out + 0.5).clamp(0, 255).to(torch.uint8)
    return out.to(out_dtype)
