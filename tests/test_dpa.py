"""DPA: Euler convention, DLT fit = K R' R⁻¹ K⁻¹ for a pure rotation, fallbacks and their counts, camera/warp
consistency, the closed-form mode, and the warped image against a fresh render of the perturbed camera."""
import math

import cv2
import numpy as np
import pytest
import torch

from dgbev_warp.dg.dpa import DPAConfig, DynamicPerspectiveAugmentation, box_bottom_points
from dgbev_warp.dg.homography import (apply_homography, euler_from_rotation, fit_homographies, fit_homography,
                                      rotation_from_euler, rotation_homographies)
from dgbev_warp.reference.frustum import frustum_points_reference

HW = (900, 1600)
K = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
A = np.array([[0.44, 0.0, -0.28 - 20.0], [0.0, 0.44, -0.28 - 140.0], [0.0, 0.0, 1.0]])  # resize 0.44 + crop


def _cams(yaws_deg=(0.0, -55.0, 180.0)):
    e = np.tile(np.eye(4), (len(yaws_deg), 1, 1))
    for n, y in enumerate(yaws_deg):
        e[n, :3, :3] = rotation_from_euler(math.radians(y), 0.02, -0.01)
        e[n, :3, 3] = [1.5 * math.cos(math.radians(y)), 0.4 * math.sin(math.radians(y)), 1.55]
    n = len(yaws_deg)
    return np.tile(K, (n, 1, 1)), e, np.tile(A, (n, 1, 1))


def _boxes_around(yaws_deg, rng, per_cam=6):
    c, s, y = [], [], []
    for yd in yaws_deg:
        a = math.radians(yd)
        for _ in range(per_cam):
            r, off = rng.uniform(8, 35), rng.uniform(-0.3, 0.3)
            c.append([r * math.cos(a + off), r * math.sin(a + off), 0.85])
            s.append([4.5, 1.9, 1.7])
            y.append(rng.uniform(-math.pi, math.pi))
    return np.array(c), np.array(s), np.array(y)


def test_euler_convention():
    rng = np.random.default_rng(0)
    for _ in range(20):
        ang = (rng.uniform(-math.pi, math.pi), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi))
        r = rotation_from_euler(*ang)
        assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
        assert np.allclose(euler_from_rotation(r), ang, atol=1e-9)
    fwd = lambda r: r[:, 2]  # optical axis in ego
    right = lambda r: r[:, 0]
    assert np.allclose(fwd(rotation_from_euler(0, 0, 0)), [1, 0, 0])
    assert fwd(rotation_from_euler(0.1, 0, 0))[1] > 0  # +yaw: looks left
    assert fwd(rotation_from_euler(0, 0.1, 0))[2] < 0  # +pitch: looks down
    assert right(rotation_from_euler(0, 0, 0.1))[2] < 0  # +roll: right side goes down
    assert np.allclose(euler_from_rotation(rotation_from_euler(math.pi, 0.0, 0.0))[0] % (2 * math.pi), math.pi)


def test_pure_rotation_homography_matches_closed_form():
    k, e, a = _cams()
    rng = np.random.default_rng(1)
    boxes = _boxes_around((0.0, -55.0, 180.0), rng)
    dpa = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.08, pitch_range=0.04, roll_range=0.08))
    res = dpa.apply(k, e, a, HW, boxes, np.random.default_rng(2))
    assert res.applied.all() and res.statuses == ["applied"] * 3
    for n in range(3):
        r_e2c, r2_e2c = e[n, :3, :3].T, res.sensor2ego[n, :3, :3].T
        want = K @ r2_e2c @ np.linalg.inv(r_e2c) @ np.linalg.inv(K)
        want = want / np.cbrt(np.linalg.det(want))
        assert np.allclose(res.homography[n], want, rtol=1e-6, atol=1e-9)
        assert np.allclose(res.sensor2ego[n, :3, 3], e[n, :3, 3])  # the camera centre is kept
        yaw, pitch, roll = euler_from_rotation(e[n, :3, :3])
        assert np.allclose(euler_from_rotation(res.sensor2ego[n, :3, :3]), np.add((yaw, pitch, roll), res.deltas[n]))
        assert np.all(np.abs(res.deltas[n]) <= [0.08, 0.04, 0.08]) and np.any(res.deltas[n] != 0)
        assert np.allclose(res.image_aug[n], a[n] @ res.homography[n]) and np.allclose(res.img_aug[n], a[n])
    assert dpa.stats.counts["applied"] == 3


