"""Argument validation shared by the torch-facing ops.

Warp does no bounds checks, so every public op validates its tensors here before a kernel sees them. Errors name the
argument and say what was expected: ``TypeError`` for a wrong Python type or dtype, ``ValueError`` for a wrong shape,
device, layout or value.

Convention:
    A shape pattern is a tuple with one entry per dimension: an ``int`` (that exact size), ``None`` (any size) or a
    ``str`` (a named size: the first tensor that uses the name binds it in ``dims``, later ones must match). Example::

        dims = {}
        check_tensor("intrinsics", K, ("B", "N", 3, 3), dtypes=FLOATS, dims=dims)
        check_tensor("sensor2ego", E, ("B", "N", 4, 4), dtypes=(K.dtype,), device=K.device, dims=dims)
"""
from __future__ import annotations

import operator
from typing import Iterable, Sequence

import torch

from dgbev_warp.graph_modes import exporting

_INT32_MAX = 2**31 - 1
POOL_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)  # what the pooling ops take

FLOATS = (torch.float32, torch.float64)  # dtypes of geometry inputs


def _dtype_names(dtypes: Iterable[torch.dtype]) -> str:
    return ", ".join(str(d).replace("torch.", "") for d in dtypes)


def raise_first(checks: dict[str, torch.Tensor]) -> None:
    """``checks``: message → 0-d bool tensor (True = bad). Reads all flags back in one go (one sync on CUDA instead of
    one per check) and raises ``ValueError`` with the first bad one's message, in insertion order."""
    if checks:
        for message, bad in zip(checks, torch.stack(list(checks.values())).tolist()):
            if bad:
                raise ValueError(message)


def check_tensor(
    name: str,
    t,
    shape: Sequence[int | str | None] | None = None,
    dtypes: Iterable[torch.dtype] | None = None,
    device: torch.device | None = None,
    contiguous: bool = True,
    dims: dict[str, int] | None = None,
) -> torch.Tensor:
    """Check one tensor argument; return it unchanged. ``dims`` (if given) is updated with newly bound named sizes.

    Raises ``TypeError`` if ``t`` is not a tensor or has a dtype outside ``dtypes``; ``ValueError`` if its shape does not
    match ``shape``, it is not on ``device`` or (with ``contiguous=True``) it is not contiguous.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if dtypes is not None:
        dtypes = tuple(dtypes)
        if t.dtype not in dtypes:
            raise TypeError(f"{name} must have dtype in ({_dtype_names(dtypes)}), got {str(t.dtype).replace('torch.', '')}")
    if shape is not None:
        pattern = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        if t.dim() != len(shape):
            raise ValueError(f"{name} must have shape {pattern} ({len(shape)} dims), got {list(t.shape)}")
        bound = dims if dims is not None else {}
        for axis, (want, got) in enumerate(zip(shape, t.shape)):
            if want is None:
                continue
            if isinstance(want, str):
                if want in bound and bound[want] != got:
                    raise ValueError(
                        f"{name} must have shape {pattern} with {want}={bound[want]} (from an earlier argument), "
                        f"got {list(t.shape)}"
                    )
                bound.setdefault(want, int(got))
            elif int(want) != got:
                raise ValueError(f"{name} must have shape {pattern}, got {list(t.shape)} (dim {axis} is {got}, not {want})")
    if device is not None:
        device = torch.device(device)
        same = t.device.type == device.type and (
            device.index is None or t.device.index is None or t.device.index == device.index
        )
        if not same:
            raise ValueError(f"{name} must be on device {device} (the device of the other inputs), got {t.device}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be a cpu or cuda tensor, got device {t.device}")
    if contiguous and not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first), got strides {t.stride()}")
    return t


def check_size2(name: str, value) -> tuple[int, int]:
    """Check a ``(height, width)`` pair of positive Python ints; return it as a tuple."""
    if isinstance(value, torch.Tensor) or not isinstance(value, (tuple, list)) or len(value) != 2:
        raise TypeError(f"{name} must be a (height, width) pair of ints, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"{name} must be a (height, width) pair of ints, got {value!r}")
        if v <= 0:
            raise ValueError(f"{name} must be positive, got {tuple(value)}")
        out.append(int(v))
    return out[0], out[1]


def int_tuple(name: str, value, what: str, n: int | None = None) -> tuple[int, ...]:
    """``value`` (a sequence of integers) as a tuple of Python ints, ``n`` of them when given: ``TypeError`` naming
    ``name`` for a non-sequence, a float entry (operator.index refuses it: 5.7 is not truncated to 5) or a bool entry,
    ``ValueError`` for a wrong length. ``what`` describes the expected value, e.g. ``"5 ints (B, Z, Y, X, C)"``."""
    if type(value) is tuple and all(type(s) is int for s in value):  # the common case, as it is (bool is not int here)
        if n is not None and len(value) != n:
            raise ValueError(f"{name} must be {what}, got {value}")
        return value
    try:
        items = list(value)
        shape = tuple(operator.index(s) for s in items)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of {what}, got {value!r}") from None
    if any(isinstance(s, bool) or (isinstance(s, torch.Tensor) and s.dtype == torch.bool) for s in items):
        raise TypeError(f"{name} must be a sequence of {what}, not bools, got {value!r}")
    if n is not None and len(shape) != n:
        raise ValueError(f"{name} must be {what}, got {shape}")
    return shape


def check_positive_int(name: str, value) -> int:
    """Check a positive Python int (bools rejected); return it."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be a positive int, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value}")
    return int(value)


