"""A/B in one process: four-channels-per-thread pool kernels vs one-channel kernels at the bench sizes.

    python scripts/ab_pool_vec4.py cpu|cuda B ROUNDS
"""
import importlib, sys, time, torch
from dgbev_warp.bench import bench_pool
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
op = importlib.import_module("dgbev_warp.ops.bev_pool")
dev = torch.device(sys.argv[1]); B = int(sys.argv[2]); rounds = int(sys.argv[3])
geom = bench_pool.geometry(B, dev); plan = build_pool_plan(geom, BEVGrid())
depth = torch.rand(B, 6, 112, 16, 44, device=dev).softmax(2).requires_grad_(True)
feat = torch.randn(B, 6, 16, 44, 80, device=dev).requires_grad_(True)
g = torch.randn(B, 80, 128, 128, device=dev)
real = op._vec4
def sync(): torch.cuda.synchronize() if dev.type == "cuda" else None
def timeit(f):
    sync(); t0 = time.perf_counter(); f(); sync(); return time.perf_counter() - t0
res = {k: [] for k in ("vec4 fwd", "scalar fwd", "vec4 fwd+bwd", "scalar fwd+bwd")}
for r in range(rounds):
    for name, fn in (("vec4", real), ("scalar", lambda dt, c: None)):
        op._vec4 = fn
        with torch.no_grad():
            res[f"{name} fwd"].append(timeit(lambda: bev_pool(depth, feat, plan)))
        res[f"{name} fwd+bwd"].append(timeit(lambda: torch.autograd.grad(bev_pool(depth, feat, plan), (depth, feat), g)))
op._vec4 = real
for k, v in res.items():
    v = sorted(v[1:]); print(f"{k}: median {1e3 * v[len(v) // 2]:.2f} ms over {len(v)} rounds")
