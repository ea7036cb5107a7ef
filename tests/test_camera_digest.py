"""The cameras' host digest (``pipeline.camera_digest``) and the view transform's use of it.

The oracle for what the digest vouches for is the frustum op's own device check: wherever the digest is not None,
``frustum_points`` with its checks on must accept the same cameras and give finite points; each kind of bad camera
must give None (and the device check, run instead, names it). The digest must tell apart any two cameras whose
uploaded values differ. The view transform with a digest reuses its plan exactly when the digest repeats and reads
nothing back from the device while planning (counted on the CPU as in ``test_pool_plan_host_reads``).
"""
from __future__ import annotations


import numpy as np
import pytest
import torch

from dgbev_warp.model.view_transform import ViewTransform
from dgbev_warp.ops.frustum import frustum_points
from dgbev_warp.pipeline.camera_digest import MAX_MAGNITUDE, camera_digest
from test_model_view_transform import BINS, GRID, rig


def cams(B=2):
    K, E, A, bev = rig(B)
    scale = torch.tensor([[1.0, 0.8], [1.2, 1.0]])[:B]
    return [K.numpy(), E.numpy(), A.numpy(), bev.numpy(), scale.numpy()]


def lift(c, check=True):
    K, E, A, bev, s = (torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in c)
    return frustum_points(K, E, A, bev, (4, 11), 16, torch.arange(1.0, 33.0, 2.0), s, check_values=check)


def test_a_digest_vouches_only_for_cameras_the_device_check_accepts():
    rng = np.random.default_rng(0)
    for trial in range(40):
        c = cams()
        K, E, A = c[0].copy(), c[1].copy(), c[2].copy()
        K[..., :2, :] *= rng.uniform(0.2, 3.0)
        E[..., :3, 3] += rng.normal(0, 5, E[..., :3, 3].shape)
        A[..., :2, :2] *= rng.uniform(0.5, 2.0)
        c[:3] = K, E, A
        assert camera_digest(*c) is not None, trial
        assert torch.isfinite(lift(c)).all()  # the device check accepts them (no error) and the points are finite


@pytest.mark.parametrize("case", ["nan_K", "inf_E", "nan_A", "nan_bev", "singular_K", "singular_A", "projective_A",
                                  "huge_E", "huge_inverse_K", "zero_scale", "nan_scale"])
def test_each_bad_camera_gets_no_digest_and_the_device_check_names_it(case):
    c = cams()
    K, E, A, bev, s = (a.copy() for a in c)
    if case == "nan_K":
        K[1, 0, 0, 0] = np.nan
    elif case == "inf_E":
        E[0, 1, 2, 3] = np.inf
    elif case == "nan_A":
        A[0, 0, 1, 2] = np.nan
    elif case == "nan_bev":
        bev[1, 0, 3] = np.nan
    elif case == "singular_K":
        K[0, 1, 1] = K[0, 1, 0]
    elif case == "singular_A":
        A[1, 0, :2, :2] = 0.0
    elif case == "projective_A":  # sends the feature cells with u = 88.0 / 1e-3 ... to infinity: only the lift can tell
        A[0, 0, 2] = [-1.0 / 88.0, 0.0, 1.0]
    elif case == "huge_E":
        E[0, 0, 0, 3] = 10 * MAX_MAGNITUDE
    elif case == "huge_inverse_K":
        K[1, 1, :2, :2] = np.diag([1e-7, 1e-7])
    elif case == "zero_scale":
        s[0, 1] = 0.0
    elif case == "nan_scale":
        s[1, 0] = np.nan
    bad = [K, E, A, bev, s]
    assert camera_digest(*bad) is None
    if case not in ("huge_E", "huge_inverse_K", "zero_scale", "projective_A"):  # (valid to the op, only not vouched)
        with pytest.raises(ValueError):
            lift(bad)


