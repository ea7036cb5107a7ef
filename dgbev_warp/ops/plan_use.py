"""A :class:`~dgbev_warp.ops.pool_plan.PoolPlan` where :func:`~dgbev_warp.ops.bev_pool.bev_pool` meets it inside a
CUDA graph capture or a ``torch.compile`` trace: what the plan still needs (its validation and derived arrays read
sizes back from the device, which neither can hold) is refused with what to do (a capture) or done outside the
trace (``torch.compile``)."""
from __future__ import annotations

import torch

from dgbev_warp.graph_modes import exporting
from dgbev_warp.ops.pool_plan import PoolPlan


def _needs_backward(depth, feat) -> bool:
    return torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in (depth, feat))


def capturing(t) -> bool:
    """True when ``t`` is a CUDA tensor and torch's current stream is capturing a CUDA graph (eager mode only)."""
    return (isinstance(t, torch.Tensor) and t.is_cuda and not torch.compiler.is_compiling()
            and torch.cuda.is_current_stream_capturing())


def check_capturable(plan: PoolPlan, depth, feat, backend: str) -> None:
    """Inside a CUDA graph capture: refuse a plan that a call would still validate or build arrays for (host reads)."""
    needs_grad = _needs_backward(depth, feat)
    missing = plan.unprepared(backward=needs_grad)
    if backend == "torch":  # the reference reads the ranks only
        missing = [m for m in missing if m == "validation"]
    if missing:
        raise RuntimeError(f"plan: bev_pool is being captured into a CUDA graph, but the plan still needs "
                           f"{', '.join(missing)} (host reads, which a capture cannot hold): call "
                           f"plan.prepare(backward={needs_grad}) before the capture (or run the call once eagerly)")


def prepare_outside_trace(plan: PoolPlan, depth, feat) -> None:
    """Inside a ``torch.compile`` trace: a plan not yet prepared (:meth:`PoolPlan.unprepared`, which compares the
    seal's static part there) is prepared outside it (:func:`_prepare_untraced`); inside ``torch.export``, refused
    with what to do."""
    backward = _needs_backward(depth, feat)
    missing = plan.unprepared(backward=backward)
    if missing:
        if exporting():  # (export traces through the torch.compiler.disable below)
            raise RuntimeError(f"plan: bev_pool is being exported by torch.export, but the plan still needs "
                               f"{', '.join(missing)} (host reads, which an exported graph "
                               f"cannot hold): call plan.prepare(backward={backward}) before torch.export.export (the "
                               "graph then holds the plan's arrays as constants)")
        _prepare_untraced(plan, backward)


@torch.compiler.disable(reason="bev_pool: this PoolPlan is not prepared yet, and its validation and runs read "
                        "sizes back from the device, which a traced graph cannot hold: call plan.prepare() before "
                        "torch.compile(..., fullgraph=True), or call bev_pool once eagerly")
def _prepare_untraced(plan: PoolPlan, backward: bool) -> None:
    """A plan's first use inside ``torch.compile``: prepared eagerly (a graph break; with ``fullgraph=True`` an
    error that says to prepare the plan first)."""
    plan.prepare(backward=backward)
