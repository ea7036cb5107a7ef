"""Write (Sample, images) streams as Waymo Open Dataset v2 parquet components (pyarrow, no TensorFlow).

Layout: ``ROOT/<training|validation>/<component>/<context>.parquet`` for the components ``camera_image``,
``camera_calibration``, ``lidar_box``, ``vehicle_pose``, ``lidar`` (TOP range image, return 1 only) and
``lidar_calibration``, with v2 column names (see :mod:`dgbev_warp.data.formats.waymo_common`). One scene = one
context (``key.segment_context_name``); a sample's ``ego2global`` is ``world_from_vehicle``.

Convention: boxes in the vehicle (= ego) frame, ``box.size.x/y/z`` = length/width/height, ``box.heading`` = yaw,
``speed.x/.y`` = ego-frame velocity; categories mapped with :data:`~dgbev_warp.data.formats.classes.SYNTH_TO_WAYMO`
(barriers/cones are not written). Camera extrinsics converted from OpenCV to Waymo's (x fwd, y left, z up) camera.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .classes import SYNTH_TO_WAYMO, WAYMO_TYPES
from .common import check_image_size, check_samples_images, encode_jpegs
from .nuscenes_writer import _split_of
from .waymo_common import (BOX, CAM_CAL, CAM_IMG, COMPONENTS, LIDAR, LIDAR_CAL, POSE, SPLIT_DIRS, TOP_LASER, K,
                           camera_enum, extrinsic_from_sensor2ego, flat, points_to_range_image)

_TYPE_IDS = {v: k for k, v in WAYMO_TYPES.items()}


def waymo_type(category: str) -> int | None:
    if category in _TYPE_IDS:
        return _TYPE_IDS[category]
    if category not in SYNTH_TO_WAYMO:
        raise ValueError(f"waymo writer: no Waymo object type for {category!r}; known: {sorted(SYNTH_TO_WAYMO)}")
    name = SYNTH_TO_WAYMO[category]
    return None if name is None else _TYPE_IDS[name]


class _Context:
    def __init__(self, name: str, split: str):
        self.name, self.split = name, split
        self.rows = {c: [] for c in COMPONENTS}
        self.calibrated: set[str] = set()
        self.last_ts = None


def _write_context(root: Path, ctx: _Context) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    for comp, rows in ctx.rows.items():
        out = root / SPLIT_DIRS[ctx.split] / comp / f"{ctx.name}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        if not rows and comp == "lidar_box":  # a context without objects: empty table, same schema
            table = pa.Table.from_pylist([_box_row({K + "segment_context_name": "", K + "frame_timestamp_micros": 0},
                                                   "", np.zeros(3), np.ones(3), 0.0, 1, 0, np.zeros(2))]).slice(0, 0)
        else:
            table = pa.Table.from_pylist(rows)
        pq.write_table(table, out)


def write_waymo(root, samples: Iterable, splits: Mapping[str, str], rig) -> Path:
    """Write ``samples`` (``(Sample, images)`` grouped by scene) under ``root``; ``splits``: scene -> train|val.

    ``rig.lidar`` provides ``sensor2ego`` [4, 4] (TOP laser -> vehicle), ``inclinations`` [H] (radians) and
    ``azimuth_steps`` (range-image width).
    """
    root = Path(root)
    lid = rig.lidar
    lidar_ext = np.asarray(lid.sensor2ego, np.float64)
    incl = np.sort(np.asarray(lid.inclinations, np.float64))
    width = int(lid.azimuth_steps)
    if incl.ndim != 1 or incl.size == 0 or width <= 0:
        raise ValueError(f"rig.lidar needs inclinations [H>0] and azimuth_steps > 0, got {incl.shape}, {width}")
    ctx: _Context | None = None
    done: set[str] = set()
    for sample, images in samples:
        split = _split_of(splits, sample.scene)
        if ctx is None or ctx.name != sample.scene:
            if sample.scene in done:
                raise ValueError(f"waymo writer: samples of scene {sample.scene!r} are not consecutive")
            if ctx is not None:
                _write_context(root, ctx)
                done.add(ctx.name)
            ctx = _Context(sample.scene, split)
        ts = int(sample.timestamp)
        if ctx.last_ts is not None and ts <= ctx.last_ts:
            raise ValueError(f"scene {sample.scene!r}: sample timestamps must increase, got {ctx.last_ts} then {ts}")
        ctx.last_ts = ts
        check_samples_images(sample, images, "waymo writer")
        _add_sample(ctx, sample, images, lidar_ext, incl, width)
    if ctx is None:
        raise ValueError("waymo writer: no samples were written")
    _write_context(root, ctx)
    return root


def _add_sample(ctx: _Context, sample, images, lidar_ext, incl, width) -> None:
    ts = int(sample.timestamp)
    key = {K + "segment_context_name": ctx.name, K + "frame_timestamp_micros": ts}
    e2g = np.asarray(sample.ego2global, np.float64)
    ctx.rows["vehicle_pose"].append({**key, POSE + "world_from_vehicle.transform": flat(e2g)})
    imgs = [np.asarray(images[cam.name]) for cam in sample.cameras]
    for cam, img in zip(sample.cameras, imgs):
        check_image_size(img, cam, f"waymo writer, sample {sample.token}")
    jpegs = encode_jpegs(imgs, [f"waymo writer, camera {cam.name}" for cam in sample.cameras])  # concurrently
    for cam, jpeg in zip(sample.cameras, jpegs):
        enum = camera_enum(cam.name)
        ctx.rows["camera_image"].append({
            **key, K + "camera_name": enum, CAM_IMG + "image": jpeg,
            CAM_IMG + "pose.transform": flat(e2g), CAM_IMG + "pose_timestamp": cam.timestamp * 1e-6,
            CAM_IMG + "camera_trigger_time": cam.timestamp * 1e-6})
        if cam.name not in ctx.calibrated:
            ctx.calibrated.add(cam.name)
            Km = np.asarray(cam.intrinsics, np.float64)
            ctx.rows["camera_calibration"].append({
                K + "segment_context_name": ctx.name, K + "camera_name": enum,
                CAM_CAL + "intrinsic.f_u": float(Km[0, 0]), CAM_CAL + "intrinsic.f_v": float(Km[1, 1]),
                CAM_CAL + "intrinsic.c_u": float(Km[0, 2]), CAM_CAL + "intrinsic.c_v": float(Km[1, 2]),
                **{CAM_CAL + f"intrinsic.{k}": 0.0 for k in ("k1", "k2", "p1", "p2", "k3")},
                CAM_CAL + "extrinsic.transform": flat(extrinsic_from_sensor2ego(cam.sensor2ego)),
                CAM_CAL + "width": int(cam.width), CAM_CAL + "height": int(cam.height),
                CAM_CAL + "rolling_shutter_direction": 0})
    if not ctx.rows["lidar_calibration"]:
        ctx.rows["lidar_calibration"].append({
            K + "segment_context_name": ctx.name, K + "laser_name": TOP_LASER,
            LIDAR_CAL + "extrinsic.transform": flat(lidar_ext), LIDAR_CAL + "beam_inclination.values": list(map(float, incl)),
            LIDAR_CAL + "beam_inclination.min": float(incl[0]), LIDAR_CAL + "beam_inclination.max": float(incl[-1])})
    ri = points_to_range_image(np.asarray(sample.lidar_points, np.float32).reshape(-1, 4), incl, width, lidar_ext)
    ctx.rows["lidar"].append({**key, K + "laser_name": TOP_LASER,
                              LIDAR + "range_image_return1.values": ri.reshape(-1).tolist(),
                              LIDAR + "range_image_return1.shape": list(ri.shape)})
    b = sample.boxes
    ids = list(b.instance_ids) if len(b.instance_ids) == len(b) else [f"{sample.token}-{i}" for i in range(len(b))]
    nlp = b.num_lidar_pts if b.num_lidar_pts is not None else np.zeros(len(b), np.int64)
    for i in range(len(b)):
        t = waymo_type(b.categories[i])
        if t is None:
            continue
        ctx.rows["lidar_box"].append(_box_row(key, ids[i], b.centers[i], b.sizes[i], b.yaws[i], t, nlp[i],
                                              b.velocities[i]))


def _box_row(key, obj_id, c, s, yaw, type_id, n_pts, vel) -> dict:
    return {**key, K + "laser_object_id": str(obj_id),
            BOX + "box.center.x": float(c[0]), BOX + "box.center.y": float(c[1]), BOX + "box.center.z": float(c[2]),
            BOX + "box.size.x": float(s[0]), BOX + "box.size.y": float(s[1]), BOX + "box.size.z": float(s[2]),
            BOX + "box.heading": float(yaw), BOX + "type": int(type_id),
            BOX + "num_lidar_points_in_box": int(n_pts), BOX + "num_top_lidar_points_in_box": int(n_pts),
            BOX + "speed.x": float(vel[0]), BOX + "speed.y": float(vel[1]), BOX + "speed.z": 0.0,
            BOX + "difficulty_level.detection": 1, BOX + "difficulty_level.tracking": 1}
