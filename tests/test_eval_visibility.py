"""The camera-visibility rule (dgbev_warp.eval.visibility): against the renderer, by hand, and what the dataset feeds
the network."""
import math

import numpy as np
import pytest

from dgbev_warp.data.synth.camera_render import render_camera
from dgbev_warp.data.synth.rigs import get_rig
from dgbev_warp.data.synth.world import build_scene
from dgbev_warp.eval.visibility import boxes_visible, keep_visible


def _cams(rig):
    return [{"name": c.name, "intrinsics": c.intrinsics, "sensor2ego": c.sensor2ego, "width": c.width,
             "height": c.height} for c in rig.cameras]


def _box_at(x, y, yaw=0.0, size=(4.6, 1.9, 1.7)):
    return np.array([[x, y, size[2] / 2]]), np.array([size]), np.array([yaw])


def test_waymo_rig_sees_the_front_and_sides_but_not_straight_behind():
    cams = _cams(get_rig("waymo"))
    for x, y in ((20.0, 0.0), (40.0, -10.0), (2.0, 12.0), (2.0, -12.0)):
        assert boxes_visible(*_box_at(x, y), cams).all(), (x, y)
    for x, y in ((-15.0, 0.0), (-30.0, 3.0), (-25.0, -6.0), (-40.0, 10.0)):
        assert not boxes_visible(*_box_at(x, y), cams).any(), (x, y)


def test_nuscenes_rig_sees_all_around():
    cams = _cams(get_rig("nuscenes"))
    for a in np.linspace(-math.pi, math.pi, 24, endpoint=False):
        assert boxes_visible(*_box_at(20 * math.cos(a), 20 * math.sin(a)), cams).all(), a


def test_one_camera_by_hand():
    """A camera at the ego origin looking along +x (f = 100 px, 200 × 100 px): a box ahead is seen; one that is ahead
    but off to the side by more than the half field of view (45°) is not; one whose nearest lattice point (a corner)
    just enters the image is; one behind the camera (negative depth, which would project inside) is not."""
    K = np.array([[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # OpenCV camera axes in the ego frame
    cam = [{"intrinsics": K, "sensor2ego": T, "width": 200, "height": 100}]
    unit = np.array([[1.0, 1.0, 1.0]])
    assert boxes_visible([[10.0, 0.0, 0.0]], unit, [0.0], cam).all()
    assert not boxes_visible([[10.0, 12.0, 0.0]], unit, [0.0], cam).any()  # every point at > 45° to the left
    # corner (10.5, 10.4) of a box centred at (10, 10.9): u = 99.5 - 100 * 10.4 / 10.5 = 0.45 -> inside
    assert boxes_visible([[10.0, 10.9, 0.0]], unit, [0.0], cam).all()
    assert not boxes_visible([[-10.0, 0.0, 0.0]], unit, [0.0], cam).any()  # behind: depth < 0


@pytest.mark.parametrize("rig_name", ("waymo", "lyft"))
def test_every_box_the_renderer_draws_is_visible_by_the_rule(rig_name):
    """The renderer as the oracle: an object whose mesh covers any pixel centre of any camera is camera-visible. The
    rule must also not be vacuous: within 50 m some boxes are visible, and on the Waymo rig some are not."""
    rig = get_rig(rig_name).scaled(0.1)
    cams = _cams(rig)
    drawn_total = vis_total = hidden_near = 0
    for index in (0, 1):
        scene = build_scene(0, index)
        t = 3.0
        E = scene.ego2global(t)
        c, yaw = scene.object_poses(t)
        c_ego = (c - E[:3, 3]) @ E[:3, :3]
        yaw_ego = yaw - scene.ego_yaw
        vis = boxes_visible(c_ego, scene.sizes, yaw_ego, cams)
        pixels = np.zeros(scene.num_objects, np.int64)
        for cam in rig.cameras:
            _, inst = render_camera(scene, cam.intrinsics, E @ cam.sensor2ego, cam.width, cam.height,
                                    instance_ids=True, time_s=t)
            pixels += np.bincount(inst[inst >= 0], minlength=scene.num_objects)
        drawn = pixels > 0
        assert vis[drawn].all(), np.nonzero(drawn & ~vis)
        near = np.linalg.norm(c_ego[:, :2], axis=1) < 50
        drawn_total += int(drawn.sum())
        vis_total += int((vis & near).sum())
        hidden_near += int((~vis & near).sum())
    assert drawn_total > 5 and vis_total > 5
    if rig_name == "waymo":
        assert hidden_near > 0


def test_keep_visible_filters_every_per_box_entry():
    cams = _cams(get_rig("waymo"))
    det = {"centers": np.array([[20.0, 0, 0.8], [-20.0, 0, 0.8]]), "sizes": np.ones((2, 3)), "yaws": np.zeros(2),
           "scores": np.array([0.9, 0.8]), "labels": np.array([0, 1]), "sample_token": "t"}
    out = keep_visible(det, cams)
    assert out["scores"].tolist() == [0.9] and out["labels"].tolist() == [0] and out["sample_token"] == "t"


def test_mismatched_rows_and_bad_cameras_are_refused():
    with pytest.raises(ValueError, match="one M"):
        boxes_visible(np.zeros((2, 3)), np.ones((1, 3)), np.zeros(2), [])
    with pytest.raises(ValueError, match="camera 0"):
        boxes_visible(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1),
                      [{"intrinsics": np.eye(2), "sensor2ego": np.eye(4), "width": 10, "height": 10}])


def test_what_a_preset_feeds_the_network_on_the_waymo_rig(tmp_path):
    """The waymo2nus preset's training items (what the batch builder turns into targets) hold only camera-visible
    boxes, and the rule did drop some of the annotated ones; switched off, every annotated box comes back."""
    import torch

    from dgbev_warp.config import get_preset
    from dgbev_warp.training.data_setup import build_domain

    cfg = get_preset("waymo2nus")
    d = cfg.data
    d.synth_dir, d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = str(tmp_path), 1, 1, 2, 0.05
    assert d.camera_visible_gt
    dom = build_domain(cfg, get_rig("waymo"), "train", torch.device("cpu"), log=lambda *a: None, progress=False)
    kept = dropped = 0
    for i in range(len(dom.dataset)):
        item = dom.dataset[i]
        assert boxes_visible(item["gt_centers"], item["gt_sizes"], item["gt_yaws"], item["cameras"]).all()
        annotated = int((dom.dataset.reader[i].boxes.labels >= 0).sum())
        kept += len(item["gt_labels"])
        dropped += annotated - len(item["gt_labels"])
    assert kept > 0 and dropped > 0
    d.camera_visible_gt = False
    dom = build_domain(cfg, get_rig("waymo"), "train", torch.device("cpu"), log=lambda *a: None, progress=False)
    assert sum(len(dom.dataset[i]["gt_labels"]) for i in range(len(dom.dataset))) == kept + dropped
