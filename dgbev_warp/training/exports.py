"""Result files in formats other tools read: strict JSON, and the nuScenes detection submission.

Convention (nuScenes detection submission, https://www.nuscenes.org/object-detection, read by the devkit's
``nuscenes.eval.common.loaders.load_prediction``)::

    {"meta": {"use_camera": true, "use_lidar": false, "use_radar": false, "use_map": false, "use_external": false},
     "results": {sample_token: [{"sample_token", "translation": [x, y, z] global, "size": [w, l, h],
                                 "rotation": [w, x, y, z] global, "velocity": [vx, vy] global,
                                 "detection_name", "detection_score", "attribute_name"}, ...]}}

Boxes go from the sample's ego frame to the global frame with the sample's ``ego2global`` (``p_global = ego2global
@ p_ego``; the heading is rotated with it, velocities by its rotation). The project's single benchmark class
``vehicle`` (the paper's) is written as nuScenes' ``car``; a class that is one of nuScenes' ten detection names is
written as itself, any other class is left out. Attributes follow :func:`dgbev_warp.eval.attributes.vehicle_attributes`
(``vehicle.moving`` above 0.2 m/s, else ``vehicle.parked``); without a velocity head velocities are written as
``[0, 0]`` (JSON has no NaN) and every vehicle is ``vehicle.parked``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

# nuScenes' detection classes (nuscenes.eval.detection.constants.DETECTION_NAMES)
NUSCENES_DETECTION_NAMES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle",
                            "bicycle", "traffic_cone", "barrier")
_VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
SUBMISSION_META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                   "use_external": False}


def finite_or_none(obj):
    """``obj`` with every NaN / infinite float (also numpy floats) replaced by ``None``, tuples as lists."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    return obj


def strict_json(obj, **kw) -> str:
    """JSON that every parser reads: non-finite numbers become ``null`` (``json.dumps`` would write bare ``NaN``)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, default=float, **kw)


def _detection_name(name: str) -> str | None:
    if name == "vehicle":
        return "car"
    return name if name in NUSCENES_DETECTION_NAMES else None


def _quat_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return [float(v) for v in (q if q[0] >= 0 else -q)]


def submission_boxes(pred: dict, ego2global: np.ndarray, token: str, class_names: list[str],
                     with_velocity: bool) -> list[dict]:
    """One sample's predictions (ego frame, :mod:`dgbev_warp.viz.io` box fields) as submission records."""
    from ..eval.attributes import MOVING_SPEED

    T = np.asarray(ego2global, np.float64).reshape(4, 4)
    R, t = T[:3, :3], T[:3, 3]
    centers = np.asarray(pred["centers"], np.float64).reshape(-1, 3)
    sizes = np.asarray(pred["sizes"], np.float64).reshape(-1, 3)
    yaws = np.asarray(pred["yaws"], np.float64).reshape(-1)
    scores = np.asarray(pred["scores"], np.float64).reshape(-1)
    labels = np.asarray(pred["labels"], np.int64).reshape(-1)
    vel = np.asarray(pred.get("velocities", np.full((len(scores), 2), np.nan)), np.float64).reshape(-1, 2)
    out = []
    for i in range(len(scores)):
        name = _detection_name(class_names[labels[i]]) if 0 <= labels[i] < len(class_names) else None
        if name is None or not math.isfinite(scores[i]):
            continue
        c, s = math.cos(yaws[i]), math.sin(yaws[i])
        box_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v_ego = vel[i] if with_velocity and np.isfinite(vel[i]).all() else np.zeros(2)
        v_glob = R[:2, :2] @ v_ego
        if name in _VEHICLES:
            attr = "vehicle.moving" if with_velocity and math.hypot(*v_ego) > MOVING_SPEED else "vehicle.parked"
        else:
            attr = ""
        out.append({"sample_token": token, "translation": [float(v) for v in R @ centers[i] + t],
                    "size": [float(sizes[i, 1]), float(sizes[i, 0]), float(sizes[i, 2])],  # (l, w, h) -> wlh
                    "rotation": _quat_wxyz(R @ box_rot), "velocity": [float(v) for v in v_glob],
                    "detection_name": name, "detection_score": float(scores[i]), "attribute_name": attr})
    return out


def write_nuscenes_submission(path, preds: list[dict], metas: list[dict], class_names: list[str],
                              with_velocity: bool = True) -> Path | None:
    """Write ``preds`` (one box dict per sample, ego frame; ``metas[i]`` holds the sample's ``sample_token`` and
    ``ego2global``) as a nuScenes detection submission (module docstring). Samples without an ``ego2global`` make
    the file impossible: then nothing is written and None returned."""
    results = {}
    for p, m in zip(preds, metas):
        e2g = m.get("ego2global")
        if e2g is None:
            return None
        token = m["sample_token"]
        results[token] = submission_boxes(p, e2g, token, class_names, with_velocity)[:500]  # the devkit's limit
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(strict_json({"meta": SUBMISSION_META, "results": results}))
    return path


def write_predictions(out, domain, p, with_velocity: bool) -> None:
    """``predictions/<rig name>.pt`` (:func:`dgbev_warp.viz.io.save_predictions`) and
    ``predictions/<rig name>_nuscenes_submission.json`` of one domain's evaluated predictions ``p``
    (:class:`dgbev_warp.pipeline.evaluate.Predictions`) in run folder ``out``."""
    from pathlib import Path

    from ..viz.io import save_predictions

    folder = Path(out) / "predictions"
    save_predictions(folder / f"{domain.label}.pt", p.preds, p.gts, p.metas, domain.class_names)
    write_nuscenes_submission(folder / f"{domain.label}_nuscenes_submission.json", p.preds, p.metas,
                              domain.class_names, with_velocity=with_velocity)
