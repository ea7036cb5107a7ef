"""End-to-end BEVDepth detector: output shapes, input validation, loss, overfitting one tiny batch, decode."""
import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.detector import BEVDepthDetector, DetectorConfig, DetectorDims
from test_model_view_transform import rig

GRID = BEVGrid((-16.0, 16.0, 1.0), (-16.0, 16.0, 1.0), (-5.0, 3.0, 8.0))


DIMS = dict(input_size=(64, 176), depth_bins=(1.0, 33.0, 2.0), num_classes=2, with_velocity=True)


def tiny(**kw):
    """A tiny detector's (settings, dimensions); ``kw`` replaces either's fields."""
    base = dict(backbone="resnet18", backbone_width=8, context_channels=8, neck_channels=16, depthnet_channels=16,
                grid_xbound=GRID.xbound, grid_ybound=GRID.ybound, grid_zbound=GRID.zbound, ops_backend="warp",
                bev_channels=8, bev_neck_channels=8, head_channels=8)
    dims = dict(DIMS)
    for k, v in kw.items():
        (dims if k in DIMS else base)[k] = v
    return DetectorConfig(**base), DetectorDims(**dims)


def batch(device, B=1):
    K, E, A, bev = rig(B=B, device=device)
    images = torch.randn(B, 2, 3, 64, 176, device=device)
    gt = [{
        "centers": torch.tensor([[8.0, 1.0, 0.5], [-9.0, -2.0, 0.7]]),
        "sizes": torch.tensor([[4.2, 1.9, 1.6], [0.8, 0.7, 1.8]]),
        "yaws": torch.tensor([0.2, -1.0]),
        "velocities": torch.tensor([[3.0, 0.0], [float("nan"), float("nan")]]),
        "labels": torch.tensor([0, 1]),
    } for _ in range(B)]
    depth_t = torch.randint(-1, 16, (B, 2, 4, 11), device=device)
    return (images, K, E, A, bev), gt, depth_t


def test_forward_shapes_and_loss(device):
    model = BEVDepthDetector(*tiny()).to(device)
    inputs, gt, depth_t = batch(device, B=2)
    out = model(*inputs)
    assert out["depth_logits"].shape == (2, 2, 16, 4, 11)
    assert out["img_feats"].shape == (4, 16, 4, 11)
    assert model.stride == 16 and model.dims.feat_size == (4, 11)
    assert out["bev"].shape == (2, 8, 32, 32)
    assert out["heads"]["heatmap"].shape == (2, 2, 32, 32) and out["heads"]["vel"].shape == (2, 2, 32, 32)
    losses = model.loss(out, gt, depth_t)
    assert set(losses) >= {"loss", "heatmap", "bbox", "depth"}
    assert all(torch.isfinite(v) and v.dim() == 0 for v in losses.values())
    assert torch.allclose(losses["loss"], losses["heatmap"] + losses["bbox"] + losses["depth"])
    assert float(model.loss(out, gt, None)["depth"].detach()) == 0.0
    unchecked = model.loss(out, gt, depth_t, check_depth_targets=False)  # the same losses, the range not read back
    assert all(torch.equal(unchecked[k], losses[k]) for k in losses)
    with pytest.raises(TypeError, match=r"^check_depth_targets must be True or False"):
        model.loss(out, gt, depth_t, check_depth_targets="no")
    losses["loss"].backward()
    assert model.backbone.conv1.weight.grad.abs().sum() > 0  # gradient reaches the image backbone through the BEV


def test_overfit_one_batch():
    torch.manual_seed(0)
    model = BEVDepthDetector(*tiny())
    inputs, gt, depth_t = batch(torch.device("cpu"))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    hist = []
    for _ in range(20):
        losses = model.loss(model(*inputs, fixed_cameras=True), gt, depth_t)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        hist.append({k: float(v.detach()) for k, v in losses.items()})
    assert all(torch.isfinite(torch.tensor(h["loss"])) for h in hist)
    assert model.view_transform.plan_builds == 1
    assert hist[-1]["loss"] < 0.5 * hist[0]["loss"], [round(h["loss"], 3) for h in hist]
    for k in ("heatmap", "bbox", "depth"):
        assert hist[-1][k] < hist[0][k], k
    model.eval()
    dets = model.decode(model(*inputs), score_threshold=0.0, max_per_sample=5)
    assert len(dets) == 1 and set(dets[0]) == {"centers", "sizes", "yaws", "velocities", "scores", "labels"}
    assert dets[0]["centers"].shape == (5, 3) and dets[0]["velocities"].shape == (5, 2)


def test_bf16_autocast_forward_loss_backward(device):
    model = BEVDepthDetector(*tiny()).to(device)
    inputs, gt, depth_t = batch(device)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
        out = model(*inputs)
        losses = model.loss(out, gt, depth_t)
    assert out["bev"].dtype == torch.float32  # the ops run in float32
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert torch.isfinite(model.backbone.conv1.weight.grad).all()
    assert len(model.decode(out)) == 1


def test_config_and_input_validation(device):
    with pytest.raises(ValueError, match="input_size"):
        tiny(input_size=(60, 176))
    with pytest.raises(ValueError, match="ops_backend"):
        tiny(ops_backend="cuda")
    with pytest.raises(ValueError, match="backbone"):
        tiny(backbone="vgg")
    model = BEVDepthDetector(*tiny(with_velocity=False)).to(device)
    (images, K, E, A, bev), gt, depth_t = batch(device)
    with pytest.raises(ValueError, match="images: height and width must be multiples of 16"):
        model(images[..., :60, :160], K, E, A, bev)  # (any multiple of 16 is accepted: targets keep their geometry)
    with pytest.raises(ValueError, match="sensor2ego"):
        model(images, K, E[:, :1], A, bev)
    with pytest.raises(TypeError, match="intrinsics"):
        model(images, K.long(), E, A, bev)
    with pytest.raises(ValueError, match="depth_scale"):
        model(images, K, E, A, bev, depth_scale=torch.ones(1, 3, device=device))
    out = model(images, K, E, A, bev)
    assert "vel" not in out["heads"]
    assert torch.isfinite(model.loss(out, gt, depth_t)["bbox"])
    with pytest.raises(ValueError, match="gt must be a list of 1"):
        model.loss(out, gt * 2, depth_t)


def test_backbone_weights_from_config(tmp_path):
    src = BEVDepthDetector(*tiny()).backbone
    torch.nn.init.constant_(src.conv1.weight, 0.125)
    torch.save(src.state_dict(), tmp_path / "r18.pth")
    model = BEVDepthDetector(*tiny(backbone_weights=str(tmp_path / "r18.pth")))
    assert torch.all(model.backbone.conv1.weight == 0.125)
