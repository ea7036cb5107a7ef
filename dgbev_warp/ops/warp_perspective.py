"""Batched homography warp (bilinear ``warpPerspective``): applies all image augmentation of a camera in one pass.

Three layers:

* ``dgbev_warp.kernels.homography_warp`` — Warp kernels: forward, one thread per output pixel (the CUDA path; all
  channels, reads uint8/float16/float32/float64 directly), and the image gradient (scatter of the bilinear weights,
  atomics); ``dgbev_warp.kernels.homography_warp_cpu`` — the CPU forward, one thread per output row in native C++
  inside a Warp kernel (vectorised, software prefetch; bit-identical), the rows split into
  ``torch.get_num_threads()`` concurrent launches;
* ``torch.ops.dgbev_warp.warp_perspective_fwd`` / ``warp_perspective_bwd`` — custom ops with fake (meta) kernels; the
  backward is its own custom op so AOT autograd / ``torch.compile`` can trace through it;
* :func:`warp_perspective` — the public function: validates, inverts the homographies (float64) and calls the op.
"""
from __future__ import annotations

import functools

import torch
import torch.autograd.forward_ad as fwAD

from dgbev_warp.graph_modes import alert_not_deterministic, jit_trace_paused, traced
from dgbev_warp.kernels import homography_warp as _k
from dgbev_warp.kernels import homography_warp_cpu as _kcpu
from dgbev_warp.ops.forward_ad import refuse_tangents, tangents_of
from dgbev_warp.ops.mat3 import scaled_inverse_3x3
from dgbev_warp.ops.validate import FLOATS, check_choice, check_size2, check_tensor, traced_sizes
from dgbev_warp.reference.warp_perspective import compute_dtype, warp_perspective_reference
from dgbev_warp.transfer import to_device
from dgbev_warp.warp_runtime import cpu_parts as _cpu_parts
from dgbev_warp.warp_runtime import direct_call_ok, functorch_wrapped, init, launch, run_side_by_side

__all__ = ["warp_perspective", "IMAGE_DTYPES", "OUT_DTYPES"]

IMAGE_DTYPES = (torch.uint8, torch.float16, torch.float32, torch.float64)
OUT_DTYPES = (torch.uint8, torch.float16, torch.float32, torch.float64)
PADDINGS = ("zeros", "border")


# ----------------------------------------------------------------------------------------------------------------------
# CPU row launches
# ----------------------------------------------------------------------------------------------------------------------
_FLAT_LIMIT = 2**31  # the CPU row kernel indexes flat int32 offsets
_MIN_ROWS_PER_PART = 32  # below this many destination rows per part, threads cost more than they save


def cpu_parts(n_rows: int) -> int:
    """Number of concurrent row-range launches for ``n_rows`` destination rows (:func:`~dgbev_warp.warp_runtime.
    cpu_parts` with at least ``_MIN_ROWS_PER_PART`` rows each)."""
    return _cpu_parts(n_rows, torch.device("cpu"), _MIN_ROWS_PER_PART)


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _launch_rows(images: torch.Tensor, hinv: torch.Tensor, border: int, out: torch.Tensor, parts: int) -> None:
    """CPU forward: the row kernel over the ``B × H_out`` destination rows of ``out`` ``[B, C, H_out, W_out]``, dealt in
    row blocks over ``parts`` launches run concurrently (Warp runs a CPU launch on the calling thread and ctypes
    releases the GIL meanwhile, so each part gets a core)."""
    b, c, h, w = images.shape
    ho, wo = out.shape[2:]
    n_rows = b * ho
    dst = out.view(-1)
    kernel = _kcpu.ROW_KERNELS[(_dtype_name(images.dtype), _dtype_name(out.dtype))]
    args = [images.view(-1), hinv.view(-1), c, h, w, ho, wo, border]
    cpu = torch.device("cpu")

    def run(part: int) -> None:
        dim = _kcpu.launch_dim(n_rows, part, parts)
        if dim:
            launch(kernel, dim=dim, inputs=[*args, part, parts, n_rows, dst], device=cpu)

    if parts == 1:
        run(0)
        return
    run_side_by_side([functools.partial(run, i) for i in range(parts)])


