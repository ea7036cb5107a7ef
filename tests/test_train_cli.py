"""End-to-end: `python train/run.py` on a tiny synthetic world — run folder, exact resume, and clear errors."""
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from dgbev_warp.training.checkpoint import load_checkpoint
from dgbev_warp.training.cli import main
from dgbev_warp.training.trainer import DENSE_MODULES


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synth")


def tiny(synth_dir: Path, *extra: str) -> list[str]:
    sets = ["data.synth_scenes=1", "data.synth_val_scenes=1", "data.synth_samples_per_scene=2",
            "data.synth_scale=0.05", "data.input_scale=0.125", "data.max_val_samples=2", f"data.synth_dir={synth_dir}",
            "train.steps=2", "train.batch_size=1", "train.ckpt_every=2", "train.log_every=1", "train.warmup_steps=1",
            "model.backbone_width=8", "model.context_channels=8"]
    args = ["--cfg", "cpu_smoke", "--device", "cpu", "--no-progress"]
    for s in sets:
        args += ["--set", s]
    return args + list(extra)


def strict_load(path: Path):
    """JSON as a strict parser reads it: bare NaN / Infinity are an error."""
    def refuse(token):
        raise ValueError(f"{path} holds the non-JSON number {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_run_folder_holds_config_metrics_checkpoint_and_table(synth_dir, tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    for stale in ("predictions/nuscenes.pt", "viz/old.png", "checkpoints/last.pt", "config.json"):  # an earlier run
        (out / stale).parent.mkdir(parents=True, exist_ok=True)
        (out / stale).write_text("old run")
    (out / "notes.txt").write_text("mine")
    assert main(tiny(synth_dir, "--out", str(out), "--overwrite", "--set", "train.ckpt_every=1",
                     "--set", "train.ckpt_keep=1", "--set", "train.eval_every=1")) == 0
    printed = capsys.readouterr().out
    for name in ("config.json", "metrics.json", "results.txt", "train_log.jsonl", "checkpoints/last.pt"):
        assert (out / name).is_file(), name
    assert not (out / "viz").exists() and (out / "notes.txt").read_text() == "mine"  # only the old run's outputs went
    metrics = strict_load(out / "metrics.json")
    assert set(metrics["reports"]) == {"lyft", "nuscenes"}
    for rep in metrics["reports"].values():
        assert 0.0 <= rep["mAP"] <= 1.0 and 0.0 <= rep["NDS_star"] <= 1.0
        # both synthetic sets carry velocities and attributes (devkit schema): mAVE, mAAE and the official NDS exist
        assert rep["NDS"] is not None and 0.0 <= rep["NDS"] <= 1.0 and rep["mAAE"] is not None and "mAVE" in rep
    assert "NDS*" in printed and "(source)" in printed and "(target)" in printed and "expected to be low" in printed
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["steps"] == 2 and cfg["method"] == "dgbev" and cfg["difl"]["enabled"]
    branches = metrics["dpa_branches"]  # 2 steps x 1 sample x 6 cameras went through DPA
    assert sum(branches.values()) == 2 * 6 and set(branches) <= {"applied", "too_few", "collinear",
                                                                 "rank_deficient", "ill_conditioned", "residual", "disabled"}
    assert branches["disabled"] == 0
    assert (out / "predictions" / "nuscenes.pt").is_file()
    # checkpoints: last, the newest step checkpoint (keep limit 1) and the best of the evaluations every step
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert names == ["best.pt", "last.pt", "step-0000002.pt"], names
    best = load_checkpoint(out / "checkpoints" / "best.pt")
    assert best["best"]["metric"] == "NDS_star" and best["best"]["step"] == best["step"] in (1, 2)
    assert load_checkpoint(out / "checkpoints" / "step-0000002.pt")["step"] == 2
    # the evaluations are TensorBoard scalars: the training domain's every step, both domains at the end
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert [e.step for e in acc.Scalars("eval/lyft/NDS_star")] == [1, 2, 2]
    assert [e.step for e in acc.Scalars("eval/nuscenes/mAP")] == [2] and "train/total" in tags
    check_nuscenes_submission(out, synth_dir)


def check_nuscenes_submission(out: Path, synth_dir: Path) -> None:
    """The submission JSON is read by the devkit's own loader, and its boxes are the ego-frame predictions moved to
    the global frame by the devkit's own ego pose and Box transform."""
    from nuscenes import NuScenes
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    from dgbev_warp.viz.io import load_predictions

    path = out / "predictions" / "nuscenes_nuscenes_submission.json"
    boxes, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_camera"] and not meta["use_lidar"]
    pt = load_predictions(out / "predictions" / "nuscenes.pt")
    assert set(boxes.sample_tokens) == {p["sample_token"] for p in pt["predictions"]}
    nusc = NuScenes("v1.0-trainval", str(next(p for p in synth_dir.iterdir() if p.name.startswith("nuscenes"))),
                    verbose=False)
    checked = 0
    for p in pt["predictions"]:
        got = boxes.boxes[p["sample_token"]]
        assert len(got) == len(p["scores"])
        sample = nusc.get("sample", p["sample_token"])
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        for i, b in enumerate(got):
            c, (l, w, h) = p["centers"][i].double().numpy(), p["sizes"][i].double().tolist()
            ref = Box(c, [w, l, h], Quaternion(axis=[0, 0, 1], radians=float(p["yaws"][i])))
            ref.rotate(Quaternion(pose["rotation"]))
            ref.translate(pose["translation"])
            assert b.translation == pytest.approx(tuple(ref.center), abs=1e-3)
            assert b.size == pytest.approx((w, l, h), abs=1e-5)
            q = Quaternion(b.rotation)
            assert abs(float((q.conjugate * ref.orientation).w)) == pytest.approx(1.0, abs=1e-5)
            assert b.detection_name == "car" and b.detection_score == pytest.approx(float(p["scores"][i]), abs=1e-6)
            checked += 1
    assert checked > 0


def test_resume_continues_exactly(synth_dir, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # --resume auto where there is no run yet starts one
    assert main(tiny(synth_dir, "--out", str(straight), "--set", "train.steps=4", "--resume", "auto")) == 0
    assert main(tiny(synth_dir, "--out", str(resumed), "--set", "train.steps=4", "--stop-at", "2")) == 0
    assert load_checkpoint(resumed / "checkpoints" / "last.pt")["step"] == 2
    # the continuation needs no --cfg (the checkpoint's config), and the data may have moved
    moved = tmp_path / "moved"
    moved.symlink_to(synth_dir, target_is_directory=True)
    assert main(["--out", str(resumed), "--resume", "auto", "--no-progress", "--set", f"data.synth_dir={moved}"]) == 0
    a = load_checkpoint(straight / "checkpoints" / "last.pt")
    b = load_checkpoint(resumed / "checkpoints" / "last.pt")
    assert a["step"] == b["step"] == 4
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), rtol=1e-5, atol=1e-6), k


