"""Orientation diagnostic: is the box *axis* learned, and is the *heading* (front against back) learned?

The devkit's AOE is the yaw error in ``[0, π]`` (2π period), averaged over the recall curve. A detector that finds
each vehicle's axis but guesses its front and back at random scores AOE ≈ π/2, the same as one that knows nothing
about orientation. This diagnostic separates the two on the devkit's own true-positive matches (greedy by descending
score, xy centre distance below ``dist_th``, the algorithm of ``nuscenes.eval.detection.algo.accumulate``):

* ``flip_rate``: the fraction of true positives whose yaw error exceeds π/2 (front and back swapped);
* ``axis_err``: the mean of ``min(e, π − e)`` over the true positives (the error of the axis alone, in radians);
* ``yaw_err``: the mean yaw error ``e`` over the same true positives (not recall-averaged, so not equal to AOE).

Only classes with a 2π yaw period enter (the devkit gives ``barrier`` a π period and ``traffic_cone`` no AOE).

Convention: yaw about +z from +x in each sample's ego frame; errors in radians.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["heading_stats", "merge_heading_stats"]


def heading_stats(gt_boxes, pred_boxes, dist_th: float = 2.0) -> dict:
    """``{"tp", "flip_rate", "axis_err", "yaw_err"}`` of one class's devkit ``EvalBoxes`` (GT and predictions).

    ``tp`` is the number of true positives at ``dist_th``; the rates are NaN when it is 0.
    """
    from nuscenes.eval.common.utils import center_distance, yaw_diff

    preds = [b for token in pred_boxes.sample_tokens for b in pred_boxes[token]]
    order = np.argsort([-b.detection_score for b in preds], kind="stable")  # the devkit's sort
    taken: set[tuple[str, int]] = set()
    errs = []
    for i in order:
        p = preds[int(i)]
        best, best_d = None, math.inf
        for j, g in enumerate(gt_boxes[p.sample_token]):
            if (p.sample_token, j) in taken:
                continue
            d = center_distance(g, p)
            if d < best_d:
                best, best_d = j, d
        if best is not None and best_d < dist_th:
            taken.add((p.sample_token, best))
            errs.append(abs(yaw_diff(gt_boxes[p.sample_token][best], p, period=2 * math.pi)))
    return _summary(np.asarray(errs, dtype=np.float64))


def merge_heading_stats(per_class: list[dict]) -> dict:
    """The true-positive-weighted mean of several classes' :func:`heading_stats`."""
    per_class = [s for s in per_class if s["tp"] > 0]
    n = sum(s["tp"] for s in per_class)
    if n == 0:
        return _summary(np.zeros(0))
    return {"tp": int(n), **{k: float(sum(s[k] * s["tp"] for s in per_class) / n)
                            for k in ("flip_rate", "axis_err", "yaw_err")}}


def _summary(e: np.ndarray) -> dict:
    if e.size == 0:
        return {"tp": 0, "flip_rate": math.nan, "axis_err": math.nan, "yaw_err": math.nan}
    return {"tp": int(e.size), "flip_rate": float(np.mean(e > math.pi / 2)),
            "axis_err": float(np.mean(np.minimum(e, math.pi - e))), "yaw_err": float(np.mean(e))}
