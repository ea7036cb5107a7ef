"""The augmentation the batch builder draws stays inside the config's ranges and fills them (a property over many
draws), read back from what the builder outputs: the image matrices, the DPA cameras and the BEV matrices.

Ranges are written here from the config's own fields (every range a different value, so that one passed in place of
another shows): the image resize is ``(W_in / W) · U(1 + lo · W_native / 704, 1 + hi · W_native / 704)`` with the
paper's additive offsets ``data.resize_delta`` (docs/method.md), the crop keeps the bottom and lies inside the
resized image (where it is wider than the input), rotation within ±``data.rot_range_deg``; DPA's Δyaw, Δpitch, Δroll
within ±``dpa.*_range``; BEV rotation within ±``data.bev_rot_range_deg``, scale within ``data.bev_scale_range``.
Each range is also nearly filled (a draw from half the range, or from one side, fails).
"""
import math

import numpy as np
import torch

from dgbev_warp.config import get_preset
from dgbev_warp.dg.homography import eulers_from_rotations
from dgbev_warp.pipeline.augment import hflip_matrix, rotate_matrix
from dgbev_warp.pipeline.batch import BatchBuilder
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.rigs import get_rig

H, W = 90, 150
DRAWS = 150


def _cfg():
    cfg = get_preset("cpu_smoke")
    d = cfg.data
    d.input_size, d.input_scale = (48, 96), 1.0
    d.resize_delta, d.rot_range_deg, d.flip = (-0.03, 0.12), 4.0, True
    d.bev_rot_range_deg, d.bev_scale_range, d.bev_flip = 17.0, (0.9, 1.08), True
    cfg.idd.enabled = cfg.difl.enabled = False
    cfg.dpa.enabled, cfg.dpa.mode = True, "closed_form"
    cfg.dpa.yaw_range, cfg.dpa.pitch_range, cfg.dpa.roll_range = 0.03, 0.07, 0.011
    return cfg.validate()


def _item(k: int) -> dict:
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera looking along +x
    T[:3, 3] = [1.0, 0.0, 1.5]
    K = np.array([[100.0, 0, 74.5], [0, 100.0, 44.5], [0, 0, 1]])
    return {"token": f"s{k}", "images": [torch.zeros((3, H, W), dtype=torch.uint8)], "intrinsics": K[None],
            "sensor2ego": T[None], "cameras": [{}], "gt_centers": np.array([[10.0, 0.0, 0.8]]),
            "gt_sizes": np.array([[4.0, 2.0, 1.5]]), "gt_yaws": np.array([0.0]), "gt_velocities": np.zeros((1, 2)),
            "gt_labels": np.zeros(1, np.int64), "gt_num_lidar_pts": None, "gt_num_radar_pts": None,
            "gt_attributes": None, "lidar": np.zeros((0, 3), np.float32)}


def _draws():
    cfg = _cfg()
    builder = BatchBuilder(cfg, get_rig(cfg.train_dataset), torch.device("cpu"), DGHooks(cfg, get_rig(cfg.train_dataset),
                                                                               torch.device("cpu")))
    items = [_item(k) for k in range(DRAWS)]
    host = builder.prepare(items, [np.random.default_rng(1000 + k) for k in range(DRAWS)])
    return cfg, host, items


