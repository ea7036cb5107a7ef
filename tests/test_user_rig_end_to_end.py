"""A user's own rig file, end to end: rendered by the synth CLI and read back by nuscenes-devkit, trained a few steps
as target (Oracle) and as source, and evaluated by ``python -m dgbev_warp.eval`` with per-camera numbers."""
import json
from pathlib import Path

import numpy as np
import pytest

from dgbev_warp.data.synth.rig_file import save_rig_file
from dgbev_warp.data.synth.rigs import get_rig

# two cameras, one of them portrait (height > width), neither like a built-in rig
TINY = {"name": "tiny_car", "cameras": [
    {"name": "CAM_FRONT", "width": 800, "height": 450, "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 399.5, "cy": 224.5},
     "translation": [1.5, 0.0, 1.4], "yaw_pitch_roll_deg": [0.0, 2.0, 0.0]},
    {"name": "CAM_LEFT_PORTRAIT", "width": 450, "height": 800,
     "intrinsics": {"fx": 400.0, "fy": 400.0, "cx": 224.5, "cy": 399.5},
     "translation": [1.0, 0.5, 1.6], "yaw_pitch_roll_deg": [90.0, 0.0, 0.0]}]}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("user_rig")
    save_rig_file(TINY, d / "tiny_car.yaml")
    return d


def _train_args(work: Path, *extra: str) -> list[str]:
    sets = ["data.synth_scenes=1", "data.synth_val_scenes=1", "data.synth_samples_per_scene=2",
            "data.synth_scale=0.05", "data.input_scale=0.125", "data.max_val_samples=2",
            f"data.synth_dir={work / 'synth'}", "train.steps=1", "train.batch_size=1", "train.ckpt_every=1",
            "train.log_every=1", "train.warmup_steps=1", "model.backbone_width=8", "model.context_channels=8",
            "model.neck_channels=16", "model.depthnet_channels=16", "model.bev_channels=16",
            "model.bev_neck_channels=8", "model.head_channels=8", "model.grid_xbound=-51.2,51.2,3.2",
            "model.grid_ybound=-51.2,51.2,3.2"]
    args = ["--cfg", "cpu_smoke", "--device", "cpu", "--no-progress"]
    for s in sets:
        args += ["--set", s]
    return args + list(extra)


@pytest.fixture(scope="module")
def trained(work):
    """Two 1-step runs: an Oracle with the rig as target (renders its set on first use), then a DG-BEV run with the
    rig as source (and target), evaluated; returns what the second run printed."""
    import contextlib
    import io

    from dgbev_warp.training.cli import main as train_main

    rig = str(work / "tiny_car.yaml")
    assert train_main(_train_args(work, "--method", "oracle", "--set", f"data.target={rig}", "--no-eval",
                                  "--out", str(work / "as_target"))) == 0
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert train_main(_train_args(work, "--set", f"data.source={rig}", "--set", f"data.target={rig}",
                                      "--out", str(work / "as_source"))) == 0
    return buf.getvalue()


def test_a_rig_file_renders_once_in_nuscenes_format_that_the_devkit_reads(work, trained, capsys):
    from nuscenes.nuscenes import NuScenes
    from PIL import Image

    from dgbev_warp.data.synth.cli import main

    sets = sorted((work / "synth").iterdir())
    assert [p.name[:9] for p in sets] == ["tiny_car-"]  # rendered on first use, reused by the second run
    assert "reusing it" in trained
    out = sets[0]
    # the synth CLI takes the rig file too, with the arguments the runs used: it finds the same set complete
    assert main(["--rig", str(work / "tiny_car.yaml"), "--out", str(out), "--scenes", "1", "--val-scenes", "1",
                 "--samples-per-scene", "2", "--scale", "0.05", "--no-progress"]) == 0
    assert "reusing it" in capsys.readouterr().out
    manifest = json.loads((out / "dgbev_synth_manifest.json").read_text())
    assert manifest["args"]["rig"] == "tiny_car" and manifest["args"]["format"] == "nuscenes"
    nusc = NuScenes("v1.0-trainval", str(out), verbose=False)
    assert len(nusc.sample) == 4
    rig = get_rig(work / "tiny_car.yaml").scaled(0.05)
    sample = nusc.sample[0]
    for cam in rig.cameras:
        sd = nusc.get("sample_data", sample["data"][cam.name])
        assert (sd["width"], sd["height"]) == (cam.width, cam.height)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_allclose(np.array(cs["camera_intrinsic"]), cam.intrinsics, rtol=1e-9)
        np.testing.assert_allclose(cs["translation"], cam.sensor2ego[:3, 3], rtol=1e-9)
        path, _, _ = nusc.get_sample_data(sd["token"])
        assert Image.open(path).size == (cam.width, cam.height)
    portrait = nusc.get("sample_data", sample["data"]["CAM_LEFT_PORTRAIT"])
    assert portrait["height"] > portrait["width"]


