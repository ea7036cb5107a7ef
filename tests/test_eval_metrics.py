"""Metric parity on hand-built box sets; every expected number is derived by hand from the devkit's definitions.

Devkit definitions used in the comments (nuscenes-devkit 1.2.0, ``eval/detection/algo.py``):
* precision p_k = TP_k / (TP_k + FP_k) and recall r_k = TP_k / npos along predictions sorted by descending score;
  precision is linearly interpolated onto the 101 recall points r_i = i/100 (``np.interp``, left = p_0, right = 0);
* AP = mean_{i=11..100} max(0, p(r_i) − 0.1) / (1 − 0.1)   (min_recall 0.1 excludes i <= 10, min_precision 0.1);
* TP error = mean_{i=11..L} e(r_i), L = last recall point with non-zero interpolated confidence, e = cumulative mean of
  the matched errors at 2 m, re-sampled at the interpolated confidence.
"""
import math

import numpy as np
import pytest
import torch

from dgbev_warp.eval import EvalConfig, evaluate_detections, format_table, nds, nds_star
from dgbev_warp.eval.boxes import lwh_to_wlh, to_detection_box, yaw_to_quaternion

SIZE = [4.0, 2.0, 1.5]  # (l, w, h)


def gt(token, centers, yaws=None, labels=None, sizes=None, **extra):
    n = len(centers)
    d = dict(sample_token=token, centers=np.asarray(centers, float).reshape(n, 3),
             sizes=np.asarray(sizes if sizes is not None else [SIZE] * n, float).reshape(n, 3),
             yaws=np.asarray(yaws if yaws is not None else [0.0] * n, float),
             labels=np.asarray(labels if labels is not None else [0] * n, np.int64))
    d.update(extra)
    return d


def pred(token, centers, scores, yaws=None, labels=None, sizes=None, **extra):
    d = gt(token, centers, yaws, labels, sizes, **extra)
    d["scores"] = np.asarray(scores, float)
    return d


# four well separated vehicles in two samples
GT_CENTERS = {"s0": [[10.0, 0.0, 0.8], [20.0, 8.0, 0.8]], "s1": [[-15.0, 3.0, 0.8], [5.0, -25.0, 0.8]]}
GT_YAWS = {"s0": [0.0, 1.0], "s1": [-2.0, 3.0]}


def perfect_set(offset=(0.0, 0.0, 0.0), yaw_delta=0.0, size=None):
    gts, preds = [], []
    score = 0.9
    for tok, cs in GT_CENTERS.items():
        gts.append(gt(tok, cs, GT_YAWS[tok]))
        pc = np.asarray(cs) + np.asarray(offset)
        scores = [score, score - 0.05]
        score -= 0.1
        preds.append(pred(tok, pc, scores, np.asarray(GT_YAWS[tok]) + yaw_delta,
                          sizes=None if size is None else [size] * len(cs)))
    return preds, gts


def test_defaults_equal_devkit_detection_config():
    from nuscenes.eval.detection.config import config_factory

    dk = config_factory("detection_cvpr_2019")
    cfg = EvalConfig()
    assert list(cfg.dist_ths) == dk.dist_ths and cfg.dist_th_tp == dk.dist_th_tp
    assert cfg.min_recall == dk.min_recall and cfg.min_precision == dk.min_precision
    assert cfg.max_boxes_per_sample == dk.max_boxes_per_sample and cfg.mean_ap_weight == dk.mean_ap_weight
    assert EvalConfig.nuscenes().class_range == {k: float(v) for k, v in dk.class_range.items()}


