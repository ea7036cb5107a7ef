"""Sequence-like reader over a nuScenes-schema database (nuscenes-devkit ``NuScenes`` or lyft-dataset-sdk
``LyftDataset``), producing :class:`~dgbev_warp.data.sample.Sample` objects.

Convention:
    * the sample's ego frame is the ego pose of its LiDAR (``LIDAR_TOP``) sample_data, as in nuScenes; camera
      ``sensor2ego`` maps the camera (OpenCV) frame into THAT ego frame:
      ``inv(ego2global_lidar) @ ego2global_cam @ cam2ego_cam`` (identical to the calibrated sensor when both ego
      poses coincide, as in the synthetic data).
    * boxes: devkit ``Box`` in the global frame -> ego frame; size ``(l, w, h)`` from ``wlh``; yaw of the box's
      rotated +x axis about +z; velocity = devkit ``box_velocity`` (global, from prev/next annotations) rotated into
      ego axes, ``(vx, vy)``, NaN when it cannot be estimated.
    * point counts: ``num_lidar_pts`` and ``num_radar_pts`` of each sample_annotation (both schemas have them; the
      devkit's evaluation keeps a GT box iff their sum is > 0). A missing ``num_lidar_pts`` reads as -1 (unknown), a
      missing ``num_radar_pts`` as 0.
    * ``lidar_points`` [P, 4] float32 ego-frame ``(x, y, z, intensity)``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
from pyquaternion import Quaternion

from ..sample import Boxes, CameraFrame, Sample
from .classes import ClassMap
from .common import camera_matrix, quaternion_yaw, tq_to_pose

CAMERA_ORDER = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
                "CAM_FRONT_ZOOMED"]


def open_devkit_db(factory: Callable[[], object], table_dir: Path, what: str):
    """``factory()``: the devkit's database (``NuScenes`` / ``LyftDataset``), which parses every ``*.json`` table of
    ``table_dir``. A table that is not valid JSON (e.g. truncated) is a ``ValueError`` naming its file (the devkit's
    own error names none); ``what`` names the dataset root in the message."""
    try:
        return factory()
    except json.JSONDecodeError as exc:
        tables = sorted(Path(table_dir).glob("*.json"))
        for path in tables:  # the document the devkit failed on is one table's whole text
            try:
                if path.read_text() == exc.doc:
                    raise ValueError(f"{what}: table file {path} is not valid JSON ({exc})") from None
            except (OSError, UnicodeDecodeError):
                continue
        for path in tables:
            try:
                json.loads(path.read_text())
            except (ValueError, OSError) as e:
                raise ValueError(f"{what}: table file {path} is not valid JSON ({e})") from None
        raise ValueError(f"{what}: a table file in {table_dir} is not valid JSON ({exc})") from None


class SchemaReader:
    dataset = ""
    has_attributes = True  # sample_annotation.attribute_tokens (nuScenes and Lyft schema)

    def __init__(self, db, data_root: Path, scene_names, class_map: ClassMap, point_cloud_cls,
                 resolve: Callable[[str], Path] | None = None, lidar_channel: str = "LIDAR_TOP",
                 table_dir: Path | None = None):
        self.db = db
        self.data_root = Path(data_root)
        self.table_dir = Path(table_dir) if table_dir is not None else self.data_root
        self.class_map = class_map
        self._pc_cls = point_cloud_cls
        self._resolve = resolve or (lambda fn: self.data_root / fn)
        self.lidar_channel = lidar_channel
        wanted = set(scene_names)
        self._tokens: list[str] = []
        for scene in db.scene:
            if scene["name"] not in wanted:
                continue
            self._tokens.extend(self._scene_samples(scene))
        cams = [s["channel"] for s in db.sensor if s["modality"] == "camera"]
        self.camera_names = [c for c in CAMERA_ORDER if c in cams] + sorted(c for c in cams if c not in CAMERA_ORDER)

    def _table(self, name: str) -> Path:
        return self.table_dir / f"{name}.json"

    def _scene_samples(self, scene: dict) -> list[str]:
        """The sample tokens of ``scene`` in ``next`` order. A ``next`` chain that comes back to a sample (a cycle)
        or names a sample that does not exist is a ``ValueError`` naming the scene, the sample and the file."""
        out: list[str] = []
        seen: set[str] = set()
        tok, came_from = scene["first_sample_token"], None
        while tok:
            where = (f"{self.dataset} scene {scene['name']!r}: " +
                     (f"sample {came_from} has next={tok!r}" if came_from else f"first_sample_token={tok!r}"))
            if tok in seen:
                raise ValueError(f"{where}, a sample already in the scene: the next chain of {self._table('sample')} "
                                 "is a cycle")
            try:
                rec = self.db.get("sample", tok)
            except KeyError:
                raise ValueError(f"{where}, which is not a sample token of {self._table('sample')}") from None
            seen.add(tok)
            out.append(tok)
            tok, came_from = rec["next"], tok
        return out

    @property
    def classes(self) -> list[str]:
        return list(self.class_map.classes)

    def __len__(self) -> int:
        return len(self._tokens)

    def __getitem__(self, i) -> Sample:
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"{self.dataset} reader index must be an int, got {type(i).__name__}")
        n = len(self._tokens)
        if not -n <= i < n:
            raise IndexError(f"{self.dataset} reader index {i} out of range for {n} samples")
        return self._load(self._tokens[int(i)])

    def _pose(self, sd, what: str) -> tuple[np.ndarray, np.ndarray, dict]:
        """(sensor2ego, ego2global, calibrated_sensor record) of sample_data ``sd``; ``what`` names the sample and
        sensor in errors."""
        cs = self.db.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = self.db.get("ego_pose", sd["ego_pose_token"])
        s2e = tq_to_pose(cs["translation"], cs["rotation"],
                         f"{what}: calibrated_sensor {cs['token']} of {self._table('calibrated_sensor')}")
        e2g = tq_to_pose(ep["translation"], ep["rotation"],
                         f"{what}: ego_pose {ep['token']} of {self._table('ego_pose')}")
        return s2e, e2g, cs

    @staticmethod
    def _lidar_arg(path: Path):
        """What the devkit's ``LidarPointCloud.from_file`` takes (nuscenes-devkit: str, lyft-dataset-sdk: Path)."""
        return str(path)

    def _file(self, sd, what: str) -> Path:
        path = self._resolve(sd["filename"])
        if not path.is_file():
            raise FileNotFoundError(f"{self.dataset} {what}: file {path} (sample_data {sd['token']}) does not exist")
        return path

    def _load(self, token: str) -> Sample:
        db = self.db
        rec = db.get("sample", token)
        data = rec["data"]
        ref_channel = self.lidar_channel if self.lidar_channel in data else next(iter(data))
        lidar_sd = db.get("sample_data", data[ref_channel])
        ref_s2e, e2g, _ = self._pose(lidar_sd, f"{self.dataset} sample {token} {ref_channel}")
        g2e = np.linalg.inv(e2g)

        cameras = []
        for name in self.camera_names:
            if name not in data:
                continue
            sd = db.get("sample_data", data[name])
            what = f"{self.dataset} sample {token} camera {name}"
            s2e, cam_e2g, cs = self._pose(sd, what)
            K = camera_matrix(cs.get("camera_intrinsic"),
                              f"{what}: calibrated_sensor {cs['token']} of {self._table('calibrated_sensor')}")
            cameras.append(CameraFrame(
                name=name, image_path=self._file(sd, f"camera {name} image"), intrinsics=K,
                sensor2ego=g2e @ cam_e2g @ s2e, timestamp=int(sd["timestamp"]), width=int(sd["width"]),
                height=int(sd["height"])))

        if ref_channel == self.lidar_channel:
            path = self._file(lidar_sd, "LiDAR")
            size = path.stat().st_size
            if size % 20:  # the devkits read 5 float32 per point: (x, y, z, intensity, ring)
                raise ValueError(f"{self.dataset} sample {token} {ref_channel}: LiDAR file {path} has {size} bytes, "
                                 "not a whole number of 5-float32 points (20 bytes each): truncated or not a .bin scan")
            pc = self._pc_cls.from_file(self._lidar_arg(path))
            p = pc.points[:4].T.astype(np.float64)  # [P, 4] sensor frame
            xyz = p[:, :3] @ ref_s2e[:3, :3].T + ref_s2e[:3, 3]
            lidar = np.concatenate([xyz, p[:, 3:4]], axis=1).astype(np.float32)
        else:
            lidar = np.zeros((0, 4), np.float32)

        boxes = self._boxes(rec["anns"], e2g)
        scene = db.get("scene", rec["scene_token"])["name"]
        return Sample(token=token, scene=scene, timestamp=int(rec["timestamp"]), cameras=cameras, ego2global=e2g,
                      boxes=boxes, lidar_points=lidar, prev=rec["prev"], next=rec["next"], dataset=self.dataset)

    def _boxes(self, ann_tokens, e2g) -> Boxes:
        if not ann_tokens:
            return Boxes.empty()
        q_inv = Quaternion(matrix=e2g[:3, :3], rtol=1e-6, atol=1e-6).inverse
        centers, sizes, yaws, vels, cats, ids, nlp, nrp, atts = [], [], [], [], [], [], [], [], []
        for tok in ann_tokens:
            ann = self.db.get("sample_annotation", tok)
            box = self.db.get_box(tok)
            box.translate(-e2g[:3, 3])
            box.rotate(q_inv)
            w, l, h = box.wlh
            centers.append(box.center)
            sizes.append([l, w, h])
            yaws.append(quaternion_yaw(box.orientation))
            v = np.asarray(self.db.box_velocity(tok), np.float64)
            vels.append((q_inv.rotation_matrix @ v)[:2] if np.all(np.isfinite(v)) else [np.nan, np.nan])
            cats.append(ann["category_name"])
            ids.append(ann["instance_token"])
            nlp.append(int(ann.get("num_lidar_pts", -1)))
            nrp.append(int(ann.get("num_radar_pts", 0)))
            tokens = ann.get("attribute_tokens") or []  # the devkits' boxes carry at most one that is evaluated
            atts.append(self.db.get("attribute", tokens[0])["name"] if tokens else "")
        return Boxes(centers=np.asarray(centers, np.float64), sizes=np.asarray(sizes, np.float64),
                     yaws=np.asarray(yaws, np.float64), velocities=np.asarray(vels, np.float64), categories=cats,
                     labels=self.class_map.labels(cats), instance_ids=ids, num_lidar_pts=np.asarray(nlp, np.int64),
                     attributes=atts, num_radar_pts=np.asarray(nrp, np.int64))
