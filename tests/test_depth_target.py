"""LiDAR depth targets: the exact inverse of the frustum lift (metric depth → bin → lifted depth within half a bin),
min-pooling, visibility, bin-range and tie rules, bad input."""
import math

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from dgbev_warp.dg.homography import R_CAM2BODY, rotation_from_euler
from dgbev_warp.dg.idd import DepthBins, depth_scale_from_intrinsics
from dgbev_warp.model.depth_target import lidar_depth_targets, nearest_bin
from dgbev_warp.ops.validate import raise_first
from dgbev_warp.reference.frustum import cell_centres, frustum_points_reference

STRIDE = 16
IN_HW = (256, 704)
FEAT = (IN_HW[0] // STRIDE, IN_HW[1] // STRIDE)


def _rig_cameras():
    """Six cameras (intrinsics [N,3,3], sensor2ego [N,4,4], (H, W)) of the synthetic rigs when they exist, else
    nuScenes-like hand-built ones (1600×900, fx 1266 / back 809, yaws 0, ±55, ±110, 180°, 1.5-1.6 m high)."""
    try:
        from dgbev_warp.data.synth.rigs import RIGS, get_rig
    except ImportError:
        RIGS = None
    if RIGS:
        out = []
        for name in RIGS:
            rig = get_rig(name)
            out.append([(np.asarray(c.intrinsics, float), np.asarray(c.sensor2ego, float), (c.height, c.width))
                        for c in rig.cameras])
        return out
    cams = []
    for yaw_deg, f, pitch, h in ((0, 1266, 0.01, 1.51), (-55, 1260, 0.0, 1.52), (55, 1257, -0.01, 1.53),
                                 (180, 809, 0.02, 1.56), (110, 1256, 0.0, 1.50), (-110, 1273, 0.01, 1.55)):
        k = np.array([[f, 0, 800.0 + 10 * pitch], [0, f, 450.0 + 20], [0, 0, 1.0]])
        e = np.eye(4)
        e[:3, :3] = rotation_from_euler(math.radians(yaw_deg), pitch, 0.003)
        e[:3, 3] = [1.0 * math.cos(math.radians(yaw_deg)), 0.5 * math.sin(math.radians(yaw_deg)), h]
        cams.append((k, e, (900, 1600)))
    return [cams]


def _img_aug(hw, rng):
    """Random resize (BEVDet-like around W_in/W) + crop keeping the bottom; pixel-centre correct."""
    h, w = hw
    r = IN_HW[1] / w + rng.uniform(-0.06, 0.2)
    x0 = rng.uniform(0, max(0.0, w * r - IN_HW[1]))
    y0 = max(0.0, h * r - IN_HW[0])
    return np.array([[r, 0, 0.5 * r - 0.5 - x0], [0, r, 0.5 * r - 0.5 - y0], [0, 0, 1.0]])


def _batch(cams, rng, device, dtype=torch.float64):
    k = torch.tensor(np.stack([c[0] for c in cams]), dtype=dtype, device=device)[None]  # [1, N, 3, 3]
    e = torch.tensor(np.stack([c[1] for c in cams]), dtype=dtype, device=device)[None]
    a = torch.tensor(np.stack([_img_aug(c[2], rng) for c in cams]), dtype=dtype, device=device)[None]
    return k, e, a


def _points_on_cells(k, e, a, depths, cells, offsets):
    """Ego points seen by camera n in cell (i, j) at input pixel centre + offset and camera depth z. [P, 3]."""
    pts = []
    for (n, i, j), z, (du, dv) in zip(cells, depths, offsets):
        u = (j + 0.5) * STRIDE - 0.5 + du
        v = (i + 0.5) * STRIDE - 0.5 + dv
        p = torch.linalg.inv(a[0, n]) @ torch.tensor([u, v, 1.0], dtype=a.dtype, device=a.device)
        ray = torch.linalg.inv(k[0, n]) @ (p / p[2])
        cam = z * ray / ray[2]
        pts.append(e[0, n, :3, :3] @ cam + e[0, n, :3, 3])
    return torch.stack(pts)


@pytest.mark.parametrize("use_scale", [True, False])
def test_target_then_lift_is_within_half_a_bin(device, use_scale):
    rng = np.random.default_rng(0)
    bins = DepthBins(2.0, 90.0, 0.5) if use_scale else DepthBins(2.0, 58.0, 0.5)
    values = bins.values(torch.float64, device)
    for cams in _rig_cameras():
        for _ in range(3):  # random resize factors
            k, e, a = _batch(cams, rng, device)
            n = k.shape[1]
            scale = depth_scale_from_intrinsics(k, a) if use_scale else None
            sc = scale if scale is not None else torch.ones(1, n, dtype=torch.float64, device=device)
            # one point per cell in 40 distinct random cells per camera, on the cell's centre ray or off it
            cells, depths, offsets = [], [], []
            for cam in range(n):
                flat = rng.choice(FEAT[0] * FEAT[1], size=40, replace=False)
                lo_m = float(values[0] * sc[0, cam]) * 0.98
                hi_m = float(values[-1] * sc[0, cam]) * 1.005
                for q, f in enumerate(flat):
                    cells.append((cam, int(f // FEAT[1]), int(f % FEAT[1])))
                    depths.append(rng.uniform(lo_m, hi_m))
                    offsets.append((0.0, 0.0) if q % 2 == 0 else tuple(rng.uniform(-7.9, 7.9, 2)))
            pts = _points_on_cells(k, e, a, depths, cells, offsets)[None]  # [1, P, 3]
            owner = torch.tensor([c[0] for c in cells], device=device)
            # neighbouring cameras overlap, so score each camera with its own points only (valid mask)
            tgt = torch.stack([lidar_depth_targets(pts, (owner == cam)[None], k, e, a, FEAT, STRIDE, values, scale)[:, cam]
                               for cam in range(n)], dim=1)
            assert tgt.shape == (1, n) + FEAT and tgt.dtype == torch.int64
            geom = frustum_points_reference(k, e, a, torch.eye(4, dtype=k.dtype, device=device)[None], FEAT, STRIDE,
                                            values, scale)  # [1, N, D, fH, fW, 3]
            n_checked = 0
            for p, (cam, i, j), z, off in zip(pts[0], cells, depths, offsets):
                half = 0.5 * bins.step * float(sc[0, cam])  # half a bin, metres
                lo = float(values[0] * sc[0, cam]) - half
                hi = float(values[-1] * sc[0, cam]) + half
                kbin = int(tgt[0, cam, i, j])
                if not (lo + 1e-9 < z < hi - 1e-9):
                    assert kbin == -1, (z, lo, hi)
                    continue
                assert kbin >= 0
                lifted_z = float(values[kbin] * sc[0, cam])  # what the lift puts at bin k
                assert abs(lifted_z - z) <= half + 1e-9
                if off == (0.0, 0.0):
                    # the lifted 3D point lies on the same ray, within half a bin (in camera z) of the LiDAR point
                    cam_pt = e[0, cam, :3, :3].T @ (geom[0, cam, kbin, i, j] - e[0, cam, :3, 3])
                    ray = cam_pt / cam_pt[2]
                    dist = float(torch.linalg.norm(geom[0, cam, kbin, i, j] - p))
                    assert dist <= half * float(torch.linalg.norm(ray)) + 1e-6
                    assert abs(float(cam_pt[2]) - z) <= half + 1e-6
                n_checked += 1
            assert n_checked > 0.8 * len(cells)


def test_min_pool_visibility_mask_and_range(device):
    cams = _rig_cameras()[0][:2]
    rng = np.random.default_rng(1)
    k, e, a = _batch(cams, rng, device)
    vals = DepthBins(2.0, 58.0, 0.5).values(torch.float64, device)
    cells = [(0, 5, 7), (0, 5, 7), (0, 6, 8), (0, 7, 9), (1, 3, 3), (1, 4, 4)]
    depths = [30.0, 10.2, 20.0, 70.0, 1.0, 12.0]
    pts = _points_on_cells(k, e, a, depths, cells, [(0, 0), (3, -2), (0, 0), (0, 0), (0, 0), (0, 0)])
    behind = (e[0, 0, :3, :3] @ torch.tensor([0.0, 0.0, -10.0], dtype=k.dtype, device=device) + e[0, 0, :3, 3])
    pts = torch.cat([pts, behind[None]])[None]  # [1, 7, 3]
    valid = torch.ones(1, 7, dtype=torch.bool, device=device)
    valid[0, 5] = False
    tgt = lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals)
    assert int(tgt[0, 0, 5, 7]) == 16  # min of 30.0 and 10.2 -> 10.2 -> nearest bin 10.0 (index 16)
    assert int(tgt[0, 0, 6, 8]) == 36  # 20.0 exactly
    assert int(tgt[0, 0, 7, 9]) == -1  # beyond the last bin
    assert int(tgt[0, 1, 3, 3]) == -1  # nearer than the first bin
    assert int(tgt[0, 1, 4, 4]) == -1  # masked out
    assert int((tgt >= 0).sum()) == 2  # nothing else, the point behind the camera included
    # a point seen by no camera: all -1
    far = torch.tensor([[[0.0, 0.0, 500.0]]], dtype=k.dtype, device=device)
    assert bool((lidar_depth_targets(far, None, k, e, a, FEAT, STRIDE, vals) == -1).all())


def test_nearest_bin_tie_and_edges(device):
    v = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, device=device)
    d = torch.tensor([0.49, 0.5, 1.49, 1.5, 2.5, 3.49, 3.5, float("nan")], dtype=torch.float64, device=device)
    assert nearest_bin(d, v).tolist() == [-1, 0, 0, 1, 2, 2, -1, -1]


def test_projective_img_aug_matches_lift(device):
    """A projective img_aug (DPA's 'original camera' description) also inverts the reference lift exactly."""
    cams = _rig_cameras()[0][:1]
    k, e, a = _batch(cams, np.random.default_rng(2), device)
    r_rel = R_CAM2BODY.T @ rotation_from_euler(0.03, -0.02, 0.04)  # small rotation, camera frame
    h = k[0, 0] @ torch.tensor(r_rel, dtype=k.dtype, device=device) @ torch.linalg.inv(k[0, 0])
    a = (a[0, 0] @ h)[None, None]
    vals = DepthBins(2.0, 58.0, 0.5).values(torch.float64, device)
    geom = frustum_points_reference(k, e, a, torch.eye(4, dtype=k.dtype, device=device)[None], FEAT, STRIDE, vals)
    # LiDAR points *at* lifted bin positions come back as exactly that bin
    pick = [(3, 10, 20), (50, 8, 2), (100, 15, 43)]
    pts = torch.stack([geom[0, 0, kk, i, j] for kk, i, j in pick])[None]
    tgt = lidar_depth_targets(pts, None, k, e, a, FEAT, STRIDE, vals)
    for kk, i, j in pick:
        assert int(tgt[0, 0, i, j]) == kk
    assert cell_centres(FEAT, STRIDE, k.dtype, device).shape == FEAT + (3,)


def test_bad_input(device):
    k, e, a = _batch(_rig_cameras()[0][:1], np.random.default_rng(0), device)
    vals = DepthBins(2.0, 58.0, 0.5).values(torch.float64, device)
    pts = torch.zeros(1, 4, 3, dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match="points"):
        lidar_depth_targets(pts[0], None, k, e, a, FEAT, STRIDE, vals)
    with pytest.raises(TypeError, match="valid"):
        lidar_depth_targets(pts, torch.ones(1, 4, device=device), k, e, a, FEAT, STRIDE, vals)
    with pytest.raises(ValueError, match="sensor2ego"):
        lidar_depth_targets(pts, None, k, e[:, :, :3], a, FEAT, STRIDE, vals)
    with pytest.raises(ValueError, match="depth_bins"):
        lidar_depth_targets(pts, None, k, e, a, FEAT, STRIDE, vals.flip(0))
    with pytest.raises(ValueError, match="depth_scale"):
        lidar_depth_targets(pts, None, k, e, a, FEAT, STRIDE, vals, -torch.ones(1, 1, dtype=k.dtype, device=device))
    with pytest.raises(TypeError, match="stride"):
        lidar_depth_targets(pts, None, k, e, a, FEAT, 16.0, vals)
    with pytest.raises(ValueError, match="img_aug"):
        lidar_depth_targets(pts, None, k, e, a * float("inf"), FEAT, STRIDE, vals)


def _targets_loop(points, valid, k, e, a, feat, stride, bins, scale=None):
    """The module docstring one point at a time (float64 numpy): kept iff finite, valid, ``x_z > 0``, ``w > 0`` and
    inside the input image; per cell the nearest ``x_z`` (over ``depth_scale``); the nearest bin, ties to the farther
    one, ``−1`` beyond half a bin past either end or for an empty cell."""
    B, N = k.shape[:2]
    fh, fw = feat
    zmin = np.full((B, N, fh, fw), np.inf)
    for b, n in np.ndindex(B, N):
        r, t, m = e[b, n, :3, :3], e[b, n, :3, 3], a[b, n] @ k[b, n]
        for p, ok in zip(points[b], valid[b]):
            if not ok or not np.isfinite(p).all():
                continue
            x = r.T @ (p - t)
            q = m @ x
            if not (x[2] > 0 and q[2] > 0):
                continue
            u, v = q[0] / q[2], q[1] / q[2]
            if -0.5 <= u < fw * stride - 0.5 and -0.5 <= v < fh * stride - 0.5:
                i, j = math.floor((v + 0.5) / stride), math.floor((u + 0.5) / stride)
                zmin[b, n, i, j] = min(zmin[b, n, i, j], x[2])
    lo, hi = bins[0] - (bins[1] - bins[0]) / 2, bins[-1] + (bins[-1] - bins[-2]) / 2
    out = np.full(zmin.shape, -1, np.int64)
    for idx in np.ndindex(*zmin.shape):
        d = zmin[idx] / (1.0 if scale is None else scale[idx[:2]])
        if lo <= d < hi:
            out[idx] = max(kk for kk in range(len(bins)) if abs(d - bins[kk]) == np.abs(d - bins).min())
    return out


def _random_scene(device, seed, use_scale, P=500):
    """Two samples of the rig's cameras (own img_aug each) and a LiDAR cloud around the ego per sample, with points
    behind every camera, outside every image, further points on the rays of others (several per cell), invalid
    ones and NaN / inf ones."""
    rng = np.random.default_rng(seed)
    cams = _rig_cameras()[0]
    k, e, a = (torch.cat(x) for x in zip(*(_batch(cams, rng, device) for _ in range(2))))  # [2, N, ...]
    bins = DepthBins(2.0, 90.0, 0.5) if use_scale else DepthBins(2.0, 58.0, 0.5)
    scale = depth_scale_from_intrinsics(k, a) if use_scale else None
    pts = np.zeros((2, P, 3))
    for b in range(2):
        m = P // 2
        rad, ang = rng.uniform(0.3, 70.0, m), rng.uniform(-math.pi, math.pi, m)
        base = np.c_[rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.0, 4.0, m)]
        origin = e[b, rng.integers(len(cams)), :3, 3].cpu().numpy()
        pts[b] = np.r_[base, origin + (base - origin) * rng.uniform(1.01, 1.6, (m, 1))]  # same ray, farther
    pts[rng.random(pts.shape[:2]) < 0.03] = np.nan
    pts[rng.random(pts.shape[:2]) < 0.01, 1] = np.inf
    valid = rng.random(pts.shape[:2]) > 0.1
    return (torch.tensor(pts, device=device), torch.tensor(valid, device=device), k, e, a,
            bins.values(torch.float64, device), scale)


def _front_scene(device, seed, use_scale, P=800):
    """One camera and points all in front of it (depth 5-100 m), most of them outside the image: every dropped point
    (outside, invalid) has a positive depth, so one landing in any cell would change that cell's target."""
    rng = np.random.default_rng(seed)
    cam = _rig_cameras()[0][0]
    k, e, a = (torch.cat(x) for x in zip(*(_batch([cam], rng, device) for _ in range(2))))  # [2, 1, ...]
    bins = DepthBins(2.0, 90.0, 0.5) if use_scale else DepthBins(2.0, 58.0, 0.5)
    scale = depth_scale_from_intrinsics(k, a) if use_scale else None
    h, w = IN_HW
    pix = np.stack([rng.uniform(-0.6 * w, 1.6 * w, (2, P)), rng.uniform(-0.6 * h, 1.6 * h, (2, P)), np.ones((2, P))], -1)
    pix = torch.tensor(pix, device=device)
    ray = torch.einsum("bij,bpj->bpi", torch.linalg.inv(a[:, 0] @ k[:, 0]), pix)  # camera frame, z = 1
    x = ray * torch.tensor(rng.uniform(5.0, 100.0, (2, P, 1)), device=device)
    pts = torch.einsum("bij,bpj->bpi", e[:, 0, :3, :3], x) + e[:, 0, None, :3, 3]
    valid = torch.tensor(rng.random((2, P)) > 0.2, device=device)
    return pts, valid, k, e, a, bins.values(torch.float64, device), scale


@pytest.mark.parametrize("check", [True, False])
@pytest.mark.parametrize("use_scale", [True, False])
@pytest.mark.parametrize("scene", [_random_scene, _front_scene])
def test_random_scene_matches_the_per_point_loop(device, scene, use_scale, check):
    pts, valid, k, e, a, vals, scale = scene(device, 3 + use_scale, use_scale)
    got = lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals, scale, check=check)
    np_ = lambda x: None if x is None else x.cpu().numpy()  # noqa: E731
    want = _targets_loop(*map(np_, (pts, valid, k, e, a)), FEAT, STRIDE, np_(vals), np_(scale))
    assert got.dtype == torch.int64 and got.device.type == device.type
    assert (want >= 0).sum() > 100 and (want == -1).sum() > 100
    np.testing.assert_array_equal(got.cpu().numpy(), want)


