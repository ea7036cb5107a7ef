"""Validation of per-sample box dicts and their conversion to nuscenes-devkit ``DetectionBox`` / ``EvalBoxes``.

Convention:
    * all boxes are in the EGO frame of their sample (x forward, y left, z up, metres; see docs/conventions.md);
    * ``centers`` are geometric box centres ``(x, y, z)``; ``sizes`` are ``(l, w, h)`` with ``l`` along the heading;
      ``yaws`` are radians about +z measured from +x (counter-clockwise seen from above);
    * ``velocities`` are ``(vx, vy)`` in m/s, NaN when unknown.

The devkit stores sizes as ``(w, l, h)`` and orientation as a unit quaternion ``(w, x, y, z)``; a yaw ``θ`` about +z is
the quaternion ``(cos θ/2, 0, 0, sin θ/2)`` (``nuscenes.eval.common.utils.quaternion_yaw`` maps it back to ``θ``).
Because the devkit only measures xy centre distance, yaw differences, aligned-box scale IoU and velocity differences,
evaluating in the ego frame gives the devkit's global-frame numbers whenever ``ego2global`` rotates about z only
(nuScenes, Lyft, Waymo ego poses are level to within a fraction of a degree).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

PRED_KEYS = ("centers", "sizes", "yaws", "scores", "labels")
GT_KEYS = ("centers", "sizes", "yaws", "labels")


def _to_numpy(value, what: str) -> np.ndarray:
    """Tensor / array / nested list → float64 or int64 numpy array (detached, on cpu)."""
    try:
        import torch

        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
    except ImportError:  # pragma: no cover - torch is a hard dependency of the package
        pass
    try:
        arr = np.asarray(value)
    except Exception as exc:  # noqa: BLE001 - re-raised with the argument's name
        raise TypeError(f"{what} must be an array-like (tensor, numpy array or list), got {type(value).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{what} must hold numbers, got dtype {arr.dtype}")
    return arr


def _field(d: dict, key: str, shape_tail: tuple, where: str, n: int | None, finite: bool = True) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{where}: missing key {key!r}")
    arr = _to_numpy(d[key], f"{where}[{key!r}]").astype(np.float64)
    if arr.size == 0 and arr.ndim < 1 + len(shape_tail):  # tolerate [] / torch.empty(0) for an empty set
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        expected = "[K" + "".join(f", {s}" for s in shape_tail) + "]"
        raise ValueError(f"{where}[{key!r}] must have shape {expected}, got {list(arr.shape)}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{where}[{key!r}] has {arr.shape[0]} rows but 'centers' has {n}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}[{key!r}] must be finite (no NaN/inf)")
    return arr


def _labels(d: dict, where: str, n: int, num_classes: int, allow_ignore: bool) -> np.ndarray:
    if "labels" not in d:
        raise ValueError(f"{where}: missing key 'labels'")
    raw = _to_numpy(d["labels"], f"{where}['labels']")
    if raw.size == 0:
        raw = raw.reshape(0)
    if raw.ndim != 1 or raw.shape[0] != n:
        raise ValueError(f"{where}['labels'] must have shape [{n}], got {list(raw.shape)}")
    if raw.size and not np.all(np.equal(np.mod(raw, 1), 0)):
        raise ValueError(f"{where}['labels'] must be integers")
    labels = raw.astype(np.int64)
    lo = -1 if allow_ignore else 0
    if labels.size and (labels.min() < lo or labels.max() >= num_classes):
        allowed = f"-1 (ignored) or 0..{num_classes - 1}" if allow_ignore else f"0..{num_classes - 1}"
        raise ValueError(f"{where}['labels'] must be {allowed} for {num_classes} class names, "
                         f"got values in [{labels.min()}, {labels.max()}]")
    return labels


def _attributes(d: dict, where: str, n: int) -> list[str]:
    if "attributes" not in d:
        raise ValueError(f"{where}: missing key 'attributes' (a list of attribute names; EvalConfig.with_attributes is on)")
    attrs = list(d["attributes"])
    if len(attrs) != n or not all(isinstance(a, str) for a in attrs):
        raise ValueError(f"{where}['attributes'] must be a list of {n} strings ('' = no attribute)")
    return attrs


def normalize_boxes(d: dict, where: str, num_classes: int, is_gt: bool, with_velocity: bool,
                    with_attributes: bool) -> dict:
    """Validate one sample's box dict and return numpy copies.

    Returns dict(sample_token, centers [K,3], sizes [K,3] (l,w,h), yaws [K], velocities [K,2], labels [K] int64,
    scores [K] (predictions; GT gets -1), num_lidar_pts [K] int64 (-1 = unknown), num_radar_pts [K] int64 (0 when
    not given), num_pts [K] int64 (the devkit's ``num_lidar_pts + num_radar_pts``, -1 where LiDAR is unknown; the
    point filter drops GT with ``num_pts == 0``), attributes list[str]).
    """
    if not isinstance(d, dict):
        raise TypeError(f"{where} must be a dict, got {type(d).__name__}")
    token = d.get("sample_token")
    if not isinstance(token, str) or not token:
        raise ValueError(f"{where}['sample_token'] must be a non-empty string, got {token!r}")
    where = f"{where} (sample {token!r})"
    centers = _field(d, "centers", (3,), where, None)
    n = centers.shape[0]
    sizes = _field(d, "sizes", (3,), where, n)
    if n and not np.all(sizes > 0):
        raise ValueError(f"{where}['sizes'] must be > 0 (l, w, h in metres)")
    yaws = _field(d, "yaws", (), where, n)
    labels = _labels(d, where, n, num_classes, allow_ignore=is_gt)
    if with_velocity:
        velocities = _field(d, "velocities", (2,), where, n, finite=False)  # NaN = unknown, like the devkit
    elif "velocities" in d:
        velocities = _field(d, "velocities", (2,), where, n, finite=False)
    else:
        velocities = np.full((n, 2), np.nan)
    if is_gt:
        scores = np.full((n,), -1.0)
    else:
        scores = _field(d, "scores", (), where, n)
    lidar = _point_counts(d, "num_lidar_pts", where, n, -1) if is_gt else None
    radar = _point_counts(d, "num_radar_pts", where, n, 0) if is_gt else None
    lidar = np.full((n,), -1, np.int64) if lidar is None else lidar  # the devkit's "unknown": never filtered
    radar = np.zeros((n,), np.int64) if radar is None else radar
    # the devkit's DetectionBox.num_pts = num_lidar_pts + num_radar_pts; unknown (-1) where LiDAR is unknown
    num_pts = np.where(lidar < 0, -1, lidar + radar)
    attributes = _attributes(d, where, n) if with_attributes else [""] * n
    return dict(sample_token=token, centers=centers, sizes=sizes, yaws=yaws, velocities=velocities, labels=labels,
                scores=scores, num_lidar_pts=lidar, num_radar_pts=radar, num_pts=num_pts, attributes=attributes)


def _point_counts(d: dict, key: str, where: str, n: int, lowest: int) -> np.ndarray | None:
    """``d[key]`` as ``[n]`` int64 point counts >= ``lowest`` (-1 = unknown where allowed), None when absent."""
    if d.get(key) is None:
        return None
    pts = _to_numpy(d[key], f"{where}[{key!r}]").reshape(-1)
    if pts.shape[0] != n:
        raise ValueError(f"{where}[{key!r}] must have shape [{n}], got {list(pts.shape)}")
    if pts.size and not (np.all(np.isfinite(pts)) and np.all(pts >= lowest) and np.all(pts == np.round(pts))):
        raise ValueError(f"{where}[{key!r}] must be integer point counts >= 0" + (" (or -1 = unknown)" if lowest < 0
                                                                                  else ""))
    return pts.astype(np.int64)


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Rotation by ``yaw`` about +z as a ``(w, x, y, z)`` quaternion (pyquaternion / devkit order)."""
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def lwh_to_wlh(size_lwh: Sequence[float]) -> tuple[float, float, float]:
    """Our ``(l, w, h)`` → the devkit's ``(w, l, h)``."""
    return (float(size_lwh[1]), float(size_lwh[0]), float(size_lwh[2]))


