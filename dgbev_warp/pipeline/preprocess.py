"""The evaluation's and inference's preprocessing: items to model inputs without augmentation.

Each camera is resized to the rig's input width, keeping the bottom of the image (the test-time transform of
:mod:`.augment`), in one homography warp over the batch; no image, perspective or BEV augmentation is drawn.
"""
from __future__ import annotations

import torch

from ..config import ExperimentConfig
from ..rigs import Rig
from .batch import BatchBuilder, ModelBatch
from .item import Item


class Preprocessor:
    """Model inputs of ``rig``'s samples at its own input geometry (``cfg.input_size_for(rig)``)."""

    def __init__(self, cfg: ExperimentConfig, rig: Rig, device: torch.device, hooks):
        self.builder = BatchBuilder(cfg, rig, device, hooks)
        self.rig = rig

    @property
    def input_hw(self) -> tuple[int, int]:
        return self.builder.input_hw

    def __call__(self, items: list[Item | dict], stride: int, with_depth_targets: bool = False) -> ModelBatch:
        """The batch of ``items`` (:class:`Item` s or dataset dicts); ``with_depth_targets``: the LiDAR depth
        targets too (the evaluation's depth error)."""
        dicts = [it.as_dict() if isinstance(it, Item) else it for it in items]
        return self.builder(dicts, None, stride, with_depth_targets=with_depth_targets)
