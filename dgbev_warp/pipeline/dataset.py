"""Torch dataset over any reader (nuScenes / Lyft / Waymo format), with decoded items cached once per run.

Items are raw (original-resolution uint8 images, original calibrations, ego-frame boxes and LiDAR points); all
augmentation happens batched on the training device in :mod:`dgbev_warp.pipeline.batch`.
"""
from __future__ import annotations

import numpy as np
import torch


class DetectionDataset(torch.utils.data.Dataset):
    """Wraps a reader (``len(reader)``, ``reader[i] -> Sample``).

    Args:
        reader: a dataset reader from :func:`dgbev_warp.data.readers.open_dataset`.
        camera_names: cameras to use, in order; default: the reader's. A sample missing one raises ``KeyError``
            naming the sample and camera.
        cache_items: keep each item in memory after its first access: the decoded images (uint8 CHW tensors) and
            the parsed sample (calibrations, boxes, LiDAR points), so that later epochs neither decode JPEGs nor
            re-read the tables and LiDAR files. Items are then shared between calls: treat them as read-only.
        max_samples: use only the first ``max_samples`` samples.
        pin_memory: decode images into page-locked host memory (training on CUDA): their copies to the device are
            then DMA transfers that do not block the host, instead of a host-side copy through a staging buffer.
        camera_visible_only: keep only the GT boxes that at least one of the sample's cameras sees
            (:func:`dgbev_warp.eval.visibility.boxes_visible`); they are the training targets and the evaluated GT.
    """

    def __init__(self, reader, camera_names: list[str] | None = None, cache_items: bool = True,
                 max_samples: int | None = None, pin_memory: bool = False, camera_visible_only: bool = False):
        self.reader = reader
        self.camera_names = list(camera_names or reader.camera_names)
        self.cache_items = cache_items
        self.pin_memory = bool(pin_memory)
        self.camera_visible_only = bool(camera_visible_only)
        self.has_attributes = bool(getattr(reader, "has_attributes", False))  # per-box attribute labels (nuScenes, Lyft)
        self._items: dict[int, dict] = {}
        self._n = len(reader) if max_samples is None else min(len(reader), int(max_samples))
        if self._n == 0:
            raise ValueError(f"dataset {getattr(reader, 'dataset', '?')} has no samples")

    def __len__(self) -> int:
        return self._n

    def _images(self, sample) -> list[torch.Tensor]:
        imgs = [torch.from_numpy(sample.camera(name).load_image()).permute(2, 0, 1).contiguous()
                for name in self.camera_names]  # N x [3, H, W] uint8
        return [i.pin_memory() for i in imgs] if self.pin_memory else imgs

    def __getitem__(self, index: int) -> dict:
        if index in self._items:
            return dict(self._items[index])
        item = self._item(index)
        if self.cache_items:
            self._items[index] = item
        return dict(item)

    def _item(self, index: int) -> dict:
        sample = self.reader[index]
        cams = [sample.camera(name) for name in self.camera_names]
        boxes = sample.boxes
        keep = boxes.labels >= 0
        cameras = [{"name": c.name, "image_path": str(c.image_path), "intrinsics": c.intrinsics,
                    "sensor2ego": c.sensor2ego, "width": c.width, "height": c.height} for c in cams]
        if self.camera_visible_only:
            from ..eval.visibility import boxes_visible

            keep = keep & boxes_visible(boxes.centers, boxes.sizes, boxes.yaws, cameras)
        return {
            "token": sample.token,
            "ego2global": np.asarray(sample.ego2global, np.float64),  # [4, 4] (exports to the global frame)
            "images": self._images(sample),
            "intrinsics": np.stack([c.intrinsics for c in cams]).astype(np.float64),  # [N, 3, 3]
            "sensor2ego": np.stack([c.sensor2ego for c in cams]).astype(np.float64),  # [N, 4, 4]
            "cameras": cameras,
            "gt_centers": boxes.centers[keep].astype(np.float64),
            "gt_sizes": boxes.sizes[keep].astype(np.float64),
            "gt_yaws": boxes.yaws[keep].astype(np.float64),
            "gt_velocities": boxes.velocities[keep].astype(np.float64),
            "gt_labels": boxes.labels[keep].astype(np.int64),
            # GT point counts for the evaluation's point filter (kept iff LiDAR + radar > 0); None = not annotated
            "gt_num_lidar_pts": (boxes.num_lidar_pts[keep] if boxes.num_lidar_pts is not None else None),
            "gt_num_radar_pts": (boxes.num_radar_pts[keep] if boxes.num_radar_pts is not None else None),
            "gt_attributes": ([a for a, k in zip(boxes.attributes, keep) if k]
                              if self.has_attributes and len(boxes.attributes) == len(boxes) else None),
            "lidar": np.ascontiguousarray(sample.lidar_points[:, :3], dtype=np.float32),  # [P, 3] ego frame
        }

