"""Turn a list of raw dataset items into model inputs, on the training device.

All image augmentation of a camera (resize, crop, flip, rotation and, with DG-BEV, the perspective homography) is
composed into one 3×3 matrix and applied with one call of the Warp homography-warp op over every camera of the batch.
Intrinsics stay those of the original image; ``img_aug`` carries the augmentation, ``sensor2ego`` is updated by the
perspective augmentation, ``bev_aug`` carries the BEV augmentation (also applied to the boxes).

Two halves: :meth:`BatchBuilder.prepare` (host only: augmentation parameters from the per-item generators, DPA, the
boxes, the images packed into one tensor, pinned for CUDA) and :meth:`BatchBuilder.finish` (the device work: one
upload, the warp, depth targets). The trainer runs the next
step's ``prepare`` in a background thread while the GPU works on the current step (``train.prefetch``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..config import ExperimentConfig
from ..rigs import Rig
from ..transfer import to_device
from .camera_digest import camera_digest
from .augment import sample_bev_aug, sample_image_aug

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ModelBatch:
    images: torch.Tensor  # [B, N, 3, H, W] float32, ImageNet-normalised
    intrinsics: torch.Tensor  # [B, N, 3, 3] original-image intrinsics
    sensor2ego: torch.Tensor  # [B, N, 4, 4] (after perspective augmentation)
    img_aug: torch.Tensor  # [B, N, 3, 3] original px -> input px
    bev_aug: torch.Tensor  # [B, 4, 4]
    depth_scale: torch.Tensor | None  # [B, N] metric depth per unit of predicted depth (IDD), None = metric bins
    depth_targets: torch.Tensor | None  # [B, N, fH, fW] int64 bin index, -1 = no LiDAR point
    domain_labels: torch.Tensor | None  # [B * N] int64 focal-length pseudo-domain (DIFL)
    gt: list[dict]  # per sample, boxes in the augmented ego frame (CPU tensors: targets are assigned on the host)
    tokens: list[str]
    meta: list[dict]  # per sample: sample_token, cameras (original calibrations, image paths), raw ego-frame GT
    # [B * N] int64 on the host: every training batch's focal-length pseudo-domains (any method; the run's histogram)
    pseudo_domains: torch.Tensor | None = None
    # the cameras' host digest (pipeline.camera_digest: values checked on the host), for the detector's
    # ``camera_digest``; None where the host could not vouch for them (the detector then checks on the device)
    camera_digest: bytes | None = None


def _check_cameras_on_host(host: "HostBatch") -> None:
    """The cameras' value checks (finite intrinsics, sensor2ego, img_aug) of what :meth:`BatchBuilder.finish` computes
    from them, on the host's copies: ``ValueError`` naming the array and the first (sample, camera) concerned."""
    for name, a in (("intrinsics", host.K), ("sensor2ego", host.s2e), ("img_aug", host.img_aug)):
        a = np.asarray(a)
        bad = ~np.isfinite(a.astype(np.float32)).reshape(*a.shape[:2], -1).all(-1)  # [B, N]
        if bad.any():
            b, n = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} of sample {b}, camera {n} must be finite, got {a[b, n].tolist()}")


@dataclass
class HostBatch:
    """:meth:`BatchBuilder.prepare`'s output: a batch's items and augmentation, all on the host (numpy)."""

    items: list[dict]
    train: bool  # augmented (training) or not (evaluation)
    img_aug: np.ndarray  # [B, N, 3, 3]
    warp_mat: np.ndarray  # [B, N, 3, 3] what the stored images are warped with
    s2e: np.ndarray  # [B, N, 4, 4] after DPA
    K: np.ndarray  # [B, N, 3, 3]
    bev_aug: np.ndarray  # [B, 4, 4]
    gts: list[dict]
    metas: list[dict]
    # [B * N, 3, Hmax, Wmax] uint8: every camera's stored image at the top left of a common size, zero elsewhere;
    # in pinned memory when the batch goes to CUDA, so ``finish`` uploads it in one copy that does not hold the host
    images: torch.Tensor


