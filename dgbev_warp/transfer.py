"""Host → device copies that do not stall the GPU.

A copy from pageable host memory to a CUDA device may make the driver wait for the stream to drain before it
stages the data (CUDA runtime API, "API synchronization behavior"), so a small ``torch.as_tensor(x, device="cuda")``
in a step serialises the host with everything queued before it. Staging the tensor in page-locked memory first
(torch's caching host allocator: cheap after the first calls) makes the copy a DMA transfer queued on the current
stream, and the host goes on.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["to_device"]


def to_device(x: torch.Tensor | np.ndarray, device: torch.device | str, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``x`` (a tensor or NumPy array) as a tensor on ``device`` (and of ``dtype``, if given).

    CPU → CUDA goes through page-locked memory with ``non_blocking=True`` (no stream sync); anything else is a plain
    ``.to``. A tensor that is already page-locked is copied as it is: the caller must not write to it until the
    current stream has passed the copy (a fresh tensor, as the callers here pass, is always safe).
    """
    device = torch.device(device)
    t = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor or a numpy.ndarray, got {type(x).__name__}")
    if dtype is not None:
        t = t.to(dtype)
    if device.type != "cuda" or t.device.type != "cpu":
        return t.to(device)
    if not t.is_pinned():
        t = t.pin_memory()
    return t.to(device, non_blocking=True)
