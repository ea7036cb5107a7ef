"""BEVPoolv2 (BEVDet's BEV pooling op, Huang & Huang 2022) as a benchmark baseline: its CUDA algorithm, written here,
built at run time with ``nvcc`` and called through ``ctypes``.

What the baseline runs, per call (as BEVDet's ``bev_pool_v2`` / ``QuickCumsumCuda``):

* forward: ``depth`` and ``feat`` made contiguous float32 (``.float()``: float16/bfloat16 inputs are converted and
  the result is float32, as in BEVDet), a zeroed ``[B, Z, Y, X, C]`` output, then one thread per (interval,
  channel) summing ``depth[ranks_depth[p]] * feat[ranks_feat[p], c]`` over the points ``p`` of its interval (a run
  of equal ``ranks_bev`` in the cell-sorted point list) and writing the sum to the interval's cell; finally
  ``permute(0, 4, 1, 2, 3).contiguous()`` to ``[B, C, Z, Y, X]``.
* backward (BEVDet's ``QuickCumsumCuda.backward`` with its ``bev_pool_v2_backward_opt`` kernel): the points
  re-sorted by ``ranks_feat`` on every call (``argsort``), the intervals of equal ``ranks_feat`` found with
  ``torch.where`` (a host read of their count), zeroed gradients, then one thread per (feature interval, channel):
  for each of the interval's points this channel's term of the depth gradient, added with ``atomicAdd`` (so the
  depth gradient is not bitwise reproducible), and this channel's sum of the feature-row gradient.

The same per-thread code (``bp_fwd_thread`` / ``bp_bwd_thread`` in :data:`SOURCE`) is compiled twice: by ``nvcc``
into ``__global__`` kernels launched on torch's current CUDA stream (CUDA tensors; CUDA-graph capturable for the
forward), and by the host C++ compiler into loops over the thread indices (CPU tensors, one thread after another),
which is how the algorithm and this wrapper are tested on machines without a GPU. The CPU build is for tests only:
it is not a CPU implementation worth timing.

No ``ninja``, no torch headers: the library is plain C/CUDA with an ``extern "C"`` API taking raw pointers, so it
builds wherever ``nvcc`` (or ``c++``) runs. Builds are cached by source and command under ``$DGBEV_BUILD_DIR``
(default ``~/.cache/dgbev_warp/build``). ``$NVCC`` picks the compiler, else ``$CUDA_HOME/bin/nvcc``, ``nvcc`` on
``PATH`` or ``/usr/local/cuda/bin/nvcc``.

Index arrays are not range-checked (as in BEVDet, whose op reads them unchecked): pass the arrays of a valid plan,
e.g. :func:`plan_args` of a :class:`~dgbev_warp.ops.pool_plan.PoolPlan` from ``build_pool_plan``.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import operator
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from dgbev_warp.ops.bev_pool_v2 import check_lengths  # the op's own length and index checks
from dgbev_warp.ops.validate import check_index_array

__all__ = ["SOURCE", "bevpoolv2", "plan_args", "unavailable_reason", "load_library", "find_nvcc", "nvcc_version",
           "BuildError"]

_INT32_MAX = 2**31 - 1
_BLOCK = 256  # threads per block, as BEVDet

SOURCE = r"""
// BEVPoolv2: one thread per (interval, channel) forward and backward (float32).
#include <stdint.h>

#ifndef BP_BLOCK
#define BP_BLOCK 256
#endif

#if defined(__CUDACC__)
#include <cuda_runtime.h>
#define BP_HD __host__ __device__
#else
#define BP_HD
#endif

// Forward of thread idx = interval * c + channel: the interval's sum of depth x feature into its cell.
BP_HD static inline void bp_fwd_thread(long long idx, int c, int n_intervals, const float* depth, const float* feat,
                                       const int* ranks_depth, const int* ranks_feat, const int* ranks_bev,
                                       const int* interval_starts, const int* interval_lengths, float* out) {
  const int interval = (int)(idx / c);
  const int ch = (int)(idx % c);
  if (interval >= n_intervals) return;
  const int start = interval_starts[interval];
  const int length = interval_lengths[interval];
  float sum = 0.0f;
  for (int i = 0; i < length; ++i) {
    sum += feat[ranks_feat[start + i] * c + ch] * depth[ranks_depth[start + i]];
  }
  out[ranks_bev[start] * c + ch] = sum;
}

#if defined(__CUDA_ARCH__)
#define BP_ATOMIC_ADD(p, v) atomicAdd((p), (v))
#else
#define BP_ATOMIC_ADD(p, v) (*(p) += (v))
#endif

