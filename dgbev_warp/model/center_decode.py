"""CenterPoint decoding: top-k over the class heatmaps, box decoding, score threshold, class-wise circle NMS.

Convention:
    inverse of :mod:`center_targets`: ``x = (ix + reg_x)·dx + xmin``, ``y = (iy + reg_y)·dy + ymin``, ``z = height``,
    ``(l, w, h) = exp(dim)``, ``yaw = atan2(sin, cos)`` plus, for ``heading_frame="ray"``, the azimuth
    ``atan2(y, x)`` of the decoded centre (:func:`~dgbev_warp.model.center_targets.heading_from_code`); boxes come out in the augmented ego frame of the BEV grid.
    Circle NMS: in descending score order, a box is dropped if the BEV (x, y) distance to an already kept box of the
    same class is ``< radius`` metres.
"""
from __future__ import annotations

import numpy as np
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.center_targets import check_heading_frame, heading_from_code

__all__ = ["circle_nms", "decode_heads"]


def circle_nms(centers_xy: torch.Tensor, scores: torch.Tensor, radius: float) -> torch.Tensor:
    """Indices (into the inputs, by descending score) of the boxes kept; ``centers_xy [K, 2]``, ``scores [K]``."""
    if centers_xy.dim() != 2 or centers_xy.shape[1] != 2 or scores.shape != centers_xy.shape[:1]:
        raise ValueError(f"circle_nms wants centers_xy [K, 2] and scores [K], got {list(centers_xy.shape)} and {list(scores.shape)}")
    order = torch.argsort(scores.detach(), descending=True)
    if order.numel() == 0 or radius <= 0:
        return order
    xy = centers_xy.detach()[order].double().cpu().numpy()
    close = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1) < radius * radius  # [K, K]
    alive = np.ones(len(xy), dtype=bool)
    for i in range(len(xy)):
        if alive[i]:
            alive[i + 1:] &= ~close[i, i + 1:]
    return order[torch.from_numpy(np.nonzero(alive)[0]).to(order.device)]


def decode_heads(heads: dict[str, torch.Tensor], grid: BEVGrid, score_threshold: float = 0.1, max_per_sample: int = 100,
                 pre_max: int = 500, nms_radius: float | list[float] = 1.0,
                 heading_frame: str = "ray") -> list[dict[str, torch.Tensor]]:
    """Per sample dict ``centers [M, 3], sizes [M, 3], yaws [M], velocities [M, 2] (NaN without a vel head),
    scores [M], labels [M]``, sorted by descending score. ``nms_radius`` is metres, one value or one per class;
    ``heading_frame`` must be the one the targets were assigned in (:func:`assign_targets`)."""
    check_heading_frame(heading_frame)
    heat = heads["heatmap"].detach().float()
    B, K, Y, X = heat.shape
    if (Y, X) != (grid.ny, grid.nx):
        raise ValueError(f"heatmap must be [B, K, {grid.ny}, {grid.nx}] for this grid, got {list(heat.shape)}")
    radii = [float(nms_radius)] * K if isinstance(nms_radius, (int, float)) else [float(r) for r in nms_radius]
    if len(radii) != K:
        raise ValueError(f"nms_radius must be one float or {K} (one per class), got {nms_radius}")
    (xmin, _, dx), (ymin, _, dy) = grid.xbound, grid.ybound
    out = []
    for b in range(B):
        prob = torch.sigmoid(heat[b]).reshape(-1)  # [K*Y*X]
        scores, idx = torch.topk(prob, min(pre_max, prob.numel()))
        keep = scores > score_threshold
        scores, idx = scores[keep], idx[keep]
        labels = idx // (Y * X)
        pix = idx % (Y * X)
        iy, ix = pix // X, pix % X

        def at(name):
            return heads[name][b].detach().float().reshape(heads[name].shape[1], -1)[:, pix].T  # [M, c]

        reg, z, dim, rot = at("reg"), at("height"), at("dim"), at("rot")
        cx = (ix.float() + reg[:, 0]) * dx + xmin
        cy = (iy.float() + reg[:, 1]) * dy + ymin
        centers = torch.stack([cx, cy, z[:, 0]], -1)
        sizes = torch.exp(dim.clamp(max=10.0))
        yaws = heading_from_code(torch.atan2(rot[:, 0], rot[:, 1]), cx, cy, heading_frame)
        vel = at("vel") if "vel" in heads else torch.full((len(pix), 2), float("nan"), device=heat.device)
        kept = []
        for k in range(K):
            sel = torch.nonzero(labels == k).flatten()
            if sel.numel():
                kept.append(sel[circle_nms(centers[sel, :2], scores[sel], radii[k])])
        sel = torch.cat(kept) if kept else torch.zeros(0, dtype=torch.long, device=heat.device)
        sel = sel[torch.argsort(scores[sel], descending=True)][:max_per_sample]
        out.append({"centers": centers[sel], "sizes": sizes[sel], "yaws": yaws[sel], "velocities": vel[sel],
                    "scores": scores[sel], "labels": labels[sel]})
    return out