def check_item_images(items: list[dict]) -> None:
    """``ValueError`` naming the item and camera unless every item holds the same number (≥ 1) of ``[3, H, W]``
    uint8 image tensors (the dataset's layout; a float image would be cut to uint8 by the upload)."""
    if not items:
        raise ValueError("a batch needs at least one item, got none")
    n = None
    for b, it in enumerate(items):
        imgs = it.get("images") if isinstance(it, dict) else None
        if not isinstance(imgs, (list, tuple)) or not imgs:
            raise ValueError(f"items[{b}]['images'] must be a non-empty list of [3, H, W] uint8 tensors (one per "
                             f"camera), got {type(imgs).__name__}")
        if n is None:
            n = len(imgs)
        elif len(imgs) != n:
            raise ValueError(f"items[{b}] has {len(imgs)} images, items[0] has {n}: every item of a batch needs one "
                             "image per camera of the rig")
        for c, img in enumerate(imgs):
            if (not isinstance(img, torch.Tensor) or img.dim() != 3 or img.shape[0] != 3 or img.dtype != torch.uint8
                    or min(img.shape[1:]) < 1):
                got = (f"{list(img.shape)} {img.dtype}" if isinstance(img, torch.Tensor) else type(img).__name__)
                raise ValueError(f"items[{b}]['images'][{c}] must be a [3, H, W] uint8 tensor, got {got}")


def pack_images(images: list[torch.Tensor], pin: bool) -> torch.Tensor:
    """``[len(images), 3, Hmax, Wmax]`` uint8: each ``[3, H, W]`` image at the top left, zero elsewhere (the warp never
    samples there inside an image's valid region, and outside it zero is what ``padding="zeros"`` returns anyway);
    in pinned (page-locked) host memory when ``pin``."""
    hmax = max(i.shape[1] for i in images)
    wmax = max(i.shape[2] for i in images)
    out = torch.empty((len(images), 3, hmax, wmax), dtype=torch.uint8, pin_memory=pin)
    for k, img in enumerate(images):
        h, w = img.shape[1], img.shape[2]
        out[k, :, :h, :w] = img
        if w < wmax:
            out[k, :, :h, w:] = 0
        if h < hmax:
            out[k, :, h:] = 0
    return out


