"""LiDAR depth targets of a batch of samples with different LiDAR, against a per-point loop written from the module's
docstring (numpy, one point at a time): each sample's targets come from its own points only.

Per sample ``b``, camera ``n`` and valid point ``p``: ``x = Rᵀ (p − t)``; ``q = img_aug · K · x``; kept iff
``x_z > 0``, ``q_z > 0`` and ``(u, v) = q_xy / q_z`` in ``[−0.5, W_in − 0.5) × [−0.5, H_in − 0.5)``; cell
``(floor((v + 0.5)/s), floor((u + 0.5)/s))``; per cell the nearest depth ``x_z`` (divided by ``depth_scale``); the
bin = the nearest bin value, ties to the farther one, ``−1`` outside half a bin beyond either end.
"""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dgbev_warp.model.depth_target import lidar_depth_targets, nearest_bin

CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera axes looking along ego +x


def _pose(yaw, t):
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ CV
    T[:3, 3] = t
    return T


def _bin_by_hand(d, bins):
    if not math.isfinite(d):
        return -1
    v = list(bins)
    lo, hi = v[0] - (v[1] - v[0]) / 2, v[-1] + (v[-1] - v[-2]) / 2
    if not lo <= d < hi:
        return -1
    best = 0
    for k in range(len(v)):  # nearest; a tie goes to the farther bin
        if abs(d - v[k]) <= abs(d - v[best]):
            best = k
    return best


def _targets_by_hand(points, valid, K, T, A, feat, stride, bins, scale=None, input_size=None):
    B, N = K.shape[:2]
    fh, fw = feat
    h_in, w_in = input_size or (fh * stride, fw * stride)
    zmin = np.full((B, N, fh, fw), np.inf)
    for b in range(B):
        for n in range(N):
            R, t = T[b, n, :3, :3], T[b, n, :3, 3]
            for p, ok in zip(points[b], valid[b]):
                if not ok:
                    continue
                x = R.T @ (p - t)
                q = A[b, n] @ K[b, n] @ x
                if not (x[2] > 0 and q[2] > 0):
                    continue
                u, v = q[0] / q[2], q[1] / q[2]
                if not (-0.5 <= u < w_in - 0.5 and -0.5 <= v < h_in - 0.5):
                    continue
                i, j = int(math.floor((v + 0.5) / stride)), int(math.floor((u + 0.5) / stride))
                zmin[b, n, i, j] = min(zmin[b, n, i, j], x[2])
    out = np.full((B, N, fh, fw), -1, np.int64)
    for idx in np.ndindex(*out.shape):
        d = zmin[idx] / (scale[idx[:2]] if scale is not None else 1.0)
        out[idx] = _bin_by_hand(d, bins)
    return out


def _batch(seed, B=2, N=2, P=300):
    rng = np.random.default_rng(seed)
    K = np.zeros((B, N, 3, 3))
    T = np.zeros((B, N, 4, 4))
    A = np.zeros((B, N, 3, 3))
    for b in range(B):
        for n in range(N):
            K[b, n] = [[rng.uniform(40, 70), 0, rng.uniform(28, 36)], [0, rng.uniform(40, 70), rng.uniform(12, 20)],
                       [0, 0, 1]]
            T[b, n] = _pose(rng.uniform(-0.3, 0.3) + math.pi * n, [rng.uniform(-1, 1), rng.uniform(-1, 1), 1.5])
            s = rng.uniform(0.8, 1.2)
            A[b, n] = [[s, rng.uniform(-0.02, 0.02), rng.uniform(-3, 3)], [0, s, rng.uniform(-3, 3)], [0, 0, 1]]
    # sample b's LiDAR: its own cloud (different count of valid points, different distances)
    points = np.zeros((B, P, 3))
    valid = np.zeros((B, P), bool)
    for b in range(B):
        m = P - (P // 4) * b
        r = rng.uniform(2.0 + 10 * b, 25.0 + 10 * b, m)
        a = rng.uniform(-math.pi, math.pi, m)
        points[b, :m] = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-0.5, 3.0, m)]
        valid[b, :m] = True
        points[b, m:] = [[5.0, 0.0, 1.5]]  # padding right in front of camera 0: must be ignored
    return points, valid, K, T, A