def _assert_camera_matches_warp(res, e, rng, min_points: int = 0) -> None:
    """3D points projected with each DPA camera (perturbed sensor2ego, its img_aug) land where the image warp
    (image_aug) puts their projection in the original image."""
    pts = box_bottom_points(*_boxes_around((0.0, -55.0, 180.0), rng, 20)).reshape(-1, 3) + [0, 0, 1.0]  # any 3D points

    def proj(s2e, aug):
        cam = (pts - s2e[:3, 3]) @ s2e[:3, :3]
        q = cam @ (aug @ K).T
        return q[:, :2] / q[:, 2:3], cam[:, 2] > 0

    for n in range(3):
        q_new, front = proj(res.sensor2ego[n], res.img_aug[n])  # perturbed camera, camera's img_aug
        q_old, _ = proj(e[n], np.eye(3))  # original camera, original image
        q_warp = apply_homography(res.image_aug[n], q_old)  # where the image warp puts that pixel
        assert front.sum() > min_points and np.abs(q_new - q_warp)[front].max() < 1e-6


def test_new_camera_is_consistent_with_the_warp():
    k, e, a = _cams()
    rng = np.random.default_rng(3)
    boxes = _boxes_around((0.0, -55.0, 180.0), rng)
    res = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.06, pitch_range=0.04, roll_range=0.06)).apply(k, e, a, HW, boxes, rng)
    assert res.applied.all()
    _assert_camera_matches_warp(res, e, rng)
    # both camera descriptions lift the same rays (the 'do not mix' pairing does not)
    t = lambda x: torch.tensor(x)[None]
    eye = torch.eye(4, dtype=torch.float64)[None]
    bins = torch.tensor([1.0, 10.0], dtype=torch.float64)
    g1 = frustum_points_reference(t(k), t(res.sensor2ego), t(res.img_aug), eye, (16, 44), 16, bins)
    g2 = frustum_points_reference(t(k), t(e), t(res.image_aug), eye, (16, 44), 16, bins)
    g3 = frustum_points_reference(t(k), t(res.sensor2ego), t(res.image_aug), eye, (16, 44), 16, bins)
    centre = torch.tensor(e[:, :3, 3])[None, :, None, None, None]
    unit = lambda g: torch.nn.functional.normalize(g - centre, dim=-1)
    assert (unit(g1) - unit(g2)).abs().max() < 1e-9
    assert (unit(g3) - unit(g2)).abs().max() > 1e-3


def _closed_form(k, e, s2e_new):
    """K R'_{e2c} R_{e2c}⁻¹ K⁻¹ per camera, det 1 (written out here, independent of homography.py)."""
    out = []
    for n in range(k.shape[0]):
        h = k[n] @ s2e_new[n, :3, :3].T @ np.linalg.inv(e[n, :3, :3].T) @ np.linalg.inv(k[n])
        out.append(h / np.cbrt(np.linalg.det(h)))
    return np.array(out)


