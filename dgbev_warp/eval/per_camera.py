"""Per-camera detection numbers: the metrics restricted to the boxes one camera sees.

Definition (``docs/evaluation.md``): for camera ``c`` of a sample, a box (GT or predicted) belongs to ``c`` when its
centre projects into ``c``'s image with positive depth; the camera's mAP / mATE / mASE / mAOE / NDS* are
:func:`~dgbev_warp.eval.metrics.evaluate_detections` over every sample with GT and predictions both restricted that
way (same 50 m range, no velocity or attribute terms: NDS* does not use them). A box seen by two cameras counts for
both.

Convention:
    * boxes in the sample's ego frame; ``sensor2ego`` maps OpenCV camera axes to ego (``p_ego = R p_cam + t``);
      ``intrinsics`` map camera coordinates to pixels of a ``width × height`` image whose pixel centres are integers,
      so the image is ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.
"""
from __future__ import annotations

import numpy as np

from ..rigs.rig import centres_in_camera
from .metrics import EvalConfig, evaluate_detections


def _subset(boxes: dict, mask: np.ndarray) -> dict:
    out = {}
    for k, v in boxes.items():
        if k == "sample_token" or v is None:
            out[k] = v
        elif isinstance(v, (list, tuple)):
            out[k] = [x for x, m in zip(v, mask) if m]
        else:
            out[k] = np.asarray(v)[mask]
    return out


def per_camera_reports(predictions: list[dict], ground_truth: list[dict], samples_meta: list[dict],
                       class_names, max_range: float = 50.0) -> dict[str, dict]:
    """``{camera name: report}`` (module docstring) from the lists of a predictions file
    (:func:`dgbev_warp.viz.io.load_predictions`): ``samples_meta[i]["cameras"]`` holds each camera's ``name``,
    ``intrinsics``, ``sensor2ego``, ``width`` and ``height``; cameras in the order of the first sample."""
    if not (len(predictions) == len(ground_truth) == len(samples_meta)):
        raise ValueError(f"per_camera_reports: {len(predictions)} predictions, {len(ground_truth)} ground truths and "
                         f"{len(samples_meta)} sample metas; expected one of each per sample")
    names = [c["name"] for c in samples_meta[0]["cameras"]] if samples_meta else []
    cfg = EvalConfig(with_velocity=False, with_attributes=False, max_range=max_range)
    reports = {}
    for name in names:
        preds, gts = [], []
        for p, g, m in zip(predictions, ground_truth, samples_meta):
            cam = next((c for c in m["cameras"] if c["name"] == name), None)
            if cam is None:
                raise ValueError(f"per_camera_reports: sample {m.get('sample_token')} has no camera {name!r}")
            see = [centres_in_camera(b["centers"], np.asarray(cam["intrinsics"]), np.asarray(cam["sensor2ego"]),
                                     int(cam["width"]), int(cam["height"])) for b in (p, g)]
            preds.append(_subset(p, see[0]))
            gts.append(_subset(g, see[1]))
        rep = evaluate_detections(preds, gts, class_names=class_names, cfg=cfg)
        rep["num_gt"] = int(sum(int((np.asarray(g["labels"]) >= 0).sum()) for g in gts))
        reports[name] = rep
    return reports
