"""Camera-visible boxes, per-camera membership and the nuScenes submission, against nuscenes-devkit.

* visibility: the 27 lattice points of each box are built with the devkit's ``Box`` (pyquaternion orientation),
  moved into each camera the way ``map_pointcloud_to_image`` does (translate by ``-t``, rotate by ``Rᵀ``, with the
  camera's pose as a devkit quaternion) and projected with ``view_points``; visible iff some point has depth >
  0.1 m and lands in ``[-0.5, W - 0.5) × [-0.5, H - 0.5)``. Cameras with ``fx != fy``, off-centre principal points,
  pitch and roll, and a portrait image.
* per camera: a box centre's membership by the same chain (depth > 0, ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``).
* submission: each box built as a devkit ``Box`` in the ego frame with its velocity, moved with the sample's ego
  pose by ``Box.rotate`` / ``Box.translate`` (which rotate the velocity too) and compared with what the devkit's
  ``load_prediction`` reads from the written file.
"""
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyquaternion import Quaternion

from dgbev_warp.eval.per_camera import centres_in_camera, per_camera_reports
from dgbev_warp.eval.visibility import boxes_visible, keep_visible
from dgbev_warp.training.exports import submission_boxes, write_nuscenes_submission

CV_FORWARD = Quaternion(matrix=np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))


def _camera(yaw, pitch, roll, t, fx, fy, cx, cy, w, h):
    """A camera as a dataset item gives it, its rotation composed from devkit quaternions."""
    q = (Quaternion(axis=[0, 0, 1], angle=yaw) * CV_FORWARD * Quaternion(axis=[1, 0, 0], angle=-pitch)
         * Quaternion(axis=[0, 0, 1], angle=roll))
    T = q.transformation_matrix
    T[:3, 3] = t
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return {"name": f"cam{yaw:.2f}", "intrinsics": K, "sensor2ego": T, "width": w, "height": h, "_q": q,
            "_t": np.asarray(t, float)}


CAMERAS = [
    _camera(0.05, 0.04, 0.02, [1.6, 0.1, 1.5], 500.0, 560.0, 300.0, 170.0, 640, 360),
    _camera(1.7, -0.03, -0.05, [1.0, 0.6, 1.7], 300.0, 260.0, 150.0, 250.0, 320, 480),  # portrait, left
    _camera(3.1, 0.1, 0.0, [-0.9, 0.0, 1.8], 410.0, 395.0, 420.0, 190.0, 800, 400),
]


def _devkit_lattice(center, size_lwh, yaw):
    """The 27 points of the box (corners, edge and face centres, centre) from the devkit box's corners: the mean
    of the corners on each chosen side of each axis."""
    from nuscenes.utils.data_classes import Box

    box = Box(list(center), [size_lwh[1], size_lwh[0], size_lwh[2]], Quaternion(axis=[0, 0, 1], angle=yaw))
    corners = box.corners().T  # [8, 3]; the devkit's order: x (length) +,+,+,+,-,-,-,-
    local = (corners - box.center) @ box.rotation_matrix  # box frame
    sign = np.sign(np.round(local, 9))
    pts = []
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            for c in (-1, 0, 1):
                m = np.ones(8, bool)
                for ax, s in enumerate((a, b, c)):
                    if s:
                        m &= sign[:, ax] == s
                pts.append(corners[m].mean(0))
    return np.array(pts)


def _devkit_visible(points, cam, min_depth=0.1):
    from nuscenes.utils.geometry_utils import view_points

    p = points.T - cam["_t"][:, None]  # translate, then rotate by the inverse (map_pointcloud_to_image)
    p = cam["_q"].inverse.rotation_matrix @ p
    depth = p[2]
    uv = view_points(p.copy(), cam["intrinsics"], normalize=True)[:2]
    w, h = cam["width"], cam["height"]
    return (depth > min_depth) & (uv[0] >= -0.5) & (uv[0] < w - 0.5) & (uv[1] >= -0.5) & (uv[1] < h - 0.5)


