"""The plan path on the CPU with its launches in concurrent parts against the same launches whole, in one process.

    python -m dgbev_warp.bench.cpu_parts [--batch 1] [--threads 2] [--calls 30]

``bev_pool`` on a prepared ``PoolPlan`` of the pooling bench's geometry (``B`` samples of six nuScenes-like cameras,
112 depth bins, a 16×44 feature map, C = 80, the 128×128 grid), fp32: forward without grad and forward+backward.
The two plans differ only in :data:`~dgbev_warp.warp_runtime.MIN_ITEMS_PER_PART` at their first call (a huge value:
every launch whole; the default: launches of enough items in ``--threads`` parts), timed as interleaved pairs of
calls (:func:`~dgbev_warp.bench.timing.measure_interleaved`: on a shared machine whose speed drifts, the median of
the pairs' ratios is steadier than a ratio of two separate medians).
"""
from __future__ import annotations

import argparse


def main(argv=None) -> int:
    import torch

    import dgbev_warp.warp_runtime as wr
    from dgbev_warp.bench.bench_pool import geometry
    from dgbev_warp.bench.timing import measure_interleaved
    from dgbev_warp.grid import BEVGrid
    from dgbev_warp.ops.bev_pool import bev_pool
    from dgbev_warp.ops.pool_plan import build_pool_plan

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.cpu_parts", description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads: the parts of a launch")
    ap.add_argument("--calls", type=int, default=30, help="interleaved pairs of calls per pass")
    a = ap.parse_args(argv)
    if a.batch < 1 or a.threads < 1 or a.calls < 1:
        ap.error("--batch, --threads and --calls must be >= 1")
    torch.manual_seed(0)
    torch.set_num_threads(a.threads)
    cpu = torch.device("cpu")
    geom = geometry(a.batch, cpu)
    B, N, D, fH, fW = geom.shape[:5]
    depth = torch.rand(B, N, D, fH, fW).softmax(2)
    feat = torch.randn(B, N, fH, fW, 80)
    default = wr.MIN_ITEMS_PER_PART
    plans = {}
    for name, minimum in (("whole", 2**62), ("parts", default)):
        wr.MIN_ITEMS_PER_PART = minimum  # read when the plan's launches are recorded, at its first call
        plans[name] = build_pool_plan(geom, BEVGrid()).prepare()
        d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
        out = bev_pool(d, f, plans[name])
        torch.autograd.grad(out, (d, f), torch.ones_like(out))  # records the backward's launches too
    wr.MIN_ITEMS_PER_PART = default

    def forward(plan):
        with torch.no_grad():
            bev_pool(depth, feat, plan)

    def forward_backward(plan):
        d, f = depth.clone().requires_grad_(), feat.clone().requires_grad_()
        out = bev_pool(d, f, plan)
        torch.autograd.grad(out, (d, f), torch.ones_like(out))

    print(f"bev_pool + PoolPlan on the CPU, B={a.batch}, {a.threads} threads, fp32, C=80; medians of "
          f"{a.calls} interleaved pairs of calls (measure_interleaved), ms")
    for pas, fn in (("fwd", forward), ("fwd+bwd", forward_backward)):
        r = measure_interleaved(lambda: fn(plans["whole"]), lambda: fn(plans["parts"]), iters=a.calls)
        print(f"{pas}: whole launches {r['a_median_us'] / 1e3:.2f}; parts {r['b_median_us'] / 1e3:.2f}; "
              f"whole / parts {r['ratio_median']:.2f}x (median of the pairs' ratios)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