def train_each(synth_dir, tmp_path, key, values, *extra):
    """One tiny run per ``--set key=value``: {value: last checkpoint's model state}, {value: step 1's log record}."""
    runs, first = {}, {}
    for v in values:
        out = tmp_path / v
        assert main(tiny(synth_dir, "--out", str(out), "--set", f"{key}={v}", *extra)) == 0
        runs[v] = load_checkpoint(out / "checkpoints" / "last.pt")["model"]
        first[v] = json.loads((out / "train_log.jsonl").read_text().splitlines()[0])
    return runs, first


def assert_same_first_step(a: dict, b: dict, grad_rel: float = 1e-3) -> None:
    """Step 1 from the same weights: the same losses (rel 1e-4) and gradient norm (rel ``grad_rel``)."""
    for key in ("total", "heatmap", "bbox", "depth"):
        assert a[key] == pytest.approx(b[key], rel=1e-4), key
    assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=grad_rel)


def test_channels_last_training_matches_contiguous(synth_dir, tmp_path):
    # train.memory_format only changes the layout ("auto" = channels_last on CUDA); the math is the same
    runs, first = train_each(synth_dir, tmp_path, "train.memory_format", ("contiguous", "channels_last"))
    assert any(v.dim() == 4 and v.is_contiguous(memory_format=torch.channels_last) and not v.is_contiguous()
               for v in runs["channels_last"].values())  # conv weights were stored NHWC
    # the gradient norm within 1 %: NHWC and NCHW convolutions sum in other orders, and the smoke preset's batch
    # norms over 2 samples of tiny images amplify those last-bit differences in the backward (measured: 0.44 %)
    assert_same_first_step(first["channels_last"], first["contiguous"], grad_rel=1e-2)
    # (the trained weights are not compared: AdamW's first steps move every weight by ≈ lr whatever the gradient's
    # size, so last-bit gradient differences from another conv algorithm become lr-sized weight differences)
    assert runs["contiguous"].keys() == runs["channels_last"].keys()