def _run(points, valid, K, T, A, feat, stride, bins, scale=None, input_size=None):
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return lidar_depth_targets(f(points), torch.as_tensor(valid), f(K), f(T), f(A), feat, stride,
                               torch.as_tensor(bins, dtype=torch.float32),
                               None if scale is None else f(scale), input_size).numpy()


BINS = np.arange(1.0, 46.0, 1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_each_sample_of_a_batch_of_two_gets_the_targets_of_its_own_points(seed):
    points, valid, K, T, A = _batch(seed)
    # float32 inputs, as the trainer passes them: the hand loop sees the same rounded numbers
    points, K, T, A = (np.asarray(x, np.float32).astype(np.float64) for x in (points, K, T, A))
    want = _targets_by_hand(points, valid, K, T, A, (3, 4), 16, BINS)
    got = _run(points, valid, K, T, A, (3, 4), 16, BINS)
    assert (want >= 0).sum() > 10 and (want[1] >= 0).sum() > 3 and (want[0] != want[1]).any()
    np.testing.assert_array_equal(got, want)
    # swapping the samples swaps the targets; sample 1 alone gives what it got in the batch
    sw = [x[::-1].copy() for x in (points, valid, K, T, A)]
    np.testing.assert_array_equal(_run(*sw, (3, 4), 16, BINS), want[::-1])
    one = [x[1:].copy() for x in (points, valid, K, T, A)]
    np.testing.assert_array_equal(_run(*one, (3, 4), 16, BINS), want[1:])


def test_depth_scale_per_camera_and_a_smaller_input_image():
    points, valid, K, T, A = _batch(5)
    points, K, T, A = (np.asarray(x, np.float32).astype(np.float64) for x in (points, K, T, A))
    scale = np.array([[0.8, 1.3], [2.0, 0.5]], np.float32).astype(np.float64)
    bins = np.arange(0.5, 30.0, 0.75)
    want = _targets_by_hand(points, valid, K, T, A, (3, 4), 16, bins, scale, input_size=(40, 60))
    got = _run(points, valid, K, T, A, (3, 4), 16, bins, scale, input_size=(40, 60))
    assert (want >= 0).sum() > 10
    np.testing.assert_array_equal(got, want)


def test_hand_cases_of_one_point_each():
    # camera 0 of each sample looks along +x, K = [[20, 0, 15.5], [0, 20, 7.5]], input 32 x 16, stride 8
    K = np.tile(np.array([[20.0, 0, 15.5], [0, 20.0, 7.5], [0, 0, 1]]), (2, 1, 1, 1))
    T = np.tile(_pose(0.0, [0.0, 0.0, 1.0]), (2, 1, 1, 1))
    A = np.tile(np.eye(3), (2, 1, 1, 1))
    # sample 0: a point 10 m ahead on the optical axis -> (u, v) = (15.5, 7.5) -> cell (1, 2), depth 10
    # sample 1: two points 4 m and 6 m ahead, 1 m left -> u = 15.5 - 20/4 = 10.5 (cell col 1), and 15.5 - 20/6 =
    #           12.17 (col 1), v = 7.5 (row 1): the nearer (4 m) wins
    points = np.array([[[10.0, 0.0, 1.0], [0.0, 0.0, 0.0]], [[4.0, 1.0, 1.0], [6.0, 1.0, 1.0]]])
    valid = np.array([[True, False], [True, True]])
    bins = np.arange(1.0, 21.0)  # 1 .. 20 m
    got = _run(points, valid, K, T, A, (2, 4), 8, bins)
    want = np.full((2, 1, 2, 4), -1)
    want[0, 0, 1, 2] = 9  # 10 m -> bin value 10 at index 9
    want[1, 0, 1, 1] = 3  # 4 m -> index 3
    np.testing.assert_array_equal(got, want)
    assert nearest_bin(torch.tensor([1.5, 0.49, 0.5, 20.49, 20.5, float("nan")], dtype=torch.float64),
                       torch.tensor(bins)).tolist() == [1, -1, 0, 19, -1, -1]


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3), st.integers(1, 2), st.sampled_from([(2, 3), (3, 4), (1, 5)]),
       st.sampled_from([8, 16]))
