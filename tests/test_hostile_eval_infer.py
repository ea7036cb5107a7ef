"""Hostile use of the evaluation, inference and run-folder tools: an evaluation never writes over a run's files and
honours its lock, strict metrics.json, --set of the network refused by the eval CLI, Table 1 cells locked, lock and
output-folder errors that name the folder, Inference with rig files, bad arguments, a missing GPU or another
architecture's weights, viz --score-thr NaN, and a predictions file that needs code to load."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dgbev_warp.data.synth.rig_file import save_rig_file
from dgbev_warp.training.run_folder import LOCK_NAME, RunFolderError, acquire_lock, release_lock

RIG = {"name": "probe", "cameras": [
    {"name": "CAM_FRONT", "width": 800, "height": 450, "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 399.5, "cy": 224.5},
     "translation": [1.5, 0.0, 1.4], "yaw_pitch_roll_deg": [0.0, 2.0, 0.0]},
    {"name": "CAM_BACK", "width": 800, "height": 450, "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": 399.5, "cy": 224.5},
     "translation": [0.0, 0.0, 1.6], "yaw_pitch_roll_deg": [180.0, 0.0, 0.0]}]}
TINY = ["data.synth_scenes=1", "data.synth_val_scenes=1", "data.synth_samples_per_scene=2", "data.synth_scale=0.05",
        "data.input_scale=0.125", "data.max_val_samples=2", "train.steps=1", "train.batch_size=1",
        "train.ckpt_every=1", "train.log_every=1", "train.warmup_steps=1", "model.backbone_width=8",
        "model.context_channels=8", "model.neck_channels=16", "model.depthnet_channels=16", "model.bev_channels=16",
        "model.bev_neck_channels=8", "model.head_channels=8", "model.grid_xbound=-51.2,51.2,3.2",
        "model.grid_ybound=-51.2,51.2,3.2"]


def _args(work: Path, *extra: str) -> list[str]:
    args = ["--cfg", "cpu_smoke", "--device", "cpu", "--no-progress", "--set", f"data.synth_dir={work / 'synth'}"]
    for s in TINY:
        args += ["--set", s]
    return args + list(extra)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 1-step source-only run trained on a user rig file (not evaluated: the run folder holds its config,
    checkpoint and log)."""
    from dgbev_warp.training.cli import main

    work = tmp_path_factory.mktemp("hostile_eval")
    rig = save_rig_file(RIG, work / "probe.yaml")
    out = work / "run"
    assert main(_args(work, "--method", "source_only", "--set", f"data.source={rig}", "--set", f"data.target={rig}",
                      "--no-eval", "--out", str(out))) == 0
    return work, rig, out


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def other_live_pid():
    """The pid of a live process that is not this one (a lock holder)."""
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield p.pid
    p.kill()
    p.wait()


def test_the_eval_cli_never_writes_over_a_run_and_honours_its_lock(run, other_live_pid, capsys):
    from dgbev_warp.eval.cli import main

    work, rig, out = run
    before = _files(out)
    ck = out / "checkpoints" / "last.pt"
    # a live trainer of the run folder (its lock): refused, nothing written
    (out / LOCK_NAME).write_text(f"{other_live_pid} \n")
    assert main([str(ck), "--rig", str(rig), "--out", str(out), "--no-progress"]) == 2
    assert f"run folder {out} is in use" in capsys.readouterr().err
    (out / LOCK_NAME).unlink()
    assert _files(out) == before
    # the lock released: the evaluation goes into a new subfolder, the run's files stay as they were
    assert main([str(ck), "--rig", str(rig), "--out", str(out), "--no-progress"]) == 0
    assert "this evaluation writes into" in capsys.readouterr().out
    subs = [p for p in out.iterdir() if p.name.startswith("eval-probe-")]
    assert len(subs) == 1 and not (out / LOCK_NAME).exists() and not (subs[0] / LOCK_NAME).exists()
    assert {k: v for k, v in _files(out).items() if not k.startswith(subs[0].name)} == before

    def refuse(token):
        raise ValueError(f"metrics.json holds the non-JSON number {token}")

    metrics = json.loads((subs[0] / "metrics.json").read_text(), parse_constant=refuse)  # strict JSON
    assert metrics["rig"] == "probe" and (subs[0] / "predictions" / "probe.pt").is_file()


