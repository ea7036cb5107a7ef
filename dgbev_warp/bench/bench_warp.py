"""Homography-warp benchmark: one camera rig's image augmentation in one pass.

Setting: B=6 uint8 images 3×900×1600 (nuScenes) → float32 3×256×704 with a realistic per-camera homography (resize
×0.44, crop to 704×256, rotation of a few degrees about the image centre, every other camera flipped), zero padding.

Implementations:
* ``warp`` — :func:`dgbev_warp.ops.warp_perspective.warp_perspective` reading uint8 directly (``u8->f32``; also
  ``u8->u8``); on CPU this is the row kernel, its rows split over ``torch.get_num_threads()`` concurrent launches;
* ``warp_per_pixel`` (CPU only) — the per-pixel kernel (the CUDA path) launched on the CPU, ``u8->f32``: what the CPU
  path was before the row kernel;
* ``torch_grid_sample`` (the baseline) — convert the images to float, build the sampling grid in torch from the
  inverse homographies, ``torch.nn.functional.grid_sample(..., align_corners=False)``; conversion and grid build are
  inside the timing;
* ``cv2`` (CPU only) — a loop of ``cv2.warpPerspective`` over the 6 HWC uint8 images (uint8 output, OpenCV threads).

Convention: rows are dicts ``op, impl, B, pass, dtype, median_us, p10_us, p90_us, peak_extra_mb, speedup``
(grid_sample median / this median), ``iters``, ``max_abs_diff`` (vs the Warp u8->f32 output, grey levels) and, on CPU,
``vs_cv2`` (this median / the cv2 loop's median; the CPU target is ``warp u8->f32`` ≤ 2). On CPU a last row,
``warp_vs_cv2_interleaved``, times ``warp u8->f32`` and the cv2 loop alternately (``measure_interleaved``): its
``vs_cv2_interleaved`` is the median per-pair ratio, steady where the machine's speed drifts between runs.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from dgbev_warp.bench.timing import measure, measure_interleaved
from dgbev_warp.kernels import homography_warp as _k
from dgbev_warp.ops.warp_perspective import _inverse, warp_perspective
from dgbev_warp.warp_runtime import launch, to_warp

B, C, H, W, HO, WO = 6, 3, 900, 1600, 256, 704


def rig_homographies(device: torch.device) -> torch.Tensor:
    """[6, 3, 3] float32 source → destination homographies (resize, crop, rotate about the centre, flip)."""
    hs = []
    s = 0.44
    for n in range(B):
        resize = np.diag([s, s, 1.0])
        crop = np.array([[1, 0, -(W * s - WO) / 2], [0, 1, -(H * s - HO)], [0, 0, 1.0]])
        a = math.radians(5.4 * (1 if n % 2 else -1) * (n + 1) / B)
        cx, cy = (WO - 1) / 2, (HO - 1) / 2
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
        rot = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]]) @ rot @ np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
        flip = np.array([[-1, 0, WO - 1], [0, 1, 0], [0, 0, 1.0]]) if n % 2 else np.eye(3)
        hs.append(flip @ rot @ crop @ resize)
    return torch.tensor(np.stack(hs), dtype=torch.float32, device=device)


def grid_sample_warp(images_u8: torch.Tensor, hom: torch.Tensor) -> torch.Tensor:
    """The torch baseline: float conversion + grid build + grid_sample (zero padding, pixel-centre convention)."""
    x = images_u8.float()  # [B, C, H, W]
    hinv = torch.linalg.inv(hom)  # [B, 3, 3]
    ys, xs = torch.meshgrid(torch.arange(HO, device=x.device, dtype=torch.float32),
                            torch.arange(WO, device=x.device, dtype=torch.float32), indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1)  # [HO, WO, 3]
    src = torch.einsum("bij,hwj->bhwi", hinv, pts)  # [B, HO, WO, 3]
    sxy = src[..., :2] / src[..., 2:3]
    size = torch.tensor([W, H], device=x.device, dtype=torch.float32)
    grid = (2 * sxy + 1) / size - 1  # align_corners=False: pixel centre x ↦ (2x + 1)/W − 1
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def run(device: torch.device, quick: bool) -> list[dict]:
    device = torch.device(device)
    iters, warmup = (10, 3) if quick else (20, 3)
    if device.type == "cuda":
        iters, warmup = (20, 3) if quick else (100, 10)
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (B, C, H, W), dtype=torch.uint8, generator=g).to(device)  # [6, 3, 900, 1600]
    hom = rig_homographies(device)
    rows: list[dict] = []
    ours = warp_perspective(images, hom, (HO, WO))

    def add(impl, dtype, fn, out):
        stats = measure(fn, device, warmup=warmup, iters=iters)
        rows.append({"op": "warp_perspective", "impl": impl, "B": B, "pass": "fwd", "dtype": dtype, **stats,
                     "max_abs_diff": float((out.double() - ours.double()).abs().max())})

    with torch.no_grad():
        add("torch_grid_sample", "u8->f32", lambda: grid_sample_warp(images, hom), grid_sample_warp(images, hom))
        def warp_f32():
            return warp_perspective(images, hom, (HO, WO))

        add("warp", "u8->f32", warp_f32, ours)
        add("warp", "u8->u8", lambda: warp_perspective(images, hom, (HO, WO), out_dtype=torch.uint8),
            warp_perspective(images, hom, (HO, WO), out_dtype=torch.uint8))
        if device.type == "cpu":
            import cv2

            hinv = _inverse(hom).float().contiguous()  # [6, 3, 3] destination -> source, as the op computes it
            args = [to_warp(images), to_warp(hinv), 0, 0]

            def per_pixel():
                out = torch.empty((B, C, HO, WO))
                launch(_k.warp_perspective_fwd, dim=(B, HO, WO), inputs=[*args, to_warp(out)], device=device)
                return out

            add("warp_per_pixel", "u8->f32", per_pixel, per_pixel())

            hwc = [np.ascontiguousarray(images[b].permute(1, 2, 0).numpy()) for b in range(B)]  # 6 × [H, W, 3]
            hs = hom.double().numpy()

            def cv_loop():
                return [cv2.warpPerspective(hwc[b], hs[b], (WO, HO), flags=cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_CONSTANT) for b in range(B)]

            cv_out = torch.from_numpy(np.stack(cv_loop())).permute(0, 3, 1, 2)
            add("cv2_loop", "u8->u8", cv_loop, cv_out)
            ab = measure_interleaved(warp_f32, cv_loop, warmup, 3 * iters)
            rows.append({"op": "warp_perspective", "impl": "warp_vs_cv2_interleaved", "B": B, "pass": "fwd",
                         "dtype": "u8->f32", "median_us": ab["a_median_us"], "cv2_median_us": ab["b_median_us"],
                         "iters": 3 * iters, "vs_cv2_interleaved": ab["ratio_median"]})
    base = rows[0]["median_us"]
    cv = [r["median_us"] for r in rows if r["impl"] == "cv2_loop"]
    for r in rows:
        r["speedup"] = base / r["median_us"]
        if cv:
            r["vs_cv2"] = r["median_us"] / cv[0]
    return rows
