"""The orientation diagnostic: front/back swaps and the axis error, on the devkit's true-positive matches."""
import math

import numpy as np
import pytest

from dgbev_warp.eval import evaluate_detections

SIZE = [4.0, 2.0, 1.5]


def boxes(token, centers, yaws, scores=None, labels=None):
    n = len(centers)
    d = dict(sample_token=token, centers=np.asarray(centers, float).reshape(n, 3), sizes=np.asarray([SIZE] * n, float),
             yaws=np.asarray(yaws, float), labels=np.asarray(labels if labels is not None else [0] * n, np.int64))
    if scores is not None:
        d["scores"] = np.asarray(scores, float)
    return d


CENTERS = [[10.0, 0.0, 0.8], [20.0, 8.0, 0.8], [-15.0, 3.0, 0.8], [5.0, -25.0, 0.8]]
YAWS = [0.0, 1.0, -2.0, 3.0]


def test_swapped_and_axis_errors_are_separated():
    # two predictions face the GT's way (errors 0.1, 0.2), two face the opposite way (errors π − 0.3, π − 0.1)
    deltas = [0.1, -0.2, math.pi - 0.3, -(math.pi - 0.1)]
    g = [boxes("a", CENTERS, YAWS)]
    p = [boxes("a", CENTERS, np.add(YAWS, deltas), scores=[0.9, 0.8, 0.7, 0.6])]
    h = evaluate_detections(p, g, ["vehicle"])["heading"]
    assert h["tp"] == 4
    assert h["flip_rate"] == pytest.approx(0.5)
    assert h["axis_err"] == pytest.approx((0.1 + 0.2 + 0.3 + 0.1) / 4, abs=1e-7)
    assert h["yaw_err"] == pytest.approx((0.1 + 0.2 + math.pi - 0.3 + math.pi - 0.1) / 4, abs=1e-7)


def test_only_matches_within_two_metres_count():
    g = [boxes("a", CENTERS, YAWS)]
    moved = np.asarray(CENTERS) + [[0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [0.0, 1.9, 0.0], [0.0, 0.0, 0.0]]
    p = [boxes("a", moved, np.add(YAWS, [0.0, math.pi, math.pi, 0.0]), scores=[0.9, 0.8, 0.7, 0.6])]
    h = evaluate_detections(p, g, ["vehicle"])["heading"]
    assert h["tp"] == 3 and h["flip_rate"] == pytest.approx(1 / 3)  # the box 2.5 m off is no true positive


def test_a_higher_score_takes_the_gt_first():
    # two predictions on one GT: the higher-scored one (swapped) is the true positive, the other a false positive
    g = [boxes("a", CENTERS[:1], YAWS[:1])]
    p = [boxes("a", [CENTERS[0], CENTERS[0]], [YAWS[0], YAWS[0] + math.pi], scores=[0.4, 0.9])]
    h = evaluate_detections(p, g, ["vehicle"])["heading"]
    assert h["tp"] == 1 and h["flip_rate"] == 1.0


def test_pi_period_classes_are_left_out_and_classes_weigh_by_true_positives():
    g = [boxes("a", CENTERS, YAWS, labels=[0, 0, 0, 1])]
    p = [boxes("a", CENTERS, np.add(YAWS, [math.pi, 0.0, 0.0, math.pi]), scores=[0.9, 0.8, 0.7, 0.6],
               labels=[0, 0, 0, 1])]
    rep = evaluate_detections(p, g, ["vehicle", "barrier"])
    assert "heading" not in rep["per_class"]["barrier"]
    assert rep["heading"]["tp"] == 3 and rep["heading"]["flip_rate"] == pytest.approx(1 / 3)
    rep = evaluate_detections(p, g, ["vehicle", "pedestrian"])
    assert rep["per_class"]["pedestrian"]["heading"]["flip_rate"] == 1.0
    assert rep["heading"]["tp"] == 4 and rep["heading"]["flip_rate"] == pytest.approx(2 / 4)


def test_no_true_positive_gives_nan():
    g = [boxes("a", CENTERS[:1], YAWS[:1])]
    p = [boxes("a", [[40.0, 0.0, 0.8]], [0.0], scores=[0.9])]
    h = evaluate_detections(p, g, ["vehicle"])["heading"]
    assert h["tp"] == 0 and math.isnan(h["flip_rate"]) and math.isnan(h["axis_err"])
