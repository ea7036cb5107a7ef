"""Locate (or generate) the data of one domain and wrap it for training/evaluation."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..config import ExperimentConfig
from ..rigs import Rig, rig_digest
from ..pipeline.dataset import DetectionDataset
from ..pipeline.domain import DomainData  # noqa: F401 (the domain data it builds)


def data_root(cfg: ExperimentConfig, rig: Rig, device: torch.device, log=print,
              progress: bool = True) -> tuple[Path, bool]:
    """The folder holding the data of ``rig`` (a domain of ``cfg``): the user's ``--data-root`` for that domain, else
    the synthetic set (rendered if missing; ``progress=False``: without a progress bar)."""
    d = cfg.data
    given = d.source_root if rig.spec == d.source else d.target_root if rig.spec == d.target else None
    if given:
        root = Path(given)
        if not root.exists():
            raise FileNotFoundError(f"data root {root} for {rig.spec} does not exist")
        return root, False
    from ..data.synth.cli import ensure_synthetic_dataset
    from .distributed import main_process_first

    synth_device = d.synth_device
    if synth_device == "auto":
        synth_device = "cuda" if device.type == "cuda" else "cpu"
    from ..data.synth.world import WORLD_VERSION

    tag = f"{rig.name}-s{d.synth_scenes}v{d.synth_val_scenes}k{d.synth_samples_per_scene}" \
          f"-x{d.synth_scale:g}-seed{d.synth_seed}-w{WORLD_VERSION}-{rig_digest(rig)[:8]}"
    out = Path(d.synth_dir) / tag
    log(f"synthetic {rig.spec} data: {out}")
    with main_process_first():  # under torchrun rank 0 generates; the others wait, then find the finished set
        root = ensure_synthetic_dataset(rig=rig.spec, out=out, scenes=d.synth_scenes,
                                        val_scenes=d.synth_val_scenes, samples_per_scene=d.synth_samples_per_scene,
                                        scale=d.synth_scale, seed=d.synth_seed, device=synth_device,
                                        progress=progress)
    return Path(root), True


def build_domain(cfg: ExperimentConfig, rig: Rig, split: str, device: torch.device, log=print,
                 progress: bool = True) -> DomainData:
    """The ``split`` of ``rig``'s data (a domain of ``cfg``), opened and checked against the rig's format."""
    from ..data.readers import open_dataset

    dataset_name = rig.spec
    root, synthetic = data_root(cfg, rig, device, log, progress)
    reader = open_dataset(root, split=split)
    if reader.dataset != rig.format:
        raise ValueError(f"data root {root} holds a {reader.dataset} dataset, but it was given for {dataset_name} "
                         f"(a {rig.format} rig)")
    if len(reader) == 0:
        raise ValueError(f"the {split} split of the {dataset_name} data at {root} holds no samples (no scene of "
                         f"that split); the {'training' if split == 'train' else 'evaluation'} needs at least one")
    max_n = cfg.data.max_val_samples if split == "val" else None
    ds = DetectionDataset(reader, max_samples=max_n, pin_memory=device.type == "cuda",
                          camera_visible_only=cfg.data.camera_visible_gt)
    has_vel = False
    probe = reader[0].boxes.velocities
    if probe.size:
        has_vel = bool(np.isfinite(probe).any())
    return DomainData(dataset_name, root, ds, list(reader.classes), has_vel, synthetic, rig.format, rig.name, rig)