def test_box_conversion_wlh_and_quaternion():
    from nuscenes.eval.common.utils import quaternion_yaw
    from pyquaternion import Quaternion

    assert lwh_to_wlh([4.0, 2.0, 1.5]) == (2.0, 4.0, 1.5)
    for yaw in (0.0, 0.7, -2.5, 3.1):
        assert quaternion_yaw(Quaternion(yaw_to_quaternion(yaw))) == pytest.approx(yaw, abs=1e-12)
    b = to_detection_box("t", [1.0, 2.0, 3.0], [4.0, 2.0, 1.5], 0.5, [1.0, -1.0], "car", score=0.3)
    assert b.size == (2.0, 4.0, 1.5) and b.translation == (1.0, 2.0, 3.0)
    assert b.ego_dist == pytest.approx(math.hypot(1.0, 2.0))
    # the box's heading (+x of the box) points at yaw in the ego frame
    v = Quaternion(b.rotation).rotate([1.0, 0.0, 0.0])
    assert v[0] == pytest.approx(math.cos(0.5)) and v[1] == pytest.approx(math.sin(0.5))


def test_perfect_predictions():
    preds, gts = perfect_set()
    r = evaluate_detections(preds, gts, ["vehicle"])
    # every prediction is a TP: p(r) = 1 at all 101 points (left-extrapolated below r=1/4) →
    # AP = mean_{90 points}(1 − 0.1) / 0.9 = 1 at every threshold
    assert r["per_class"]["vehicle"]["AP"] == {th: pytest.approx(1.0) for th in (0.5, 1.0, 2.0, 4.0)}
    assert r["mAP"] == pytest.approx(1.0)
    assert r["mATE"] == pytest.approx(0.0, abs=1e-12)
    assert r["mASE"] == pytest.approx(0.0, abs=1e-12)
    assert r["mAOE"] == pytest.approx(0.0, abs=1e-7)  # quaternion round trip
    # NDS* = (3·1 + 3·(1 − 0)) / 6 = 1
    assert r["NDS_star"] == pytest.approx(1.0)
    assert r["NDS"] is None and "mAVE" not in r and "mAAE" not in r
    assert r["counts"]["gt_evaluated"] == 4 and r["counts"]["pred_evaluated"] == 4


def test_perfect_predictions_accept_torch_tensors():
    preds, gts = perfect_set()
    tp = [{k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in d.items()} for d in preds]
    tg = [{k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in d.items()} for d in gts]
    assert evaluate_detections(tp, tg, ["vehicle"])["mAP"] == pytest.approx(1.0)


def test_translation_offset():
    preds, gts = perfect_set(offset=(0.3, 0.0, 0.0))
    r = evaluate_detections(preds, gts, ["vehicle"])
    # 0.3 m < 0.5 m: all matches at every threshold, ATE = mean of constant 0.3
    assert r["mAP"] == pytest.approx(1.0)
    assert r["mATE"] == pytest.approx(0.3)
    # z offsets are ignored (xy centre distance)
    r = evaluate_detections(perfect_set(offset=(0.0, 0.0, 0.9))[0], gts, ["vehicle"])
    assert r["mATE"] == pytest.approx(0.0, abs=1e-12)


def test_translation_offset_between_thresholds():
    preds, gts = perfect_set(offset=(0.0, 0.7, 0.0))
    r = evaluate_detections(preds, gts, ["vehicle"])
    aps = r["per_class"]["vehicle"]["AP"]
    # 0.7 m: no match at 0.5 m (AP 0), all matched at 1, 2, 4 m (AP 1) → mAP = (0 + 1 + 1 + 1) / 4 = 0.75
    assert aps[0.5] == pytest.approx(0.0, abs=1e-12) and aps[1.0] == pytest.approx(1.0)
    assert r["mAP"] == pytest.approx(0.75)
    assert r["mATE"] == pytest.approx(0.7)  # TP errors at 2 m
    # NDS* = (3·0.75 + (1 − 0.7) + 1 + 1) / 6 = 4.55 / 6
    assert r["NDS_star"] == pytest.approx(4.55 / 6, abs=1e-7)


def test_scale_error():
    # l scaled by 1.25: aligned intersection = GT volume V, union = 1.25 V → IoU 0.8, ASE = 0.2
    preds, gts = perfect_set(size=[5.0, 2.0, 1.5])
    assert evaluate_detections(preds, gts, ["vehicle"])["mASE"] == pytest.approx(0.2)
    # all dims × 0.8: IoU = 0.8³ = 0.512, ASE = 0.488
    preds, gts = perfect_set(size=[3.2, 1.6, 1.2])
    r = evaluate_detections(preds, gts, ["vehicle"])
    assert r["mASE"] == pytest.approx(0.488)
    assert r["mAP"] == pytest.approx(1.0) and r["mATE"] == pytest.approx(0.0, abs=1e-12)


