"""BEVDepth-style multi-view 3D detector composed of the model modules and the Warp geometry ops.

Convention:
    images ``[B, N, 3, H, W]`` ImageNet-normalised, ``H, W`` multiples of 16 (``input_size`` is the training size); ``intrinsics [B, N, 3, 3]`` of the ORIGINAL
    images; ``img_aug [B, N, 3, 3]`` original px → input px; ``sensor2ego [B, N, 4, 4]`` camera (OpenCV) → ego;
    ``bev_aug [B, 4, 4]`` ego → augmented ego; ``depth_scale [B, N]`` or None (DG-BEV: metric depth = bin × scale).
    Ground truth and detections live in the augmented ego frame (boxes as in ``docs/conventions.md``). Image features
    are at stride 16: ``fH, fW = H/16, W/16``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.bev_encoder import BEVEncoder
from dgbev_warp.model.cam_convs import CAM_CONV_CHANNELS, cam_conv_maps
from dgbev_warp.model.center_decode import decode_heads
from dgbev_warp.model.center_head import CenterHead
from dgbev_warp.constants import BACKBONES
from dgbev_warp.model.center_targets import CODE_SIZE, HEADING_FRAMES, assign_targets
from dgbev_warp.model.depthnet import DepthNet, camera_params
from dgbev_warp.model.fpn import FPNNeck
from dgbev_warp.model.losses import box_l1_loss, depth_loss, gaussian_focal_loss
from dgbev_warp.model.resnet import load_backbone_weights, resnet
from dgbev_warp.model.view_transform import BACKENDS, ViewTransform, depth_bin_values
from dgbev_warp.ops.validate import FLOATS, check_tensor

__all__ = ["DetectorConfig", "BEVDepthDetector"]

STRIDE = 16
_REG_ORDER = ("reg", "height", "dim", "rot", "vel")  # matches the CODE_SIZE layout of center_targets


@dataclass
class DetectorConfig:
    backbone: str = "resnet18"  # "resnet18" | "resnet50"
    backbone_weights: str | None = None  # local torchvision-layout checkpoint (.pth/.pt/.safetensors); never downloaded
    backbone_width: int = 64  # 64 = torchvision; smaller only for tests
    input_size: tuple[int, int] = (256, 704)  # (H, W), multiples of 16
    depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5)  # (min, max, step) → D = 112
    context_channels: int = 80
    neck_channels: int = 256  # stride-16 image feature channels (C_img of out["img_feats"])
    depthnet_channels: int = 256  # DepthNet mid channels
    grid: BEVGrid = field(default_factory=BEVGrid)
    num_classes: int = 1
    with_velocity: bool = True
    ops_backend: str = "warp"  # "warp" | "torch"
    bev_channels: int = 160  # BEV encoder base channels
    bev_neck_channels: int = 64  # BEV encoder output = 4 × this
    head_channels: int = 64
    depth_loss_weight: float = 3.0
    heatmap_loss_weight: float = 1.0
    bbox_loss_weight: float = 0.25
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)  # off xy, z, log lwh, sin, cos, vxy
    gaussian_min_overlap: float = 0.1
    gaussian_min_radius: int = 2
    nms_radius: float | tuple[float, ...] = 1.0  # metres, one or per class
    pre_max: int = 500  # top-k candidates per sample before NMS
    cam_convs: bool = False  # CAM-Convs baseline: camera maps concatenated to the DepthNet input (model/cam_convs.py)
    heading_frame: str = "ray"  # regressed heading: "ray" (relative to the ego→centre ray) | "ego" (center_targets.py)

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"DetectorConfig.backbone must be 'resnet18' or 'resnet50', got {self.backbone!r}")
        if self.ops_backend not in BACKENDS:
            raise ValueError(f"DetectorConfig.ops_backend must be one of {BACKENDS}, got {self.ops_backend!r}")
        h, w = self.input_size
        if h <= 0 or w <= 0 or h % STRIDE or w % STRIDE:
            raise ValueError(f"DetectorConfig.input_size must be positive multiples of {STRIDE}, got {self.input_size}")
        if len(self.code_weights) != CODE_SIZE:
            raise ValueError(f"DetectorConfig.code_weights must have {CODE_SIZE} entries, got {len(self.code_weights)}")
        if self.num_classes < 1:
            raise ValueError(f"DetectorConfig.num_classes must be >= 1, got {self.num_classes}")
        depth_bin_values(self.depth_bins)  # validates
        if self.heading_frame not in HEADING_FRAMES:
            raise ValueError(f"DetectorConfig.heading_frame must be one of {HEADING_FRAMES}, got {self.heading_frame!r}")

    @property
    def feat_size(self) -> tuple[int, int]:
        return (self.input_size[0] // STRIDE, self.input_size[1] // STRIDE)

    @property
    def num_depth_bins(self) -> int:
        return int(depth_bin_values(self.depth_bins).numel())


class BEVDepthDetector(nn.Module):
    stride = STRIDE  # image-feature stride (the batch builder sizes depth targets with it)

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = resnet(cfg.backbone, width=cfg.backbone_width, out_stages=(2, 3, 4))
        if cfg.backbone_weights:
            load_backbone_weights(self.backbone, cfg.backbone_weights)
        self.neck = FPNNeck(self.backbone.out_channels, [8, 16, 32], cfg.neck_channels, out_stride=STRIDE)
        self.depthnet = DepthNet(cfg.neck_channels + (CAM_CONV_CHANNELS if cfg.cam_convs else 0), cfg.depthnet_channels,
                                 cfg.context_channels, cfg.num_depth_bins)
        self.view_transform = ViewTransform(cfg.grid, cfg.depth_bins, stride=STRIDE, backend=cfg.ops_backend)
        self.bev_encoder = BEVEncoder(cfg.context_channels * cfg.grid.nz, cfg.bev_channels, neck_channels=cfg.bev_neck_channels)
        self.head = CenterHead(self.bev_encoder.out_channels, cfg.num_classes, cfg.with_velocity, head_conv=cfg.head_channels)
        self.register_buffer("code_weights", torch.tensor(cfg.code_weights, dtype=torch.float32), persistent=False)

    def _check_inputs(self, images, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale):
        dims: dict[str, int] = {}
        check_tensor("images", images, ("B", "N", 3, "H", "W"), dtypes=(torch.float32, torch.float16, torch.bfloat16), contiguous=False, dims=dims)
        if dims["H"] % STRIDE or dims["W"] % STRIDE:
            raise ValueError(f"images: height and width must be multiples of {STRIDE}, got {dims['H']} x {dims['W']}")
        dev = images.device
        check_tensor("intrinsics", intrinsics, ("B", "N", 3, 3), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
        check_tensor("sensor2ego", sensor2ego, ("B", "N", 4, 4), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
        check_tensor("img_aug", img_aug, ("B", "N", 3, 3), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
        check_tensor("bev_aug", bev_aug, ("B", 4, 4), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
        if depth_scale is not None:
            check_tensor("depth_scale", depth_scale, ("B", "N"), dtypes=FLOATS, device=dev, contiguous=False, dims=dims)
        return dims["B"], dims["N"]

    def forward(self, images, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale=None, fixed_cameras: bool = False) -> dict:
        B, N = self._check_inputs(images, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale)
        H, W = images.shape[-2:]  # any multiple of 16 (a target domain is evaluated at its own input geometry)
        fH, fW = H // STRIDE, W // STRIDE
        # the pooling plan first: its host reads (camera comparison, singularity check, plan sizes) then wait only for
        # the batch's image warp on the GPU, not for the image backbone queued after it
        plan = self.view_transform.plan(intrinsics, sensor2ego, img_aug, bev_aug, (fH, fW), depth_scale, fixed_cameras)
        feats = self.backbone(images.reshape(B * N, 3, H, W))
        img_feats = self.neck(feats, input_hw=(H, W))  # [B*N, C_img, fH, fW]
        cam = camera_params(intrinsics, sensor2ego, img_aug, bev_aug).reshape(B * N, -1)  # [B*N, P]
        depth_in = img_feats
        if self.cfg.cam_convs:  # [B*N, C_img + 6, fH, fW]
            maps = cam_conv_maps(intrinsics, img_aug, (fH, fW), STRIDE).to(img_feats.dtype)
            depth_in = torch.cat([img_feats, maps.to(memory_format=torch.channels_last)
                                  if img_feats.is_contiguous(memory_format=torch.channels_last) else maps], 1)
        depth_logits, ctx = self.depthnet(depth_in, cam)  # [B*N, D, fH, fW], [B*N, C, fH, fW]
        D, C = depth_logits.shape[1], ctx.shape[1]
        depth_logits = depth_logits.reshape(B, N, D, fH, fW)
        depth_prob = depth_logits.float().softmax(2)  # [B, N, D, fH, fW]
        context = ctx.reshape(B, N, C, fH, fW).permute(0, 1, 3, 4, 2)  # [B, N, fH, fW, C]
        bev = self.view_transform(depth_prob, context, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale, fixed_cameras,
                                  plan=plan)
        heads = self.head(self.bev_encoder(bev))  # each [B, c, Y, X]
        return {"heads": heads, "depth_logits": depth_logits, "img_feats": img_feats, "bev": bev}

    def loss(self, out: dict, gt: list[dict], depth_targets: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """Named scalar losses (already weighted) and their sum ``"loss"``; ``depth_targets=None`` → depth loss 0."""
        heads = out["heads"]
        B = heads["heatmap"].shape[0]
        if not isinstance(gt, (list, tuple)) or len(gt) != B:
            raise ValueError(f"gt must be a list of {B} dicts (one per sample), got {type(gt).__name__} of length {len(gt) if hasattr(gt, '__len__') else '?'}")
        cfg = self.cfg
        dev = heads["heatmap"].device
        t = assign_targets(list(gt), cfg.grid, cfg.num_classes, dev, cfg.gaussian_min_overlap, cfg.gaussian_min_radius,
                           cfg.heading_frame)
        heat = gaussian_focal_loss(heads["heatmap"], t["heatmap"]) * cfg.heatmap_loss_weight
        names = [n for n in _REG_ORDER if n in heads]
        pred = torch.cat([heads[n].flatten(2)[t["batch"], :, t["index"]] for n in names], 1)  # [T, code]
        ncode = pred.shape[1]
        target = t["boxes"][:, :ncode]
        weights = torch.ones_like(target)
        if "vel" in heads:
            weights[:, 8:10] = t["vel_valid"][:, None].float()
        bbox = box_l1_loss(pred, target, weights, self.code_weights[:ncode]) * cfg.bbox_loss_weight
        if depth_targets is None:
            dep = out["depth_logits"].float().sum() * 0.0
        else:
            dep = depth_loss(out["depth_logits"], depth_targets) * cfg.depth_loss_weight
        return {"loss": heat + bbox + dep, "heatmap": heat, "bbox": bbox, "depth": dep}

    @torch.no_grad()
    def decode(self, out: dict, score_threshold: float = 0.1, max_per_sample: int = 100) -> list[dict[str, torch.Tensor]]:
        r = self.cfg.nms_radius
        return decode_heads(out["heads"], self.cfg.grid, score_threshold, max_per_sample, self.cfg.pre_max,
                            r if isinstance(r, (int, float)) else list(r), self.cfg.heading_frame)
