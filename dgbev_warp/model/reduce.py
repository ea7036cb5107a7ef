"""The one collective the losses need: a loss normaliser averaged over the processes of a DDP run."""
from __future__ import annotations

import torch
import torch.distributed as dist


def group_active() -> bool:
    """True when a process group with more than one process is initialised (``torchrun --nproc_per_node>1``)."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def reduce_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over all processes (the mmdet ``reduce_mean(num_pos)`` rule), detached; ``x`` in one process.

    Loss normalisers that count things in the batch (positive heatmap cells, matched objects, valid depth cells)
    go through this: with ``loss_r = sum_r / mean_k(n_k)`` on rank ``r``, DDP's gradient average over ``K`` ranks is
    ``sum_all / n_all``, exactly the single-process gradient of the global batch. Every rank must call it the same
    number of times per step (it is a collective): never call it under a rank-dependent condition.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"reduce_mean: x must be a torch.Tensor, got {type(x).__name__}")
    x = x.detach()
    if not group_active():
        return x
    y = x.float().clone()
    dist.all_reduce(y, op=dist.ReduceOp.SUM)
    return y / dist.get_world_size()
