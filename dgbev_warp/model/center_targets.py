"""CenterPoint target assignment: Gaussian heatmaps with CornerNet radius, regression targets at centre cells.

Convention:
    boxes in the augmented ego frame: centre (x, y, z), size (l, w, h) with l along the heading, yaw about +z from +x,
    velocity (vx, vy) (NaN = unknown → masked). The centre cell is ``ix = floor((x - xmin)/dx)``,
    ``iy = floor((y - ymin)/dy)``; boxes whose centre lies outside the grid (``min <= p < max`` fails in x or y) or
    whose label is not in ``[0, num_classes)`` get no target. Regression code per object (``CODE_SIZE`` = 10):
    ``(x/dx - xmin/dx - ix, y/dy - ymin/dy - iy, z, log l, log w, log h, sin a, cos a, vx, vy)``, where the
    regressed angle ``a`` depends on ``heading_frame``:

    * ``"ray"`` (the detector's default): ``a = yaw - atan2(y, x)``, the heading relative to the ray from the ego
      origin to the box centre (KITTI's observation angle, in the BEV plane). It is what the pooled image features
      show: a car seen from behind looks the same ahead of the car (yaw 0 at (20, 0)) and behind it (yaw π at
      (-20, 0)), and a translation-equivariant BEV head can only map equal features to equal outputs. Rotating or
      mirroring the whole scene about the ego (the BEV augmentation) leaves ``a`` unchanged up to the mirror's sign.
    * ``"ego"``: ``a = yaw`` (CenterPoint's code). The head must then infer the ray direction from position, which a
      convolution does not see; the front/back of vehicles is left to chance (``docs/method.md``).
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from dgbev_warp.constants import HEADING_FRAMES
from dgbev_warp.grid import BEVGrid
from dgbev_warp.transfer import to_device

__all__ = ["CODE_SIZE", "HEADING_FRAMES", "gaussian_radius", "draw_gaussian", "assign_targets", "heading_code_angle",
           "heading_from_code", "check_heading_frame"]

CODE_SIZE = 10


def check_heading_frame(heading_frame: str) -> str:
    if heading_frame not in HEADING_FRAMES:
        raise ValueError(f"heading_frame must be one of {HEADING_FRAMES}, got {heading_frame!r}")
    return heading_frame


def heading_code_angle(yaw, x, y, heading_frame: str):
    """The angle whose (sin, cos) the head regresses for yaw ``yaw`` at BEV centre ``(x, y)`` (numpy or torch, any
    shape): ``yaw - atan2(y, x)`` for ``"ray"``, ``yaw`` for ``"ego"``. Its inverse is :func:`heading_from_code`."""
    if check_heading_frame(heading_frame) == "ego":
        return yaw
    atan2 = torch.atan2 if isinstance(yaw, torch.Tensor) else np.arctan2
    return yaw - atan2(y, x)


def heading_from_code(angle, x, y, heading_frame: str):
    """Yaw about +z from +x, wrapped to [-π, π), from the regressed angle at BEV centre ``(x, y)``; the inverse of
    :func:`heading_code_angle`."""
    if check_heading_frame(heading_frame) == "ego":
        return angle
    atan2 = torch.atan2 if isinstance(angle, torch.Tensor) else np.arctan2
    return (angle + atan2(y, x) + np.pi) % (2 * np.pi) - np.pi


def gaussian_radius(height: float, width: float, min_overlap: float = 0.1) -> float:
    """CornerNet's radius (in cells) such that a corner shift by it keeps IoU ≥ ``min_overlap`` (CenterPoint's form)."""
    return float(_gaussian_radius_np(np.float64(height), np.float64(width), min_overlap))


@functools.lru_cache(maxsize=64)
def _gaussian_patch(radius: int) -> np.ndarray:
    """``exp(-(dx²+dy²)/(2σ²))`` over ``[-r, r]²`` with σ = (2r+1)/6: ``[2r+1, 2r+1]`` float32 (read-only)."""
    sigma = (2 * radius + 1) / 6.0
    r = np.arange(-radius, radius + 1, dtype=np.float32)
    g = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / np.float32(2 * sigma * sigma)).astype(np.float32)
    g.setflags(write=False)
    return g


def _window(shape: tuple[int, int], cx: int, cy: int, radius: int):
    """The heatmap slice and the matching patch slice of a Gaussian at ``(cx, cy)``, or None when it misses."""
    Y, X = shape
    x0, x1 = max(0, cx - radius), min(X, cx + radius + 1)
    y0, y1 = max(0, cy - radius), min(Y, cy + radius + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return (slice(y0, y1), slice(x0, x1)), (slice(y0 - cy + radius, y1 - cy + radius),
                                            slice(x0 - cx + radius, x1 - cx + radius))


def draw_gaussian(heatmap: torch.Tensor, cx: int, cy: int, radius: int) -> None:
    """In place: ``heatmap [Y, X] = max(heatmap, exp(-(dx²+dy²)/(2σ²)))`` around ``(cx, cy)``, σ = (2r+1)/6."""
    win = _window(tuple(heatmap.shape), cx, cy, radius)
    if win is None:
        return
    (hy, hx), (py, px) = win
    patch = torch.from_numpy(_gaussian_patch(radius)[py, px].copy()).to(heatmap.device, heatmap.dtype)
    heatmap[hy, hx] = torch.maximum(heatmap[hy, hx], patch)


def _gaussian_radius_np(height: np.ndarray, width: np.ndarray, min_overlap: float) -> np.ndarray:
    """:func:`gaussian_radius` over arrays (float64), the same three roots."""
    h, w, m = height, width, min_overlap
    b1, c1 = h + w, w * h * (1 - m) / (1 + m)
    r1 = (b1 + np.sqrt(np.maximum(b1 * b1 - 4 * c1, 0.0))) / 2
    b2, c2 = 2 * (h + w), (1 - m) * w * h
    r2 = (b2 + np.sqrt(np.maximum(b2 * b2 - 16 * c2, 0.0))) / 2
    a3, b3, c3 = 4 * m, -2 * m * (h + w), (m - 1) * w * h
    r3 = (b3 + np.sqrt(np.maximum(b3 * b3 - 4 * a3 * c3, 0.0))) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def _check_gt(i: int, g: dict) -> None:
    for key, tail in (("centers", (3,)), ("sizes", (3,)), ("yaws", ()), ("velocities", (2,)), ("labels", ())):
        if key not in g:
            raise ValueError(f"gt[{i}] must have key {key!r}")
        t = g[key]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"gt[{i}][{key!r}] must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 1 + len(tail) or tuple(t.shape[1:]) != tail:
            raise ValueError(f"gt[{i}][{key!r}] must be [M{''.join(', ' + str(s) for s in tail)}], got {list(t.shape)}")
    m = g["centers"].shape[0]
    if any(g[k].shape[0] != m for k in ("sizes", "yaws", "velocities", "labels")):
        raise ValueError(f"gt[{i}]: centers, sizes, yaws, velocities and labels must all have M={m} rows")
    if g["labels"].dtype not in (torch.int64, torch.int32):
        raise TypeError(f"gt[{i}]['labels'] must be int64, got {g['labels'].dtype}")


def assign_targets(gt: list[dict], grid: BEVGrid, num_classes: int, device: torch.device, min_overlap: float = 0.1,
                   min_radius: int = 2, heading_frame: str = "ray") -> dict[str, torch.Tensor]:
    """Targets of a batch; ``heading_frame`` picks the regressed angle (module docstring).

    Returns ``heatmap [B, K, Y, X]``, and per assigned object (``T`` over the batch) ``batch [T]``, ``index [T]``
    (flattened ``iy * X + ix``), ``labels [T]``, ``boxes [T, CODE_SIZE]`` (NaN velocity replaced by 0) and
    ``vel_valid [T]`` (bool).
    """
    check_heading_frame(heading_frame)
    (xmin, _, dx), (ymin, _, dy) = grid.xbound[:3], grid.ybound[:3]
    X, Y = grid.nx, grid.ny
    heat = np.zeros((len(gt), num_classes, Y, X), dtype=np.float32)
    batch, index, labels, boxes, vel_valid = [], [], [], [], []
    for b, g in enumerate(gt):  # on the host, vectorised per sample (GT arrive as CPU tensors from the batch builder)
        _check_gt(b, g)
        c, s, yaw, vel = (g[k].detach().cpu().double().numpy() for k in ("centers", "sizes", "yaws", "velocities"))
        lab = g["labels"].detach().cpu().long().numpy()
        if not np.isfinite(c).all() or not (np.isfinite(s).all() and (s > 0).all()) or not np.isfinite(yaw).all():
            raise ValueError(f"gt[{b}]: centers and yaws must be finite and sizes finite and > 0")
        fx, fy = (c[:, 0] - xmin) / dx, (c[:, 1] - ymin) / dy
        ix, iy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        ok = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (lab >= 0) & (lab < num_classes)
        k = np.nonzero(ok)[0]
        radius = np.maximum(int(min_radius), _gaussian_radius_np(s[k, 1] / dy, s[k, 0] / dx, min_overlap).astype(np.int64))
        for j, r in zip(k.tolist(), radius.tolist()):
            (hy, hx), (py, px) = _window((Y, X), int(ix[j]), int(iy[j]), r)  # the centre cell is inside: never None
            np.maximum(heat[b, lab[j], hy, hx], _gaussian_patch(r)[py, px], out=heat[b, lab[j], hy, hx])
        vv = np.isfinite(vel[k]).all(axis=1)
        v = np.where(vv[:, None], vel[k], 0.0)
        a = heading_code_angle(yaw[k], c[k, 0], c[k, 1], heading_frame)
        boxes.append(np.column_stack([fx[k] - ix[k], fy[k] - iy[k], c[k, 2], np.log(s[k]), np.sin(a), np.cos(a),
                                      v]).reshape(-1, CODE_SIZE))
        batch.append(np.full(k.shape[0], b, dtype=np.int64))
        index.append(iy[k] * X + ix[k])
        labels.append(lab[k])
        vel_valid.append(vv)
    cat = (lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt))  # noqa: E731
    # (through pinned memory on CUDA: the copies queue behind the forward instead of waiting for it)
    return {
        "heatmap": to_device(heat, device),
        "batch": to_device(cat(batch, np.int64), device),
        "index": to_device(cat(index, np.int64), device),
        "labels": to_device(cat(labels, np.int64), device),
        "boxes": to_device(cat(boxes, np.float32).reshape(-1, CODE_SIZE), device),
        "vel_valid": to_device(cat(vel_valid, np.bool_), device),
    }
