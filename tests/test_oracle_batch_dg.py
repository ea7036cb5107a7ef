"""The batch builder's DG quantities for a batch of two samples with their own cameras and LiDAR, from the paper's
formulas (``dg.idd``'s and ``dg.difl``'s docstrings) and the depth-target loop of ``test_oracle_depth_target_batch``:

* IDD scale per camera: ``depth_scale = c / s`` with ``s = sqrt(1/fx'² + 1/fy'²)`` of the network input's
  (augmented) focal lengths and ``c = sqrt(2) / f_in``, ``f_in = f_ref · W_in / 704``;
* DIFL pseudo-domain: the number of thresholds ``<=`` the camera's focal length in 704-wide pixels
  (``sqrt(2)/s · 704 / W_in``);
* depth targets: each sample's from its own LiDAR points, through the augmentation the batch drew.
"""
import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import apply_override, get_preset
from test_oracle_depth_target_batch import _pose, _targets_by_hand
from dgbev_warp.rigs import get_rig


def _cfg():
    cfg = get_preset("cpu_smoke")
    for s in ("method=dgbev", "idd.enabled=true", "difl.enabled=true", "dpa.enabled=false", "data.input_scale=0.125",
              "train.device=cpu", "difl.thresholds=300.0,340.0,450.0,600.0,700.0"):
        apply_override(cfg, s)
    return cfg.validate()


def _item(seed, cams):
    rng = np.random.default_rng(seed)
    K, T, imgs, meta = [], [], [], []
    for i, (w, h, fx, fy) in enumerate(cams):
        K.append(np.array([[fx, 0, w / 2 - 0.5 + i], [0, fy, h / 2 - 0.5], [0, 0, 1]]))
        T.append(_pose(math.pi * i, [0.5 - i, 0.1 * i, 1.5]))
        imgs.append(torch.from_numpy(rng.integers(0, 255, (3, h, w), dtype=np.uint8)))
        meta.append({"name": f"cam{i}", "image_path": "", "intrinsics": K[-1], "sensor2ego": T[-1], "width": w,
                     "height": h})
    r = rng.uniform(3 + 10 * seed, 30 + 10 * seed, 400)
    a = rng.uniform(-math.pi, math.pi, 400)
    lidar = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(0.0, 3.0, 400)].astype(np.float32)
    e = np.zeros((0, 3))
    return {"token": f"s{seed}", "images": imgs, "intrinsics": np.stack(K), "sensor2ego": np.stack(T), "cameras": meta,
            "ego2global": np.eye(4), "lidar": lidar[: 400 - 100 * seed], "gt_centers": e, "gt_sizes": e,
            "gt_yaws": np.zeros(0), "gt_velocities": np.zeros((0, 2)), "gt_labels": np.zeros(0, np.int64),
            "gt_num_lidar_pts": None, "gt_num_radar_pts": None, "gt_attributes": None}