def _oracle_visible(centers, sizes, yaws, cams):
    return np.array([any(_devkit_visible(_devkit_lattice(c, s, y), cam).any() for cam in cams)
                     for c, s, y in zip(centers, sizes, yaws)], dtype=bool)


def _plain(cams):
    return [{k: v for k, v in c.items() if not k.startswith("_")} for c in cams]


def test_points_visible_exactly_where_view_points_puts_them():
    # point-sized boxes: the decision is the one point's, per camera, around each camera's image edges
    rng = np.random.default_rng(3)
    for cam in CAMERAS:
        K, T, w, h = cam["intrinsics"], cam["sensor2ego"], cam["width"], cam["height"]
        uv = np.c_[rng.uniform(-0.3 * w, 1.3 * w, 400), rng.uniform(-0.3 * h, 1.3 * h, 400)]
        z = rng.uniform(-3.0, 40.0, 400)
        cam_pts = np.c_[(uv - K[:2, 2]) / [K[0, 0], K[1, 1]] * z[:, None], z]
        ego = cam_pts @ T[:3, :3].T + T[:3, 3]
        want = _devkit_visible(ego, cam)
        assert 50 < want.sum() < 350
        got = boxes_visible(ego, np.full((400, 3), 1e-9), np.zeros(400), _plain([cam]))
        np.testing.assert_array_equal(got, want)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(-1, 3), st.floats(0.3, 6),
                          st.floats(0.3, 3), st.floats(0.5, 4), st.floats(-math.pi, math.pi)), min_size=1, max_size=12),
       st.sets(st.integers(0, len(CAMERAS) - 1), min_size=1))
def test_boxes_visible_agrees_with_the_devkit_chain(boxes, which):
    b = np.array(boxes)
    cams = [CAMERAS[i] for i in sorted(which)]
    want = _oracle_visible(b[:, :3], b[:, 3:6], b[:, 6], cams)
    np.testing.assert_array_equal(boxes_visible(b[:, :3], b[:, 3:6], b[:, 6], _plain(cams)), want)


def test_a_large_box_seen_by_one_lattice_point_only():
    # a 10 m long box 6 m behind the front camera's centre: only its front face reaches the camera's view
    cam = CAMERAS[0]
    centers, sizes, yaws = np.array([[-4.0, 0.1, 1.5]]), np.array([[12.0, 2.0, 1.6]]), np.array([0.0])
    want = _oracle_visible(centers, sizes, yaws, [cam])
    assert want.tolist() == boxes_visible(centers, sizes, yaws, _plain([cam])).tolist()
    pts = _devkit_lattice(centers[0], sizes[0], 0.0)
    assert 0 < _devkit_visible(pts, cam).sum() < 27
    kept = keep_visible({"centers": np.r_[centers, [[-30.0, 0.0, 0.8]]], "sizes": np.r_[sizes, sizes],
                         "yaws": np.r_[yaws, yaws], "labels": np.array([4, 5]), "note": "x"}, _plain([cam]))
    assert kept["labels"].tolist() == [4] and kept["note"] == "x"


