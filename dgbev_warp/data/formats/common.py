"""Helpers shared by the dataset writers and readers: tokens, pose conversions, JPEG output, LiDAR ring index.

Convention:
    * a pose matrix ``T`` (4x4) maps child-frame coordinates to parent-frame coordinates: ``p_parent = T @ p_child``
      (``sensor2ego``, ``ego2global``).
    * quaternions are ``(w, x, y, z)`` as nuScenes/Lyft (and pyquaternion) store them.
    * box yaw is about +z from +x, counter-clockwise seen from above; size ``(l, w, h)``; nuScenes/Lyft store
      ``wlh`` = ``(w, l, h)``.
"""
from __future__ import annotations

import hashlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

JPEG_QUALITY = 95


def make_token(*parts) -> str:
    """Deterministic 32-hex token (nuScenes-style) from any printable parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def pose_to_tq(T: np.ndarray) -> tuple[list[float], list[float]]:
    """4x4 pose -> (translation [3], rotation quaternion [w, x, y, z]) as plain float lists."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be a 4x4 matrix, got shape {T.shape}")
    q = Quaternion(matrix=T[:3, :3], rtol=1e-6, atol=1e-6)
    return [float(v) for v in T[:3, 3]], [float(v) for v in q.elements]


def tq_to_pose(translation, rotation, what: str = "pose") -> np.ndarray:
    """(translation [3], quaternion [w, x, y, z]) -> 4x4 pose.

    Raises ``ValueError`` starting with ``what`` for anything but 3 finite numbers and a finite quaternion of unit
    norm (to within 1 %: a zero or badly scaled quaternion is corrupt data, not a rotation)."""
    t = _floats(translation, 3, f"{what}: translation")
    q = _floats(rotation, 4, f"{what}: rotation quaternion [w, x, y, z]")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-2:
        raise ValueError(f"{what}: rotation quaternion [w, x, y, z] must have unit norm, got {q.tolist()} "
                         f"(norm {norm:.6g})")
    T = np.eye(4)
    T[:3, :3] = Quaternion(q).rotation_matrix  # (normalised by pyquaternion)
    T[:3, 3] = t
    return T


def _floats(values, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {values!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{what} must be {n} numbers, got {values!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def camera_matrix(values, what: str) -> np.ndarray:
    """A camera intrinsic matrix from a dataset table: ``[3, 3]`` float64, finite, invertible with a finite inverse.
    Raises ``ValueError`` starting with ``what`` (which names the sample, camera and file) otherwise."""
    if values is None:
        raise ValueError(f"{what}: camera_intrinsic is missing (expected a 3x3 matrix)")
    try:
        K = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: camera_intrinsic must be a 3x3 matrix of numbers, got {values!r}") from None
    if K.shape != (3, 3):
        raise ValueError(f"{what}: camera_intrinsic must be a 3x3 matrix, got shape {list(K.shape)}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{what}: camera_intrinsic must be finite, got {K.tolist()}")
    with np.errstate(all="ignore"):  # singular: |det| <= 1e-12 * |row 0| |row 1| |row 2| (Hadamard's bound)
        ok = abs(np.linalg.det(K)) > 1e-12 * np.prod(np.linalg.norm(K, axis=1))
        ok = ok and bool(np.all(np.isfinite(np.linalg.inv(K))))
    if not ok:
        raise ValueError(f"{what}: camera_intrinsic must be invertible, got the singular matrix {K.tolist()}")
    with np.errstate(all="ignore"):  # training runs in float32: its determinant and inverse must fit there too
        k32 = K.astype(np.float32)
        fits = bool(np.isfinite(np.linalg.det(k32))) and bool(np.all(np.isfinite(np.linalg.inv(k32))))
    if not fits:
        raise ValueError(f"{what}: camera_intrinsic {K.tolist()} is out of float32's range (the training precision): "
                         "its determinant or inverse overflows")
    return K


def yaw_quaternion(yaw: float) -> Quaternion:
    return Quaternion(axis=[0.0, 0.0, 1.0], radians=float(yaw))


def quaternion_yaw(q: Quaternion) -> float:
    """Yaw (about +z, from +x) of the rotated +x axis; exact for pure-z rotations."""
    v = q.rotation_matrix[:, 0]
    return float(np.arctan2(v[1], v[0]))


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to ``[P, 3]`` points."""
    return pts @ T[:3, :3].T + T[:3, 3]


def encode_jpeg(image: np.ndarray, what: str) -> bytes:
    """JPEG (quality 95, cv2) bytes of an ``[H, W, 3]`` uint8 RGB image; ``what`` names it in errors."""
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{what}: image must be [H, W, 3] uint8 RGB, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"{what}: JPEG encoding failed")
    return buf.tobytes()


_JPEG_POOL: list = []  # [ThreadPoolExecutor] once created
_JPEG_POOL_LOCK = threading.Lock()


def encode_jpegs(images: list, whats: list[str]) -> list[bytes]:
    """:func:`encode_jpeg` of each image, several at a time (cv2 releases the GIL while it encodes): the JPEG
    encoding of a sample's cameras was the largest part of the synthetic-data writers' time on the GPU machine."""
    if len(images) <= 1 or (os.cpu_count() or 1) == 1:
        return [encode_jpeg(im, w) for im, w in zip(images, whats)]
    with _JPEG_POOL_LOCK:
        if not _JPEG_POOL:
            _JPEG_POOL.append(ThreadPoolExecutor(min(8, os.cpu_count() or 1), thread_name_prefix="dgbev_warp_jpeg"))
        pool = _JPEG_POOL[0]
    return list(pool.map(encode_jpeg, images, whats))


def write_jpegs(items: list[tuple[Path, np.ndarray, str]]) -> None:
    """Write each ``(path, image, what)`` as a JPEG file (:func:`encode_jpeg`), encoding several at a time."""
    data = encode_jpegs([im for _, im, _ in items], [w for _, _, w in items])
    for (path, _, _), buf in zip(items, data):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(buf)


def check_image_size(image: np.ndarray, cam, what: str) -> None:
    if image.shape[0] != cam.height or image.shape[1] != cam.width:
        raise ValueError(f"{what}: image is {image.shape[1]}x{image.shape[0]} but camera {cam.name} says "
                         f"{cam.width}x{cam.height}")


def ring_index(points_sensor: np.ndarray, inclinations: np.ndarray) -> np.ndarray:
    """Nearest beam (ring) index of each ``[P, 3]`` sensor-frame point, given beam inclinations (radians)."""
    incl = np.asarray(inclinations, dtype=np.float64).reshape(-1)
    if points_sensor.shape[0] == 0 or incl.size == 0:
        return np.zeros((points_sensor.shape[0],), np.int64)
    r_xy = np.hypot(points_sensor[:, 0], points_sensor[:, 1])
    elev = np.arctan2(points_sensor[:, 2], r_xy)
    return np.abs(elev[:, None] - incl[None, :]).argmin(axis=1)


def check_samples_images(sample, images: dict, what: str) -> None:
    names = [c.name for c in sample.cameras]
    missing = [n for n in names if n not in images]
    if missing:
        raise ValueError(f"{what}: sample {sample.token} has no image for cameras {missing}")