def test_yaw_error_and_wrap():
    preds, gts = perfect_set(yaw_delta=0.4)
    assert evaluate_detections(preds, gts, ["vehicle"])["mAOE"] == pytest.approx(0.4, abs=1e-7)
    # GT yaw 3.0, prediction −3.0: the smallest angle between them is 2π − 6 ≈ 0.2832
    g = [gt("a", [[10.0, 0.0, 0.0]], [3.0])]
    p = [pred("a", [[10.0, 0.0, 0.0]], [0.5], [-3.0])]
    assert evaluate_detections(p, g, ["vehicle"])["mAOE"] == pytest.approx(2 * math.pi - 6.0, abs=1e-7)
    # an opposite heading is an error of π for vehicles ...
    p = [pred("a", [[10.0, 0.0, 0.0]], [0.5], [3.0 - math.pi + 0.1])]
    assert evaluate_detections(p, g, ["vehicle"])["mAOE"] == pytest.approx(math.pi - 0.1, abs=1e-7)
    # ... but only 0.1 for barriers (devkit period π)
    assert evaluate_detections(p, g, ["barrier"])["mAOE"] == pytest.approx(0.1, abs=1e-7)


def test_half_recall_with_ranked_false_positive():
    # 4 GT. Predictions by score: 0.95 FP (far from everything), 0.9 TP (0.2 m off), 0.8 TP (0.4 m off); 2 GT missed.
    g = [gt("a", [[10, 0, 0], [20, 5, 0], [-10, 3, 0], [5, -20, 0]])]
    p = [pred("a", [[30, 30, 0], [10.2, 0, 0], [20.4, 5, 0]], [0.95, 0.9, 0.8])]
    r = evaluate_detections(p, g, ["vehicle"])
    # recall r = [0, 1/4, 1/2], precision p = [0, 1/2, 2/3]; interpolated: p(x) = 2x on [0, .25],
    # 1/2 + (2/3)(x − .25) on [.25, .5], 0 beyond .5.
    # Σ_{i=11..25} (i/50 − 0.1) = 270/50 − 1.5 = 3.9
    # Σ_{i=26..50} (0.4 + (2/3)(i − 25)/100) = 10 + (2/300)·325 = 12.1666…
    # AP = (3.9 + 12.1666…) / 90 / 0.9
    expected_ap = (3.9 + 10 + 2 / 300 * 325) / 90 / 0.9
    assert expected_ap == pytest.approx(0.198354, abs=1e-6)
    for th in (0.5, 1.0, 2.0, 4.0):
        assert r["per_class"]["vehicle"]["AP"][th] == pytest.approx(expected_ap, abs=1e-9)
    # ATE: matched errors [0.2, 0.4] (score 0.9, 0.8) → cumulative mean [0.2, 0.3]; confidence interpolates 0.95→0.9
    # on recall [0, .25] and 0.9→0.8 on [.25, .5]; errors: 0.2 for i = 11..25, 0.2 + 0.004(i − 25) for i = 26..50.
    # ATE = (15·0.2 + 25·0.2 + 0.004·325) / 40 = 9.3 / 40 = 0.2325
    assert r["mATE"] == pytest.approx(9.3 / 40, abs=1e-9)


def test_half_recall_without_false_positive():
    # 4 GT, 2 exact TPs → r = [1/4, 1/2], p = [1, 1]: p(r_i) = 1 for i <= 50, 0 for i > 50.
    # AP = (40 · 0.9 + 50 · 0) / 90 / 0.9 = 4/9
    g = [gt("a", [[10, 0, 0], [20, 5, 0], [-10, 3, 0], [5, -20, 0]])]
    p = [pred("a", [[10, 0, 0], [20, 5, 0]], [0.9, 0.8])]
    r = evaluate_detections(p, g, ["vehicle"])
    assert r["mAP"] == pytest.approx(4 / 9, abs=1e-9)


