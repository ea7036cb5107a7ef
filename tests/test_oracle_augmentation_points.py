"""Image augmentation end to end: a known 3D point shows in the network input where the batch's camera puts it.

For every combination of flip, resize, crop, rotation and DPA (off, the paper's point fit, the closed form), a
synthetic image holds Gaussian markers at the analytic pixels of known 3D points (pinhole projection of the stored
camera, pixel centres at integers). The batch builder warps the image (``warp_mat``) and describes the warped image
by ``(intrinsics, sensor2ego, img_aug)``; each point, projected through that description,
``img_aug · K · [R | t]⁻¹ · X``, must land on the centroid of its marker in the warped image, within 0.2 px. A
composition in another order (flip before resize, rotation before flip, the crop in resized pixels applied as
original pixels, DPA on one side only) moves the markers by pixels.
The parameters of each combination are set, not drawn: ``sample_image_aug`` is replaced by a function returning them
(its draws are checked against the config in ``test_oracle_aug_ranges.py``).
"""
import itertools
import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import get_preset
from dgbev_warp.data.formats.toy import CV_TO_FORWARD
from dgbev_warp.training import batch as batch_mod
from dgbev_warp.pipeline.augment import ImageAugParams
from dgbev_warp.pipeline.batch import IMAGENET_MEAN, IMAGENET_STD, BatchBuilder
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.rigs import get_rig

H, W = 96, 160  # stored image
H_IN, W_IN = 64, 112  # network input
BASE = W_IN / W
K = np.array([[120.0, 0.0, 79.5], [0.0, 118.0, 47.5], [0.0, 0.0, 1.0]])
SIGMA = 1.6  # marker size, stored pixels
# marker pixels in the stored image (u, v) and their depths (m): spread over the part every crop keeps
MARKERS = [(u, v, d) for (u, v), d in zip(itertools.product((48.0, 80.3, 111.6), (38.2, 58.0, 76.5)),
                                          (9.0, 12.0, 15.0, 18.0, 21.0, 24.0, 11.0, 14.0, 30.0))]


