"""LiDAR → per-feature-cell depth-bin targets for the depth loss (BEVDepth-style), the exact inverse of the lift.

Convention:
    * A point ``p`` (ego frame) is seen by camera ``(K, sensor2ego, img_aug)`` at camera coordinates
      ``x = R_c2eᵀ (p − t_c2e)`` and network-input pixel ``img_aug @ K @ x`` (dehomogenised; ``img_aug`` may be
      projective). It is kept iff ``x_z > 0``, the projective ``w > 0`` and the pixel lies in the input image
      ``[−0.5, W_in − 0.5) × [−0.5, H_in − 0.5)`` (pixel centres at integers), ``(H_in, W_in) = input_size``
      (default ``(fH·stride, fW·stride)``).
    * Feature cell: ``j = floor((u + 0.5) / stride)``, ``i = floor((v + 0.5) / stride)`` — cell ``(i, j)`` covers the
      ``stride × stride`` block of input pixels centred on ``((j + 0.5)·stride − 0.5, (i + 0.5)·stride − 0.5)``.
    * Per cell the *minimum* camera-z depth of its points is kept (BEVDepth: the nearest surface is the visible one).
    * Metric → bin units: ``d = z / depth_scale[b, n]`` (IDD; ``None`` = metric bins). Bin index = the **nearest**
      bin value (ties go to the farther bin): with values ``v_0 < … < v_{D−1}`` the index is ``k`` iff
      ``d ∈ [m_{k−1}, m_k)``, ``m_k = (v_k + v_{k+1})/2``, ``m_{−1} = v_0 − (v_1 − v_0)/2``,
      ``m_{D−1} = v_{D−1} + (v_{D−1} − v_{D−2})/2``; outside ``[m_{−1}, m_{D−1})`` → ``−1``. Nearest (not BEVDepth's
      floor) because the lift puts bin ``k`` *at* ``v_k · depth_scale``: nearest makes the lifted depth of a target
      within half a bin of the LiDAR depth, floor would bias it by up to a whole bin.
    * Cells without a point: ``−1``.
"""
from __future__ import annotations

import torch

from dgbev_warp.ops.validate import FLOATS, check_bool, check_positive_int, check_size2, check_tensor, raise_first

__all__ = ["lidar_depth_targets", "nearest_bin"]


