"""The synthetic world's own output (renderer → writer), opened by the real devkits: nuscenes-devkit for the
nuScenes rig, lyft-dataset-sdk for the Lyft rig. The format tests only feed the writers hand-built toy samples; here
the samples come from the synthetic world (``ensure_synthetic_dataset``, smallest scale, 1 scene, 2 samples), and what
each devkit reads back (sample count, boxes in a camera frame, calibrated sensors, image files, the LiDAR sweep) is
compared with the samples the generator produced."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from dgbev_warp.data.formats.nuscenes_writer import NUSCENES_CATEGORIES
from dgbev_warp.data.formats.lyft_writer import lyft_category
from dgbev_warp.data.synth.cli import ensure_synthetic_dataset
from dgbev_warp.data.synth.generate import generate_samples
from image_checks import luma_psnr

SCALE = 0.05  # the smallest images the tests render (nuScenes 80 x 45, Lyft 61 x 51)
SAMPLES = 2
# luma PSNR of the decoded JPEG against the render: 42.7-43.0 dB measured; another camera's render of the same
# sample scores 10.6-17.6 dB and a BGR/RGB swap 31.9-33.3 dB, so the bound sits between
MIN_PSNR = 38.0


def render(rig: str, out: Path) -> list:
    """Render the set through the production entry point; keep the generator's (Sample, images) as ground truth."""
    produced = []

    def recording_generator(**kw):
        for sample, images in generate_samples(**kw):
            produced.append((sample, images))
            yield sample, images

    ensure_synthetic_dataset(rig, out, scenes=1, val_scenes=0, samples_per_scene=SAMPLES, scale=SCALE, device="cpu",
                             generator=recording_generator, progress=False)
    assert len(produced) == SAMPLES
    return produced


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def check_devkit(db, produced, category_of, lidar_cloud, every_box, root: Path) -> None:
    """``db``: a NuScenes or LyftDataset over ``root``; ``category_of``: the dataset's name of a synthetic category
    (None: not written); ``lidar_cloud``: the devkit's LidarPointCloud; ``every_box``: its BoxVisibility.NONE."""
    assert len(db.sample) == SAMPLES and len(db.scene) == 1
    by_time = {s["timestamp"]: s for s in db.sample}
    n_boxes = 0
    for sample, images in produced:
        rec = by_time[sample.timestamp]
        assert set(rec["data"]) == {c.name for c in sample.cameras} | {"LIDAR_TOP"}
        b = sample.boxes
        written = [i for i, c in enumerate(b.categories) if category_of(c) is not None]
        assert len(rec["anns"]) == len(written) > 0
        for cam in sample.cameras:
            sd_token = rec["data"][cam.name]
            sd = db.get("sample_data", sd_token)
            # calibrated sensor: K and the camera -> ego pose
            cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"])
            np.testing.assert_allclose(np.array(cs["camera_intrinsic"]), cam.intrinsics, atol=1e-9)
            np.testing.assert_allclose(cs["translation"], cam.sensor2ego[:3, 3], atol=1e-9)
            np.testing.assert_allclose(Quaternion(cs["rotation"]).rotation_matrix, cam.sensor2ego[:3, :3], atol=1e-9)
            # image path: the devkit's path is a file holding this camera's render
            path, dk_boxes, dk_k = db.get_sample_data(sd_token, box_vis_level=every_box)
            path = Path(path)
            from PIL import Image

            assert path.is_file() and path.resolve().is_relative_to(root.resolve())
            img = np.asarray(Image.open(path).convert("RGB"))
            assert img.shape == (cam.height, cam.width, 3) == images[cam.name].shape
            assert (sd["width"], sd["height"]) == (cam.width, cam.height)
            assert luma_psnr(img, images[cam.name]) > MIN_PSNR, (cam.name, luma_psnr(img, images[cam.name]))
            np.testing.assert_allclose(dk_k, cam.intrinsics, atol=1e-9)
            # boxes: the devkit moves them global -> ego (ego_pose) -> camera (calibrated sensor); ours are ego-frame
            assert len(dk_boxes) == len(written)
            r_c2e, t_c2e = cam.sensor2ego[:3, :3], cam.sensor2ego[:3, 3]
            for box, i in zip(dk_boxes, written):
                assert box.name == category_of(b.categories[i])
                np.testing.assert_allclose(box.center, r_c2e.T @ (b.centers[i] - t_c2e), atol=1e-6)
                l, w, h = b.sizes[i]
                np.testing.assert_allclose(box.wlh, [w, l, h], atol=1e-9)
                np.testing.assert_allclose(box.orientation.rotation_matrix, r_c2e.T @ _rz(b.yaws[i]), atol=1e-6)
            n_boxes += len(dk_boxes)
        # the LiDAR sweep, read by the devkit and taken to the ego frame with its calibrated sensor
        sd = db.get("sample_data", rec["data"]["LIDAR_TOP"])
        cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pc = lidar_cloud.from_file(Path(db.get_sample_data_path(rec["data"]["LIDAR_TOP"])))
        ego = Quaternion(cs["rotation"]).rotation_matrix @ pc.points[:3] + np.array(cs["translation"])[:, None]
        assert ego.shape[1] == len(sample.lidar_points) > 100
        np.testing.assert_allclose(ego.T, sample.lidar_points[:, :3], atol=2e-3)
        np.testing.assert_allclose(pc.points[3], sample.lidar_points[:, 3], atol=1e-6)  # intensity
        # ego pose: the sample's ego2global
        pose = db.get("ego_pose", sd["ego_pose_token"])
        np.testing.assert_allclose(pose["translation"], sample.ego2global[:3, 3], atol=1e-6)
        np.testing.assert_allclose(Quaternion(pose["rotation"]).rotation_matrix, sample.ego2global[:3, :3], atol=1e-9)
    assert n_boxes > 0


def test_synthetic_nuscenes_rig_opens_in_nuscenes_devkit(tmp_path):
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import BoxVisibility

    produced = render("nuscenes", tmp_path / "nus")
    nusc = NuScenes("v1.0-trainval", str(tmp_path / "nus"), verbose=False)

    class NusLidar:  # nuScenes' .pcd.bin: 5 float32 per point (x, y, z, intensity, ring)
        @staticmethod
        def from_file(path):
            assert path.name.endswith(".pcd.bin")
            return LidarPointCloud.from_file(str(path))

    check_devkit(nusc, produced, lambda c: c if c in NUSCENES_CATEGORIES else None, NusLidar, BoxVisibility.NONE,
                 tmp_path / "nus")


def test_synthetic_lyft_rig_opens_in_lyft_sdk(tmp_path):
    from lyft_dataset_sdk.lyftdataset import LyftDataset
    from lyft_dataset_sdk.utils.data_classes import LidarPointCloud
    from lyft_dataset_sdk.utils.geometry_utils import BoxVisibility

    produced = render("lyft", tmp_path / "lyft")
    root = tmp_path / "lyft"
    lyft = LyftDataset(data_path=str(root), json_path=str(root / "train_data"), verbose=False)
    check_devkit(lyft, produced, lyft_category, LidarPointCloud, BoxVisibility.NONE, root)

