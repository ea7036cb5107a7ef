"""Batched homography warp (Warp op): vs the torch reference, vs cv2.warpPerspective, padding modes, identity,
gradients, gradcheck, opcheck, torch.compile, the CPU row path vs the per-pixel kernel, and argument validation."""
import importlib
import threading
import warnings

import cv2
import numpy as np
import pytest
import torch

from dgbev_warp.ops.mat3 import inverse_3x3
from dgbev_warp.ops.warp_perspective import warp_perspective, warp_perspective_bwd, warp_perspective_fwd
from dgbev_warp.reference.warp_perspective import compute_dtype, sample_points, warp_perspective_reference

_op = importlib.import_module("dgbev_warp.ops.warp_perspective")  # the module (the package re-exports the function)

# One table of tolerances, as a fraction of the image's value range (255 for uint8 sources, 1 for float sources), by
# output dtype; uint8 outputs are compared in grey levels (a tie at .5 may round either way after float reordering).
TOLERANCES = {torch.uint8: 1.0, torch.float16: 2e-3, torch.float32: 2e-5, torch.float64: 1e-12}
CV2_GREY_LEVELS = 1  # allowed |ours - cv2| on uint8 (cv2 quantises sample points to 1/32 px, weights to 15 bits)


def _value_range(dtype):
    return 255.0 if dtype == torch.uint8 else 1.0


