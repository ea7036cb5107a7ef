"""A/B in one process: four-channels-per-thread pool kernels vs one-channel kernels at the bench sizes.

    python scripts/ab_pool_vec4.py cpu|cuda B ROUNDS

The two variants alternate within each round; the first round (compilation, caches) is dropped.
"""
import importlib
import sys
import time

import torch

from dgbev_warp.bench import bench_pool
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan

op = importlib.import_module("dgbev_warp.ops.bev_pool")  # the module (the package re-exports the function)
dev, B, rounds = torch.device(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
plan = build_pool_plan(bench_pool.geometry(B, dev), BEVGrid())
depth = torch.rand(B, 6, 112, 16, 44, device=dev).softmax(2).requires_grad_(True)  # [B, N, D, fH, fW]
feat = torch.randn(B, 6, 16, 44, 80, device=dev).requires_grad_(True)  # [B, N, fH, fW, C]
g = torch.randn(B, 80, 128, 128, device=dev)  # [B, C, Y, X]
vec4 = op._vec4


def timed(fn) -> float:
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def fwd():
    with torch.no_grad():
        bev_pool(depth, feat, plan)


def fwd_bwd():
    torch.autograd.grad(bev_pool(depth, feat, plan), (depth, feat), g)


res = {f"{v} {p}": [] for p in ("fwd", "fwd+bwd") for v in ("vec4", "scalar")}
try:
    for _ in range(rounds):
        for name, choice in (("vec4", vec4), ("scalar", lambda dtype, channels: None)):
            op._vec4 = choice
            res[f"{name} fwd"].append(timed(fwd))
            res[f"{name} fwd+bwd"].append(timed(fwd_bwd))
finally:
    op._vec4 = vec4
for k, v in res.items():
    v = sorted(v[1:])
    print(f"{k}: median {1e3 * v[len(v) // 2]:.2f} ms over {len(v)} rounds")
