"""The one sample type every reader returns and every writer consumes.

Convention:
    * ego frame: x forward, y left, z up (metres), origin as the dataset defines it (nuScenes: rear axle, on the
      ground). All boxes and LiDAR points of a :class:`Sample` are in this frame at the sample's timestamp.
    * camera frame: OpenCV, x right, y down, z forward. ``sensor2ego`` maps camera coordinates to ego coordinates:
      ``p_ego = sensor2ego[:3, :3] @ p_cam + sensor2ego[:3, 3]``.
    * ``intrinsics`` map camera coordinates to pixels of the stored image, pixel centres at integer coordinates.
    * ``ego2global`` maps ego coordinates to the dataset's global/world frame.
    * boxes: geometric centre ``(x, y, z)``, size ``(l, w, h)`` with ``l`` along the heading, yaw about +z measured
      from +x (counter-clockwise seen from above), velocity ``(vx, vy)`` in the ego frame (m/s, NaN when unknown).
    * point counts: ``num_lidar_pts`` / ``num_radar_pts`` are the sensor points inside each box as the dataset
      annotates them. The nuScenes evaluation keeps a GT box iff ``num_lidar_pts + num_radar_pts > 0``
      (:mod:`dgbev_warp.eval.boxes`); ``num_radar_pts`` is None for datasets without radar (Waymo).
    * timestamps are integer microseconds.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class CameraFrame:
    name: str  # e.g. "CAM_FRONT"
    image_path: Path  # the image file on disk (readers never decode eagerly)
    intrinsics: np.ndarray  # [3, 3] float64
    sensor2ego: np.ndarray  # [4, 4] float64
    timestamp: int  # µs
    width: int
    height: int
    # human-readable origin of the image bytes when ``image_path`` is only a copy (e.g. Waymo's image cache:
    # "<root>/training/camera_image/<context>.parquet, frame <ts>, camera FRONT"); "" = the file is the origin
    source: str = ""

    def load_image(self) -> np.ndarray:
        """Decode the image as ``[H, W, 3]`` uint8 RGB.

        Raises ``FileNotFoundError`` / ``ValueError`` naming the camera and the file (and ``source`` when set) if the
        file is missing / unreadable, or holds an image of another size than ``width`` x ``height`` (the size the
        intrinsics are for: the geometry would be off by the ratio; 0 = unknown, not checked).
        """
        import cv2

        path = Path(self.image_path)
        origin = f" (image bytes from {self.source})" if self.source else ""
        if not path.is_file():
            raise FileNotFoundError(f"camera {self.name}: image file {path} does not exist{origin}")
        data = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            raise ValueError(f"camera {self.name}: image file {path} could not be decoded (corrupt or not an image)"
                             f"{origin}")
        if self.width > 0 and self.height > 0 and (img.shape[0] != self.height or img.shape[1] != self.width):
            raise ValueError(f"camera {self.name}: image file {path} is {img.shape[1]}x{img.shape[0]} pixels but its "
                             f"record says {self.width}x{self.height} (the intrinsics are for that size){origin}")
        return img[:, :, ::-1].copy()


@dataclass
class Boxes:
    centers: np.ndarray  # [M, 3] float64, ego frame
    sizes: np.ndarray  # [M, 3] float64, (l, w, h)
    yaws: np.ndarray  # [M] float64, radians about +z from +x
    velocities: np.ndarray  # [M, 2] float64, ego frame, NaN when unknown
    categories: list[str]  # dataset's own category names, e.g. "vehicle.car" / "car" / "TYPE_VEHICLE"
    labels: np.ndarray  # [M] int64, index into the benchmark class list of the reader, -1 = not evaluated
    instance_ids: list[str] = field(default_factory=list)  # tracking ids, where the dataset has them
    num_lidar_pts: np.ndarray | None = None  # [M] int64, where the dataset has them (-1 = unknown)
    attributes: list[str] = field(default_factory=list)  # one per box ("" = none), where the dataset has them
    num_radar_pts: np.ndarray | None = None  # [M] int64, where the dataset has radar counts (nuScenes, Lyft schema)

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @staticmethod
    def empty() -> "Boxes":
        return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0,)), np.zeros((0, 2)), [], np.zeros((0,), np.int64))


@dataclass
class Sample:
    token: str
    scene: str
    timestamp: int  # µs
    cameras: list[CameraFrame]
    ego2global: np.ndarray  # [4, 4] float64
    boxes: Boxes
    lidar_points: np.ndarray  # [P, 4] float32: ego-frame x, y, z, intensity
    prev: str = ""  # token of the previous sample of the scene, "" at its start
    next: str = ""
    dataset: str = ""  # "nuscenes" | "lyft" | "waymo"

    def camera(self, name: str) -> CameraFrame:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"sample {self.token}: no camera named {name!r}; it has {[c.name for c in self.cameras]}")
