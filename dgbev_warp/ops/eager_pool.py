"""Eager autograd over a pooling program (the recorded launches of one plan, :mod:`dgbev_warp.ops.bev_pool` and
:mod:`dgbev_warp.ops.frustum_plan`): one autograd node that returns the program's output layout itself, without the
custom op's dispatch.

A program has ``forward(depth, feat)``, ``backward_of(grad, depth, feat, need_depth, need_feat)`` (the gradients of an
output gradient in the layout ``forward`` returned: its recorded launches for a plain tensor, its custom op otherwise;
``None`` or a tensor for each of depth and feat) and ``plan``. A plan keeps its programs and a program refers to its
plan weakly, so that a plan nobody holds is freed by reference counting (with its device arrays) instead of waiting
for Python's cycle collector; the autograd node holds the plan until its backward has run.

The Warp backwards are first-order only: a backward run with ``create_graph=True`` returns gradients whose own
backward raises (:func:`first_order_only`), so that a second-order gradient through them is refused rather than
silently missing the op's part (the ``backend="torch"`` references are differentiable twice).
"""
from __future__ import annotations

import torch


class _SecondOrderRefused(torch.autograd.Function):
    """Copies of the first ``n`` tensors (first-order gradients) as outputs of a node whose inputs are also the
    tensors they depend on (the rest), so that any second-order gradient that reaches them (towards those tensors or
    anything before them) runs its backward, which raises, naming the op."""

    @staticmethod
    def forward(ctx, op: str, remedy: str, n: int, *tensors):
        ctx.op, ctx.remedy = op, remedy
        return tuple(g.clone() for g in tensors[:n])

    @staticmethod
    def backward(ctx, *_):
        raise RuntimeError(f"{ctx.op}: its Warp backward is first-order only, so a gradient of its gradient "
                           f"(create_graph=True, then backward through the result) is not available; for "
                           f"second-order gradients {ctx.remedy}")


def first_order_only(op: str, grads: tuple, inputs: tuple,
                     remedy: str = "call it with backend='torch' (the differentiable reference)") -> tuple:
    """``grads`` as they are, unless the backward runs with ``create_graph=True`` and one of ``inputs`` (what the
    gradients depend on: the output gradient, the saved inputs) requires grad: then copies whose backward raises a
    ``RuntimeError`` naming ``op`` and saying what to call instead (``remedy``). (Without this the Warp gradients
    carry no graph, and a second-order gradient would leave the op's part out without a word.)"""
    if not torch.is_grad_enabled():  # (a backward without create_graph: the usual case, one check)
        return grads
    deps = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
    kept = [g for g in grads if g is not None]
    if not deps or not kept:
        return grads
    refused = _SecondOrderRefused.apply(op, remedy, len(kept), *kept, *deps)
    refused = iter(refused if isinstance(refused, tuple) else (refused,))
    return tuple(None if g is None else next(refused) for g in grads)


def plan_of(ref):
    """The plan behind a program's weak reference (``weakref.ref``). A program outlives its plan only if a caller kept
    the program and dropped the plan (the pooling calls and their autograd nodes hold both): a ``RuntimeError``."""
    plan = ref()
    if plan is None:
        raise RuntimeError("a pooling program was used after its plan was freed: keep the plan while its programs "
                           "are in use")
    return plan


class EagerProgramPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, depth, feat, prog):
        ctx.save_for_backward(depth, feat)
        ctx.prog, ctx.plan = prog, prog.plan  # (the program holds its plan weakly: the backward needs it alive)
        return prog.forward(depth, feat)

    @staticmethod
    def backward(ctx, grad):
        depth, feat = ctx.saved_tensors
        need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gd, gf = ctx.prog.backward_of(grad, depth, feat, need_depth, need_feat)
        gd, gf = first_order_only("bev_pool", (gd if need_depth else None, gf if need_feat else None),
                                  (grad, depth, feat))
        return gd, gf, None
