"""What a user hands the project and gets back, stated from the documentation rather than from the code:

* inference: an image whose colours are known (left half pure red, right half pure blue, RGB as the README and
  ``infer``'s docstring say numpy images are) reaches the network as ImageNet-normalised RGB: channel 0 of the left
  half is ``(255 − 0.485·255) / (0.229·255)``, channel 2 there ``(0 − 0.406) / 0.225``; the uint8 tensor input
  ``[N, 3, H, W]`` gives the same tensor.
* resume: docs/training.md's list of what may differ on resume (run length, cadence, device, evaluation and data
  location), written out here key by key, each changed alone on a saved training checkpoint: accepted; a key of the
  model, the data or the optimisation: refused.
* run-folder lock: a lock naming another host is never judged by a pid lookup on this one.
* Table 1 aggregation: hand-made finished cells, the mean and spread recomputed with numpy per (pair, method,
  domain).
"""
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from dgbev_warp.config import ExperimentConfig, apply_override, get_preset, to_dict
from dgbev_warp.rigs import get_rig

TINY = ["model.backbone_width=8", "model.context_channels=8", "model.neck_channels=16",
        "model.depthnet_channels=16", "model.bev_channels=16", "model.bev_neck_channels=8", "model.head_channels=8",
        "model.grid_xbound=-51.2,51.2,3.2", "model.grid_ybound=-51.2,51.2,3.2", "data.input_scale=0.125",
        "train.device=cpu"]


def _cfg(*sets) -> ExperimentConfig:
    cfg = get_preset("cpu_smoke")
    for s in TINY + list(sets):
        apply_override(cfg, s)
    return cfg.validate()


# ---- inference ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def inference():
    from types import SimpleNamespace

    from dgbev_warp.infer import Inference
    from dgbev_warp.pipeline.dg_hooks import DGHooks

    cfg = _cfg()
    model = DGHooks(cfg, get_rig("nuscenes"), torch.device("cpu")).build_model(
        SimpleNamespace(class_names=["vehicle"], has_velocity=True), cfg)
    return Inference(cfg, model.state_dict(), ["vehicle"], True, "nuscenes")


def _network_images(det, images, K, T):
    seen = []
    hook = det.model.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()))
    try:
        det(images, K, T, dataset="nuscenes")
    finally:
        hook.remove()
    return seen[0]  # [1, N, 3, H, W]


