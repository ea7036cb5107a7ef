"""Per-camera numbers: boxes restricted to those whose centre projects into a camera's image with positive depth."""
import numpy as np
import pytest

from dgbev_warp.data.synth.rigs import K_of, camera_rotation, pose
from dgbev_warp.eval.per_camera import centres_in_camera, per_camera_reports

K = K_of(500.0, 500.0, 499.5, 249.5)  # 1000 x 500, 90 deg horizontal field of view
FRONT = pose(camera_rotation(0.0), [0.0, 0.0, 1.0])
BACK = pose(camera_rotation(180.0), [0.0, 0.0, 1.0])


def test_centres_in_camera_by_hand():
    pts = np.array([[10.0, 0.0, 1.0],  # on the optical axis: principal point
                    [-10.0, 0.0, 1.0],  # behind the camera: negative depth
                    [10.0, 9.9, 1.0],  # 44.7 deg left: inside
                    [10.0, 10.2, 1.0],  # 45.6 deg left: outside
                    [10.0, 0.0, 1.0 + 10.0 * 250 / 500 * 0.99],  # just inside the top border (v = -0.5 at 250/500)
                    [10.0, 0.0, 1.0 + 10.0 * 250 / 500 * 1.01]])  # just above it
    assert centres_in_camera(pts, K, FRONT, 1000, 500).tolist() == [True, False, True, False, True, False]
    assert centres_in_camera(pts, K, BACK, 1000, 500).tolist() == [False, True, False, False, False, False]


def _boxes(centers, scores=None):
    n = len(centers)
    d = {"centers": np.asarray(centers, float).reshape(n, 3), "sizes": np.tile([4.5, 1.9, 1.6], (n, 1)),
         "yaws": np.zeros(n), "velocities": np.zeros((n, 2)), "labels": np.zeros(n, np.int64)}
    if scores is not None:
        d["scores"] = np.asarray(scores, float)
    return d


def test_a_camera_unlike_the_others_shows_in_its_own_numbers():
    """Perfect detections in front, none behind: the front camera's mAP is 1, the back camera's 0."""
    cams = [{"name": "FRONT", "intrinsics": K, "sensor2ego": FRONT, "width": 1000, "height": 500},
            {"name": "BACK", "intrinsics": K, "sensor2ego": BACK, "width": 1000, "height": 500}]
    gts, preds, metas = [], [], []
    for i in range(3):
        front, back = [[12.0 + 3 * i, 1.0, 0.8]], [[-15.0 - 2 * i, -1.0, 0.8]]
        gts.append({"sample_token": f"s{i}", **_boxes(front + back)})
        preds.append({"sample_token": f"s{i}", **_boxes(front, scores=[0.9])})
        metas.append({"sample_token": f"s{i}", "cameras": cams})
    rep = per_camera_reports(preds, gts, metas, ["vehicle"])
    assert list(rep) == ["FRONT", "BACK"]
    assert rep["FRONT"]["mAP"] == pytest.approx(1.0) and rep["FRONT"]["num_gt"] == 3
    assert rep["BACK"]["mAP"] == 0.0 and rep["BACK"]["num_gt"] == 3
    with pytest.raises(ValueError, match="one of each per sample"):
        per_camera_reports(preds[:2], gts, metas, ["vehicle"])
