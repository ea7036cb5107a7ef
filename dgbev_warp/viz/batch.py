"""What a preset feeds the network: one training batch drawn as the network sees it.

    python -m dgbev_warp.viz.batch --cfg lyft2nus --method dgbev --out DIR [--step 0] [--samples 2] [--set K=V ...]

For each sample of training step ``--step``'s batch (built by the trainer's own :class:`BatchBuilder`: the image and
BEV augmentation, and with DG-BEV the perspective augmentation), ``DIR/step<S>_sample<B>.png`` shows every camera's
network input (un-normalised) with the batch's ground-truth boxes projected into it, and ``..._bev.png`` the boxes in
the augmented ego frame. The boxes are projected with the batch's own matrices, so a box that misses its object in
the picture is a geometry bug of the batch builder (or of the data), not of the drawing.

Convention: a batch's boxes are in the augmented ego frame (``bev_aug`` applied); a network-input pixel of camera
``n`` is ``img_aug[n] @ K[n]`` applied to the camera frame, and the camera frame is ``sensor2ego[n]`` (after DPA) in the
unaugmented ego frame. So the drawing uses intrinsics ``img_aug @ K`` and camera-to-augmented-ego
``bev_aug @ sensor2ego``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ..pipeline.batch import IMAGENET_MEAN, IMAGENET_STD
from .draw import draw_bev, draw_boxes_on_image


def input_images(images: torch.Tensor) -> np.ndarray:
    """The network's ImageNet-normalised input ``[N, 3, H, W]`` back as ``[N, H, W, 3]`` uint8."""
    x = images.detach().float().cpu().permute(0, 2, 3, 1).numpy() * np.array(IMAGENET_STD) + np.array(IMAGENET_MEAN)
    return np.ascontiguousarray(np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8))


def input_cameras(batch, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``b``'s cameras as the network sees them: ``(intrinsics [N, 3, 3], cam_to_aug_ego [N, 4, 4])`` (the
    module docstring's convention)."""
    K = (batch.img_aug[b].double() @ batch.intrinsics[b].double()).cpu().numpy()
    s2e = (batch.bev_aug[b].double()[None] @ batch.sensor2ego[b].double()).cpu().numpy()
    return K, s2e


def draw_sample(batch, b: int) -> np.ndarray:
    """Sample ``b``'s camera inputs with its boxes drawn, tiled into one picture (two rows of cameras)."""
    imgs = input_images(batch.images[b])
    K, s2e = input_cameras(batch, b)
    gt = batch.gt[b]
    centers, sizes, yaws = (np.asarray(gt[k], np.float64) for k in ("centers", "sizes", "yaws"))
    for n in range(len(imgs)):
        draw_boxes_on_image(imgs[n], centers, sizes, yaws, K[n], s2e[n], (0, 255, 0), thickness=1)
    cols = (len(imgs) + 1) // 2
    h, w = imgs.shape[1:3]
    tile = np.zeros((2 * h, cols * w, 3), np.uint8)
    for n, img in enumerate(imgs):
        r, c = divmod(n, cols)
        tile[r * h:(r + 1) * h, c * w:(c + 1) * w] = img
    return tile


def main(argv=None) -> int:
    import cv2

    from ..config import METHODS, apply_method, apply_override, get_preset
    from ..training.trainer import Trainer

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.viz.batch", description=__doc__.split("\n")[0])
    ap.add_argument("--cfg", default="lyft2nus", help="preset name or config file (default lyft2nus)")
    ap.add_argument("--method", choices=METHODS, default=None, help="the method's augmentation (default the preset's)")
    ap.add_argument("--out", type=Path, required=True, help="folder for the pictures")
    ap.add_argument("--step", type=int, default=0, help="training step whose batch is drawn (default 0)")
    ap.add_argument("--samples", type=int, default=2, help="samples of that batch to draw (default 2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    args = ap.parse_args(argv)
    if args.step < 0:
        ap.error(f"--step must be >= 0, got {args.step}")
    if args.samples < 1:
        ap.error(f"--samples must be >= 1, got {args.samples}")
    cfg = get_preset(args.cfg)
    if args.method:
        cfg = apply_method(cfg, args.method)
    for kv in args.set:
        apply_override(cfg, kv)
    trainer = Trainer(cfg, args.out / "run", progress=False)
    host = trainer._host_batch(args.step)
    batch = trainer.builder.finish(host, trainer.model.stride, with_depth_targets=False)
    args.out.mkdir(parents=True, exist_ok=True)
    for b in range(min(args.samples, batch.images.shape[0])):
        stem = args.out / f"step{args.step}_sample{b}"
        cv2.imwrite(str(stem) + ".png", cv2.cvtColor(draw_sample(batch, b), cv2.COLOR_RGB2BGR))
        gt = {k: np.asarray(batch.gt[b][k]) for k in ("centers", "sizes", "yaws")}
        draw_bev(str(stem) + "_bev.png", gt, None, title=f"{cfg.name} {cfg.method} step {args.step} sample {b}")
        print(f"wrote {stem}.png and {stem}_bev.png ({len(gt['yaws'])} boxes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