def test_prefetched_batches_train_the_same_weights(synth_dir, tmp_path):
    # train.prefetch builds the next step's host batch (items, augmentation, DPA) in a background thread: the batches
    # depend only on (seed, step), so the run is the same bit for bit, and no batch past the last step is prepared
    runs, _ = train_each(synth_dir, tmp_path, "train.prefetch", ("off", "on"), "--set", "train.steps=3")
    for k, v in runs["off"].items():
        assert torch.equal(v, runs["on"][k]), k
    logs = {v: [json.loads(x) for x in (tmp_path / v / "train_log.jsonl").read_text().splitlines()] for v in ("off", "on")}
    assert [r["total"] for r in logs["on"]] == [r["total"] for r in logs["off"]] and len(logs["on"]) == 3
    branches = {v: json.loads((tmp_path / v / "metrics.json").read_text())["dpa_branches"] for v in ("off", "on")}
    assert branches["on"] == branches["off"] and sum(branches["on"].values()) == 3 * 6


def test_compiled_dense_modules_match_eager(synth_dir, tmp_path):
    # train.compile torch.compiles the backbone, neck, DepthNet, BEV encoder and head: same losses, same checkpoint keys
    # ("aot_eager" traces forward and backward as "inductor" does but runs them eagerly: inductor's CPU code generation
    # takes minutes, the GPU benchmark uses it)
    from torch._dynamo.utils import counters

    counters.clear()
    runs, first = train_each(synth_dir, tmp_path, "train.compile", ("off",), "--set", "train.steps=1")
    assert counters["stats"]["unique_graphs"] == 0
    more_runs, more_first = train_each(synth_dir, tmp_path, "train.compile", ("aot_eager",), "--set", "train.steps=1")
    runs.update(more_runs)
    first.update(more_first)
    assert counters["stats"]["unique_graphs"] >= len(DENSE_MODULES)  # each dense module was traced
    assert_same_first_step(first["aot_eager"], first["off"])
    assert runs["aot_eager"].keys() == runs["off"].keys()  # no "_orig_mod." prefixes: checkpoints load either way


def test_source_only_switches_dg_components_off(synth_dir, tmp_path):
    out = tmp_path / "so"
    assert main(tiny(synth_dir, "--out", str(out), "--method", "source_only", "--set", "train.steps=1")) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert not (cfg["idd"]["enabled"] or cfg["dpa"]["enabled"] or cfg["difl"]["enabled"])
    ck = load_checkpoint(out / "checkpoints" / "last.pt")
    assert not any(k.startswith("domain_head") for k in ck["model"])


