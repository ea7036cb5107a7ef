"""Each learning-curve point and each row of a Table 1 cell is the evaluation it claims to be.

One ``tiny`` cell trains on small hand-built Lyft- and nuScenes-format sets (``--data-root`` style roots instead of
rendered ones, so that the test takes seconds). The model's weights are copied after every training chunk; after the
run, each intermediate curve point is re-evaluated from its copy on the *target* domain with the schedule's
``curve_samples``, and the final point and the two rows from the final weights on the target and the source (all
samples): NDS*, mAP and the TP errors must be those of these re-evaluations, at the step the point names.
"""
import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dgbev_warp.data.formats.lyft_writer import write_lyft
from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.sample import Boxes
from dgbev_warp.training import table1, table1_runner
from dgbev_warp.training.trainer import Trainer

SPLITS = {"toy-a": "train", "toy-b": "val"}


def _near(samples, seed):
    """toy samples with their boxes moved next to the ego (inside the BEV grid and the evaluation range)."""
    rng = np.random.default_rng(seed)
    for s, images in samples:
        b = s.boxes
        n = len(b)
        c = np.c_[rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(0.5, 1.0, n)]
        s.boxes = Boxes(centers=c, sizes=b.sizes, yaws=b.yaws, velocities=b.velocities, categories=b.categories,
                        labels=b.labels, instance_ids=b.instance_ids, num_lidar_pts=b.num_lidar_pts + 1,
                        num_radar_pts=b.num_radar_pts)
        yield s, images


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("t1curve")
    rig = toy_rig(("CAM_FRONT", "CAM_BACK"), width=64, height=48)
    lyft = write_lyft(base / "lyft", _near(toy_samples(rig, samples_per_scene=2, seed=1), 1), SPLITS, rig)
    nus = write_nuscenes(base / "nus", _near(toy_samples(rig, samples_per_scene=2, seed=2), 2), SPLITS, rig)
    return base, lyft, nus


def test_curve_points_and_rows_are_the_evaluations_they_claim(roots, monkeypatch, one_thread):
    base, lyft, nus = roots
    real_scale_config = table1.scale_config

    def scale_config(*a, **kw):
        cfg, sched = real_scale_config(*a, **kw)
        cfg.data.source_root, cfg.data.target_root = str(lyft), str(nus)
        cfg.data.input_scale = 0.125  # half the tiny scale's input: the evaluations below take half the time
        cfg.data.camera_visible_gt = False  # every hand-written box counts: the curve's values, not visibility
        return cfg.validate(), sched

    monkeypatch.setattr(table1_runner, "scale_config", scale_config)  # where a cell takes its config
    weights, trainers = {}, []
    real_train = Trainer.train

    def train(self, *a, **kw):
        out = real_train(self, *a, **kw)
        weights[self.step] = copy.deepcopy(self.model.state_dict())
        trainers.append(self)
        return out

    monkeypatch.setattr(Trainer, "train", train)
    out = base / "out"
    rows = table1.run_cell("lyft2nus", "dgbev", 0, "tiny", out, None, log=lambda *a: None)
    cfg, sched = scale_config("lyft2nus", "dgbev", 0, "tiny")
    cell = json.loads((out / "lyft2nus-dgbev-s0" / "cell.json").read_text())
    curve = cell["curve"]
    steps = cfg.train.steps
    assert [p["step"] for p in curve] == list(range(sched.curve_every, steps + 1, sched.curve_every))
    monkeypatch.setattr(Trainer, "train", real_train)
    trainer = trainers[-1]
    for p in curve[:-1]:
        trainer.model.load_state_dict(weights[p["step"]])
        rep = trainer.evaluate("nuscenes", save_predictions=False, max_samples=sched.curve_samples)
        assert p["samples"] == rep["num_samples"] == sched.curve_samples
        assert p["target_nds_star"] == pytest.approx(rep["NDS_star"], abs=1e-9), p
        assert p["target_map"] == pytest.approx(rep["mAP"], abs=1e-9), p
    trainer.model.load_state_dict(weights[steps])
    reports = {dom: trainer.evaluate(dom, save_predictions=False) for dom in ("lyft", "nuscenes")}
    assert curve[-1]["target_nds_star"] == pytest.approx(reports["nuscenes"]["NDS_star"], abs=1e-9)
    assert curve[-1]["target_map"] == pytest.approx(reports["nuscenes"]["mAP"], abs=1e-9)
    assert curve[-1]["samples"] == reports["nuscenes"]["num_samples"] > sched.curve_samples
    for row in rows:
        rep = reports["lyft" if row["domain"] == "source" else "nuscenes"]
        for key, rkey in (("map", "mAP"), ("mate", "mATE"), ("mase", "mASE"), ("maoe", "mAOE"),
                          ("nds_star", "NDS_star")):
            assert row[key] == pytest.approx(rep[rkey], abs=1e-9), (row["domain"], key)
        assert row["steps"] == steps
    # the two domains' reports differ, so a point or row of the wrong domain shows
    src, tgt = reports["lyft"], reports["nuscenes"]
    assert all(abs(src[k] - tgt[k]) > 1e-6 for k in ("mATE", "mASE", "mAOE", "NDS_star")), (src, tgt)
