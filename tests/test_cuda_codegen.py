"""Every CUDA kernel module compiles for Hopper (sm_90) with Warp's bundled NVRTC, also on a machine without a GPU.

CI has no GPU, so without this a CUDA-only code-generation or compile error (a builtin with no CUDA overload, a type
that only the CPU backend accepts) would first show on the GPU machine. This compiles each module ahead of time
(``wp.compile_aot_module(..., arch=90)``) into a temporary folder and checks the CUBIN is there. The CPU-only row
kernel module (``homography_warp_cpu``, native C++) is not a CUDA module and is left out.
"""
import importlib

import pytest
import warp as wp

CUDA_MODULES = ("bev_pool", "frustum", "homography_warp", "raycast")  # dgbev_warp.kernels.<name>
ARCH = 90  # H100 / H200


@pytest.mark.parametrize("name", CUDA_MODULES)
def test_cuda_module_compiles_for_sm90(name, tmp_path):
    wp.init()
    if ARCH not in (wp.get_cuda_supported_archs() or []):
        pytest.skip(f"this Warp build's NVRTC cannot target sm_{ARCH}")
    modname = f"dgbev_warp.kernels.{name}"
    importlib.import_module(modname)
    paths = wp.compile_aot_module(modname, arch=ARCH, module_dir=tmp_path, use_ptx=False)
    assert paths, f"{modname}: no artifact reported"
    for p in paths:
        assert p.suffix == ".cubin" and p.is_file() and p.stat().st_size > 1000, f"{modname}: bad artifact {p}"