def test_closed_form_equals_the_point_fit_where_it_applies_and_covers_every_camera():
    yaws = (0.0, -55.0, 180.0, 90.0, 125.0)
    k, e, a = _cams(yaws)
    rng = np.random.default_rng(8)
    boxes = _boxes_around((0.0, -55.0, 180.0), rng)  # the cameras at 90° and 125° see no box
    cfg = dict(yaw_range=0.08, pitch_range=0.04, roll_range=(-0.05, 0.02))
    pts, cf = (DynamicPerspectiveAugmentation(DPAConfig(**cfg, mode=m, enabled=True)) for m in ("points", "closed_form"))
    assert DPAConfig().mode == "points"
    fit = pts.apply(k, e, a, HW, boxes, np.random.default_rng(9))
    res = cf.apply(k, e, a, HW, boxes, np.random.default_rng(9))
    assert np.array_equal(fit.deltas, res.deltas)  # the same draws in both modes
    assert fit.statuses[:3] == ["applied"] * 3 and fit.statuses[3:] == ["too_few"] * 2
    assert res.statuses == ["applied"] * 5 and res.applied.all()
    assert cf.stats.counts["applied"] == 5 and cf.stats.total == 5
    on = fit.applied
    # where the fit applies: the same homography, camera and warp (to the fit's own accuracy)
    np.testing.assert_allclose(res.homography[on], fit.homography[on], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res.sensor2ego[on], fit.sensor2ego[on], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.image_aug[on], fit.image_aug[on], rtol=1e-6, atol=1e-9)
    # every camera, with or without boxes: K R' R⁻¹ K⁻¹ of its perturbed rotation, centre kept
    np.testing.assert_allclose(res.homography, _closed_form(k, e, res.sensor2ego), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(res.homography), 1.0, rtol=1e-12)
    assert np.array_equal(res.sensor2ego[:, :3, 3], e[:, :3, 3])
    for n in range(5):
        diff = np.subtract(euler_from_rotation(res.sensor2ego[n, :3, :3]),
                           np.add(euler_from_rotation(e[n, :3, :3]), res.deltas[n]))
        assert np.allclose(np.angle(np.exp(1j * diff)), 0.0, atol=1e-9)  # (yaw wraps at ±π)
    assert not np.allclose(res.homography[~on], np.eye(3), atol=1e-3)  # the box-less cameras are augmented
    np.testing.assert_allclose(res.image_aug, a @ res.homography, rtol=1e-12, atol=1e-12)
    # no boxes at all, and apply_many = apply per sample
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    many = DynamicPerspectiveAugmentation(DPAConfig(**cfg, mode="closed_form", enabled=True))
    d = [many.draw(5, np.random.default_rng(9)), many.draw(5, np.random.default_rng(10))]
    both = many.apply_many([(k, e, a, HW, boxes), (k, e, a, HW, empty)], d)
    assert np.array_equal(both[0].homography, res.homography) and both[1].applied.all()
    alone = DynamicPerspectiveAugmentation(DPAConfig(**cfg, mode="closed_form", enabled=True)).apply(
        k, e, a, HW, empty, np.random.default_rng(10))
    np.testing.assert_allclose(both[1].homography, alone.homography, rtol=1e-12, atol=1e-12)
    # disabled: nothing drawn, nothing applied, in either mode
    off = DynamicPerspectiveAugmentation(DPAConfig(**cfg, mode="closed_form", enabled=False))
    res = off.apply(k, e, a, HW, boxes, rng)
    assert res.statuses == ["disabled"] * 5 and np.array_equal(res.sensor2ego, e) and np.array_equal(res.image_aug, a)


def test_closed_form_camera_is_consistent_with_the_warp_without_boxes():
    k, e, a = _cams()
    rng = np.random.default_rng(12)
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    res = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.06, pitch_range=0.04, roll_range=0.06, mode="closed_form")).apply(
        k, e, a, HW, empty, rng)
    assert res.applied.all()
    _assert_camera_matches_warp(res, e, rng, min_points=20)


def test_bad_mode_raises():
    for bad in ("closed-form", "", None, 1):
        with pytest.raises(ValueError, match="DPAConfig.mode"):
            DPAConfig(mode=bad)
    with pytest.raises(ValueError, match="k must be invertible"):
        rotation_homographies(np.zeros((1, 3, 3)), np.eye(3)[None], np.eye(3)[None])
    with pytest.raises(ValueError, match="r_c2e_new"):
        rotation_homographies(K[None], np.eye(3)[None], np.eye(3)[None, :2])


def test_degenerate_point_sets_fall_back_and_are_counted():
    k, e, a = _cams((0.0,))
    dpa = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.05, pitch_range=0.05, roll_range=0.05))
    rng = np.random.default_rng(4)
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    behind = (np.array([[-20.0, 0.0, 0.8]]), np.array([[4.5, 1.9, 1.7]]), np.zeros(1))
    # zero-size boxes on one ground line: every pair lies on one image line
    line = (np.array([[x, 0.5 * x - 3.0, 0.0] for x in (8.0, 12.0, 17.0, 25.0)]), np.zeros((4, 3)), np.zeros(4))
    for boxes, status in ((empty, "too_few"), (behind, "too_few"), (line, "collinear")):
        res = dpa.apply(k, e, a, HW, boxes, rng)
        assert res.statuses == [status] and not res.applied.any()
        assert np.array_equal(res.sensor2ego, e) and np.array_equal(res.image_aug, a)
        assert np.array_equal(res.homography[0], np.eye(3))
    assert dpa.stats.counts["too_few"] == 2 and dpa.stats.counts["collinear"] == 1 and dpa.stats.total == 3
    off = DynamicPerspectiveAugmentation(DPAConfig(yaw_range=0.05, pitch_range=0.05, roll_range=0.05, enabled=False))
    res = off.apply(k, e, a, HW, _boxes_around((0.0,), rng), rng)
    assert res.statuses == ["disabled"] and np.array_equal(res.sensor2ego, e) and off.stats.counts["disabled"] == 1


