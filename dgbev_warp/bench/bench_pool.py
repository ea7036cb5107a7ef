"""BEV pooling benchmark: Warp op vs the pure-torch reference vs LSS's cumsum trick, plus plan building.

Setting (BEVDet-like nuScenes): N=6 cameras around the car (1600×900 images, fx≈1260, resized ×0.44 and cropped to a
704×256 network input), stride 16 → fH×fW = 16×44, D=112 depth bins 2..58 m step 0.5, C=80, 128×128 BEV grid
(the default :class:`~dgbev_warp.grid.BEVGrid`). Geometry from :func:`dgbev_warp.ops.frustum.frustum_points` with a
small random yaw/offset per sample so that samples differ.

Convention: rows are dicts ``op, impl, B, pass, dtype, median_us, p10_us, p90_us, peak_extra_mb`` plus ``speedup``
(reference median / this median, same B and pass), ``iters``, ``inputs_mb`` (depth + feat) and ``result_mb`` (the
output, plus the two input gradients for ``fwd+bwd``), so that ``peak_extra_mb - result_mb`` is the op's scratch.
"""
from __future__ import annotations

import math

import torch

from dgbev_warp.bench.timing import measure
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_cumsum, bev_pool_plan_reference

N_CAM, D_BINS, FH, FW, C, STRIDE = 6, (2.0, 58.0, 0.5), 16, 44, 80, 16
CAM_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, -110.0, 110.0)  # front, front-right, front-left, back, back-right, back-left