def test_the_eval_cli_refuses_another_network_and_names_an_unwritable_folder(run, tmp_path, capsys):
    from dgbev_warp.eval.cli import main

    work, rig, out = run
    ck = out / "checkpoints" / "last.pt"
    for key, value in (("model.grid_xbound", "-40,40,3.2"), ("idd.f_ref", "500"), ("model.depth_step", "1.0")):
        assert main([str(ck), "--rig", str(rig), "--out", str(tmp_path / "e"), "--set", f"{key}={value}"]) == 2
        err = capsys.readouterr().err
        assert "another architecture or geometry" in err and key in err, err
    assert not (tmp_path / "e").exists()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main([str(ck), "--rig", str(rig), "--out", str(blocker / "sub"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"run folder {blocker / 'sub'} could not be created" in err, err


def test_eval_only_into_a_locked_run_folder_is_refused_and_leaves_it(run, other_live_pid, capsys):
    from dgbev_warp.training.cli import main

    work, rig, out = run
    before = _files(out)
    (out / LOCK_NAME).write_text(f"{other_live_pid} \n")
    try:
        assert main(["--eval-only", str(out / "checkpoints" / "last.pt"), "--out", str(out), "--no-progress"]) == 2
    finally:
        (out / LOCK_NAME).unlink()
    assert f"run folder {out} is in use" in capsys.readouterr().err
    assert _files(out) == before
    # unlocked: into a new subfolder; the run's config, log and checkpoint stay as they were
    assert main(["--eval-only", str(out / "checkpoints" / "last.pt"), "--out", str(out), "--no-progress"]) == 0
    new = [p for p in out.iterdir() if p.is_dir() and p.name.startswith("eval-") and not p.name.startswith("eval-p")]
    assert len(new) == 1 and (new[0] / "metrics.json").is_file() and (new[0] / "config.json").is_file()
    assert {k: v for k, v in _files(out).items() if k in before} == before
    assert not [k for k in _files(out) if k not in before and not k.startswith(new[0].name + "/")]


def test_evaluation_folder_takes_a_new_subfolder_of_a_run_and_both_locks(tmp_path):
    from dgbev_warp.training.run_folder import evaluation_folder

    fresh, locks = evaluation_folder(tmp_path / "fresh")
    assert fresh == tmp_path / "fresh" and locks == [fresh / LOCK_NAME]
    release_lock(locks[0])
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.json").write_text("{}")
    subs = []
    for _ in range(2):  # two evaluations of one run in the same second: two subfolders
        sub, locks = evaluation_folder(tmp_path / "r")
        assert sub.parent == tmp_path / "r" and sub not in subs and [lk.parent for lk in locks] == [sub.parent, sub]
        subs.append(sub)
        for lk in locks:
            release_lock(lk)


def test_an_evaluation_inside_a_live_run_folder_is_refused(tmp_path, other_live_pid):
    from dgbev_warp.training.run_folder import evaluation_folder

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / LOCK_NAME).write_text(f"{other_live_pid} \n")
    for out in (run, run / "checkpoints", run / "checkpoints" / "deeper"):
        with pytest.raises(RunFolderError, match=f"run folder {run} is in use"):
            evaluation_folder(out)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == []


def test_a_lock_of_an_unrelated_live_pid_names_the_lock_file_and_how_to_remove_it(tmp_path, other_live_pid):
    (tmp_path / LOCK_NAME).write_text(f"{other_live_pid} \n")
    with pytest.raises(RunFolderError) as exc:
        acquire_lock(tmp_path)
    msg = str(exc.value)
    assert f"pid {other_live_pid}" in msg and f"delete {tmp_path / LOCK_NAME}" in msg, msg


@pytest.mark.parametrize("fails", ["mkdir", "open", "write"])
def test_an_unwritable_or_full_folder_for_the_lock_is_named(tmp_path, monkeypatch, fails):
    import errno
    import os

    folder = tmp_path / "out"
    if fails == "mkdir":
        def mkdir(self, *a, **k):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        monkeypatch.setattr(Path, "mkdir", mkdir)
    elif fails == "open":
        folder.mkdir()
        real = os.open
        monkeypatch.setattr(os, "open", lambda p, *a, **k: (_ for _ in ()).throw(
            PermissionError(errno.EACCES, "Permission denied")) if str(p).endswith(LOCK_NAME) else real(p, *a, **k))
    else:
        folder.mkdir()
        real_fdopen = os.fdopen

        class Full:
            def __init__(self, fd):
                self.f = real_fdopen(fd, "w")

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

            def write(self, text):
                raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(os, "fdopen", lambda fd, *a, **k: Full(fd))
    with pytest.raises(RunFolderError, match=rf"run folder {folder}"):
        acquire_lock(folder)
    monkeypatch.undo()
    assert not (folder / LOCK_NAME).exists()


def test_a_table1_cell_another_process_trains_is_not_trained_again(tmp_path, other_live_pid):
    from dgbev_warp.training.table1 import run_cell, run_cells

    cell = tmp_path / "lyft2nus-source_only-s0"
    cell.mkdir()
    (cell / LOCK_NAME).write_text(f"{other_live_pid} \n")
    with pytest.raises(RunFolderError, match="is in use"):
        run_cell("lyft2nus", "source_only", 0, "tiny", tmp_path, None, log=lambda *a: None)
    assert sorted(p.name for p in cell.iterdir()) == [LOCK_NAME]
    logged = []
    assert run_cells("tiny", [("lyft2nus", "source_only", 0)], tmp_path, log=logged.append, write=False) == 4
    assert any("skipped" in line and "is in use" in line for line in logged), logged
    assert sorted(p.name for p in cell.iterdir()) == [LOCK_NAME]


def test_inference_takes_a_model_trained_on_a_rig_file_and_refuses_bad_arguments(run):
    from dgbev_warp.data.readers import open_dataset
    from dgbev_warp.infer import Inference

    work, rig, out = run
    det = Inference.from_checkpoint(out / "checkpoints" / "last.pt")
    root = next(p for p in (work / "synth").iterdir() if p.name.startswith("probe"))
    reader = open_dataset(root, split="val")
    sample = reader[0]
    cams = [sample.camera(n) for n in reader.camera_names]
    inputs = ([c.load_image() for c in cams], [c.intrinsics for c in cams], [c.sensor2ego for c in cams])
    a = det(*inputs)  # the training rig (a rig file) by default
    b = det(*inputs, dataset=str(rig))
    np.testing.assert_array_equal(a.scores, b.scores)
    for kw, name in (({"score_threshold": float("nan")}, "score_threshold"), ({"score_threshold": 1.5}, "score_threshold"),
                     ({"max_boxes": -1}, "max_boxes"), ({"max_boxes": 0}, "max_boxes"),
                     ({"max_boxes": 2.5}, "max_boxes")):
        with pytest.raises(ValueError, match=name):
            det(*inputs, **kw)
    with pytest.raises(ValueError, match=r"dataset must be one of nuscenes, lyft, waymo or a rig file.*nope\.yaml"):
        det(*inputs, dataset=str(work / "nope.yaml"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_inference_on_cuda_without_a_gpu_says_so(run):
    from dgbev_warp.infer import Inference

    with pytest.raises(ValueError, match="CUDA is not available"):
        Inference.from_checkpoint(run[2] / "checkpoints" / "last.pt", device="cuda")
    with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
        Inference.from_checkpoint(run[2] / "checkpoints" / "last.pt", device="tpu:0")


def test_inference_explains_weights_of_another_architecture(run, tmp_path):
    from dgbev_warp.infer import Inference
    from dgbev_warp.training.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(run[2] / "checkpoints" / "last.pt")
    ck["config"]["model"]["head_channels"] = 16  # the config of another network than its weights
    path = save_checkpoint(tmp_path / "other.pt", **ck) or tmp_path / "other.pt"
    with pytest.raises(ValueError, match=r"other\.pt: the weights do not fit the model its config describes .*"
                                         r"tensors of another shape, e\.g\. head\."):
        Inference.from_checkpoint(path)


def test_viz_refuses_a_nan_score_threshold(capsys):
    from dgbev_warp.viz.__main__ import main, select_predictions

    with pytest.raises(SystemExit) as exc:
        main(["some_run", "--score-thr", "nan"])
    assert exc.value.code == 2 and "--score-thr: must be a score in [0, 1]" in capsys.readouterr().err
    pred = {"centers": np.zeros((2, 3)), "sizes": np.ones((2, 3)), "yaws": np.zeros(2), "scores": np.array([.9, .1])}
    with pytest.raises(ValueError, match="score_thr must be a number in"):
        select_predictions(pred, {"centers": np.zeros((0, 3))}, float("nan"))


def test_a_predictions_file_that_needs_code_is_refused_without_unsafe_advice(tmp_path):
    import argparse

    from dgbev_warp.viz.io import load_predictions

    p = tmp_path / "hostile.pt"
    torch.save({"format": "dgbev_warp.predictions", "version": 1, "x": argparse.Namespace(a=1)}, p)
    with pytest.raises(ValueError) as exc:
        load_predictions(p)
    msg = str(exc.value)
    assert f"predictions file {p} was refused by the safe loader" in msg
    assert "False" not in msg and "trust" not in msg and "safe_globals" not in msg, msg