def nearest_bin(depth: torch.Tensor, depth_bins: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Nearest bin index of each depth (bin units), ``−1`` outside the bin range; NaN/inf → ``−1``.

    ``depth_bins`` ``[D]``, ``D ≥ 2``, strictly increasing. Same shape, int64.

    Convention:
        * ``check=True`` reads back whether ``depth_bins`` is strictly increasing (one host sync on CUDA).
        * ``check=False`` skips that read (the shape check stays): for callers that validated the bins on the host.
          Bins that are not strictly increasing then give wrong indices rather than an error.
    """
    check = check_bool("check", check)
    v = depth_bins.to(depth.dtype)
    if v.dim() != 1 or v.numel() < 2 or (check and bool((v[1:] <= v[:-1]).any())):
        raise ValueError(f"depth_bins must be 1-D, strictly increasing, with at least 2 bins, got {list(v.shape)}")
    mids = 0.5 * (v[1:] + v[:-1])
    edges = torch.cat([v[:1] - 0.5 * (v[1] - v[0]), mids, v[-1:] + 0.5 * (v[-1] - v[-2])])  # [D+1]
    idx = torch.bucketize(depth.contiguous(), edges, right=True) - 1  # edges[k] <= d < edges[k+1] -> k
    bad = (idx < 0) | (idx >= v.numel()) | ~torch.isfinite(depth)
    return torch.where(bad, torch.full_like(idx, -1), idx)


def lidar_depth_targets(
    points: torch.Tensor,  # [B, P, 3] ego frame (padded)
    valid: torch.Tensor | None,  # [B, P] bool, None = all valid
    intrinsics: torch.Tensor,  # [B, N, 3, 3]
    sensor2ego: torch.Tensor,  # [B, N, 4, 4]
    img_aug: torch.Tensor,  # [B, N, 3, 3]
    feat_size: tuple[int, int],
    stride: int,
    depth_bins: torch.Tensor,  # [D] strictly increasing
    depth_scale: torch.Tensor | None = None,  # [B, N]
    input_size: tuple[int, int] | None = None,
    *,
    check: bool = True,
) -> torch.Tensor:
    """Depth-bin index per feature cell: ``[B, N, fH, fW]`` int64, ``−1`` = no LiDAR point (or out of range).

    Pure torch, vectorised (one ``scatter_reduce(amin)`` over fixed-size buffers, no boolean-mask gather),
    device-agnostic; see the module docstring.

    Convention:
        * Shapes, dtypes, devices and sizes are always checked on the host.
        * ``check=True`` also checks the values (``intrinsics``, ``sensor2ego``, ``img_aug`` finite, ``depth_scale``
          positive and finite, ``depth_bins`` strictly increasing), read back in one go (one host sync on CUDA).
        * ``check=False`` skips the value checks, so the call reads nothing back from the device: for callers that
          validated the values on the host (the training pipeline). Bad values then give wrong targets rather than
          an error.
    """
    dims: dict[str, int] = {}
    check_tensor("points", points, ("B", "P", 3), dtypes=FLOATS, contiguous=False, dims=dims)
    dev = points.device
    if valid is not None:
        check_tensor("valid", valid, ("B", "P"), dtypes=(torch.bool,), device=dev, contiguous=False, dims=dims)
    check_tensor("intrinsics", intrinsics, ("B", "N", 3, 3), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
    check_tensor("sensor2ego", sensor2ego, ("B", "N", 4, 4), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
    check_tensor("img_aug", img_aug, ("B", "N", 3, 3), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
    fh, fw = check_size2("feat_size", tuple(feat_size) if isinstance(feat_size, list) else feat_size)
    stride = check_positive_int("stride", stride)
    h_in, w_in = (fh * stride, fw * stride) if input_size is None else check_size2("input_size", input_size)
    if h_in > fh * stride or w_in > fw * stride:
        raise ValueError(f"input_size {(h_in, w_in)} is larger than feat_size × stride {(fh * stride, fw * stride)}")
    check_tensor("depth_bins", depth_bins, (None,), dtypes=FLOATS, device=dev, contiguous=False)
    if depth_bins.numel() < 2:
        raise ValueError("depth_bins must be strictly increasing with at least 2 bins")
    if depth_scale is not None:
        check_tensor("depth_scale", depth_scale, ("B", "N"), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
    if check_bool("check", check):  # the value checks, read back in one go
        bad = {"depth_bins must be strictly increasing with at least 2 bins": (depth_bins[1:] <= depth_bins[:-1]).any()}
        if depth_scale is not None:
            bad["depth_scale must be positive and finite"] = ~((depth_scale > 0) & torch.isfinite(depth_scale)).all()
        for name, t in (("intrinsics", intrinsics), ("sensor2ego", sensor2ego), ("img_aug", img_aug)):
            bad[f"{name} must be finite"] = ~torch.isfinite(t).all()
        raise_first(bad)
    b, n = intrinsics.shape[:2]

    f64 = torch.float64  # projection in float64: pixel/cell assignment must not flip on rounding
    r = sensor2ego[..., :3, :3].to(f64)  # [B, N, 3, 3] camera → ego
    t = sensor2ego[..., :3, 3].to(f64)  # [B, N, 3]
    pts = points.to(f64)
    cam = torch.einsum("bnji,bnpj->bnpi", r, pts[:, None] - t[:, :, None])  # [B, N, P, 3] = Rᵀ (p − t)
    proj = torch.einsum("bnij,bnpj->bnpi", img_aug.to(f64) @ intrinsics.to(f64), cam)  # [B, N, P, 3]
    w = proj[..., 2]
    ok = (cam[..., 2] > 0) & (w > 0) & torch.isfinite(cam).all(-1)
    ws = torch.where(ok, w, torch.ones_like(w))
    u, v = proj[..., 0] / ws, proj[..., 1] / ws
    ok &= (u >= -0.5) & (u < w_in - 0.5) & (v >= -0.5) & (v < h_in - 0.5)
    if valid is not None:
        ok &= valid[:, None, :]
    j = torch.floor((u + 0.5) / stride).clamp(0, fw - 1).long()
    i = torch.floor((v + 0.5) / stride).clamp(0, fh - 1).long()
    # every (b, n, point) gets a cell; dropped points go to one dummy cell (index b·n·fH·fW) with z = +inf
    n_cells = b * n * fh * fw
    cell = torch.arange(b * n, device=dev).view(b, n, 1) * (fh * fw) + i * fw + j  # [B, N, P]
    cell = torch.where(ok, cell, torch.full_like(cell, n_cells))
    z = torch.where(ok, cam[..., 2], torch.full_like(w, float("inf")))  # [B, N, P]
    zmin = torch.full((n_cells + 1,), float("inf"), dtype=f64, device=dev)
    zmin = zmin.scatter_reduce(0, cell.reshape(-1), z.reshape(-1), reduce="amin", include_self=True)
    zmin = zmin[:n_cells].view(b, n, fh, fw)
    d = zmin if depth_scale is None else zmin / depth_scale.to(f64)[:, :, None, None]
    return nearest_bin(d, depth_bins.to(f64), check=False)  # [B, N, fH, fW] int64; bins checked above