def test_boxes_beyond_range_are_ignored():
    g = [gt("a", [[10, 0, 0], [40, 35, 0], [60, 0, 0]])]  # hypot(40, 35) = 53.2 m: out although |x|, |y| < 50
    p = [pred("a", [[10, 0, 0], [55, 1, 0], [0, -70, 0]], [0.5, 0.99, 0.98])]  # out-of-range high-score FPs
    r = evaluate_detections(p, g, ["vehicle"])
    assert r["mAP"] == pytest.approx(1.0)
    assert r["counts"]["gt_out_of_range"] == 2 and r["counts"]["pred_out_of_range"] == 2
    # with a 100 m range the far boxes count: recall 1/3 with FPs first → much lower AP
    r = evaluate_detections(p, g, ["vehicle"], EvalConfig(max_range=100.0))
    assert r["mAP"] < 0.2
    # per-class range override
    r = evaluate_detections(p, g, ["vehicle"], EvalConfig(max_range=100.0, class_range={"vehicle": 50.0}))
    assert r["mAP"] == pytest.approx(1.0)


def test_gt_without_lidar_points_is_dropped():
    g = [gt("a", [[10, 0, 0], [20, 0, 0]], num_lidar_pts=[5, 0])]
    p = [pred("a", [[10, 0, 0]], [0.5])]
    r = evaluate_detections(p, g, ["vehicle"])
    assert r["mAP"] == pytest.approx(1.0) and r["counts"]["gt_no_points"] == 1
    g[0]["num_lidar_pts"] = [5, 3]  # now the second GT is a miss: recall 1/2 → AP = 40·0.9/90/0.9 = 4/9
    assert evaluate_detections(p, g, ["vehicle"])["mAP"] == pytest.approx(4 / 9)


def test_gt_with_radar_points_only_is_kept():
    """The devkit's point count is num_lidar_pts + num_radar_pts: a radar-only GT box is evaluated."""
    g = [gt("a", [[10, 0, 0], [20, 0, 0], [30, 0, 0]], num_lidar_pts=[5, 0, 0], num_radar_pts=[0, 2, 0])]
    p = [pred("a", [[10, 0, 0]], [0.5])]
    r = evaluate_detections(p, g, ["vehicle"])
    # the radar-only GT is a miss (recall 1/2 → AP 4/9, as above); the box without any points is dropped
    assert r["mAP"] == pytest.approx(4 / 9) and r["counts"]["gt_no_points"] == 1 and r["counts"]["gt_evaluated"] == 2
    p = [pred("a", [[10, 0, 0], [20, 0, 0]], [0.5, 0.4])]
    assert evaluate_detections(p, g, ["vehicle"])["mAP"] == pytest.approx(1.0)
    g[0]["num_lidar_pts"] = [-1, -1, -1]  # unknown LiDAR counts: nothing is dropped, whatever radar says
    assert evaluate_detections(p, g, ["vehicle"])["counts"]["gt_no_points"] == 0


def test_empty_predictions():
    preds, gts = perfect_set()
    empty = [pred(d["sample_token"], np.zeros((0, 3)), []) for d in gts]
    r = evaluate_detections(empty, gts, ["vehicle"])
    assert r["mAP"] == 0.0
    assert r["mATE"] == 1.0 and r["mASE"] == 1.0 and r["mAOE"] == 1.0
    assert r["NDS_star"] == 0.0


