"""IDD: pixel size / depth scale against the paper's eqs. (1)-(3), invariances, bins, presets, bad input."""
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from dgbev_warp.dg.homography import R_CAM2BODY, rotation_from_euler
from dgbev_warp.rigs import get_rig
from dgbev_warp.dg.idd import (DEFAULT_F_REF, DepthBins, depth_scale_from_intrinsics,
                               effective_pixel_size, equivalent_focal, reference_focal)


def _k(fx, fy, cx, cy, dtype=torch.float64, device="cpu"):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def _resize_crop(rx, ry, x0, y0, dtype=torch.float64, device="cpu"):
    # pixel-centre-correct resize, then crop
    return torch.tensor([[rx, 0.0, 0.5 * rx - 0.5 - x0], [0.0, ry, 0.5 * ry - 0.5 - y0], [0.0, 0.0, 1.0]],
                        dtype=dtype, device=device)


def test_pixel_size_is_paper_eq3_after_resize(device):
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        fx, fy = (800 + 1500 * torch.rand(2, generator=g)).tolist()
        rx, ry = (0.2 + 0.6 * torch.rand(2, generator=g)).tolist()
        k = _k(fx, fy, 800.0, 450.0, device=device)
        a = _resize_crop(rx, ry, 13.0, 200.0, device=device)
        s = effective_pixel_size(k, a)
        want = math.sqrt(1.0 / (rx * fx) ** 2 + 1.0 / (ry * fy) ** 2)  # eq. (3) with eq. (1)'s resized focal lengths
        assert s.device.type == device.type
        assert abs(float(s) - want) < 1e-12 * max(1.0, want) + 1e-15


def test_depth_scale_is_c_over_s(device):
    k = _k(1266.0, 1266.0, 816.0, 491.0, torch.float32, device)[None, None].expand(2, 3, 3, 3).contiguous()
    r = torch.tensor([[0.44, 0.5, 0.62], [0.3, 0.44, 0.7]], device=device)  # [B, N] resize factors
    a = torch.zeros(2, 3, 3, 3, device=device)
    a[..., 0, 0] = r
    a[..., 1, 1] = r
    a[..., 2, 2] = 1.0
    scale = depth_scale_from_intrinsics(k, a, f_ref=760.0)
    assert scale.shape == (2, 3) and scale.dtype == torch.float32
    # square pixels: c/s = (sqrt2/f_ref) / (sqrt2/f) = f / f_ref
    torch.testing.assert_close(scale, 1266.0 * r / 760.0, rtol=1e-6, atol=0)
    # anisotropic: c/s with c = sqrt(2)/f_ref
    k2 = _k(1000.0, 1500.0, 0.0, 0.0, device=device)
    s = math.sqrt(1 / 1000.0**2 + 1 / 1500.0**2)
    assert abs(float(depth_scale_from_intrinsics(k2, None, 500.0)) - (math.sqrt(2) / 500.0) / s) < 1e-12