def test_dlt_rejects_rank_deficient_and_accepts_exact():
    rng = np.random.default_rng(5)
    h = np.array([[1.02, 0.01, 5.0], [-0.02, 0.98, -3.0], [1e-5, -2e-5, 1.0]])
    src = rng.uniform(0, 1000, (12, 2))
    fit = fit_homography(src, apply_homography(h, src))
    assert fit.ok and np.allclose(fit.H, h / np.cbrt(np.linalg.det(h)), rtol=1e-7, atol=1e-10) and fit.rms_px < 1e-6
    three_on_a_line = np.array([[0.0, 0.0], [100.0, 100.0], [200.0, 200.0], [0.0, 300.0]])
    assert fit_homography(three_on_a_line, apply_homography(h, three_on_a_line)).status == "rank_deficient"
    assert fit_homography(src[:3], src[:3]).status == "too_few"
    assert fit_homography(src, src[::-1]).status in ("residual", "ill_conditioned")  # no homography fits this
    with pytest.raises(ValueError, match="min_pairs"):
        fit_homography(src, src, min_pairs=3)


def test_dlt_fits_four_generic_points_exactly():
    h = np.array([[0.97, 0.03, 12.0], [0.01, 1.04, -7.0], [2e-5, 1e-5, 1.0]])
    src = np.array([[10.0, 20.0], [900.0, 35.0], [870.0, 610.0], [40.0, 580.0]])
    fit = fit_homography(src, apply_homography(h, src))  # 8 equations, 8 unknowns: one exact solution
    assert fit.ok and fit.rms_px < 1e-6 and np.allclose(fit.H, h / np.cbrt(np.linalg.det(h)), rtol=1e-6, atol=1e-9)


def test_batched_fit_matches_one_set_at_a_time():
    """fit_homographies over padded sets with masks = fit_homography of each set's valid pairs alone (every branch)."""
    rng = np.random.default_rng(11)
    h = np.array([[1.01, 0.02, 4.0], [-0.01, 0.99, 2.0], [3e-6, -4e-6, 1.0]])
    sets = []
    for k in range(60):
        m = int(rng.integers(0, 14))
        src = rng.uniform(0, 1600, (m, 2))
        if k % 6 == 1:
            src[:, 1] = 0.5 * src[:, 0] + 3.0  # collinear
        if k % 6 == 2 and m >= 4:
            src[:] = src[0]  # coincident
        if k % 6 == 3 and m >= 4:
            src[1:4] = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]]  # three on a line
        dst = apply_homography(h, src) + (rng.normal(0, 3.0, src.shape) if k % 6 == 4 else 0.0)
        if k % 6 == 5:
            dst = dst[::-1].copy()  # no homography fits this
        sets.append((src, dst))
    width = 16
    src_b = rng.normal(0, 1e6, (len(sets), width, 2))  # junk where not valid, NaN in some rows
    dst_b = src_b.copy()
    src_b[::7, -1] = np.nan
    valid = np.zeros((len(sets), width), dtype=bool)
    for c, (src, dst) in enumerate(sets):
        pos = np.sort(rng.choice(width, src.shape[0], replace=False))
        src_b[c, pos], dst_b[c, pos], valid[c, pos] = src, dst, True
    batched = fit_homographies(src_b, dst_b, valid)
    one = [fit_homography(src, dst) for src, dst in sets]
    assert [f.status for f in batched] == [f.status for f in one]
    assert len({f.status for f in one}) >= 5  # the sets reach most branches
    for fb, fo in zip(batched, one):
        if fo.ok:
            assert np.allclose(fb.H, fo.H, rtol=1e-9, atol=1e-12) and abs(fb.rms_px - fo.rms_px) < 1e-9
    with pytest.raises(ValueError, match="valid"):
        fit_homographies(src_b, dst_b, valid[:, :3])