def test_centres_in_a_portrait_camera_use_the_width_for_u_and_the_height_for_v():
    # 300 wide, 900 high; fx != fy: u = 250 + 400 x/z, v = 430 + 700 y/z (camera frame)
    K = np.array([[400.0, 0, 250.0], [0, 700.0, 430.0], [0, 0, 1]])
    T = CV_FORWARD.transformation_matrix
    T[:3, 3] = [1.0, 0.2, 1.5]
    uv = np.array([[10.0, 600.0], [299.4, 899.4], [299.6, 100.0], [600.0, 200.0], [100.0, 899.6], [100.0, -0.6],
                   [-0.5, -0.5], [150.0, 450.0]])
    want = [True, True, False, False, False, False, True, True]
    z = 10.0
    cam_pts = np.c_[(uv - K[:2, 2]) / [400.0, 700.0] * z, np.full(len(uv), z)]
    ego = cam_pts @ T[:3, :3].T + T[:3, 3]
    assert centres_in_camera(ego, K, T, 300, 900).tolist() == want
    behind = ego[:1] - 2 * (ego[:1] - T[:3, 3])  # through the camera centre: negative depth
    assert centres_in_camera(behind, K, T, 300, 900).tolist() == [False]
    # landscape (900 wide, 300 high) with the same numbers: the bounds swap
    K2 = np.array([[400.0, 0, 250.0], [0, 700.0, 130.0], [0, 0, 1]])
    uv2 = np.array([[600.0, 200.0], [899.4, 299.4], [100.0, 600.0], [899.6, 10.0]])
    ego2 = np.c_[(uv2 - K2[:2, 2]) / [400.0, 700.0] * z, np.full(len(uv2), z)] @ T[:3, :3].T + T[:3, 3]
    assert centres_in_camera(ego2, K2, T, 900, 300).tolist() == [True, True, False, False]


def test_per_camera_reports_count_the_boxes_each_camera_sees():
    cams = _plain(CAMERAS[:2])
    rng = np.random.default_rng(0)
    centers = np.c_[rng.uniform(-30, 30, 60), rng.uniform(-30, 30, 60), np.full(60, 0.8)]
    from nuscenes.utils.geometry_utils import view_points

    want = {}
    for cam, raw in zip(cams, CAMERAS[:2]):
        p = raw["_q"].inverse.rotation_matrix @ (centers.T - raw["_t"][:, None])
        uv = view_points(p.copy(), raw["intrinsics"], normalize=True)[:2]
        inside = (p[2] > 0) & (uv[0] >= -0.5) & (uv[0] <= raw["width"] - 0.5) & (uv[1] >= -0.5) & \
            (uv[1] <= raw["height"] - 0.5)
        want[cam["name"]] = int(inside.sum())
    assert all(v > 2 for v in want.values())
    box = {"centers": centers, "sizes": np.tile([4.0, 1.8, 1.5], (60, 1)), "yaws": np.zeros(60),
           "labels": np.zeros(60, np.int64), "velocities": np.zeros((60, 2)), "sample_token": "s"}
    pred = dict(box, scores=np.linspace(0.9, 0.3, 60))
    reps = per_camera_reports([pred], [box], [{"sample_token": "s", "cameras": cams}], ["vehicle"], max_range=100.0)
    assert {k: r["num_gt"] for k, r in reps.items()} == want
    for r in reps.values():  # predictions equal to the GT: perfect AP wherever the camera sees boxes
        assert r["mAP"] == pytest.approx(1.0, abs=1e-6)


# ---- submission ---------------------------------------------------------------------------------------------
EGO_Q = Quaternion(axis=[0, 0, 1], angle=2.3) * Quaternion(axis=[0, 1, 0], angle=0.03) * \
    Quaternion(axis=[1, 0, 0], angle=-0.02)
EGO_T = np.array([612.5, 1803.25, 1.2])


def _ego2global():
    T = EGO_Q.transformation_matrix
    T[:3, 3] = EGO_T
    return T


PRED = {"centers": np.array([[10.0, 2.0, 0.8], [-5.0, 7.5, 0.6], [3.0, -20.0, 1.1], [1.0, 1.0, 1.0]]),
        "sizes": np.array([[4.5, 1.9, 1.6], [0.6, 0.7, 1.8], [12.0, 2.9, 3.5], [1.0, 1.0, 1.0]]),
        "yaws": np.array([0.4, -2.9, 1.6, 0.0]),
        "velocities": np.array([[3.0, -1.0], [0.5, 0.9], [0.1, 0.1], [0.0, 0.0]]),
        "scores": np.array([0.9, 0.7, 0.4, 0.3]), "labels": np.array([0, 1, 0, 2])}
