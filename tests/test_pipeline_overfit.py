"""The whole pipeline is geometrically consistent: synthetic data written in a dataset format → reader → batch builder
(image warp, depth targets) → detector (Warp frustum + pooling) → decode → devkit metrics. A detector trained on two
samples (no augmentation) must detect their boxes almost perfectly; any frame or convention mismatch between the
stages (boxes vs BEV grid, lift vs projection, decode vs evaluation) makes this fail."""
import torch

from dgbev_warp.config import apply_method, apply_override, get_preset
from dgbev_warp.eval.metrics import EvalConfig, evaluate_detections
from dgbev_warp.training.trainer import Trainer


def test_overfitting_two_samples_gives_near_perfect_metrics(tmp_path):
    cfg = apply_method(get_preset("cpu_smoke"), "source_only")
    for o in (f"data.synth_dir={tmp_path / 'synth'}", "data.synth_scenes=1", "data.synth_val_scenes=1",
              "data.synth_samples_per_scene=2", "data.input_scale=0.25", "model.context_channels=16",
              # the detector's default widths (cpu_smoke trains narrower ones)
              "model.neck_channels=0", "model.depthnet_channels=0", "model.bev_channels=0",
              "model.bev_neck_channels=0", "model.head_channels=0"):
        apply_override(cfg, o)
    torch.manual_seed(0)
    tr = Trainer(cfg, tmp_path / "run", log=lambda *a, **k: None)
    items = [tr.train_data.dataset[i] for i in range(2)]
    opt = torch.optim.AdamW(tr.model.parameters(), lr=3e-3)
    batch = tr.builder(items, None, tr.model.stride)  # test-time transform: no augmentation
    tr.model.train()
    for _ in range(150):
        out = tr.model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                       depth_scale=batch.depth_scale)
        loss = tr.model.loss(out, batch.gt, batch.depth_targets)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    tr.model.eval()
    with torch.no_grad():
        out = tr.model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                       depth_scale=batch.depth_scale)
        dets = tr.model.decode(out, score_threshold=0.05)
    preds = [{"sample_token": m["sample_token"], **{k: v.numpy() for k, v in d.items()}}
             for d, m in zip(dets, batch.meta)]
    gts = [{"sample_token": m["sample_token"], "centers": m["gt_centers"], "sizes": m["gt_sizes"],
            "yaws": m["gt_yaws"], "velocities": m["gt_velocities"], "labels": m["gt_labels"]} for m in batch.meta]
    assert sum(len(g["labels"]) for g in gts) >= 5  # the scene has vehicles to find
    rep = evaluate_detections(preds, gts, class_names=tr.train_data.class_names, cfg=EvalConfig())
    assert rep["mAP"] > 0.8 and rep["mATE"] < 0.3 and rep["NDS_star"] > 0.75, rep
    # the heading too, front and back included: a sign or frame slip between targets, decode and the devkit's yaw
    # shows here (mAOE ≈ 0.01 rad when the chain is right; a mirrored yaw gives ≈ π/2)
    assert rep["mAOE"] < 0.3 and rep["heading"]["flip_rate"] < 0.1, rep
