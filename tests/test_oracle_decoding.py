"""CenterPoint decoding against a hand-written decoder of ``center_decode``'s docstring, on a grid whose x and y
differ (origin, step, cell count), with peaks of two classes, per-class NMS radii and both heading frames.

By hand (plain Python over the heatmap cells): score = sigmoid(logit); the ``pre_max`` best cells; score >
threshold; ``x = (ix + reg_x)·dx + xmin``, ``y = (iy + reg_y)·dy + ymin``, ``z = height``, ``(l, w, h) = exp(dim)``,
``yaw = atan2(sin, cos)`` (+ ``atan2(y, x)`` in the ray frame, wrapped to [-π, π)); per class in descending score, a
box closer than that class's radius (BEV distance) to a kept box of its class is dropped; all classes by descending
score, at most ``max_per_sample``.
"""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.center_decode import decode_heads

GRID = BEVGrid(xbound=(-12.0, 20.0, 2.0), ybound=(-6.0, 9.0, 1.5), zbound=(-5.0, 3.0, 8.0))  # 16 x 10 cells


def _heads(rng, B, K, with_vel=True, peaks=12):
    Y, X = GRID.ny, GRID.nx
    heat = torch.full((B, K, Y, X), -8.0, dtype=torch.float64)
    for b in range(B):
        for _ in range(peaks):
            heat[b, rng.integers(K), rng.integers(Y), rng.integers(X)] = float(rng.uniform(-3, 4))
    h = {"heatmap": heat, "reg": torch.from_numpy(rng.uniform(0, 1, (B, 2, Y, X))),
         "height": torch.from_numpy(rng.uniform(-1, 2, (B, 1, Y, X))),
         "dim": torch.from_numpy(rng.uniform(-0.5, 1.5, (B, 3, Y, X))),
         "rot": torch.from_numpy(rng.uniform(-1, 1, (B, 2, Y, X)))}
    if with_vel:
        h["vel"] = torch.from_numpy(rng.uniform(-5, 5, (B, 2, Y, X)))
    return {k: v.float() for k, v in h.items()}


def _by_hand(h, b, thr, max_per, pre_max, radii, frame):
    K, Y, X = h["heatmap"].shape[1:]
    (xmin, _, dx), (ymin, _, dy) = GRID.xbound, GRID.ybound
    f = lambda name, c, iy, ix: float(h[name][b, c, iy, ix])  # noqa: E731
    cells = []
    for k in range(K):
        for iy in range(Y):
            for ix in range(X):
                s = 1.0 / (1.0 + math.exp(-f("heatmap", k, iy, ix)))
                cells.append((s, k, iy, ix))
    cells.sort(key=lambda c: -c[0])
    cells = [c for c in cells[:pre_max] if c[0] > thr]
    boxes = []
    for s, k, iy, ix in cells:
        x = (ix + f("reg", 0, iy, ix)) * dx + xmin
        y = (iy + f("reg", 1, iy, ix)) * dy + ymin
        yaw = math.atan2(f("rot", 0, iy, ix), f("rot", 1, iy, ix))
        if frame == "ray":
            yaw = (yaw + math.atan2(y, x) + math.pi) % (2 * math.pi) - math.pi
        vel = [f("vel", 0, iy, ix), f("vel", 1, iy, ix)] if "vel" in h else [math.nan, math.nan]
        boxes.append({"c": [x, y, f("height", 0, iy, ix)], "s": [math.exp(f("dim", j, iy, ix)) for j in range(3)],
                      "yaw": yaw, "v": vel, "score": s, "k": k})
    kept = []
    for k in range(K):
        mine = []
        for bx in (bb for bb in boxes if bb["k"] == k):  # already in descending score
            if all(math.hypot(bx["c"][0] - m["c"][0], bx["c"][1] - m["c"][1]) >= radii[k] for m in mine):
                mine.append(bx)
        kept += mine
    kept.sort(key=lambda bb: -bb["score"])
    return kept[:max_per]


