"""Where our evaluation joins the nuScenes devkit's rules: TP errors at the 2 m match, the strict range filter.

The rules, read from nuscenes-devkit (``eval/detection/evaluate.py``, ``algo.py``, ``common/loaders.py``):
* AP is computed at every distance threshold (0.5, 1, 2, 4 m); the TP errors (ATE, ASE, AOE, ...) only from the
  matches at ``dist_th_tp`` = 2 m (``detection_cvpr_2019.json``). ``calc_tp`` returns 1.0 when no recall point past
  ``min_recall`` is reached (no TP at 2 m).
* ``filter_eval_boxes`` keeps a box iff ``box.ego_dist < max_dist[class]`` (strict), for GT and predictions alike.
Every expected number below follows from these rules and the box placements (no numbers copied from a run).
"""
import math

import numpy as np
import pytest

from dgbev_warp.eval import EvalConfig, evaluate_detections
from dgbev_warp.eval.boxes import to_detection_box

SIZE = [4.0, 2.0, 1.5]  # (l, w, h)


def boxes(token, centers, scores=None):
    n = len(centers)
    d = dict(sample_token=token, centers=np.asarray(centers, float).reshape(n, 3), sizes=np.array([SIZE] * n),
             yaws=np.zeros(n), labels=np.zeros(n, np.int64))
    if scores is not None:
        d["scores"] = np.asarray(scores, float)
    return d


def test_tp_errors_come_from_the_2m_match_only():
    # GT A and B; A's prediction is 0.7 m off (a match at 1, 2 and 4 m), B's is 3 m off (a match at 4 m only).
    g = [boxes("s", [[10.0, 0.0, 0.5], [-20.0, 5.0, 0.5]])]
    p = [boxes("s", [[10.7, 0.0, 0.5], [-20.0, 8.0, 0.5]], scores=[0.9, 0.8])]
    r = evaluate_detections(p, g, ["car"])
    c = r["per_class"]["car"]
    # 4 m: both predictions match, precision 1 at every recall → AP 1 (B counts in AP at thresholds >= 3 m)
    assert c["AP"][4.0] == pytest.approx(1.0)
    # 2 m: only A matches (recall stops at 1/2) → AP < 1; 0.5 m: no match at all
    assert 0.0 < c["AP"][2.0] < 1.0 and c["AP"][1.0] == pytest.approx(c["AP"][2.0])
    assert c["AP"][0.5] == 0.0
    # TP errors at 2 m: A's match alone → ATE = 0.7 exactly (at 4 m the 3 m error of B would raise it)
    assert c["ATE"] == pytest.approx(0.7, abs=1e-9)
    assert c["ASE"] == pytest.approx(0.0, abs=1e-9) and c["AOE"] == pytest.approx(0.0, abs=1e-7)


def test_a_match_beyond_2m_gives_the_devkit_no_tp_error_of_one():
    # the only prediction is 3 m away: a TP at 4 m (AP 1 there), none at 2 m → calc_tp's 1.0 for every TP error,
    # although at 4 m its translation error would be 3.0 and its scale error 0
    g = [boxes("s", [[12.0, -4.0, 0.5]])]
    p = [boxes("s", [[12.0, -1.0, 0.5]], scores=[0.6])]
    c = evaluate_detections(p, g, ["car"])["per_class"]["car"]
    assert c["AP"][4.0] == pytest.approx(1.0) and c["AP"][2.0] == 0.0
    assert c["ATE"] == 1.0 and c["ASE"] == 1.0 and c["AOE"] == 1.0


@pytest.mark.parametrize("limit", [50.0, 30.0])
def test_a_box_exactly_at_the_range_limit_is_not_evaluated(limit):
    # 3-4-5 triangles: centres exactly `limit` away in xy (exact in binary floating point)
    at = [0.6 * limit, 0.8 * limit, 0.5]
    assert math.hypot(at[0], at[1]) == limit
    dk_box = to_detection_box("s", at, SIZE, 0.0, [0.0, 0.0], "car")
    assert not dk_box.ego_dist < limit  # the devkit's filter_eval_boxes drops it (ego_dist < max_dist)
    inside = [0.6 * limit - 1e-3, 0.8 * limit, 0.5]  # just inside: kept
    assert math.hypot(inside[0], inside[1]) < limit
    near = [10.0, 0.0, 0.5]
    # GT: near (predicted), inside (predicted), at the limit (not predicted: a miss if it were evaluated);
    # predictions: near, inside, and a high-scoring false positive at the opposite point of the limit
    g = [boxes("s", [near, inside, at])]
    p = [boxes("s", [near, inside, [-at[0], -at[1], 0.5]], scores=[0.5, 0.4, 0.99])]
    cfg = EvalConfig() if limit == 50.0 else EvalConfig(max_range=100.0, class_range={"car": limit})
    r = evaluate_detections(p, g, ["car"], cfg)
    assert r["counts"]["gt_out_of_range"] == 1 and r["counts"]["pred_out_of_range"] == 1
    assert r["per_class"]["car"]["num_gt"] == 2 and r["per_class"]["car"]["num_pred"] == 2
    # both evaluated GT are found by the two evaluated predictions: AP 1 at every threshold
    assert r["per_class"]["car"]["AP"] == {th: pytest.approx(1.0) for th in (0.5, 1.0, 2.0, 4.0)}
