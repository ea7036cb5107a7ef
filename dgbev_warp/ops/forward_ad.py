"""Forward-mode AD (``torch.autograd.forward_ad`` dual tensors, ``torch.func.jvp``) at the Warp ops' public functions.

The Warp kernels have no tangent rule of their own, and a custom op without one passes a dual input through with its
tangent dropped (a zero or missing tangent, no error). So the public functions look for tangents first: the pooling
ops are bilinear in ``(depth, feat)``, so their tangent is the op itself on a primal and a tangent
(:func:`bilinear_dual`); the other ops refuse a tangent, naming the op and the argument (:func:`refuse_tangents`).
Without an open dual level (the usual case) the look costs one attribute read.
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.autograd.forward_ad as fwAD


def _dual_level_open() -> bool:
    """True inside ``fwAD.dual_level()`` (which ``torch.func.jvp`` opens too)."""
    return getattr(fwAD, "_current_level", 0) >= 0  # (unknown to this torch: look at the tensors)


def tangents_of(**tensors) -> dict[str, torch.Tensor]:
    """The forward-mode tangents that the named tensors carry (only those that carry one)."""
    if not _dual_level_open():
        return {}
    found = {}
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor):
            tangent = fwAD.unpack_dual(t).tangent
            if tangent is not None:
                found[name] = tangent
    return found


def bilinear_dual(op: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], depth: torch.Tensor, feat: torch.Tensor,
                  found: dict[str, torch.Tensor]) -> torch.Tensor:
    """``op(depth, feat)`` for an ``op`` linear in each argument, of dual inputs: the primal ``op(d, f)`` with the
    tangent ``op(t_depth, f) + op(d, t_feat)`` (``found``: :func:`tangents_of` of depth and feat)."""
    d, f = fwAD.unpack_dual(depth).primal, fwAD.unpack_dual(feat).primal
    out = op(d, f)
    tangent = None
    if "depth" in found:
        tangent = op(found["depth"].contiguous(), f)
    if "feat" in found:
        part = op(d, found["feat"].contiguous())
        tangent = part if tangent is None else tangent + part
    return fwAD.make_dual(out, tangent)


def refuse_tangents(op: str, found: dict[str, torch.Tensor], remedy: str = "call it with backend='torch'") -> None:
    """Raise when an input carries a forward-mode tangent that ``op``'s Warp kernels would drop."""
    if found:
        raise RuntimeError(f"{op}: {', '.join(sorted(found))} carries a forward-mode tangent (torch.func.jvp or "
                           f"torch.autograd.forward_ad), which its Warp kernels have no rule for; {remedy} (the "
                           f"differentiable reference)")
