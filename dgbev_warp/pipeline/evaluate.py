"""Evaluating a detector on one domain: predictions of its samples, then the detection metrics.

:func:`predict` runs the model over some of a domain's samples (one process's share under DDP) and :func:`score`
turns every process's predictions into the report; :func:`evaluate` is both for one process.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import ExperimentConfig
from .depth_error import DepthErrorBands
from .domain import DomainData
from .preprocess import Preprocessor


@dataclass
class Predictions:
    """Per sample, in the order evaluated: the decoded boxes, the evaluated ground truth and the sample's meta
    (token, cameras, raw ego-frame GT)."""

    preds: list[dict] = field(default_factory=list)
    gts: list[dict] = field(default_factory=list)
    metas: list[dict] = field(default_factory=list)

    def extend(self, other: "Predictions") -> "Predictions":
        self.preds += other.preds
        self.gts += other.gts
        self.metas += other.metas
        return self


@torch.no_grad()
def predict(model: torch.nn.Module, hooks, cfg: ExperimentConfig, domain: DomainData, indices,
            device: torch.device, autocast=contextlib.nullcontext) -> tuple[Predictions, DepthErrorBands, tuple]:
    """The model's predictions on ``domain``'s samples ``indices`` (batches of ``train.batch_size``), the depth
    error by distance band and the input (H, W) they ran at. ``autocast``: a callable giving the context the
    forward runs in (bf16 on CUDA)."""
    pre = Preprocessor(cfg, domain.rig, device, hooks)
    model.eval()
    out_p, depth_err = Predictions(), DepthErrorBands()
    bs = max(1, cfg.train.batch_size)
    indices = [int(i) for i in indices]
    for s in range(0, len(indices), bs):
        items = [domain.dataset[i] for i in indices[s: s + bs]]
        batch = pre(items, model.stride, with_depth_targets=True)
        with autocast():
            out = model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                        depth_scale=batch.depth_scale, camera_digest=batch.camera_digest)
        depth_err.add(out["depth_logits"], batch.depth_targets, hooks.bin_values(), batch.depth_scale)
        dets = model.decode(out, score_threshold=cfg.train.eval_score_threshold)
        if cfg.data.camera_visible_gt:  # predictions no camera sees count neither way (docs/evaluation.md)
            from ..eval.visibility import keep_visible

            dets = [keep_visible(det, meta["cameras"]) for det, meta in zip(dets, batch.meta)]
        for det, meta in zip(dets, batch.meta):
            out_p.preds.append({"sample_token": meta["sample_token"],
                                **{k: v.float().cpu().numpy() for k, v in det.items()}})
            # the GT boxes as a predictions file stores them (float32): a report recomputed from the file is this one
            out_p.gts.append({"sample_token": meta["sample_token"],
                              **{k: np.asarray(meta[f"gt_{k}"], dtype=np.float32)
                                 for k in ("centers", "sizes", "yaws", "velocities")},
                              "labels": meta["gt_labels"], "attributes": meta["gt_attributes"],
                              **{k: meta[f"gt_{k}"] for k in ("num_lidar_pts", "num_radar_pts")
                                 if meta.get(f"gt_{k}") is not None}})
            out_p.metas.append(meta)
    return out_p, depth_err, tuple(pre.input_hw)


def score(model: torch.nn.Module, domain: DomainData, p: Predictions) -> dict:
    """The detection report of every sample's predictions ``p`` (:func:`dgbev_warp.eval.metrics.evaluate_detections`):
    velocity where the model predicts it and the GT has it; attributes (and so the official NDS) where the GT has
    them, the predicted ones chosen from the predicted speed (:mod:`dgbev_warp.eval.attributes`)."""
    from ..eval.attributes import VEHICLE_ATTRIBUTES, vehicle_attributes
    from ..eval.metrics import EvalConfig, evaluate_detections

    with_vel = bool(domain.has_velocity and model.dims.with_velocity)
    with_attr = bool(domain.dataset.has_attributes and domain.format in VEHICLE_ATTRIBUTES and p.gts
                     and all(g["attributes"] is not None for g in p.gts))
    if with_attr:
        for pred in p.preds:
            vel = pred.get("velocities") if model.dims.with_velocity else None
            pred["attributes"] = vehicle_attributes(domain.format, vel, len(pred["scores"]))
    report = evaluate_detections(p.preds, p.gts, class_names=domain.class_names,
                                 cfg=EvalConfig(with_velocity=with_vel, with_attributes=with_attr, max_range=50.0))
    report["num_samples"] = len(p.preds)
    return report


def evaluate(model: torch.nn.Module, domain: DomainData, cfg: ExperimentConfig, hooks, device: torch.device,
             max_samples: int | None = None, autocast=contextlib.nullcontext) -> tuple[dict, Predictions]:
    """``(report, predictions)`` of ``model`` on ``domain``'s samples (the first ``max_samples`` of them, else all
    its dataset holds), in one process: the detection metrics, the input size and the depth error by band."""
    n = len(domain.dataset) if max_samples is None else min(len(domain.dataset), int(max_samples))
    p, depth_err, input_hw = predict(model, hooks, cfg, domain, np.arange(n), device, autocast)
    report = score(model, domain, p)
    report["input_size"] = list(input_hw)
    report["depth_abs_rel"] = depth_err.result()
    return report, p
