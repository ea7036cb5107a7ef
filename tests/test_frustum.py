"""Frustum geometry (Warp op): vs the torch reference, an independent NumPy round-trip projection, gradients,
gradcheck, opcheck, torch.compile and argument validation."""
import math

import numpy as np
import pytest
import torch

from dgbev_warp.ops.frustum import frustum_lift, frustum_lift_backward, frustum_points
from dgbev_warp.reference.frustum import frustum_points_reference

# One table of tolerances: (rtol, atol) for the geometry (metres, up to ~60 m) and for gradients.
TOLERANCES = {
    torch.float32: {"rtol": 1e-5, "atol": 5e-4},
    torch.float64: {"rtol": 1e-11, "atol": 1e-9},
}


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3] rotation (float64)."""
    theta = axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [..., 1]
    k = axis_angle / theta
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    kmat = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*k.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=k.dtype).expand_as(kmat)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return eye + s * kmat + (1 - c) * kmat @ kmat


def random_cameras(B, N, dtype=torch.float64, device="cpu", seed=0):
    """Random, different-per-sample cameras: K [B,N,3,3], s2e [B,N,4,4], img_aug [B,N,3,3], bev_aug [B,4,4], scale [B,N]."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    K = torch.zeros(B, N, 3, 3, dtype=torch.float64)
    K[..., 0, 0] = 400 + 900 * u(B, N)
    K[..., 1, 1] = K[..., 0, 0] * (0.95 + 0.1 * u(B, N))
    K[..., 0, 2] = 700 + 200 * u(B, N)
    K[..., 1, 2] = 400 + 100 * u(B, N)
    K[..., 0, 1] = 2 * (u(B, N) - 0.5)  # a little skew
    K[..., 2, 2] = 1
    # camera -> ego: OpenCV camera looking along ego +x, yawed around, plus a small random tilt; offset from the origin
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    yaw = 2 * math.pi * u(B, N)
    rz = _rotation(torch.stack([torch.zeros_like(yaw), torch.zeros_like(yaw), yaw], -1))
    tilt = _rotation(0.1 * (u(B, N, 3) - 0.5))
    s2e = torch.eye(4, dtype=torch.float64).repeat(B, N, 1, 1)
    s2e[..., :3, :3] = rz @ tilt @ base
    s2e[..., :3, 3] = torch.stack([2 * u(B, N) - 1, 2 * u(B, N) - 1, 1.5 + 0.3 * u(B, N)], -1)
    # img_aug: resize, crop, optional flip, rotation about the centre, mild perspective
    scale = 0.3 + 0.4 * u(B, N)
    ang = 0.2 * (u(B, N) - 0.5)
    flip = torch.where(u(B, N) < 0.5, -1.0, 1.0).to(torch.float64)
    A = torch.zeros(B, N, 3, 3, dtype=torch.float64)
    A[..., 0, 0] = flip * scale * torch.cos(ang)
    A[..., 0, 1] = -scale * torch.sin(ang)
    A[..., 1, 0] = flip * scale * torch.sin(ang)
    A[..., 1, 1] = scale * torch.cos(ang)
    A[..., 0, 2] = torch.where(flip < 0, 704.0, 0.0) - 40 * u(B, N)
    A[..., 1, 2] = -60 * u(B, N)
    A[..., 2, 0] = 4e-5 * (u(B, N) - 0.5)
    A[..., 2, 1] = 4e-5 * (u(B, N) - 0.5)
    A[..., 2, 2] = 1
    # bev_aug: rotation about z, scaling, optional flip of y, translation
    bev = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    by = 0.8 * (u(B) - 0.5)
    bev[:, :3, :3] = _rotation(torch.stack([torch.zeros_like(by), torch.zeros_like(by), by], -1)) * (0.9 + 0.2 * u(B))[:, None, None]
    bev[:, 1, :] *= torch.where(u(B) < 0.5, -1.0, 1.0).to(torch.float64)[:, None]
    bev[:, :3, 3] = u(B, 3) - 0.5
    depth_scale = 0.5 + u(B, N)
    cast = lambda t: t.to(dtype=dtype, device=device).contiguous()  # noqa: E731
    return cast(K), cast(s2e), cast(A), cast(bev), cast(depth_scale)


