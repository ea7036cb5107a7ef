"""Which boxes a camera rig can see: the rule that decides what is a training target and what is evaluated.

A box is *camera-visible* when at least one point of a 3 × 3 × 3 lattice over the box (its 8 corners, the centres of
its 12 edges and 6 faces, and its centre) lies in front of some camera (depth > ``min_depth``) and projects inside
that camera's image. Boxes no camera sees (e.g. straight behind a rig without a rear camera) are neither training
targets nor evaluated ground truth, and predictions no camera sees are dropped before matching, so they count
neither as true nor as false positives (docs/evaluation.md).

Convention:
    boxes in the ego frame: centre (x, y, z), size (l, w, h) with l along the heading, yaw about +z from +x.
    Cameras as the datasets give them: ``intrinsics`` [3, 3] (OpenCV axes: x right, y down, z forward), ``sensor2ego``
    [4, 4] camera → ego, image ``width`` × ``height`` pixels with integer coordinates at pixel centres, so the image
    covers ``-0.5 <= u < width - 0.5`` and ``-0.5 <= v < height - 0.5``.
"""
from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

__all__ = ["box_lattice", "boxes_visible"]

_UNIT = np.stack(np.meshgrid(*([np.array([-0.5, 0.0, 0.5])] * 3), indexing="ij"), -1).reshape(-1, 3)  # [27, 3]


def box_lattice(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """``[M, 27, 3]`` ego-frame lattice points of ``M`` boxes (corners, edge and face centres, the centre)."""
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    local = _UNIT[None] * sizes[:, None, :]  # [M, 27, 3]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + centers[:, None, :]


def boxes_visible(centers, sizes, yaws, cameras: Iterable[Mapping], min_depth: float = 0.1) -> np.ndarray:
    """``[M]`` bool: box ``m`` is camera-visible (module docstring) in at least one of ``cameras``, each a mapping
    with ``intrinsics``, ``sensor2ego``, ``width`` and ``height`` (as a dataset item's ``cameras`` entries)."""
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 3)
    yaws = np.asarray(yaws, np.float64).reshape(-1)
    if not (len(centers) == len(sizes) == len(yaws)):
        raise ValueError(f"boxes_visible: centers [M, 3], sizes [M, 3] and yaws [M] must have one M, got "
                         f"{len(centers)}, {len(sizes)} and {len(yaws)}")
    seen = np.zeros(len(centers), dtype=bool)
    if not len(centers):
        return seen
    pts = box_lattice(centers, sizes, yaws).reshape(-1, 3)  # [M * 27, 3]
    for j, cam in enumerate(cameras):
        K = np.asarray(cam["intrinsics"], np.float64)
        T = np.asarray(cam["sensor2ego"], np.float64)
        w, h = cam["width"], cam["height"]
        if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ValueError(f"boxes_visible: camera {j} ({cam.get('name', '?')}) needs finite intrinsics [3, 3] and "
                             f"sensor2ego [4, 4], got {K.shape} and {T.shape}")
        if not (int(w) > 0 and int(h) > 0):
            raise ValueError(f"boxes_visible: camera {j} ({cam.get('name', '?')}) needs a positive width and height, "
                             f"got {w} x {h}")
        R, t = T[:3, :3], T[:3, 3]
        cam_pts = (pts - t) @ R  # ego -> camera: R^T (p - t)   [M * 27, 3]
        z = cam_pts[:, 2]
        front = z > min_depth
        uv = cam_pts[:, :2] @ K[:2, :2].T / np.where(front, z, 1.0)[:, None] + K[:2, 2]
        inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        seen |= inside.reshape(-1, 27).any(1)
    return seen


def keep_visible(boxes: Mapping, cameras: Iterable[Mapping]) -> dict:
    """``boxes`` (``centers [M, 3]``, ``sizes [M, 3]``, ``yaws [M]`` and any other per-box arrays or tensors with
    ``M`` rows) restricted to the camera-visible ones; entries without ``M`` rows are passed through."""
    import torch

    as_np = (lambda v: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v))  # noqa: E731
    m = len(as_np(boxes["centers"]))
    keep = boxes_visible(as_np(boxes["centers"]), as_np(boxes["sizes"]), as_np(boxes["yaws"]), cameras)
    out = {}
    for k, v in boxes.items():
        if isinstance(v, torch.Tensor) and v.dim() and v.shape[0] == m:
            out[k] = v[torch.from_numpy(keep).to(v.device)]
        elif isinstance(v, np.ndarray) and v.ndim and v.shape[0] == m:
            out[k] = v[keep]
        else:
            out[k] = v
    return out
