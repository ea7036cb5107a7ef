"""Detector losses: Gaussian focal loss on heatmaps, weighted L1 on box codes, BEVDepth's depth BCE.

Convention:
    all losses are computed in float32 with autocast disabled (safe under bf16 autocast) and return scalar tensors.
    Depth: ``depth_logits [B, N, D, fH, fW]``, ``depth_targets [B, N, fH, fW]`` int64 bin index, ``-1`` = no LiDAR
    point (ignored). Box codes follow :mod:`center_targets` (``CODE_SIZE`` = 10, velocity last).
    Under DDP every normaliser (peak count, object count, valid depth cells) is averaged over the ranks
    (:func:`dgbev_warp.model.reduce.reduce_mean`), so the ranks' averaged gradient is the global-batch one;
    the losses are then collectives: every rank must compute each of them every step.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from dgbev_warp.model.reduce import reduce_mean
from dgbev_warp.ops.validate import check_bool

__all__ = ["gaussian_focal_loss", "box_l1_loss", "depth_loss"]


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CornerNet/CenterNet focal loss, summed and divided by the number of peaks (cells with target == 1, at least 1)."""
    if logits.shape != target.shape:
        raise ValueError(f"heatmap logits {list(logits.shape)} and target {list(target.shape)} must have the same shape")
    with torch.autocast(device_type=logits.device.type, enabled=False):
        x, t = logits.float(), target.float()
        p = torch.sigmoid(x)
        pos = t.eq(1).float()
        pos_term = F.logsigmoid(x) * (1 - p).pow(alpha) * pos
        neg_term = F.logsigmoid(-x) * p.pow(alpha) * (1 - t).pow(beta) * (1 - pos)
        return -(pos_term.sum() + neg_term.sum()) / reduce_mean(pos.sum()).clamp(min=1.0)


def box_l1_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, code_weights: torch.Tensor) -> torch.Tensor:
    """``sum(|pred - target| · weights · code_weights) / max(T, 1)`` (``T`` averaged over DDP ranks);
    ``pred, target, weights [T, code]``."""
    with torch.autocast(device_type=pred.device.type, enabled=False):
        diff = (pred.float() - target.float()).abs() * weights.float() * code_weights.float().to(pred.device)
        num = reduce_mean(torch.full((), float(pred.shape[0]), device=pred.device))  # a fill: no host-to-device copy
        return diff.sum() / num.clamp(min=1.0)


def depth_loss(depth_logits: torch.Tensor, depth_targets: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """BEVDepth: BCE between ``softmax(depth_logits)`` and the one-hot target bin, summed over bins, averaged over
    cells with a target (``>= 0``); 0 (with grad) when no cell has one. Unweighted (the detector applies the weight).

    Every cell's BCE is computed and the cells without a target are masked out (no boolean indexing, no early
    return), so the loss reads nothing back from the device. ``check=True`` reads the targets' range back once
    (one sync on CUDA) and raises on a value outside ``[-1, D)``; ``check=False`` skips that read, for targets made
    in range by construction (the training pipeline's, from :func:`~dgbev_warp.model.depth_target.lidar_depth_targets`):
    a value outside the range then counts as its clamped bin instead of raising."""
    if depth_logits.dim() != 5:
        raise ValueError(f"depth_logits must be [B, N, D, fH, fW], got {list(depth_logits.shape)}")
    B, N, D, fH, fW = depth_logits.shape
    if not isinstance(depth_targets, torch.Tensor) or depth_targets.dtype != torch.int64:
        raise TypeError(f"depth_targets must be an int64 tensor, got {getattr(depth_targets, 'dtype', type(depth_targets).__name__)}")
    if tuple(depth_targets.shape) != (B, N, fH, fW):
        raise ValueError(f"depth_targets must be [B, N, fH, fW] = {[B, N, fH, fW]}, got {list(depth_targets.shape)}")
    if check_bool("check", check) and depth_targets.numel():
        lo, hi = torch.stack(torch.aminmax(depth_targets)).tolist()  # one host read (one sync on CUDA)
        if lo < -1 or hi >= D:
            raise ValueError(f"depth_targets must hold bin indices in [0, {D}) or -1, got range [{lo}, {hi}]")
    with torch.autocast(device_type=depth_logits.device.type, enabled=False):
        prob = depth_logits.float().permute(0, 1, 3, 4, 2).reshape(-1, D).softmax(-1)  # [B*N*fH*fW, D]
        tgt = depth_targets.to(prob.device).reshape(-1, 1)  # [cells, 1]
        valid = tgt[:, 0] >= 0  # [cells]
        num = reduce_mean(valid.sum().float())  # every rank joins the all-reduce
        onehot = torch.zeros_like(prob).scatter_(1, tgt.clamp(0, D - 1), 1.0)  # [cells, D]
        per_cell = F.binary_cross_entropy(prob, onehot, reduction="none").sum(1)  # [cells]
        return torch.where(valid, per_cell, 0.0).sum() / num.clamp(min=1.0)