def nuscenes_like_cameras(B: int, device: torch.device, seed: int = 0):
    """intrinsics [B,N,3,3], sensor2ego [B,N,4,4], img_aug [B,N,3,3], bev_aug [B,4,4] (float32)."""
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]])
    scale, crop_top = 0.44, 900 * 0.44 - 256  # 1600×900 → 704×396 → crop rows to 704×256
    aug = torch.tensor([[scale, 0.0, 0.0], [0.0, scale, -crop_top], [0.0, 0.0, 1.0]])
    cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera looking along +x
    s2e = torch.zeros(B, N_CAM, 4, 4)
    for b in range(B):
        for n, yaw in enumerate(CAM_YAWS_DEG):
            a = math.radians(yaw) + 0.02 * float(torch.randn((), generator=gen))
            rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            s2e[b, n, :3, :3] = rz @ cam_to_ego
            s2e[b, n, :3, 3] = torch.tensor([1.0 + 0.8 * math.cos(a), 0.8 * math.sin(a), 1.6])
            s2e[b, n, 3, 3] = 1.0
    bev = torch.eye(4).repeat(B, 1, 1)
    for b in range(B):
        a = 0.2 * float(torch.rand((), generator=gen)) - 0.1
        bev[b, :2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    expand = lambda t: t.expand(B, N_CAM, 3, 3).contiguous().to(device)  # noqa: E731
    return expand(K), s2e.to(device), expand(aug), bev.to(device)


def geometry(B: int, device: torch.device) -> torch.Tensor:
    """[B, 6, 112, 16, 44, 3] augmented-ego points."""
    bins = torch.arange(*D_BINS, device=device)  # [112]
    K, s2e, aug, bev = nuscenes_like_cameras(B, device)
    try:
        from dgbev_warp.ops.frustum import frustum_points
    except ImportError:  # pragma: no cover - the frustum op is another module; fall back to plain torch
        frustum_points = None
    if frustum_points is not None:
        return frustum_points(K, s2e, aug, bev, (FH, FW), STRIDE, bins)
    v, u = torch.meshgrid(torch.arange(FH, device=device), torch.arange(FW, device=device), indexing="ij")
    pix = torch.stack([(u + 0.5) * STRIDE - 0.5, (v + 0.5) * STRIDE - 0.5, torch.ones_like(u, dtype=torch.float)], -1)
    p = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(aug), pix.float())
    rays = torch.einsum("bnij,bnhwj->bnhwi", torch.linalg.inv(K), p / p[..., 2:3])  # [B,N,fH,fW,3], z = 1
    cam = rays[:, :, None] * bins.view(1, 1, -1, 1, 1, 1)  # [B,N,D,fH,fW,3]
    m = bev[:, None, :3, :3] @ s2e[:, :, :3, :]  # [B,N,3,4]
    m[..., 3] += bev[:, None, :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", m[..., :3], cam) + m[:, :, None, None, None, :, 3]


def _mb(*ts) -> float:
    return sum(t.numel() * t.element_size() for t in ts) / 2**20


def run(device: torch.device, quick: bool) -> list[dict]:
    device = torch.device(device)
    batches = (1,) if quick else (1, 4, 8)
    iters, warmup = (10, 2) if quick else (50, 5)
    dtypes = [torch.float32, torch.float16, torch.bfloat16]
    rows: list[dict] = []

    def add(op, impl, B, pas, dtype, stats, inputs_mb, result_mb, ref=None):
        row = {"op": op, "impl": impl, "B": B, "pass": pas, "dtype": str(dtype).replace("torch.", ""), **stats,
               "inputs_mb": round(inputs_mb, 2), "result_mb": round(result_mb, 2)}
        row["speedup"] = (ref / stats["median_us"]) if ref else None
        rows.append(row)
        return stats["median_us"]

    grid = BEVGrid()
    for B in batches:
        geom = geometry(B, device)
        plan = build_pool_plan(geom, grid)
        # the plan with what a forward needs (the sort, its runs and their schedule), then the backward's runs
        st = measure(lambda: build_pool_plan(geom, grid).schedule(), device, warmup=warmup, iters=iters)
        add("pool_plan", "torch-sort", B, "build", torch.float32, st, _mb(geom), _mb(plan.ranks, plan.runs()))
        rows[-1].update(points_in_grid=plan.num_points, cells_hit=plan.num_intervals, points_total=geom[..., 0].numel(),
                        runs=int(plan.runs().shape[1]))
        st = measure(lambda: plan._cache.pop("feat_runs", None) or plan.feat_runs(), device, warmup=warmup, iters=iters)
        add("pool_plan", "torch-sort", B, "build_bwd_arrays", torch.float32, st, _mb(geom), _mb(plan.feat_runs()[0]))
        plan.schedule()
        plan_one_pass = build_pool_plan(geom, grid, max_chunk=0)
        g = torch.Generator(device=device).manual_seed(B)
        depth32 = torch.rand(B, N_CAM, len(torch.arange(*D_BINS)), FH, FW, device=device, generator=g).softmax(2)
        feat32 = torch.randn(B, N_CAM, FH, FW, C, device=device, generator=g)
        for pas in ("fwd", "fwd+bwd"):
            impls = [("torch_reference", torch.float32, bev_pool_plan_reference), ("lss_cumsum", torch.float32, bev_pool_cumsum)]
            impls += [("warp", dt, bev_pool) for dt in dtypes]
            # the same op with every cell's runs summed in one pass (max_chunk=0), against the default chunked one
            impls += [("warp_one_pass", torch.float32, lambda d, f, _p: bev_pool(d, f, plan_one_pass))]
            ref_us = None
            for impl, dt, fn in impls:
                depth = depth32.to(dt).requires_grad_(pas == "fwd+bwd")
                feat = feat32.to(dt).requires_grad_(pas == "fwd+bwd")
                out_mb = B * C * grid.ny * grid.nx * depth.element_size() / 2**20
                if pas == "fwd":
                    def call(fn=fn, depth=depth, feat=feat):
                        with torch.no_grad():
                            return fn(depth, feat, plan)
                    res_mb = out_mb
                else:
                    grad = torch.randn(B, C, grid.ny, grid.nx, device=device).to(dt)

                    def call(fn=fn, depth=depth, feat=feat, grad=grad):
                        return torch.autograd.grad(fn(depth, feat, plan), (depth, feat), grad)
                    res_mb = out_mb + _mb(depth, feat)
                # the LSS cumsum baseline may take seconds per call on some devices: at most ~3 s of timed runs each
                st = measure(call, device, warmup=warmup, iters=iters, budget_s=3.0 if impl == "lss_cumsum" else None)
                us = add("bev_pool", impl, B, pas, dt, st, _mb(depth, feat), res_mb, ref=ref_us)
                if impl == "torch_reference":
                    ref_us = us
                    rows[-1]["speedup"] = 1.0
    return rows
