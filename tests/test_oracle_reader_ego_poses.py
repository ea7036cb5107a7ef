"""The readers' calibration chain where every sensor has its own ego pose, as in real nuScenes and Lyft data.

The synthetic writers give each sample_data the sample's ego pose, so ``sensor → ego`` alone and the full chain
``ego(LiDAR) ← global ← ego(camera) ← camera`` coincide there. Here the tables are rewritten so that each camera's
ego pose differs from the LiDAR's (metres of travel, a turn, a little pitch and roll), and the oracle is the
devkit's own transform chain (``map_pointcloud_to_image``'s steps: the point cloud read by the devkit, moved with its
quaternions, projected with ``view_points``) and its own ``get_sample_data`` boxes in the camera frame.
A LiDAR point must land on the same pixel through the reader's ``(intrinsics, sensor2ego)`` and ego-frame points as
through the devkit; a box centre must sit at the same camera-frame position.
"""
import json

import numpy as np
import pytest
from pyquaternion import Quaternion

from dgbev_warp.data.formats.lyft_writer import write_lyft
from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset

SPLITS = {"toy-a": "train", "toy-b": "val"}
CAMS = ("CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT")


def _offset(k: int) -> np.ndarray:
    """A different rigid motion for the k-th camera sample_data: 1-3 m of travel, a turn of 0.1-0.3 rad, pitch
    and roll of a few hundredths of a radian."""
    q = (Quaternion(axis=[0, 0, 1], angle=0.1 + 0.07 * (k % 3))
         * Quaternion(axis=[0, 1, 0], angle=0.02 + 0.01 * (k % 2)) * Quaternion(axis=[1, 0, 0], angle=-0.03))
    T = q.transformation_matrix
    T[:3, 3] = [1.0 + 0.7 * (k % 4), -0.4 * (k % 3), 0.05]
    return T


def _desync_camera_ego_poses(table_dir) -> int:
    """Rewrite ``ego_pose.json`` so that every camera sample_data's ego pose = its LiDAR's pose · an offset."""
    sds = json.loads((table_dir / "sample_data.json").read_text())
    poses = {p["token"]: p for p in json.loads((table_dir / "ego_pose.json").read_text())}
    cs = {c["token"]: c for c in json.loads((table_dir / "calibrated_sensor.json").read_text())}
    sensors = {s["token"]: s for s in json.loads((table_dir / "sensor.json").read_text())}
    lidar_pose = {sd["sample_token"]: poses[sd["ego_pose_token"]] for sd in sds
                  if sensors[cs[sd["calibrated_sensor_token"]]["sensor_token"]]["modality"] == "lidar"}
    changed = 0
    for k, sd in enumerate(sds):
        if sensors[cs[sd["calibrated_sensor_token"]]["sensor_token"]]["modality"] != "camera":
            continue
        lp = lidar_pose[sd["sample_token"]]
        T = Quaternion(lp["rotation"]).transformation_matrix
        T[:3, 3] = lp["translation"]
        T = T @ _offset(k)
        rec = poses[sd["ego_pose_token"]]
        rec["rotation"] = list(Quaternion(matrix=T[:3, :3], rtol=1e-9, atol=1e-9).elements)
        rec["translation"] = list(T[:3, 3])
        changed += 1
    (table_dir / "ego_pose.json").write_text(json.dumps(list(poses.values())))
    return changed


def _devkit_pixels(db, pc_cls, pc_arg, lidar_sd, cam_sd):
    """``map_pointcloud_to_image``'s chain with the devkit's own classes: LiDAR sensor → ego(LiDAR) → global →
    ego(camera) → camera → ``view_points`` with K. Returns pixels [P, 2] and depths [P]."""
    from nuscenes.utils.geometry_utils import view_points

    pc = pc_cls.from_file(pc_arg)
    cs = db.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    ep = db.get("ego_pose", lidar_sd["ego_pose_token"])
    pc.rotate(Quaternion(ep["rotation"]).rotation_matrix)
    pc.translate(np.array(ep["translation"]))
    ep = db.get("ego_pose", cam_sd["ego_pose_token"])
    pc.translate(-np.array(ep["translation"]))
    pc.rotate(Quaternion(ep["rotation"]).rotation_matrix.T)
    cs = db.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    pc.translate(-np.array(cs["translation"]))
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix.T)
    depth = pc.points[2, :].copy()
    uv = view_points(pc.points[:3, :], np.array(cs["camera_intrinsic"]), normalize=True)[:2].T
    return uv, depth