def test_pixel_size_invariant_to_crop_flip_inplane_rotation_and_camera_rotation_homography(device):
    k = _k(1266.0, 1250.0, 816.0, 491.0, device=device)
    base = _resize_crop(0.47, 0.47, 30.0, 170.0, device=device)
    s0 = float(effective_pixel_size(k, base))
    w = 704
    flip = torch.tensor([[-1.0, 0, w - 1.0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64, device=device)
    a = math.radians(5.4)
    rot = torch.tensor([[math.cos(a), math.sin(a), 100.0], [-math.sin(a), math.cos(a), -20.0], [0, 0, 1]],
                       dtype=torch.float64, device=device)
    # DPA's homography of a pure camera rotation (original pixels -> perturbed pixels): K R' R^-1 K^-1
    r_rel = torch.tensor(R_CAM2BODY.T @ rotation_from_euler(0.04, -0.03, 0.05), device=device)  # camera-frame rotation
    h = k @ r_rel @ torch.linalg.inv(k)
    for m in (flip @ base, rot @ base, base @ h, rot @ flip @ base @ h):
        assert abs(float(effective_pixel_size(k, m)) - s0) < 1e-9 * s0
        assert abs(float(effective_pixel_size(k, 3.7 * m)) - s0) < 1e-9 * s0  # homogeneous scale does not matter


def test_pixel_size_of_projective_aug_is_that_of_its_rq_intrinsics():
    rng = np.random.default_rng(3)
    k = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
    for _ in range(10):
        m = np.eye(3) + rng.normal(scale=[[0.1, 0.1, 20.0], [0.1, 0.1, 20.0], [1e-4, 1e-4, 0.05]])
        u, _ = scipy.linalg.rq(m @ k)  # P = U Q, U upper triangular
        u = u / u[2, 2]
        linv = np.linalg.inv(u[:2, :2])
        want = float(np.sqrt((linv**2).sum()))
        got = float(effective_pixel_size(torch.tensor(k), torch.tensor(m)))
        assert abs(got - want) < 1e-9 * want


def test_equivalent_focal_and_documented_f_ref():
    # nominal focal lengths at a 704-wide input of the three rigs' cameras (docs/method.md): the narrowest-angle one
    # (Waymo) and the widest-angle one (nuScenes CAM_BACK)
    nominal = {"waymo": 2060.0 * 704 / 1920, "nuscenes_back": 809.2 * 704 / 1600}
    for f in nominal.values():
        k = _k(f, f, 352.0, 128.0)
        assert abs(float(equivalent_focal(k)) - f) < 1e-9 * f
    for name in ("nuscenes", "waymo", "lyft"):  # every source's bins reach past 50 m on the widest camera
        bins = DepthBins(*get_rig(name).training.idd_depth_range)  # the paper's (tests/test_rig_files.py)
        last = bins.lo + (bins.num_bins - 1) * bins.step
        k = _k(nominal["nuscenes_back"], nominal["nuscenes_back"], 352.0, 128.0)
        assert last * float(depth_scale_from_intrinsics(k[None, None])) > 50.0, name
        k = _k(nominal["waymo"], nominal["waymo"], 352.0, 128.0)  # and start within 4 m on the narrowest
        assert bins.lo * float(depth_scale_from_intrinsics(k[None, None])) < 4.0, name
    assert DEFAULT_F_REF == 400.0


def test_reference_focal_is_in_704_wide_pixels():
    """At half the paper's input width the focal length in input pixels halves; in 704-wide pixels it does not."""
    k = _k(1266.4, 1266.4, 800.0, 450.0)
    a_full = torch.tensor([[704 / 1600, 0, 0], [0, 704 / 1600, 0], [0, 0, 1.0]], dtype=torch.float64)
    a_half = torch.tensor([[352 / 1600, 0, 0], [0, 352 / 1600, 0], [0, 0, 1.0]], dtype=torch.float64)
    f_full = float(reference_focal(k, a_full, 704))
    assert abs(f_full - 1266.4 * 0.44) < 1e-9 * f_full
    assert abs(float(reference_focal(k, a_half, 352)) - f_full) < 1e-9 * f_full
    assert abs(float(equivalent_focal(k, a_half)) - f_full / 2) < 1e-9 * f_full
    s_full = float(depth_scale_from_intrinsics(k[None, None], a_full[None, None], 400.0, 704))
    s_half = float(depth_scale_from_intrinsics(k[None, None], a_half[None, None], 400.0, 352))
    assert abs(s_full - f_full / 400.0) < 1e-12 and abs(s_half - s_full) < 1e-12
    with pytest.raises(ValueError, match="input_width"):
        reference_focal(k, a_half, 0)


def test_depth_bins_values():
    b = DepthBins(2.0, 90.0, 0.5)
    v = b.values(torch.float64)
    assert b.num_bins == 176 and v.shape == (176,)
    torch.testing.assert_close(v, torch.arange(2.0, 90.0, 0.5, dtype=torch.float64))
    assert DepthBins(1.0, 60.0, 1.0).values().tolist() == [float(x) for x in range(1, 60)]
    with pytest.raises(ValueError, match="step"):
        DepthBins(1.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="lo"):
        DepthBins(5.0, 2.0, 0.5)


def test_bad_input_raises():
    k = _k(1000.0, 1000.0, 10.0, 10.0)
    with pytest.raises(ValueError, match="f_ref"):
        depth_scale_from_intrinsics(k, None, 0.0)
    with pytest.raises(ValueError, match="img_aug"):
        effective_pixel_size(k, torch.eye(4, dtype=torch.float64))
    with pytest.raises(TypeError, match="img_aug"):
        effective_pixel_size(k, torch.eye(3, dtype=torch.float32))
    with pytest.raises(ValueError, match="singular"):
        effective_pixel_size(k, torch.tensor([[1.0, 0, 0], [2.0, 0, 0], [0, 0, 1]], dtype=torch.float64))
    with pytest.raises(ValueError, match="finite"):
        effective_pixel_size(k * float("nan"))
    with pytest.raises(TypeError, match="intrinsics"):
        effective_pixel_size(np.eye(3))
