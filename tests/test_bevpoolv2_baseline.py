"""The pooling bench's BEVPoolv2 baseline (``dgbev_warp.bench.bevpoolv2_baseline``) against the torch reference.

On CUDA the nvcc-built kernels run (built on first use, then cached). On the CPU the same per-thread code, compiled by
the host C++ compiler, runs one thread after another: that tests the algorithm, the autograd wrapper (the backward's
re-sort by ``ranks_feat`` on every call, float16/bfloat16 computed in float32) and the argument checks without a
GPU. ``test_cuda_build_compiles_for_sm90`` compiles the CUDA library for the H100 with nvcc wherever nvcc exists.
"""
import ctypes

import pytest
import torch

from dgbev_warp.bench import bevpoolv2_baseline as bp
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_plan_reference

GRID = BEVGrid((-4.0, 4.0, 1.0), (-3.0, 3.0, 1.0), (-2.0, 2.0, 1.0))  # nz=4, ny=6, nx=8
TOL = {torch.float32: 1e-5, torch.float64: 1e-5, torch.float16: 2e-3, torch.bfloat16: 2e-2}


def make_case(device, dtype=torch.float32, shape=(2, 3, 4, 3, 4), C=5):
    """Random depth/feat and the plan of random points, some outside the grid: ``(depth, feat, plan, args)``."""
    B, N, D, fH, fW = shape
    depth = torch.rand(shape, device=device).to(dtype)
    feat = torch.randn(B, N, fH, fW, C, device=device).to(dtype)
    lo = torch.tensor([-4.0, -3.0, -2.0], device=device)
    hi = torch.tensor([4.0, 3.0, 2.0], device=device)
    geom = lo + (hi - lo) * (torch.rand(B, N, D, fH, fW, 3, device=device) * 1.4 - 0.2)
    plan = build_pool_plan(geom, GRID)
    return depth, feat, plan, bp.plan_args(plan, C)


def shuffled_within_cells(args):
    """The same points, still grouped by cell, in a random order inside each cell (as BEVDet's own plans are)."""
    rd, rf, rb, shape5, s, l = args
    perm = torch.randperm(rd.numel(), device=rd.device)
    order = perm[torch.argsort(rb.long()[perm], stable=True)]
    return rd[order].contiguous(), rf[order].contiguous(), rb[order].contiguous(), shape5, s, l


def need_baseline(device: torch.device) -> None:
    if device.type == "cuda":
        reason = bp.unavailable_reason(device)
        if reason:
            pytest.skip(reason)
    elif bp._host_cxx() is None:
        pytest.skip("no host C++ compiler for the CPU build")


