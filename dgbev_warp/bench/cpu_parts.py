"""The plan path on the CPU with its launches in concurrent parts against the same launches whole, in one process.

    python -m dgbev_warp.bench.cpu_parts [--batch 1] [--threads 2] [--rounds 10]

``bev_pool`` on a prepared ``PoolPlan`` of the pooling bench's geometry (``B`` samples of six nuScenes-like cameras,
112 depth bins, a 16×44 feature map, C = 80, the 128×128 grid), fp32: forward without grad and forward+backward.
The two plans differ only in :data:`~dgbev_warp.warp_runtime.MIN_ITEMS_PER_PART` at their first call (a huge value:
every launch whole; the default: launches of enough items in ``--threads`` parts). The rounds alternate between
them; each line gives the best of 5 calls per round, every round's value and the ratio of the two bests. On a shared
machine a round whose parts did not get their cores shows as an outlier.
"""
from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    import torch

    import dgbev_warp.warp_runtime as wr
    from dgbev_warp.bench.bench_pool import geometry
    from dgbev_warp.grid import BEVGrid
    from dgbev_warp.ops.bev_pool import bev_pool
    from dgbev_warp.ops.pool_plan import build_pool_plan

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.cpu_parts", description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads: the parts of a launch")
    ap.add_argument("--rounds", type=int, default=10)
    a = ap.parse_args(argv)
    if a.batch < 1 or a.threads < 1 or a.rounds < 1:
        ap.error("--batch, --threads and --rounds must be >= 1")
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

    best: dict = {}
    for _ in range(a.rounds):
        for name in plans:
            for pas, fn in (("fwd", forward), ("fwd+bwd", forward_backward)):
                times = []
                for _ in range(5):
                    t0 = time.perf_counter()
                    fn(plans[name])
                    times.append(time.perf_counter() - t0)
                best.setdefault((name, pas), []).append(min(times) * 1e3)
    print(f"bev_pool + PoolPlan on the CPU, B={a.batch}, {a.threads} threads, fp32, C=80; ms (best of 5 calls a round)")
    for pas in ("fwd", "fwd+bwd"):
        w, p = best[("whole", pas)], best[("parts", pas)]
        print(f"{pas}: whole launches {min(w):.2f} ({', '.join(f'{x:.1f}' for x in w)}); "
              f"parts {min(p):.2f} ({', '.join(f'{x:.1f}' for x in p)}); whole / parts {min(w) / min(p):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