def test_train_as_target_and_as_source_then_evaluate_with_one_command(work, trained, capsys):
    from dgbev_warp.eval.cli import main as eval_main

    rig = str(work / "tiny_car.yaml")
    cfg = json.loads((work / "as_target" / "config.json").read_text())
    assert cfg["method"] == "oracle" and cfg["data"]["target"] == rig
    assert (work / "as_target" / "checkpoints" / "last.pt").is_file()
    assert "train on " + rig in trained and "dgbev / tiny_car (source)" in trained

    out = work / "eval"
    assert eval_main([str(work / "as_source" / "checkpoints" / "last.pt"), "--rig", rig, "--samples", "2",
                      "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "dgbev / tiny_car (source)" in printed and "camera CAM_LEFT_PORTRAIT" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["per_camera"]) == {"CAM_FRONT", "CAM_LEFT_PORTRAIT"}
    assert metrics["report"]["num_samples"] == 2 and (out / "predictions" / "tiny_car.pt").is_file()
    # the same checkpoint, the same samples: the eval command's table is the training run's
    trained_report = json.loads((work / "as_source" / "metrics.json").read_text())["reports"][rig]
    for k in ("mAP", "mATE", "mASE", "mAOE", "NDS_star"):
        assert metrics["report"][k] == pytest.approx(trained_report[k], abs=1e-9)


def test_eval_asked_for_more_samples_than_the_checkpoints_world_holds_renders_more(work, trained, capsys):
    """The checkpoint's world has 1 validation scene of 2 samples; asked for 3, the command renders 2 validation
    scenes (4 samples) of the rig and evaluates 3, not silently 2."""
    from dgbev_warp.eval.cli import eval_config, main as eval_main
    from dgbev_warp.training.checkpoint import load_checkpoint

    rig = str(work / "tiny_car.yaml")
    ck_path = work / "as_source" / "checkpoints" / "last.pt"
    ck = load_checkpoint(ck_path, map_location="cpu")
    by_hand = {1: 1, 2: 1, 3: 2, 4: 2, 5: 3}  # ceil(samples / 2 samples per scene), at least the checkpoint's 1
    assert {n: eval_config(ck, ck_path, rig, n, "cpu")[0].data.synth_val_scenes for n in by_hand} == by_hand
    assert eval_config(ck, ck_path, rig, None, "cpu")[0].data.synth_val_scenes == 1
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="--samples"):
            eval_config(ck, ck_path, rig, bad, "cpu")
    out = work / "eval3"
    assert eval_main([str(ck_path), "--rig", rig, "--samples", "3", "--out", str(out), "--no-progress"]) == 0
    assert "3 samples at input" in capsys.readouterr().out
    assert json.loads((out / "metrics.json").read_text())["report"]["num_samples"] == 3


def _ring(name: str, n: int) -> dict:
    """``n`` cameras on a ring around the roof, facing out, landscape and portrait in turn."""
    import math

    cams = []
    for i in range(n):
        yaw = 360.0 * i / n
        w, h = (640, 360) if i % 2 == 0 else (360, 640)
        cams.append({"name": f"CAM_{i}", "width": w, "height": h,
                     "intrinsics": {"fx": 420.0, "fy": 420.0, "cx": (w - 1) / 2, "cy": (h - 1) / 2},
                     "translation": [0.8 * math.cos(math.radians(yaw)), 0.8 * math.sin(math.radians(yaw)), 1.7],
                     "yaw_pitch_roll_deg": [yaw, 1.0, 0.0]})
    return {"name": name, "cameras": cams}


def test_one_camera_and_eight_camera_rigs_train_and_evaluate(work, capsys):
    """The smallest and the largest rig a file may describe: DG-BEV trains a step on a one-camera rig (DPA's fit,
    DIFL's labels and the depth targets over N = 1) and its checkpoint is evaluated on an eight-camera rig."""
    from dgbev_warp.eval.cli import main as eval_main
    from dgbev_warp.training.cli import main as train_main

    one, eight = work / "one_cam.yaml", work / "eight_cam.yaml"
    save_rig_file(_ring("one_cam", 1), one)
    save_rig_file(_ring("eight_cam", 8), eight)
    assert train_main(_train_args(work, "--set", f"data.source={one}", "--set", f"data.target={eight}",
                                  "--out", str(work / "one_to_eight"))) == 0
    out = work / "eval8"
    assert eval_main([str(work / "one_to_eight" / "checkpoints" / "last.pt"), "--rig", str(eight), "--samples", "2",
                      "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "trained on one_cam (dgbev)" in printed and "dgbev / eight_cam (target)" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["report"]["num_samples"] == 2
    seen = {c for c, r in metrics["per_camera"].items() if r["num_gt"] > 0}
    assert seen <= {f"CAM_{i}" for i in range(8)} and len(seen) >= 4  # boxes all around the car


def test_eval_command_errors(work, tmp_path, capsys):
    from dgbev_warp.eval.cli import main as eval_main

    assert eval_main([str(tmp_path / "none.pt"), "--rig", "nuscenes"]) == 2
    assert "does not exist" in capsys.readouterr().err
    import torch

    torch.save({"w": torch.zeros(1)}, tmp_path / "bare.pt")
    with pytest.warns(UserWarning):
        assert eval_main([str(tmp_path / "bare.pt"), "--rig", "nuscenes"]) == 2
    assert "holds no config" in capsys.readouterr().err