// Backward of thread idx = feature interval * c + channel (BEVDet's bev_pool_grad_kernel_opt algorithm; points
// sorted by ranks_feat): for each point of the interval, this channel's term of the depth gradient added atomically
// (the c threads of a point add into one entry), and this channel of the interval's feature-row gradient summed.
BP_HD static inline void bp_bwd_thread(long long idx, int c, int n_intervals, const float* out_grad,
                                       const float* depth, const float* feat, const int* ranks_depth,
                                       const int* ranks_feat, const int* ranks_bev, const int* interval_starts,
                                       const int* interval_lengths, float* depth_grad, float* feat_grad) {
  const int interval = (int)(idx / c);
  const int ch = (int)(idx % c);
  if (interval >= n_intervals) return;
  const int start = interval_starts[interval];
  const int length = interval_lengths[interval];
  float sum = 0.0f;
  for (int i = 0; i < length; ++i) {
    const float g = out_grad[ranks_bev[start + i] * c + ch];
    BP_ATOMIC_ADD(depth_grad + ranks_depth[start + i], g * feat[ranks_feat[start + i] * c + ch]);
    sum += g * depth[ranks_depth[start + i]];
  }
  feat_grad[ranks_feat[start] * c + ch] = sum;
}

extern "C" {

// The same threads one after another on the host (CPU pointers): for tests without a GPU.
int bevpoolv2_forward_host(int c, int n_intervals, const float* depth, const float* feat, const int* ranks_depth,
                           const int* ranks_feat, const int* ranks_bev, const int* interval_starts,
                           const int* interval_lengths, float* out) {
  const long long n = (long long)n_intervals * c;
  for (long long idx = 0; idx < n; ++idx)
    bp_fwd_thread(idx, c, n_intervals, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts,
                  interval_lengths, out);
  return 0;
}

int bevpoolv2_backward_host(int c, int n_intervals, const float* out_grad, const float* depth, const float* feat,
                            const int* ranks_depth, const int* ranks_feat, const int* ranks_bev,
                            const int* interval_starts, const int* interval_lengths, float* depth_grad,
                            float* feat_grad) {
  const long long n = (long long)n_intervals * c;
  for (long long idx = 0; idx < n; ++idx)
    bp_bwd_thread(idx, c, n_intervals, out_grad, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts,
                  interval_lengths, depth_grad, feat_grad);
  return 0;
}

int bevpoolv2_has_cuda(void) {
#if defined(__CUDACC__)
  return 1;
#else
  return 0;
#endif
}

}  // extern "C"

#if defined(__CUDACC__)
__global__ void bevpoolv2_fwd_kernel(int c, int n_intervals, const float* __restrict__ depth,
                                     const float* __restrict__ feat, const int* __restrict__ ranks_depth,
                                     const int* __restrict__ ranks_feat, const int* __restrict__ ranks_bev,
                                     const int* __restrict__ interval_starts,
                                     const int* __restrict__ interval_lengths, float* __restrict__ out) {
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  bp_fwd_thread(idx, c, n_intervals, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts,
                interval_lengths, out);
}

__global__ void bevpoolv2_bwd_kernel(int c, int n_intervals, const float* __restrict__ out_grad,
                                     const float* __restrict__ depth, const float* __restrict__ feat,
                                     const int* __restrict__ ranks_depth, const int* __restrict__ ranks_feat,
                                     const int* __restrict__ ranks_bev, const int* __restrict__ interval_starts,
                                     const int* __restrict__ interval_lengths, float* __restrict__ depth_grad,
                                     float* __restrict__ feat_grad) {
  const long long idx = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  bp_bwd_thread(idx, c, n_intervals, out_grad, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts,
                interval_lengths, depth_grad, feat_grad);
}