def _our_pixels(points_ego, K, s2e):
    cam = (np.c_[points_ego, np.ones(len(points_ego))] @ np.linalg.inv(s2e).T)[:, :3]
    q = cam @ K.T
    return q[:, :2] / q[:, 2:3], cam[:, 2]


@pytest.fixture(scope="module", params=["nuscenes", "lyft"])
def desynced(request, tmp_path_factory):
    fmt = request.param
    root = tmp_path_factory.mktemp(f"{fmt}_egoposes")
    rig = toy_rig(CAMS)
    if fmt == "nuscenes":
        write_nuscenes(root, toy_samples(rig), SPLITS, rig)
        table_dir = root / "v1.0-trainval"
    else:
        write_lyft(root, toy_samples(rig), SPLITS, rig)
        table_dir = root / "train_data"
    assert _desync_camera_ego_poses(table_dir) == 2 * 3 * len(CAMS)
    reader = open_dataset(root, "all" if fmt == "lyft" else "val", fmt=fmt, classes="nuscenes10" if fmt == "nuscenes"
                          else "vehicle")
    if fmt == "nuscenes":
        from nuscenes.utils.data_classes import LidarPointCloud
    else:
        from lyft_dataset_sdk.utils.data_classes import LidarPointCloud
    return fmt, reader, LidarPointCloud


def test_lidar_points_project_to_the_devkit_pixels(desynced):
    from dgbev_warp.pipeline.dataset import DetectionDataset

    fmt, reader, pc_cls = desynced
    db = reader.db
    data = DetectionDataset(reader, cache_items=False)
    checked = 0
    for i in range(len(reader)):
        sample = reader[i]
        item = data[i]  # what the model is given: ego-frame LiDAR, original intrinsics, camera -> ego
        rec = db.get("sample", sample.token)
        lidar_sd = db.get("sample_data", rec["data"]["LIDAR_TOP"])
        path = reader._resolve(lidar_sd["filename"])
        for n, name in enumerate(data.camera_names):
            cam_sd = db.get("sample_data", rec["data"][name])
            cam_ep = db.get("ego_pose", cam_sd["ego_pose_token"])
            assert np.linalg.norm(np.subtract(cam_ep["translation"], sample.ego2global[:3, 3])) > 0.5  # desynced
            want_uv, want_z = _devkit_pixels(db, pc_cls, str(path) if fmt == "nuscenes" else path, lidar_sd, cam_sd)
            got_uv, got_z = _our_pixels(item["lidar"].astype(np.float64), item["intrinsics"][n], item["sensor2ego"][n])
            W, H = sample.camera(name).width, sample.camera(name).height
            front = (want_z > 1.0) & (np.abs(want_uv[:, 0] - W / 2) < W) & (np.abs(want_uv[:, 1] - H / 2) < H)
            assert front.sum() > 5
            np.testing.assert_allclose(got_z[front], want_z[front], atol=2e-4)
            np.testing.assert_allclose(got_uv[front], want_uv[front], atol=2e-3)  # pixels (float32 points)
            checked += int(front.sum())
    assert checked > 200


def test_box_centres_sit_where_the_devkit_puts_them_in_each_camera(desynced):
    fmt, reader, _ = desynced
    if fmt == "nuscenes":
        from nuscenes.utils.geometry_utils import BoxVisibility
    else:
        from lyft_dataset_sdk.utils.geometry_utils import BoxVisibility
    db = reader.db
    for i in range(len(reader)):
        sample = reader[i]
        rec = db.get("sample", sample.token)
        for cam in sample.cameras:
            # devkit: boxes moved global -> ego(camera) -> camera with the camera's own ego pose
            _, boxes, _ = db.get_sample_data(rec["data"][cam.name], box_vis_level=BoxVisibility.NONE)
            want = {b.token: b.center for b in boxes}
            ours = np.c_[sample.boxes.centers, np.ones(len(sample.boxes))] @ np.linalg.inv(cam.sensor2ego).T
            anns = [db.get("sample_annotation", t) for t in rec["anns"]]
            assert len(anns) == len(ours) and len(want) == len(ours)
            for ann, c in zip(anns, ours[:, :3]):
                np.testing.assert_allclose(c, want[ann["token"]], atol=1e-6)
