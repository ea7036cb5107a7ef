"""Spinning LiDAR of the synthetic world (Warp ray casting, one launch per sweep).

Convention:
    Beam ``b`` at azimuth step ``a`` has direction ``(cos el cos az, cos el sin az, sin el)`` in the LiDAR frame
    (``el = inclinations[b]``, ``az = 2 pi a / azimuth_steps``); the LiDAR frame maps to the ego frame by
    ``LidarSpec.sensor2ego`` and the ego frame to the global frame by ``ego2global``. The sweep is instantaneous
    (no motion distortion). Returned points are **ego-frame** ``(x, y, z, intensity)``, intensity in 0..255 from the
    hit material's reflectivity and the incidence angle. Returns closer than ``min_range`` or beyond
    ``max_range`` are dropped.
"""
from __future__ import annotations

import numpy as np
import torch
import warp as wp

from dgbev_warp.kernels import raycast
from dgbev_warp.warp_runtime import launch, to_warp

from .device_scene import DeviceScene
from dgbev_warp.rigs import LidarSpec


def cast_lidar(dscene: DeviceScene, spec: LidarSpec, ego2global: np.ndarray):
    """One sweep of ``spec`` mounted on the ego at pose ``ego2global`` [4, 4] in ``dscene`` (at its current time).

    Returns ``points`` [P, 4] float32 torch tensor (ego frame x, y, z, intensity) and ``instance`` [P] int32
    (index of the scene object hit, -1 for static geometry), both on the scene's device.
    """
    if not isinstance(dscene, DeviceScene):
        raise TypeError(f"cast_lidar: dscene must be a DeviceScene, got {type(dscene).__name__}")
    if not isinstance(spec, LidarSpec):
        raise TypeError(f"cast_lidar: spec must be a LidarSpec, got {type(spec).__name__}")
    E = np.asarray(ego2global, dtype=np.float64)
    if E.shape != (4, 4) or not np.all(np.isfinite(E)):
        raise ValueError(f"cast_lidar: ego2global must be a finite [4, 4] matrix, got shape {E.shape}")
    incl = np.asarray(spec.inclinations, dtype=np.float64).reshape(-1)
    if incl.size == 0 or not np.all(np.abs(incl) < np.pi / 2):
        raise ValueError("cast_lidar: spec.inclinations must be a non-empty list of angles in (-pi/2, pi/2)")
    if not isinstance(spec.azimuth_steps, (int, np.integer)) or spec.azimuth_steps <= 0:
        raise ValueError(f"cast_lidar: spec.azimuth_steps must be a positive int, got {spec.azimuth_steps!r}")
    if not (0 <= spec.min_range < spec.max_range):
        raise ValueError(f"cast_lidar: need 0 <= min_range < max_range, got {spec.min_range}, {spec.max_range}")
    L2W = E @ np.asarray(spec.sensor2ego, dtype=np.float64)
    dev = dscene.device
    n = incl.size * int(spec.azimuth_steps)
    xyz = torch.empty((n, 3), dtype=torch.float32, device=dev)
    inten = torch.empty((n,), dtype=torch.float32, device=dev)
    inst = torch.empty((n,), dtype=torch.int32, device=dev)
    hit = torch.empty((n,), dtype=torch.int32, device=dev)
    incl_t = torch.as_tensor(incl, dtype=torch.float32, device=dev)
    launch(
        raycast.lidar_rays,
        dim=n,
        inputs=[
            dscene.static_mesh.id, dscene.dyn_mesh.id, to_warp(dscene.s_mat), to_warp(dscene.d_mat), to_warp(dscene.d_inst),
            to_warp(dscene.reflectivity), wp.mat33(*L2W[:3, :3].reshape(-1).tolist()), wp.vec3(*L2W[:3, 3].tolist()),
            to_warp(incl_t), int(spec.azimuth_steps), float(spec.min_range), float(spec.max_range),
            to_warp(xyz, dtype=wp.vec3), to_warp(inten), to_warp(inst), to_warp(hit),
        ],
        device=dev,
    )
    keep = hit.bool()
    W2E = torch.as_tensor(np.linalg.inv(E), dtype=torch.float64, device=dev)
    pw = xyz[keep].double()
    pe = pw @ W2E[:3, :3].T + W2E[:3, 3]
    pts = torch.cat([pe.float(), inten[keep, None]], 1)
    return pts, inst[keep]