def smooth_images(B, C, H, W, seed=0, cell=10):
    """[B, H, W, C] uint8 images: uniform noise on a coarse grid, bilinearly upsampled (slope ≤ 255/cell per px)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(B):
        coarse = rng.uniform(0, 255, (H // cell + 2, W // cell + 2, C)).astype(np.float32)
        img = cv2.resize(coarse, ((W // cell + 2) * cell, (H // cell + 2) * cell), interpolation=cv2.INTER_LINEAR)
        img = img.reshape(img.shape[0], img.shape[1], C)[:H, :W]
        out.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return np.stack(out)


def random_homographies(B, src_hw, dst_hw, seed=0, perspective=True):
    """[B, 3, 3] float64 source → destination: resize, crop, optional flip, rotation about the centre, mild perspective."""
    rng = np.random.default_rng(seed)
    (h, w), (ho, wo) = src_hw, dst_hw
    hs = []
    for _ in range(B):
        s = rng.uniform(0.6, 1.4)
        resize = np.diag([s * rng.uniform(0.95, 1.05), s, 1.0])
        crop = np.array([[1, 0, -rng.uniform(0, 0.2) * w * s], [0, 1, -rng.uniform(0, 0.2) * h * s], [0, 0, 1.0]])
        flip = np.array([[-1, 0, wo - 1], [0, 1, 0], [0, 0, 1.0]]) if rng.uniform() < 0.5 else np.eye(3)
        a = np.deg2rad(rng.uniform(-10, 10))
        cx, cy = (wo - 1) / 2, (ho - 1) / 2
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        rot = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]]) @ rot @ np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
        persp = np.eye(3)
        if perspective:
            persp[2, :2] = rng.uniform(-1, 1, 2) * (0.1 / max(h, w))
        hs.append(flip @ rot @ crop @ resize @ persp)
    return np.stack(hs)


def to_bchw(imgs_bhwc, dtype=torch.uint8, device="cpu"):
    t = torch.from_numpy(imgs_bhwc).permute(0, 3, 1, 2).contiguous()
    if dtype != torch.uint8:
        t = t.to(dtype) / 255.0
    return t.to(device).contiguous()


PAIRS = [  # (image dtype, out dtype)
    (torch.uint8, torch.float32),
    (torch.uint8, torch.uint8),
    (torch.uint8, torch.float64),
    (torch.float16, torch.float32),
    (torch.float32, torch.float32),
    (torch.float32, torch.float16),
    (torch.float32, torch.uint8),
    (torch.float64, torch.float64),
    (torch.float64, torch.uint8),
]


@pytest.mark.parametrize("in_dtype,out_dtype", PAIRS, ids=lambda d: str(d).replace("torch.", ""))
@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_matches_reference(device, in_dtype, out_dtype, padding):
    B, C, H, W, HO, WO = 3, 3, 30, 40, 26, 36
    rng = np.random.default_rng(1)
    imgs = to_bchw(rng.integers(0, 256, (B, H, W, C), dtype=np.uint8), in_dtype, device)  # sharp noise
    hom = torch.from_numpy(random_homographies(B, (H, W), (HO, WO), seed=2)).to(device)
    out = warp_perspective(imgs, hom, (HO, WO), padding=padding, out_dtype=out_dtype)
    assert out.shape == (B, C, HO, WO) and out.dtype == out_dtype and out.device.type == device.type
    ref = warp_perspective_reference(imgs, hom, (HO, WO), padding=padding, out_dtype=out_dtype)
    diff = (out.double() - ref.double()).abs()
    if out_dtype == torch.uint8:
        assert diff.max() <= TOLERANCES[torch.uint8]
        assert (diff > 0).double().mean() < 0.01
    else:
        assert diff.max() <= TOLERANCES[out_dtype] * _value_range(in_dtype)
    assert out.double().abs().sum() > 0
    # (backend="torch" is this very reference call; it is checked against OpenCV in the cv2 tests below)


def _interior_mask(hom, src_hw, dst_hw, margin=1.0):
    """[B, H_out, W_out] bool: the sample point lies ≥ margin px inside the source (away from OpenCV's border code)."""
    hinv = torch.linalg.inv(torch.as_tensor(hom, dtype=torch.float64))
    sx, sy = sample_points(hinv, dst_hw)
    h, w = src_hw
    return ((sx >= margin) & (sx <= w - 1 - margin) & (sy >= margin) & (sy <= h - 1 - margin)).numpy()


@pytest.mark.parametrize("padding,border_mode", [("zeros", cv2.BORDER_CONSTANT), ("border", cv2.BORDER_REPLICATE)])
@pytest.mark.parametrize("channels", [3, 1])
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_uint8_matches_cv2(device, padding, border_mode, channels, backend):
    B, H, W, HO, WO = 4, 48, 64, 40, 56
    imgs = smooth_images(B, channels, H, W, seed=3)  # [B, H, W, C]
    slope = max(np.abs(np.diff(imgs.astype(int), axis=1)).max(), np.abs(np.diff(imgs.astype(int), axis=2)).max())
    assert slope < 32  # cv2's 1/64-px rounding of the sample point then moves a value by < 1 grey level
    hom = random_homographies(B, (H, W), (HO, WO), seed=4)
    out = warp_perspective(to_bchw(imgs, device=device), torch.from_numpy(hom).to(device), (HO, WO), padding=padding,
                           out_dtype=torch.uint8, backend=backend).cpu().permute(0, 2, 3, 1).numpy()  # [B, HO, WO, C]
    mask = _interior_mask(hom, (H, W), (HO, WO))
    assert mask.mean() > 0.5
    for b in range(B):
        cv = cv2.warpPerspective(imgs[b], hom[b], (WO, HO), flags=cv2.INTER_LINEAR, borderMode=border_mode, borderValue=0)
        cv = cv.reshape(HO, WO, channels)
        diff = np.abs(out[b].astype(int) - cv.astype(int))
        assert diff[mask[b]].max() <= CV2_GREY_LEVELS, f"image {b}: max diff {diff[mask[b]].max()} inside"
        if padding == "border":  # replicate clamps taps exactly like OpenCV: agrees everywhere
            assert diff.max() <= CV2_GREY_LEVELS, f"image {b}: max diff {diff.max()}"


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_float_matches_cv2(device, backend):
    B, C, H, W, HO, WO = 3, 3, 48, 64, 40, 56
    imgs = smooth_images(B, C, H, W, seed=5).astype(np.float32) / 255.0
    hom = random_homographies(B, (H, W), (HO, WO), seed=6)
    t = torch.from_numpy(imgs).permute(0, 3, 1, 2).contiguous().to(device)
    out = warp_perspective(t, torch.from_numpy(hom).to(device), (HO, WO), backend=backend)
    out = out.cpu().permute(0, 2, 3, 1).numpy()
    gx = np.abs(np.diff(imgs, axis=2)).max()
    gy = np.abs(np.diff(imgs, axis=1)).max()
    tol = (gx + gy) / 64 + 1e-5  # cv2 samples at the nearest 1/32 px
    mask = _interior_mask(hom, (H, W), (HO, WO))
    for b in range(B):
        cv = cv2.warpPerspective(imgs[b], hom[b], (WO, HO), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        diff = np.abs(out[b] - cv)
        assert diff[mask[b]].max() <= tol
        assert diff[mask[b]].mean() < tol / 4


def test_identity_returns_image(device):
    rng = np.random.default_rng(7)
    u8 = to_bchw(rng.integers(0, 256, (2, 9, 11, 3), dtype=np.uint8), device=device)
    eye = torch.eye(3, dtype=torch.float64, device=device).repeat(2, 1, 1)
    for padding in ("zeros", "border"):
        assert torch.equal(warp_perspective(u8, eye, (9, 11), padding, torch.uint8), u8)
        assert torch.equal(warp_perspective(u8, eye, (9, 11), padding), u8.float())
        f = torch.rand(2, 3, 9, 11, dtype=torch.float64, device=device)
        assert torch.equal(warp_perspective(f, eye, (9, 11), padding, torch.float64), f)


def test_zeros_vs_border_padding(device):
    img = torch.arange(1, 1 + 4 * 5, dtype=torch.float32, device=device).reshape(1, 1, 4, 5)
    shift = torch.tensor([[[1.0, 0.0, 3.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]], device=device)  # dst x = src x + 3.5
    zeros = warp_perspective(img, shift, (4, 5), "zeros")
    border = warp_perspective(img, shift, (4, 5), "border")
    # dst x=0..2 sample src x=-3.5..-1.5: fully outside -> 0 / left edge column
    assert torch.all(zeros[..., :3] == 0)
    torch.testing.assert_close(border[..., :3], img[..., :1].expand(1, 1, 4, 3))
    # dst x=3 samples src x=-0.5: half of the left column (zeros) vs the left column (border)
    torch.testing.assert_close(zeros[..., 3], 0.5 * img[..., 0])
    torch.testing.assert_close(border[..., 3], img[..., 0])
    # dst x=4 samples src x=0.5: fully inside, both agree
    torch.testing.assert_close(zeros[..., 4], 0.5 * (img[..., 0] + img[..., 1]))
    torch.testing.assert_close(border[..., 4], zeros[..., 4])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_gradient_matches_reference(device, dtype, padding):
    B, C, H, W, HO, WO = 2, 3, 12, 16, 10, 14
    hom = torch.from_numpy(random_homographies(B, (H, W), (HO, WO), seed=8)).to(device)
    imgs = torch.rand(B, C, H, W, dtype=dtype, device=device)
    g_out = torch.randn(B, C, HO, WO, dtype=dtype, device=device)
    grads = []
    for backend in ("warp", "torch"):
        x = imgs.clone().requires_grad_(True)
        warp_perspective(x, hom, (HO, WO), padding, dtype, backend=backend).backward(g_out)
        grads.append(x.grad)
    assert grads[0].dtype == dtype and grads[0].abs().sum() > 0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=TOLERANCES[dtype] * 50)


def test_gradient_float16_image(device):
    hom = torch.from_numpy(random_homographies(1, (8, 9), (7, 8), seed=9)).to(device)
    x = torch.rand(1, 2, 8, 9, device=device).half().requires_grad_(True)
    warp_perspective(x, hom, (7, 8)).sum().backward()
    x32 = x.detach().float().requires_grad_(True)
    warp_perspective_reference(x32, hom, (7, 8)).sum().backward()
    assert x.grad.dtype == torch.float16
    torch.testing.assert_close(x.grad.float(), x32.grad, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_gradcheck(device, padding):
    hom = torch.from_numpy(random_homographies(2, (5, 6), (4, 7), seed=10)).to(device)
    x = torch.rand(2, 2, 5, 6, dtype=torch.float64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(lambda im: warp_perspective(im, hom, (4, 7), padding, torch.float64), (x,))


def _op_inputs(device, dtype=torch.float64, requires_grad=False):
    hom = torch.from_numpy(random_homographies(2, (5, 6), (4, 7), seed=11))
    hinv = torch.linalg.inv(hom).to(dtype=torch.float64 if dtype in (torch.float64,) else torch.float32, device=device)
    if dtype == torch.uint8:
        img = torch.randint(0, 256, (2, 3, 5, 6), dtype=torch.uint8, device=device)
    else:
        img = torch.rand(2, 3, 5, 6, dtype=dtype, device=device, requires_grad=requires_grad)
    return img, hinv


def test_opcheck_forward_and_backward(device):
    img, hinv = _op_inputs(device, torch.uint8)
    torch.library.opcheck(torch.ops.dgbev_warp.warp_perspective_fwd.default, (img, hinv, 4, 7, 0, torch.uint8))
    torch.library.opcheck(torch.ops.dgbev_warp.warp_perspective_fwd.default, (img, hinv, 4, 7, 1, torch.float32))
    for border in (0, 1):
        img, hinv = _op_inputs(device, torch.float64, requires_grad=True)
        torch.library.opcheck(torch.ops.dgbev_warp.warp_perspective_fwd.default, (img, hinv, 4, 7, border, torch.float64))
    grad = torch.randn(2, 3, 4, 7, dtype=torch.float64, device=device)
    torch.library.opcheck(torch.ops.dgbev_warp.warp_perspective_bwd.default, (grad, hinv, 5, 6, 1))


def test_direct_call_without_graph_equals_custom_op(device):
    # uint8 images never need a graph, so warp_perspective calls the op body directly (direct_call_ok); float images
    # that require grad go through the custom op. Both must equal the custom op called explicitly.
    hom = torch.from_numpy(random_homographies(2, (8, 10), (6, 9), seed=5)).float().to(device)
    img = torch.randint(0, 256, (2, 3, 8, 10), dtype=torch.uint8, device=device)
    hinv = torch.linalg.inv(hom.double()).float()
    for out_dtype in (torch.uint8, torch.float32):
        direct = warp_perspective(img, hom, (6, 9), out_dtype=out_dtype)
        via_op = torch.ops.dgbev_warp.warp_perspective_fwd(img, hinv, 6, 9, 0, out_dtype)
        torch.testing.assert_close(direct, via_op, rtol=0, atol=1 if out_dtype == torch.uint8 else 1e-4)
    x = img.float().requires_grad_(True)
    out = warp_perspective(x, hom, (6, 9))
    assert out.grad_fn is not None  # through the custom op: differentiable
    torch.testing.assert_close(out.detach(), torch.ops.dgbev_warp.warp_perspective_fwd(x.detach(), hinv, 6, 9, 0, torch.float32),
                               rtol=0, atol=1e-4)


def test_backward_op_is_adjoint_of_forward(device):
    """<warp(x), g> == <x, warp_bwd(g)> for every x, g: the scatter is the exact transpose of the gather."""
    img, hinv = _op_inputs(device, torch.float64)
    g = torch.randn(2, 3, 4, 7, dtype=torch.float64, device=device)
    for border in (0, 1):
        lhs = (warp_perspective_fwd(img, hinv, 4, 7, border, torch.float64) * g).sum()
        rhs = (img * warp_perspective_bwd(g, hinv, 5, 6, border)).sum()
        torch.testing.assert_close(lhs, rhs)


@pytest.mark.slow
@pytest.mark.parametrize("compile_backend", ["aot_eager", "inductor"])
def test_torch_compile(device, compile_backend):
    hom = torch.from_numpy(random_homographies(2, (8, 10), (6, 9), seed=12)).float().to(device)
    x = torch.rand(2, 3, 8, 10, device=device, requires_grad=True)

    def f(x, hom):
        return warp_perspective(x, hom, (6, 9), "border").square().sum()

    loss = torch.compile(f, backend=compile_backend, fullgraph=True)(x, hom)
    (g,) = torch.autograd.grad(loss, x)
    x2 = x.detach().clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(f(x2, hom), x2)
    torch.testing.assert_close(g, g_ref)


# ----------------------------------------------------------------------------------------------------------------------
# CPU row path (one Warp thread per destination row, row ranges on several threads) vs the per-pixel kernel
# ----------------------------------------------------------------------------------------------------------------------
def _edge_case_hinvs(B, src_hw, dst_hw):
    """[B, 3, 3] float64 destination → source maps: random ones plus a horizon inside the output (w = 0 exactly at
    x = 16), a 0/0 sample point at (16, 0), everything off-image, and sample points exactly on the last column/row."""
    h, w = src_hw
    hinv = list(torch.linalg.inv(torch.from_numpy(random_homographies(B, src_hw, dst_hw, seed=13))))
    hinv.append(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.125, 0.0, -2.0]], dtype=torch.float64))
    hinv.append(torch.tensor([[0.125, 1.0, -2.0], [0.0, 1.0, 1.0], [0.125, 0.0, -2.0]], dtype=torch.float64))
    hinv.append(torch.tensor([[1.0, 0.0, 1e4], [0.0, 1.0, -1e4], [0.0, 0.0, 1.0]], dtype=torch.float64))
    hinv.append(torch.tensor([[1.0, 0.0, w - 10.0], [0.0, 1.0, h - 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64))
    return torch.stack(hinv)


def _per_pixel_kernel(monkeypatch, *args):
    """The custom op with the CPU row path switched off (its per-pixel-kernel fallback)."""
    with monkeypatch.context() as m:
        m.setattr(_op, "_FLAT_LIMIT", 0)
        return warp_perspective_fwd(*args)


@pytest.mark.parametrize("in_dtype,out_dtype", PAIRS, ids=lambda d: str(d).replace("torch.", ""))
def test_cpu_row_path_identical_to_per_pixel_kernel(monkeypatch, in_dtype, out_dtype):
    HO, WO = 12, 36
    rng = np.random.default_rng(14)
    calls = []
    launch_rows = _op._launch_rows
    monkeypatch.setattr(_op, "_launch_rows", lambda *a: calls.append(a[-1]) or launch_rows(*a))
    for C, (H, W) in ((3, (10, 18)), (1, (7, 30)), (4, (9, 9))):
        imgs = to_bchw(rng.integers(0, 256, (2, H, W, C), dtype=np.uint8), in_dtype)
        hinv = _edge_case_hinvs(2, (H, W), (HO, WO)).to(compute_dtype(in_dtype, out_dtype))
        imgs = imgs[torch.arange(len(hinv)) % 2].contiguous()  # [6, C, H, W]
        for border in (0, 1):
            rows = warp_perspective_fwd(imgs, hinv, HO, WO, border, out_dtype)
            pixel = _per_pixel_kernel(monkeypatch, imgs, hinv, HO, WO, border, out_dtype)
            diff = (rows.double() - pixel.double()).abs().max()
            assert torch.equal(rows, pixel), f"C={C} border={border}: max diff {diff}"
            assert pixel.double().abs().sum() > 0
            for parts in (2, 3, 5):  # uneven row ranges, image boundaries inside a range
                split = torch.full_like(rows, 7)
                launch_rows(imgs, hinv, border, split, parts)
                assert torch.equal(split, rows), f"C={C} border={border} parts={parts}"
    assert len(calls) == 6  # the op really took the row path


@pytest.mark.parametrize("in_dtype,out_dtype", PAIRS, ids=lambda d: str(d).replace("torch.", ""))
def test_cpu_row_path_kernel_choice(monkeypatch, in_dtype, out_dtype):
    """On CPU every launch of a warp is the row kernel of its own (image, output) dtype pair."""
    from dgbev_warp.kernels import homography_warp_cpu as kcpu

    used = []
    launch = _op.launch
    monkeypatch.setattr(_op, "launch", lambda kernel, **kw: used.append(kernel) or launch(kernel, **kw))
    imgs = to_bchw(smooth_images(2, 3, 40, 50, seed=17), in_dtype)
    hom = torch.from_numpy(random_homographies(2, (40, 50), (64, 30), seed=18)).to(torch.float64)
    warp_perspective(imgs, hom, (64, 30), out_dtype=out_dtype)
    mine = kcpu.ROW_KERNELS[(str(in_dtype)[6:], str(out_dtype)[6:])]
    used = [u for u in used if u is not _op._k.invert_homographies]  # the homography inverse: one launch of its own
    assert used and all(u is mine for u in used), used
    assert sum(k is mine for k in kcpu.ROW_KERNELS.values()) == 1  # one kernel per pair


def test_cpu_row_path_public_function(monkeypatch):
    """warp_perspective on CPU (row path, split over threads) == the per-pixel kernel, at a size that gets split."""
    B, C, H, W, HO, WO = 2, 3, 60, 90, 70, 40
    imgs = to_bchw(smooth_images(B, C, H, W, seed=15))
    hom = torch.from_numpy(random_homographies(B, (H, W), (HO, WO), seed=16)).float()
    monkeypatch.setattr(_op, "cpu_parts", lambda n_rows: 2)
    rows = warp_perspective(imgs, hom, (HO, WO))
    with monkeypatch.context() as m:
        m.setattr(_op, "_FLAT_LIMIT", 0)
        pixel = warp_perspective(imgs, hom, (HO, WO))
    assert torch.equal(rows, pixel)
    ref = warp_perspective_reference(imgs, hom, (HO, WO))
    assert (rows - ref).abs().max() <= TOLERANCES[torch.float32] * 255


def test_cpu_row_blocks_partition_the_rows():
    """The row blocks dealt over the concurrent launches cover every row exactly once, also with more parts than
    blocks (launches with nothing to do): each split launch of the real kernel == one launch over all rows."""
    from dgbev_warp.kernels import homography_warp_cpu as kcpu

    blk = int(kcpu.ROW_BLOCK)
    rng = np.random.default_rng(19)
    imgs = to_bchw(rng.integers(0, 256, (1, 9, 11, 2), dtype=np.uint8))
    for n_rows in (1, blk - 1, blk, blk + 1, 5 * blk + 3):
        hinv = _op._inverse(torch.from_numpy(random_homographies(1, (9, 11), (n_rows, 7), seed=n_rows))).float()
        whole = torch.full((1, 2, n_rows, 7), -1.0)
        _op._launch_rows(imgs, hinv.contiguous(), 0, whole, 1)
        assert (whole != -1).all()
        for parts in (2, 3, 5, 9):
            assert sum(kcpu.launch_dim(n_rows, p, parts) for p in range(parts)) >= n_rows
            split = torch.full_like(whole, -1.0)
            _op._launch_rows(imgs, hinv.contiguous(), 0, split, parts)
            assert torch.equal(split, whole), (n_rows, parts)


def test_cpu_parts():
    n = torch.get_num_threads()
    assert _op.cpu_parts(1) == 1
    assert _op.cpu_parts(_op._MIN_ROWS_PER_PART * 2 - 1) == 1
    assert _op.cpu_parts(10**6) == n
    assert 1 <= _op.cpu_parts(_op._MIN_ROWS_PER_PART * 2) <= min(n, 2)


def test_cpu_concurrent_calls(monkeypatch):
    """Several Python threads warping at once (each splitting over the shared pool) get their own correct results."""
    monkeypatch.setattr(_op, "cpu_parts", lambda n_rows: 3)
    rng = np.random.default_rng(17)
    jobs = []
    for k in range(4):
        imgs = to_bchw(rng.integers(0, 256, (2, 20, 30, 3), dtype=np.uint8))
        hom = torch.from_numpy(random_homographies(2, (20, 30), (40, 24), seed=18 + k))
        jobs.append((imgs, hom, warp_perspective_reference(imgs, hom, (40, 24), out_dtype=torch.uint8)))
    results = [None] * len(jobs)

    def work(k):
        imgs, hom, _ = jobs[k]
        results[k] = [warp_perspective(imgs, hom, (40, 24), out_dtype=torch.uint8) for _ in range(3)]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for (_, _, ref), outs in zip(jobs, results):
        for out in outs:
            assert (out.int() - ref.int()).abs().max() <= 1


# ----------------------------------------------------------------------------------------------------------------------
# bad input: one check per argument
# ----------------------------------------------------------------------------------------------------------------------
def _good():
    return dict(images=torch.zeros(2, 3, 8, 9, dtype=torch.uint8), homographies=torch.eye(3).repeat(2, 1, 1),
                out_size=(6, 7))


def _singular(a):
    h = a["homographies"].clone()
    h[1] = torch.tensor([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    return h


def _nan(a):
    h = a["homographies"].clone()
    h[0, 0, 2] = float("nan")
    return h


BAD = [
    ("images", lambda a: a["images"][0], ValueError, "images must have shape"),
    ("images", lambda a: a["images"].to(torch.int32), TypeError, "images must have dtype"),
    ("images", lambda a: a["images"].to(torch.bfloat16), TypeError, "images must have dtype"),
    ("images", lambda a: a["images"].permute(0, 1, 3, 2), ValueError, "images must be contiguous"),
    ("images", lambda a: a["images"][:, :, :0], ValueError, "positive height"),
    ("images", lambda a: a["images"].numpy(), TypeError, "images must be a torch.Tensor"),
    ("images", lambda a: a["images"].to("meta"), ValueError, "images must be a cpu or cuda tensor"),
    ("homographies", lambda a: a["homographies"][:1], ValueError, "homographies must have shape"),
    ("homographies", lambda a: a["homographies"][:, :2], ValueError, "homographies must have shape"),
    ("homographies", lambda a: a["homographies"].half(), TypeError, "homographies must have dtype"),
    ("homographies", lambda a: a["homographies"].transpose(1, 2), ValueError, "homographies must be contiguous"),
    ("homographies", _singular, ValueError, r"homographies\[1\] must be invertible"),
    ("homographies", lambda a: torch.zeros(2, 3, 3), ValueError, r"homographies\[0\] must be invertible"),
    ("homographies", _nan, ValueError, r"homographies\[0\] must be finite"),
    ("out_size", lambda a: (0, 7), ValueError, "out_size must be positive"),
    ("out_size", lambda a: (6, -1), ValueError, "out_size must be positive"),
    ("out_size", lambda a: (6,), TypeError, "out_size"),
    ("out_size", lambda a: (6.0, 7), TypeError, "out_size"),
    ("padding", lambda a: "reflect", ValueError, "padding must be one of"),
    ("out_dtype", lambda a: torch.int32, TypeError, "out_dtype"),
    ("out_dtype", lambda a: "float32", TypeError, "out_dtype"),
    ("backend", lambda a: "cv2", ValueError, "backend must be one of"),
]


@pytest.mark.parametrize("arg,make,exc,match", BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_input(arg, make, exc, match):
    args = _good()
    args[arg] = make(args)
    with pytest.raises(exc, match=match):
        warp_perspective(**args)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device type (cuda) to mix devices")
def test_homographies_on_the_cpu_or_the_images_device():
    args = _good()
    args["images"] = args["images"].cuda()
    on_host = warp_perspective(**args)  # CPU homographies with CUDA images: inverted on the host, no device sync
    args["homographies"] = args["homographies"].cuda()
    torch.testing.assert_close(on_host, warp_perspective(**args), rtol=0, atol=0)
    args["images"] = args["images"].cpu()  # CUDA homographies with CPU images: refused
    with pytest.raises(ValueError, match="homographies must be on images' device"):
        warp_perspective(**args)


def test_homography_inverse_kernel_matches_torch_and_flags_bad_matrices(device):
    hom = torch.from_numpy(random_homographies(5, (40, 50), (64, 30), seed=21)).to(device)  # [5, 3, 3]
    hinv = _op._inverse(hom)
    assert hinv.dtype == torch.float64 and hinv.device.type == device.type
    torch.testing.assert_close(hinv, inverse_3x3(hom.double())[0], rtol=1e-12, atol=1e-12)
    eye = torch.eye(3, dtype=torch.float64, device=device).expand(5, 3, 3)
    torch.testing.assert_close(hom.double() @ hinv, eye, rtol=0, atol=1e-9)
    for factor in (1e50, 1e-40, -1e30):  # scaled out of float32's reach: the inverse up to scale, largest |entry| 1
        h = _op._inverse(hom * factor)
        torch.testing.assert_close(h.abs().amax(dim=(1, 2)), torch.ones(5, dtype=torch.float64, device=device))
        prod = hom.double() @ h  # c·I with c of the factor's sign
        assert bool(((prod[:, 0, 0] > 0) == (factor > 0)).all())
        torch.testing.assert_close(prod / prod[:, :1, :1], eye, rtol=0, atol=1e-9)
    for b in range(5):  # any one bad matrix of the batch is caught
        for bad in (torch.zeros(3, 3), torch.full((3, 3), float("nan")), torch.tensor([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]])):
            h = hom.clone()
            h[b] = bad.to(h)
            with pytest.raises(ValueError, match="homographies"):
                _op._inverse(h)
    assert _op._inverse(hom[:0]).shape == (0, 3, 3)


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("factor", [1e50, 1e-40, -3.0])
def test_homography_scale_does_not_matter(device, backend, factor):
    # a homography is defined up to scale: s·H warps like H in float32 too (its inverse no longer under/overflows)
    images = torch.rand(2, 3, 20, 24, device=device)
    hom = torch.from_numpy(random_homographies(2, (20, 24), (16, 18), seed=5)).float()  # [2, 3, 3]
    want = warp_perspective(images, hom, (16, 18), backend=backend)
    assert want.abs().sum() > 0
    got = warp_perspective(images, hom.double() * factor, (16, 18), backend=backend)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_large_translation_is_not_singular(device, backend):
    # entries of 10,000 px next to entries of 1 are a well-conditioned matrix: translating by 10,000 px and back
    images = torch.rand(1, 1, 8, 9, device=device, dtype=torch.float64)
    far = torch.tensor([[1.0, 0, 1e4], [0, 1, -1e4], [0, 0, 1]]).view(1, 3, 3)
    out = warp_perspective(images, far, (8, 9), out_dtype=torch.float64, backend=backend)
    assert out.abs().max() == 0  # the image moved out of view: all padding
    shifted = torch.tensor([[1.0, 0, 1e4], [0, 1, 0], [0, 0, 1]]).view(1, 3, 3)
    out = warp_perspective(images, shifted, (8, 10_010), out_dtype=torch.float64, backend=backend)  # a wide output
    torch.testing.assert_close(out[..., 10_000:10_009], images, rtol=1e-9, atol=1e-9)


def test_backward_under_deterministic_algorithms(device):
    """torch.use_deterministic_algorithms(True): the CPU backward (its adds in one order) runs and repeats bit for
    bit; the CUDA backward (atomic adds) raises as torch's own grid_sample backward does, or warns with warn_only."""
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 20, 24, generator=g).to(device).requires_grad_(True)
    h = torch.eye(3).repeat(2, 1, 1)
    h[:, 0, 0], h[:, 0, 2] = 1.3, -2.5  # an upscale: several destination pixels per source pixel
    up = torch.rand(2, 3, 16, 16, generator=g).to(device)

    def grad():
        return torch.autograd.grad(warp_perspective(img, h.to(device), (16, 16)), img, up)[0]

    was, warn_only = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        torch.use_deterministic_algorithms(True)
        if device.type == "cpu":
            assert torch.equal(grad(), grad())
        else:
            with pytest.raises(RuntimeError, match=r"^warp_perspective's backward on CUDA .* does not have a "
                                                   r"deterministic implementation"):
                grad()
            torch.use_deterministic_algorithms(True, warn_only=True)
            with pytest.warns(UserWarning, match="does not have a deterministic implementation"):
                grad()
        torch.use_deterministic_algorithms(False)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            grad()  # no alert without the setting
    finally:
        torch.use_deterministic_algorithms(was, warn_only=warn_only)