# ----------------------------------------------------------------------------------------------------------------------
# custom ops
# ----------------------------------------------------------------------------------------------------------------------
def _warp_fwd_impl(
    images: torch.Tensor, hinv: torch.Tensor, out_h: int, out_w: int, border: int, out_dtype: torch.dtype
) -> torch.Tensor:
    """images ``[B, C, H, W]``, hinv ``[B, 3, 3]`` (destination → source, in the compute dtype) → ``[B, C, out_h, out_w]``.

    Convention: see ``dgbev_warp.kernels.homography_warp``. ``border``: 0 zeros, 1 replicate. No validation here.
    The body of the custom op ``warp_perspective_fwd``; :func:`warp_perspective` calls it directly when no autograd
    graph is needed in eager mode (``direct_call_ok``).
    """
    init()  # to_warp needs an initialised Warp runtime
    images, hinv = images.contiguous(), hinv.contiguous()
    b, c = images.shape[:2]
    out = torch.empty((b, c, out_h, out_w), dtype=out_dtype, device=images.device)  # [B, C, H_out, W_out]
    if out.numel():
        if images.device.type == "cpu" and max(images.numel(), out.numel()) < _FLAT_LIMIT:
            _launch_rows(images, hinv, int(border), out, cpu_parts(b * out_h))
        else:
            args = [images, hinv, int(border), int(out_dtype == torch.uint8), out]
            launch(_k.warp_perspective_fwd, dim=(b, out_h, out_w), inputs=args, device=images.device)
    return out


@torch.library.custom_op("dgbev_warp::warp_perspective_fwd", mutates_args=())
def warp_perspective_fwd(
    images: torch.Tensor, hinv: torch.Tensor, out_h: int, out_w: int, border: int, out_dtype: torch.dtype
) -> torch.Tensor:
    """The forward as a custom op (autograd, ``torch.compile``, ``opcheck``): :func:`_warp_fwd_impl`."""
    return _warp_fwd_impl(images, hinv, out_h, out_w, border, out_dtype)


@warp_perspective_fwd.register_fake
def _warp_perspective_fwd_fake(images, hinv, out_h, out_w, border, out_dtype):
    return images.new_empty((images.shape[0], images.shape[1], out_h, out_w), dtype=out_dtype)


@torch.library.custom_op("dgbev_warp::warp_perspective_bwd", mutates_args=())
def warp_perspective_bwd(grad_out: torch.Tensor, hinv: torch.Tensor, in_h: int, in_w: int, border: int) -> torch.Tensor:
    """Gradient w.r.t. the source image: grad_out ``[B, C, H_out, W_out]`` (hinv's dtype) → ``[B, C, in_h, in_w]``.

    A scatter of the bilinear weights with atomic adds (CUDA: the summation order, hence the last bits, may vary, so
    under ``torch.use_deterministic_algorithms(True)`` a CUDA call raises, or warns with ``warn_only=True``, as
    torch's own ``grid_sample`` backward does; the CPU runs the adds in one order).
    """
    if grad_out.is_cuda:
        alert_not_deterministic("warp_perspective's backward on CUDA (a scatter with atomic adds)",
                                "warp images that do not require grad, or warp on the CPU")
    init()
    grad_out, hinv = grad_out.to(hinv.dtype).contiguous(), hinv.contiguous()
    b, c, ho, wo = grad_out.shape
    grad = torch.zeros((b, c, in_h, in_w), dtype=hinv.dtype, device=grad_out.device)  # [B, C, H, W]
    if grad_out.numel() and grad.numel():
        launch(
            _k.warp_perspective_bwd,
            dim=(b, ho, wo),
            inputs=[grad_out, hinv, int(border), grad],
            device=grad_out.device,
        )
    return grad


@warp_perspective_bwd.register_fake
def _warp_perspective_bwd_fake(grad_out, hinv, in_h, in_w, border):
    return grad_out.new_empty((grad_out.shape[0], grad_out.shape[1], in_h, in_w), dtype=hinv.dtype)


def _setup_context(ctx, inputs, output):
    images, hinv, _, _, border, _ = inputs
    ctx.save_for_backward(hinv)
    ctx.in_hw = (images.shape[2], images.shape[3])
    ctx.image_dtype = images.dtype
    ctx.border = border