extern "C" {

// Launches on `stream` (torch's current stream); returns the cudaError_t of the launch (0: none).
int bevpoolv2_forward_cuda(int c, int n_intervals, const float* depth, const float* feat, const int* ranks_depth,
                           const int* ranks_feat, const int* ranks_bev, const int* interval_starts,
                           const int* interval_lengths, float* out, void* stream) {
  const long long n = (long long)n_intervals * c;
  if (n == 0) return 0;
  const unsigned int blocks = (unsigned int)((n + BP_BLOCK - 1) / BP_BLOCK);
  bevpoolv2_fwd_kernel<<<blocks, BP_BLOCK, 0, (cudaStream_t)stream>>>(
      c, n_intervals, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, out);
  return (int)cudaGetLastError();
}

int bevpoolv2_backward_cuda(int c, int n_intervals, const float* out_grad, const float* depth, const float* feat,
                            const int* ranks_depth, const int* ranks_feat, const int* ranks_bev,
                            const int* interval_starts, const int* interval_lengths, float* depth_grad,
                            float* feat_grad, void* stream) {
  const long long n = (long long)n_intervals * c;
  if (n == 0) return 0;
  const unsigned int blocks = (unsigned int)((n + BP_BLOCK - 1) / BP_BLOCK);
  bevpoolv2_bwd_kernel<<<blocks, BP_BLOCK, 0, (cudaStream_t)stream>>>(
      c, n_intervals, out_grad, depth, feat, ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths,
      depth_grad, feat_grad);
  return (int)cudaGetLastError();
}

const char* bevpoolv2_error_string(int code) { return cudaGetErrorString((cudaError_t)code); }

}  // extern "C"
#endif
"""


class BuildError(RuntimeError):
    """The baseline library could not be built (the compiler's command and the tail of its output)."""


def find_nvcc() -> str | None:
    """``$NVCC``, ``$CUDA_HOME/bin/nvcc`` (or ``$CUDA_PATH``), ``nvcc`` on ``PATH``, ``/usr/local/cuda/bin/nvcc``: the
    first that exists, else None."""
    candidates = [os.environ.get("NVCC")]
    for var in ("CUDA_HOME", "CUDA_PATH"):
        if os.environ.get(var):
            candidates.append(os.path.join(os.environ[var], "bin", "nvcc"))
    candidates += [shutil.which("nvcc"), "/usr/local/cuda/bin/nvcc"]
    for c in candidates:
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


def nvcc_version() -> str | None:
    """``"<path>: Cuda compilation tools, release X.Y, VX.Y.Z"`` of :func:`find_nvcc`, or None."""
    nvcc = find_nvcc()
    if nvcc is None:
        return None
    try:
        text = subprocess.run([nvcc, "--version"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    release = [line.strip() for line in text.splitlines() if "release" in line]
    return f"{nvcc}: {release[-1] if release else text.strip()[-80:]}"


def _host_cxx() -> str | None:
    for c in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def build_dir() -> Path:
    return Path(os.environ.get("DGBEV_BUILD_DIR") or Path.home() / ".cache" / "dgbev_warp" / "build") / "bevpoolv2"


def compile_command(kind: str, arch: int | None = None) -> list[str]:
    """The compiler command (without the output path) of the ``"cuda"`` build for compute capability ``arch`` (e.g.
    90; default: the current CUDA device's) or of the ``"host"`` build."""
    if kind == "cuda":
        nvcc = find_nvcc()
        if nvcc is None:
            raise BuildError("nvcc not found ($NVCC, $CUDA_HOME/bin, PATH, /usr/local/cuda/bin)")
        if arch is None:
            major, minor = torch.cuda.get_device_capability()
            arch = major * 10 + minor
        # SASS for the card plus PTX of the same arch; the CUDA runtime linked statically (no libcudart to find)
        return [nvcc, "-O3", "-std=c++17", "-shared", "-Xcompiler", "-fPIC", f"-DBP_BLOCK={_BLOCK}",
                f"-gencode=arch=compute_{arch},code=[sm_{arch},compute_{arch}]", "-x", "cu"]
    if kind == "host":
        cxx = _host_cxx()
        if cxx is None:
            raise BuildError("no host C++ compiler found ($CXX, c++, g++, clang++)")
        return [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-x", "c++"]
    raise ValueError(f"kind must be 'cuda' or 'host', got {kind!r}")


def build(kind: str, arch: int | None = None, out_dir: Path | None = None) -> Path:
    """Compile :data:`SOURCE` (``kind`` ``"cuda"`` with nvcc, ``"host"`` with the C++ compiler) into a shared library
    and return its path; an existing build of the same source and command is reused."""
    cmd = compile_command(kind, arch)
    key = hashlib.sha256((SOURCE + "\0" + " ".join(cmd[1:])).encode()).hexdigest()[:16]
    folder = (out_dir or build_dir()) / f"{kind}-{key}"
    lib = folder / "libbevpoolv2.so"
    if lib.is_file():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    src = folder / "bevpoolv2.cu"
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)  # a private output, renamed into place when complete
    os.close(fd)
    try:
        src.write_text(SOURCE)
        proc = subprocess.run([*cmd, str(src), "-o", tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            tail = (proc.stdout + proc.stderr).strip()[-3000:]
            raise BuildError(f"building the BEVPoolv2 baseline failed ({' '.join(cmd)} {src} -o {tmp}):\n{tail}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


_P = ctypes.c_void_p
_FWD_ARGS = [ctypes.c_int, ctypes.c_int] + [_P] * 8
_BWD_ARGS = [ctypes.c_int, ctypes.c_int] + [_P] * 10


@functools.lru_cache(maxsize=None)
def load_library(kind: str) -> ctypes.CDLL:
    """The built library of ``kind`` (``"cuda"`` for the current device's arch, or ``"host"``), loaded once."""
    lib = ctypes.CDLL(str(build(kind)))
    lib.bevpoolv2_forward_host.argtypes, lib.bevpoolv2_forward_host.restype = _FWD_ARGS, ctypes.c_int
    lib.bevpoolv2_backward_host.argtypes, lib.bevpoolv2_backward_host.restype = _BWD_ARGS, ctypes.c_int
    if kind == "cuda":
        lib.bevpoolv2_forward_cuda.argtypes, lib.bevpoolv2_forward_cuda.restype = _FWD_ARGS + [_P], ctypes.c_int
        lib.bevpoolv2_backward_cuda.argtypes, lib.bevpoolv2_backward_cuda.restype = _BWD_ARGS + [_P], ctypes.c_int
        lib.bevpoolv2_error_string.argtypes, lib.bevpoolv2_error_string.restype = [ctypes.c_int], ctypes.c_char_p
    return lib


def unavailable_reason(device: torch.device | str) -> str | None:
    """None when the CUDA baseline runs on ``device``; otherwise why not (a CPU device, no CUDA, no nvcc, a failed
    build). Builds the library on first use (tens of seconds) and keeps it."""
    device = torch.device(device)
    if device.type != "cuda":
        return (f"the BEVPoolv2 baseline is a CUDA op; device {device} has none to time (its host build serves the "
                "tests only)")
    if not torch.cuda.is_available():
        return "torch has no CUDA device"
    if find_nvcc() is None:
        return "nvcc not found ($NVCC, $CUDA_HOME/bin, PATH, /usr/local/cuda/bin): the baseline is built at run time"
    try:
        with torch.cuda.device(device):
            load_library("cuda")
    except (BuildError, OSError) as e:
        return f"{type(e).__name__}: {e}"
    return None


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _launch(name: str, device: torch.device, *args) -> None:
    """Call ``bevpoolv2_<name>_cuda`` on torch's current stream of ``device``, or ``bevpoolv2_<name>_host``."""
    if device.type == "cuda":
        lib = load_library("cuda")
        stream = torch.cuda.current_stream(device).cuda_stream
        code = getattr(lib, f"bevpoolv2_{name}_cuda")(*args, stream)
        if code:
            raise RuntimeError(f"BEVPoolv2 {name} kernel launch failed: {lib.bevpoolv2_error_string(code).decode()}")
    else:
        getattr(load_library("host"), f"bevpoolv2_{name}_host")(*args)


class _QuickCumsum(torch.autograd.Function):
    """BEVDet's ``QuickCumsumCuda``: the forward over the cell intervals, the backward over intervals of equal
    ``ranks_feat`` found on every call."""

    @staticmethod
    def forward(ctx, depth, feat, ranks_depth, ranks_feat, ranks_bev, bev_feat_shape, interval_starts,
                interval_lengths):
        depth = depth.contiguous().float()
        feat = feat.contiguous().float()
        out = feat.new_zeros(bev_feat_shape)  # [B, Z, Y, X, C] float32
        c = bev_feat_shape[-1]
        _launch("forward", depth.device, c, interval_starts.shape[0], _ptr(depth), _ptr(feat), _ptr(ranks_depth),
                _ptr(ranks_feat), _ptr(ranks_bev), _ptr(interval_starts), _ptr(interval_lengths), _ptr(out))
        ctx.save_for_backward(ranks_bev, depth, feat, ranks_feat, ranks_depth)
        ctx.channels = c
        return out

    @staticmethod
    def backward(ctx, out_grad):
        ranks_bev, depth, feat, ranks_feat, ranks_depth = ctx.saved_tensors
        order = ranks_feat.argsort()
        ranks_feat, ranks_depth, ranks_bev = ranks_feat[order], ranks_depth[order], ranks_bev[order]
        new = torch.ones(ranks_bev.shape[0], dtype=torch.bool, device=ranks_bev.device)
        new[1:] = ranks_feat[1:] != ranks_feat[:-1]
        starts = torch.where(new)[0].int()  # a host read: the number of feature intervals
        lengths = torch.empty_like(starts)
        if starts.shape[0]:
            lengths[:-1] = starts[1:] - starts[:-1]
            lengths[-1] = ranks_bev.shape[0] - starts[-1]
        depth_grad = torch.zeros_like(depth)
        feat_grad = torch.zeros_like(feat)
        out_grad = out_grad.contiguous()
        _launch("backward", depth.device, ctx.channels, starts.shape[0], _ptr(out_grad), _ptr(depth), _ptr(feat),
                _ptr(ranks_depth), _ptr(ranks_feat), _ptr(ranks_bev),
                _ptr(starts), _ptr(lengths), _ptr(depth_grad), _ptr(feat_grad))
        return depth_grad, feat_grad, None, None, None, None, None, None


def bevpoolv2(depth: torch.Tensor, feat: torch.Tensor, ranks_depth: torch.Tensor, ranks_feat: torch.Tensor,
              ranks_bev: torch.Tensor, bev_feat_shape, interval_starts: torch.Tensor,
              interval_lengths: torch.Tensor) -> torch.Tensor:
    """BEVDet's ``bev_pool_v2``: ``[B, C, Z, Y, X]`` float32, differentiable w.r.t. ``depth`` and ``feat``.

    Convention as :func:`~dgbev_warp.ops.bev_pool.bev_pool_v2`: point ``p`` adds
    ``depth.flatten()[ranks_depth[p]] * feat.view(-1, C)[ranks_feat[p]]`` to cell ``ranks_bev[p]`` of
    ``bev_feat_shape = (B, Z, Y, X, C)``; ``interval_starts`` / ``interval_lengths`` are the runs of equal
    ``ranks_bev``. CUDA tensors run the nvcc-built kernels on the current stream, CPU tensors the host build.

    Checked (``TypeError``/``ValueError`` naming the argument): ``depth`` and ``feat`` floating-point tensors on one
    cpu/cuda device, ``bev_feat_shape`` 5 positive ints with ``C == feat.shape[-1]``, the five index arrays 1-D
    contiguous int32 on that device with matching lengths, and sizes that the kernels' int32 offsets hold. The index
    values are not checked (see the module docstring).
    """
    for name, t in (("depth", depth), ("feat", feat)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
        if t.device.type not in ("cpu", "cuda"):
            raise ValueError(f"{name} must be on a cpu or cuda device, got {t.device}")
    if feat.device != depth.device:
        raise ValueError(f"feat must be on depth's device {depth.device}, got {feat.device}")
    try:
        shape = tuple(operator.index(s) for s in bev_feat_shape)
    except TypeError:
        raise TypeError(f"bev_feat_shape must be 5 ints (B, Z, Y, X, C), got {bev_feat_shape!r}") from None
    if len(shape) != 5 or min(shape) <= 0 or any(isinstance(s, bool) for s in bev_feat_shape):
        raise ValueError(f"bev_feat_shape must be 5 positive ints (B, Z, Y, X, C), got {bev_feat_shape!r}")
    C = shape[-1]
    if feat.ndim < 1 or feat.shape[-1] != C:
        raise ValueError(f"feat's last dimension must be C={C} of bev_feat_shape, got feat shape {list(feat.shape)}")
    dev = depth.device
    for name, t in (("ranks_depth", ranks_depth), ("ranks_feat", ranks_feat), ("ranks_bev", ranks_bev),
                    ("interval_starts", interval_starts), ("interval_lengths", interval_lengths)):
        check_index_array(name, t, dev)
    check_lengths(ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths)
    n_cells = shape[0] * shape[1] * shape[2] * shape[3]
    for name, size in (("bev_feat_shape", n_cells * C), ("feat", feat.numel()), ("depth", depth.numel()),
                       ("interval_starts", interval_starts.shape[0] * C)):
        if size > _INT32_MAX:
            raise ValueError(f"{name}: {size} elements (or threads) exceed the kernels' int32 offsets")
    out = _QuickCumsum.apply(depth, feat, ranks_depth, ranks_feat, ranks_bev, shape, interval_starts,
                             interval_lengths)
    return out.permute(0, 4, 1, 2, 3).contiguous()


def plan_args(plan, channels: int) -> tuple:
    """The arguments after ``(depth, feat)`` of :func:`bevpoolv2` for a :class:`~dgbev_warp.ops.pool_plan.PoolPlan`
    and ``channels`` feature channels: ``(ranks_depth, ranks_feat, ranks_bev, (B, Z, Y, X, C), interval_starts,
    interval_lengths)`` (contiguous copies of the plan's rows)."""
    B, nz, ny, nx = plan.bev_shape
    return (plan.ranks_depth.contiguous(), plan.ranks_feat.contiguous(), plan.ranks_bev.contiguous(),
            (B, nz, ny, nx, int(channels)), plan.interval_starts.contiguous(), plan.interval_lengths.contiguous())
