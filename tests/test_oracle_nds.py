"""NDS* and NDS, and each of their terms, against the nuscenes-devkit's own aggregation (``DetectionMetrics``).

Oracle: the per-class AP and TP tables of our report (themselves compared with the devkit's ``DetectionEval`` in
``test_eval_devkit_parity.py``) are fed into a devkit ``DetectionMetrics``; its ``mean_ap``, ``tp_errors`` and
``tp_scores`` give mAP, the mean TP errors and their scores, and the paper's
NDS* = (3·mAP + Σ_{ATE,ASE,AOE} score) / 6 is formed from them; NDS is the devkit's own ``nd_score``.
The prediction sets are made so that the three TP errors differ from each other, one of them exceeds 1 (the clip
of the score at 0 matters) and ``traffic_cone`` has no AOE (the mean skips it).
"""
import math

import numpy as np
import pytest

from dgbev_warp.eval.metrics import EvalConfig, evaluate_detections

NAMES = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
         "traffic_cone", "barrier"]
SHORT = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}
ATTRS = ["vehicle.moving", "vehicle.parked"]


def _set(seed: int, trans: float, scale: float, yaw: float, miss: float, with_vel: bool = False):
    """GT of every class in 6 samples and noisy predictions: centre noise ``trans`` m, size factor noise ``scale``,
    yaw noise ``yaw`` rad, a fraction ``miss`` of GT undetected, plus false positives."""
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for s in range(6):
        m = 20
        lab = rng.integers(0, len(NAMES), m)
        ang, r = rng.uniform(-math.pi, math.pi, m), rng.uniform(3, 28, m)
        c = np.c_[r * np.cos(ang), r * np.sin(ang), rng.uniform(0.3, 1.0, m)]
        size = np.c_[rng.uniform(0.6, 6, m), rng.uniform(0.5, 2.5, m), rng.uniform(0.8, 3, m)]
        y = rng.uniform(-math.pi, math.pi, m)
        v = rng.normal(0, 2, (m, 2))
        att = [ATTRS[i] for i in rng.integers(0, 2, m)]
        g = dict(sample_token=f"s{s}", centers=c, sizes=size, yaws=y, labels=lab)
        hit = rng.random(m) > miss
        k = int(hit.sum())
        pc = c[hit] + np.c_[rng.normal(0, trans, (k, 2)), np.zeros(k)]
        ps = size[hit] * np.exp(rng.normal(0, scale, (k, 3)))
        py = y[hit] + rng.normal(0, yaw, k)
        pl = lab[hit]
        n_fp = 4
        fa, fr = rng.uniform(-math.pi, math.pi, n_fp), rng.uniform(3, 28, n_fp)
        p = dict(sample_token=f"s{s}",
                 centers=np.r_[pc, np.c_[fr * np.cos(fa), fr * np.sin(fa), np.full(n_fp, 0.5)]],
                 sizes=np.r_[ps, rng.uniform(0.5, 4, (n_fp, 3))], yaws=np.r_[py, rng.uniform(-3, 3, n_fp)],
                 labels=np.r_[pl, rng.integers(0, len(NAMES), n_fp)].astype(np.int64),
                 scores=rng.uniform(0.05, 1.0, k + n_fp))
        if with_vel:
            g.update(velocities=v, attributes=att)
            p.update(velocities=np.r_[v[hit] + rng.normal(0, 0.7, (k, 2)), rng.normal(0, 2, (n_fp, 2))],
                     attributes=[att[i] if rng.random() < 0.8 else ATTRS[1 - ATTRS.index(att[i])]
                                 for i in np.nonzero(hit)[0]] + [ATTRS[0]] * n_fp)
        gts.append(g)
        preds.append(p)
    return preds, gts


def _devkit_metrics(report: dict, cfg: EvalConfig, mean_ap_weight: int):
    from nuscenes.eval.detection.data_classes import DetectionConfig, DetectionMetrics

    dk_cfg = DetectionConfig(class_range={n: cfg.range_of(n) for n in NAMES}, dist_fcn="center_distance",
                             dist_ths=list(cfg.dist_ths), dist_th_tp=cfg.dist_th_tp, min_recall=cfg.min_recall,
                             min_precision=cfg.min_precision, max_boxes_per_sample=cfg.max_boxes_per_sample,
                             mean_ap_weight=mean_ap_weight)
    metrics = DetectionMetrics(dk_cfg)
    for name in NAMES:
        entry = report["per_class"][name]
        for th, ap in entry["AP"].items():
            metrics.add_label_ap(name, th, ap)
        for metric, short in SHORT.items():
            # a TP metric the evaluation does not compute (no velocities / attributes): an error of 1, score 0
            metrics.add_label_tp(name, metric, entry.get(short, 1.0))
    return metrics


# (trans m, scale, yaw rad, miss): every set has its three TP errors apart; the second has mATE > 1 (clipped)
SETS = [(0, 0.3, 0.05, 0.1, 0.2), (1, 1.4, 0.3, 0.6, 0.1), (2, 0.5, 0.6, 1.2, 0.5), (3, 0.05, 0.02, 2.5, 0.0)]


