"""Streaming writer of the nuScenes relational schema (13 JSON tables), shared by the nuScenes and Lyft writers.

Lyft Level 5 uses the same schema as nuScenes (it was released with a fork of the nuScenes devkit), so one table
builder serves both; the dataset-specific writers choose category/attribute names, file layout and file names.

Convention:
    * Sample boxes/points are ego-frame; tables store annotations in the GLOBAL frame
      (``p_global = ego2global @ p_ego``), size ``wlh``, rotation quaternion ``(w, x, y, z)``.
    * ``calibrated_sensor`` translation/rotation = sensor2ego (camera: OpenCV frame -> ego), ``camera_intrinsic`` = K.
    * LiDAR files hold float32 ``(x, y, z, intensity, ring)`` rows in the LiDAR sensor frame.
    * every sample_data gets its own ego_pose record (as in nuScenes), equal to the sample's ego2global.
    * sample_annotation ``num_lidar_pts`` = ``Boxes.num_lidar_pts`` (counted in the written LiDAR sweep when None),
      ``num_radar_pts`` = ``Boxes.num_radar_pts`` (0 when None: the synthetic world has no radar).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..sample import Sample
from .common import (check_image_size, check_samples_images, make_token, pose_to_tq, ring_index, transform_points,
                     write_jpegs, yaw_quaternion)

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")

VISIBILITY = [
    {"token": "1", "level": "v0-40", "description": "visibility of whole object is between 0 and 40%"},
    {"token": "2", "level": "v40-60", "description": "visibility of whole object is between 40 and 60%"},
    {"token": "3", "level": "v60-80", "description": "visibility of whole object is between 60 and 80%"},
    {"token": "4", "level": "v80-100", "description": "visibility of whole object is between 80 and 100%"},
]


def visibility_token(num_lidar_pts: int) -> str:
    """A plausible visibility bin from the LiDAR hit count (the synthetic world has no visibility ground truth)."""
    n = int(num_lidar_pts)
    return "1" if n == 0 else "2" if n < 5 else "3" if n < 20 else "4"


def points_in_boxes(points: np.ndarray, centers, sizes, yaws) -> np.ndarray:
    """Number of ``[P, 3]`` ego points inside each box; returns ``[M]`` int64."""
    out = np.zeros((len(centers),), np.int64)
    for i, (c, s, y) in enumerate(zip(centers, sizes, yaws)):
        d = points[:, :3] - c
        cy, sy = np.cos(y), np.sin(y)
        lx = d[:, 0] * cy + d[:, 1] * sy
        ly = -d[:, 0] * sy + d[:, 1] * cy
        out[i] = int(np.sum((np.abs(lx) <= s[0] / 2) & (np.abs(ly) <= s[1] / 2) & (np.abs(d[:, 2]) <= s[2] / 2)))
    return out


@dataclass
class SchemaLayout:
    """What differs between nuScenes and Lyft on disk."""

    dataset: str
    table_dir: Path  # where the JSON tables go
    data_root: Path  # sample_data filenames are relative to this
    image_file: Callable[[str, str, int], str]  # (scene, channel, timestamp) -> path relative to data_root
    lidar_file: Callable[[str, int], str]  # (scene, timestamp) -> path relative to data_root
    image_format: str  # sample_data.fileformat of images ("jpg" | "jpeg")
    lidar_format: str  # "pcd" | "bin"
    category_of: Callable[[str], str | None]  # synthetic category -> dataset category (None: drop the box)
    categories: list[str]  # every category written to category.json
    attributes: list[str]
    attribute_of: Callable[[str, float], list[str]]  # (dataset category, speed) -> attribute names
    location: str
    vehicle: str
    lidar_channel: str = "LIDAR_TOP"


class SchemaWriter:
    """Collects table records while writing images and LiDAR files, dumps the tables in :meth:`finish`."""

    def __init__(self, layout: SchemaLayout, lidar_sensor2ego: np.ndarray, lidar_inclinations=None):
        self.L = layout
        self.lidar_s2e = np.asarray(lidar_sensor2ego, dtype=np.float64)
        if self.lidar_s2e.shape != (4, 4):
            raise ValueError(f"rig.lidar.sensor2ego must be 4x4, got {self.lidar_s2e.shape}")
        self.incl = None if lidar_inclinations is None else np.asarray(lidar_inclinations, np.float64)
        self.t = {name: [] for name in TABLES}
        self.t["visibility"] = [dict(v) for v in VISIBILITY]
        self.t["category"] = [{"token": make_token(layout.dataset, "category", c), "name": c, "description": c}
                              for c in layout.categories]
        self.t["attribute"] = [{"token": make_token(layout.dataset, "attribute", a), "name": a, "description": a}
                               for a in layout.attributes]
        self._cat_tok = {r["name"]: r["token"] for r in self.t["category"]}
        self._att_tok = {r["name"]: r["token"] for r in self.t["attribute"]}
        self._sensors: dict[str, str] = {}
        self._calib: dict[str, dict] = {}
        self._scenes: dict[str, dict] = {}
        self._last_sd: dict[tuple[str, str], dict] = {}
        self._last_ann: dict[tuple[str, str], dict] = {}
        self._instances: dict[tuple[str, str], dict] = {}
        self.scene_splits: dict[str, str] = {}
        self._sample_index: dict[str, int] = {}

    # -- records -------------------------------------------------------------------------------------------------
    def _sensor(self, channel: str, modality: str) -> str:
        if channel not in self._sensors:
            tok = make_token(self.L.dataset, "sensor", channel)
            self._sensors[channel] = tok
            self.t["sensor"].append({"token": tok, "channel": channel, "modality": modality})
        return self._sensors[channel]

    def _calibrated(self, scene: str, channel: str, modality: str, s2e: np.ndarray, K) -> str:
        tr, rot = pose_to_tq(s2e)
        intr = [] if K is None else [[float(v) for v in row] for row in np.asarray(K, np.float64)]
        tok = make_token(self.L.dataset, "calib", scene, channel, tr, rot, intr)
        if tok not in self._calib:
            rec = {"token": tok, "sensor_token": self._sensor(channel, modality), "translation": tr, "rotation": rot,
                   "camera_intrinsic": intr}
            self._calib[tok] = rec
            self.t["calibrated_sensor"].append(rec)
        return tok

    def _scene(self, name: str, split: str) -> dict:
        if name not in self._scenes:
            log_tok = make_token(self.L.dataset, "log", name)
            self.t["log"].append({"token": log_tok, "logfile": f"synthetic-{name}", "vehicle": self.L.vehicle,
                                  "date_captured": "2023-06-18", "location": self.L.location})
            rec = {"token": make_token(self.L.dataset, "scene", name), "log_token": log_tok, "nbr_samples": 0,
                   "first_sample_token": "", "last_sample_token": "", "name": name,
                   "description": f"synthetic dgbev-warp scene ({split})"}
            self._scenes[name] = rec
            self.t["scene"].append(rec)
            self.scene_splits[name] = split
        elif self.scene_splits[name] != split:
            raise ValueError(f"scene {name!r} was assigned to split {self.scene_splits[name]!r} and to {split!r}")
        return self._scenes[name]

    def _sample_data(self, scene, sample_tok, channel, timestamp, calib_tok, ego2global, filename, fileformat,
                     width, height, key_frame=True) -> dict:
        sd_tok = make_token(self.L.dataset, "sd", sample_tok, channel)
        ep_tok = make_token(self.L.dataset, "ego_pose", sd_tok)
        tr, rot = pose_to_tq(ego2global)
        self.t["ego_pose"].append({"token": ep_tok, "timestamp": int(timestamp), "rotation": rot, "translation": tr})
        rec = {"token": sd_tok, "sample_token": sample_tok, "ego_pose_token": ep_tok, "calibrated_sensor_token": calib_tok,
               "timestamp": int(timestamp), "fileformat": fileformat, "is_key_frame": key_frame, "height": int(height),
               "width": int(width), "filename": filename, "prev": "", "next": ""}
        prev = self._last_sd.get((scene, channel))
        if prev is not None:
            prev["next"] = sd_tok
            rec["prev"] = prev["token"]
        self._last_sd[(scene, channel)] = rec
        self.t["sample_data"].append(rec)
        return rec

    # -- public --------------------------------------------------------------------------------------------------
    def add(self, sample: Sample, images: dict, split: str, scene_name: str | None = None) -> None:
        """Write one sample's files and records. ``scene_name`` renames the scene (default ``sample.scene``)."""
        L = self.L
        scene = scene_name or sample.scene
        check_samples_images(sample, images, f"{L.dataset} writer")
        srec = self._scene(scene, split)
        sample_tok = make_token(L.dataset, "sample", scene, sample.token)
        rec = {"token": sample_tok, "timestamp": int(sample.timestamp), "prev": "", "next": "",
               "scene_token": srec["token"]}
        if srec["last_sample_token"]:
            prev = self.t["sample"][self._sample_index[srec["last_sample_token"]]]
            if prev["timestamp"] >= rec["timestamp"]:
                raise ValueError(f"scene {scene!r}: sample timestamps must increase, got {prev['timestamp']} then "
                                 f"{rec['timestamp']}")
            prev["next"] = sample_tok
            rec["prev"] = prev["token"]
        else:
            srec["first_sample_token"] = sample_tok
        srec["last_sample_token"] = sample_tok
        srec["nbr_samples"] += 1
        self._sample_index[sample_tok] = len(self.t["sample"])
        self.t["sample"].append(rec)

        e2g = np.asarray(sample.ego2global, np.float64)
        # cameras
        fnames = [L.image_file(scene, cam.name, int(cam.timestamp)) for cam in sample.cameras]
        jpegs = []
        for cam, fname in zip(sample.cameras, fnames):
            img = np.asarray(images[cam.name])
            check_image_size(img, cam, f"{L.dataset} writer, sample {sample.token}")
            jpegs.append((L.data_root / fname, img, f"{L.dataset} writer, camera {cam.name}"))
        write_jpegs(jpegs)  # the sample's cameras encoded concurrently
        for cam, fname in zip(sample.cameras, fnames):
            calib = self._calibrated(scene, cam.name, "camera", cam.sensor2ego, cam.intrinsics)
            self._sample_data(scene, sample_tok, cam.name, cam.timestamp, calib, e2g, fname, L.image_format,
                              cam.width, cam.height)
        # lidar
        pts = np.asarray(sample.lidar_points, np.float32).reshape(-1, 4)
        p_sensor = transform_points(np.linalg.inv(self.lidar_s2e), pts[:, :3].astype(np.float64))
        ring = ring_index(p_sensor, self.incl) if self.incl is not None else np.zeros((len(pts),), np.int64)
        data = np.concatenate([p_sensor, pts[:, 3:4], ring[:, None]], axis=1).astype(np.float32)
        fname = L.lidar_file(scene, int(sample.timestamp))
        (L.data_root / fname).parent.mkdir(parents=True, exist_ok=True)
        data.tofile(str(L.data_root / fname))
        calib = self._calibrated(scene, L.lidar_channel, "lidar", self.lidar_s2e, None)
        self._sample_data(scene, sample_tok, L.lidar_channel, sample.timestamp, calib, e2g, fname, L.lidar_format, 0, 0)
        # annotations
        self._add_boxes(sample, scene, sample_tok, e2g, pts)

    def _add_boxes(self, sample, scene, sample_tok, e2g, pts):
        b = sample.boxes
        n = len(b)
        if n == 0:
            return
        nlp = (np.asarray(b.num_lidar_pts, np.int64) if b.num_lidar_pts is not None
               else points_in_boxes(pts[:, :3].astype(np.float64), b.centers, b.sizes, b.yaws))
        nrp = np.asarray(b.num_radar_pts, np.int64) if b.num_radar_pts is not None else np.zeros(n, np.int64)
        ids = list(b.instance_ids) if len(b.instance_ids) == n else [f"{sample.token}-{i}" for i in range(n)]
        R = e2g[:3, :3]
        for i in range(n):
            cat = self.L.category_of(b.categories[i])
            if cat is None:
                continue
            if cat not in self._cat_tok:
                raise ValueError(f"{self.L.dataset} writer: category {cat!r} (from {b.categories[i]!r}) is not in the "
                                 f"category table {sorted(self._cat_tok)}")
            center = transform_points(e2g, np.asarray(b.centers[i], np.float64)[None])[0]
            q = _rotation_quaternion(R) * yaw_quaternion(b.yaws[i])
            l, w, h = (float(v) for v in b.sizes[i])
            vel = np.asarray(b.velocities[i], np.float64)
            speed = float(np.hypot(*vel)) if np.all(np.isfinite(vel)) else 0.0
            key = (scene, str(ids[i]))
            inst = self._instances.get(key)
            ann_tok = make_token(self.L.dataset, "ann", sample_tok, ids[i], i)
            if inst is None:
                inst = {"token": make_token(self.L.dataset, "instance", scene, ids[i]),
                        "category_token": self._cat_tok[cat], "nbr_annotations": 0,
                        "first_annotation_token": ann_tok, "last_annotation_token": ""}
                self._instances[key] = inst
                self.t["instance"].append(inst)
            inst["nbr_annotations"] += 1
            inst["last_annotation_token"] = ann_tok
            rec = {"token": ann_tok, "sample_token": sample_tok, "instance_token": inst["token"],
                   "visibility_token": visibility_token(nlp[i]),
                   "attribute_tokens": [self._att_tok[a] for a in self.L.attribute_of(cat, speed)],
                   "translation": [float(v) for v in center], "size": [w, l, h],
                   "rotation": [float(v) for v in q.normalised.elements], "prev": "", "next": "",
                   "num_lidar_pts": int(nlp[i]), "num_radar_pts": int(nrp[i])}
            prev = self._last_ann.get(key)
            if prev is not None:
                prev["next"] = ann_tok
                rec["prev"] = prev["token"]
            self._last_ann[key] = rec
            self.t["sample_annotation"].append(rec)

    def finish(self) -> None:
        """Dump the 13 tables and the (blank) map raster the devkits require."""
        import cv2

        L = self.L
        if not self.t["sample"]:
            raise ValueError(f"{L.dataset} writer: no samples were written")
        map_tok = make_token(L.dataset, "map", L.location)
        map_file = f"maps/{map_tok}.png"
        (L.data_root / "maps").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(L.data_root / map_file), np.zeros((8, 8), np.uint8))
        self.t["map"] = [{"token": map_tok, "log_tokens": [r["token"] for r in self.t["log"]],
                          "category": "semantic_prior", "filename": map_file}]
        L.table_dir.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            with open(L.table_dir / f"{name}.json", "w") as f:
                json.dump(self.t[name], f, indent=0)


def _rotation_quaternion(R: np.ndarray):
    from pyquaternion import Quaternion

    return Quaternion(matrix=R, rtol=1e-6, atol=1e-6)
