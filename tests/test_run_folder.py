"""train/run.py decides from the checkpoint and the run folder before any data exists: the checkpoint's own config,
refusals that touch nothing (no data rendered, no file written), one trainer per folder, safe folder names."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dgbev_warp.config import from_dict, get_preset, to_dict
from dgbev_warp.training.checkpoint import save_checkpoint
from dgbev_warp.training.cli import build_config, main, parse_args, plan_run


def smoke_cfg(synth_dir: Path):
    cfg = get_preset("cpu_smoke")
    cfg.data.synth_dir = str(synth_dir)  # never rendered by these tests: its absence shows no data was touched
    cfg.train.device = "cpu"
    return cfg


def fake_run(folder: Path, cfg, with_config: bool = True) -> Path:
    """A run folder as train/run.py leaves it: config.json and a training checkpoint (tiny stand-in tensors)."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(to_dict(cfg)))
    ck = folder / "checkpoints" / "last.pt"
    content = dict(model={"w": torch.zeros(2)}, optimizer={}, scheduler={}, step=3, rng={}, global_batch=2,
                   world_size=1)
    if with_config:
        content["config"] = to_dict(cfg)
    save_checkpoint(ck, **content)
    return ck


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_eval_only_and_resume_take_the_checkpoints_config_without_cfg(tmp_path):
    cfg = smoke_cfg(tmp_path / "synth")
    cfg.train.lr = 0.0042  # not the preset's: only the checkpoint knows it
    ck = fake_run(tmp_path / "run", cfg)
    for argv in (["--eval-only", str(ck)], ["--resume", "auto", "--out", str(tmp_path / "run")],
                 ["--resume", str(ck), "--out", str(tmp_path / "elsewhere")]):
        plan = plan_run(parse_args(argv + ["--set", "data.max_val_samples=1"]), Path(argv[-1]) if "--out" in argv
                        else None)
        assert plan.mode in ("eval", "resume") and plan.checkpoint == ck
        want = to_dict(cfg)
        want["data"]["max_val_samples"] = 1  # the override applies on top of the checkpoint's config
        assert to_dict(plan.cfg) == to_dict(from_dict(want))
    # the dataset moved: a resume with another data.synth_dir is the same run
    plan = plan_run(parse_args(["--resume", str(ck), "--set", f"data.synth_dir={tmp_path / 'moved'}"]), None)
    assert plan.cfg.data.synth_dir == str(tmp_path / "moved") and plan.cfg.train.lr == 0.0042


def test_resume_auto_in_an_empty_folder_starts_a_new_run(tmp_path):
    plan = plan_run(parse_args(["--cfg", "cpu_smoke", "--resume", "auto", "--out", str(tmp_path / "new")]),
                    tmp_path / "new")
    assert plan.mode == "train" and plan.checkpoint is None and "new run" in plan.note
    # a folder holding a run without a checkpoint is not silently replaced
    (tmp_path / "crashed").mkdir()
    (tmp_path / "crashed" / "config.json").write_text("{}")
    assert main(["--cfg", "cpu_smoke", "--resume", "auto", "--out", str(tmp_path / "crashed")]) == 2
    assert (tmp_path / "crashed" / "config.json").read_text() == "{}"