@pytest.mark.parametrize("seed,trans,scale,yaw,miss", SETS)
def test_nds_star_and_its_terms_equal_the_devkit_aggregation(seed, trans, scale, yaw, miss):
    preds, gts = _set(seed, trans, scale, yaw, miss)
    cfg = EvalConfig(max_range=30.0)
    rep = evaluate_detections(preds, gts, NAMES, cfg)
    dk = _devkit_metrics(rep, cfg, mean_ap_weight=3)
    assert 0.0 < dk.mean_ap < 1.0
    assert rep["mAP"] == pytest.approx(dk.mean_ap, abs=1e-12)
    errors, scores = dk.tp_errors, dk.tp_scores
    for metric in ("trans_err", "scale_err", "orient_err"):
        assert rep["m" + SHORT[metric]] == pytest.approx(errors[metric], abs=1e-12), metric
    e = [errors[m] for m in ("trans_err", "scale_err", "orient_err")]
    assert min(abs(a - b) for a, b in ((e[0], e[1]), (e[1], e[2]), (e[0], e[2]))) > 0.02  # the terms differ
    want = (3 * dk.mean_ap + scores["trans_err"] + scores["scale_err"] + scores["orient_err"]) / 6
    assert rep["NDS_star"] == pytest.approx(want, abs=1e-12)
    # by hand from the per-class tables, without the devkit
    per = rep["per_class"]
    m_ap = np.mean([np.mean(list(per[n]["AP"].values())) for n in NAMES])
    hand = [np.nanmean([per[n][k] for n in NAMES]) for k in ("ATE", "ASE", "AOE")]
    assert math.isnan(per["traffic_cone"]["AOE"]) and not math.isnan(hand[2])
    assert rep["NDS_star"] == pytest.approx((3 * m_ap + sum(max(0.0, 1 - x) for x in hand)) / 6, abs=1e-12)


def test_the_clipped_set_has_a_tp_error_above_one():
    """The clip ``1 − min(1, err)`` is exercised: one set's mATE is above 1."""
    seed, trans, scale, yaw, miss = SETS[1]
    preds, gts = _set(seed, trans, scale, yaw, miss)
    rep = evaluate_detections(preds, gts, NAMES, EvalConfig(max_range=30.0))
    assert rep["mATE"] > 1.0 or rep["mAOE"] > 1.0


@pytest.mark.parametrize("seed", [4, 5])
def test_nds_with_velocities_and_attributes_equals_the_devkit_nd_score(seed):
    preds, gts = _set(seed, 0.4, 0.2, 0.7, 0.2, with_vel=True)
    cfg = EvalConfig(with_velocity=True, with_attributes=True, max_range=30.0)
    rep = evaluate_detections(preds, gts, NAMES, cfg)
    dk = _devkit_metrics(rep, cfg, mean_ap_weight=cfg.mean_ap_weight)
    for metric, short in SHORT.items():
        assert rep["m" + short] == pytest.approx(dk.tp_errors[metric], abs=1e-12), metric
    assert len({round(v, 3) for v in dk.tp_errors.values()}) == 5  # five different errors
    assert rep["NDS"] == pytest.approx(dk.nd_score, abs=1e-12)
    scores = dk.tp_scores
    want = (3 * dk.mean_ap + scores["trans_err"] + scores["scale_err"] + scores["orient_err"]) / 6
    assert rep["NDS_star"] == pytest.approx(want, abs=1e-12)


def _devkit_boxes(samples, name: str, with_scores: bool):
    """Our per-sample dicts of class ``name`` as the devkit's ``EvalBoxes`` (ego frame as global; centre distance
    and AP do not depend on the frame), built here from the devkit's own classes."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox

    boxes = EvalBoxes()
    for s in samples:
        sel = [i for i, lab in enumerate(s["labels"]) if NAMES[lab] == name
               and math.hypot(s["centers"][i][0], s["centers"][i][1]) < 30.0]
        boxes.add_boxes(s["sample_token"], [DetectionBox(
            sample_token=s["sample_token"], translation=tuple(map(float, s["centers"][i])),
            size=(float(s["sizes"][i][1]), float(s["sizes"][i][0]), float(s["sizes"][i][2])),
            rotation=(math.cos(s["yaws"][i] / 2), 0.0, 0.0, math.sin(s["yaws"][i] / 2)), detection_name=name,
            detection_score=float(s["scores"][i]) if with_scores else -1.0) for i in sel])
    return boxes


def test_ap_with_other_min_recall_and_min_precision_equals_the_devkit_calc_ap():
    """min_recall and min_precision apart (0.2 and 0.05): each enters the AP in its own place."""
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap

    preds, gts = _set(*SETS[0])
    cfg = EvalConfig(max_range=30.0, min_recall=0.2, min_precision=0.05)
    rep = evaluate_detections(preds, gts, NAMES, cfg)
    for name in ("car", "pedestrian", "barrier"):
        g, p = _devkit_boxes(gts, name, False), _devkit_boxes(preds, name, True)
        for th in cfg.dist_ths:
            want = calc_ap(accumulate(g, p, name, center_distance, th), 0.2, 0.05)
            assert rep["per_class"][name]["AP"][th] == pytest.approx(want, abs=1e-12), (name, th)


def test_a_box_exactly_at_the_range_is_out_of_range():
    """The devkit keeps a box iff its xy distance is < the class range (``filter_eval_boxes``: strictly)."""
    g = [dict(sample_token="s", centers=np.array([[30.0, 0.0, 0.5], [0.0, -29.999, 0.5]]),
              sizes=np.ones((2, 3)), yaws=np.zeros(2), labels=np.zeros(2, np.int64))]
    p = [dict(sample_token="s", centers=np.array([[30.0, 0.0, 0.5]]), sizes=np.ones((1, 3)), yaws=np.zeros(1),
              labels=np.zeros(1, np.int64), scores=np.ones(1))]
    rep = evaluate_detections(p, g, NAMES, EvalConfig(max_range=30.0))
    assert rep["counts"]["gt_out_of_range"] == 1 and rep["counts"]["gt_evaluated"] == 1
    assert rep["counts"]["pred_out_of_range"] == 1
