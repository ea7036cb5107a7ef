"""A box's yaw label through every augmentation, checked against the rendered image the network sees.

Each object's front half is painted green and its back half blue (object frame: x > 0 is the front), the scene is
rendered by the project's renderer with the nuScenes rig, and the two halves become two mask channels of the stored
images. The production ``BatchBuilder`` (DG-BEV on: image resize, crop, flip and rotation, DPA, BEV rotation, scale and
both flips) warps them and augments the labels. In the network input, the green (front) mask's centroid must lie
nearer to where the augmented label's front quarter-point projects — through the augmented camera the network is
given (``K``, ``sensor2ego``, ``img_aug``) and back through ``bev_aug`` — than to where its back quarter-point does,
and the blue mask the other way round. A yaw label that an augmentation corrupts (a flip that turns it the wrong
way) puts the projected front on the back half. Every combination of image flip and the two BEV flips is met.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import apply_method, get_preset
from dgbev_warp.data.synth.camera_render import render_camera
from dgbev_warp.data.synth.rigs import get_rig
from dgbev_warp.data.synth.showroom import showroom_scene
from dgbev_warp.pipeline.batch import IMAGENET_MEAN, IMAGENET_STD, BatchBuilder
from dgbev_warp.pipeline.dg_hooks import DGHooks

# (category, variant, x, y, yaw): ego frame = the showroom's global frame (the ego pose is the identity)
OBJECTS = [("vehicle.car", 0, 14.0, 3.0, 0.6), ("vehicle.car", 3, 9.0, -12.0, 2.2), ("vehicle.truck", 0, -16.0, 4.0, -1.0),
           ("vehicle.bus.rigid", 0, 4.0, 14.0, 3.0), ("vehicle.car", 1, -8.0, -9.0, -2.5)]


@pytest.fixture(scope="module")
def rendered():
    scene = showroom_scene(OBJECTS, palette=np.full((12, 3), 0.5, np.float32))
    front = scene.d_vertices[scene.d_faces].mean(1)[:, 0] > 0  # object-frame face centroids: x > 0 = front half
    scene.d_colors = np.where(front[:, None], [[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]]).astype(np.float32)
    rig = get_rig("nuscenes").scaled(0.25)
    masks = []  # per camera: (inst [H, W], front [H, W] bool)
    for cam in rig.cameras:
        rgb, inst = render_camera(scene, cam.intrinsics, cam.sensor2ego, cam.width, cam.height, instance_ids=True)
        masks.append((inst, rgb[..., 1] > rgb[..., 2]))
    return scene, rig, masks


def _item(scene, rig, masks, k):
    """A dataset item whose images hold object ``k``'s front (channel 0) and back (channel 1) masks."""
    imgs = []
    for inst, front in masks:
        obj = inst == k
        img = np.zeros((3,) + inst.shape, np.uint8)
        img[0][obj & front] = 255
        img[1][obj & ~front] = 255
        imgs.append(torch.from_numpy(img))
    n = scene.num_objects
    return {"token": f"obj{k}", "images": imgs,
            "intrinsics": np.stack([c.intrinsics for c in rig.cameras]), "sensor2ego": np.stack([c.sensor2ego for c in rig.cameras]),
            "cameras": [{"name": c.name, "image_path": "", "intrinsics": c.intrinsics, "sensor2ego": c.sensor2ego,
                         "width": c.width, "height": c.height} for c in rig.cameras],
            "gt_centers": scene.centers0.copy(), "gt_sizes": scene.sizes.copy(), "gt_yaws": scene.yaws.copy(),
            "gt_velocities": np.zeros((n, 2)), "gt_labels": np.zeros(n, np.int64), "gt_num_lidar_pts": None,
            "gt_num_radar_pts": None, "gt_attributes": None, "lidar": np.zeros((0, 3), np.float32)}


def _project(p_aug: np.ndarray, batch, b: int, n: int) -> np.ndarray | None:
    """Network-input pixel of augmented-ego point ``p_aug`` in camera ``n`` of sample ``b``; None behind it."""
    ego = np.linalg.inv(batch.bev_aug[b].double().numpy()) @ np.append(p_aug, 1.0)
    cam = np.linalg.inv(batch.sensor2ego[b, n].double().numpy()) @ ego
    if cam[2] < 0.5:
        return None
    q = batch.img_aug[b, n].double().numpy() @ batch.intrinsics[b, n].double().numpy() @ (cam[:3] / cam[2])
    return q[:2] / q[2]


def test_yaw_labels_follow_every_augmentation(rendered):
    scene, rig, masks = rendered
    cfg = apply_method(get_preset("lyft2nus"), "dgbev")
    cfg.data.input_scale = 0.5
    cfg.dpa.yaw_range, cfg.dpa.pitch_range, cfg.dpa.roll_range = 0.03, 0.03, 0.03  # DPA on every axis
    cfg.data.bev_flip = True  # (off in the presets)
    d = cfg.data
    assert d.flip and d.bev_flip and d.rot_range_deg > 0 and d.bev_rot_range_deg > 0 and d.bev_scale_range != (1, 1)
    dev = torch.device("cpu")
    builder = BatchBuilder(cfg, get_rig("nuscenes"), dev, DGHooks(cfg, get_rig("nuscenes"), dev))
    items = [_item(scene, rig, masks, k) for k in range(scene.num_objects)]
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1) * 255
    combos, checked = set(), 0
    for seed in range(12):
        batch = builder(items, [np.random.default_rng([seed, k]) for k in range(len(items))], 16,
                        with_depth_targets=False)
        for b, k in enumerate(range(scene.num_objects)):
            bev = batch.bev_aug[b].numpy()
            g = batch.gt[b]
            c, (l, _, _), yaw = g["centers"][k].double().numpy(), g["sizes"][k].double().numpy(), float(g["yaws"][k])
            ahead = np.array([math.cos(yaw), math.sin(yaw), 0.0]) * l / 4
            for n in range(len(rig.cameras)):
                img = (batch.images[b, n] * std + mean).numpy()  # [3, H, W] what the network sees, 0..255
                centroids = []
                for ch in (0, 1):
                    v, u = np.nonzero(img[ch] > 127)
                    centroids.append(np.array([u.mean(), v.mean()]) if len(u) >= 6 else None)
                pf, pb = _project(c + ahead, batch, b, n), _project(c - ahead, batch, b, n)
                H, W = img.shape[1:]
                if any(x is None for x in centroids + [pf, pb]) or np.linalg.norm(pf - pb) < 3 or not all(
                        0 <= p[0] < W and 0 <= p[1] < H for p in (pf, pb)):
                    continue  # a half not in view, or the two quarter-points not both in the image
                front_c, back_c = centroids
                assert np.linalg.norm(front_c - pf) < np.linalg.norm(front_c - pb), (seed, k, n, "front")
                assert np.linalg.norm(back_c - pb) < np.linalg.norm(back_c - pf), (seed, k, n, "back")
                checked += 1
                # (image flip, BEV flip of x, BEV flip of y): the rotations stay within ±22.5°, so the signs of the
                # diagonals tell the flips
                combos.add((bool(batch.img_aug[b, n, 0, 0] < 0), bool(bev[0, 0] < 0), bool(bev[1, 1] < 0)))
    assert checked >= 24, checked
    assert combos == set(itertools.product((False, True), repeat=3)), combos
