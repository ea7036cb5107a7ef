"""End-to-end parity with the nuscenes-devkit's own ``DetectionEval`` on a written nuScenes set.

The set has GT boxes with LiDAR points, radar-only boxes (``num_lidar_pts == 0 < num_radar_pts``) and boxes without
any points. The devkit keeps a GT box iff ``num_lidar_pts + num_radar_pts > 0`` (``load_gt`` / ``filter_eval_boxes``);
our path (nuScenes reader → training dataset item → ``evaluate_detections``) must give its numbers.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig
from dgbev_warp.data.sample import Boxes, CameraFrame, Sample
from dgbev_warp.eval.metrics import NUSCENES_CLASS_RANGE, EvalConfig, evaluate_detections

CATEGORIES = ["vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult", "movable_object.barrier",
              "movable_object.trafficcone", "vehicle.bicycle", "vehicle.motorcycle", "vehicle.trailer",
              "vehicle.construction"]
SCENES = ("par-a", "par-b")
PER_SCENE, PER_SAMPLE = 3, 40


def _level_pose(yaw: float, t) -> np.ndarray:
    """Ego → global rotating about z only, so that ego-frame and global-frame evaluations agree exactly."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


def _distance_away_from_ranges(rng, lo: float, hi: float) -> float:
    """A radius in [lo, hi) at least 0.5 m from every class range (30 / 40 / 50 m): no float rounding decides."""
    while True:
        r = rng.uniform(lo, hi)
        if all(abs(r - edge) > 0.5 for edge in (30.0, 40.0, 50.0)):
            return r


def _samples(seed: int = 0):
    """``(Sample, images)`` with random boxes around the ego; LiDAR counts 0 on ~40 % of the boxes, radar counts on
    half of those (and on some boxes with LiDAR points)."""
    rng = np.random.default_rng(seed)
    rig = toy_rig(("CAM_FRONT",))
    for s_i, scene in enumerate(SCENES):
        for k in range(PER_SCENE):
            ts = 1_600_000_000_000_000 + s_i * 100_000_000 + k * 500_000
            e2g = _level_pose(rng.uniform(-math.pi, math.pi), [300.0 + 50 * s_i + k, 800.0 - k, 0.0])
            m = PER_SAMPLE
            radius = np.array([_distance_away_from_ranges(rng, 2.0, 58.0) for _ in range(m)])
            ang = rng.uniform(-math.pi, math.pi, m)
            centers = np.c_[radius * np.cos(ang), radius * np.sin(ang), rng.uniform(0.4, 1.2, m)]
            sizes = np.c_[rng.uniform(0.5, 6.0, m), rng.uniform(0.5, 2.5, m), rng.uniform(0.8, 3.0, m)]
            lidar = np.where(rng.random(m) < 0.4, 0, rng.integers(1, 300, m))
            radar = np.where((lidar == 0) & (rng.random(m) < 0.5), rng.integers(1, 6, m), 0)
            radar = np.where((lidar > 0) & (rng.random(m) < 0.2), rng.integers(1, 6, m), radar)
            cats = [CATEGORIES[i] for i in rng.integers(0, len(CATEGORIES), m)]
            boxes = Boxes(centers=centers, sizes=sizes, yaws=rng.uniform(-math.pi, math.pi, m),
                          velocities=np.zeros((m, 2)), categories=cats, labels=-np.ones(m, np.int64),
                          instance_ids=[f"{scene}-{k}-obj{i}" for i in range(m)],
                          num_lidar_pts=lidar.astype(np.int64), num_radar_pts=radar.astype(np.int64))
            cams = [CameraFrame(c.name, Path(f"placeholder/{c.name}.jpg"), c.intrinsics.copy(), c.sensor2ego.copy(),
                                ts, c.width, c.height) for c in rig.cameras]
            images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in rig.cameras}
            pts = np.c_[rng.uniform(-20, 20, (50, 2)), rng.uniform(0, 2, 50), rng.uniform(0, 1, 50)].astype(np.float32)
            yield Sample(token=f"{scene}-{k}", scene=scene, timestamp=ts, cameras=cams, ego2global=e2g, boxes=boxes,
                         lidar_points=pts), images


def _predictions(items, class_names, seed: int = 1):
    """Ego-frame predictions: a noisy detection of most GT boxes (those without points too) plus false positives."""
    rng = np.random.default_rng(seed)
    preds = []
    for it in items:
        n = len(it["gt_labels"])
        hit = rng.random(n) < 0.85
        c = it["gt_centers"][hit] + np.c_[rng.normal(0, 0.6, (hit.sum(), 2)), rng.normal(0, 0.2, hit.sum())]
        s = it["gt_sizes"][hit] * rng.uniform(0.8, 1.2, (hit.sum(), 3))
        y = it["gt_yaws"][hit] + rng.normal(0, 0.3, hit.sum())
        lab = it["gt_labels"][hit]
        n_fp = 6
        ang, r = rng.uniform(-math.pi, math.pi, n_fp), rng.uniform(3, 45, n_fp)
        c = np.r_[c, np.c_[r * np.cos(ang), r * np.sin(ang), np.full(n_fp, 0.8)]]
        s = np.r_[s, rng.uniform(0.5, 5.0, (n_fp, 3))]
        y = np.r_[y, rng.uniform(-math.pi, math.pi, n_fp)]
        lab = np.r_[lab, rng.integers(0, len(class_names), n_fp)]
        preds.append(dict(sample_token=it["token"], centers=c, sizes=s, yaws=y, labels=lab.astype(np.int64),
                          scores=rng.uniform(0.05, 1.0, len(lab)), velocities=np.zeros((len(lab), 2))))
    return preds


