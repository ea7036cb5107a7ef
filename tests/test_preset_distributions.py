"""What each preset actually feeds the network: focal lengths, lifted depth ranges, pseudo-domain labels and the
evaluation crop, measured through the real batch builder and DG hooks on the synthetic rigs' cameras (no rendering:
only the image sizes and calibrations matter here)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import PRESETS, apply_method, get_preset
from dgbev_warp.data.synth.rigs import get_rig
from dgbev_warp.pipeline.batch import BatchBuilder
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.training.table1 import PAIRS, scale_config

CPU = torch.device("cpu")
TASKS = ("lyft2nus", "nus2lyft", "nus2waymo", "waymo2nus", "cpu_smoke")
EVAL_RANGE = 50.0  # metres, the paper's [-50 m, 50 m]


def _items(rig_name: str, synth_scale: float, n: int) -> list[dict]:
    """``n`` items of the rig's cameras at the render scale, without boxes (image content is not used)."""
    rig = get_rig(rig_name).scaled(synth_scale)
    item = {
        "images": [torch.zeros((3, c.height, c.width), dtype=torch.uint8) for c in rig.cameras],
        "intrinsics": np.stack([c.intrinsics for c in rig.cameras]),
        "sensor2ego": np.stack([c.sensor2ego for c in rig.cameras]),
        "gt_centers": np.zeros((0, 3)), "gt_sizes": np.zeros((0, 3)), "gt_yaws": np.zeros(0),
        "gt_velocities": np.zeros((0, 2)), "gt_labels": np.zeros(0, dtype=np.int64), "gt_num_lidar_pts": None,
        "gt_num_radar_pts": None, "gt_attributes": None, "token": "t", "cameras": [], "lidar": np.zeros((0, 3)),
    }
    return [item] * n


def _train_cameras(cfg, n_samples: int = 96, seed: int = 0):
    """(K, img_aug, input width) of ``n_samples`` training samples' cameras, augmented as the trainer does."""
    dg = DGHooks(cfg, get_rig(cfg.train_dataset), CPU)
    builder = BatchBuilder(cfg, get_rig(cfg.train_dataset), CPU, dg)
    items = _items(cfg.train_dataset, cfg.data.synth_scale, n_samples)
    rngs = [np.random.default_rng([seed, i, 7]) for i in range(n_samples)]
    host = builder.prepare(items, rngs)
    return dg, torch.from_numpy(host.K), torch.from_numpy(host.img_aug), builder.input_hw


def _eval_cameras(cfg, dataset: str):
    dg = DGHooks(cfg, get_rig(cfg.train_dataset), CPU)
    builder = BatchBuilder(cfg, get_rig(dataset), CPU, dg)
    host = builder.prepare(_items(dataset, cfg.data.synth_scale, 1), None)
    return dg, torch.from_numpy(host.K), torch.from_numpy(host.img_aug), builder.input_hw


def _presets_under_test():
    for name in TASKS:
        yield name, get_preset(name)
    for pair in PAIRS:
        yield f"table1_cpu/{pair}", scale_config(pair, "dgbev", 0, "cpu")[0]


@pytest.mark.parametrize("name,cfg", list(_presets_under_test()), ids=lambda v: v if isinstance(v, str) else "")
def test_lifted_depth_range_covers_the_evaluation_range_on_source_and_target(name, cfg):
    """Every camera's bins, lifted with its depth scale, reach from near the camera to beyond 50 m — during
    training (augmented source cameras) and at evaluation (source and target at their own input geometry)."""
    cfg = apply_method(cfg, "dgbev")
    views = [("train", *_train_cameras(cfg))] + [(f"eval {d}", *_eval_cameras(cfg, d))
                                                for d in (cfg.data.source, cfg.data.target)]
    for what, dg, K, A, (h_in, w_in) in views:
        scale = dg.depth_scale(K, A, w_in)  # [B, N]
        lo, hi, step = dg.depth_bins
        last = lo + (round((hi - lo) / step) - 1) * step
        far, near = (last * scale).min().item(), (lo * scale).max().item()
        assert far > EVAL_RANGE, f"{name} {what}: the farthest lifted depth of some camera is {far:.1f} m"
        assert near < 4.0, f"{name} {what}: the nearest lifted depth of some camera is {near:.2f} m"


