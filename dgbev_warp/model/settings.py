"""The detector's settings, torch-free: :class:`DetectorConfig` (what a user sets: the experiment config's ``model``
section, ``--set model.X=...``) and :class:`DetectorDims` (what a run derives from its rig and data: the input
size, the depth bins, the classes, velocity). :class:`~dgbev_warp.model.detector.BEVDepthDetector` takes both.

Field metadata (``eval``, ``stored``, ...) are the config's compatibility rules (``dgbev_warp.config.schema``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dgbev_warp.constants import BACKBONES, HEADING_FRAMES, OPS_BACKENDS  # noqa: F401 (the Literal annotations)
from dgbev_warp.grid import BEVGrid
from dgbev_warp.typed_fields import check_types, setting

__all__ = ["DEFAULT_WIDTHS", "STRIDE", "DetectorConfig", "DetectorDims"]

STRIDE = 16  # image-feature stride: network inputs are multiples of it

# the stage widths a 0 in DetectorConfig stands for: those of a full ResNet detector (BEVDepth's)
DEFAULT_WIDTHS = {"neck_channels": 256, "depthnet_channels": 256, "bev_channels": 160, "bev_neck_channels": 64,
                  "head_channels": 64}


@dataclass
class DetectorConfig:
    """The detector's settings (the experiment's ``model`` section). A width of 0 is the default of
    :data:`DEFAULT_WIDTHS` (:meth:`width`); the BEV grid is :attr:`grid`; ``depth_step`` and
    ``metric_depth_range`` are what a run derives the depth bins from (with IDD: the rig's range in ``depth_step``
    units; without: these metres; ``DetectorDims.depth_bins``)."""

    backbone: Literal[BACKBONES] = "resnet50"
    # local checkpoint file (torchvision layout: .pth/.pt/.safetensors); nothing is downloaded
    backbone_weights: str | None = setting(None, eval=True)
    backbone_width: int = 64  # stem width (64 = the standard ResNet); CPU presets and tests use less
    context_channels: int = 80
    depth_step: float = 0.5
    metric_depth_range: tuple[float, float] = (2.0, 58.0)  # bins without IDD (BEVDepth), metres
    grid_xbound: tuple[float, float, float] = (-51.2, 51.2, 0.8)  # (min, max, step) metres, ego frame
    grid_ybound: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    grid_zbound: tuple[float, float, float] = (-5.0, 3.0, 8.0)
    bev_channels: int = 0  # BEV encoder base channels; 0 = DEFAULT_WIDTHS (and for the four below)
    neck_channels: int = 0  # stride-16 image feature channels (C_img of out["img_feats"])
    depthnet_channels: int = 0  # DepthNet mid channels
    bev_neck_channels: int = 0  # BEV encoder output = 4 x this
    head_channels: int = 0  # detection head conv channels
    # "torch": the pure-torch reference ops (frustum, pooling and the batch image warp)
    ops_backend: Literal[OPS_BACKENDS] = setting("warp", eval=True)
    depth_loss_weight: float = setting(3.0, eval=True)
    # every BatchNorm in eval mode while training (BEVDet's norm_eval): per-sample forward
    freeze_bn: bool = setting(False, eval=True)
    cam_convs: bool = False  # CAM-Convs: camera maps into the DepthNet (the camconvs method; model/cam_convs.py)
    # the head regresses yaw relative to the ego→box ray ("ray") or as is ("ego"); docs/method.md,
    # model/center_targets.py. A stored config written before the key existed was trained with "ego"
    heading_frame: Literal[HEADING_FRAMES] = setting("ray", stored="ego")

    def __post_init__(self):
        self.check()

    def check(self, where: str = "DetectorConfig") -> "DetectorConfig":
        """Every field against its annotation (the choices are its ``Literal`` types) and its range; a
        ``ValueError`` names the field as ``where.field``."""
        check_types(self, where + ".")
        for name in ("backbone_width", "context_channels", "depth_step"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{where}.{name} must be a positive finite number, got {v!r}")
        for name in DEFAULT_WIDTHS:
            if getattr(self, name) < 0:
                raise ValueError(f"{where}.{name} must be an integer >= 0 (0 = the detector's default, "
                                 f"{DEFAULT_WIDTHS[name]}), got {getattr(self, name)!r}")
        if not (math.isfinite(self.depth_loss_weight) and self.depth_loss_weight >= 0):
            raise ValueError(f"{where}.depth_loss_weight must be a finite number >= 0, got {self.depth_loss_weight!r}")
        for name in ("grid_xbound", "grid_ybound", "grid_zbound"):
            lo, hi, step = getattr(self, name)
            if not (all(math.isfinite(v) for v in (lo, hi, step)) and hi > lo and step > 0):
                raise ValueError(f"{where}.{name} must be (min, max, step) of finite numbers with max > min and "
                                 f"step > 0, got {(lo, hi, step)!r}")
            cells = (hi - lo) / step
            if not (math.isfinite(cells) and math.isclose(cells, round(cells), rel_tol=1e-6) and round(cells) >= 1):
                raise ValueError(f"{where}.{name} must span a whole number of cells ((max - min) / step = {cells:.6g}; "
                                 f"the grid would reach past max), got {(lo, hi, step)!r}")
        lo, hi = self.metric_depth_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo and hi - lo >= self.depth_step):
            raise ValueError(f"{where}.metric_depth_range must be (min, max) in metres, finite, 0 <= min and max - "
                             f"min >= {where}.depth_step ({self.depth_step}: at least two bins), got {(lo, hi)!r}")
        return self

    def width(self, name: str) -> int:
        """The channels of stage ``name`` (a key of :data:`DEFAULT_WIDTHS`): the field, or its default when 0."""
        return getattr(self, name) or DEFAULT_WIDTHS[name]

    @property
    def grid(self) -> BEVGrid:
        return BEVGrid(self.grid_xbound, self.grid_ybound, self.grid_zbound)


@dataclass(frozen=True)
class DetectorDims:
    """What a run derives for the detector: ``input_size`` (H, W) of the training input, multiples of
    :data:`STRIDE` (``ExperimentConfig.resolved_input_size``); ``depth_bins`` (min, max, step) of the depth
    distribution (metres, or IDD's scale-invariant units: ``DGHooks``); the number of classes and whether the
    head regresses velocity (the training data's)."""

    input_size: tuple[int, int] = (256, 704)
    depth_bins: tuple[float, float, float] = (2.0, 58.0, 0.5)  # (min, max, step) → D = 112
    num_classes: int = 1
    with_velocity: bool = True

    def __post_init__(self):
        h, w = self.input_size
        if h <= 0 or w <= 0 or h % STRIDE or w % STRIDE:
            raise ValueError(f"DetectorDims.input_size must be positive multiples of {STRIDE}, got {self.input_size}")
        if self.num_classes < 1:
            raise ValueError(f"DetectorDims.num_classes must be >= 1, got {self.num_classes}")
        lo, hi, step = self.depth_bins
        if not (hi > lo and step > 0):
            raise ValueError(f"DetectorDims.depth_bins must be (min, max, step) with max > min and step > 0, got "
                             f"{self.depth_bins}")

    @property
    def feat_size(self) -> tuple[int, int]:
        return (self.input_size[0] // STRIDE, self.input_size[1] // STRIDE)