def test_two_classes_and_ignored_labels():
    g = [gt("a", [[10, 0, 0], [20, 5, 0], [15, -5, 0]], labels=[0, 1, -1])]
    # class 0 perfect; class 1 prediction 0.6 m off (misses at 0.5 m) and with a 0.3 rad yaw error
    p = [pred("a", [[10, 0, 0], [20.6, 5, 0]], [0.9, 0.8], yaws=[0, 0.3], labels=[0, 1])]
    r = evaluate_detections(p, g, ["vehicle", "pedestrian"])
    # class 1: at 0.5 m no match → AP 0; at 1/2/4 m one TP → AP 1, so its mAP = 0.75
    assert r["per_class"]["pedestrian"]["AP"][0.5] == pytest.approx(0.0, abs=1e-12)
    assert r["per_class"]["pedestrian"]["AP"][2.0] == pytest.approx(1.0)
    assert r["per_class"]["vehicle"]["mAP"] == pytest.approx(1.0)
    # mAP = (1 + 0.75) / 2
    assert r["mAP"] == pytest.approx(0.875)
    assert r["per_class"]["pedestrian"]["ATE"] == pytest.approx(0.6)
    assert r["mATE"] == pytest.approx(0.3) and r["mAOE"] == pytest.approx(0.15, abs=1e-7)
    assert r["counts"]["gt_ignored_label"] == 1


def test_velocity_and_attributes():
    g = [gt("a", [[10, 0, 0], [20, 5, 0]], velocities=[[1.0, 0.0], [0.0, 2.0]], attributes=["moving", "parked"])]
    p = [pred("a", [[10, 0, 0], [20, 5, 0]], [0.9, 0.8], velocities=[[1.0, 0.5], [0.0, 2.5]],
              attributes=["moving", "moving"])]
    cfg = EvalConfig(with_velocity=True, with_attributes=True)
    r = evaluate_detections(p, g, ["vehicle"], cfg)
    assert r["mAVE"] == pytest.approx(0.5)
    # attr errors [0, 1] → cumulative mean [0, 0.5]; r = [1/2, 1], confidence 0.9 for i <= 50 then 0.9→0.8:
    # errors 0 for i = 11..50 and 0.5 (i − 50)/50 for i = 51..100 → AAE = 0.01 · 1275 / 90
    assert r["mAAE"] == pytest.approx(12.75 / 90, abs=1e-9)
    # NDS = (5·1 + (1 − 0) + (1 − 0) + (1 − 0) + (1 − 0.5) + (1 − 12.75/90)) / 10
    assert r["NDS"] == pytest.approx((5 + 3 + 0.5 + 1 - 12.75 / 90) / 10, abs=1e-7)
    with pytest.raises(ValueError, match="attributes"):
        evaluate_detections([{k: v for k, v in p[0].items() if k != "attributes"}], g, ["vehicle"], cfg)


def test_nds_star_formula():
    # DG-BEV Table 1, nuScenes → Waymo, DG-BEV target row: (3·0.297 + (1−0.822) + (1−0.216) + (1−0.372)) / 6
    assert nds_star(0.297, 0.822, 0.216, 0.372) == pytest.approx((0.891 + 0.178 + 0.784 + 0.628) / 6)
    # errors above 1 contribute 0: Source Only row (0.040, 1.303, 0.265, 0.790) → (0.12 + 0 + 0.735 + 0.21) / 6
    assert nds_star(0.040, 1.303, 0.265, 0.790) == pytest.approx(1.065 / 6)
    assert nds_star(1.0, 0.0, 0.0, 0.0) == 1.0 and nds_star(0.0, 1.0, 1.0, 1.0) == 0.0
    # NDS = (5·0.5 + 0.5 + 0.8 + 0.7 + 0 + 0.9) / 10
    assert nds(0.5, 0.5, 0.2, 0.3, 1.5, 0.1) == pytest.approx(5.4 / 10)
    with pytest.raises(ValueError):
        nds_star(0.5, -0.1, 0.2, 0.3)


def test_format_table():
    txt = format_table({"Source Only": dict(mAP=0.04, mATE=1.303, mASE=0.265, mAOE=0.79, NDS_star=0.1775),
                        "DG-BEV": dict(mAP=0.297, mATE=0.822, mASE=0.216, mAOE=0.372, NDS_star=0.4136)})
    lines = txt.splitlines()
    assert lines[0].split("|")[1:-1] == [" Method      ", "   mAP ", "  mATE ", "  mASE ", "  mAOE ", "  NDS* "]
    assert "| DG-BEV      | 0.297 | 0.822 | 0.216 | 0.372 | 0.414 |" in lines
    assert "-" in format_table({"x": dict(mAP=0.1)}, columns=("mAP", "NDS"))
    with pytest.raises(ValueError, match="column"):
        format_table({}, columns=("bogus",))