def test_the_digest_tells_apart_cameras_whose_uploaded_values_differ():
    c = cams()
    d0 = camera_digest(*c)
    assert camera_digest(*[a.copy() for a in c]) == d0  # equal values, equal digests
    assert camera_digest(*[a.astype(np.float64) for a in c[:4]], c[4]) == d0  # the cameras go up as float32
    rng = np.random.default_rng(1)
    for i in range(5):
        a = c[i]
        for flat in rng.choice(a.size, size=min(6, a.size), replace=False):
            changed = [x.copy() for x in c]
            idx = np.unravel_index(flat, a.shape)
            if i == 2 and idx[-2] == 2:  # img_aug's last row stays affine
                continue
            changed[i][idx] = np.nextafter(changed[i][idx], np.float32(np.inf), dtype=np.float32)
            assert camera_digest(*changed) != d0, (i, idx)
    assert camera_digest(*c[:4]) not in (None, d0)  # without depth_scale
    assert camera_digest(*c[:4], c[4].astype(np.float64)) != d0  # depth_scale goes up as given


def test_the_view_transform_reuses_a_plan_exactly_when_the_digest_repeats(monkeypatch):
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "frustum")  # (no host read in the plan's build either)
    c = cams()
    K, E, A, bev, s = (torch.from_numpy(a) for a in c)
    vt = ViewTransform(GRID, BINS)
    d0 = camera_digest(*c)
    p0 = vt.plan(K, E, A, bev, (4, 11), s, camera_digest=d0)
    assert vt.plan(K, E, A, bev, (4, 11), s, camera_digest=d0) is p0 and vt.plan_builds == 1
    A2 = A.clone()
    A2[..., 0, 2] += 3.0
    d1 = camera_digest(c[0], c[1], A2.numpy(), c[3], c[4])
    p1 = vt.plan(K, E, A2, bev, (4, 11), s, camera_digest=d1)
    assert p1 is not p0 and vt.plan_builds == 2
    # the new cameras' plan is theirs: the same as a plan built with the device check and comparison
    ref = ViewTransform(GRID, BINS).plan(K, E, A2, bev, (4, 11), s)
    assert torch.equal(p1._keys, ref._keys)
    # a call without a digest compares on the device (the cached cameras are A2's): a hit, then a miss
    assert vt.plan(K, E, A2, bev, (4, 11), s) is p1
    assert vt.plan(K, E, A, bev, (4, 11), s) is not p1 and vt.plan_builds == 3
    # a digest never matches a plan cached without one
    assert vt.plan(K, E, A, bev, (4, 11), s, camera_digest=d0) is not None and vt.plan_builds == 4


def _reads_while_planning(vt, args, digest, monkeypatch):
    from test_pool_plan_host_reads import counted

    with pytest.MonkeyPatch.context() as mp, counted(mp) as reads:  # (counted undoes its monkeypatch at the end)
        vt.plan(*args, camera_digest=digest)
    return reads.ops  # (one read of a value appears twice: Tensor.__bool__ and the _local_scalar_dense under it)


def test_planning_new_cameras_with_a_digest_reads_nothing_back(monkeypatch):
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "frustum")
    c = cams()
    args = [torch.from_numpy(a) for a in c[:4]] + [(4, 11), torch.from_numpy(c[4])]
    without = _reads_while_planning(ViewTransform(GRID, BINS), args, None, monkeypatch)
    # the device check (nothing cached yet: no comparison)
    assert without.count("aten._local_scalar_dense.default") == 1, without
    vt = ViewTransform(GRID, BINS)
    assert _reads_while_planning(vt, args, camera_digest(*c), monkeypatch) == []
    args[2] = args[2].clone()
    args[2][..., 0, 2] += 3.0  # (a crop moved by 3 pixels: still affine)
    c[2] = args[2].numpy()
    assert camera_digest(*c) is not None
    assert _reads_while_planning(vt, args, camera_digest(*c), monkeypatch) == []  # new cameras: no compare, no check
    assert vt.plan_builds == 2
    again = _reads_while_planning(vt, args, None, monkeypatch)
    assert again.count("aten._local_scalar_dense.default") == 1, again  # the device comparison (a hit: no build)


def test_a_camera_digest_must_be_bytes():
    c = cams()
    K, E, A, bev, s = (torch.from_numpy(a) for a in c)
    with pytest.raises(TypeError, match="camera_digest must be bytes"):
        ViewTransform(GRID, BINS).plan(K, E, A, bev, (4, 11), s, camera_digest=camera_digest(*c).hex())


def test_check_values_must_be_a_bool():
    c = cams()
    K, E, A, bev, s = (torch.from_numpy(a) for a in c)
    with pytest.raises(TypeError, match="check_values"):
        frustum_points(K, E, A, bev, (4, 11), 16, torch.arange(1.0, 33.0, 2.0), s, check_values="no")