def _compare(got, want):
    assert len(got["scores"]) == len(want)
    np.testing.assert_allclose(got["scores"].numpy(), [w["score"] for w in want], rtol=1e-5)
    np.testing.assert_array_equal(got["labels"].numpy(), [w["k"] for w in want])
    np.testing.assert_allclose(got["centers"].numpy(), np.array([w["c"] for w in want]).reshape(-1, 3), atol=1e-4)
    np.testing.assert_allclose(got["sizes"].numpy(), np.array([w["s"] for w in want]).reshape(-1, 3), rtol=1e-5)
    d = (got["yaws"].numpy() - np.array([w["yaw"] for w in want]) + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(d, 0.0, atol=1e-4)
    np.testing.assert_allclose(got["velocities"].numpy(), np.array([w["v"] for w in want]).reshape(-1, 2), atol=1e-5)


@pytest.mark.parametrize("frame", ["ray", "ego"])
def test_decoding_a_batch_of_two_by_hand(frame):
    rng = np.random.default_rng(11)
    h = _heads(rng, 2, 2, peaks=25)
    h["heatmap"][1] = -8.0
    h["heatmap"][1, 1, 3, 4] = 2.0  # sample 1: one box of class 1 at cell (iy 3, ix 4)
    h["heatmap"][1, 0, 8, 15] = 1.0  # and one of class 0 in the last column
    radii = [3.0, 5.5]
    out = decode_heads(h, GRID, score_threshold=0.2, max_per_sample=100, nms_radius=radii, heading_frame=frame)
    assert len(out) == 2
    for b in range(2):
        _compare(out[b], _by_hand(h, b, 0.2, 100, 500, radii, frame))
    # sample 1 by hand: x = (4 + reg_x)·2 - 12, y = (3 + reg_y)·1.5 - 6 (class 1 first: the higher score)
    r = h["reg"][1, :, 3, 4]
    assert out[1]["labels"].tolist() == [1, 0]
    np.testing.assert_allclose(out[1]["centers"][0, :2].numpy(), [(4 + r[0]) * 2 - 12, (3 + r[1]) * 1.5 - 6],
                               atol=1e-5)
    r = h["reg"][1, :, 8, 15]
    np.testing.assert_allclose(out[1]["centers"][1, :2].numpy(), [(15 + r[0]) * 2 - 12, (8 + r[1]) * 1.5 - 6],
                               atol=1e-5)


def test_threshold_max_boxes_pre_max_and_no_velocity_head():
    rng = np.random.default_rng(2)
    h = _heads(rng, 1, 3, with_vel=False, peaks=40)
    for thr, max_per, pre_max, radius in ((0.5, 4, 500, 0.5), (0.05, 100, 7, 2.5), (0.3, 100, 500, 0.0)):
        out = decode_heads(h, GRID, score_threshold=thr, max_per_sample=max_per, pre_max=pre_max, nms_radius=radius,
                           heading_frame="ego")[0]
        want = _by_hand(h, 0, thr, max_per, pre_max, [radius] * 3, "ego")
        assert len(want) > 2
        _compare(out, want)
        assert torch.isnan(out["velocities"]).all()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 0.9), st.floats(0.0, 8.0), st.sampled_from(["ray", "ego"]))
def test_any_heads_decode_as_by_hand(seed, thr, radius, frame):
    rng = np.random.default_rng(seed)
    h = _heads(rng, 1, 2, peaks=20)
    out = decode_heads(h, GRID, score_threshold=thr, nms_radius=[radius, radius * 0.5], heading_frame=frame)[0]
    _compare(out, _by_hand(h, 0, thr, 100, 500, [radius, radius * 0.5], frame))


def test_nothing_above_the_threshold_decodes_to_no_box_and_nms_keeps_boxes_a_radius_apart():
    from dgbev_warp.model.center_decode import circle_nms

    h = _heads(np.random.default_rng(0), 2, 2)
    h["heatmap"][:] = -9.0
    out = decode_heads(h, GRID, score_threshold=0.5)
    assert [len(o["scores"]) for o in out] == [0, 0] and out[0]["centers"].shape == (0, 3)
    # exactly 2 m apart with radius 2: both kept (a box is dropped only when closer than the radius)
    xy = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 1.5]], dtype=torch.float64)
    assert circle_nms(xy, torch.tensor([0.9, 0.8, 0.7]), 2.0).tolist() == [0, 1]
    for bad in ((torch.zeros(3, 3), torch.zeros(3)), (torch.zeros(3, 2), torch.zeros(2)), (torch.zeros(2), torch.zeros(2))):
        with pytest.raises(ValueError, match=r"^circle_nms wants centers_xy \[K, 2\] and scores \[K\], got \[\d+(, \d+)?\] "
                                             r"and \[\d+\]$"):
            circle_nms(*bad, 1.0)
