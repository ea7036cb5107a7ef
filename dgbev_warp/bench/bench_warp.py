"""Homography-warp benchmark: one camera rig's image augmentation in one pass, per sample batch.

Setting: ``B`` samples of one nuScenes rig each, i.e. ``images = B × 6`` uint8 images 3×900×1600 → float32
3×256×704 with a realistic per-camera homography (resize ×0.44, crop to 704×256, rotation of a few degrees about the
image centre, every other camera flipped; every sample of a batch uses the same six), zero padding. ``B`` is always
the number of samples (rows carry ``images`` too): the ``B=1`` rows are the 6-image rig setting. Quick mode runs
``B=1``; full mode ``B ∈ {1, 4, 8}`` (6 / 24 / 48 images). Images: ``B=1`` from a CPU generator seeded 0 (the
original setting), ``B>1`` seeded ``B``.

Passes:
* ``fwd`` — uint8 images in, no autograd;
* ``fwd+bwd`` — float32 images ``[B·6, 3, 900, 1600]`` with ``requires_grad``, warp, then the gradient of
  ``(out * g).sum()`` w.r.t. the images (``g`` a fixed random ``[B·6, 3, 256, 704]``), via ``torch.autograd.grad``.

Implementations:
* ``warp`` — :func:`dgbev_warp.ops.warp_perspective.warp_perspective` reading uint8 directly (``u8->f32``, every B;
  also ``u8->u8`` at ``B=1``) or float32 for ``fwd+bwd`` (``f32->f32``, every B); on CPU the forward is the row
  kernel, its rows split over ``torch.get_num_threads()`` concurrent launches;
* ``warp_per_pixel`` (CPU only, ``B=1``) — the per-pixel kernel (the CUDA path) launched on the CPU, ``u8->f32``:
  what the CPU path was before the row kernel;
* ``torch_grid_sample`` (the baseline, every B and pass) — convert the images to float (a no-op for float32 input),
  build the sampling grid in torch from the inverse homographies,
  ``torch.nn.functional.grid_sample(..., align_corners=False)``; conversion and grid build are inside the timing;
* ``torch_reference`` (``B=1``, both passes) — the project's pure-torch reference
  :func:`dgbev_warp.reference.warp_perspective.warp_perspective_reference` (four gathers, differentiable);
* on CUDA, ``fwd``, every B: ``torch_grid_sample`` and ``warp`` again with the homographies on the CPU (``hom``
  column ``cpu``; ``device`` otherwise), as a data pipeline builds them: the baseline inverts them there and copies
  the inverses, the op inverts and checks them on the host, so neither waits for the GPU (with device homographies
  both sync once: ``torch.linalg.inv``'s error check, the op's singularity flag). ``speedup`` compares rows of the
  same ``hom``;
* ``cv2_loop`` (CPU only, ``fwd``, every B) — a loop of ``cv2.warpPerspective`` over the ``B·6`` HWC uint8 images
  (uint8 output, OpenCV threads).

Convention: rows are dicts ``op, impl, B, images, pass, dtype, median_us, p10_us, p90_us, peak_extra_mb, speedup``
(the ``torch_grid_sample`` median of the same ``B``, ``pass`` and ``hom`` / this median), ``iters``, ``max_abs_diff`` (``fwd``:
the output vs the Warp ``u8->f32`` output of the same B, grey levels; ``fwd+bwd``: the image gradient vs the Warp
op's image gradient of the same B) and, on CPU for ``fwd`` rows, ``vs_cv2`` (this median / the cv2 loop's median at
the same B; the CPU target is ``warp u8->f32`` ≤ 2). On CPU, after the cv2 loop at ``B=1``, a row
``warp_vs_cv2_interleaved`` times ``warp u8->f32`` and the cv2 loop alternately (``measure_interleaved``): its
``vs_cv2_interleaved`` is the median per-pair ratio, steady where the machine's speed drifts between runs.
``peak_extra_mb`` (CUDA only) is ``measure``'s peak allocation above what was live before the timed runs.

Timed runs (after untimed warm-up): CUDA 100 (10 warm-up) for every row, quick 20 (3). CPU full: 50 (5) for the
``B=1`` forward rows (the interleaved row: 150 pairs), 20 (2) for the ``B=4/8`` rows and every ``fwd+bwd`` row, so
that the CPU run stays within a few minutes on a 2-core VM; CPU quick: 10 (3) forward, 5 (2) ``fwd+bwd``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from dgbev_warp.bench.timing import measure, measure_interleaved
from dgbev_warp.kernels import homography_warp as _k
from dgbev_warp.ops.warp_perspective import _inverse, warp_perspective
from dgbev_warp.reference.warp_perspective import warp_perspective_reference
from dgbev_warp.warp_runtime import launch, to_warp

N_CAM, C, H, W, HO, WO = 6, 3, 900, 1600, 256, 704
OP = "warp_perspective"


def rig_homographies(device: torch.device, samples: int = 1) -> torch.Tensor:
    """[samples·6, 3, 3] float32 source → destination homographies (resize, crop, rotate about the centre, flip); the
    six cameras' homographies repeated for every sample."""
    hs = []
    s = 0.44
    for n in range(N_CAM):
        resize = np.diag([s, s, 1.0])
        crop = np.array([[1, 0, -(W * s - WO) / 2], [0, 1, -(H * s - HO)], [0, 0, 1.0]])
        a = math.radians(5.4 * (1 if n % 2 else -1) * (n + 1) / N_CAM)
        cx, cy = (WO - 1) / 2, (HO - 1) / 2
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
        rot = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]]) @ rot @ np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
        flip = np.array([[-1, 0, WO - 1], [0, 1, 0], [0, 0, 1.0]]) if n % 2 else np.eye(3)
        hs.append(flip @ rot @ crop @ resize)
    return torch.tensor(np.stack(hs), dtype=torch.float32, device=device).repeat(samples, 1, 1)