HOST_READS = {"nonzero", "_local_scalar_dense", "masked_select", "unique_consecutive", "_unique2", "is_nonzero",
              "equal", "item"}


class _OpNames(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.append(func.overloadpacket.__name__)
        return func(*args, **(kwargs or {}))


def test_unchecked_call_reads_nothing_back(device, monkeypatch):
    """``check=False``: no torch op that reads device data back (on CUDA: no synchronisation at all). ``check=True``:
    the one read is ``raise_first``'s ``tolist`` of the stacked value flags (it dispatches no host-read op: on CPU it
    reads memory, on CUDA it dispatches a copy), and no ``nonzero`` / ``masked_select`` / per-check ``item``."""
    import dgbev_warp.model.depth_target as depth_target

    pts, valid, k, e, a, vals, scale = _random_scene(device, 7, True, P=40)
    reads = []
    monkeypatch.setattr(depth_target, "raise_first", lambda bad: reads.append(len(bad)) or raise_first(bad))
    for check in (False, True):
        if device.type == "cuda" and not check:
            torch.cuda.synchronize()
            torch.cuda.set_sync_debug_mode("error")
        try:
            with _OpNames() as ops:
                lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals, scale, check=check)
        finally:
            if device.type == "cuda":
                torch.cuda.set_sync_debug_mode("default")
        assert "scatter_reduce" in ops.names and not set(ops.names) & HOST_READS, sorted(set(ops.names) & HOST_READS)
        assert reads == ([] if not check else [5])  # bins, depth_scale, intrinsics, sensor2ego, img_aug: one read
    d = torch.tensor([0.5, 1.5, float("nan")], dtype=torch.float64, device=device)
    for check, n_reads in ((False, 0), (True, 1)):
        with _OpNames() as ops:
            out = nearest_bin(d, vals, check=check)
        assert out.tolist() == [-1, -1, -1]
        assert sum(name in HOST_READS for name in ops.names) == n_reads
        assert n_reads == 0 or ops.names.count("_local_scalar_dense") == 1  # the strictly-increasing check


