"""Eager autograd over a pooling program (the recorded launches of one plan, :mod:`dgbev_warp.ops.bev_pool` and
:mod:`dgbev_warp.ops.frustum_plan`): one autograd node that returns the program's output layout itself, without the
custom op's dispatch.

A program has ``forward(depth, feat)`` and ``backward_of(grad, depth, feat, need_depth, need_feat)``: the gradients
of an output gradient in the layout ``forward`` returned (its recorded launches for a plain tensor, its custom op
otherwise), ``None`` or a tensor for each of depth and feat.
"""
from __future__ import annotations

import torch


class EagerProgramPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, depth, feat, prog):
        ctx.save_for_backward(depth, feat)
        ctx.prog = prog
        return prog.forward(depth, feat)

    @staticmethod
    def backward(ctx, grad):
        depth, feat = ctx.saved_tensors
        need_depth, need_feat = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gd, gf = ctx.prog.backward_of(grad, depth, feat, need_depth, need_feat)
        return gd if need_depth else None, gf if need_feat else None, None
