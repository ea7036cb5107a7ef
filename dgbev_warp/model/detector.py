"""BEVDepth-style multi-view 3D detector composed of the model modules and the Warp geometry ops.

Convention:
    images ``[B, N, 3, H, W]`` ImageNet-normalised, ``H, W`` multiples of 16 (``dims.input_size`` is the training size); ``intrinsics [B, N, 3, 3]`` of the ORIGINAL
    images; ``img_aug [B, N, 3, 3]`` original px → input px; ``sensor2ego [B, N, 4, 4]`` camera (OpenCV) → ego;
    ``bev_aug [B, 4, 4]`` ego → augmented ego; ``depth_scale [B, N]`` or None (DG-BEV: metric depth = bin × scale).
    Ground truth and detections live in the augmented ego frame (boxes as in ``docs/conventions.md``). Image features
    are at stride 16: ``fH, fW = H/16, W/16``.
"""
from __future__ import annotations

import dataclasses

import torch
from torch.profiler import record_function
from torch import nn

from dgbev_warp.model.bev_encoder import BEVEncoder
from dgbev_warp.model.cam_convs import CAM_CONV_CHANNELS, cam_conv_maps
from dgbev_warp.model.center_decode import decode_heads
from dgbev_warp.model.center_head import CenterHead
from dgbev_warp.model.center_targets import CODE_SIZE, assign_targets
from dgbev_warp.model.depthnet import DepthNet, camera_params
from dgbev_warp.model.fpn import FPNNeck
from dgbev_warp.model.losses import box_l1_loss, depth_loss, gaussian_focal_loss
from dgbev_warp.model.resnet import load_backbone_weights, resnet
from dgbev_warp.model.settings import STRIDE, DetectorConfig, DetectorDims
from dgbev_warp.model.view_transform import ViewTransform, depth_bin_values
from dgbev_warp.ops.validate import FLOATS, check_bool, check_tensor

__all__ = ["DetectorConfig", "DetectorDims", "BEVDepthDetector"]

_REG_ORDER = ("reg", "height", "dim", "rot", "vel")  # matches the CODE_SIZE layout of center_targets


# the CenterPoint training recipe (BEVDepth's), fixed: the loss weights, the per-code box weights (offset xy, z,
# log lwh, sin, cos, vxy), the Gaussian heatmap targets and the decoding
HEATMAP_LOSS_WEIGHT = 1.0
BBOX_LOSS_WEIGHT = 0.25
CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
GAUSSIAN_MIN_OVERLAP = 0.1
GAUSSIAN_MIN_RADIUS = 2
NMS_RADIUS = 1.0  # metres, every class
PRE_MAX = 500  # top-k candidates per sample before NMS
assert len(CODE_WEIGHTS) == CODE_SIZE