def grid_sample_warp(images: torch.Tensor, hom: torch.Tensor) -> torch.Tensor:
    """The torch baseline: float conversion + grid build + grid_sample (zero padding, pixel-centre convention).

    ``images`` uint8 or float32 ``[N, C, H, W]`` (float32 is used as is, so gradients flow to it)."""
    x = images.float()  # [N, C, H, W]
    hinv = torch.linalg.inv(hom).to(x.device)  # [N, 3, 3] (homographies on the CPU: inverted there, then copied)
    ys, xs = torch.meshgrid(torch.arange(HO, device=x.device, dtype=torch.float32),
                            torch.arange(WO, device=x.device, dtype=torch.float32), indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1)  # [HO, WO, 3]
    src = torch.einsum("bij,hwj->bhwi", hinv, pts)  # [N, HO, WO, 3]
    sxy = src[..., :2] / src[..., 2:3]
    size = torch.tensor([W, H], device=x.device, dtype=torch.float32)
    grid = (2 * sxy + 1) / size - 1  # align_corners=False: pixel centre x ↦ (2x + 1)/W − 1
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _max_abs_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


def run(device: torch.device, quick: bool) -> list[dict]:
    device = torch.device(device)
    batches = (1,) if quick else (1, 4, 8)
    if device.type == "cuda":
        main_it = big_it = (20, 3) if quick else (100, 10)  # (iters, warmup)
    else:
        main_it, big_it = ((10, 3), (5, 2)) if quick else ((50, 5), (20, 2))
    rows: list[dict] = []

    def add(impl, B, pas, dtype, fn, out, ref, it, hom="device"):
        stats = measure(fn, device, warmup=it[1], iters=it[0])
        rows.append({"op": OP, "impl": impl, "B": B, "images": B * N_CAM, "pass": pas, "dtype": dtype, "hom": hom,
                     **stats, "max_abs_diff": _max_abs_diff(out, ref)})

    for B in batches:
        n = B * N_CAM
        it = main_it if B == 1 else big_it
        g = torch.Generator().manual_seed(0 if B == 1 else B)
        images = torch.randint(0, 256, (n, C, H, W), dtype=torch.uint8, generator=g).to(device)  # [B·6, 3, 900, 1600]
        hom = rig_homographies(device, B)  # [B·6, 3, 3]
        grad_out = torch.randn((n, C, HO, WO), generator=g).to(device)  # [B·6, 3, 256, 704]

        # ---- forward, uint8 in
        with torch.no_grad():
            def warp_f32(images=images, hom=hom):
                return warp_perspective(images, hom, (HO, WO))

            ours = warp_f32()
            add("torch_grid_sample", B, "fwd", "u8->f32", lambda: grid_sample_warp(images, hom),
                grid_sample_warp(images, hom), ours, it)
            add("warp", B, "fwd", "u8->f32", warp_f32, ours, ours, it)
            if device.type == "cuda":  # homographies built on the host, as a data pipeline does: no device sync
                hom_cpu = hom.cpu()
                add("torch_grid_sample", B, "fwd", "u8->f32", lambda: grid_sample_warp(images, hom_cpu),
                    grid_sample_warp(images, hom_cpu), ours, it, hom="cpu")
                add("warp", B, "fwd", "u8->f32", lambda: warp_perspective(images, hom_cpu, (HO, WO)),
                    warp_perspective(images, hom_cpu, (HO, WO)), ours, it, hom="cpu")
            if B == 1:
                add("warp", B, "fwd", "u8->u8", lambda: warp_perspective(images, hom, (HO, WO), out_dtype=torch.uint8),
                    warp_perspective(images, hom, (HO, WO), out_dtype=torch.uint8), ours, it)
            if device.type == "cpu":
                import cv2

                if B == 1:
                    hinv = _inverse(hom).float().contiguous()  # [6, 3, 3] destination -> source, as the op computes it
                    args = [to_warp(images), to_warp(hinv), 0, 0]

                    def per_pixel():
                        out = torch.empty((n, C, HO, WO))
                        launch(_k.warp_perspective_fwd, dim=(n, HO, WO), inputs=[*args, to_warp(out)], device=device)
                        return out

                    add("warp_per_pixel", B, "fwd", "u8->f32", per_pixel, per_pixel(), ours, it)

                hwc = [np.ascontiguousarray(images[i].permute(1, 2, 0).numpy()) for i in range(n)]  # n × [H, W, 3]
                hs = hom.double().numpy()

                def cv_loop(hwc=hwc, hs=hs):
                    return [cv2.warpPerspective(hwc[i], hs[i], (WO, HO), flags=cv2.INTER_LINEAR,
                                                borderMode=cv2.BORDER_CONSTANT) for i in range(len(hwc))]

                cv_out = torch.from_numpy(np.stack(cv_loop())).permute(0, 3, 1, 2)
                add("cv2_loop", B, "fwd", "u8->u8", cv_loop, cv_out, ours, it)
                if B == 1:
                    ab = measure_interleaved(warp_f32, cv_loop, it[1], 3 * it[0])
                    rows.append({"op": OP, "impl": "warp_vs_cv2_interleaved", "B": B, "images": n, "pass": "fwd",
                                 "hom": "device", "dtype": "u8->f32", "median_us": ab["a_median_us"], "cv2_median_us": ab["b_median_us"],
                                 "iters": 3 * it[0], "vs_cv2_interleaved": ab["ratio_median"]})
                del hwc, cv_out
            if B == 1:
                add("torch_reference", B, "fwd", "u8->f32", lambda: warp_perspective_reference(images, hom, (HO, WO)),
                    warp_perspective_reference(images, hom, (HO, WO)), ours, it)
            del ours

        # ---- forward + backward, float32 in
        x = images.float().requires_grad_(True)  # [B·6, 3, 900, 1600]

        def fwd_bwd(warp_fn, x=x, grad_out=grad_out):
            def call():
                return torch.autograd.grad((warp_fn(x) * grad_out).sum(), x)[0]
            return call

        fb = [("torch_grid_sample", fwd_bwd(lambda x: grid_sample_warp(x, hom))),
              ("warp", fwd_bwd(lambda x: warp_perspective(x, hom, (HO, WO))))]
        if B == 1:
            fb.append(("torch_reference", fwd_bwd(lambda x: warp_perspective_reference(x, hom, (HO, WO)))))
        grad_ours = fb[1][1]()
        for impl, call in fb:
            add(impl, B, "fwd+bwd", "f32->f32", call, grad_ours if impl == "warp" else call(), grad_ours, big_it)
        del x, grad_ours, fb
        if device.type == "cuda":
            torch.cuda.empty_cache()

    base = {(r["B"], r["pass"], r["hom"]): r["median_us"] for r in rows if r["impl"] == "torch_grid_sample"}
    cv = {r["B"]: r["median_us"] for r in rows if r["impl"] == "cv2_loop"}
    for r in rows:
        ref = base.get((r["B"], r["pass"], r["hom"]))
        r["speedup"] = ref / r["median_us"] if ref else None
        r["baseline"] = "torch_grid_sample" if ref else None
        if r["pass"] == "fwd" and r["B"] in cv:
            r["vs_cv2"] = r["median_us"] / cv[r["B"]]
    return rows