def _backward(ctx, grad):
    (hinv,) = ctx.saved_tensors
    if not ctx.needs_input_grad[0]:
        return None, None, None, None, None, None
    g = warp_perspective_bwd(grad, hinv, ctx.in_hw[0], ctx.in_hw[1], ctx.border).to(ctx.image_dtype)
    return g, None, None, None, None, None


warp_perspective_fwd.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------------------------------------------------
# public function
# ----------------------------------------------------------------------------------------------------------------------
def _check_inputs(images, homographies, out_size, padding, out_dtype, backend):
    dims: dict[str, int] = {}
    check_tensor("images", images, ("B", "C", "H", "W"), dtypes=IMAGE_DTYPES, dims=dims)
    if images.shape[2] == 0 or images.shape[3] == 0:
        raise ValueError(f"images must have a positive height and width, got shape {list(images.shape)}")
    check_tensor("homographies", homographies, ("B", 3, 3), dtypes=FLOATS, dims=dims)
    hd = homographies.device
    if hd.type != "cpu" and (hd.type != images.device.type or (hd.index or 0) != (images.device.index or 0)):
        raise ValueError(f"homographies must be on images' device {images.device} or on the cpu, got {hd}")
    out_size = check_size2("out_size", out_size)
    check_choice("padding", padding, PADDINGS)
    if not isinstance(out_dtype, torch.dtype) or out_dtype not in OUT_DTYPES:
        raise TypeError(f"out_dtype must be one of {[str(d) for d in OUT_DTYPES]}, got {out_dtype!r}")
    check_choice("backend", backend, ("warp", "torch"))
    return out_size


def _inverse(homographies: torch.Tensor) -> torch.Tensor:
    """float64 inverse of ``[B, 3, 3]`` by the adjugate; where its largest ``|entry|`` would lie outside
    ``[1e-12, 1e12]`` (``H · 1e50``, ``H · 1e-40``: under- or overflow in float32) the inverse up to scale instead (a
    homography is: ``H`` and ``s·H`` warp alike), with largest ``|entry|`` 1 (:func:`scaled_inverse_3x3`). Raises
    ``ValueError`` naming the first bad matrix for a zero, non-finite or singular homography (``|det| <= 1e-12 ·
    perm(|H|)``, the sum of the magnitudes of det's six terms: invariant to the scale of ``H``, and a large
    translation passes).

    Eagerly this is one Warp launch (``invert_homographies``) and one read of its flag — on CUDA one device sync —
    instead of ~30 tiny torch ops. Closed form on purpose: ``torch.linalg.inv`` goes through MKL/LAPACK, whose OpenMP
    threads then spin for a while and take the cores from the CPU row launches that follow (measured: the warp 1.5×
    slower right after it). Under ``torch.compile`` or ``torch.jit.trace`` and inside ``torch.func`` transforms the
    same formula runs as torch ops, unchecked.
    """
    h = homographies.detach().to(torch.float64).contiguous()  # [B, 3, 3]
    if traced() or functorch_wrapped(h):  # (a graph records the formula; inside torch.func transforms every tensor is)
        return scaled_inverse_3x3(h)[0]
    hinv = torch.empty_like(h)
    if h.shape[0]:
        bad = torch.zeros(1, dtype=torch.int32, device=h.device)
        init()
        launch(_k.invert_homographies, dim=h.shape[0], inputs=[h, hinv, bad], device=h.device)
        if bool(bad):
            finite = torch.isfinite(h).flatten(1).all(dim=1)  # [B]
            b = int(torch.nonzero(~finite)[0]) if not bool(finite.all()) else None
            if b is not None:
                raise ValueError(f"homographies[{b}] must be finite, got a matrix with NaN or inf entries")
            singular = torch.nonzero(~scaled_inverse_3x3(h)[1])  # [k, 1]: the torch test, rounded differently
            where = f"homographies[{int(singular[0])}]" if singular.numel() else "homographies (a matrix of the batch)"
            raise ValueError(f"{where} must be invertible, got a zero or singular 3×3 matrix (determinant within "
                             "1e-12 of the sum of its terms' magnitudes)")
    return hinv