class BEVDepthDetector(nn.Module):
    stride = STRIDE  # image-feature stride (the batch builder sizes depth targets with it)

    def __init__(self, cfg: DetectorConfig, dims: DetectorDims):
        """``cfg``: the detector's settings (the experiment's ``model`` section); ``dims``: what the run derives
        (input size, depth bins, classes, velocity)."""
        super().__init__()
        if not isinstance(cfg, DetectorConfig) or not isinstance(dims, DetectorDims):
            raise TypeError(f"BEVDepthDetector(cfg, dims) takes a DetectorConfig and a DetectorDims, got "
                            f"{type(cfg).__name__} and {type(dims).__name__}")
        self.cfg = dataclasses.replace(cfg)  # its own copy (checked): later edits of the experiment's do not reach it
        self.dims = dims
        self.grid = cfg.grid
        self.num_depth_bins = int(depth_bin_values(dims.depth_bins).numel())
        neck = cfg.width("neck_channels")
        self.backbone = resnet(cfg.backbone, width=cfg.backbone_width, out_stages=(2, 3, 4))
        if cfg.backbone_weights:
            load_backbone_weights(self.backbone, cfg.backbone_weights)
        self.neck = FPNNeck(self.backbone.out_channels, [8, 16, 32], neck, out_stride=STRIDE)
        self.depthnet = DepthNet(neck + (CAM_CONV_CHANNELS if cfg.cam_convs else 0), cfg.width("depthnet_channels"),
                                 cfg.context_channels, self.num_depth_bins)
        self.view_transform = ViewTransform(self.grid, dims.depth_bins, stride=STRIDE, backend=cfg.ops_backend)
        self.bev_encoder = BEVEncoder(cfg.context_channels * self.grid.nz, cfg.width("bev_channels"),
                                      neck_channels=cfg.width("bev_neck_channels"))
        self.head = CenterHead(self.bev_encoder.out_channels, dims.num_classes, dims.with_velocity,
                               head_conv=cfg.width("head_channels"))
        self.register_buffer("code_weights", torch.tensor(CODE_WEIGHTS, dtype=torch.float32), persistent=False)

    @property
    def img_channels(self) -> int:
        """Channels of the stride-16 image features (``out["img_feats"]``), what the DIFL head takes."""
        return self.cfg.width("neck_channels")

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

    def forward(self, images, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale=None, fixed_cameras: bool = False,
                camera_digest: bytes | None = None) -> dict:
        """Heads, depth logits, image features and BEV features of a batch. ``fixed_cameras``: the caller promises
        the cameras are those of the previous call (the cached plan is reused unchecked); ``camera_digest``: the
        batch's host digest of these cameras (``ModelBatch.camera_digest``, values checked on the host), with which
        the view transform plans them without reading anything back from the device; None: compared with the cached
        plan's and checked on the device."""
        B, N = self._check_inputs(images, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale)
        H, W = images.shape[-2:]  # any multiple of 16 (a target domain is evaluated at its own input geometry)
        fH, fW = H // STRIDE, W // STRIDE
        # the pooling plan first: its host reads, if any (without a camera digest the camera comparison and the
        # singularity check; a PoolPlan's sizes), then wait only for the batch's image warp on the GPU, not for the
        # image backbone queued after it
        with record_function("detector/plan"):
            plan = self.view_transform.plan(intrinsics, sensor2ego, img_aug, bev_aug, (fH, fW), depth_scale, fixed_cameras,
                                            camera_digest)
        with record_function("detector/backbone+neck"):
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
        with record_function("detector/bev_pool"):
            bev = self.view_transform(depth_prob, context, intrinsics, sensor2ego, img_aug, bev_aug, depth_scale,
                                      fixed_cameras, plan=plan)
        with record_function("detector/bev_encoder+head"):
            heads = self.head(self.bev_encoder(bev))  # each [B, c, Y, X]
        return {"heads": heads, "depth_logits": depth_logits, "img_feats": img_feats, "bev": bev}

    def loss(self, out: dict, gt: list[dict], depth_targets: torch.Tensor | None, *,
             check_depth_targets: bool = True) -> dict[str, torch.Tensor]:
        """Named scalar losses (already weighted) and their sum ``"loss"``; ``depth_targets=None`` → depth loss 0.
        ``check_depth_targets=False`` does not read the targets' range back (:func:`depth_loss`'s ``check``): for
        targets from :func:`~dgbev_warp.model.depth_target.lidar_depth_targets`, in range by construction."""
        check_bool("check_depth_targets", check_depth_targets)
        heads = out["heads"]
        B = heads["heatmap"].shape[0]
        if not isinstance(gt, (list, tuple)) or len(gt) != B:
            raise ValueError(f"gt must be a list of {B} dicts (one per sample), got {type(gt).__name__} of length {len(gt) if hasattr(gt, '__len__') else '?'}")
        cfg = self.cfg
        dev = heads["heatmap"].device
        t = assign_targets(list(gt), self.grid, self.dims.num_classes, dev, GAUSSIAN_MIN_OVERLAP, GAUSSIAN_MIN_RADIUS,
                           cfg.heading_frame)
        heat = gaussian_focal_loss(heads["heatmap"], t["heatmap"]) * HEATMAP_LOSS_WEIGHT
        names = [n for n in _REG_ORDER if n in heads]
        pred = torch.cat([heads[n].flatten(2)[t["batch"], :, t["index"]] for n in names], 1)  # [T, code]
        ncode = pred.shape[1]
        target = t["boxes"][:, :ncode]
        weights = torch.ones_like(target)
        if "vel" in heads:
            weights[:, 8:10] = t["vel_valid"][:, None].float()
        bbox = box_l1_loss(pred, target, weights, self.code_weights[:ncode]) * BBOX_LOSS_WEIGHT
        if depth_targets is None:
            dep = out["depth_logits"].float().sum() * 0.0
        else:
            dep = depth_loss(out["depth_logits"], depth_targets, check=check_depth_targets) * cfg.depth_loss_weight
        return {"loss": heat + bbox + dep, "heatmap": heat, "bbox": bbox, "depth": dep}

    @torch.no_grad()
    def decode(self, out: dict, score_threshold: float = 0.1, max_per_sample: int = 100) -> list[dict[str, torch.Tensor]]:
        return decode_heads(out["heads"], self.grid, score_threshold, max_per_sample, PRE_MAX, NMS_RADIUS,
                            self.cfg.heading_frame)
