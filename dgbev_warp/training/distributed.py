"""Process-group helpers: the same code runs as one process or under ``torchrun`` (NCCL on CUDA, gloo on CPU).

Data sharding rule: step ``s`` of a run with global batch ``G`` uses the items ``order[s*G:(s+1)*G]`` of an epoch
permutation that depends only on the seed and the epoch; rank ``r`` of ``K`` takes the ``r``-th contiguous slice of
``G/K`` items. The global batch, and hence the result, is the same for any ``K`` (up to float reduction order), so
a run can be resumed with a different number of processes.

Convention:
    * global batch ``G = train.batch_size × K`` (per-process batch × processes); the learning rate is
      ``train.lr × G / train.lr_reference_batch`` (linear scaling), see docs/distributed.md.
    * the augmentation of the item in global-batch slot ``j`` of step ``s`` is drawn from its own generator
      ``default_rng([seed, s, j, 7])``, so it does not depend on ``K`` either.
    * batch-dependent loss normalisers are averaged over ranks with :func:`~dgbev_warp.model.reduce.reduce_mean`,
      so DDP's gradient average equals the single-process gradient of the same global batch.
    * everything here is a no-op (or the identity) in a single process.
"""
from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from ..model.reduce import group_active, reduce_mean  # noqa: F401 (the loss normaliser lives with the losses)


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_kind: str) -> DistInfo:
    """Join the process group torchrun describes (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``): NCCL for ``"cuda"``
    (each process on GPU ``LOCAL_RANK``), gloo for ``"cpu"``. Without torchrun: a single process, no group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_kind == "cuda":
        torch.cuda.set_device(local)  # NCCL object collectives (gather/broadcast of objects) use the current device
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(rank, world, local)


def global_batch_indices(num_items: int, global_batch: int, step: int, seed: int) -> np.ndarray:
    """Indices of the global batch of ``step`` (epochs are fresh permutations; a batch may span two epochs)."""
    out = []
    start = step * global_batch
    while len(out) < global_batch:
        epoch, offset = divmod(start + len(out), num_items)
        perm = np.random.default_rng([seed, epoch]).permutation(num_items)
        take = min(global_batch - len(out), num_items - offset)
        out.extend(perm[offset: offset + take].tolist())
    return np.asarray(out, dtype=np.int64)


def shard(indices: np.ndarray, info: DistInfo) -> np.ndarray:
    if len(indices) % info.world_size:
        raise ValueError(f"global batch {len(indices)} is not divisible by the world size {info.world_size}")
    per = len(indices) // info.world_size
    return indices[info.rank * per: (info.rank + 1) * per]


def gather_objects(obj, info: DistInfo) -> list:
    if not info.enabled:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


# ---- collectives that are no-ops in a single process -------------------------------------------------------------


def mean_over_ranks(values: dict[str, float], info: DistInfo, device: torch.device) -> dict[str, float]:
    """Per-key mean of scalar logging values over the ranks (identity in one process); keys must match on all ranks."""
    if not info.enabled or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= info.world_size
    return {k: float(v) for k, v in zip(keys, t.tolist())}


def broadcast_object(obj, info: DistInfo):
    """Rank 0's ``obj`` on every rank (e.g. a run folder name that contains the time)."""
    if not info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


@contextmanager
def main_process_first():
    """Rank 0 runs the body first (e.g. generating the synthetic data set); the others wait at a barrier and then run
    it (finding the result in place). No-op in a single process. If rank 0 raises, the others are still released."""
    if not group_active():
        yield
        return
    main = dist.get_rank() == 0
    if not main:
        dist.barrier()
    try:
        yield
    finally:
        if main:
            dist.barrier()


# ---- the model under DDP ------------------------------------------------------------------------------------------
def freeze_batchnorm(model: nn.Module) -> nn.Module:
    """Put every BatchNorm (and SyncBatchNorm) in eval mode (BEVDet's ``norm_eval``): running statistics are used and
    not updated, affine weights still train, and the forward pass is independent per sample. Returns ``model``."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
    return model


class ForwardWithExtras(nn.Module):
    """``model(...)`` plus extra losses that use parameters of ``model`` (DIFL's domain head) in ONE forward.

    DDP only averages gradients of parameters used inside its ``forward``; a submodule called outside it (as the
    domain head would be, from the loss code) breaks the reducer. ``extra(model, out) -> dict`` runs inside this
    forward and its result is returned under ``out["extra_losses"]``. The wrapper has no parameters of its own.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args, extra=None, **kwargs) -> dict:
        out = self.model(*args, **kwargs)
        out["extra_losses"] = extra(self.model, out) if extra is not None else {}
        return out


def wrap_model(model: nn.Module, info: DistInfo, device: torch.device, sync_bn: bool = True,
               find_unused_parameters: bool = False) -> tuple[nn.Module, nn.Module]:
    """``(model, train_module)``: ``model`` (converted to SyncBatchNorm when ``sync_bn`` and ``K > 1`` on CUDA; call
    before building the optimizer) and the module the training step calls, ``ForwardWithExtras(model)`` wrapped in
    ``DistributedDataParallel`` when ``K > 1``.

    Convention: on CPU (gloo) SyncBatchNorm cannot run, so each rank normalises with its own batch statistics (see
    docs/distributed.md). Every trainable parameter of the detector (and of the DIFL head, when DIFL is on) takes part
    in every training step, so ``find_unused_parameters=False`` is right and avoids DDP's per-step graph traversal.
    """
    if not info.enabled:
        return model, ForwardWithExtras(model)
    if sync_bn and device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    ddp = nn.parallel.DistributedDataParallel(
        ForwardWithExtras(model), device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=find_unused_parameters)
    return model, ddp


def state_hash(state: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of a module's ``state_dict()`` (or of a state dict, e.g. a
    checkpoint's ``"model"``): equal iff the states are bit-identical."""
    if isinstance(state, nn.Module):
        state = state.state_dict()
    h = hashlib.sha256()
    for name, t in state.items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()
