"""Host time per call of the torch-facing ops on tiny inputs, so that only the Python, validation and launch
overhead is timed (on CUDA this is what a small op costs however fast its kernel is).

    python -m dgbev_warp.bench.host_overhead

One thread; each line is the best of 5 rounds of many calls (wall time, so run it on an idle machine). To compare two commits, run it from a ``git worktree``
of each (``python -m`` imports the package of the current directory).
"""
from __future__ import annotations

import time
from pathlib import Path


def best_us(fn, calls: int = 3000) -> float:
    for _ in range(200):
        fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main() -> int:
    import torch

    import dgbev_warp
    from dgbev_warp.grid import BEVGrid
    from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2, build_frustum_plan
    from dgbev_warp.ops.mat3 import inverse_3x3
    from dgbev_warp.ops.pool_plan import build_pool_plan
    from dgbev_warp.ops.warp_perspective import warp_perspective

    torch.set_num_threads(1)
    print(f"dgbev_warp from {Path(dgbev_warp.__file__).parent}")
    grid = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0), (-2.0, 2.0, 4.0))
    geom = torch.rand(1, 1, 2, 2, 3, 3) * 8 - 4
    plan = build_pool_plan(geom, grid)
    depth, feat = torch.rand(1, 1, 2, 2, 3), torch.rand(1, 1, 2, 3, 4)
    img, hom = torch.randint(0, 256, (1, 1, 4, 4), dtype=torch.uint8), torch.eye(3)[None]
    with torch.no_grad():
        print(f"bev_pool, no grad: {best_us(lambda: bev_pool(depth, feat, plan)):.1f} us/call")
        print(f"warp_perspective, no grad: {best_us(lambda: warp_perspective(img, hom, (4, 4))):.1f} us/call")
    dg, fg, g = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True), torch.rand(1, 4, 8, 8)
    print(f"bev_pool fwd with grad: {best_us(lambda: bev_pool(dg, fg, plan), 1000):.1f} us/call")
    print(f"bev_pool fwd+bwd: {best_us(lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), g), 1000):.1f} "
          f"us/call")
    fplan = build_frustum_plan(geom, grid)
    with torch.no_grad():
        print(f"bev_pool (frustum plan), no grad: {best_us(lambda: bev_pool(depth, feat, fplan)):.1f} us/call")
    print(f"bev_pool (frustum plan) fwd+bwd: "
          f"{best_us(lambda: torch.autograd.grad(bev_pool(dg, fg, fplan), (dg, fg), g), 1000):.1f} us/call")
    print(f"build_frustum_plan: {best_us(lambda: build_frustum_plan(geom, grid), 1000):.1f} us/call")
    print(f"build_pool_plan + prepare: {best_us(lambda: build_pool_plan(geom, grid).prepare(), 300):.1f} us/call")
    B, nz, ny, nx = plan.bev_shape
    v2 = (plan.ranks_depth, plan.ranks_feat, plan.ranks_bev, (B, nz, ny, nx, 4), plan.interval_starts,
          plan.interval_lengths)
    g5 = torch.rand(1, 4, nz, ny, nx)
    with torch.no_grad():
        print(f"bev_pool_v2 (drop-in), no grad: {best_us(lambda: bev_pool_v2(depth, feat, *v2), 1000):.1f} us/call")
    print(f"bev_pool_v2 (drop-in) fwd+bwd: "
          f"{best_us(lambda: torch.autograd.grad(bev_pool_v2(dg, fg, *v2), (dg, fg), g5), 1000):.1f} us/call")
    m = torch.randn(1, 6, 3, 3) + 3 * torch.eye(3)
    print(f"inverse_3x3 [1, 6, 3, 3] (the frustum op's): {best_us(lambda: inverse_3x3(m), 5000):.1f} us/call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
