"""One sample as the detection pipeline takes it: its camera images and calibrations, and its ground truth.

:class:`Item` is the typed form of what :class:`~dgbev_warp.pipeline.dataset.DetectionDataset` yields (its
``as_dict()`` layout is the one the batch builder reads); :meth:`Item.from_cameras` makes the item of images a user
has, with no ground truth (:class:`~dgbev_warp.infer.Inference`).

Convention: ``images`` are ``[3, H, W]`` uint8 tensors, one per camera; ``intrinsics [N, 3, 3]`` are pixels of
those images; ``sensor2ego [N, 4, 4]`` maps camera (OpenCV axes) to ego; boxes are in the ego frame (centre, size
``(l, w, h)``, yaw about +z, velocity ``(vx, vy)``), ``gt_labels`` index the dataset's class names.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch


def _empty(*shape, dtype=np.float64):
    return lambda: np.zeros(shape, dtype)


@dataclass
class Item:
    token: str
    images: list[torch.Tensor]  # N x [3, H, W] uint8
    intrinsics: np.ndarray  # [N, 3, 3] float64
    sensor2ego: np.ndarray  # [N, 4, 4] float64
    cameras: list[dict]  # per camera: name, image_path, intrinsics, sensor2ego, width, height
    ego2global: np.ndarray | None = None  # [4, 4] (exports to the global frame); None = unknown
    gt_centers: np.ndarray = field(default_factory=_empty(0, 3))  # [M, 3]
    gt_sizes: np.ndarray = field(default_factory=_empty(0, 3))  # [M, 3]
    gt_yaws: np.ndarray = field(default_factory=_empty(0))  # [M]
    gt_velocities: np.ndarray = field(default_factory=_empty(0, 2))  # [M, 2]
    gt_labels: np.ndarray = field(default_factory=_empty(0, dtype=np.int64))  # [M]
    gt_num_lidar_pts: np.ndarray | None = None  # [M]; None = not annotated
    gt_num_radar_pts: np.ndarray | None = None
    gt_attributes: list | None = None  # [M] attribute names; None = not annotated
    lidar: np.ndarray = field(default_factory=_empty(0, 3, dtype=np.float32))  # [P, 3] ego frame

    @classmethod
    def from_cameras(cls, images: list[torch.Tensor], intrinsics: np.ndarray, sensor2ego: np.ndarray,
                     token: str = "input") -> "Item":
        """The item of one sample's camera images and calibrations, without ground truth."""
        cams = [{"name": f"cam{i}", "image_path": "", "intrinsics": intrinsics[i], "sensor2ego": sensor2ego[i],
                 "width": int(im.shape[2]), "height": int(im.shape[1])} for i, im in enumerate(images)]
        return cls(token, list(images), intrinsics, sensor2ego, cams)

    @classmethod
    def from_dict(cls, d: dict) -> "Item":
        """The item of a dataset's dict (:meth:`as_dict`'s layout); a ``KeyError`` names a missing key."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise KeyError(f"item keys {sorted(unknown)} are not fields of Item ({sorted(names)})")
        return cls(**d)

    def as_dict(self) -> dict:
        """The dict layout the batch builder reads (a shallow copy: the arrays are shared)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