@pytest.mark.parametrize("train", [False, True])
def test_idd_scales_difl_labels_and_depth_targets_of_a_batch_of_two(train):
    from dgbev_warp.pipeline.batch import BatchBuilder
    from dgbev_warp.pipeline.dg_hooks import DGHooks

    cfg = _cfg()
    dg = DGHooks(cfg, get_rig(cfg.train_dataset), torch.device("cpu"))
    bb = BatchBuilder(cfg, get_rig(cfg.train_dataset), torch.device("cpu"), dg)
    items = [_item(0, [(400, 224, 300.0, 330.0), (320, 240, 150.0, 140.0)]),
             _item(1, [(480, 270, 500.0, 480.0), (200, 150, 90.0, 100.0)])]
    rngs = [np.random.default_rng(5), np.random.default_rng(6)] if train else None
    batch = bb(items, rngs, 16, with_depth_targets=True)
    h_in, w_in = cfg.resolved_input_size()
    A = batch.img_aug.double().numpy()  # the drawn resize / crop (/ flip / rotation) of each camera
    K = np.stack([it["intrinsics"] for it in items])
    f_in = dg.f_ref * w_in / 704
    for b in range(2):
        for n in range(2):
            P = A[b, n] @ K[b, n]
            fx, fy = math.hypot(P[0, 0], P[1, 0]), math.hypot(P[0, 1], P[1, 1])  # scale of a similarity-augmented axis
            s = math.sqrt(1 / fx ** 2 + 1 / fy ** 2)
            assert float(batch.depth_scale[b, n]) == pytest.approx(math.sqrt(2) / f_in / s, rel=1e-5)
            if train:
                f704 = math.sqrt(2) / s * 704 / w_in
                want = sum(t <= f704 for t in dg.difl_thresholds)
                assert int(batch.domain_labels[b * 2 + n]) == want
    if train:
        assert len(set(batch.domain_labels.tolist())) > 1
    else:
        assert batch.domain_labels is None
    scale = batch.depth_scale.double().numpy()
    pts = np.zeros((2, 400, 3))
    valid = np.zeros((2, 400), bool)
    for b, it in enumerate(items):
        pts[b, : len(it["lidar"])] = it["lidar"]
        valid[b, : len(it["lidar"])] = True
    want = _targets_by_hand(pts, valid, batch.intrinsics.double().numpy(), batch.sensor2ego.double().numpy(), A,
                            (h_in // 16, w_in // 16), 16, dg.bin_values().double().numpy(), scale)
    got = batch.depth_targets.numpy()
    assert (want >= 0).sum() > 10 and (want[0] != want[1]).any()
    np.testing.assert_array_equal(got, want)


def _hooks(*sets):
    from dgbev_warp.pipeline.dg_hooks import DGHooks

    cfg = _cfg()
    for s in sets:
        apply_override(cfg, s)
    cfg.validate()
    return cfg, DGHooks(cfg, get_rig(cfg.train_dataset), torch.device("cpu"))


def test_each_component_is_switched_and_set_from_the_config():
    cfg, dg = _hooks()
    assert dg.dpa is None  # dpa.enabled=false
    cfg, dg = _hooks("dpa.enabled=true", "dpa.roll_range=0.03", "dpa.yaw_range=0.05", "dpa.pitch_range=0.01",
                     "dpa.mode=closed_form")
    assert (dg.dpa.cfg.yaw_range, dg.dpa.cfg.pitch_range, dg.dpa.cfg.roll_range, dg.dpa.cfg.mode) == \
        (0.05, 0.01, 0.03, "closed_form")
    cfg, dg = _hooks("idd.enabled=false")
    assert dg.f_ref is None and dg.depth_scale(torch.eye(3)[None, None], torch.eye(3)[None, None]) is None


def test_pseudo_domain_counts_and_the_input_width_of_the_labels():
    cfg, dg = _hooks()
    f = torch.tensor([250.0, 320.0, 500.0, 800.0])  # 704-wide pixels at the training input width
    w = dg.input_width
    K = torch.zeros(1, 4, 3, 3)
    K[0, :, 0, 0] = K[0, :, 1, 1] = f * w / 704
    K[0, :, 2, 2] = 1.0
    A = torch.eye(3).expand(1, 4, 3, 3).contiguous()
    assert dg.domain_labels(K, A).tolist() == [0, 1, 3, 5]  # thresholds 300, 340, 450, 600, 700
    assert dg.domain_labels(K, A, input_width=2 * w).tolist() == [0, 0, 0, 2]  # 125, 160, 250, 400 at 704 wide
    dg.count_labels(K, A)
    dg.count_labels(K[:, :2].contiguous(), A[:, :2].contiguous())
    assert dg.label_counts.tolist() == [2, 2, 0, 1, 0, 1]  # one bin per pseudo-domain: thresholds + 1
    _, off = _hooks("difl.enabled=false")
    assert off.domain_labels(K, A) is None


def test_the_domain_loss_uses_the_batchs_labels_and_its_weight():
    from types import SimpleNamespace

    from dgbev_warp.pipeline.batch import BatchBuilder

    losses = {}
    for weight in (1.0, 2.5):
        cfg, dg = _hooks(f"difl.loss_weight={weight}", "model.backbone_width=8", "model.context_channels=8",
                         "model.neck_channels=16", "model.depthnet_channels=16", "model.bev_channels=16",
                         "model.bev_neck_channels=8", "model.head_channels=8")
        torch.manual_seed(0)
        model = dg.build_model(SimpleNamespace(class_names=["vehicle"], has_velocity=False), cfg)
        assert "domain_head.classifier.fc.weight" in dict(model.named_parameters()) or \
            any(k.startswith("domain_head.") for k in model.state_dict())
        bb = BatchBuilder(cfg, get_rig(cfg.train_dataset), torch.device("cpu"), dg)
        batch = bb([_item(0, [(400, 224, 300.0, 330.0), (320, 240, 150.0, 140.0)])], [np.random.default_rng(1)], 16,
                   with_depth_targets=False)
        out = model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                    depth_scale=batch.depth_scale)
        losses[weight] = float(dg.extra_losses(model, out, batch, 1)["loss_domain"])
        other = batch._replace(domain_labels=(batch.domain_labels + 2) % 6) if hasattr(batch, "_replace") else None
        if other is None:
            import dataclasses

            other = dataclasses.replace(batch, domain_labels=(batch.domain_labels + 2) % 6)
        losses[(weight, "other")] = float(dg.extra_losses(model, out, other, 1)["loss_domain"])
    assert math.isfinite(losses[1.0]) and losses[1.0] > 0
    assert losses[2.5] == pytest.approx(2.5 * losses[1.0], rel=1e-5)
    assert losses[(1.0, "other")] != pytest.approx(losses[1.0], rel=1e-3)


def test_dpa_turns_each_training_camera_within_its_ranges_and_keeps_its_position():
    from dgbev_warp.pipeline.batch import BatchBuilder

    cfg, dg = _hooks("dpa.enabled=true", "dpa.mode=closed_form", "dpa.yaw_range=0.05", "dpa.pitch_range=0.03",
                     "dpa.roll_range=0.0")
    bb = BatchBuilder(cfg, get_rig(cfg.train_dataset), torch.device("cpu"), dg)
    items = [_item(0, [(400, 224, 300.0, 330.0), (320, 240, 150.0, 140.0)]),
             _item(1, [(480, 270, 500.0, 480.0), (200, 150, 90.0, 100.0)])]
    batch = bb(items, [np.random.default_rng(3), np.random.default_rng(4)], 16, with_depth_targets=False)
    turned = 0
    for b, it in enumerate(items):
        for n in range(2):
            R0, R1 = it["sensor2ego"][n][:3, :3], batch.sensor2ego[b, n, :3, :3].double().numpy()
            np.testing.assert_allclose(batch.sensor2ego[b, n, :3, 3].numpy(), it["sensor2ego"][n][:3, 3], atol=1e-6)
            angle = math.acos(max(-1.0, min(1.0, (np.trace(R0.T @ R1) - 1) / 2)))
            assert angle <= math.hypot(0.05, 0.03) + 1e-5
            turned += angle > 1e-4
    assert turned >= 3
