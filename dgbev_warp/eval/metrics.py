"""nuScenes detection metrics on any dataset (nuScenes, Lyft, Waymo, synthetic), plus the DG-BEV paper's NDS*.

The matching and metric algorithm is the nuscenes-devkit's own (``nuscenes.eval.detection.algo.accumulate``,
``calc_ap``, ``calc_tp``): greedy matching by descending score on xy centre distance at 0.5 / 1 / 2 / 4 m, precision
interpolated linearly on 101 recall points, AP over recall > min_recall with precision − min_precision clipped at 0
and renormalised, TP errors averaged over recall (min_recall, max recall] at the 2 m threshold.

What we do instead of the devkit (which needs a ``NuScenes`` instance for these steps):

* **Range / point filter** (``filter_eval_boxes``): done here in the ego frame. A box (GT or prediction) is kept iff
  ``hypot(x, y) < range`` (strict, the devkit's rule; the range is ``EvalConfig.max_range`` or its per-class
  ``class_range`` entry) and, for GT with ``num_lidar_pts`` given, ``num_lidar_pts + num_radar_pts != 0`` (the
  devkit's ``num_pts``; ``num_radar_pts`` counts as 0 when not given, as for Waymo, which has no radar). The
  devkit's bike-rack filter (nuScenes map annotations) is not applied.
* **Class names**: ``DetectionBox`` only accepts the ten nuScenes detection names. We evaluate each of our classes on
  its own (``accumulate`` only ever compares boxes of one class, so this is exactly equivalent) and give its boxes a
  *surrogate* devkit name: the class's own name when it is a nuScenes detection name (so ``"barrier"`` keeps the
  devkit's π yaw period), otherwise ``"car"`` (2π period). Reports use our names.
* **Per-class NaN rules** of ``DetectionEval.evaluate`` are kept by name: ``traffic_cone`` has no AOE/AVE/AAE,
  ``barrier`` no AVE/AAE.
* **Attributes**: ``DetectionBox`` only accepts the eight nuScenes attribute names; ``attr_acc`` only tests equality,
  so any other attribute strings are mapped one-to-one onto devkit names (at most eight distinct strings).

Convention: all boxes in each sample's ego frame (x forward, y left, z up); sizes ``(l, w, h)``; yaw about +z from +x.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np

from dgbev_warp.eval.boxes import class_eval_boxes, normalize_boxes
from dgbev_warp.eval.heading import heading_stats, merge_heading_stats
from dgbev_warp.eval.nds_star import nds, nds_star

# TP metric names of the devkit → our short names.
_TP = (("trans_err", "ATE"), ("scale_err", "ASE"), ("orient_err", "AOE"), ("vel_err", "AVE"), ("attr_err", "AAE"))
# DetectionEval.evaluate: metrics that are undefined for these classes.
_NAN_TP = {"traffic_cone": {"attr_err", "vel_err", "orient_err"}, "barrier": {"attr_err", "vel_err"}}
# devkit names whose yaw has a π period (barrier) or no AOE (traffic_cone): left out of the heading diagnostic
_PI_OR_NO_YAW_PERIOD = ("barrier", "traffic_cone")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings; defaults equal the devkit's ``detection_cvpr_2019`` config with a 50 m range.

    ``with_velocity`` / ``with_attributes`` switch mAVE / mAAE (and with both, NDS) on; they need velocity labels /
    ``attributes`` lists in every sample dict. ``class_range`` overrides ``max_range`` per class name (e.g.
    :data:`NUSCENES_CLASS_RANGE` for the ten-class nuScenes benchmark).
    """

    with_velocity: bool = False
    with_attributes: bool = False
    max_range: float = 50.0
    class_range: Mapping[str, float] | None = None
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5

    def __post_init__(self):
        if not (self.max_range > 0):
            raise ValueError(f"EvalConfig.max_range must be > 0 metres, got {self.max_range}")
        if self.class_range is not None:
            for k, v in self.class_range.items():
                if not (isinstance(k, str) and v > 0):
                    raise ValueError(f"EvalConfig.class_range must map class names to ranges > 0, got {k!r}: {v!r}")
        if not self.dist_ths or any(not (t > 0) for t in self.dist_ths):
            raise ValueError(f"EvalConfig.dist_ths must be positive distances, got {self.dist_ths}")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(f"EvalConfig.dist_th_tp ({self.dist_th_tp}) must be one of dist_ths {self.dist_ths}")
        if not (0 <= self.min_recall <= 1):
            raise ValueError(f"EvalConfig.min_recall must be in [0, 1], got {self.min_recall}")
        if not (0 <= self.min_precision < 1):
            raise ValueError(f"EvalConfig.min_precision must be in [0, 1), got {self.min_precision}")
        if not (self.max_boxes_per_sample >= 1):  # (NaN compares False: it would turn the limit off)
            raise ValueError(f"EvalConfig.max_boxes_per_sample must be >= 1, got {self.max_boxes_per_sample}")

    def range_of(self, class_name: str) -> float:
        if self.class_range is not None and class_name in self.class_range:
            return float(self.class_range[class_name])
        return float(self.max_range)

    @staticmethod
    def nuscenes() -> "EvalConfig":
        """The full nuScenes detection benchmark: velocities, attributes, per-class ranges 50/40/30 m."""
        return EvalConfig(with_velocity=True, with_attributes=True, class_range=dict(NUSCENES_CLASS_RANGE))


