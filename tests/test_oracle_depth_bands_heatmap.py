"""Hand-made cases with known answers: the depth-error bands, and heatmap targets where two objects' Gaussians
overlap.

Depth bands: logits that put probability exactly 1/2 on two bins (the others at −1e9, exp underflows to 0), so each
cell's expected depth is the mean of two bin values; the reference is the target bin's value; both times the
camera's depth scale. Each cell's abs-rel error and band (``lo <= ref < hi``, metres) is worked out below by hand.

Heatmaps: boxes small enough that every radius is ``min_radius``; the expected heatmap is built here from the
Gaussian's definition, ``exp(−(dx² + dy²) / (2σ²))`` with ``σ = (2r + 1) / 6`` over ``|dx|, |dy| <= r``, combined
by the maximum: each object keeps its peak of exactly 1 at its centre cell, the overlap holds the larger value, and
another class's object never leaks into this class's channel.
"""
import math

import numpy as np
import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.center_targets import assign_targets
from dgbev_warp.pipeline.depth_error import DepthErrorBands

BINS = torch.tensor([2.0, 6.0, 12.0, 18.0, 25.0, 35.0, 45.0, 55.0], dtype=torch.float64)


def _logits(pairs, shape):
    """[1, N, D, fH, fW] logits; cell (n, y, x) gets probability 1/2 on each bin of ``pairs[(n, y, x)]``."""
    n_cam, fh, fw = shape
    lg = torch.full((1, n_cam, len(BINS), fh, fw), -1e9)
    for (n, y, x), (a, b) in pairs.items():
        lg[0, n, a, y, x] = 0.0
        lg[0, n, b, y, x] = 0.0
    return lg


def test_depth_error_bands_on_a_hand_made_case():
    shape = (2, 2, 3)
    # cell: (two predicted bins, target bin); camera 0 has depth scale 1.0, camera 1 has 2.0
    cells = {(0, 0, 0): ((0, 1), 1),  # pred (2+6)/2 = 4, ref 6: |4-6|/6 = 1/3, band 0-10
             (0, 0, 1): ((2, 2), 2),  # pred 12, ref 12: 0, band 10-20
             (0, 1, 2): ((3, 4), 3),  # pred 21.5, ref 18: 3.5/18, band 10-20
             (1, 0, 0): ((0, 0), 1),  # pred 2*2 = 4, ref 2*6 = 12: 8/12, band 10-20
             (1, 1, 1): ((5, 6), 4),  # pred 2*40 = 80, ref 2*25 = 50: 30/50, band >= 50 (50 is not in 40-50)
             (1, 0, 2): ((1, 2), 2)}  # pred 2*9 = 18, ref 2*12 = 24: 6/24, band 20-30
    targets = torch.full((1,) + shape, -1, dtype=torch.int64)
    for (n, y, x), (_, t) in cells.items():
        targets[0, n, y, x] = t
    bands = DepthErrorBands()
    bands.add(_logits({k: v[0] for k, v in cells.items()}, shape), targets, BINS.float(), torch.tensor([[1.0, 2.0]]))
    # a second batch without depth scale (metric bins): one cell, pred (25+35)/2 = 30, ref 35 -> 5/35, band 30-40
    t2 = torch.tensor([[[[5]]]])
    bands.add(_logits({(0, 0, 0): (4, 5)}, (1, 1, 1)), t2, BINS.float(), None)
    bands.add(_logits({}, (1, 1, 1)), None, BINS.float(), None)  # no targets: nothing added
    res = bands.result()
    want = {"0-10m": [1 / 3], "10-20m": [0.0, 3.5 / 18, 8 / 12], "20-30m": [6 / 24], "30-40m": [5 / 35],
            "40-50m": [], ">=50m": [30 / 50]}
    assert set(res) == set(want) | {"all"}
    for band, errs in want.items():
        assert res[band]["cells"] == len(errs), band
        if errs:
            assert res[band]["abs_rel"] == pytest.approx(np.mean(errs), abs=1e-6), band
        else:
            assert res[band]["abs_rel"] is None
    every = [e for errs in want.values() for e in errs]
    assert res["all"]["cells"] == len(every)
    assert res["all"]["abs_rel"] == pytest.approx(np.mean(every), abs=1e-6)


def test_a_band_edge_belongs_to_the_band_above():
    """ref exactly 10 m -> 10-20 m; 9.99 m -> 0-10 m (``lo <= ref < hi``)."""
    bins = torch.tensor([9.99, 10.0])
    bands = DepthErrorBands()
    t = torch.tensor([[[[0, 1]]]])
    bands.add(_logits_two(bins), t, bins, None)
    res = bands.result()
    assert res["0-10m"]["cells"] == 1 and res["10-20m"]["cells"] == 1


def _logits_two(bins):
    lg = torch.full((1, 1, 2, 1, 2), -1e9)
    lg[0, 0, 0, 0, 0] = 0.0
    lg[0, 0, 1, 0, 1] = 0.0
    return lg


GRID = BEVGrid((-12.8, 12.8, 0.8), (-12.8, 12.8, 0.8), (-5.0, 3.0, 8.0))
R = 3  # min_radius; the boxes below are small enough that CornerNet's radius is below it


def _gaussian_at(shape, cx, cy, r=R):
    Y, X = shape
    sigma = (2 * r + 1) / 6.0
    out = np.zeros(shape)
    for y in range(max(0, cy - r), min(Y, cy + r + 1)):
        for x in range(max(0, cx - r), min(X, cx + r + 1)):
            out[y, x] = math.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma * sigma))
    return out


def _cell(x, y):
    return int(math.floor((x - GRID.xbound[0]) / GRID.xbound[2])), int(math.floor((y - GRID.ybound[0]) /
                                                                                    GRID.ybound[2]))


@pytest.mark.parametrize("gap_cells", [1, 2, 3, 5])
def test_overlapping_gaussians_keep_each_peak_and_take_the_maximum(gap_cells):
    # class 0: three objects in a row gap_cells apart (their Gaussians overlap); class 1: one object on top of them
    xs = [0.4 + 0.8 * gap_cells * k for k in range(3)]
    centers = [[x, 0.4, 0.5] for x in xs] + [[xs[1], 0.4 + 0.8, 0.5]]
    labels = [0, 0, 0, 1]
    n = len(centers)
    gt = [{"centers": torch.tensor(centers, dtype=torch.float64), "sizes": torch.full((n, 3), 0.5, dtype=torch.float64),
           "yaws": torch.zeros(n, dtype=torch.float64), "velocities": torch.zeros((n, 2), dtype=torch.float64),
           "labels": torch.tensor(labels)}]
    out = assign_targets(gt, GRID, num_classes=2, device=torch.device("cpu"), min_radius=R)
    heat = out["heatmap"][0].double().numpy()  # [K, Y, X]
    shape = heat.shape[1:]
    want = np.zeros((2,) + shape)
    for c, lab in zip(centers, labels):
        cx, cy = _cell(c[0], c[1])
        want[lab] = np.maximum(want[lab], _gaussian_at(shape, cx, cy))
    np.testing.assert_allclose(heat, want, atol=1e-6)
    for c, lab in zip(centers, labels):
        cx, cy = _cell(c[0], c[1])
        assert heat[lab, cy, cx] == 1.0  # each object keeps its peak of exactly 1
    assert heat.max() == 1.0
    # every object keeps its own regression target at its own cell
    cells = sorted(out["index"].tolist())
    assert len(set(cells)) == n and out["labels"].tolist() == labels