def _label_hist(cfg) -> np.ndarray:
    dg, K, A, (_, w_in) = _train_cameras(cfg, n_samples=400)  # an epoch of the default synthetic set
    labels = dg.pseudo_domains(K, A, w_in)
    return np.bincount(labels.numpy(), minlength=len(dg.difl_thresholds) + 1) / labels.numel()


@pytest.mark.parametrize("task", ["lyft2nus", "nus2lyft", "nus2waymo", "waymo2nus"])
def test_pseudo_domain_histogram_does_not_depend_on_input_or_render_scale(task):
    ref = _label_hist(get_preset(task))
    for input_scale, synth_scale in ((0.5, 0.5), (0.25, 0.25), (1.0, 1.0), (0.5, 0.125)):
        cfg = get_preset(task)
        cfg.data.input_scale, cfg.data.synth_scale = input_scale, synth_scale
        got = _label_hist(cfg)
        assert np.abs(got - ref).max() < 0.02, (task, input_scale, synth_scale, got.round(3), ref.round(3))


@pytest.mark.parametrize("name,cfg", list(_presets_under_test()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_pseudo_domain_is_populated(name, cfg):
    """Each focal-length class holds >= 2 % of a training epoch's cameras (the domain loss has a signal)."""
    hist = _label_hist(apply_method(cfg, "dgbev"))
    assert hist.min() >= 0.02, f"{name}: pseudo-domain fractions {hist.round(3)}"


def _ground_points(s2e: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Pixels ``[M, 2]`` of the ground points (z = 0, 1 m grid, 2 m <= range, |x|, |y| <= 50 m) in front of the
    camera and inside its original image."""
    g = np.arange(-EVAL_RANGE, EVAL_RANGE + 1e-6, 1.0)
    x, y = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) >= 2.0]
    cam = (pts - s2e[:3, 3]) @ s2e[:3, :3]  # ego -> camera (R^T (p - t))
    cam = cam[cam[:, 2] > 0.5]
    uvw = cam @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    h, w = hw
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    return uv[inside]


@pytest.mark.parametrize("task", TASKS)
def test_evaluation_crop_keeps_every_visible_ground_point(task):
    """Each domain is evaluated at its own input geometry: a vehicle's bottom centre on the ground within 50 m that
    the original image shows is inside the network input too (never cropped away)."""
    cfg = get_preset(task)
    for method in ("source_only", "oracle"):
        cfg = apply_method(cfg, method)
        for dataset in (cfg.data.source, cfg.data.target):
            rig = get_rig(dataset).scaled(cfg.data.synth_scale)
            _, _, A, (h_in, w_in) = _eval_cameras(cfg, dataset)
            for n, cam in enumerate(rig.cameras):
                uv = _ground_points(cam.sensor2ego, cam.intrinsics, (cam.height, cam.width))
                assert len(uv) > 50, (task, dataset, cam.name)
                q = np.c_[uv, np.ones(len(uv))] @ A[0, n].numpy().T
                q = q[:, :2] / q[:, 2:3]
                lost = ~((q[:, 0] >= -0.5) & (q[:, 0] <= w_in - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h_in - 0.5))
                assert not lost.any(), (f"{task} ({method}) evaluating {dataset} at {h_in}x{w_in}: {int(lost.sum())} "
                                        f"of {len(uv)} visible ground points of {cam.name} cropped away")


def test_resize_range_is_the_papers_at_native_width():
    """At the paper's input width and the dataset's native width the multiplicative range is the paper's
    [W_in/W - 0.04, W_in/W + 0.18] (nuScenes), whatever resolution the images are stored at."""
    for synth_scale in (1.0, 0.5, 0.25):
        cfg = get_preset("nus2lyft")
        cfg.data.synth_scale = synth_scale
        _, K, A, (_, w_in) = _train_cameras(cfg, n_samples=200)
        native = get_rig("nuscenes").cameras[0]
        stored_w = get_rig("nuscenes").scaled(synth_scale).cameras[0].width
        r = A[:, 0, 0, 0].abs().numpy()  # |cos| * resize: rotation <= 5.4 deg, so within 0.5 % of the resize
        s_native = r * stored_w / native.width  # the resize that the same input would need from the native image
        assert s_native.min() > 704 / 1600 - 0.04 - 0.003 and s_native.max() < 704 / 1600 + 0.18 + 0.001
        assert s_native.min() < 704 / 1600 - 0.03 and s_native.max() > 704 / 1600 + 0.17
        assert math.isclose(w_in, 704)
