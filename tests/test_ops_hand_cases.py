"""Hand-computed cases for the real geometry ops the detector uses (``ops.frustum.frustum_points``,
``ops.pool_plan.build_pool_plan`` + ``ops.bev_pool.bev_pool``), both backends.

(These cases used to check test-only stand-ins of the ops, kept for before the real ops existed; no production path
ever ran the stand-ins, so the cases now check the real ops.)
"""
import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.frustum import frustum_points
from dgbev_warp.ops.pool_plan import build_pool_plan


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_frustum_point_projects_back_to_its_cell_centre(device, backend):
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], device=device).view(1, 1, 3, 3)
    E = torch.eye(4, device=device).view(1, 1, 4, 4).clone()
    E[..., :3, 3] = torch.tensor([1.0, 2.0, 3.0], device=device)
    A = torch.diag(torch.tensor([0.5, 0.5, 1.0], device=device)).view(1, 1, 3, 3)  # input = original / 2
    bins = torch.tensor([4.0, 8.0], device=device)
    pts = frustum_points(K, E, A, torch.eye(4, device=device)[None], (2, 3), 16, bins, backend=backend)
    assert pts.shape == (1, 1, 2, 2, 3, 3)
    cam = (pts[0, 0] - torch.tensor([1.0, 2.0, 3.0], device=device)).cpu()  # identity rotation: camera = ego - t
    # camera z is the bin value (depth bins are camera-z depth)
    torch.testing.assert_close(cam[..., 2], torch.tensor([4.0, 8.0]).view(2, 1, 1).expand(2, 2, 3))
    # back through K and img_aug: cell (i, j) sits at input pixel ((j + 0.5)·16 − 0.5, (i + 0.5)·16 − 0.5)
    uv = cam @ K[0, 0].cpu().T
    uin = 0.5 * uv[..., :2] / uv[..., 2:]  # [D, fH, fW, 2]
    j, i = torch.meshgrid(torch.arange(3.0), torch.arange(2.0), indexing="xy")
    want = torch.stack([(j + 0.5) * 16 - 0.5, (i + 0.5) * 16 - 0.5], -1)  # [fH, fW, 2]
    for d in range(2):
        torch.testing.assert_close(uin[d], want, rtol=0, atol=1e-3)
    assert uin[0, 0, 1].tolist() == pytest.approx([23.5, 7.5], abs=1e-3)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_pool_sums_depth_weighted_features_per_cell(device, backend):
    grid = BEVGrid((0.0, 4.0, 1.0), (0.0, 2.0, 1.0), (-1.0, 1.0, 2.0))  # 4 x 2 cells, one z slab
    geom = torch.tensor([[0.5, 0.5, 0.0], [0.7, 0.2, 0.0], [3.5, 1.5, 0.0], [9.0, 0.0, 0.0]],
                        device=device).view(1, 1, 4, 1, 1, 3)  # D = 4 points of one pixel; the last one outside
    depth = torch.tensor([1.0, 2.0, 3.0, 4.0], device=device).view(1, 1, 4, 1, 1)
    feat = torch.tensor([[1.0, 10.0]], device=device).view(1, 1, 1, 1, 2)
    bev = bev_pool(depth, feat, build_pool_plan(geom, grid), backend=backend)
    assert bev.shape == (1, 2, 2, 4)  # [B, nz*C, ny, nx]
    bev = bev.cpu()
    # cell (x 0, y 0): points 0 and 1, depth 1 + 2; cell (x 3, y 1): point 2, depth 3; point 3 is dropped
    assert bev[0, :, 0, 0].tolist() == [3.0, 30.0] and bev[0, :, 1, 3].tolist() == [3.0, 30.0]
    assert float(bev.sum()) == 66.0