def test_image_augmentation_draws_fill_the_configured_ranges():
    cfg, host, _ = _draws()
    d = cfg.data
    h_in, w_in = cfg.resolved_input_size()
    k = get_rig(cfg.train_dataset).native_width / 704.0
    lo, hi = (w_in / W) * (1 + d.resize_delta[0] * k), (w_in / W) * (1 + d.resize_delta[1] * k)
    rs, angles, flips, crops = [], [], [], []
    for A in host.img_aug[:, 0]:
        det = np.linalg.det(A[:2, :2])
        r = math.sqrt(abs(det))
        flip = det < 0
        # content rotation of rotate_matrix: [[c, s], [-s, c]]; a flip negates the first column
        ang = math.degrees(math.atan2(A[0, 1], -A[0, 0] if flip else A[0, 0]))
        pre = np.linalg.inv(rotate_matrix(ang, w_in, h_in)) @ A
        if flip:
            pre = np.linalg.inv(hflip_matrix(w_in)) @ pre
        np.testing.assert_allclose(pre[:2, :2], np.eye(2) * r, atol=1e-9)  # resize only, once undone
        crop_x, crop_y = 0.5 * r - 0.5 - pre[0, 2], 0.5 * r - 0.5 - pre[1, 2]
        slack_x = max(0.0, W * r - w_in)  # a resized image narrower than the input is not cropped (zero border)
        assert -1e-9 <= crop_x <= slack_x + 1e-9, (crop_x, slack_x)
        assert abs(crop_y - max(0.0, H * r - h_in)) < 1e-9  # the bottom is kept
        rs.append(r)
        angles.append(ang)
        flips.append(flip)
        if slack_x > 1.0:
            crops.append(crop_x / slack_x)
    rs, angles, crops = np.array(rs), np.array(angles), np.array(crops)
    span = hi - lo
    assert rs.min() >= lo - 1e-12 and rs.max() <= hi + 1e-12
    assert rs.min() < lo + 0.1 * span and rs.max() > hi - 0.1 * span
    assert np.abs(angles).max() <= d.rot_range_deg + 1e-9 and angles.min() < -0.8 * d.rot_range_deg \
        and angles.max() > 0.8 * d.rot_range_deg
    assert 0.3 < np.mean(flips) < 0.7
    assert crops.min() < 0.1 and crops.max() > 0.9


def test_dpa_perturbations_fill_the_configured_ranges():
    cfg, host, items = _draws()
    base = eulers_from_rotations(np.stack([it["sensor2ego"][0, :3, :3] for it in items]))
    new = eulers_from_rotations(host.s2e[:, 0, :3, :3])
    delta = new - base  # [DRAWS, 3] (Δyaw, Δpitch, Δroll)
    delta = (delta + math.pi) % (2 * math.pi) - math.pi
    for j, r in enumerate((cfg.dpa.yaw_range, cfg.dpa.pitch_range, cfg.dpa.roll_range)):
        assert np.abs(delta[:, j]).max() <= r + 1e-9, (j, np.abs(delta[:, j]).max(), r)
        assert delta[:, j].min() < -0.8 * r and delta[:, j].max() > 0.8 * r, (j, delta[:, j].min(), r)


def test_bev_augmentation_draws_fill_the_configured_ranges():
    cfg, host, _ = _draws()
    d = cfg.data
    scales, angles, flips = [], [], []
    for M in host.bev_aug:
        s = M[2, 2]
        m = M[:2, :2] / s  # F · R(θ), F a diagonal of ±1; |θ| < 90° so cos θ > 0 tells the flips apart
        if np.linalg.det(m) > 0:  # no flip (m00 > 0) or both (m = −R(θ))
            sign = 1.0 if m[0, 0] > 0 else -1.0
            ang = math.atan2(sign * m[1, 0], sign * m[0, 0])
            flips.append(0 if sign > 0 else 2)
        elif m[0, 0] < 0:  # x -> -x: [[-c, s], [s, c]]
            ang = math.atan2(m[1, 0], -m[0, 0])
            flips.append(1)
        else:  # y -> -y: [[c, -s], [-s, -c]]
            ang = math.atan2(-m[1, 0], m[0, 0])
            flips.append(1)
        c, sn = math.cos(ang), math.sin(ang)
        f = np.diag([1.0, 1.0]) if flips[-1] == 0 else -np.eye(2) if flips[-1] == 2 else \
            np.diag([-1.0, 1.0]) if m[0, 0] < 0 else np.diag([1.0, -1.0])
        np.testing.assert_allclose(m, f @ np.array([[c, -sn], [sn, c]]), atol=1e-9)
        np.testing.assert_allclose(M[2, :3], [0.0, 0.0, s], atol=1e-12)
        scales.append(s)
        angles.append(math.degrees(ang))
    scales, angles = np.array(scales), np.array(angles)
    lo, hi = d.bev_scale_range
    assert scales.min() >= lo - 1e-12 and scales.max() <= hi + 1e-12
    assert scales.min() < lo + 0.1 * (hi - lo) and scales.max() > hi - 0.1 * (hi - lo)
    assert np.abs(angles).max() <= d.bev_rot_range_deg + 1e-9
    assert angles.min() < -0.8 * d.bev_rot_range_deg and angles.max() > 0.8 * d.bev_rot_range_deg
    counts = np.bincount(flips, minlength=3) / len(flips)  # no flip, one, both: 1/4, 1/2, 1/4
    assert 0.1 < counts[0] < 0.4 and 0.35 < counts[1] < 0.65 and 0.1 < counts[2] < 0.4, counts
