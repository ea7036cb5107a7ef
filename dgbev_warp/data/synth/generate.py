"""Samples of the synthetic world for one camera rig: :func:`generate_samples`.

Convention:
    * Everything a :class:`~dgbev_warp.data.sample.Sample` holds is in the ego frame at the sample's timestamp:
      boxes (geometric centre, ``(l, w, h)``, yaw about +z from ego +x), velocities = the objects' *absolute*
      global velocities expressed in ego axes (``R_ego^T v``, as the nuScenes devkit and mmdet3d store them),
      LiDAR points ``[P, 4]`` (x, y, z, intensity).
    * Samples are 2 Hz keyframes (0.5 s apart, timestamps in µs); cameras and LiDAR are synchronous.
    * Boxes: every object whose centre is within ``annotation_range`` metres (xy) of the ego; ``num_lidar_pts`` is
      the number of LiDAR returns on the object's mesh; ``labels`` are -1 (readers assign benchmark labels);
      ``instance_ids`` are the object tokens, identical across rigs and stable over the scene.
    * Tokens: ``sha1(rig/seed/scene/index)``; the scene name is rig-independent (``synth-<seed>-<index>``).
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Iterator

import numpy as np

from dgbev_warp.data.sample import Boxes, CameraFrame, Sample

from .camera_render import CameraStyle, render_cameras
from .device_scene import DeviceScene, as_torch_device
from .lidar import cast_lidar
from dgbev_warp.rigs import Rig, get_rig
from .world import SAMPLE_PERIOD_US, SCENE_DURATION_S, Scene, build_scene

MAX_SAMPLES_PER_SCENE = int(SCENE_DURATION_S * 1e6 / SAMPLE_PERIOD_US)


def sample_token(rig: str, seed: int, scene_index: int, k: int) -> str:
    return hashlib.sha1(f"sample/{rig}/{seed}/{scene_index}/{k}".encode()).hexdigest()[:32]


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def boxes_at(scene: Scene, t: float, ego2global: np.ndarray, annotation_range: float = 80.0) -> tuple[Boxes, np.ndarray]:
    """Ego-frame boxes of the objects within ``annotation_range`` of the ego at time ``t``; also returns the indices
    of those objects in the scene."""
    c, yaw = scene.object_poses(t)
    G2E = np.linalg.inv(ego2global)
    ce = c @ G2E[:3, :3].T + G2E[:3, 3]
    sel = np.nonzero(np.hypot(ce[:, 0], ce[:, 1]) < annotation_range)[0]
    ego_yaw = math.atan2(ego2global[1, 0], ego2global[0, 0])
    v = scene.velocities[sel] @ G2E[:3, :3].T
    boxes = Boxes(
        centers=ce[sel].astype(np.float64),
        sizes=scene.sizes[sel].astype(np.float64),
        yaws=_wrap(yaw[sel] - ego_yaw).astype(np.float64),
        velocities=v[:, :2].astype(np.float64),
        categories=[scene.categories[i] for i in sel],
        labels=np.full(len(sel), -1, np.int64),
        instance_ids=[scene.instance_tokens[i] for i in sel],
        num_lidar_pts=np.zeros(len(sel), np.int64),
    )
    return boxes, sel


def generate_samples(rig="nuscenes", scenes: int = 2, samples_per_scene: int = 3, scale: float = 0.5, seed: int = 0, device="cpu",
                     *, first_scene: int = 0, supersample: int = 1, style: CameraStyle | None = None, lidar: bool = True,
                     annotation_range: float = 80.0) -> Iterator[tuple[Sample, dict[str, np.ndarray]]]:
    """Yield ``(sample, images)`` for scenes ``first_scene .. first_scene + scenes - 1`` of world ``seed``.

    ``rig``: a rig name or :class:`Rig` (used as given; a name is scaled by ``scale`` of native). ``images``: camera
    name -> ``[H, W, 3]`` uint8 RGB. Camera ``image_path`` is ``Path()`` (writers set real paths).
    ``style`` is an explicit appearance knob, off (None) by default: the rig is then the only domain shift.
    """
    if isinstance(rig, str):
        rig_obj = get_rig(rig)
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and 0 < scale <= 4):
            raise ValueError(f"generate_samples: scale must be in (0, 4], got {scale!r}")
        rig_obj = rig_obj.scaled(scale)
    elif isinstance(rig, Rig):
        rig_obj = rig
    else:
        raise TypeError(f"generate_samples: rig must be a rig name or Rig, got {type(rig).__name__}")
    for name, v, lo in (("scenes", scenes, 0), ("samples_per_scene", samples_per_scene, 1), ("seed", seed, 0), ("first_scene", first_scene, 0)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
            raise ValueError(f"generate_samples: {name} must be an int >= {lo}, got {v!r}")
    if samples_per_scene > MAX_SAMPLES_PER_SCENE:
        raise ValueError(f"generate_samples: samples_per_scene must be <= {MAX_SAMPLES_PER_SCENE} (20 s scenes at 2 Hz), got {samples_per_scene}")
    dev = as_torch_device(device)
    Ks = [c.intrinsics for c in rig_obj.cameras]
    Ws = [c.width for c in rig_obj.cameras]
    Hs = [c.height for c in rig_obj.cameras]
    for si in range(first_scene, first_scene + scenes):
        scene = build_scene(seed, si)
        ds = DeviceScene(scene, dev)
        tokens = [sample_token(rig_obj.name, seed, si, k) for k in range(samples_per_scene)]
        for k in range(samples_per_scene):
            t = k * SAMPLE_PERIOD_US * 1e-6
            ds.set_time(t)
            E = scene.ego2global(t)
            rgb, _, offs = render_cameras(ds, Ks, [E @ c.sensor2ego for c in rig_obj.cameras], Ws, Hs, supersample, style)
            rgb = rgb.cpu().numpy()
            images = {c.name: rgb[offs[j]:offs[j + 1]].reshape(c.height, c.width, 3) for j, c in enumerate(rig_obj.cameras)}
            boxes, sel = boxes_at(scene, t, E, annotation_range)
            if lidar:
                pts, inst = cast_lidar(ds, rig_obj.lidar, E)
                counts = np.bincount(inst[inst >= 0].cpu().numpy(), minlength=scene.num_objects + 1)
                boxes.num_lidar_pts = counts[sel].astype(np.int64)
                pts = pts.cpu().numpy()
            else:
                pts = np.zeros((0, 4), np.float32)
                boxes.num_lidar_pts = None
            ts = scene.timestamp(k)
            cams = [CameraFrame(c.name, Path(), c.intrinsics.copy(), c.sensor2ego.copy(), ts, c.width, c.height) for c in rig_obj.cameras]
            sample = Sample(
                token=tokens[k], scene=scene.name, timestamp=ts, cameras=cams, ego2global=E, boxes=boxes, lidar_points=pts,
                prev=tokens[k - 1] if k > 0 else "", next=tokens[k + 1] if k + 1 < samples_per_scene else "", dataset=rig_obj.name,
            )
            yield sample, images
