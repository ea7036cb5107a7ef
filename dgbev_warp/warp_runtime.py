"""Shared Warp runtime plumbing: one-time init, torch-device → Warp-device mapping, launching on torch's stream.

Every op in ``dgbev_warp.ops`` launches its kernels through :func:`launch` so that

* Warp is initialised once, quietly;
* a kernel runs on the Warp device that matches the torch tensor's device (``cpu`` or ``cuda:N``);
* on CUDA the launch is enqueued on PyTorch's *current* stream (no implicit synchronisation, correct ordering with
  surrounding torch work and CUDA graphs).
"""
from __future__ import annotations

import functools
import os

import torch
import warp as wp


@functools.lru_cache(maxsize=1)
def init() -> None:
    if os.environ.get("DGBEV_WARP_VERBOSE", "0") != "1":
        # Warp >= 1.10 uses log_level (older releases: quiet); keep warnings, drop the banner and module-load lines.
        if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):
            wp.config.log_level = wp.LOG_WARNING
        else:
            wp.config.quiet = True
    wp.init()


def warp_device(device: torch.device) -> str:
    """Warp device alias for a torch device."""
    init()
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    raise ValueError(f"dgbev_warp ops run on cpu or cuda tensors, got device {device}")


def to_warp(t: torch.Tensor, dtype=None, requires_grad: bool = False) -> wp.array:
    """Zero-copy view of a contiguous torch tensor as a Warp array (the caller keeps ``t`` alive)."""
    init()
    return wp.from_torch(t, dtype=dtype, requires_grad=requires_grad)


_STREAMS: dict[tuple[int, int], wp.Stream] = {}  # (device index, torch stream handle) -> its Warp wrapper


def warp_stream(device: torch.device) -> wp.Stream:
    """The Warp wrapper of torch's current CUDA stream on ``device``, made once per stream and then reused (instead of
    a new ``wp.Stream`` object per launch)."""
    ts = torch.cuda.current_stream(device)
    key = (ts.device.index, ts.cuda_stream)
    stream = _STREAMS.get(key)
    if stream is None:
        stream = _STREAMS[key] = wp.stream_from_torch(ts)  # keeps a reference to ts, so the handle stays valid
    return stream


def launch(kernel, dim, inputs, device: torch.device) -> None:
    """Launch ``kernel`` over ``dim`` on the Warp device of ``device`` and on torch's current stream."""
    wdev = warp_device(device)
    if device.type == "cuda":
        wp.launch(kernel, dim=dim, inputs=inputs, device=wdev, stream=warp_stream(device))
    else:
        wp.launch(kernel, dim=dim, inputs=inputs, device=wdev)
