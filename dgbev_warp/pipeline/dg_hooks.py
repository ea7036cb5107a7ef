"""Where DG-BEV's three components plug into the baseline pipeline, each switchable from the config.

* IDD (intrinsics-decoupled depth): depth bins in scale-invariant units; one metric ``depth_scale`` per camera from
  the post-augmentation intrinsics, used by both the lift (frustum op) and the LiDAR depth targets.
* DPA (dynamic perspective augmentation): per camera, a rotation-perturbation homography fitted on GT box bottom
  points, composed into the image warp; the camera's ``sensor2ego`` rotation is updated to match.
* DIFL (domain-invariant feature learning): focal-length pseudo-domain labels and a domain classifier on the
  stride-16 image features behind a gradient-reversal layer.

With every component off this is exactly the BEVDepth baseline (metric bins, no perspective warp, no classifier).
"""
from __future__ import annotations

import numpy as np
import torch

from ..config import ExperimentConfig
from ..constants import DEFAULT_F_REF
from ..rigs import Rig


class DGHooks:
    """The run's DG parts, built from the config's own sections (``cfg.model``, ``cfg.dpa``, ``cfg.difl``) and
    what the training rig adds: the depth bins (IDD's range in the rig file, or ``model.metric_depth_range``) and
    the DIFL thresholds (``difl.uniform`` / ``difl.thresholds``, else the rig's)."""

    def __init__(self, cfg: ExperimentConfig, train_rig: Rig, device: torch.device):
        from ..dg.dpa import DynamicPerspectiveAugmentation
        from ..dg.idd import DepthBins

        if not isinstance(train_rig, Rig):
            raise TypeError(f"DGHooks: train_rig must be a resolved Rig (ExperimentConfig.resolve_rigs), got "
                            f"{type(train_rig).__name__}")
        self.cfg = cfg
        self.device = device
        self.train_rig = train_rig
        self.input_size = cfg.resolved_input_size(train_rig)
        self.input_width = self.input_size[1]  # focal lengths are compared in 704-wide pixels
        m = cfg.model
        rig = train_rig.training  # the training rig's IDD bins and DIFL thresholds (docs/rigs.md)
        if cfg.idd.enabled:
            b = DepthBins(*rig.idd_depth_range, m.depth_step)
            self.depth_bins = (b.lo, b.hi, b.step)
            self.f_ref = cfg.idd.f_ref or DEFAULT_F_REF
        else:
            self.depth_bins = (m.metric_depth_range[0], m.metric_depth_range[1], m.depth_step)
            self.f_ref = None
        self.dpa = DynamicPerspectiveAugmentation(cfg.dpa.check("dpa")) if cfg.dpa.enabled else None
        # the pseudo-domain thresholds, with or without DIFL (the per-camera reports use them too)
        self.difl_thresholds = cfg.difl.resolved_thresholds(rig.difl_thresholds)
        self._bin_values = None
        self.label_counts: torch.Tensor | None = None  # [K+2] training cameras per pseudo-domain (count_labels)

    # ---- model -------------------------------------------------------------------------------------------------
    def build_model(self, train_data, cfg: ExperimentConfig):
        """The detector of ``cfg.model`` at the run's dimensions (training input, depth bins, ``train_data``'s
        classes and velocity), with the DIFL domain head when ``difl.enabled``."""
        from ..dg.difl import DIFLHead
        from ..model.detector import BEVDepthDetector, DetectorDims

        dims = DetectorDims(input_size=self.input_size, depth_bins=self.depth_bins,
                            num_classes=len(train_data.class_names), with_velocity=bool(train_data.has_velocity))
        model = BEVDepthDetector(cfg.model, dims)
        if cfg.difl.enabled:
            model.add_module("domain_head", DIFLHead(cfg.difl, model.img_channels, self.difl_thresholds))
        return model

    # ---- batch-time hooks --------------------------------------------------------------------------------------
    def perspective(self, K: np.ndarray, s2e: np.ndarray, img_aug: np.ndarray, items: list[dict],
                    deltas: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """DPA on a batch's cameras (``K``, ``s2e``, ``img_aug`` ``[B, N, ...]``), with the perturbations ``deltas``
        drawn per sample (``self.dpa.draw``) → (matrices to warp the stored images with, perturbed sensor2ego)."""
        samples = [(K[b], s2e[b], img_aug[b], np.array([img.shape[1:] for img in it["images"]], dtype=np.int64),
                    (it["gt_centers"], it["gt_sizes"], it["gt_yaws"])) for b, it in enumerate(items)]
        res = self.dpa.apply_many(samples, deltas)
        return np.stack([np.asarray(r.image_aug) for r in res]), np.stack([np.asarray(r.sensor2ego) for r in res])

    def depth_scale(self, K: torch.Tensor, img_aug: torch.Tensor, input_width: int | None = None) -> torch.Tensor | None:
        """``[B, N]`` metric depth per bin unit (IDD) of cameras whose network input is ``input_width`` pixels wide
        (default: the training input), or None with metric bins."""
        if self.f_ref is None:
            return None
        from ..dg.idd import depth_scale_from_intrinsics

        return depth_scale_from_intrinsics(K, img_aug, self.f_ref, input_width or self.input_width)

    def bin_values(self) -> torch.Tensor:
        if self._bin_values is None:
            from ..model.view_transform import depth_bin_values

            self._bin_values = depth_bin_values(self.depth_bins).to(self.device)
        return self._bin_values

    def depth_targets(self, items: list[dict], K, s2e, img_aug, feat_size, stride, depth_scale, device,
                      check: bool = True):
        """LiDAR depth-bin targets ``[B, N, fH, fW]`` on ``device``; ``check=False`` when the caller checked the
        cameras and ``depth_scale`` on the host (:func:`~dgbev_warp.model.depth_target.lidar_depth_targets`'s
        ``check``: no device read)."""
        from ..model.depth_target import lidar_depth_targets

        p_max = max(1, max(len(it["lidar"]) for it in items))
        pin = device.type == "cuda"  # page-locked: the copies below are DMA transfers that do not block the host
        pts = torch.zeros((len(items), p_max, 3), dtype=torch.float32, pin_memory=pin)
        valid = torch.zeros((len(items), p_max), dtype=torch.bool, pin_memory=pin)
        for b, it in enumerate(items):
            n = len(it["lidar"])
            pts[b, :n] = torch.from_numpy(it["lidar"])
            valid[b, :n] = True
        return lidar_depth_targets(pts.to(device, non_blocking=True), valid.to(device, non_blocking=True), K, s2e,
                                   img_aug, feat_size, stride, self.bin_values(), depth_scale, check=check)

    def domain_labels(self, K: torch.Tensor, img_aug: torch.Tensor, input_width: int | None = None) -> torch.Tensor | None:
        if not self.cfg.difl.enabled:
            return None
        return self.pseudo_domains(K, img_aug, input_width)

    def pseudo_domains(self, K: torch.Tensor, img_aug: torch.Tensor, input_width: int | None = None) -> torch.Tensor:
        """``[B*N]`` focal-length pseudo-domain of each camera (the source's DIFL thresholds), with or without DIFL."""
        from ..dg.difl import pseudo_domain_labels
        from ..dg.idd import reference_focal

        # post-augmentation focal length in pixels of a 704-wide input (the thresholds' unit)
        return pseudo_domain_labels(reference_focal(K, img_aug, input_width or self.input_width).reshape(-1),
                                    self.difl_thresholds)

    def count_labels(self, K: torch.Tensor, img_aug: torch.Tensor) -> None:
        """Add a training batch's cameras to :attr:`label_counts` (on the tensors' device: no host read)."""
        self.add_label_counts(self.pseudo_domains(K, img_aug))

    def add_label_counts(self, labels: torch.Tensor) -> None:
        """Add pseudo-domain ``labels`` (:meth:`pseudo_domains`, e.g. a training batch's ``pseudo_domains``) to
        :attr:`label_counts`."""
        c = torch.bincount(labels, minlength=len(self.difl_thresholds) + 1)
        self.label_counts = c if self.label_counts is None else self.label_counts + c

    def extra_losses(self, model, out: dict, batch, step: int) -> dict:
        if not self.cfg.difl.enabled or batch.domain_labels is None:
            return {}
        progress = min(1.0, step / max(1, self.cfg.train.steps))
        # the labels come from pseudo_domain_labels (finish): in range by construction, so not read back here
        return {"loss_domain": model.domain_head(out["img_feats"].float(), batch.domain_labels, progress,
                                                 check_labels=False)}