def test_unchecked_call_does_not_raise_on_bad_values(device):
    pts, valid, k, e, a, vals, scale = _random_scene(device, 11, True, P=40)
    k_nan = k.clone()
    k_nan[0, 1, 0, 0] = float("nan")
    cases = [("intrinsics must be finite", dict(intrinsics=k_nan)),
             ("sensor2ego must be finite", dict(sensor2ego=e * float("inf"))),
             ("depth_scale must be positive and finite", dict(depth_scale=-scale)),
             ("depth_scale must be positive and finite", dict(depth_scale=scale * float("nan"))),
             ("depth_bins must be strictly increasing", dict(depth_bins=vals.flip(0)))]
    for message, bad in cases:
        args = dict(points=pts, valid=valid, intrinsics=k, sensor2ego=e, img_aug=a, feat_size=FEAT, stride=STRIDE,
                    depth_bins=vals, depth_scale=scale) | bad
        with pytest.raises(ValueError, match=f"^{message}"):
            lidar_depth_targets(**args)
        out = lidar_depth_targets(**args, check=False)
        assert out.shape == (2, k.shape[1]) + FEAT and out.dtype == torch.int64 and out.device.type == device.type
    d = torch.tensor([1.0, 2.5], dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match="^depth_bins must be 1-D, strictly increasing"):
        nearest_bin(d, vals.flip(0))
    out = nearest_bin(d, vals.flip(0), check=False)
    assert out.shape == d.shape and out.dtype == torch.int64
    # the shape checks stay
    with pytest.raises(ValueError, match="^depth_bins must be 1-D"):
        nearest_bin(d, vals[:1], check=False)
    with pytest.raises(ValueError, match="sensor2ego"):
        lidar_depth_targets(pts, valid, k, e[:, :, :3], a, FEAT, STRIDE, vals, scale, check=False)
    with pytest.raises(ValueError, match="depth_scale"):
        lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals, scale[:, :1], check=False)


def test_two_bins_are_enough(device):
    """The least the bins may be: two (a 2-bin set is accepted and every target is -1, 0 or 1, as the loop says)."""
    pts, valid, k, e, a, _, scale = _front_scene(device, 5, False)
    vals = torch.tensor([10.0, 40.0], dtype=torch.float64, device=device)
    got = lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals, scale)
    np_ = lambda x: None if x is None else x.cpu().numpy()  # noqa: E731
    want = _targets_loop(*map(np_, (pts, valid, k, e, a)), FEAT, STRIDE, np_(vals), None)
    np.testing.assert_array_equal(got.cpu().numpy(), want)
    assert set(np.unique(want).tolist()) == {-1, 0, 1}
    with pytest.raises(ValueError, match="depth_bins must be strictly increasing with at least 2 bins"):
        lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals[:1], scale)


def test_check_takes_only_a_bool(device):
    pts, valid, k, e, a, vals, scale = _front_scene(device, 6, True)
    for bad in (torch.tensor(False, device=device), "False", 1):
        with pytest.raises(TypeError, match=r"^check must be True or False"):
            lidar_depth_targets(pts, valid, k, e, a, FEAT, STRIDE, vals, scale, check=bad)
