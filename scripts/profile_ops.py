"""Host-side profile of the torch-facing ops (where per-call time goes): python scripts/profile_ops.py [cuda|cpu]."""
import cProfile
import pstats
import sys
import time

import torch

from dgbev_warp.bench import bench_pool, bench_warp
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.ops.warp_perspective import warp_perspective

dev = torch.device(sys.argv[1] if len(sys.argv) > 1 else "cuda")


def sync() -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def profile(name: str, fn, calls: int = 50) -> None:
    """Host time per call (enqueue only, and with the final sync), then the cProfile top entries."""
    for _ in range(5):
        fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    t1 = time.perf_counter()
    sync()
    print(f"{name}: host {1e6 * (t1 - t0) / calls:.0f} us/call enqueue, "
          f"{1e6 * (time.perf_counter() - t0) / calls:.0f} us/call total")
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(calls):
        fn()
    pr.disable()
    pstats.Stats(pr).sort_stats("tottime").print_stats(14)


img = torch.randint(0, 256, (6, 3, 900, 1600), dtype=torch.uint8, device=dev)
hom = bench_warp.rig_homographies(dev)
geom = bench_pool.geometry(8, dev)
plan = build_pool_plan(geom, BEVGrid())
depth = torch.rand(8, 6, 112, 16, 44, device=dev).softmax(2)
feat = torch.randn(8, 6, 16, 44, 80, device=dev)
with torch.no_grad():
    profile("warp", lambda: warp_perspective(img, hom, (256, 704)))
    profile("pool B=8", lambda: bev_pool(depth, feat, plan))
if dev.type == "cuda":
    from torch.profiler import ProfilerActivity, profile as torch_profile

    with torch.no_grad(), torch_profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(10):
            bev_pool(depth, feat, plan)
            warp_perspective(img, hom, (256, 704))
        torch.cuda.synchronize()
    print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=15))