class BatchBuilder:
    """Builds :class:`ModelBatch` es for one dataset (its cameras and the experiment's augmentation settings)."""

    def __init__(self, cfg: ExperimentConfig, rig: Rig, device: torch.device, dg):
        if not isinstance(rig, Rig):
            raise TypeError(f"BatchBuilder: rig must be a resolved Rig (ExperimentConfig.resolve_rigs), got "
                            f"{type(rig).__name__}")
        self.cfg = cfg
        self.device = device
        self.rig = rig
        self.input_hw = cfg.input_size_for(rig)  # this rig's own input geometry
        self.resize_range = rig.resize_range(cfg.data.resize_delta)  # multiplicative, around W_in / W
        self.dg = dg  # dgbev_warp.pipeline.dg_hooks.DGHooks
        self.mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1) * 255.0
        self.std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1) * 255.0

    def __call__(self, items: list[dict], rng: np.random.Generator | list[np.random.Generator] | None, stride: int,
                 with_depth_targets: bool = True) -> ModelBatch:
        """``rng``: one generator for the whole batch, one per item (so an item's augmentation does not depend on
        which other items share its batch: DDP with any number of processes), or None (evaluation: no augmentation)."""
        return self.finish(self.prepare(items, rng), stride, with_depth_targets)

    def prepare(self, items: list[dict], rng: np.random.Generator | list[np.random.Generator] | None) -> HostBatch:
        """The host part of a batch: augmentation parameters (numpy, from the given generators only), DPA, BEV
        augmentation of the boxes. No device work, no global RNG: the trainer runs it for the next step in a
        background thread while the GPU works on the current one, with the same result."""
        check_item_images(items)
        d = self.cfg.data
        B, N = len(items), len(items[0]["images"])
        rngs = list(rng) if isinstance(rng, (list, tuple)) else [rng] * B
        if len(rngs) != B:
            raise ValueError(f"rng: expected one generator per item ({B}), got {len(rngs)}")
        train = rngs[0] is not None
        img_aug = np.zeros((B, N, 3, 3))  # camera's augmentation (geometry)
        s2e = np.stack([it["sensor2ego"] for it in items])  # [B, N, 4, 4]
        K = np.stack([it["intrinsics"] for it in items])  # [B, N, 3, 3]
        bev_aug = np.zeros((B, 4, 4))
        gts, metas = [], []
        dpa = train and self.dg.dpa is not None
        dpa_deltas = []
        for b, it in enumerate(items):
            for n, img in enumerate(it["images"]):
                p = sample_image_aug(rngs[b], tuple(img.shape[1:]), self.input_hw, self.resize_range,
                                     d.rot_range_deg, d.flip)
                img_aug[b, n] = p.matrix(self.input_hw)
            if dpa:  # drawn here, between this item's image and BEV augmentation; fitted for all items below
                dpa_deltas.append(self.dg.dpa.draw(N, rngs[b]))
            bp = sample_bev_aug(rngs[b], d.bev_rot_range_deg, d.bev_scale_range, d.bev_flip) if train else \
                sample_bev_aug(None, 0, (1, 1), False)
            bev_aug[b] = bp.matrix()
            c, s, y, v = bp.apply_to_boxes(it["gt_centers"], it["gt_sizes"], it["gt_yaws"], it["gt_velocities"])
            # host tensors: the target assignment runs on the host (no copy to the device and back, no sync)
            gts.append({k: torch.as_tensor(val, dtype=torch.float32)
                        for k, val in (("centers", c), ("sizes", s), ("yaws", y), ("velocities", v))})
            gts[-1]["labels"] = torch.as_tensor(it["gt_labels"], dtype=torch.int64)
            metas.append({"sample_token": it["token"], "cameras": it["cameras"], "ego2global": it.get("ego2global"),
                          **{k: it[k] for k in ("gt_centers", "gt_sizes", "gt_yaws", "gt_velocities", "gt_labels",
                                                "gt_num_lidar_pts", "gt_num_radar_pts", "gt_attributes")}})
        if dpa:  # one homography fit over every camera of the batch
            warp_mat, s2e = self.dg.perspective(K, s2e, img_aug, items, dpa_deltas)
        else:
            warp_mat = img_aug  # (read only below: finish copies both to tensors)
        # the images in one host tensor, built here (in the prefetch thread when the trainer runs one): one upload
        images = pack_images([img for it in items for img in it["images"]], pin=self.device.type == "cuda")
        return HostBatch(items, train, img_aug, warp_mat, s2e, K, bev_aug, gts, metas, images)

    def finish(self, host: HostBatch, stride: int, with_depth_targets: bool = True) -> ModelBatch:
        """The device part: the images warped in one call, the camera tensors, depth targets and DIFL labels."""
        from ..ops.warp_perspective import warp_perspective

        items = host.items
        B, N = len(items), len(items[0]["images"])
        h_in, w_in = self.input_hw
        # One warp over all cameras of the batch, from the images packed to a common size by prepare (pack_images)
        src = host.images.to(self.device, non_blocking=True)  # [B*N, 3, Hmax, Wmax] uint8 (pinned on CUDA: asynchronous)
        t_img_aug = to_device(host.img_aug, self.device, torch.float32)  # (pinned staging on CUDA: no stream sync)
        t_warp = torch.from_numpy(host.warp_mat).float().reshape(B * N, 3, 3)  # float32 as before; stays on the host (no sync)
        warped = warp_perspective(src, t_warp, (h_in, w_in), padding="zeros",
                                  backend=self.cfg.model.ops_backend)  # "torch": the pure-torch reference warp
        images = ((warped - self.mean) / self.std).view(B, N, 3, h_in, w_in)

        t_K = to_device(host.K, self.device, torch.float32)
        t_s2e = to_device(host.s2e, self.device, torch.float32)
        t_bev = to_device(host.bev_aug, self.device, torch.float32)
        # the per-camera quantities from the host's matrices (their checks read host memory, not the device's), then
        # uploaded: float32 as the device tensors above
        h_K, h_img_aug = torch.from_numpy(host.K).float(), torch.from_numpy(host.img_aug).float()
        _check_cameras_on_host(host)  # the value checks of what follows, on the host's copies: none on the device
        # None without IDD; positive and finite (idd checks the cameras it is computed from)
        depth_scale = h_depth_scale = self.dg.depth_scale(h_K, h_img_aug, w_in)
        if depth_scale is not None:
            depth_scale = to_device(depth_scale, self.device)
        depth_targets = None
        if with_depth_targets:
            depth_targets = self.dg.depth_targets(items, t_K, t_s2e, t_img_aug, (h_in // stride, w_in // stride),
                                                  stride, depth_scale, self.device, check=False)
        pseudo = self.dg.pseudo_domains(h_K, h_img_aug, w_in) if host.train else None  # [B * N], on the host
        domain_labels = to_device(pseudo, self.device) if pseudo is not None and self.dg.cfg.difl.enabled else None
        return ModelBatch(images, t_K, t_s2e, t_img_aug, t_bev, depth_scale, depth_targets, domain_labels, host.gts,
                          [it["token"] for it in items], host.metas, pseudo,
                          camera_digest(host.K, host.s2e, host.img_aug, host.bev_aug, h_depth_scale))