def test_any_batch_matches_the_loop(seed, B, N, feat, stride):
    points, valid, K, T, A = _batch(seed, B, N, P=60)
    points, K, T, A = (np.asarray(x, np.float32).astype(np.float64) for x in (points, K, T, A))
    np.testing.assert_array_equal(_run(points, valid, K, T, A, feat, stride, BINS),
                                  _targets_by_hand(points, valid, K, T, A, feat, stride, BINS))


def _inputs():
    points, valid, K, T, A = _batch(3, B=2, N=2, P=40)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return {"points": f(points), "valid": torch.as_tensor(valid), "intrinsics": f(K), "sensor2ego": f(T),
            "img_aug": f(A)}


def _call(x, feat=(3, 4), stride=16, input_size=None):
    return lidar_depth_targets(x["points"], x["valid"], x["intrinsics"], x["sensor2ego"], x["img_aug"], feat, stride,
                               torch.as_tensor(BINS, dtype=torch.float32), None, input_size)


def test_a_point_nearer_than_a_metre_and_a_depth_scale_of_another_shape():
    K = np.tile(np.array([[20.0, 0, 15.5], [0, 20.0, 7.5], [0, 0, 1]]), (1, 1, 1, 1))
    T = np.tile(_pose(0.0, [0.0, 0.0, 1.0]), (1, 1, 1, 1))
    A = np.tile(np.eye(3), (1, 1, 1, 1))
    pts = np.array([[[0.6, 0.0, 1.0]]])  # 0.6 m ahead: depth 0.6, cell (1, 2)
    got = _run(pts, np.ones((1, 1), bool), K, T, A, (2, 4), 8, np.array([0.5, 0.75, 1.0]))
    assert got[0, 0, 1, 2] == 0 and (got >= 0).sum() == 1
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    with pytest.raises(ValueError, match="depth_scale"):
        lidar_depth_targets(f(pts), None, f(K), f(T), f(A), (2, 4), 8, torch.tensor([0.5, 0.75, 1.0]),
                            torch.ones(1, 2), None)


@pytest.mark.parametrize("name,shape", [("valid", (2, 41)), ("valid", (3, 40)), ("intrinsics", (3, 2, 3, 3)),
                                        ("intrinsics", (2, 2, 3, 4)), ("sensor2ego", (1, 2, 4, 4)),
                                        ("sensor2ego", (2, 3, 4, 4)), ("img_aug", (2, 1, 3, 3)),
                                        ("img_aug", (2, 2, 4, 4)), ("img_aug", (3, 2, 3, 3))])
def test_inputs_of_another_batch_camera_or_point_count_are_refused_by_name(name, shape):
    x = _inputs()
    x[name] = torch.zeros(shape, dtype=x[name].dtype)
    with pytest.raises(ValueError, match=name):
        _call(x)


def test_strided_views_and_list_sizes_give_the_same_targets():
    x = _inputs()
    want = _call(x)
    y = {k: (v.transpose(-1, -2).contiguous().transpose(-1, -2) if v.dim() >= 2 else v) for k, v in x.items()}
    assert not y["img_aug"].is_contiguous() and not y["points"].is_contiguous()
    torch.testing.assert_close(_call(y), want)
    torch.testing.assert_close(_call(x, feat=[3, 4], input_size=[48, 64]), want)
    with pytest.raises(ValueError, match=r"^input_size \(64, 64\) is larger than feat_size × stride \(48, 64\)$"):
        _call(x, input_size=(64, 64))