CLASSES = ["vehicle", "pedestrian", "kangaroo"]


def _devkit_global(i):
    from nuscenes.utils.data_classes import Box

    c, s, y, v = PRED["centers"][i], PRED["sizes"][i], PRED["yaws"][i], PRED["velocities"][i]
    box = Box(list(c), [s[1], s[0], s[2]], Quaternion(axis=[0, 0, 1], angle=y), velocity=(v[0], v[1], 0.0))
    box.rotate(EGO_Q)
    box.translate(EGO_T)
    return box


def test_submission_read_back_by_the_devkit_is_the_box_moved_with_the_ego_pose(tmp_path):
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.detection.data_classes import DetectionBox

    path = write_nuscenes_submission(tmp_path / "sub.json", [PRED], [{"sample_token": "tok",
                                                                       "ego2global": _ego2global()}], CLASSES)
    boxes, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_camera"] is True and meta["use_lidar"] is False
    got = boxes["tok"]
    assert [b.detection_name for b in got] == ["car", "pedestrian", "car"]  # the unknown class is left out
    for b, i in zip(got, (0, 1, 2)):
        want = _devkit_global(i)
        np.testing.assert_allclose(b.translation, want.center, atol=1e-9)
        np.testing.assert_allclose(b.size, want.wlh, atol=1e-12)
        q = Quaternion(b.rotation)
        assert abs(abs(np.dot(q.elements, want.orientation.elements)) - 1.0) < 1e-12
        np.testing.assert_allclose(b.velocity, want.velocity[:2], atol=1e-9)
        assert b.detection_score == pytest.approx(PRED["scores"][i])
        assert b.sample_token == "tok"
    # the heading in the global frame is the ego yaw plus the box's
    assert math.atan2(*reversed(Quaternion(got[0].rotation).rotate([1.0, 0, 0])[:2])) == \
        pytest.approx(math.atan2(*reversed(EGO_Q.rotate(Quaternion(axis=[0, 0, 1], angle=0.4).rotate([1, 0, 0]))[:2])))
    # the velocity in the global frame: speed kept, direction turned by the ego yaw (2.3 rad)
    v = np.array(got[0].velocity)
    assert np.hypot(*v) == pytest.approx(math.hypot(3.0, -1.0), rel=1e-3)
    assert math.atan2(v[1], v[0]) == pytest.approx(math.atan2(-1.0, 3.0) + 2.3, abs=2e-3)
    assert [b.attribute_name for b in got] == ["vehicle.moving", "", "vehicle.parked"]  # 0.14 m/s: parked


