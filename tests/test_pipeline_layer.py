"""The detection pipeline under training (``dgbev_warp.pipeline``): the typed item, the no-augmentation
preprocessor, ``build_detector`` and ``evaluate`` on a small written nuScenes set, without a trainer."""
from pathlib import Path

import numpy as np
import pytest
import torch

from dgbev_warp.config import get_preset
from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset
from dgbev_warp.pipeline.batch import BatchBuilder
from dgbev_warp.pipeline.dataset import DetectionDataset
from dgbev_warp.pipeline.detector import WeightsMismatch, build_detector, load_weights
from dgbev_warp.pipeline.domain import DomainData
from dgbev_warp.pipeline.evaluate import Predictions, evaluate, predict, score
from dgbev_warp.pipeline.item import Item
from dgbev_warp.pipeline.preprocess import Preprocessor
from dgbev_warp.rigs import get_rig

CPU = torch.device("cpu")
SCENES = ("pipe-a", "pipe-b")


def _cfg():
    cfg = get_preset("cpu_smoke")
    cfg.data.source, cfg.data.target = "nuscenes", "nuscenes"
    cfg.train.batch_size = 2
    cfg.train.eval_score_threshold = 0.0  # every decoded box counts: an untrained model still predicts some
    return cfg.validate()


@pytest.fixture(scope="module")
def domain(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline_nus")
    rig = toy_rig(("CAM_FRONT", "CAM_BACK"), width=64, height=36)
    write_nuscenes(root, toy_samples(rig, scenes=SCENES, samples_per_scene=3), {s: "val" for s in SCENES}, rig)
    reader = open_dataset(root, split="val")
    ds = DetectionDataset(reader)
    return DomainData("nuscenes", Path(root), ds, list(reader.classes), True, True, "nuscenes", "nuscenes",
                      get_rig("nuscenes"))


@pytest.fixture(scope="module")
def detector(domain):
    torch.manual_seed(0)
    cfg = _cfg()
    return cfg, build_detector(cfg, domain.class_names, domain.has_velocity, device=CPU)


def test_item_is_the_dataset_layout(domain):
    d = domain.dataset[0]
    item = Item.from_dict(d)
    assert item.as_dict().keys() == d.keys()
    assert all(item.as_dict()[k] is d[k] for k in d)  # the arrays are shared, not copied
    with pytest.raises(KeyError, match="not fields of Item"):
        Item.from_dict({**d, "depth": None})
    own = Item.from_cameras(d["images"], d["intrinsics"], d["sensor2ego"])
    assert own.as_dict().keys() == d.keys() and own.gt_centers.shape == (0, 3) and own.lidar.shape == (0, 3)
    assert [c["width"] for c in own.cameras] == [int(im.shape[2]) for im in d["images"]]


def test_preprocessor_is_the_batch_builder_without_augmentation(domain, detector):
    cfg, det = detector
    items = [domain.dataset[i] for i in range(2)]
    pre = Preprocessor(cfg, domain.rig, CPU, det.hooks)
    a = pre([Item.from_dict(it) for it in items], det.model.stride, with_depth_targets=True)
    b = BatchBuilder(cfg, domain.rig, CPU, det.hooks)(items, None, det.model.stride, with_depth_targets=True)
    for k in ("images", "intrinsics", "sensor2ego", "img_aug", "bev_aug", "depth_targets"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=0, atol=0)
    torch.testing.assert_close(a.bev_aug, torch.eye(4).expand(2, 4, 4))  # no BEV augmentation
    assert pre.input_hw == cfg.input_size_for(domain.rig)


def test_build_detector_names_bad_arguments_and_checks_weights(detector):
    cfg, det = detector
    with pytest.raises(ValueError, match="class_names"):
        build_detector(cfg, [], True, device=CPU)
    other = build_detector(cfg, ["car", "truck"], True, device=CPU)  # another head: two heatmap groups
    with pytest.raises(WeightsMismatch, match="another architecture"):
        load_weights(other, det.model.state_dict())
    same = load_weights(build_detector(cfg, det.class_names, True, device=CPU), det.model.state_dict())
    for (k, v), w in zip(same.model.state_dict().items(), det.model.state_dict().values()):
        assert torch.equal(v, w), k
    assert not same.model.training


def test_evaluate_is_the_union_of_process_shares(domain, detector):
    """Two shards predicted separately (as two DDP processes do) and scored together give evaluate's report."""
    cfg, det = detector
    report, preds = evaluate(det.model, domain, cfg, det.hooks, CPU)
    n = len(domain.dataset)
    assert report["num_samples"] == n == len(preds.preds) == len(preds.gts)
    assert [m["sample_token"] for m in preds.metas] == [domain.dataset[i]["token"] for i in range(n)]
    assert report["input_size"] == list(cfg.input_size_for(domain.rig))
    parts = Predictions()
    for rank in range(2):
        part, _, _ = predict(det.model, det.hooks, cfg, domain, np.arange(n)[rank::2], CPU)
        parts.extend(part)
    assert len(parts.preds) == len(parts.gts) == len(parts.metas) == n  # every list holds both shares
    assert sorted(m["sample_token"] for m in parts.metas) == sorted(p["sample_token"] for p in preds.preds)
    order = np.argsort([p["sample_token"] for p in parts.preds], kind="stable")
    ref = np.argsort([p["sample_token"] for p in preds.preds], kind="stable")
    for i, j in zip(order, ref):
        np.testing.assert_allclose(parts.preds[i]["scores"], preds.preds[j]["scores"], rtol=1e-5, atol=1e-6)
    again = score(det.model, domain, parts)
    for key in ("mAP", "NDS_star", "num_samples"):
        assert again[key] == pytest.approx(report[key], abs=1e-9) or (np.isnan(again[key]) and np.isnan(report[key]))
    small, p2 = evaluate(det.model, domain, cfg, det.hooks, CPU, max_samples=2)
    assert small["num_samples"] == 2 and len(p2.preds) == 2


def test_inference_takes_a_rig_file_for_its_images(domain, detector):
    from dgbev_warp.infer import Inference
    from dgbev_warp.rigs import EXAMPLES_DIR

    cfg, det = detector
    van = EXAMPLES_DIR / "van4.yaml"
    inf = Inference(cfg, det.model.state_dict(), det.class_names, True, "nuscenes", rig=str(van))
    assert inf.rig.name == get_rig(van).name and inf.train_rig.name == "nuscenes"
    d = domain.dataset[0]
    boxes = inf([im.permute(1, 2, 0).numpy() for im in d["images"]], d["intrinsics"], d["sensor2ego"])
    assert inf._preprocessors[str(van)].input_hw == cfg.input_size_for(get_rig(van))  # the van's input geometry
    same = inf(torch.stack(d["images"]), d["intrinsics"], d["sensor2ego"], dataset=get_rig(van))  # a Rig per call: the same
    np.testing.assert_array_equal(boxes.scores, same.scores)
    with pytest.raises(ValueError, match=r"rig must be one of nuscenes, lyft, waymo or a rig file.*nope\.yaml"):
        Inference(cfg, det.model.state_dict(), det.class_names, True, "nuscenes", rig="nope.yaml")


def test_prediction_runs_without_autograd_and_keeps_the_gt_as_stored(domain, detector, monkeypatch):
    """predict runs the model with grad off (no graph is kept across an evaluation), and the GT boxes it returns are
    float32, as a predictions file stores them, so that a report recomputed from the file is the same report."""
    cfg, det = detector
    seen = []
    forward = type(det.model).forward

    def spy(self, *args, **kwargs):
        seen.append(torch.is_grad_enabled())
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(type(det.model), "forward", spy)
    with torch.enable_grad():
        p, _, _ = predict(det.model, det.hooks, cfg, domain, np.arange(2), CPU)
    assert seen and not any(seen)
    for g in p.gts:
        assert all(g[k].dtype == np.float32 for k in ("centers", "sizes", "yaws"))


def test_score_evaluates_velocity_and_attributes_only_where_both_sides_have_them(domain, detector):
    """Velocity is scored when the domain has velocity labels and the model predicts velocity; the predicted
    attributes (a dataset with vehicle attributes only) follow the predicted speed; a domain of another format is
    scored without attributes."""
    import copy
    import dataclasses

    from dgbev_warp.eval.attributes import VEHICLE_ATTRIBUTES

    cfg, det = detector
    assert det.model.dims.with_velocity and domain.has_velocity and domain.format == "nuscenes"
    p, _, _ = predict(det.model, det.hooks, cfg, domain, np.arange(len(domain.dataset)), CPU)
    assert sum(len(q["scores"]) for q in p.preds) > 0
    moving, parked = VEHICLE_ATTRIBUTES["nuscenes"]
    fast = copy.deepcopy(p)
    for q in fast.preds:  # every predicted vehicle at 10 m/s
        q["velocities"] = np.full((len(q["scores"]), 2), 10.0, dtype=np.float32)
    rep = score(det.model, domain, fast)
    assert rep["config"]["with_velocity"] and rep["config"]["with_attributes"]
    assert all(a == moving for q in fast.preds for a in q["attributes"])
    still = copy.deepcopy(p)
    for q in still.preds:
        q["velocities"] = np.zeros((len(q["scores"]), 2), dtype=np.float32)
    score(det.model, domain, still)
    assert all(a == parked for q in still.preds for a in q["attributes"])
    no_vel = score(det.model, dataclasses.replace(domain, has_velocity=False), copy.deepcopy(p))
    assert not no_vel["config"]["with_velocity"]
    other = score(det.model, dataclasses.replace(domain, format="waymo"), copy.deepcopy(p))
    assert not other["config"]["with_attributes"] and other["NDS"] is None