# detection_cvpr_2019.json class_range
NUSCENES_CLASS_RANGE = {"car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
                        "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0}


def surrogate_name(class_name: str) -> str:
    """The devkit detection name our class is evaluated under (see module docstring)."""
    from nuscenes.eval.detection.constants import DETECTION_NAMES

    return class_name if class_name in DETECTION_NAMES else "car"


def _attribute_map(samples: list[dict]) -> dict[str, str]:
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES

    names = sorted({a for s in samples for a in s["attributes"] if a})
    if all(a in ATTRIBUTE_NAMES for a in names):
        return {a: a for a in names}
    if len(names) > len(ATTRIBUTE_NAMES):
        raise ValueError(f"at most {len(ATTRIBUTE_NAMES)} distinct attribute names can be evaluated (the devkit's "
                         f"attribute set), got {len(names)}: {names[:12]}")
    return {a: ATTRIBUTE_NAMES[i] for i, a in enumerate(names)}


def _normalize_all(items, what: str, num_classes: int, is_gt: bool, cfg: EvalConfig) -> list[dict]:
    if not isinstance(items, (list, tuple)):
        raise TypeError(f"{what} must be a list of per-sample dicts, got {type(items).__name__}")
    out, seen = [], set()
    for i, d in enumerate(items):
        s = normalize_boxes(d, f"{what}[{i}]", num_classes, is_gt, cfg.with_velocity, cfg.with_attributes)
        if s["sample_token"] in seen:
            raise ValueError(f"{what}: sample_token {s['sample_token']!r} appears more than once")
        seen.add(s["sample_token"])
        if not is_gt and len(s["labels"]) > cfg.max_boxes_per_sample:
            raise ValueError(f"{what}[{i}] (sample {s['sample_token']!r}) has {len(s['labels'])} boxes; at most "
                             f"EvalConfig.max_boxes_per_sample={cfg.max_boxes_per_sample} are allowed (devkit rule)")
        out.append(s)
    return out


def _mean(values: Sequence[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return float(np.mean(vals)) if vals else math.nan


def evaluate_detections(predictions: list[dict], ground_truth: list[dict], class_names: Sequence[str],
                        cfg: EvalConfig | None = None) -> dict:
    """nuScenes detection metrics of ``predictions`` against ``ground_truth`` for the classes ``class_names``.

    Convention: ego frame of each sample (x forward, y left, z up); sizes (l, w, h); yaw about +z from +x.

    predictions: one dict per sample: sample_token, centers [K,3], sizes [K,3], yaws [K], scores [K], labels [K]
        (0..C-1), velocities [K,2] (needed with ``cfg.with_velocity``), attributes list[str] (with
        ``cfg.with_attributes``). Tensors, numpy arrays or lists.
    ground_truth: one dict per sample, same keys without scores; labels [M] may be -1 (not evaluated);
        num_lidar_pts [M] and num_radar_pts [M] optional point counts (-1 = unknown LiDAR count): a box is dropped
        when ``num_lidar_pts + num_radar_pts == 0`` (the devkit's rule; radar counts as 0 when not given, nothing is
        dropped without ``num_lidar_pts``); attribute '' = none (ignored in AAE).
    The two lists must cover the same sample tokens (devkit rule).

    Returns dict: mAP, mATE, mASE, mAOE, (mAVE, mAAE when enabled), NDS (both enabled, else None), NDS_star,
    heading (:mod:`dgbev_warp.eval.heading`'s diagnostic over the 2π-period classes), per_class {name: {AP: {dist_th:
    ap}, mAP, ATE, ASE, AOE, (AVE, AAE), heading, num_gt, num_pred}}, counts, class_names, config.
    """
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp

    cfg = EvalConfig() if cfg is None else cfg
    if not isinstance(cfg, EvalConfig):
        raise TypeError(f"cfg must be an EvalConfig, got {type(cfg).__name__}")
    class_names = list(class_names)
    if not class_names or not all(isinstance(c, str) and c for c in class_names):
        raise ValueError(f"class_names must be a non-empty list of class-name strings, got {class_names!r}")
    if len(set(class_names)) != len(class_names):
        raise ValueError(f"class_names must be distinct, got {class_names!r}")
    preds = _normalize_all(predictions, "predictions", len(class_names), False, cfg)
    gts = _normalize_all(ground_truth, "ground_truth", len(class_names), True, cfg)
    if not gts:
        raise ValueError("ground_truth is empty: nothing to evaluate")
    pred_tokens, gt_tokens = {s["sample_token"] for s in preds}, {s["sample_token"] for s in gts}
    if pred_tokens != gt_tokens:
        missing, extra = sorted(gt_tokens - pred_tokens), sorted(pred_tokens - gt_tokens)
        raise ValueError("predictions and ground_truth must cover the same samples (add an empty prediction dict "
                         f"for samples without detections): missing predictions for {missing[:5]}, predictions for "
                         f"unknown samples {extra[:5]}")
    attr_map = _attribute_map(gts + preds) if cfg.with_attributes else {}
    tp_used = [(m, short) for m, short in _TP
               if (m != "vel_err" or cfg.with_velocity) and (m != "attr_err" or cfg.with_attributes)]

    per_class, counts = {}, dict(samples=len(gts), gt_total=0, gt_ignored_label=0, gt_out_of_range=0,
                                  gt_no_points=0, gt_evaluated=0, pred_total=0, pred_out_of_range=0,
                                  pred_evaluated=0)
    counts["gt_total"] = int(sum(len(s["labels"]) for s in gts))
    counts["gt_ignored_label"] = int(sum((s["labels"] < 0).sum() for s in gts))
    counts["pred_total"] = int(sum(len(s["labels"]) for s in preds))
    for ci, name in enumerate(class_names):
        dname, rng = surrogate_name(name), cfg.range_of(name)
        gt_boxes, gc = class_eval_boxes(gts, ci, dname, rng, attr_map, is_gt=True)
        pred_boxes, pc = class_eval_boxes(preds, ci, dname, rng, attr_map, is_gt=False)
        for k in ("out_of_range", "no_points"):
            counts[f"gt_{k}"] += gc[k]
        counts["gt_evaluated"] += gc["kept"]
        counts["pred_out_of_range"] += pc["out_of_range"]
        counts["pred_evaluated"] += pc["kept"]
        aps, md_tp = {}, None
        for th in cfg.dist_ths:
            md = accumulate(gt_boxes, pred_boxes, dname, center_distance, th)
            aps[float(th)] = float(calc_ap(md, cfg.min_recall, cfg.min_precision))
            if th == cfg.dist_th_tp:
                md_tp = md
        entry = dict(AP=aps, mAP=float(np.mean(list(aps.values()))), num_gt=gc["kept"], num_pred=pc["kept"])
        for metric, short in tp_used:
            undefined = metric in _NAN_TP.get(name, ())
            entry[short] = math.nan if undefined else float(calc_tp(md_tp, cfg.min_recall, metric))
        if surrogate_name(name) not in _PI_OR_NO_YAW_PERIOD:
            entry["heading"] = heading_stats(gt_boxes, pred_boxes, cfg.dist_th_tp)
        per_class[name] = entry

    report = dict(mAP=float(np.mean([per_class[c]["mAP"] for c in class_names])))
    for _, short in tp_used:
        report["m" + short] = _mean([per_class[c][short] for c in class_names])
    report["NDS_star"] = nds_star(report["mAP"], report["mATE"], report["mASE"], report["mAOE"])
    report["NDS"] = (nds(report["mAP"], report["mATE"], report["mASE"], report["mAOE"], report["mAVE"],
                         report["mAAE"], mean_ap_weight=cfg.mean_ap_weight)
                     if cfg.with_velocity and cfg.with_attributes else None)
    # diagnostic, not a devkit metric: front/back swaps and the axis error (dgbev_warp.eval.heading)
    report["heading"] = merge_heading_stats([e["heading"] for e in per_class.values() if "heading" in e])
    report["per_class"] = per_class
    report["counts"] = counts
    report["class_names"] = class_names
    report["config"] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in asdict(cfg).items()}
    return report


_COLUMNS = {"mAP": "mAP", "mATE": "mATE", "mASE": "mASE", "mAOE": "mAOE", "mAVE": "mAVE", "mAAE": "mAAE",
            "NDS": "NDS", "NDS_star": "NDS*"}


def format_table(reports: Mapping[str, dict],
                 columns: Sequence[str] = ("mAP", "mATE", "mASE", "mAOE", "NDS_star")) -> str:
    """A Table-1-like text table: one row per report (method / domain), the given metric columns, 3 decimals.

    A metric a report lacks (e.g. NDS without velocity/attributes) prints as ``-``.
    """
    for c in columns:
        if c not in _COLUMNS:
            raise ValueError(f"format_table: unknown column {c!r}; choose from {list(_COLUMNS)}")
    rows = [[str(name)] + [_fmt(rep.get(c)) for c in columns] for name, rep in reports.items()]
    header = ["Method"] + [_COLUMNS[c] for c in columns]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                                 for i, (cell, w) in enumerate(zip(cells, widths))) + " |"

    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(header), sep] + [line(r) for r in rows])


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{float(v):.3f}"