def test_submission_without_velocity_head_writes_zero_velocities_and_parked(tmp_path):
    recs = submission_boxes({k: v for k, v in PRED.items() if k != "velocities"}, _ego2global(), "t", CLASSES, False)
    assert [r["velocity"] for r in recs] == [[0.0, 0.0]] * 3
    assert [r["attribute_name"] for r in recs] == ["vehicle.parked", "", "vehicle.parked"]
    recs = submission_boxes(PRED, _ego2global(), "t", CLASSES, False)  # velocities given but not trained
    assert [r["velocity"] for r in recs] == [[0.0, 0.0]] * 3
    nan = dict(PRED, velocities=np.array([[np.nan, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
               scores=np.array([0.9, np.nan, 0.5, 0.2]))
    recs = submission_boxes(nan, _ego2global(), "t", CLASSES, True)
    assert len(recs) == 2 and recs[0]["velocity"] == [0.0, 0.0] and recs[0]["attribute_name"] == "vehicle.parked"
    json.dumps(recs, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2),
       st.floats(-20, 20), st.floats(-20, 20))
def test_submission_rotation_is_the_devkits_for_any_pose(ego_yaw, yaw, pitch, roll, vx, vy):
    from nuscenes.utils.data_classes import Box

    q = Quaternion(axis=[0, 0, 1], angle=ego_yaw) * Quaternion(axis=[0, 1, 0], angle=pitch) * \
        Quaternion(axis=[1, 0, 0], angle=roll)
    T = q.transformation_matrix
    T[:3, 3] = [100.0, -50.0, 2.0]
    pred = {"centers": np.array([[5.0, -3.0, 0.7]]), "sizes": np.array([[4.0, 2.0, 1.5]]), "yaws": np.array([yaw]),
            "velocities": np.array([[vx, vy]]), "scores": np.array([0.5]), "labels": np.array([0])}
    r = submission_boxes(pred, T, "t", ["car"], True)[0]
    box = Box([5.0, -3.0, 0.7], [2.0, 4.0, 1.5], Quaternion(axis=[0, 0, 1], angle=yaw), velocity=(vx, vy, 0.0))
    box.rotate(q)
    box.translate(np.array([100.0, -50.0, 2.0]))
    np.testing.assert_allclose(r["translation"], box.center, atol=1e-9)
    assert abs(abs(np.dot(r["rotation"], box.orientation.elements)) - 1.0) < 1e-9
    assert r["rotation"][0] >= 0 and abs(np.linalg.norm(r["rotation"]) - 1) < 1e-12
    np.testing.assert_allclose(r["velocity"], box.velocity[:2], atol=1e-9)
    assert r["attribute_name"] == ("vehicle.moving" if math.hypot(vx, vy) > 0.2 else "vehicle.parked")


@pytest.mark.parametrize("yaw", [0.0, 0.4, -2.2, math.pi / 2])
def test_box_lattice_is_the_devkit_boxs_corners_edges_faces_and_centre(yaw):
    from dgbev_warp.eval.visibility import box_lattice

    c, s = np.array([3.0, -2.0, 0.9]), np.array([4.5, 1.8, 1.6])
    got = box_lattice(c[None], s[None], np.array([yaw]))[0]
    want = _devkit_lattice(c, s, yaw)
    # the same 27 points (in any order)
    d = np.linalg.norm(got[:, None] - want[None], axis=-1)
    assert (d.min(1) < 1e-9).all() and (d.min(0) < 1e-9).all()


def test_the_image_is_half_open_and_bad_cameras_are_named():
    # a camera at the origin looking along +x, K with binary-fraction numbers: exact pixels
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = CV_FORWARD.rotation_matrix.round()
    uv = np.array([[-0.5, 10.0], [99.5, 10.0], [20.0, -0.5], [20.0, 59.5], [99.25, 59.25]])
    ego = np.c_[(uv - K[:2, 2]) / 100.0, np.ones(len(uv))] @ T[:3, :3].T
    cam = {"name": "front", "intrinsics": K, "sensor2ego": T, "width": 100, "height": 60}
    got = boxes_visible(ego, np.zeros((len(uv), 3)), np.zeros(len(uv)), [cam])  # all 27 points at the centre
    assert got.tolist() == [True, False, True, False, True]
    for bad, msg in ((dict(cam, height=0), r"camera 1 \(left\) needs a positive width and height, got 100 x 0"),
                     (dict(cam, width=-3), r"camera 1 \(left\) needs a positive width and height, got -3 x 60"),
                     (dict(cam, intrinsics=np.full((3, 3), np.nan)), r"camera 1 \(left\) needs finite intrinsics"),
                     (dict(cam, sensor2ego=np.eye(3)), r"camera 1 \(left\) needs finite intrinsics \[3, 3\] and "
                                                       r"sensor2ego \[4, 4\], got \(3, 3\) and \(3, 3\)")):
        with pytest.raises(ValueError, match="^boxes_visible: " + msg):
            boxes_visible(ego, np.ones((len(uv), 3)), np.zeros(len(uv)), [cam, dict(bad, name="left")])
    with pytest.raises(ValueError, match=r"must have one M, got 5, 5 and 4"):
        boxes_visible(ego, np.ones((5, 3)), np.zeros(4), [cam])
    assert boxes_visible(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [cam]).shape == (0,)