def test_many_samples_at_once_match_one_at_a_time():
    """apply_many (one fit over every camera of several samples, with different box counts) = apply per sample."""
    cfg = DPAConfig(enabled=True, yaw_range=0.2, pitch_range=0.05, roll_range=0.1)
    k, e, a = _cams((0.0, -55.0, 180.0, 90.0))
    rng = np.random.default_rng(3)
    boxes = [_boxes_around((0.0, -55.0), rng, per_cam=3), _boxes_around((), rng), _boxes_around((180.0, 90.0), rng)]
    one, many = DynamicPerspectiveAugmentation(cfg), DynamicPerspectiveAugmentation(cfg)
    singles = [one.apply(k, e, a, HW, bx, np.random.default_rng(20 + b)) for b, bx in enumerate(boxes)]
    deltas = [many.draw(4, np.random.default_rng(20 + b)) for b in range(3)]
    batched = many.apply_many([(k, e, a, HW, bx) for bx in boxes], deltas)
    assert one.stats.as_dict() == many.stats.as_dict() and one.stats.counts["applied"] >= 3
    assert "too_few" in singles[1].statuses
    for s1, sm in zip(singles, batched):
        assert s1.statuses == sm.statuses and np.array_equal(s1.deltas, sm.deltas)
        for f in ("image_aug", "sensor2ego", "homography"):
            assert np.allclose(getattr(s1, f), getattr(sm, f), rtol=1e-9, atol=1e-9), f
    with pytest.raises(ValueError, match=r"^deltas\[0\] must be a finite \[4, 3\] array, got shape \(2, 3\)"):
        many.apply_many([(k, e, a, HW, boxes[0])], [deltas[0][:2]])  # (4 cameras; the sample's 6 boxes do not count)
    with pytest.raises(ValueError, match="deltas"):
        many.apply_many([(k, e, a, HW, boxes[0])], [])


def test_box_bottom_points_are_each_boxs_bottom_centre_and_corners():
    """Independent of the code's corner list: over random boxes, the four corners lie on the box's bottom face
    (z = centre − height/2), around the bottom centre (their mean), at half the diagonal from it, with adjacent
    corners one length or one width apart along the box's own axes (yaw: its length axis from ego +x)."""
    rng = np.random.default_rng(11)
    m = 50
    centers = rng.uniform(-40, 40, (m, 3))
    sizes = rng.uniform(0.3, 12.0, (m, 3))
    yaws = rng.uniform(-math.pi, math.pi, m)
    pts = box_bottom_points(centers, sizes, yaws)  # [M, 5, 3]
    assert pts.shape == (m, 5, 3)
    bottom = centers[:, 2] - sizes[:, 2] / 2
    assert np.allclose(pts[..., 2], bottom[:, None])
    assert np.allclose(pts[:, 0, :2], centers[:, :2])
    corners = pts[:, 1:, :2]  # [M, 4, 2]
    assert np.allclose(corners.mean(axis=1), centers[:, :2])
    axes = np.stack([np.stack([np.cos(yaws), np.sin(yaws)], 1), np.stack([-np.sin(yaws), np.cos(yaws)], 1)], 1)
    local = np.einsum("mij,mkj->mki", axes, corners - centers[:, None, :2])  # [M, 4, (along length, along width)]
    assert np.allclose(np.abs(local), sizes[:, None, :2] / 2)  # every corner at (±l/2, ±w/2)
    signs = {tuple(r) for r in np.sign(local).reshape(-1, 2).astype(int).tolist()}
    assert signs == {(1, 1), (1, -1), (-1, 1), (-1, -1)}  # the four distinct corners
    side = np.linalg.norm(np.diff(np.concatenate([corners, corners[:, :1]], axis=1), axis=1), axis=2)  # [M, 4]
    assert np.allclose(np.sort(side, axis=1), np.sort(np.repeat(sizes[:, :2], 2, axis=1), axis=1))