@pytest.mark.parametrize("mutate, match", [
    (lambda p, g: p[0].update(centers=np.zeros((2, 2))), r"centers.*shape"),
    (lambda p, g: p[0].update(labels=np.array([0, 3])), r"labels.*0\.\.0"),
    (lambda p, g: g[0].update(labels=np.array([0, -2])), r"labels.*-1"),
    (lambda p, g: p[0].update(sizes=np.array([[4, 2, 0], [4, 2, 1]])), r"sizes.*> 0"),
    (lambda p, g: p[0].update(scores=np.array([np.nan, 0.1])), r"scores.*finite"),
    (lambda p, g: p[0].update(sample_token="zzz"), r"same samples"),
    (lambda p, g: p.append(dict(p[0])), r"more than once"),
    (lambda p, g: p[0].pop("yaws"), r"missing key 'yaws'"),
    (lambda p, g: g[0].update(num_lidar_pts=[np.nan, 1]), r"num_lidar_pts"),
    (lambda p, g: g[0].update(num_lidar_pts=[0, 1], num_radar_pts=[-1, 1]), r"num_radar_pts.*>= 0"),
    (lambda p, g: g[0].update(num_lidar_pts=[0, 1], num_radar_pts=[1, 2, 3]), r"num_radar_pts.*shape \[2\]"),
])
def test_bad_input_raises(mutate, match):
    preds, gts = perfect_set()
    mutate(preds, gts)
    with pytest.raises(ValueError, match=match):
        evaluate_detections(preds, gts, ["vehicle"])


def test_non_numeric_labels_raise_type_error():
    preds, gts = perfect_set()
    preds[0]["labels"] = ["car", "car"]
    with pytest.raises(TypeError, match="labels"):
        evaluate_detections(preds, gts, ["vehicle"])


def test_too_many_boxes_and_bad_config():
    preds, gts = perfect_set()
    with pytest.raises(ValueError, match="max_boxes_per_sample"):
        evaluate_detections(preds, gts, ["vehicle"], EvalConfig(max_boxes_per_sample=1))
    with pytest.raises(ValueError, match="dist_th_tp"):
        EvalConfig(dist_th_tp=3.0)
    with pytest.raises(ValueError, match="class_names"):
        evaluate_detections(preds, gts, [])