@pytest.mark.parametrize("args, message", [
    (["--cfg", "lyft2mars"], "unknown preset"),
    (["--cfg", "cpu_smoke", "--set", "train.stepz=3"], "unknown config key"),
    (["--cfg", "cpu_smoke", "--set", "train.steps=many"], "train.steps"),
])
def test_bad_config_is_a_clear_error(args, message, capsys):
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_data_root_in_no_known_format(tmp_path, capsys):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("not a dataset")
    assert main(["--cfg", "cpu_smoke", "--device", "cpu", "--data-root", str(tmp_path / "junk"),
                 "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "junk") in err


def test_cuda_requested_but_absent(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["--cfg", "cpu_smoke", "--device", "cuda", "--out", str(tmp_path / "r")]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


def patch_loss_from_call(monkeypatch, first_call: int, change):
    """From the ``first_call``-th call on (1-based), the detector's loss dict goes through ``change(model, losses)``."""
    from dgbev_warp.model.detector import BEVDepthDetector

    real_loss = BEVDepthDetector.loss
    calls = {"n": 0}

    def patched(self, *a, **k):
        losses = real_loss(self, *a, **k)
        calls["n"] += 1
        if calls["n"] >= first_call:
            losses["loss"] = change(self, losses["loss"])
        return losses

    monkeypatch.setattr(BEVDepthDetector, "loss", patched)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(synth_dir, tmp_path, monkeypatch, capsys):
    patch_loss_from_call(monkeypatch, 3, lambda model, loss: loss * float("nan"))  # the third training step diverges
    out = tmp_path / "nan"
    assert main(tiny(synth_dir, "--out", str(out), "--set", "train.steps=4", "--set", "train.ckpt_every=1")) == 3
    err = capsys.readouterr().err
    assert "non-finite loss at step 2" in err and "written at step 2" in err
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 2


def test_nonfinite_gradient_stops_before_the_weights_change(synth_dir, tmp_path, monkeypatch, capsys):
    def nan_gradient(model, loss):  # the loss stays finite (0 * sqrt(0) = 0); its gradient is 0 * inf = NaN
        p = next(model.parameters())
        return loss + 0 * torch.sqrt(p - p.detach()).sum()

    patch_loss_from_call(monkeypatch, 2, nan_gradient)
    out = tmp_path / "nan_grad"
    assert main(tiny(synth_dir, "--out", str(out), "--set", "train.steps=4", "--set", "train.ckpt_every=100")) == 3
    err = capsys.readouterr().err
    assert "non-finite gradient norm" in err and "at step 1" in err
    assert "no checkpoint was written yet" in err
    assert not (out / "checkpoints" / "last.pt").exists()


def test_missing_camera_is_named(synth_dir, tmp_path):
    from dgbev_warp.data.readers import open_dataset
    from dgbev_warp.pipeline.dataset import DetectionDataset

    assert main(tiny(synth_dir, "--out", str(tmp_path / "r"), "--set", "train.steps=1")) == 0
    root = next(p for p in synth_dir.iterdir() if p.name.startswith("lyft"))
    ds = DetectionDataset(open_dataset(root, split="train"), camera_names=["CAM_FRONT", "CAM_NOPE"])
    with pytest.raises(KeyError, match="CAM_NOPE"):
        ds[0]


def test_eval_only_reproduces_the_metrics_of_the_run(synth_dir, tmp_path):
    out = tmp_path / "run"
    assert main(tiny(synth_dir, "--out", str(out))) == 0
    a = json.loads((out / "metrics.json").read_text())
    kept = {n: (out / n).read_bytes() for n in ("config.json", "metrics.json", "results.txt",
                                               "predictions/lyft.pt")}
    # into the run's own folder, without --cfg (the checkpoint's config) and with an evaluation override: the run's
    # files stay, the evaluation goes into a new subfolder
    assert main(["--out", str(out), "--eval-only", str(out / "checkpoints" / "last.pt"), "--no-progress",
                 "--set", "note=evaluated"]) == 0
    assert {n: (out / n).read_bytes() for n in kept} == kept
    sub, = [p for p in out.iterdir() if p.name.startswith("eval-")]
    assert json.loads((sub / "config.json").read_text())["note"] == "evaluated"
    b = json.loads((sub / "metrics.json").read_text())
    assert b["steps"] == a["steps"] == 2
    for dom in ("lyft", "nuscenes"):
        for key in ("mAP", "mATE", "mASE", "mAOE", "NDS_star"):
            assert b["reports"][dom][key] == pytest.approx(a["reports"][dom][key], abs=1e-6), (dom, key)
    check_inference(out, synth_dir)


def check_inference(out: Path, synth_dir: Path) -> None:
    """dgbev_warp.infer on a sample's images, intrinsics and camera poses gives the boxes the evaluation scored for
    it (predictions/<domain>.pt); the README's inference snippet runs with this run's checkpoint and data."""
    from dgbev_warp.data.readers import open_dataset
    from dgbev_warp.infer import Inference
    from dgbev_warp.viz.io import load_predictions

    det = Inference.from_checkpoint(out / "checkpoints" / "last.pt")
    for dom in ("nuscenes", "lyft"):
        root = next(p for p in synth_dir.iterdir() if p.name.startswith(dom))
        reader = open_dataset(root, split="val")
        evaluated = {p["sample_token"]: p for p in load_predictions(out / "predictions" / f"{dom}.pt")["predictions"]}
        sample = reader[0]
        cams = [sample.camera(n) for n in reader.camera_names]
        got = det([c.load_image() for c in cams], [c.intrinsics for c in cams], [c.sensor2ego for c in cams],
                  dataset=dom)
        want = evaluated[sample.token]
        assert len(got) == len(want["scores"]) > 0, dom
        for key in ("centers", "sizes", "yaws", "scores"):
            np.testing.assert_allclose(getattr(got, key), want[key].numpy(), rtol=1e-4, atol=1e-4, err_msg=key)
        assert got.names == ["vehicle"] * len(got)
    with pytest.raises(ValueError, match=r"cam2ego\[1\]"):
        bad = [c.sensor2ego.copy() for c in cams]
        bad[1][:3, :3] *= 2.0
        det([c.load_image() for c in cams], [c.intrinsics for c in cams], bad)
    from test_readme import use_blocks  # the README's snippet, with this run's checkpoint and data

    code = use_blocks()[1].replace("runs/cpu_smoke/checkpoints/last.pt", str(out / "checkpoints" / "last.pt"))
    code = code.replace('Path("data_cache/synth")', f"Path({str(synth_dir)!r})")
    scope = {}
    exec(compile(code, "README.md (Use: inference)", "exec"), scope)
    assert len(scope["boxes"]) > 0 and scope["boxes"].centers.shape[1] == 3


def test_dataset_reads_each_sample_once_when_caching(synth_dir, tmp_path):
    from dgbev_warp.data.readers import open_dataset
    from dgbev_warp.pipeline.dataset import DetectionDataset

    assert main(tiny(synth_dir, "--out", str(tmp_path / "r"), "--set", "train.steps=1")) == 0
    root = next(p for p in synth_dir.iterdir() if p.name.startswith("lyft"))
    reader = open_dataset(root, split="train")
    reads = []

    class Counting:  # the reader, counting its sample loads
        camera_names, dataset = reader.camera_names, reader.dataset

        def __len__(self):
            return len(reader)

        def __getitem__(self, i):
            reads.append(i)
            return reader[i]

    for cache, expected in ((True, [0, 1]), (False, [0, 1, 0, 1])):
        reads.clear()
        ds = DetectionDataset(Counting(), cache_items=cache)
        first = [ds[0], ds[1]]
        again = [ds[0], ds[1]]
        assert reads == expected
        for a, b in zip(first, again):
            assert a["token"] == b["token"] and len(a["images"]) == len(b["images"])
            assert all(torch.equal(x, y) for x, y in zip(a["images"], b["images"]))
            assert (a["lidar"] == b["lidar"]).all() and (a["gt_centers"] == b["gt_centers"]).all()


def test_no_progress_silences_every_bar(tmp_path, capfd):
    # a fresh synthetic folder, so that the renderer runs for the source (train) and the target (evaluation)
    assert main(tiny(tmp_path / "synth", "--out", str(tmp_path / "run"))) == 0
    printed = capfd.readouterr()
    text = printed.out + printed.err
    assert "(target)" in printed.out  # the run went through evaluation on the target
    # a plain line every train.log_every (1) steps instead of the bar
    assert re.search(r"^step 1/2 \(50%\) loss \d+\.\d{3} lr \S+ \d+\.\d{2} s/step eta 0:00:\d\d$", printed.out, re.M)
    assert re.search(r"^step 2/2 \(100%\) ", printed.out, re.M)
    for bar in ("lyft synth", "nuscenes synth", "sample/s", "it/s", "train:"):
        assert bar not in text, bar


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_refused_resume_or_eval_leaves_the_run_as_it_was(synth_dir, tmp_path, capsys):
    from dgbev_warp.training.cli import build_config, parse_args
    from dgbev_warp.training.trainer import Trainer

    out = tmp_path / "run"
    assert main(tiny(synth_dir, "--out", str(out), "--no-eval")) == 0
    before = snapshot(out)
    capsys.readouterr()
    # another config: refused before anything is written, naming the keys that differ and the run's own config
    assert main(tiny(synth_dir, "--out", str(out), "--no-eval", "--resume", "auto", "--set", "train.lr=0.005",
                     "--set", "model.context_channels=16")) == 2
    err = capsys.readouterr().err
    assert "train.lr (checkpoint 0.001, this run 0.005)" in err and "model.context_channels" in err
    assert f"--cfg {out / 'config.json'}" in err and "Traceback" not in err
    assert snapshot(out) == before
    # the API table1 uses (Trainer, then resume) writes nothing either
    cfg = build_config(parse_args(tiny(synth_dir, "--set", "train.lr=0.005")))
    trainer = Trainer(cfg, tmp_path / "cell", log=lambda *a, **k: None)
    with pytest.raises(ValueError, match=r"train\.lr"):
        trainer.resume(out / "checkpoints" / "last.pt")
    assert not (tmp_path / "cell").exists()
    # --eval-only with another architecture's weights: a clear error, nothing written
    assert main(tiny(synth_dir, "--out", str(tmp_path / "eval"), "--eval-only", str(out / "checkpoints" / "last.pt"),
                     "--set", "model.context_channels=16")) == 2
    err = capsys.readouterr().err
    assert "another architecture" in err and "model.context_channels (checkpoint 8, this run 16)" in err
    assert "load_state_dict" not in err and not (tmp_path / "eval").exists()


def test_resume_after_a_crash_does_not_repeat_logged_steps(synth_dir, tmp_path, monkeypatch):
    import subprocess
    import sys

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "crash"
    patch_loss_from_call(monkeypatch, 4, lambda model, loss: loss * float("nan"))  # step 4 diverges
    assert main(tiny(synth_dir, "--out", str(out), "--no-eval", "--set", "train.steps=4")) == 3  # ckpt_every=2
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 2
    steps = lambda: [json.loads(x)["step"] for x in (out / "train_log.jsonl").read_text().splitlines()]
    assert steps() == [1, 2, 3]  # step 3 was logged after the last checkpoint
    monkeypatch.undo()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out / "checkpoints" / f".last.pt.tmp-{dead.pid}"  # a checkpoint write that died
    stale.write_bytes(b"partial")
    assert main(tiny(synth_dir, "--out", str(out), "--no-eval", "--set", "train.steps=4", "--resume", "auto")) == 0
    assert steps() == [1, 2, 3, 4]  # not 1, 2, 3, 3, 4
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("train/total")] == [1, 2, 3, 4]
    assert not stale.exists()


def test_an_empty_validation_split_stops_the_run_before_it_trains(synth_dir, tmp_path, capsys):
    """A target root whose val split holds no scene: the error names the split and the root before step 1, so the
    training is not lost to an evaluation that could never run."""
    from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
    from dgbev_warp.data.formats.toy import toy_rig, toy_samples

    rig = toy_rig(("CAM_FRONT", "CAM_BACK"))
    root = write_nuscenes(tmp_path / "target", toy_samples(rig), {"toy-a": "train", "toy-b": "train"}, rig)
    out = tmp_path / "run"
    assert main(tiny(synth_dir, "--out", str(out), "--target-root", str(root))) == 2
    err = capsys.readouterr().err
    assert re.search(rf"the val split of the nuscenes data at {re.escape(str(root))} holds no samples", err), err
    log = out / "train_log.jsonl"
    assert not (log.is_file() and log.read_text().strip()), "a step trained before the empty split was found"
    assert not list((out / "checkpoints").glob("*.pt")) if (out / "checkpoints").is_dir() else True
