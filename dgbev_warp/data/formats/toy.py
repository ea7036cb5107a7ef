"""Tiny hand-built (Sample, images) streams for format tests and examples (no renderer needed).

Convention: same as :mod:`dgbev_warp.data.sample`. Objects move with constant GLOBAL velocity, so velocities
estimated from neighbouring annotations (nuScenes/Lyft ``box_velocity``) equal the stored ones exactly; LiDAR points
sit exactly at range-image cell centres of the toy rig's laser, so the Waymo range-image round trip is exact.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sample import Boxes, CameraFrame, Sample
from .common import yaw_quaternion
from .waymo_common import range_image_to_points


def _pose(yaw: float, t, pitch: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T[:3, :3] = Rz @ Ry
    T[:3, 3] = t
    return T


CV_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV cam -> (fwd, left, up)


@dataclass
class ToyCamera:
    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    sensor2ego: np.ndarray


@dataclass
class ToyLidar:
    sensor2ego: np.ndarray
    inclinations: np.ndarray
    azimuth_steps: int


@dataclass
class ToyRig:
    name: str
    cameras: list = field(default_factory=list)
    lidar: ToyLidar | None = None


def toy_rig(camera_names=("CAM_FRONT", "CAM_BACK"), width: int = 32, height: int = 24) -> ToyRig:
    cams = []
    for i, name in enumerate(camera_names):
        yaw = 2 * np.pi * i / len(camera_names) + 0.01 * i
        T = np.eye(4)
        T[:3, :3] = _pose(yaw, [0, 0, 0], pitch=0.02)[:3, :3] @ CV_TO_FORWARD
        T[:3, 3] = [1.5 * np.cos(yaw), 0.4 * np.sin(yaw), 1.6]
        K = np.array([[30.0 + i, 0, width / 2 - 0.5], [0, 30.5 + i, height / 2 - 0.5], [0, 0, 1]])
        cams.append(ToyCamera(name, width, height, K, T))
    lidar = ToyLidar(_pose(0.05, [0.9, 0.0, 1.8]), np.linspace(-0.3, 0.05, 8), 64)
    return ToyRig("toy", cams, lidar)


CATEGORIES = ["vehicle.car", "vehicle.truck", "human.pedestrian.adult", "movable_object.barrier", "vehicle.trailer",
              "vehicle.bicycle"]


def toy_samples(rig: ToyRig | None = None, scenes=("toy-a", "toy-b"), samples_per_scene: int = 3, seed: int = 0,
                dt_us: int = 500_000):
    """Yield ``(Sample, images)`` for ``len(scenes) * samples_per_scene`` samples, grouped by scene."""
    rig = rig or toy_rig()
    rng = np.random.default_rng(seed)
    for s_i, scene in enumerate(scenes):
        n_obj = len(CATEGORIES)
        g_pos = np.c_[rng.uniform(-20, 20, (n_obj, 2)), rng.uniform(0.5, 1.0, n_obj)]
        g_yaw = rng.uniform(-np.pi, np.pi, n_obj)
        g_vel = np.c_[rng.uniform(-3, 3, (n_obj, 2)), np.zeros(n_obj)]
        g_vel[3] = 0.0  # the barrier stands still
        sizes = np.c_[rng.uniform(1, 5, n_obj), rng.uniform(0.5, 2, n_obj), rng.uniform(1, 3, n_obj)]
        ego_yaw0, ego_t0 = rng.uniform(-np.pi, np.pi), np.array([100.0 * s_i + 500.0, 1200.0, 0.0])
        for k in range(samples_per_scene):
            ts = 1_600_000_000_000_000 + s_i * 100_000_000 + k * dt_us
            t = k * dt_us * 1e-6
            e2g = _pose(ego_yaw0 + 0.05 * k, ego_t0 + [4.0 * t, 1.0 * t, 0.01 * k], pitch=0.003 * k)
            g2e = np.linalg.inv(e2g)
            centers = (g_pos + g_vel * t) @ g2e[:3, :3].T + g2e[:3, 3]
            yaws = np.array([np.arctan2(*(g2e[:3, :3] @ yaw_quaternion(y).rotation_matrix[:, 0])[[1, 0]])
                             for y in g_yaw])
            vel = (g_vel @ g2e[:3, :3].T)[:, :2]
            keep = np.arange(n_obj) if k != 1 else np.arange(n_obj - 1)  # one object leaves for a frame
            boxes = Boxes(centers=centers[keep], sizes=sizes[keep], yaws=yaws[keep], velocities=vel[keep],
                          categories=[CATEGORIES[i] for i in keep], labels=-np.ones(len(keep), np.int64),
                          instance_ids=[f"{scene}-obj{i}" for i in keep],
                          num_lidar_pts=np.arange(len(keep), dtype=np.int64) * 7,
                          num_radar_pts=np.arange(len(keep), dtype=np.int64)[::-1] % 3)  # box 0: radar only
            cams = [CameraFrame(c.name, Path(f"placeholder/{c.name}.jpg"), c.intrinsics.copy(), c.sensor2ego.copy(),
                                ts, c.width, c.height) for c in rig.cameras]
            images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in rig.cameras}
            lid = rig.lidar
            ri = np.full((len(lid.inclinations), lid.azimuth_steps, 4), -1.0, np.float32)
            hit = rng.random(ri.shape[:2]) < 0.3
            ri[hit, 0] = rng.uniform(2, 40, hit.sum()).astype(np.float32)
            ri[hit, 1] = rng.uniform(0, 1, hit.sum()).astype(np.float32)
            pts = range_image_to_points(ri, lid.inclinations, lid.sensor2ego)
            yield Sample(token=f"{scene}-{k}", scene=scene, timestamp=ts, cameras=cams, ego2global=e2g, boxes=boxes,
                         lidar_points=pts), images