def warp_perspective(
    images: torch.Tensor,  # [B, C, H, W]
    homographies: torch.Tensor,  # [B, 3, 3]
    out_size: tuple[int, int],
    padding: str = "zeros",
    out_dtype: torch.dtype = torch.float32,
    backend: str = "warp",
) -> torch.Tensor:
    """Warp each image by its homography (bilinear): ``[B, C, H_out, W_out]`` of ``out_dtype``.

    Convention:
        * ``homographies[b]`` maps **source pixels → destination pixels**, exactly like
          ``cv2.warpPerspective(img, H, (W_out, H_out), flags=cv2.INTER_LINEAR)`` (no ``WARP_INVERSE_MAP``): destination
          pixel centre ``(x, y)`` (integers, x = column) samples the source at ``H⁻¹ [x, y, 1]`` (homogeneous divide),
          bilinearly from the four source pixels around it; integer coordinates are pixel centres.
        * ``padding="zeros"`` (``BORDER_CONSTANT`` with 0): source taps outside the image count as 0, so the output
          fades to 0 over the last pixel of the valid region; ``"border"`` (``BORDER_REPLICATE``): taps clamp to the
          nearest edge pixel.
        * ``out_dtype=torch.uint8`` rounds half up and clamps to ``[0, 255]`` (OpenCV's fixed-point rounding). OpenCV
          quantises sample points to 1/32 px and weights to 15 bits; this op does not, so uint8 results agree with
          OpenCV to within one grey level on smooth images, and float results within the 1/32-px quantisation.
        * Arithmetic in float64 when the image or ``out_dtype`` is float64, else float32.

    ``images`` may be uint8 or float16/float32/float64 (read directly, no float copy) and are typically a stack of
    ``B = batch × cameras`` images. ``homographies`` may live on the images' device or on the CPU; CPU homographies
    (as a data pipeline builds them) are inverted and checked on the host, so a CUDA call then needs no device sync
    (CUDA homographies cost one sync, to read the singularity flag). Gradients flow to float ``images`` (not to ``homographies``) when ``out_dtype`` is
    a float type; the backward scatters with atomics. ``backend="torch"`` runs the pure-torch reference. On CPU the
    forward runs on up to ``torch.get_num_threads()`` threads (disjoint row ranges; same result for any count).
    Raises ``TypeError``/``ValueError`` naming the bad argument (type, dtype, shape, device, layout, a singular or
    non-finite homography, a non-positive ``out_size``, an unknown ``padding``/``backend``/``out_dtype``).
    """
    if torch.jit.is_tracing():  # every check (a singular homography included) on the trace-time inputs, unrecorded
        with jit_trace_paused(), torch.no_grad():
            out_size = traced_sizes(out_size)  # (sizes read off traced shapes)
            warp_perspective(images, homographies, out_size, padding, out_dtype, backend)
            out_size = check_size2("out_size", out_size)
        found = {}
    else:
        out_size = _check_inputs(images, homographies, out_size, padding, out_dtype, backend)
        found = tangents_of(images=images, homographies=homographies) if backend == "warp" else {}
    if found:  # forward-mode tangents: the warp is linear in the image for a float output, and has no homography rule
        if "homographies" in found or not out_dtype.is_floating_point:
            refuse_tangents("warp_perspective", found)
        primal = warp_perspective(fwAD.unpack_dual(images).primal, homographies, out_size, padding, out_dtype)
        tangent = warp_perspective(found["images"].contiguous(), homographies, out_size, padding, out_dtype)
        return fwAD.make_dual(primal, tangent)
    hinv = _inverse(homographies)  # on the homographies' device: CPU ones are checked without a device sync
    if backend == "torch":
        return warp_perspective_reference(images, homographies.to(images.device), out_size, padding, out_dtype)
    ct = compute_dtype(images.dtype, out_dtype)
    border = 1 if padding == "border" else 0
    hinv = to_device(hinv, images.device, ct)  # CPU → CUDA through pinned memory: no stream sync
    needs_graph = torch.is_grad_enabled() and images.requires_grad
    if not needs_graph and direct_call_ok(images, hinv):  # e.g. uint8 images in a data pipeline
        return _warp_fwd_impl(images, hinv, out_size[0], out_size[1], border, out_dtype)
    return warp_perspective_fwd(images, hinv, out_size[0], out_size[1], border, out_dtype)