@pytest.mark.parametrize("shuffle", [False, True], ids=["plan_order", "shuffled"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64], ids=str)
def test_matches_reference(device, dtype, shuffle):
    need_baseline(device)
    depth, feat, plan, args = make_case(device, dtype)
    if shuffle:
        args = shuffled_within_cells(args)
    depth.requires_grad_(True)
    feat.requires_grad_(True)
    out = bp.bevpoolv2(depth, feat, *args)
    B, Z, Y, X, C = args[3]
    assert out.shape == (B, C, Z, Y, X) and out.dtype == torch.float32 and out.is_contiguous()
    d_ref = depth.detach().float().requires_grad_(True)  # BEVDet computes in float32 from the inputs as given
    f_ref = feat.detach().float().requires_grad_(True)
    ref = bev_pool_plan_reference(d_ref, f_ref, plan)  # [B, Z*C, Y, X], channel z*C + c
    flat = torch.cat(out.unbind(2), 1)
    assert ref.abs().max() > 0.5 and (ref == 0).any()  # cells with points and cells without
    torch.testing.assert_close(flat, ref, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(out)
    gd, gf = torch.autograd.grad(out, (depth, feat), grad)
    gd_ref, gf_ref = torch.autograd.grad(ref, (d_ref, f_ref), torch.cat(grad.unbind(2), 1))
    assert gd.dtype == dtype and gf.dtype == dtype  # float32 gradients, cast back by autograd
    assert (gd_ref == 0).any() and gd_ref.abs().max() > 0.1  # depth entries outside the grid get none
    tol = TOL[dtype]
    torch.testing.assert_close(gd.float(), gd_ref, rtol=tol, atol=tol)
    torch.testing.assert_close(gf.float(), gf_ref, rtol=tol, atol=tol)


def test_empty_plan(device):
    need_baseline(device)
    depth, feat, plan, args = make_case(device)
    empty = torch.zeros(0, dtype=torch.int32, device=device)
    args = (empty, empty, empty, args[3], empty, empty)
    depth.requires_grad_(True)
    out = bp.bevpoolv2(depth, feat, *args)
    assert out.shape == (2, 5, 4, 6, 8) and not out.any()
    (gd,) = torch.autograd.grad(out, (depth,), torch.ones_like(out))
    assert not gd.any()


def test_argument_errors():
    depth, feat, _, args = make_case("cpu")
    rd, rf, rb, shape5, s, l = args

    def call(**kw):
        a = dict(depth=depth, feat=feat, ranks_depth=rd, ranks_feat=rf, ranks_bev=rb, bev_feat_shape=shape5,
                 interval_starts=s, interval_lengths=l)
        a.update(kw)
        return bp.bevpoolv2(**a)

    cases = [
        (TypeError, "depth must be a torch.Tensor", dict(depth=depth.numpy())),
        (TypeError, "feat must be a floating-point", dict(feat=feat.int())),
        (TypeError, "bev_feat_shape must be 5 ints", dict(bev_feat_shape=(2, 4, 6, 8, 5.0))),
        (ValueError, "bev_feat_shape must be 5 positive", dict(bev_feat_shape=(2, 4, 6, 8))),
        (ValueError, "bev_feat_shape must be 5 positive", dict(bev_feat_shape=(2, 4, 6, True, 5))),
        (ValueError, "feat's last dimension must be C=6", dict(bev_feat_shape=(2, 4, 6, 8, 6))),
        (TypeError, "ranks_depth must be int32", dict(ranks_depth=rd.long())),
        (ValueError, "ranks_feat must be 1-D", dict(ranks_feat=rf[None])),
        (ValueError, "ranks_bev must be contiguous", dict(ranks_bev=torch.stack((rb, rb), 1)[:, 0])),
        (TypeError, "interval_starts must be a torch.Tensor", dict(interval_starts=s.tolist())),
        (ValueError, "must have one length", dict(ranks_feat=rf[:-1])),
        (ValueError, "interval_lengths must have interval_starts' length", dict(interval_lengths=l[:-1])),
        (ValueError, "bev_feat_shape: .* int32", dict(bev_feat_shape=(2, 4, 6, 2**26, 5))),
    ]
    for exc, msg, kw in cases:
        with pytest.raises(exc, match=msg):
            call(**kw)


def test_source_holds_both_builds():
    src = bp.SOURCE
    for name in ("__global__ void bevpoolv2_fwd_kernel", "__global__ void bevpoolv2_bwd_kernel",
                 "int bevpoolv2_forward_cuda", "int bevpoolv2_backward_cuda", "int bevpoolv2_forward_host",
                 "int bevpoolv2_backward_host", "bp_fwd_thread(", "bp_bwd_thread("):
        assert name in src, name
    # the kernels and their launches are nvcc-only; the per-thread code and the host loops compile everywhere
    assert src.index("#if defined(__CUDACC__)\n__global__") > src.index("int bevpoolv2_backward_host")


@pytest.mark.slow
def test_cuda_build_compiles_for_sm90(tmp_path):
    """nvcc builds the library for sm_90 (no GPU needed); its host loops agree with the reference, and without a CUDA
    device its launch reports an error code instead of crashing."""
    if bp.find_nvcc() is None:
        pytest.skip("nvcc not found")
    lib_path = bp.build("cuda", arch=90, out_dir=tmp_path)
    lib = ctypes.CDLL(str(lib_path))
    assert lib.bevpoolv2_has_cuda() == 1
    depth, feat, plan, args = make_case("cpu")
    rd, rf, rb, shape5, s, l = args
    out = torch.zeros(shape5)
    ptrs = [t.data_ptr() for t in (depth, feat, rd, rf, rb, s, l, out)]
    lib.bevpoolv2_forward_host.argtypes = bp._FWD_ARGS
    assert lib.bevpoolv2_forward_host(shape5[-1], s.shape[0], *ptrs) == 0
    ref = bev_pool_plan_reference(depth, feat, plan)
    torch.testing.assert_close(torch.cat(out.permute(0, 4, 1, 2, 3).unbind(2), 1), ref, rtol=1e-5, atol=1e-5)
    if not torch.cuda.is_available():
        fwd = lib.bevpoolv2_forward_cuda
        fwd.argtypes = bp._FWD_ARGS + [ctypes.c_void_p]
        code = fwd(shape5[-1], s.shape[0], *ptrs, None)
        assert code != 0
        lib.bevpoolv2_error_string.restype = ctypes.c_char_p
        assert lib.bevpoolv2_error_string(code)
