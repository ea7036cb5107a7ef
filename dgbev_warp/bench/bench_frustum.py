"""Frustum-geometry benchmark: the Warp op vs the pure-torch reference, forward and forward+backward.

Setting (BEVDet-like nuScenes): N=6 cameras (1600×900 images resized ×0.44 and cropped to 704×256), stride 16 →
fH×fW = 16×44, D=112 depth bins 2..58 m step 0.5, float32; cameras from
:func:`dgbev_warp.bench.bench_pool.nuscenes_like_cameras`. ``fwd+bwd`` differentiates w.r.t. ``sensor2ego``,
``bev_aug`` and ``depth_scale`` (the inputs a DG-BEV model learns through) with a random output gradient.

Convention: rows are dicts ``op, impl, B, pass, dtype, median_us, p10_us, p90_us, peak_extra_mb, speedup`` (reference
median / this median, same B and pass; 1.0 for the reference itself), ``iters`` and ``result_mb`` (the output
``[B, 6, 112, 16, 44, 3]``, plus the input gradients for ``fwd+bwd``).
"""
from __future__ import annotations

import torch

from dgbev_warp.bench.bench_pool import D_BINS, FH, FW, N_CAM, STRIDE, nuscenes_like_cameras
from dgbev_warp.bench.timing import measure
from dgbev_warp.ops.frustum import frustum_points


def run(device: torch.device, quick: bool) -> list[dict]:
    device = torch.device(device)
    batches = (1,) if quick else (1, 4, 8)
    iters, warmup = (10, 2) if quick else (50, 5)
    bins = torch.arange(*D_BINS, device=device)  # [112]
    rows: list[dict] = []
    for B in batches:
        K, s2e, aug, bev = nuscenes_like_cameras(B, device)
        scale = torch.ones(B, N_CAM, device=device)
        out_mb = B * N_CAM * bins.numel() * FH * FW * 3 * 4 / 2**20
        for pas in ("fwd", "fwd+bwd"):
            ref_us = None
            for impl in ("torch", "warp"):
                if pas == "fwd":
                    def call(impl=impl):
                        with torch.no_grad():
                            return frustum_points(K, s2e, aug, bev, (FH, FW), STRIDE, bins, scale, backend=impl)
                    res_mb = out_mb
                else:
                    e = s2e.clone().requires_grad_(True)
                    b_ = bev.clone().requires_grad_(True)
                    sc = scale.clone().requires_grad_(True)
                    grad = torch.randn(B, N_CAM, bins.numel(), FH, FW, 3, device=device,
                                       generator=torch.Generator(device=device).manual_seed(B))

                    def call(impl=impl, e=e, b_=b_, sc=sc, grad=grad):
                        out = frustum_points(K, e, aug, b_, (FH, FW), STRIDE, bins, sc, backend=impl)
                        return torch.autograd.grad(out, (e, b_, sc), grad)
                    res_mb = out_mb
                stats = measure(call, device, warmup=warmup, iters=iters)
                if impl == "torch":
                    ref_us = stats["median_us"]
                rows.append({"op": "frustum", "impl": "warp" if impl == "warp" else "torch_reference", "B": B,
                             "pass": pas, "dtype": "float32", **stats, "speedup": ref_us / stats["median_us"],
                             "baseline": "torch_reference", "result_mb": round(res_mb, 2)})
    return rows