def test_per_class_split_matches_devkit_on_joint_boxes():
    """Random scene: our per-class evaluation equals the devkit run on one EvalBoxes holding both classes."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp

    rng = np.random.default_rng(0)
    names = ["car", "pedestrian"]
    preds, gts = [], []
    joint_gt, joint_pred = EvalBoxes(), EvalBoxes()
    for s in range(6):
        tok = f"s{s}"
        m = 8
        gc = np.c_[rng.uniform(-45, 45, (m, 2)), rng.uniform(0, 2, m)]
        g = gt(tok, gc, rng.uniform(-3, 3, m), rng.integers(0, 2, m), rng.uniform(0.5, 5, (m, 3)))
        keep = rng.random(m) < 0.7  # some misses
        pc = gc[keep] + np.c_[rng.normal(0, 0.8, (keep.sum(), 2)), np.zeros(keep.sum())]
        fp = np.c_[rng.uniform(-45, 45, (3, 2)), np.ones(3)]
        p = pred(tok, np.r_[pc, fp], rng.random(keep.sum() + 3),
                 np.r_[g["yaws"][keep] + rng.normal(0, 0.3, keep.sum()), np.zeros(3)],
                 np.r_[g["labels"][keep], rng.integers(0, 2, 3)],
                 np.r_[g["sizes"][keep] * rng.uniform(0.8, 1.2, (keep.sum(), 3)), np.ones((3, 3))])
        gts.append(g)
        preds.append(p)
        joint_gt.add_boxes(tok, [to_detection_box(tok, g["centers"][i], g["sizes"][i], g["yaws"][i], [0, 0],
                                                  names[g["labels"][i]]) for i in range(m)])
        joint_pred.add_boxes(tok, [to_detection_box(tok, p["centers"][i], p["sizes"][i], p["yaws"][i], [0, 0],
                                                    names[p["labels"][i]], score=float(p["scores"][i]))
                                   for i in range(len(p["scores"]))])
    r = evaluate_detections(preds, gts, names, EvalConfig(max_range=100.0))
    for name in names:
        for th in (0.5, 1.0, 2.0, 4.0):
            md = accumulate(joint_gt, joint_pred, name, center_distance, th)
            assert r["per_class"][name]["AP"][th] == pytest.approx(calc_ap(md, 0.1, 0.1), abs=1e-12)
        md = accumulate(joint_gt, joint_pred, name, center_distance, 2.0)
        for metric, short in (("trans_err", "ATE"), ("scale_err", "ASE"), ("orient_err", "AOE")):
            assert r["per_class"][name][short] == pytest.approx(calc_tp(md, 0.1, metric), abs=1e-12)
    assert 0.05 < r["mAP"] < 0.95  # a non-trivial case


@pytest.mark.parametrize("field, good, bad", [
    ("min_recall", (0.0, 0.1, 1.0), (-1e-9, 1.0 + 1e-9, 1.5, float("nan"))),
    ("min_precision", (0.0, 0.1, 0.999), (-1e-9, 1.0, float("nan"))),
    ("max_range", (1e-3, 50.0), (0.0, -1.0, float("nan"))),
    ("max_boxes_per_sample", (1, 500), (0, float("nan"))),
])
def test_eval_config_bounds_at_their_edges(field, good, bad):
    """Every bound of EvalConfig at its edge: the values just inside are taken, those just outside (and NaN) are
    refused, naming the field and its interval."""
    for v in good:
        assert getattr(EvalConfig(**{field: v}), field) == v
    for v in bad:
        with pytest.raises(ValueError, match=rf"^EvalConfig\.{field} must be"):
            EvalConfig(**{field: v})


def test_more_attribute_names_than_the_devkit_has_are_refused_naming_the_count():
    """Up to the devkit's 8 attribute names, names of one's own are mapped onto them one to one (the attribute error
    only compares names); a ninth distinct name cannot be and is refused, saying how many there are."""
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES

    cfg = EvalConfig(with_attributes=True)
    own = [f"state_{i}" for i in range(len(ATTRIBUTE_NAMES) + 1)]
    centers = [[5.0 + 3 * i, 0.0, 0.0] for i in range(len(own))]
    g = [gt("a", centers, attributes=own)]
    p = [pred("a", centers, [0.9] * len(own), attributes=own)]
    with pytest.raises(ValueError, match=rf"^at most {len(ATTRIBUTE_NAMES)} distinct attribute names can be "
                                         rf"evaluated .*got {len(own)}: "):
        evaluate_detections(p, g, ["vehicle"], cfg)
    n = len(ATTRIBUTE_NAMES)  # the devkit's count exactly: mapped, and perfect predictions score no attribute error
    r = evaluate_detections([pred("a", centers[:n], [0.9] * n, attributes=own[:n])],
                            [gt("a", centers[:n], attributes=own[:n])], ["vehicle"], cfg)
    assert r["mAAE"] == pytest.approx(0.0)


def test_ground_truth_boxes_carry_the_devkits_score_of_minus_one():
    """normalize_boxes gives ground truth the score the devkit's DetectionBox defaults to (its load_gt passes none)."""
    import inspect

    from nuscenes.eval.detection.data_classes import DetectionBox

    from dgbev_warp.eval.boxes import normalize_boxes

    default = inspect.signature(DetectionBox.__init__).parameters["detection_score"].default
    out = normalize_boxes(gt("a", [[5.0, 0.0, 0.0], [9.0, 1.0, 0.0]]), "gts[0]", 1, True, False, False)
    assert out["scores"].tolist() == [default, default]