def test_dpa_results_follow_the_input_tensors_device_and_dtype(device):
    k, e, a = _cams()
    rng = np.random.default_rng(7)
    boxes = _boxes_around((0.0, -55.0, 180.0), rng)
    dpa = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.02, pitch_range=0.02, roll_range=0.0))
    res = dpa.apply(*(torch.tensor(x, dtype=torch.float64, device=device) for x in (k, e, a)), HW, boxes, rng)
    for name in ("image_aug", "sensor2ego", "homography", "applied"):
        t = getattr(res, name)
        assert isinstance(t, torch.Tensor) and t.device.type == device.type, name
        assert t.dtype == (torch.bool if name == "applied" else torch.float64), name


def test_torch_in_torch_out_and_bad_input():
    k, e, a = _cams()
    rng = np.random.default_rng(6)
    boxes = _boxes_around((0.0, -55.0, 180.0), rng)
    dpa = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.02, pitch_range=(0.01, 0.03), roll_range=0.0))
    res = dpa.apply(torch.tensor(k, dtype=torch.float32), torch.tensor(e, dtype=torch.float32),
                    torch.tensor(a, dtype=torch.float32), HW, boxes, rng)
    assert isinstance(res.image_aug, torch.Tensor) and res.image_aug.dtype == torch.float32
    assert res.applied.dtype == torch.bool and bool(res.applied.all())
    assert np.all((res.deltas[:, 1] >= 0.01) & (res.deltas[:, 1] <= 0.03)) and np.all(res.deltas[:, 2] == 0)
    with pytest.raises(ValueError, match="sensor2ego"):
        dpa.apply(k, e[:2], a, HW, boxes, rng)
    with pytest.raises(TypeError, match="rng"):
        dpa.apply(k, e, a, HW, boxes, 0)
    with pytest.raises(ValueError, match="image_size"):
        dpa.apply(k, e, a, (900,), boxes, rng)
    with pytest.raises(ValueError, match="pitch_range"):
        DPAConfig(pitch_range=-0.1)
    with pytest.raises(ValueError, match="min_pairs"):
        DPAConfig(min_pairs=3)


def _psnr(a, b, mask):
    err = ((a.astype(np.float64) - b.astype(np.float64)) ** 2)[mask].mean()
    return 10 * math.log10(255.0**2 / max(err, 1e-12))


def test_warped_render_matches_render_from_perturbed_camera():
    from dgbev_warp.data.synth.camera_render import render_camera
    from dgbev_warp.data.synth.rigs import get_rig
    from dgbev_warp.data.synth.world import build_scene

    rig = get_rig("nuscenes").scaled(0.15)
    cam = rig.cameras[0]
    scene = build_scene(seed=0, index=0)
    e2g = scene.ego2global(0.0)
    centers, yaws = scene.object_poses(0.0)
    g2e = np.linalg.inv(e2g)
    c_ego = centers @ g2e[:3, :3].T + g2e[:3, 3]
    yaw_ego = yaws + math.atan2(g2e[1, 0], g2e[0, 0])
    k = np.asarray(cam.intrinsics, float)
    s2e = np.asarray(cam.sensor2ego, float)
    res = DynamicPerspectiveAugmentation(DPAConfig(enabled=True, yaw_range=0.04, pitch_range=0.03, roll_range=0.04)).apply(
        k[None], s2e[None], np.eye(3)[None], (cam.height, cam.width), (c_ego, scene.sizes, yaw_ego),
        np.random.default_rng(7))
    assert res.applied[0], res.statuses
    w, h = cam.width, cam.height
    img0 = render_camera(scene, k, e2g @ s2e, w, h, "cpu", supersample=3)
    img1, inst1 = render_camera(scene, k, e2g @ res.sensor2ego[0], w, h, "cpu", instance_ids=True, supersample=3)
    warped = cv2.warpPerspective(img0, res.image_aug[0], (w, h), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.ones((h, w), np.uint8), res.image_aug[0], (w, h), flags=cv2.INTER_NEAREST) > 0
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    static = cv2.erode((inst1 < 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    objects = cv2.erode((inst1 >= 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert (inside & objects).sum() > 50 and (inside & static).sum() > 1000
    p_static = _psnr(warped, img1, inside & static)
    p_obj = _psnr(warped, img1, inside & objects)
    # the no-DPA baseline: the unwarped image against the perturbed render is much worse
    p_none = _psnr(img0, img1, inside & static)
    print(f"PSNR static {p_static:.1f} dB, objects {p_obj:.1f} dB, unwarped {p_none:.1f} dB")
    assert p_static > 30.0 and p_obj > 30.0 and p_static > p_none + 8.0