@pytest.mark.parametrize("extra, message", [
    (["--set", "train.lr=0.005"], "train.lr (checkpoint 0.001, this run 0.005)"),  # resume rule, before any data
    (["--cfg", "nus2lyft", "--set", "train.batch_size=2"], "data.source"),
])
def test_a_refused_resume_touches_no_data_and_no_file(tmp_path, capsys, extra, message):
    synth = tmp_path / "synth"
    ck = fake_run(tmp_path / "run", smoke_cfg(synth))
    before = snapshot(tmp_path / "run")
    assert main(["--resume", "auto", "--out", str(tmp_path / "run"), "--no-progress"] + extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and str(ck) in err
    assert not synth.exists()
    assert snapshot(tmp_path / "run") == before


def test_a_checkpoint_without_config_is_not_resumed(tmp_path, capsys):
    synth = tmp_path / "synth"
    ck = fake_run(tmp_path / "run", smoke_cfg(synth), with_config=False)
    for argv in (["--resume", "auto", "--out", str(tmp_path / "run")],
                 ["--resume", str(ck), "--cfg", str(tmp_path / "run" / "config.json"), "--out", str(tmp_path / "r2")]):
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "holds no config" in err and str(ck) in err
    assert not synth.exists() and not (tmp_path / "r2").exists()


def test_eval_only_refuses_another_grid_or_depth_range_before_any_data(tmp_path, capsys):
    synth = tmp_path / "synth"
    ck = fake_run(tmp_path / "run", smoke_cfg(synth))
    for key, value in (("model.grid_xbound", "-40,40,1.6"), ("model.metric_depth_range", "1,57"),
                       ("model.depth_step", "0.25")):
        assert main(["--eval-only", str(ck), "--out", str(tmp_path / "eval"), "--set", f"{key}={value}"]) == 2
        err = capsys.readouterr().err
        assert "another architecture or geometry" in err and f"{key} (checkpoint" in err, err
    # bare weights (no config) need --cfg
    bare = tmp_path / "bare.pt"
    torch.save({"w": torch.zeros(1)}, bare)
    assert main(["--eval-only", str(bare), "--out", str(tmp_path / "eval")]) == 2
    assert "give --cfg" in capsys.readouterr().err
    assert not synth.exists() and not (tmp_path / "eval").exists()


def test_a_folder_holding_a_run_is_not_overwritten(tmp_path, capsys):
    synth = tmp_path / "synth"
    fake_run(tmp_path / "run", smoke_cfg(synth))
    before = snapshot(tmp_path / "run")
    assert main(["--cfg", "cpu_smoke", "--set", f"data.synth_dir={synth}", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"run folder {tmp_path / 'run'} already holds a run" in err and "--overwrite" in err and "--resume" in err
    # --resume of a checkpoint of another folder does not write into this one either
    other = fake_run(tmp_path / "other", smoke_cfg(synth))
    assert main(["--resume", str(other), "--out", str(tmp_path / "run")]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert snapshot(tmp_path / "run") == before and not synth.exists()


def test_run_names_cannot_leave_runs(tmp_path):
    for name in ("../../x", "a/b", "..", ""):
        with pytest.raises(ValueError, match="config key name must be a plain name"):
            build_config(parse_args(["--cfg", "cpu_smoke", "--set", f"name={name}"]))
    assert build_config(parse_args(["--cfg", "cpu_smoke", "--set", "name=my_run-2.1"])).name == "my_run-2.1"


def test_a_missing_config_file_is_named_as_a_file(tmp_path, capsys):
    path = tmp_path / "cfgs" / "mine.yaml"
    assert main(["--cfg", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"config file {path} does not exist" in err and "unknown preset" not in err


def test_one_trainer_per_run_folder(tmp_path):
    from dgbev_warp.training.run_folder import RunFolderError, acquire_lock, release_lock

    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        folder.mkdir()
        (folder / ".lock").write_text(f"{holder.pid} {os.uname().nodename}\n")
        with pytest.raises(RunFolderError, match=rf"run folder {folder} is in use by another trainer "
                                                 rf"\(pid {holder.pid}"):
            acquire_lock(folder)
    finally:
        holder.kill()
        holder.wait()
    lock = acquire_lock(folder)  # the holder died: its lock is stale and removed
    assert lock.read_text().split()[0] == str(os.getpid())
    release_lock(lock)
    assert not lock.exists()


def test_two_trainers_on_one_out_do_not_run_side_by_side(tmp_path, capsys):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / ".lock").write_text(f"{holder.pid} {os.uname().nodename}\n")
        assert main(["--cfg", "cpu_smoke", "--set", f"data.synth_dir={tmp_path / 'synth'}", "--device", "cpu",
                     "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert f"pid {holder.pid}" in err and str(tmp_path / "run") in err
        assert not (tmp_path / "synth").exists()
    finally:
        holder.kill()
        holder.wait()