def to_detection_box(sample_token: str, center, size_lwh, yaw: float, velocity, detection_name: str,
                     score: float = -1.0, attribute_name: str = "", num_pts: int = -1):
    """One ego-frame box as a devkit ``DetectionBox``.

    Convention: ego frame; ``ego_translation`` is the centre itself (the devkit's box-minus-ego-position), so the
    devkit's ``ego_dist`` is the xy distance from the ego origin.
    """
    from nuscenes.eval.detection.data_classes import DetectionBox

    c = (float(center[0]), float(center[1]), float(center[2]))
    return DetectionBox(sample_token=sample_token, translation=c, size=lwh_to_wlh(size_lwh),
                        rotation=yaw_to_quaternion(float(yaw)), velocity=(float(velocity[0]), float(velocity[1])),
                        ego_translation=c, num_pts=int(num_pts), detection_name=detection_name,
                        detection_score=float(score), attribute_name=attribute_name)


def in_range(centers: np.ndarray, max_range: float) -> np.ndarray:
    """Mask of boxes whose centre is strictly closer than ``max_range`` to the ego origin in xy (devkit rule)."""
    return np.hypot(centers[:, 0], centers[:, 1]) < max_range


def class_eval_boxes(samples: list[dict], class_index: int, detection_name: str, max_range: float,
                     attribute_map: dict[str, str], is_gt: bool):
    """``EvalBoxes`` of one class over all samples, range- and point-filtered like ``filter_eval_boxes``.

    Every sample token is registered (possibly with no boxes), as the devkit's ``load_gt`` does.
    Returns (EvalBoxes, counts dict(total, out_of_range, no_points, kept)).
    """
    from nuscenes.eval.common.data_classes import EvalBoxes

    boxes = EvalBoxes()
    counts = dict(total=0, out_of_range=0, no_points=0, kept=0)
    for s in samples:
        sel = s["labels"] == class_index
        counts["total"] += int(sel.sum())
        rng = in_range(s["centers"], max_range)
        counts["out_of_range"] += int((sel & ~rng).sum())
        pts_ok = s["num_pts"] != 0  # filter_eval_boxes: num_lidar_pts + num_radar_pts == 0 is dropped
        counts["no_points"] += int((sel & rng & ~pts_ok).sum())
        keep = np.nonzero(sel & rng & pts_ok)[0]
        counts["kept"] += int(keep.size)
        boxes.add_boxes(s["sample_token"], [
            to_detection_box(s["sample_token"], s["centers"][i], s["sizes"][i], s["yaws"][i], s["velocities"][i],
                             detection_name, score=float(s["scores"][i]) if not is_gt else -1.0,
                             attribute_name=attribute_map.get(s["attributes"][i], ""),
                             num_pts=int(s["num_pts"][i]))
            for i in keep
        ])
    return boxes, counts
