"""The detector a config describes, built without data, and the check that a checkpoint's weights fit it."""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import torch

from ..config import ExperimentConfig
from ..rigs import Rig
from .dg_hooks import DGHooks


@dataclass
class Detector:
    """A built detector: the network, the DG hooks it runs with (depth bins, IDD scale, DIFL thresholds), its class
    names and the rig it was (or is to be) trained on."""

    model: torch.nn.Module
    hooks: DGHooks
    class_names: list[str]
    train_rig: Rig


def build_detector(cfg: ExperimentConfig, class_names: list[str], with_velocity: bool,
                   train_rig: Rig | None = None, device: torch.device | str = "cpu") -> Detector:
    """The network ``cfg`` describes for ``class_names`` (one heatmap group each) and a velocity branch or not,
    on ``device``. ``train_rig``: the resolved training rig (default: ``cfg``'s, resolved here)."""
    if not class_names or not all(isinstance(c, str) for c in class_names):
        raise ValueError(f"class_names must be a non-empty list of strings, got {class_names!r}")
    device = torch.device(device)
    rig = train_rig if train_rig is not None else cfg.resolve_rigs().train
    hooks = DGHooks(cfg, rig, device)
    info = SimpleNamespace(class_names=list(class_names), has_velocity=bool(with_velocity))
    model = hooks.build_model(info, cfg).to(device)
    return Detector(model, hooks, list(class_names), rig)


class WeightsMismatch(ValueError):
    pass


def check_weights(model: torch.nn.Module, state: dict) -> None:
    """``state`` holds ``model``'s tensors with its shapes (the domain classifier, a training-only head, may be
    missing or extra), else a :class:`WeightsMismatch` naming the tensors that differ."""
    mine = model.state_dict()
    missing = [k for k in mine if k not in state and not k.startswith("domain_head.")]
    extra = [k for k in state if k not in mine and not k.startswith("domain_head.")]
    shapes = [f"{k} {list(state[k].shape)} (the model: {list(v.shape)})" for k, v in mine.items()
              if k in state and isinstance(state[k], torch.Tensor) and state[k].shape != v.shape]
    if missing or extra or shapes:
        parts = [f"{len(shapes)} tensors of another shape, e.g. {', '.join(shapes[:3])}" if shapes else "",
                 f"{len(missing)} of the model's tensors missing, e.g. {', '.join(missing[:3])}" if missing else "",
                 f"{len(extra)} tensors the model does not have, e.g. {', '.join(extra[:3])}" if extra else ""]
        raise WeightsMismatch("the weights do not fit the model its config describes (another architecture): "
                              + "; ".join(p for p in parts if p))


def load_weights(detector: Detector, state: dict) -> Detector:
    """``state`` (checked by :func:`check_weights`) loaded into the detector, which is put in eval mode."""
    check_weights(detector.model, state)
    detector.model.load_state_dict(state, strict=False)
    detector.model.eval()
    return detector
