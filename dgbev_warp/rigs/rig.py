"""Camera rigs (intrinsics + camera-to-ego poses) and the spinning LiDAR of the synthetic world.

Convention:
    * ego frame: x forward, y left, z up (metres), origin on the ground under the rear axle.
    * camera frame: OpenCV (x right, y down, z forward); ``sensor2ego`` maps camera -> ego
      (``p_ego = R p_cam + t``).
    * LiDAR frame: x/y horizontal, z up; a beam of inclination ``el`` (radians, positive up) at azimuth ``az``
      (counter-clockwise from LiDAR +x) has direction ``(cos el cos az, cos el sin az, sin el)``;
      ``sensor2ego`` maps LiDAR -> ego.
    * intrinsics map camera coordinates to pixels of the (native or scaled) image; integer pixel coordinates are
      pixel centres.

The built-in rigs (``nuscenes``, ``lyft``, ``waymo``) are rig files shipped in ``rig_files/``, read like any user
rig (:mod:`.file`) and resolved by :func:`dgbev_warp.rigs.get_rig`; ``docs/rigs.md`` gives the schema and the
calibration sources.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .settings import RigSettings, multiplicative_resize, resolve_settings


@dataclass(frozen=True)
class CameraSpec:
    name: str
    width: int
    height: int
    intrinsics: np.ndarray  # [3, 3] float64
    sensor2ego: np.ndarray  # [4, 4] float64, camera (OpenCV axes) -> ego

    @property
    def yaw(self) -> float:
        """Heading of the optical axis in the ego frame (radians about +z from +x)."""
        f = self.sensor2ego[:3, 2]
        return math.atan2(f[1], f[0])

    @property
    def mount_height(self) -> float:
        return float(self.sensor2ego[2, 3])


@dataclass(frozen=True)
class LidarSpec:
    name: str
    sensor2ego: np.ndarray  # [4, 4] float64, LiDAR -> ego
    inclinations: np.ndarray  # [n_beams] float64, radians, positive up
    azimuth_steps: int = 1024
    max_range: float = 70.0
    min_range: float = 1.0


@dataclass(frozen=True)
class Rig:
    name: str
    cameras: list[CameraSpec]
    lidar: LidarSpec
    scale: float = 1.0  # scale relative to the native resolution
    format: str = "nuscenes"  # dataset format its synthetic sets are written in
    settings: RigSettings | None = None  # training settings, resolved (rigs.settings); None = derived from the cameras
    given_settings: tuple[str, ...] = ()  # the settings its rig file gave (the others are derived defaults)
    spec: str = ""  # how a config names it: a built-in name or the rig file's path (get_rig sets it)

    @property
    def training(self) -> RigSettings:
        """The rig's training settings, every field filled (:mod:`.settings` derives what the rig file left out)."""
        return self.settings if self.settings is not None else resolve_settings(RigSettings(), self.cameras)

    @property
    def native_width(self) -> int:
        """The widest camera's native width: the ``W`` of the paper's resize offsets."""
        return int(round(max(c.width for c in self.cameras) / self.scale))

    def resize_range(self, resize_delta: tuple[float, float] | None = None) -> tuple[float, float]:
        """The paper's additive resize offsets as the multiplicative range around ``W_in / W`` the batch builder
        draws from (:func:`~dgbev_warp.rigs.settings.multiplicative_resize` at :attr:`native_width`): it holds at any
        input scale and any stored resolution. ``resize_delta=None``: the rig's own offsets
        (``training.resize_delta``)."""
        return multiplicative_resize(resize_delta if resize_delta is not None else self.training.resize_delta,
                                     self.native_width)

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"rig {self.name}: no camera named {name!r}; it has {[c.name for c in self.cameras]}")

    def scaled(self, factor: float) -> "Rig":
        """The rig with every image resized by ``factor`` (relative to this rig's sizes).

        New sizes are ``W' = max(1, round(W * factor))`` (same for ``H``); the exact per-axis scales
        ``sx = W'/W``, ``sy = H'/H`` are used so the image borders map onto each other, and because integer pixel
        coordinates are pixel centres the principal point moves as ``cx' = sx (cx + 0.5) - 0.5``
        (``cy' = sy (cy + 0.5) - 0.5``); ``fx' = sx fx``, ``fy' = sy fy``, skew scales with ``sx``.
        """
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
            raise ValueError(f"Rig.scaled: factor must be a positive finite number, got {factor!r}")
        cams = []
        for cam in self.cameras:
            w2 = max(1, int(round(cam.width * factor)))
            h2 = max(1, int(round(cam.height * factor)))
            cams.append(replace(cam, width=w2, height=h2, intrinsics=scale_intrinsics(cam.intrinsics, w2 / cam.width, h2 / cam.height)))
        return replace(self, cameras=cams, scale=self.scale * float(factor))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel-centre-correct resize of intrinsics: ``u' = sx (u + 0.5) - 0.5``, ``v' = sy (v + 0.5) - 0.5``."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (nuScenes / pyquaternion order)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


# OpenCV camera looking along ego +x: cam x (right) = ego -y, cam y (down) = ego -z, cam z (forward) = ego +x.
_CAM_FORWARD_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """camera -> ego rotation of a camera with heading ``yaw`` (about ego +z), ``pitch`` (positive = looking down)
    and ``roll`` (about the optical axis)."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    Rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    # pitch about camera x (looking down = optical axis towards +y_cam = ego -z)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])
    Rr = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return Rz @ _CAM_FORWARD_X @ Rx.T @ Rr


def centres_in_camera(centers, intrinsics, sensor2ego, width: int, height: int) -> np.ndarray:
    """``[M]`` bool: which of the ego-frame ``centers [M, 3]`` project into the image with positive depth."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)  # [M, 3]
    T = np.asarray(sensor2ego, dtype=np.float64)  # [4, 4] camera -> ego
    p = (c - T[:3, 3]) @ T[:3, :3]  # [M, 3] camera frame: R^T (p - t)
    z = p[:, 2]
    uvw = p @ np.asarray(intrinsics, dtype=np.float64).T  # [M, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / z, uvw[:, 1] / z
    return (z > 0) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


def K_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