def test_a_red_left_half_reaches_the_network_as_red(inference):
    W, H = 352, 198
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : W // 2, 0] = 255  # left: pure red (RGB)
    img[:, W // 2:, 2] = 255  # right: pure blue
    img2 = np.zeros_like(img)
    img2[..., 1] = 255  # a second camera: pure green
    K = np.array([[300.0, 0, W / 2 - 0.5], [0, 300.0, H / 2 - 0.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = [[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    T[:3, 3] = [1.5, 0, 1.5]
    x = _network_images(inference, [img, img2], [K, K], [T, T])
    assert x.shape[:3] == (1, 2, 3)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    red, blue, green = [(np.array(c) - mean) / std for c in ((1.0, 0, 0), (0, 0, 1.0), (0, 1.0, 0))]
    w_in = x.shape[-1]
    left = x[0, 0, :, 2:-2, 2: w_in // 2 - 3].reshape(3, -1)
    right = x[0, 0, :, 2:-2, w_in // 2 + 3: -2].reshape(3, -1)
    for block, want in ((left, red), (right, blue)):
        np.testing.assert_allclose(block.mean(1).numpy(), want, atol=1e-4)
        np.testing.assert_allclose(block.std(1).numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(x[0, 1, :, 2:-2, 2:-2].reshape(3, -1).mean(1).numpy(), green, atol=1e-4)
    # the uint8 tensor input [N, 3, H, W] is in the same order
    t = torch.from_numpy(np.stack([img, img2])).permute(0, 3, 1, 2).contiguous()
    torch.testing.assert_close(_network_images(inference, t, [K, K], [T, T]), x)


def _model_state(cfg, with_velocity, names=("vehicle",), dataset=None):
    from types import SimpleNamespace

    from dgbev_warp.pipeline.dg_hooks import DGHooks

    return DGHooks(cfg, get_rig(dataset or cfg.train_dataset), torch.device("cpu")).build_model(
        SimpleNamespace(class_names=list(names), has_velocity=with_velocity), cfg).state_dict()


@pytest.mark.parametrize("with_velocity", [True, False])
def test_a_checkpoint_rebuilds_the_model_it_was_trained_as(tmp_path, with_velocity):
    """What the trainer stores (weights, config, model_meta) comes back: class names, velocity head, dataset, device;
    a checkpoint without model_meta takes the velocity head from its weights and the default class."""
    from dgbev_warp.infer import Inference
    from dgbev_warp.training.checkpoint import save_checkpoint

    cfg = _cfg("train.device=auto")
    other = "nuscenes" if cfg.train_dataset != "nuscenes" else "lyft"  # not the config's: taken from model_meta
    state = _model_state(cfg, with_velocity, ("vehicle", "pedestrian"), other)
    meta = {"class_names": ["vehicle", "pedestrian"], "with_velocity": with_velocity, "train_dataset": other}
    save_checkpoint(tmp_path / "a.pt", model=state, config=to_dict(cfg), model_meta=meta)
    det = Inference.from_checkpoint(tmp_path / "a.pt", device="cpu")
    assert det.class_names == ["vehicle", "pedestrian"] and det.train_dataset == other
    assert det.device == torch.device("cpu") and det.cfg.train.device == "cpu"
    assert bool(det.model.dims.with_velocity) is with_velocity
    for k, v in det.model.state_dict().items():
        torch.testing.assert_close(v, state[k])
    one = _model_state(cfg, with_velocity)
    save_checkpoint(tmp_path / "b.pt", model=one, config=to_dict(cfg))  # no model_meta (an older checkpoint)
    det = Inference.from_checkpoint(tmp_path / "b.pt")
    assert det.class_names == ["vehicle"] and bool(det.model.dims.with_velocity) is with_velocity
    assert det.train_dataset == cfg.train_dataset
    save_checkpoint(tmp_path / "c.pt", model=one, config=to_dict(cfg), model_meta="not a dict")
    assert Inference.from_checkpoint(tmp_path / "c.pt").class_names == ["vehicle"]
    # model_meta describes the model: weights of a velocity head it does not have do not fit
    save_checkpoint(tmp_path / "d.pt", model=_model_state(cfg, True), config=to_dict(cfg),
                    model_meta={"with_velocity": False})
    with pytest.raises(ValueError, match="do not fit the model its config describes"):
        Inference.from_checkpoint(tmp_path / "d.pt")


def test_checkpoints_that_cannot_rebuild_the_model_are_refused(tmp_path):
    from dgbev_warp.infer import Inference
    from dgbev_warp.training.checkpoint import save_checkpoint

    cfg = _cfg()
    state = _model_state(cfg, True, dataset="nuscenes")
    for name, content in (("bare", dict(model=state)), ("noconfig", dict(model=state, config="x")),
                          ("nomodel", dict(config=to_dict(cfg))), ("listmodel", dict(model=[1], config=to_dict(cfg)))):
        save_checkpoint(tmp_path / f"{name}.pt", **content)
        with pytest.raises(ValueError, match=rf"checkpoint {tmp_path / name}\.pt is not a train/run\.py checkpoint "
                                             r"with its config \(it needs the 'model' and 'config' entries\)"):
            Inference.from_checkpoint(tmp_path / f"{name}.pt")
    missing = {k: v for k, v in state.items() if not k.startswith("head.")}
    n_missing = len(state) - len(missing)
    with pytest.raises(ValueError, match=rf"do not fit the model its config describes \(another architecture\): "
                                         rf"{n_missing} of the model's tensors missing, e\.g\. head\."):
        Inference(cfg, missing, ["vehicle"], True, "nuscenes")
    extra = dict(state, **{"neck.extra.weight": torch.zeros(1), "x.a": torch.zeros(1), "x.b": torch.zeros(1),
                           "x.c": torch.zeros(1)})
    with pytest.raises(ValueError, match=r"\(another architecture\): 4 tensors the model does not have, e\.g\. "
                                         r"neck\.extra\.weight, x\.a, x\.b$"):
        Inference(cfg, extra, ["vehicle"], True, "nuscenes")
    # a DIFL domain head the trainer kept is not needed for inference
    Inference(cfg, dict(state, **{"domain_head.fc.weight": torch.zeros(2)}), ["vehicle"], True, "nuscenes")


# ---- resume -------------------------------------------------------------------------------------------------
# docs/training.md "Checkpoints, resume and evaluation": only run length, cadence, device, evaluation and data-location keys may
# differ on resume (with the same global batch); each key with another valid value
MAY_DIFFER = {
    "train.steps": "37",  # run length
    "train.log_every": "3", "train.ckpt_every": "7", "train.eval_every": "5", "train.ckpt_keep": "2",  # cadence
    "train.device": "cuda", "data.synth_device": "cpu",  # device
    "train.compile": "aot_eager", "train.memory_format": "channels_last", "train.prefetch": "off",  # how it runs
    "train.eval_score_threshold": "0.2", "data.max_val_samples": "3",  # evaluation
    "data.synth_dir": "/elsewhere/synth", "data.source_root": "/elsewhere/src",  # data location
    "data.target_root": "/elsewhere/tgt", "note": "resumed",
}
MUST_EQUAL = {"train.lr": "0.0007", "train.seed": "5", "model.head_channels": "16", "data.flip": "false",
              "data.synth_scale": "0.07", "method": "oracle", "train.warmup_steps": "3", "idd.enabled": "false"}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A training checkpoint as the trainer writes it (saved and loaded back through the checkpoint module)."""
    from dgbev_warp.training.checkpoint import load_training_checkpoint, rng_state, save_checkpoint

    cfg = _cfg("train.batch_size=2")
    path = tmp_path_factory.mktemp("resume") / "last.pt"
    save_checkpoint(path, model={"w": torch.ones(2)}, optimizer={}, scheduler={}, step=4, rng=rng_state(),
                    config=to_dict(cfg), global_batch=2, world_size=1)
    return path, load_training_checkpoint(path)


@pytest.mark.parametrize("key", sorted(MAY_DIFFER))
def test_resume_accepts_another_value_of_each_key_the_readme_lets_differ(saved, key, tmp_path):
    from dgbev_warp.training.trainer import check_resume

    path, ck = saved
    cfg = _cfg("train.batch_size=2", f"{key}={MAY_DIFFER[key]}")
    assert to_dict(cfg) != ck["config"]
    check_resume(ck, cfg, 1, path, tmp_path)  # no error
    # the per-process batch may change with the number of processes when the global batch stays
    check_resume(ck, _cfg("train.batch_size=1", f"{key}={MAY_DIFFER[key]}"), 2, path, tmp_path)


@pytest.mark.parametrize("key", sorted(MUST_EQUAL))
def test_resume_refuses_a_key_of_the_run_itself(saved, key, tmp_path):
    from dgbev_warp.training.trainer import check_resume

    path, ck = saved
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        check_resume(ck, _cfg("train.batch_size=2", f"{key}={MUST_EQUAL[key]}"), 1, path, tmp_path)
    with pytest.raises(ValueError, match="global batch"):
        check_resume(ck, _cfg("train.batch_size=1"), 1, path, tmp_path)


# ---- run-folder lock ----------------------------------------------------------------------------------------
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_lock_of_another_host_is_not_judged_by_a_local_pid(tmp_path):
    from dgbev_warp.training.run_folder import RunFolderError, acquire_lock

    other = socket.gethostname() + "-elsewhere"
    for pid in (_dead_pid(), os.getpid()):  # dead here / this very pid here: says nothing about the other host
        folder = tmp_path / f"run{pid}"
        folder.mkdir()
        (folder / ".lock").write_text(f"{pid} {other}\n")
        with pytest.raises(RunFolderError, match=rf"pid {pid} on host {other}"):
            acquire_lock(folder)
        assert (folder / ".lock").read_text() == f"{pid} {other}\n"  # left as it was


def test_a_dead_local_lock_is_taken_over_and_a_live_one_is_not(tmp_path):
    from dgbev_warp.training.run_folder import RunFolderError, acquire_lock, release_lock

    for text in (f"{_dead_pid()} {socket.gethostname()}\n", f"{_dead_pid()}\n"):  # no host: this host's
        folder = tmp_path / f"r{abs(hash(text))}"
        folder.mkdir()
        (folder / ".lock").write_text(text)
        lock = acquire_lock(folder)
        assert lock.read_text().split() == [str(os.getpid()), socket.gethostname()]
        assert acquire_lock(folder) == lock  # held by this process already
        release_lock(lock)
        assert not lock.exists()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        folder = tmp_path / "live"
        folder.mkdir()
        (folder / ".lock").write_text(f"{holder.pid}\n")
        with pytest.raises(RunFolderError, match=rf"pid {holder.pid};"):
            acquire_lock(folder)
    finally:
        holder.kill()
        holder.wait()


# ---- Table 1 aggregation ------------------------------------------------------------------------------------
def _cells(out, rng):
    """Finished cells of two pairs × two methods × three seeds, each with a source and a target row of its own
    numbers; returns the rows as written."""
    from dgbev_warp.training.table1 import scale_config

    rows = []
    for pair in ("lyft2nus", "nus2lyft"):
        for method in ("source_only", "dgbev"):
            for seed in (0, 1, 2):
                cfg, _ = scale_config(pair, method, seed, "tiny")
                cell_rows = []
                for domain in ("source", "target"):
                    cell_rows.append({"pair": pair, "method": method, "seed": seed, "domain": domain,
                                      "map": float(rng.uniform(0, 1)), "mate": 0.5, "mase": 0.3, "maoe": 0.4,
                                      "nds_star": float(rng.uniform(0, 1)), "steps": 10, "wall_s": 1.0,
                                      "device": "cpu", "commit": "abc", "heading": {"tp": 3, "flip_rate": 0.0, "axis_err": 0.1},
                                      "model_from": None})
                d = out / f"{pair}-{method}-s{seed}"
                d.mkdir(parents=True)
                (d / "cell.json").write_text(json.dumps({"rows": cell_rows, "config": to_dict(cfg), "curve": []}))
                rows += cell_rows
    return rows


def test_seed_mean_and_spread_over_the_rows_of_each_cell(tmp_path):
    from dgbev_warp.training import table1

    rows = _cells(tmp_path, np.random.default_rng(7))
    assert table1.collect_table("tiny", tmp_path, log=lambda *a: None) == 0
    spread = json.loads((tmp_path / "table1.json").read_text())["spread"]
    assert len(spread) == 2 * 2 * 2
    md = (tmp_path / "table1.md").read_text()
    for g in spread:
        mine = [r for r in rows if (r["pair"], r["method"], r["domain"]) == (g["pair"], g["method"], g["domain"])]
        nds = np.array([r["nds_star"] for r in mine])
        mp = np.array([r["map"] for r in mine])
        assert g["seeds"] == [0, 1, 2]
        assert g["nds_star_mean"] == pytest.approx(nds.mean(), abs=1e-12)
        assert (g["nds_star_min"], g["nds_star_max"]) == (nds.min(), nds.max())
        assert g["map_mean"] == pytest.approx(mp.mean(), abs=1e-12)
        assert (g["map_min"], g["map_max"]) == (mp.min(), mp.max())
        line = (f"| {g['pair']} | {g['method']} | {g['domain']} | 0,1,2 | {nds.mean():.3f} | "
                f"{nds.min():.3f}–{nds.max():.3f} | {mp.mean():.3f} | {mp.min():.3f}–{mp.max():.3f} |")
        assert line in md
    # one seed less of one cell: that group's numbers are over the two seeds left
    one = [r for r in rows if not (r["pair"] == "nus2lyft" and r["method"] == "dgbev" and r["seed"] == 1)]
    g = next(g for g in table1.seed_spread(one) if (g["pair"], g["method"], g["domain"]) ==
             ("nus2lyft", "dgbev", "target"))
    want = [r["nds_star"] for r in one if (r["pair"], r["method"], r["domain"]) == ("nus2lyft", "dgbev", "target")]
    assert g["seeds"] == [0, 2] and g["nds_star_mean"] == pytest.approx(np.mean(want), abs=1e-12)
