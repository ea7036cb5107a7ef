"""A/B of the pooling op between two source trees, in alternating subprocesses on one machine.

    python scripts/ab_pool_trees.py DEVICE B ROUNDS TREE_A TREE_B

Each tree is a folder holding a ``dgbev_warp`` package (with its ``kernels`` inside, e.g. from
``git archive``). Every round runs one subprocess per tree (order swapped every round) that times ``bev_pool`` at the
bench size (``dgbev_warp.bench.bench_pool``: N=6, D=112, 16x44, C=80, 128x128) with that tree's own
``dgbev_warp.bench.timing.measure`` (CUDA events on GPU): fp32 forward and forward+backward, 50 runs after 5
warm-ups. Prints each round and the median over rounds per tree, and B/A.
"""
import json
import statistics
import subprocess
import sys

CHILD = r"""
import json, sys, torch
from dgbev_warp.bench import bench_pool
from dgbev_warp.bench.timing import measure
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.pool_plan import build_pool_plan
dev, B = torch.device(sys.argv[1]), int(sys.argv[2])
torch.manual_seed(0)
plan = build_pool_plan(bench_pool.geometry(B, dev), BEVGrid())
depth = torch.rand(B, 6, 112, 16, 44, device=dev).softmax(2).requires_grad_(True)  # [B, N, D, fH, fW]
feat = torch.randn(B, 6, 16, 44, 80, device=dev).requires_grad_(True)  # [B, N, fH, fW, C]
g = torch.randn(B, 80, 128, 128, device=dev)  # [B, C, Y, X]
(plan.feat_runs if hasattr(plan, "feat_runs") else plan.feat_sorted)()  # build the backward arrays up front
def fwd():
    with torch.no_grad():
        bev_pool(depth, feat, plan)
def fwd_bwd():
    torch.autograd.grad(bev_pool(depth, feat, plan), (depth, feat), g)
iters = 50 if dev.type == "cuda" else 5
print(json.dumps({"fwd": measure(fwd, dev, 5, iters)["median_us"], "fwd+bwd": measure(fwd_bwd, dev, 5 if dev.type == "cuda" else 1, iters)["median_us"]}))
"""


def run(tree: str, device: str, B: int) -> dict:
    env_path = f"import sys; sys.path.insert(0, {tree!r})\n"
    out = subprocess.run([sys.executable, "-c", env_path + CHILD, device, str(B)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    device, B, rounds, tree_a, tree_b = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
    res = {tree_a: [], tree_b: []}
    for r in range(rounds):
        order = (tree_a, tree_b) if r % 2 == 0 else (tree_b, tree_a)
        for tree in order:
            res[tree].append(run(tree, device, B))
            print(f"round {r} {tree}: {res[tree][-1]}", flush=True)
    print(f"device {device}, B={B}, {rounds} rounds (medians over rounds of each round's median, µs):")
    for p in ("fwd", "fwd+bwd"):
        a = statistics.median(x[p] for x in res[tree_a])
        b = statistics.median(x[p] for x in res[tree_b])
        print(f"  {p:8s} A {tree_a}: {a:10.1f}   B {tree_b}: {b:10.1f}   A/B {a / b:5.2f}x")


if __name__ == "__main__":
    main()