def bins(D, dtype=torch.float64, device="cpu"):
    return (2.0 + 0.5 * torch.arange(D, dtype=torch.float64)).to(dtype=dtype, device=device)


SHAPES = [  # B, N, D, fH, fW, stride
    (1, 1, 2, 3, 4, 16),
    (2, 3, 5, 4, 7, 8),
    (3, 2, 1, 1, 1, 32),
    (1, 6, 7, 2, 11, 4),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("with_scale", [False, True])
def test_matches_reference(device, dtype, shape, with_scale):
    B, N, D, fH, fW, stride = shape
    K, E, A, bev, scale = random_cameras(B, N, dtype, device, seed=B * 100 + D)
    scale = scale if with_scale else None
    out = frustum_points(K, E, A, bev, (fH, fW), stride, bins(D, dtype, device), scale)
    assert out.shape == (B, N, D, fH, fW, 3) and out.dtype == dtype and out.device.type == device.type
    # the reference in float64 is the ground truth for both dtypes
    ref = frustum_points_reference(*(t.double() for t in (K, E, A, bev)), (fH, fW), stride, bins(D, torch.float64, device),
                                   None if scale is None else scale.double())
    torch.testing.assert_close(out.double(), ref, **TOLERANCES[dtype])
    torch.testing.assert_close(frustum_points(K, E, A, bev, (fH, fW), stride, bins(D, dtype, device), scale, backend="torch"),
                               out, **TOLERANCES[dtype])


def test_numpy_round_trip_projection(device):
    """Lift with the op, then project back in NumPy with K, s2e⁻¹, bev_aug⁻¹ and img_aug: every point must land on its
    cell's pixel centre with camera z equal to bin·scale (B=2, different cameras per sample)."""
    B, N, D, fH, fW, stride = 2, 3, 4, 3, 5, 16
    K, E, A, bev, scale = random_cameras(B, N, torch.float64, device, seed=7)
    d_bins = bins(D, torch.float64, device)
    out = frustum_points(K, E, A, bev, (fH, fW), stride, d_bins, scale).cpu().numpy()  # [B,N,D,fH,fW,3]
    K, E, A, bev, scale, d_bins = (t.cpu().numpy() for t in (K, E, A, bev, scale, d_bins))
    assert not np.allclose(E[0], E[1]) and not np.allclose(K[0], K[1])
    for b in range(B):
        for n in range(N):
            pts = out[b, n].reshape(-1, 3)  # [D*fH*fW, 3]
            ego = (np.linalg.inv(bev[b]) @ np.c_[pts, np.ones(len(pts))].T)[:3]  # [3, P]
            cam = (np.linalg.inv(E[b, n]) @ np.r_[ego, np.ones((1, ego.shape[1]))])[:3]
            pix = K[b, n] @ cam
            pix = pix / pix[2]
            pin = A[b, n] @ pix
            pin = (pin / pin[2])[:2].T.reshape(D, fH, fW, 2)
            z = cam[2].reshape(D, fH, fW)
            i, j = np.meshgrid(np.arange(fH), np.arange(fW), indexing="ij")
            want_u = (j + 0.5) * stride - 0.5
            want_v = (i + 0.5) * stride - 0.5
            np.testing.assert_allclose(pin[..., 0], np.broadcast_to(want_u, (D, fH, fW)), atol=1e-7)
            np.testing.assert_allclose(pin[..., 1], np.broadcast_to(want_v, (D, fH, fW)), atol=1e-7)
            np.testing.assert_allclose(z, np.broadcast_to((d_bins * scale[b, n])[:, None, None], z.shape), rtol=1e-10)


def test_depth_scale_is_bin_times_scale(device):
    B, N, D = 2, 2, 3
    K, E, A, bev, scale = random_cameras(B, N, torch.float64, device, seed=3)
    scale[1, 0] = 2.5
    with_scale = frustum_points(K, E, A, bev, (2, 3), 8, bins(D, torch.float64, device), scale)
    scaled_bins = frustum_points(K, E, A, bev, (2, 3), 8, bins(D, torch.float64, device) * 2.5)
    torch.testing.assert_close(with_scale[1, 0], scaled_bins[1, 0])
    assert not torch.allclose(with_scale[0, 0], scaled_bins[0, 0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_match_reference(device, dtype):
    B, N, D, fH, fW, stride = 2, 2, 3, 2, 3, 16
    cams = random_cameras(B, N, dtype, device, seed=11)
    grad_out = torch.randn(B, N, D, fH, fW, 3, dtype=dtype, device=device)
    grads = []
    for backend in ("warp", "torch"):
        leaves = [t.clone().requires_grad_(True) for t in cams] + [bins(D, dtype, device).requires_grad_(True)]
        K, E, A, bev, scale, db = leaves
        out = frustum_points(K, E, A, bev, (fH, fW), stride, db, scale, backend=backend)
        out.backward(grad_out)
        grads.append([t.grad for t in leaves])
    tol = {torch.float32: {"rtol": 2e-4, "atol": 2e-3}, torch.float64: TOLERANCES[torch.float64]}[dtype]
    for name, g_warp, g_ref in zip(["intrinsics", "sensor2ego", "img_aug", "bev_aug", "depth_scale", "depth_bins"], *grads):
        assert g_warp is not None, name
        scale_ = g_ref.abs().max().clamp_min(1)
        torch.testing.assert_close(g_warp / scale_, g_ref / scale_, **tol, msg=lambda m: f"{name}: {m}")


def test_gradcheck_public_function(device):
    B, N, D, fH, fW, stride = 1, 2, 2, 2, 2, 16
    K, E, A, bev, scale = random_cameras(B, N, torch.float64, device, seed=5)
    K = K / 100  # keep the numeric Jacobian well conditioned
    A = A.clone()
    A[..., 2, :2] = 0  # (affine img_aug: perspective terms of 1e-5 make finite differences noisy)
    leaves = [t.clone().requires_grad_(True) for t in (K, E, A, bev, scale)] + [bins(D, torch.float64, device).requires_grad_(True)]

    def f(K, E, A, bev, scale, db):
        return frustum_points(K, E, A, bev, (fH, fW), stride, db, scale)

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-5, rtol=1e-4)


def _lift_inputs(device, dtype=torch.float64, requires_grad=False):
    g = torch.Generator().manual_seed(1)
    rays = torch.randn(2, 3, 2, 4, 3, generator=g, dtype=dtype).to(device)  # [B,N,fH,fW,3]
    depth = (1 + torch.rand(2, 3, 5, generator=g, dtype=dtype)).to(device)  # [B,N,D]
    mat = torch.randn(2, 3, 3, 4, generator=g, dtype=dtype).to(device)  # [B,N,3,4]
    return [t.requires_grad_(requires_grad) for t in (rays, depth, mat)]


def test_gradcheck_custom_op(device):
    assert torch.autograd.gradcheck(frustum_lift, _lift_inputs(device, requires_grad=True))


def test_opcheck_forward_and_backward(device):
    for rg in (False, True):
        torch.library.opcheck(torch.ops.dgbev_warp.frustum_lift.default, _lift_inputs(device, requires_grad=rg))
    rays, depth, mat = _lift_inputs(device)
    grad = torch.randn(2, 3, 5, 2, 4, 3, dtype=torch.float64, device=device)
    torch.library.opcheck(torch.ops.dgbev_warp.frustum_lift_backward.default, (grad, rays, depth, mat))


def test_backward_is_deterministic(device):
    rays, depth, mat = _lift_inputs(device, torch.float32)
    grad = torch.randn(2, 3, 5, 2, 4, 3, device=device)
    a = frustum_lift_backward(grad, rays, depth, mat)
    b = frustum_lift_backward(grad, rays, depth, mat)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


@pytest.mark.slow
@pytest.mark.parametrize("compile_backend", ["aot_eager", "inductor"])
def test_torch_compile(device, compile_backend):
    B, N, D = 1, 2, 3
    K, E, A, bev, scale = random_cameras(B, N, torch.float32, device, seed=2)
    db = bins(D, torch.float32, device)
    E = E.clone().requires_grad_(True)

    def f(K, E, A, bev, db, scale):
        return frustum_points(K, E, A, bev, (2, 3), 16, db, scale).square().sum()

    compiled = torch.compile(f, backend=compile_backend, fullgraph=True)
    loss = compiled(K, E, A, bev, db, scale)
    (g,) = torch.autograd.grad(loss, E)
    E2 = E.detach().clone().requires_grad_(True)
    loss_ref = f(K, E2, A, bev, db, scale)
    (g_ref,) = torch.autograd.grad(loss_ref, E2)
    torch.testing.assert_close(loss, loss_ref, rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-2)


# ----------------------------------------------------------------------------------------------------------------------
# bad input: one check per argument
# ----------------------------------------------------------------------------------------------------------------------
def _good(device):
    K, E, A, bev, scale = random_cameras(2, 3, torch.float32, device, seed=9)
    return dict(intrinsics=K, sensor2ego=E, img_aug=A, bev_aug=bev, feat_size=(2, 3), stride=8,
                depth_bins=bins(4, torch.float32, device), depth_scale=scale)


BAD = [
    ("intrinsics", lambda a: a["intrinsics"][:, :, :2], ValueError, "intrinsics"),
    ("intrinsics", lambda a: a["intrinsics"].double(), TypeError, "sensor2ego has dtype float32 but intrinsics has float64"),
    ("intrinsics", lambda a: a["intrinsics"].half(), TypeError, "intrinsics"),
    ("intrinsics", lambda a: a["intrinsics"].numpy() if a["intrinsics"].device.type == "cpu" else [1], TypeError, "intrinsics"),
    ("intrinsics", lambda a: a["intrinsics"].transpose(-1, -2), ValueError, "contiguous"),
    ("intrinsics", lambda a: torch.zeros_like(a["intrinsics"]), ValueError, "invertible"),
    ("sensor2ego", lambda a: a["sensor2ego"][:1], ValueError, "sensor2ego"),
    ("sensor2ego", lambda a: a["sensor2ego"][:, :, :3], ValueError, "sensor2ego"),
    ("sensor2ego", lambda a: a["sensor2ego"].double(), TypeError, "sensor2ego"),
    ("sensor2ego", lambda a: a["sensor2ego"].transpose(-1, -2), ValueError, "contiguous"),
    ("img_aug", lambda a: a["img_aug"][:, :2], ValueError, "img_aug"),
    ("img_aug", lambda a: a["img_aug"].to(torch.int64), TypeError, "img_aug"),
    ("img_aug", lambda a: torch.zeros_like(a["img_aug"]), ValueError, "img_aug must be invertible"),
    # finite entries whose inverse is not finite in float32 (det and adjugate overflow): named, not NaN geometry
    ("intrinsics", lambda a: a["intrinsics"] * torch.tensor([1e20, 1e20, 1.0]).view(3, 1),
     ValueError, r"intrinsics must be invertible with a finite inverse in float32.*\[0, 0\]"),
    ("img_aug", lambda a: a["img_aug"] * torch.tensor([1e20, 1e20, 1.0]).view(3, 1),
     ValueError, r"img_aug must be invertible with a finite inverse in float32"),
    ("bev_aug", lambda a: a["bev_aug"][:, None], ValueError, "bev_aug"),
    ("bev_aug", lambda a: a["bev_aug"][:1], ValueError, "bev_aug"),
    ("bev_aug", lambda a: a["bev_aug"].double(), TypeError, "bev_aug"),
    ("feat_size", lambda a: (0, 3), ValueError, "feat_size"),
    ("feat_size", lambda a: (2,), TypeError, "feat_size"),
    ("feat_size", lambda a: (2.0, 3), TypeError, "feat_size"),
    ("stride", lambda a: 0, ValueError, "stride"),
    ("stride", lambda a: 8.0, TypeError, "stride"),
    ("depth_bins", lambda a: a["depth_bins"][None], ValueError, "depth_bins"),
    ("depth_bins", lambda a: a["depth_bins"][:0], ValueError, "depth_bins"),
    ("depth_bins", lambda a: a["depth_bins"].double(), TypeError, "depth_bins"),
    ("depth_bins", lambda a: a["depth_bins"].repeat(2)[::2], ValueError, "contiguous"),
    ("depth_scale", lambda a: a["depth_scale"][:, :2], ValueError, "depth_scale"),
    ("depth_scale", lambda a: a["depth_scale"].double(), TypeError, "depth_scale"),
    ("depth_scale", lambda a: a["depth_scale"].t().contiguous().t(), ValueError, "contiguous"),
    ("backend", lambda a: "cuda", ValueError, "backend"),
]


@pytest.mark.parametrize("arg,make,exc,match", BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_input(arg, make, exc, match):
    args = _good(torch.device("cpu"))
    backend = "warp"
    if arg == "backend":
        backend = make(args)
    else:
        args[arg] = make(args)
    with pytest.raises(exc, match=match):
        frustum_points(**args, backend=backend)


# one entry of each tensor input made non-finite: [B=2, N=3, ...] cameras, [D=4] bins, [B, N] scales
NON_FINITE = [("intrinsics", (1, 2, 0, 0)), ("intrinsics", (0, 1, 0, 2)), ("sensor2ego", (1, 0, 2, 3)),
              ("sensor2ego", (0, 2, 0, 1)), ("img_aug", (0, 0, 1, 1)), ("img_aug", (1, 1, 0, 2)),
              ("bev_aug", (1, 0, 3)), ("bev_aug", (0, 2, 2)), ("depth_bins", (2,)), ("depth_scale", (1, 1))]


@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan")], ids=["inf", "-inf", "nan"])
@pytest.mark.parametrize("arg,index", NON_FINITE, ids=[f"{a}{list(i)}" for a, i in NON_FINITE])
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_non_finite_input_rejected(device, backend, arg, index, value):
    args = _good(device)
    t = args[arg].clone()
    t[index] = value
    args[arg] = t
    with pytest.raises(ValueError, match=f"^{arg} must be finite"):
        frustum_points(**args, backend=backend)
    assert torch.isfinite(frustum_points(**_good(device), backend=backend)).all()  # the same call, finite: fine


def test_custom_op_checks_dtypes_and_shapes():
    # the custom op indexes depth and mat with the sizes of rays: mixed dtypes and disagreeing shapes are refused
    rays, depth, mat = torch.rand(1, 2, 2, 3, 3), torch.rand(1, 2, 4), torch.rand(1, 2, 3, 4)
    with pytest.raises(TypeError, match="frustum_lift: depth has dtype float64 but rays has float32"):
        frustum_lift(rays, depth.double(), mat)
    with pytest.raises(TypeError, match="frustum_lift: mat has dtype float64"):
        frustum_lift(rays, depth, mat.double())
    with pytest.raises(ValueError, match=r"depth must have shape \[B, N, D\] with N=2"):
        frustum_lift(rays, depth[:, :1], mat)
    with pytest.raises(ValueError, match=r"mat must have shape \[B, N, 3, 4\]"):
        frustum_lift(rays, depth, mat[..., :3])
    with pytest.raises(ValueError, match=r"grad must have shape \[B, N, D, fH, fW, 3\] with D=4"):
        frustum_lift_backward(torch.rand(1, 2, 3, 2, 3, 3), rays, depth, mat)
    with pytest.raises(ValueError, match=r"^rays must have shape \[B, N, fH, fW, 3\], got \[1, 2, 2, 3, 2\]"):
        frustum_lift(rays[..., :2], depth, mat)
    with pytest.raises(TypeError, match=r"^rays must have dtype in \(float32, float64\), got int32"):
        frustum_lift(rays.int(), depth, mat)
    assert frustum_lift(rays, depth, mat).shape == (1, 2, 4, 2, 3, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device type (cuda) to mix devices")
def test_bad_input_device_mismatch():
    args = _good(torch.device("cuda"))
    args["sensor2ego"] = args["sensor2ego"].cpu()
    with pytest.raises(ValueError, match="sensor2ego must be on device"):
        frustum_points(**args)


def test_bad_input_meta_device():
    args = _good(torch.device("cpu"))
    args = {k: (v.to("meta") if isinstance(v, torch.Tensor) else v) for k, v in args.items()}
    with pytest.raises(ValueError, match="intrinsics must be a cpu or cuda tensor"):
        frustum_points(**args)
