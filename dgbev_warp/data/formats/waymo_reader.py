"""Waymo Open Dataset v2 reader (parquet components via pyarrow, no TensorFlow).

Reads ``ROOT/<training|validation|testing or the split name>/<component>/<context>.parquet``. One sample = one
``(context, frame_timestamp_micros)`` of ``vehicle_pose``. Camera images are stored inside ``camera_image``; the
reader copies each sample's JPEG bytes (undecoded) to ``image_cache`` so that ``CameraFrame.image_path`` is a file;
``CameraFrame.source`` names the parquet file, frame and camera the bytes came from (for error messages).

Convention: see :mod:`dgbev_warp.data.formats.waymo_common` (camera frame conversion, range image layout).
Boxes: vehicle frame = ego frame; ``(l, w, h)`` = ``box.size.x/y/z``; yaw = ``box.heading``; velocity =
``speed.x/.y`` when the columns exist, else NaN; ``num_lidar_pts`` = ``num_lidar_points_in_box`` (-1 when
absent), ``num_radar_pts`` None (Waymo has no radar, so the evaluation's point filter is LiDAR-only). LiDAR: TOP
laser, return 1, converted to ego points with the ``lidar_calibration`` of the context. Categories are Waymo type
names (``TYPE_VEHICLE`` ...).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

from ..sample import Boxes, CameraFrame, Sample
from .classes import WAYMO_TYPES, get_class_map
from .common import camera_matrix
from .waymo_common import (BOX, CAM_CAL, CAM_IMG, CAMERA_NAMES, LIDAR, LIDAR_CAL, POSE, SPLIT_DIRS, TOP_LASER, K,
                           range_image_to_points, sensor2ego_from_extrinsic, unflat)

REQUIRED = ("camera_image", "camera_calibration", "vehicle_pose", "lidar", "lidar_calibration")


def find_waymo_split_dir(root: Path, split: str) -> Path:
    for name in (SPLIT_DIRS.get(split, split), split):
        d = Path(root) / name
        if any((d / "camera_image").glob("*.parquet")):
            return d
    raise ValueError(f"Waymo root {root}: no {SPLIT_DIRS.get(split, split)}/camera_image/*.parquet "
                     f"(nor {split}/camera_image/*.parquet) found for split {split!r}")


def _read(path: Path, columns=None, filters=None):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns, filters=filters)
    except (OSError, ValueError, KeyError) as e:  # pyarrow raises ArrowInvalid (a ValueError) on bad files/columns
        raise ValueError(f"Waymo component file {path} could not be read: {e}") from e


def _col(table, name: str, path: Path) -> list:
    if name not in table.column_names:
        raise ValueError(f"Waymo component file {path}: column {name!r} is missing")
    return table.column(name).to_pylist()


class WaymoReader:
    dataset = "waymo"
    has_attributes = False  # Waymo boxes carry no attribute labels

    def __init__(self, root, split: str = "train", classes="vehicle", image_cache=None):
        self.root = Path(root)
        self.split = split
        self.split_dir = find_waymo_split_dir(self.root, split)
        self.class_map = get_class_map(classes, "waymo")
        self.contexts = sorted(p.stem for p in (self.split_dir / "camera_image").glob("*.parquet"))
        for ctx in self.contexts:
            for comp in REQUIRED:
                if not self._path(comp, ctx).is_file():
                    raise FileNotFoundError(f"Waymo root {self.root}: component file {self._path(comp, ctx)} is missing")
        if image_cache is None:
            if os.access(self.split_dir, os.W_OK):
                image_cache = self.split_dir / "_dgbev_image_cache"
            else:
                tag = hashlib.md5(str(self.split_dir.resolve()).encode()).hexdigest()[:12]
                image_cache = Path(tempfile.gettempdir()) / f"dgbev_waymo_{tag}"
        self.image_cache = Path(image_cache)
        self._index: list[tuple[str, int]] = []
        self._frames: dict[str, list[int]] = {}
        for ctx in self.contexts:
            p = self._path("vehicle_pose", ctx)
            ts = sorted(int(t) for t in _col(_read(p, [K + "frame_timestamp_micros"]), K + "frame_timestamp_micros", p))
            self._frames[ctx] = ts
            self._index += [(ctx, t) for t in ts]
        self._ctx_cache: tuple[str, dict] | None = None
        cal = self._context(self.contexts[0])["cameras"] if self.contexts else {}
        self.camera_names = [CAMERA_NAMES[e] for e in sorted(cal)]

    @property
    def classes(self) -> list[str]:
        return list(self.class_map.classes)

    def _path(self, comp: str, ctx: str) -> Path:
        return self.split_dir / comp / f"{ctx}.parquet"

    def __len__(self) -> int:
        return len(self._index)

    def _context(self, ctx: str) -> dict:
        """Calibrations, poses and boxes of one context (cached for the last context used)."""
        if self._ctx_cache is not None and self._ctx_cache[0] == ctx:
            return self._ctx_cache[1]
        p = self._path("camera_calibration", ctx)
        t = _read(p).to_pylist()
        cameras = {}
        for r in t:
            enum = r[K + "camera_name"]
            Km = camera_matrix([[r[CAM_CAL + "intrinsic.f_u"], 0.0, r[CAM_CAL + "intrinsic.c_u"]],
                                [0.0, r[CAM_CAL + "intrinsic.f_v"], r[CAM_CAL + "intrinsic.c_v"]], [0.0, 0.0, 1.0]],
                               f"waymo context {ctx} camera {CAMERA_NAMES.get(enum, enum)}: {p}")
            s2e = sensor2ego_from_extrinsic(unflat(r[CAM_CAL + "extrinsic.transform"], f"{p} extrinsic.transform"))
            cameras[int(r[K + "camera_name"])] = (Km, s2e, int(r[CAM_CAL + "width"]), int(r[CAM_CAL + "height"]))
        p = self._path("lidar_calibration", ctx)
        lidar = {int(r[K + "laser_name"]): (unflat(r[LIDAR_CAL + "extrinsic.transform"], f"{p} extrinsic.transform"),
                                            np.asarray(r[LIDAR_CAL + "beam_inclination.values"], np.float64))
                 for r in _read(p).to_pylist()}
        p = self._path("vehicle_pose", ctx)
        poses = {int(r[K + "frame_timestamp_micros"]): unflat(r[POSE + "world_from_vehicle.transform"], str(p))
                 for r in _read(p).to_pylist()}
        boxes: dict[int, list] = {}
        p = self._path("lidar_box", ctx)
        if p.is_file():
            for r in _read(p).to_pylist():
                boxes.setdefault(int(r[K + "frame_timestamp_micros"]), []).append(r)
        info = {"cameras": cameras, "lidar": lidar, "poses": poses, "boxes": boxes}
        self._ctx_cache = (ctx, info)
        return info

    def __getitem__(self, i) -> Sample:
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"waymo reader index must be an int, got {type(i).__name__}")
        n = len(self._index)
        if not -n <= i < n:
            raise IndexError(f"waymo reader index {i} out of range for {n} samples")
        ctx, ts = self._index[int(i)]
        info = self._context(ctx)
        frames = self._frames[ctx]
        k = frames.index(ts)
        return Sample(token=f"{ctx}_{ts}", scene=ctx, timestamp=ts, cameras=self._cameras(ctx, ts, info),
                      ego2global=info["poses"][ts], boxes=self._boxes(info["boxes"].get(ts, [])),
                      lidar_points=self._lidar(ctx, ts, info),
                      prev=f"{ctx}_{frames[k - 1]}" if k > 0 else "",
                      next=f"{ctx}_{frames[k + 1]}" if k + 1 < len(frames) else "", dataset="waymo")

    def _cameras(self, ctx: str, ts: int, info: dict) -> list[CameraFrame]:
        p = self._path("camera_image", ctx)
        rows = _read(p, [K + "camera_name", CAM_IMG + "image"], [(K + "frame_timestamp_micros", "==", ts)]).to_pylist()
        out = []
        for r in sorted(rows, key=lambda r: r[K + "camera_name"]):
            enum = int(r[K + "camera_name"])
            if enum not in info["cameras"]:
                raise ValueError(f"{p}: camera {enum} at {ts} has no row in camera_calibration/{ctx}.parquet")
            Km, s2e, w, h = info["cameras"][enum]
            name = CAMERA_NAMES.get(enum, str(enum))
            path = self.image_cache / ctx / f"{ts}_{name}.jpg"
            data = r[CAM_IMG + "image"]
            if not (path.is_file() and path.stat().st_size == len(data)):
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp{os.getpid()}")
                tmp.write_bytes(data)
                tmp.replace(path)
            out.append(CameraFrame(name, path, Km.copy(), s2e.copy(), ts, w, h,
                                   source=f"{p}, frame {ts}, camera {name}"))
        return out

    def _lidar(self, ctx: str, ts: int, info: dict) -> np.ndarray:
        if TOP_LASER not in info["lidar"]:
            return np.zeros((0, 4), np.float32)
        ext, incl = info["lidar"][TOP_LASER]
        p = self._path("lidar", ctx)
        cols = [K + "laser_name", LIDAR + "range_image_return1.values", LIDAR + "range_image_return1.shape"]
        rows = _read(p, cols, [(K + "frame_timestamp_micros", "==", ts)]).to_pylist()
        rows = [r for r in rows if int(r[K + "laser_name"]) == TOP_LASER]
        if not rows:
            return np.zeros((0, 4), np.float32)
        shape = [int(v) for v in rows[0][cols[2]]]
        vals = np.asarray(rows[0][cols[1]], np.float32)
        if len(shape) != 3 or vals.size != int(np.prod(shape)):
            raise ValueError(f"{p}: range image at {ts} has shape {shape} but {vals.size} values")
        return range_image_to_points(vals.reshape(shape), incl, ext)

    def _boxes(self, rows: list) -> Boxes:
        if not rows:
            return Boxes.empty()

        def get(name, default=np.nan):
            return [r.get(BOX + name, default) if r.get(BOX + name) is not None else default for r in rows]

        cats = [WAYMO_TYPES.get(int(t), "TYPE_UNKNOWN") for t in get("type", 0)]
        return Boxes(
            centers=np.stack([get("box.center.x"), get("box.center.y"), get("box.center.z")], 1).astype(np.float64),
            sizes=np.stack([get("box.size.x"), get("box.size.y"), get("box.size.z")], 1).astype(np.float64),
            yaws=np.asarray(get("box.heading"), np.float64),
            velocities=np.stack([get("speed.x"), get("speed.y")], 1).astype(np.float64),
            categories=cats, labels=self.class_map.labels(cats),
            instance_ids=[str(r[K + "laser_object_id"]) for r in rows],
            num_lidar_pts=np.asarray(get("num_lidar_points_in_box", -1), np.int64))