def _camera(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ CV_TO_FORWARD
    T[:3, 3] = [1.5 * c, 0.3 * s, 1.6]
    return T


S2E = [_camera(0.0), _camera(math.pi)]


def _points_ego(s2e: np.ndarray) -> np.ndarray:
    """The 3D points (ego frame) seen at MARKERS by the camera ``s2e``: [P, 3]."""
    uv1 = np.array([[u, v, 1.0] for u, v, _ in MARKERS])
    cam = (uv1 @ np.linalg.inv(K).T) * np.array([d for *_, d in MARKERS])[:, None]
    return cam @ s2e[:3, :3].T + s2e[:3, 3]


def _marker_image(seed: int) -> torch.Tensor:
    """[3, H, W] uint8: a dim random background and a bright Gaussian per marker."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 12, (H, W))
    yy, xx = np.mgrid[0:H, 0:W]
    for u, v, _ in MARKERS:
        img += 235.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * SIGMA ** 2))
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return torch.from_numpy(np.repeat(img[None], 3, axis=0))


def _item(token: str) -> dict:
    # GT boxes in front of each camera (DPA's point fit needs their bottom points in view)
    centers = np.array([[12.0, 1.0, 0.8], [16.0, -3.0, 0.8], [-13.0, 2.0, 0.8], [-18.0, -2.5, 0.8]])
    n = len(centers)
    return {"token": token, "images": [_marker_image(0), _marker_image(1)],
            "intrinsics": np.stack([K, K]), "sensor2ego": np.stack(S2E), "cameras": [{}, {}],
            "gt_centers": centers, "gt_sizes": np.tile([4.2, 1.9, 1.6], (n, 1)),
            "gt_yaws": np.array([0.1, -0.3, 2.9, 3.0]),
            "gt_velocities": np.zeros((n, 2)), "gt_labels": np.zeros(n, np.int64), "gt_num_lidar_pts": None,
            "gt_num_radar_pts": None, "gt_attributes": None, "lidar": np.zeros((0, 3), np.float32)}


def _config(dpa: str):
    cfg = get_preset("cpu_smoke")
    cfg.data.input_size, cfg.data.input_scale = (H_IN, W_IN), 1.0
    cfg.idd.enabled = cfg.difl.enabled = False
    cfg.dpa.enabled = dpa != "off"
    cfg.dpa.mode = "closed_form" if dpa == "off" else dpa
    cfg.dpa.yaw_range, cfg.dpa.pitch_range, cfg.dpa.roll_range = 0.06, 0.05, 0.04
    return cfg.validate()


def _params(flip: bool, resize: bool, crop: bool, rotate: bool) -> ImageAugParams:
    r = BASE * (1.3 if resize else 1.0)
    slack_x, slack_y = W * r - W_IN, H * r - H_IN
    x0, y0 = (0.6 * slack_x, 0.7 * slack_y) if crop else (0.0, 0.0)
    return ImageAugParams(r, (x0, y0), flip, 6.5 if rotate else 0.0)


def _centroid(img: np.ndarray, u: float, v: float, rad: int = 4):
    """Background-subtracted intensity centroid of ``img`` [H, W] in a window around (u, v), and its peak."""
    iu, iv = int(round(u)), int(round(v))
    y0, y1, x0, x1 = iv - rad, iv + rad + 1, iu - rad, iu + rad + 1
    win = img[y0:y1, x0:x1].astype(np.float64)
    w = np.clip(win - 20.0, 0, None)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return (float((w * xx).sum() / w.sum()), float((w * yy).sum() / w.sum())) if w.sum() > 0 else (np.nan, np.nan), \
        float(win.max())


COMBOS = [c for c in itertools.product((False, True), repeat=4)]


@pytest.mark.parametrize("dpa", ["off", "points", "closed_form"])
def test_points_land_on_their_markers_for_every_augmentation(dpa, monkeypatch):
    cfg = _config(dpa)
    dg = DGHooks(cfg, get_rig(cfg.train_dataset), torch.device("cpu"))
    builder = BatchBuilder(cfg, get_rig(cfg.train_dataset), torch.device("cpu"), dg)
    mean = np.array(IMAGENET_MEAN)[:, None, None] * 255.0
    std = np.array(IMAGENET_STD)[:, None, None] * 255.0
    checked = 0
    for k, (flip, resize, crop, rotate) in enumerate(COMBOS):
        params = _params(flip, resize, crop, rotate)
        monkeypatch.setattr(batch_mod, "sample_image_aug", lambda *a, **kw: params)
        mb = builder([_item(f"s{k}")], [np.random.default_rng(100 + k)], stride=16, with_depth_targets=False)
        img = mb.images[0].numpy() * std + mean  # [N, 3, H_IN, W_IN] back to 0..255
        for n in range(2):
            if dpa != "off":  # the camera really was perturbed
                assert not np.allclose(mb.sensor2ego[0, n].numpy(), S2E[n], atol=1e-4), (dpa, n)
            else:
                np.testing.assert_allclose(mb.sensor2ego[0, n].numpy(), S2E[n], atol=1e-6)
            A = mb.img_aug[0, n].double().numpy()
            Kb = mb.intrinsics[0, n].double().numpy()
            s2e = mb.sensor2ego[0, n].double().numpy()
            X = _points_ego(S2E[n])  # the markers' points, placed with the stored camera
            cam = (np.c_[X, np.ones(len(X))] @ np.linalg.inv(s2e).T)[:, :3]
            q = cam @ (A @ Kb).T
            uv = q[:, :2] / q[:, 2:3]
            for (u, v), (mu, mv, _) in zip(uv, MARKERS):
                if not (6 <= u <= W_IN - 7 and 6 <= v <= H_IN - 7):
                    continue
                (cu, cv), peak = _centroid(img[n, 0], u, v)
                where = dict(dpa=dpa, flip=flip, resize=resize, crop=crop, rotate=rotate, camera=n, marker=(mu, mv))
                assert peak > 100, where
                assert math.hypot(cu - u, cv - v) < 0.2, (where, (u, v), (cu, cv))
                checked += 1
    assert checked >= len(COMBOS) * 2 * 5
    if dpa == "points":
        assert dg.dpa.stats.counts["applied"] == len(COMBOS) * 2  # every camera's fit was used
