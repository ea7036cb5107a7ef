"""What the batch builder hands on besides the tensors: each sample's meta keeps the dataset item's token, cameras and
``ego2global`` (which the nuScenes submission export needs: without it, ``write_nuscenes_submission`` writes
nothing), through the production ``BatchBuilder`` with DG-BEV's augmentation on."""
from __future__ import annotations

import numpy as np
import torch

from dgbev_warp.config import apply_method, get_preset
from dgbev_warp.data.synth.rigs import get_rig
from dgbev_warp.pipeline.batch import BatchBuilder
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.training.exports import write_nuscenes_submission


def _item(rig, k: int, ego2global: np.ndarray) -> dict:
    cams = rig.cameras
    return {"token": f"sample{k}", "images": [torch.zeros(3, c.height, c.width, dtype=torch.uint8) for c in cams],
            "intrinsics": np.stack([c.intrinsics for c in cams]), "sensor2ego": np.stack([c.sensor2ego for c in cams]),
            "cameras": [{"name": c.name, "image_path": "", "intrinsics": c.intrinsics, "sensor2ego": c.sensor2ego,
                         "width": c.width, "height": c.height} for c in cams],
            "ego2global": ego2global,
            "gt_centers": np.array([[10.0, 2.0, 0.8]]), "gt_sizes": np.array([[4.5, 1.9, 1.6]]),
            "gt_yaws": np.array([0.3]), "gt_velocities": np.zeros((1, 2)), "gt_labels": np.zeros(1, np.int64),
            "gt_num_lidar_pts": None, "gt_num_radar_pts": None, "gt_attributes": None,
            "lidar": np.zeros((0, 3), np.float32)}


def test_metas_keep_each_items_token_cameras_and_ego_pose(tmp_path):
    cfg = apply_method(get_preset("lyft2nus"), "dgbev")
    cfg.data.input_scale = 0.25
    rig = get_rig("nuscenes").scaled(0.25)
    dev = torch.device("cpu")
    builder = BatchBuilder(cfg, rig, dev, DGHooks(cfg, rig, dev))
    poses = []
    for k in range(3):
        e = np.eye(4)
        e[:3, 3] = [100.0 * (k + 1), -50.0 * k, 0.2 * k]
        e[:2, :2] = [[np.cos(0.4 * k), -np.sin(0.4 * k)], [np.sin(0.4 * k), np.cos(0.4 * k)]]
        poses.append(e)
    items = [_item(rig, k, poses[k]) for k in range(3)]
    host = builder.prepare(items, [np.random.default_rng([5, k]) for k in range(3)])
    assert [m["sample_token"] for m in host.metas] == ["sample0", "sample1", "sample2"]
    for m, it, e in zip(host.metas, items, poses):
        assert m["cameras"] is it["cameras"]
        np.testing.assert_array_equal(np.asarray(m["ego2global"]), e)
    preds = [{"centers": np.zeros((0, 3)), "sizes": np.zeros((0, 3)), "yaws": np.zeros(0), "scores": np.zeros(0),
              "labels": np.zeros(0, np.int64), "velocities": np.zeros((0, 2))} for _ in items]
    assert write_nuscenes_submission(tmp_path / "sub.json", preds, host.metas, ["car"]) is not None


def _bad_images(items, case):
    """``items`` with one hostile change to their images (the case's name)."""
    items = [dict(it) for it in items]
    imgs = list(items[1]["images"])
    if case == "float image":
        imgs[0] = imgs[0].float() / 255
    elif case == "gray image":
        imgs[0] = imgs[0][:1]
    elif case == "HWC image":
        imgs[0] = imgs[0].permute(1, 2, 0)
    elif case == "empty image":
        imgs[0] = imgs[0][:, :0]
    elif case == "numpy image":
        imgs[0] = imgs[0].numpy()
    elif case == "a camera missing":
        imgs = imgs[:-1]
    elif case == "no images":
        imgs = []
    items[1]["images"] = imgs
    return items


def test_hostile_images_are_named_by_item_and_camera():
    """A float, gray, HWC, empty or numpy image, an item with a camera missing or with no images: ``prepare`` refuses
    each with a ValueError naming the item (and the camera), before anything is drawn or packed; the same items
    unchanged pass."""
    import pytest

    cfg = apply_method(get_preset("lyft2nus"), "dgbev")
    cfg.data.input_scale = 0.25
    rig = get_rig("nuscenes").scaled(0.25)
    dev = torch.device("cpu")
    builder = BatchBuilder(cfg, rig, dev, DGHooks(cfg, rig, dev))
    items = [_item(rig, k, np.eye(4)) for k in range(2)]
    rngs = lambda: [np.random.default_rng([3, k]) for k in range(2)]  # noqa: E731
    assert builder.prepare(items, rngs()).images.shape[0] == 2 * len(rig.cameras)
    for case, match in [("float image", r"items\[1\]\['images'\]\[0\] must be a \[3, H, W\] uint8 tensor, got .*float32"),
                        ("gray image", r"items\[1\]\['images'\]\[0\] .*got \[1, "),
                        ("HWC image", r"items\[1\]\['images'\]\[0\] .*got \["),
                        ("empty image", r"items\[1\]\['images'\]\[0\] .*got \[3, 0, "),
                        ("numpy image", r"items\[1\]\['images'\]\[0\] .*got ndarray"),
                        ("a camera missing", r"items\[1\] has 5 images, items\[0\] has 6"),
                        ("no images", r"items\[1\]\['images'\] must be a non-empty list")]:
        with pytest.raises(ValueError, match=match):
            builder.prepare(_bad_images(items, case), rngs())
    with pytest.raises(ValueError, match="at least one item"):
        builder.prepare([], [])
