"""Host time per call of the torch-facing ops on tiny inputs (so only the Python/launch overhead is timed), plus the
two small pieces changed for it: the 3×3 inverse pair of the frustum op and a sample's JPEG encoding.

    python scripts/host_overhead.py [SOURCE_TREE]

``SOURCE_TREE`` (default: this checkout) is put first on ``sys.path``, so the same script times another commit's
``dgbev_warp`` (e.g. a ``git worktree`` of it). One thread; best of 5 rounds.
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, sys.argv[1] if len(sys.argv) > 1 else str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import dgbev_warp  # noqa: E402
from dgbev_warp.grid import BEVGrid  # noqa: E402
from dgbev_warp.ops.bev_pool import bev_pool  # noqa: E402
from dgbev_warp.ops.pool_plan import build_pool_plan  # noqa: E402
from dgbev_warp.ops.warp_perspective import warp_perspective  # noqa: E402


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


torch.set_num_threads(1)
print(f"dgbev_warp from {Path(dgbev_warp.__file__).parent}")
grid = BEVGrid((-4.0, 4.0, 1.0), (-4.0, 4.0, 1.0), (-2.0, 2.0, 4.0))
plan = build_pool_plan(torch.rand(1, 1, 2, 2, 3, 3) * 8 - 4, grid)
depth, feat = torch.rand(1, 1, 2, 2, 3), torch.rand(1, 1, 2, 3, 4)
img, hom = torch.randint(0, 256, (1, 1, 4, 4), dtype=torch.uint8), torch.eye(3)[None]
with torch.no_grad():
    print(f"bev_pool, tiny: {best_us(lambda: bev_pool(depth, feat, plan)):.1f} us/call")
    print(f"warp_perspective, tiny: {best_us(lambda: warp_perspective(img, hom, (4, 4))):.1f} us/call")
dg, fg, g = depth.clone().requires_grad_(True), feat.clone().requires_grad_(True), torch.rand(1, 4, 8, 8)
print(f"bev_pool fwd with grad, tiny: {best_us(lambda: bev_pool(dg, fg, plan), 1000):.1f} us/call")
print(f"bev_pool fwd+bwd, tiny: {best_us(lambda: torch.autograd.grad(bev_pool(dg, fg, plan), (dg, fg), g), 1000):.1f} us/call")
try:
    from dgbev_warp.ops.mat3 import inverse_3x3
except ImportError:  # an older tree
    inverse_3x3 = None
m = torch.randn(1, 6, 3, 3) + 3 * torch.eye(3)
if inverse_3x3 is not None:
    print(f"inverse_3x3 [1, 6, 3, 3]: {best_us(lambda: inverse_3x3(m), 5000):.1f} us/call")
print(f"linalg.inv_ex + det [1, 6, 3, 3]: {best_us(lambda: (torch.linalg.inv_ex(m).inverse, torch.linalg.det(m)), 5000):.1f} us/call")
try:
    from dgbev_warp.data.formats.common import encode_jpeg, encode_jpegs
except ImportError:
    encode_jpegs = None
if encode_jpegs is not None:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:450, 0:800]
    imgs = [np.clip(np.stack([x * 0.3 + k * 10, y * 0.5, (x + y) * 0.15], -1) + rng.normal(0, 6, (450, 800, 3)),
                    0, 255).astype(np.uint8) for k in range(6)]  # a sample's six 800x450 camera images
    seq = best_us(lambda: [encode_jpeg(i, "x") for i in imgs], 10) / 1e3
    par = best_us(lambda: encode_jpegs(imgs, ["x"] * 6), 10) / 1e3
    print(f"six 800x450 JPEGs: one after another {seq:.1f} ms, encode_jpegs {par:.1f} ms")