def check_bool(name: str, value) -> bool:
    """A Python bool (``True``/``False``; a tensor, a string or a number is refused rather than read as truthy)."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return value


def check_choice(name: str, value, choices: Sequence[str]) -> str:
    """Check that ``value`` is one of the string ``choices``; return it."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise ``ValueError`` if ``t`` holds a NaN or infinity (one host sync)."""
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got a tensor with NaN or inf entries")


def check_pool_float(name: str, t, ndim: int | None = None, contiguous: bool = True) -> None:
    """A pooling op's float input: a tensor of float16/bfloat16/float32/float64 on a cpu/cuda device, ``ndim``-D when
    given, contiguous when asked, of at most 2**31-1 elements (the kernels' int32 offsets)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in POOL_FLOATS:
        raise TypeError(f"{name} must be float16, bfloat16, float32 or float64, got {t.dtype}")
    if ndim is not None and t.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be on a cpu or cuda device, got {t.device}")
    if contiguous and not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")
    if t.numel() > _INT32_MAX:
        raise ValueError(f"{name} has {t.numel()} elements; at most 2**31-1 are supported")


def check_index_array(name: str, t, device: torch.device, int64: bool = False) -> None:
    """A 1-D int32 (or, with ``int64``, int64) index tensor on ``device``; int32 ones contiguous."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.int32 and not (int64 and t.dtype == torch.int64):
        want = "int32 or int64" if int64 else "int32"
        raise TypeError(f"{name} must be {want}, got {t.dtype} (call .int() first)")
    if t.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    if t.device != device:
        raise ValueError(f"{name} must be on {device} (the device of depth/feat), got {t.device}")
    if not int64 and not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")


def refuse_trace(builder: str) -> None:
    """A plan builder inside ``torch.jit.trace`` (or ``torch.onnx.export``'s TorchScript exporter) or
    ``torch.export``: refused. A plan's sizes and order come from the values of its inputs, which a trace would fix
    at the traced call's, so a replay with other cameras would pool with the trace-time plan without a word (and
    ``torch.export`` cannot hold the sizes at all)."""
    recorder = "torch.jit.trace" if torch.jit.is_tracing() else "torch.export" if exporting() else None
    if recorder is not None:
        raise RuntimeError(
            f"{builder} cannot be recorded by {recorder}: the plan's sizes and order depend on the values of its "
            "inputs, which the graph would fix at this call's (a replay with other cameras would pool with this "
            "plan). Build the plan outside the traced function and pool with it inside (the graph then holds its "
            "arrays as constants: right for cameras that stay put), or use torch.compile, which builds it anew "
            "per call")


def traced_sizes(v):
    """A size as ``torch.jit.trace`` hands it over when it was read off a tensor's shape (a 0-d integer tensor, or a
    sequence of them) as ints; anything else as it is, for the checks to judge."""
    if isinstance(v, torch.Tensor) and v.ndim == 0 and not v.is_floating_point() and v.dtype != torch.bool:
        return int(v)
    if isinstance(v, (tuple, list)):
        return type(v)(traced_sizes(x) for x in v)
    return v
