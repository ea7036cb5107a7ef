"""Waymo Open Dataset v2 conventions: enums, column names, camera-frame and range-image conversions.

Convention:
    * Waymo camera frame: x forward (optical axis), y left, z up. ``[CameraCalibrationComponent].extrinsic.transform``
      (16 values, row-major) maps that frame to the vehicle frame. Our camera frame is OpenCV (x right, y down,
      z forward): ``p_waymo_cam = CV_TO_WAYMO[:3, :3] @ p_cv``, hence ``sensor2ego = extrinsic @ CV_TO_WAYMO``.
    * vehicle frame = our ego frame (x forward, y left, z up).
    * range image ``[H, W, 4]`` = (range, intensity, elongation, is_in_no_label_zone); range <= 0 = no return.
      Row ``r`` has beam inclination ``beam_inclination.values[H - 1 - r]`` (values stored ascending, row 0 = top
      beam). Column ``c`` has azimuth ``pi * (1 - (2c + 1) / W) - az0`` in the laser frame, where
      ``az0 = atan2(E[1, 0], E[0, 0])`` is the laser's yaw in the vehicle frame (so columns are vehicle-frame
      azimuths, column 0 just left of straight behind, column W/2 straight ahead), as in Waymo's
      ``range_image_utils.compute_range_image_polar``.
"""
from __future__ import annotations

import numpy as np

from dgbev_warp.rigs.waymo_names import CAMERA_NAMES, camera_enum  # noqa: F401 (the format's camera names)

LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
TOP_LASER = 1
SPLIT_DIRS = {"train": "training", "val": "validation", "test": "testing"}

CV_TO_WAYMO = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

K = "key."
CAM_IMG = "[CameraImageComponent]."
CAM_CAL = "[CameraCalibrationComponent]."
BOX = "[LiDARBoxComponent]."
POSE = "[VehiclePoseComponent]."
LIDAR = "[LiDARComponent]."
LIDAR_CAL = "[LiDARCalibrationComponent]."
COMPONENTS = ("camera_image", "camera_calibration", "lidar_box", "vehicle_pose", "lidar", "lidar_calibration")


def extrinsic_from_sensor2ego(sensor2ego: np.ndarray) -> np.ndarray:
    """OpenCV-camera sensor2ego -> Waymo camera extrinsic (Waymo camera frame -> vehicle)."""
    return np.asarray(sensor2ego, np.float64) @ np.linalg.inv(CV_TO_WAYMO)


def sensor2ego_from_extrinsic(extrinsic: np.ndarray) -> np.ndarray:
    """Waymo camera extrinsic -> OpenCV-camera sensor2ego."""
    return np.asarray(extrinsic, np.float64) @ CV_TO_WAYMO


def flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T, np.float64).reshape(16)]


def unflat(values, what: str) -> np.ndarray:
    arr = np.asarray(values, np.float64)
    if arr.size != 16:
        raise ValueError(f"{what}: expected 16 values (row-major 4x4), got {arr.size}")
    return arr.reshape(4, 4)


def _az0(extrinsic: np.ndarray) -> float:
    return float(np.arctan2(extrinsic[1, 0], extrinsic[0, 0]))


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """Laser-frame azimuth of each range-image column, ``[W]``."""
    c = np.arange(width, dtype=np.float64)
    return np.pi * (1.0 - (2.0 * c + 1.0) / width) - _az0(extrinsic)


def range_image_to_points(ri: np.ndarray, inclinations: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """``[H, W, C>=2]`` range image -> ``[P, 4]`` float32 vehicle-frame (x, y, z, intensity) of valid returns."""
    H, W = ri.shape[:2]
    incl = np.sort(np.asarray(inclinations, np.float64))[::-1]  # row 0 = top beam
    if incl.size != H:
        raise ValueError(f"range image has {H} rows but the calibration has {incl.size} beam inclinations")
    az = column_azimuths(W, extrinsic)
    rows, cols = np.nonzero(ri[:, :, 0] > 0)
    r = ri[rows, cols, 0].astype(np.float64)
    ci, si = np.cos(incl[rows]), np.sin(incl[rows])
    p = np.stack([r * ci * np.cos(az[cols]), r * ci * np.sin(az[cols]), r * si], axis=1)
    xyz = p @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    return np.concatenate([xyz, ri[rows, cols, 1:2].astype(np.float64)], axis=1).astype(np.float32)


def points_to_range_image(points: np.ndarray, inclinations: np.ndarray, width: int,
                          extrinsic: np.ndarray) -> np.ndarray:
    """Bin ``[P, 4]`` vehicle-frame points into a ``[H, W, 4]`` float32 range image (nearest return per cell)."""
    incl = np.sort(np.asarray(inclinations, np.float64))[::-1]
    H = incl.size
    ri = np.full((H, width, 4), -1.0, np.float32)
    ri[:, :, 2:] = 0.0
    if len(points) == 0:
        return ri
    inv = np.linalg.inv(extrinsic)
    p = np.asarray(points[:, :3], np.float64) @ inv[:3, :3].T + inv[:3, 3]
    rng = np.linalg.norm(p, axis=1)
    ok = rng > 1e-6
    p, rng, inten = p[ok], rng[ok], np.asarray(points[ok, 3], np.float64)
    elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    rows = np.abs(elev[:, None] - incl[None, :]).argmin(axis=1)
    az_vehicle = np.arctan2(p[:, 1], p[:, 0]) + _az0(extrinsic)
    cols = np.mod(np.rint((1.0 - az_vehicle / np.pi) * width / 2.0 - 0.5).astype(np.int64), width)
    cell = rows * width + cols
    order = np.lexsort((rng, cell))  # by cell, nearest first
    first = order[np.unique(cell[order], return_index=True)[1]]  # the nearest return of each hit cell
    ri[rows[first], cols[first], 0] = rng[first]
    ri[rows[first], cols[first], 1] = inten[first]
    return ri