def _devkit_results(preds, ego2global: dict, class_names) -> dict:
    """Our ego-frame predictions as a nuScenes result file (global frame)."""
    from pyquaternion import Quaternion

    results = {}
    for p in preds:
        e2g = ego2global[p["sample_token"]]
        q_ego = Quaternion(matrix=e2g[:3, :3])
        boxes = []
        for c, s, y, lab, sc in zip(p["centers"], p["sizes"], p["yaws"], p["labels"], p["scores"]):
            g = e2g[:3, :3] @ c + e2g[:3, 3]
            q = q_ego * Quaternion(axis=[0, 0, 1], angle=float(y))
            boxes.append(dict(sample_token=p["sample_token"], translation=[float(v) for v in g],
                              size=[float(s[1]), float(s[0]), float(s[2])], rotation=[float(v) for v in q.elements],
                              velocity=[0.0, 0.0], detection_name=class_names[int(lab)], detection_score=float(sc),
                              attribute_name=""))
        results[p["sample_token"]] = boxes
    return dict(meta=dict(use_camera=True, use_lidar=False, use_radar=False, use_map=False, use_external=False),
                results=results)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("nus_radar")
    write_nuscenes(root, _samples(), {s: "val" for s in SCENES}, toy_rig(("CAM_FRONT",)))
    return root


def test_radar_only_boxes_are_evaluated_like_the_devkit(written, tmp_path):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.nuscenes import NuScenes

    from dgbev_warp.data.readers import open_dataset
    from dgbev_warp.pipeline.dataset import DetectionDataset

    root = written
    reader = open_dataset(root, "val", classes="nuscenes10")
    names = reader.classes
    data = DetectionDataset(reader, cache_items=False)
    items = [data[i] for i in range(len(data))]
    assert len(items) == len(SCENES) * PER_SCENE
    lidar = np.concatenate([it["gt_num_lidar_pts"] for it in items])
    radar = np.concatenate([it["gt_num_radar_pts"] for it in items])
    assert ((lidar == 0) & (radar > 0)).sum() >= 20 and ((lidar == 0) & (radar == 0)).sum() >= 20  # both cases

    preds = _predictions(items, names)
    gts = [dict(sample_token=it["token"], centers=it["gt_centers"], sizes=it["gt_sizes"], yaws=it["gt_yaws"],
                velocities=it["gt_velocities"], labels=it["gt_labels"], num_lidar_pts=it["gt_num_lidar_pts"],
                num_radar_pts=it["gt_num_radar_pts"]) for it in items]
    cfg = EvalConfig(class_range=dict(NUSCENES_CLASS_RANGE))
    ours = evaluate_detections(preds, gts, names, cfg)

    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    e2g = {it["token"]: reader[i].ego2global for i, it in enumerate(items)}
    result_path = tmp_path / "results.json"
    result_path.write_text(json.dumps(_devkit_results(preds, e2g, names)))
    devkit = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(result_path), "val",
                           str(tmp_path / "out"), verbose=False)
    metrics, _ = devkit.evaluate()
    summary = metrics.serialize()

    assert ours["mAP"] == pytest.approx(summary["mean_ap"], abs=1e-9)
    for name in names:
        for th in cfg.dist_ths:
            assert ours["per_class"][name]["AP"][th] == pytest.approx(summary["label_aps"][name][th], abs=1e-9), \
                (name, th)
        for ours_key, dev_key in (("ATE", "trans_err"), ("ASE", "scale_err"), ("AOE", "orient_err")):
            want = summary["label_tp_errors"][name][dev_key]
            got = ours["per_class"][name][ours_key]
            assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, abs=1e-6), (name, ours_key)
    # the devkit's GT count after its filters = ours
    assert ours["counts"]["gt_evaluated"] == sum(len(v) for v in devkit.gt_boxes.boxes.values())

    # the radar counts matter here: a LiDAR-only filter drops the radar-only boxes and gives other numbers
    lidar_only = evaluate_detections(preds, [{k: v for k, v in g.items() if k != "num_radar_pts"} for g in gts],
                                     names, cfg)
    assert abs(lidar_only["mAP"] - summary["mean_ap"]) > 1e-3
    assert lidar_only["counts"]["gt_no_points"] > ours["counts"]["gt_no_points"]
