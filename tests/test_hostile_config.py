"""Hostile input to the configuration surface a user types: ``--set key=value`` overrides, presets and methods,
config files, ``validate()`` and the command line of ``train/run.py``. Bad input is a ``ValueError`` /
``TypeError`` (or a command-line ``error:`` with exit status 2) that names the key or argument and what it expects,
raised before any data is read or rendered; never a silently different config."""
import json
from pathlib import Path

import pytest

from dgbev_warp.config import ExperimentConfig, apply_method, apply_override, from_dict, get_preset, load_config, \
    save_config, to_dict
from dgbev_warp.training.cli import build_config, main, parse_args, plan_run


def _set(*assignments, preset="lyft2nus"):
    cfg = get_preset(preset)
    for a in assignments:
        apply_override(cfg, a)
    return cfg


def _rx(text: str) -> str:
    return text.replace(".", r"\.").replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")


# ================================================================ classes the code already refuses clearly
@pytest.mark.parametrize("assignment, key", [
    ("train.steps.x=1", "train.steps.x"), ("train..steps=1", "train..steps"), (".steps=1", ".steps"),
    ("=1", "''"), ("Train.steps=1", "Train.steps"), ("train.Steps=1", "train.Steps"),
    ("train=3", "train"), ("steps=1", "steps"),
])
def test_malformed_override_keys_are_named(assignment, key):
    with pytest.raises(ValueError, match=_rx(key)):
        apply_override(get_preset("lyft2nus"), assignment)


def test_an_unknown_section_lists_the_sections_and_a_field_used_as_one_is_named():
    """The two messages say what the user can type instead: every section of the config, and which part of the key
    is a field (a section's name cut short, or one dot too many)."""
    from dataclasses import fields, is_dataclass

    cfg = get_preset("lyft2nus")
    sections = [f.name for f in fields(ExperimentConfig) if is_dataclass(getattr(cfg, f.name))]
    assert {"data", "model", "train", "dpa", "difl"} <= set(sections)
    with pytest.raises(ValueError) as e:
        apply_override(cfg, "trian.steps=3")
    assert str(e.value) == f"unknown config key 'trian.steps' (no section 'trian'); sections: {sections}"
    with pytest.raises(ValueError) as e:
        apply_override(cfg, "train.steps.warmup=3")
    assert str(e.value) == "unknown config key 'train.steps.warmup': train.steps is a field, not a section"


@pytest.mark.parametrize("assignment, message", [
    ("train.steps=", "train.steps: expected int, got ''"),
    ("train.steps=1e3", "train.steps: expected int, got '1e3'"),
    ("train.steps=5.0", "train.steps: expected int, got '5.0'"),
    ("train.steps=1=2", "train.steps: expected int, got '1=2'"),
    ("data.flip=2", "data.flip: expected a boolean, got '2'"),
    ("data.flip=", "data.flip: expected a boolean, got ''"),
    ("method=DGBEV", "method: expected one of"),
    ("method=", "method: expected one of"),
    ("train.schedule=linear", "train.schedule: expected one of 'cosine', 'step', got 'linear'"),
    ("difl.uniform=500,700,2.5", "difl.uniform: expected int, got '2.5'"),
    ("data.input_size=128;352", "data.input_size: expected a list of 2 integers, got 1 value"),
])
def test_override_values_of_the_wrong_type_are_named(assignment, message):
    with pytest.raises(ValueError, match=_rx(message)):
        apply_override(get_preset("lyft2nus"), assignment)


@pytest.mark.parametrize("assignment, message", [
    ("train.steps=99999999999999999999999", "train.steps: expected an integer of at most 64 bits"),
    ("train.lr=1e400", "train.lr must be a positive finite number, got inf"),
    ("train.batch_size=0", "train.batch_size must be >= 1"),
    ("data.source=NuScenes", "data.source must be one of"),
    ("data.source=", "data.source must be one of"),
    ("data.source=/nonexistent/rig.yaml", "data.source: rig file /nonexistent/rig.yaml does not exist"),
    ("train.compile=", "train.compile must be 'off' or a torch.compile backend"),
])
def test_huge_empty_and_unknown_values_are_refused_by_validate(assignment, message):
    with pytest.raises(ValueError, match=_rx(message)):
        _set(assignment).validate()


@pytest.mark.parametrize("name", [" lyft2nus", "LYFT2NUS", "lyft2nus\n", ""])
def test_a_preset_name_is_exact(name):
    with pytest.raises(ValueError, match="unknown preset --cfg .*known presets: cpu_smoke"):
        get_preset(name)


@pytest.mark.parametrize("text, message", [
    ("", "must hold a mapping, got NoneType"),
    ("- a\n", "must hold a mapping, got list"),
    ("train: null\n", "config key train: expected a mapping of TrainConfig fields"),
    ("train:\n  steps: 3\n  steps: 4\n", "duplicate key 'steps'"),
    ("train:\n  steps: 3\ntrain:\n  lr: 0.1\n", "duplicate key 'train'"),
    ("1: 2\n", "unknown config keys for ExperimentConfig: ['1']"),
    ("train: {steps: {a: 1}}\n", "config key train.steps: expected an integer"),
    ("train:\n  steps: 1" + "0" * 50 + "\n", "at most 40 digits"),
])
def test_config_files_of_a_wrong_shape_name_the_file(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=_rx(str(path)) + ".*" + _rx(message)):
        load_config(path)


def test_the_resolved_config_reads_back_as_written_with_edge_values(tmp_path):
    cfg = _set("dpa.pitch_range=-0.01,0.03", "difl.uniform=500,700,3", "data.resize_delta=-0.1,0.1",
               "note=ünï ✓ — résumé", "train.step_milestones=0.5", "data.max_val_samples=none").validate()
    save_config(cfg, tmp_path / "config.json")
    back = load_config(tmp_path / "config.json").validate()
    assert to_dict(back) == to_dict(cfg) and back.dpa.pitch_range == (-0.01, 0.03) and back.difl.uniform[2] == 3


@pytest.mark.parametrize("argv, message", [
    (["--method", "magic"], "argument --method: invalid choice: 'magic'"),
    (["--method"], "argument --method: expected one argument"),
    (["--set"], "argument --set: expected one argument"),
    (["train.steps"], "unrecognised argument 'train.steps'"),
    (["--sett", "train.steps=1"], "unrecognised argument '--sett'"),
])
def test_malformed_command_lines_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--set", "train.steps"], "config override must look like section.key=value, got 'train.steps'"),
    (["--eval-only", "x.pt", "--resume", "y.pt"], "--eval-only and --resume exclude each other"),
    (["--resume", "auto"], "--resume auto continues the run in --out: give --out"),
    (["--resume", "/nonexistent/last.pt"], "checkpoint /nonexistent/last.pt does not exist"),
    (["--cfg", "cpu_smoke", "--set", "name=ü"], "config key name must be a plain name"),
])
def test_bad_command_line_values_are_an_error_line(argv, message, tmp_path, capsys):
    assert main(argv + ["--out", str(tmp_path / "r")] if argv[:2] != ["--resume", "auto"] else argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_an_unwritable_out_is_an_error_line(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["--cfg", "cpu_smoke", "--device", "cpu", "--set", f"data.synth_dir={tmp_path / 's'}",
                 "--out", str(blocker / "sub")]) == 2
    assert f"run folder {blocker / 'sub'} could not be created" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


# ================================================================ bugs: the behaviour the surface should have
# ---- the command line
@pytest.mark.parametrize("option", ["--cfg", "--eval-only", "--resume", "--out", "--device", "--data-root",
                                    "--target-root", "--pairs", "--seeds", "--methods"])
@pytest.mark.parametrize("value", ["", "  "])
def test_an_empty_option_value_is_refused_not_taken_as_absent(option, value, capsys):
    # `--cfg "$CFG"` with CFG unset trained the default preset; `--eval-only ""` trained instead of evaluating
    with pytest.raises(SystemExit) as exc:
        parse_args([option, value])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and f"argument {option}: must not be empty" in err, err


@pytest.mark.parametrize("option", ["--stop-at", "--budget-s"])
def test_an_unparsable_number_says_what_it_must_be(option, capsys):
    with pytest.raises(SystemExit):
        parse_args([option, "abc"] + (["--table1"] if option == "--budget-s" else []))
    err = capsys.readouterr().err
    assert f"argument {option}: must be a" in err and "'abc'" in err and "_arg" not in err, err


@pytest.mark.parametrize("argv, flag", [
    (["--pairs", "lyft2nus"], "--pairs"), (["--seeds", "1"], "--seeds"), (["--methods", "dgbev"], "--methods"),
    (["--collect"], "--collect"), (["--budget-s", "5"], "--budget-s"), (["--scale", "gpu"], "--scale"),
    (["--table1", "--set", "train.steps=5"], "--set"), (["--table1", "train.steps=5"], "--set"),
    (["--table1", "--cfg", "cpu_smoke"], "--cfg"), (["--table1", "--method", "dgbev"], "--method"),
    (["--table1", "--resume", "auto"], "--resume"), (["--table1", "--eval-only", "x.pt"], "--eval-only"),
    (["--table1", "--stop-at", "3"], "--stop-at"), (["--table1", "--no-eval"], "--no-eval"),
    (["--table1", "--overwrite"], "--overwrite"), (["--table1", "--data-root", "/d"], "--data-root"),
    (["--table1", "--target-root", "/d"], "--target-root"),
])
def test_a_flag_of_the_other_mode_is_refused_not_ignored(argv, flag, tmp_path, capsys):
    # a single run ignored the Table 1 flags, and --table1 ignored the single run's (--set train.steps=5 too).
    # (The extra argument stops a run that ignored the flag at once: an unknown pair, or no training steps.)
    stop = ["--pairs", "no_such_pair"] if "--table1" in argv else ["--set", "train.steps=0"]
    assert main(argv + stop + ["--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and flag in err and "--table1" in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("option, value, message", [
    ("--pairs", ",", "no entries"), ("--pairs", "lyft2nus,lyft2nus", "'lyft2nus' twice"),
    ("--methods", "dgbev,oracle,dgbev", "'dgbev' twice"), ("--seeds", "0,1,0", "'0' twice"),
    ("--seeds", "0,a", "comma-separated integers"),
])
def test_table1_lists_refuse_empty_and_repeated_entries(option, value, message, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--table1", option, value])
    err = capsys.readouterr().err
    assert f"argument {option}:" in err and message in err, err
    assert parse_args(["--table1", "--pairs", "lyft2nus,nus2lyft", "--seeds", "0,1"]).seeds == "0,1"


def test_a_folder_given_as_cfg_is_named_as_a_folder(tmp_path, capsys):
    assert main(["--cfg", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert f"--cfg {tmp_path} is a folder, not a config file" in err and "config.json" in err, err


@pytest.mark.parametrize("argv, message", [
    (["--device", "cpu", "--set", "train.device=cuda"], "--device cpu and --set train.device=cuda"),
    (["--method", "oracle", "--set", "method=dgbev"], "--method oracle and --set method=dgbev"),
    (["--data-root", "/a", "--set", "data.source_root=/b"], "--data-root /a and --set data.source_root=/b"),
    (["--target-root", "/a", "--set", "data.target_root=/b"], "--target-root /a and --set data.target_root=/b"),
])
def test_a_flag_and_a_set_of_the_same_key_must_agree(argv, message):
    with pytest.raises(ValueError, match=_rx(message)):
        build_config(parse_args(["--cfg", "cpu_smoke"] + argv))
    same = build_config(parse_args(["--cfg", "cpu_smoke", "--device", "cpu", "--set", "train.device=cpu"]))
    assert same.train.device == "cpu"


@pytest.mark.parametrize("argv, key, component", [
    (["--method", "source_only", "--set", "dpa.pitch_range=0.05"], "dpa.pitch_range", "dpa"),
    (["--method", "oracle", "--set", "difl.loss=ce"], "difl.loss", "difl"),
    (["--set", "idd.f_ref=500", "--set", "idd.enabled=false"], "idd.f_ref", "idd"),
    (["--set", "dpa.mode=closed_form", "--set", "method=camconvs"], "dpa.mode", "dpa"),
])
def test_a_setting_of_a_component_the_run_switches_off_is_refused(argv, key, component):
    # it changed nothing: the component is not built
    with pytest.raises(ValueError, match=rf"--set {_rx(key)}: {component}\.enabled is false .*method "):
        build_config(parse_args(["--cfg", "cpu_smoke"] + argv))


@pytest.mark.parametrize("argv", [
    ["--method", "source_only", "--set", "difl.thresholds=500,600"],  # the per-camera reports use them
    ["--method", "source_only", "--set", "difl.uniform=500,700,2"],
    ["--method", "source_only", "--set", "dpa.enabled=true", "--set", "dpa.pitch_range=0.05"],
    ["--set", "dpa.pitch_range=0.05"],
])
def test_settings_of_components_that_are_on_or_used_anyway_are_taken(argv):
    build_config(parse_args(["--cfg", "cpu_smoke"] + argv))


@pytest.mark.parametrize("argv, key", [
    (["--target-root", "/nonexistent/nus"], "data.target_root"),
    (["--data-root", "/nonexistent/lyft"], "data.source_root"),
    (["--set", "model.backbone_weights=/nonexistent/r18.pth"], "model.backbone_weights"),
])
def test_missing_paths_are_refused_before_any_data_is_rendered(argv, key, tmp_path, capsys):
    # the target root was only looked at once the source data was rendered; the weights once the model was built
    synth = tmp_path / "synth"
    tiny = [a for s in ("data.synth_scenes=1", "data.synth_val_scenes=1", "data.synth_samples_per_scene=2",
                        "data.synth_scale=0.05", "train.steps=1") for a in ("--set", s)]
    assert main(["--cfg", "cpu_smoke", "--device", "cpu", "--no-progress", "--set", f"data.synth_dir={synth}",
                 "--out", str(tmp_path / "r")] + tiny + argv) == 2
    err = capsys.readouterr().err
    assert key in err and "does not exist" in err, err
    assert not synth.exists() and not (tmp_path / "r").exists()


def test_a_target_root_a_run_never_reads_is_not_checked():
    args = parse_args(["--cfg", "cpu_smoke", "--no-eval", "--target-root", "/nonexistent/nus"])
    assert plan_run(args, None).cfg.data.target_root == "/nonexistent/nus"


# ---- overrides and presets
@pytest.mark.parametrize("assignment, key, want", [
    ("data.synth_dir= /data/synth ", "data.synth_dir", "/data/synth"),  # was the relative folder ' /data/synth '
    ("train.amp= none", "train.amp", "none"), ("data.flip= false ", "data.flip", False),
    ("data.source=nuscenes ", "data.source", "nuscenes"), ("train.steps=\t7\n", "train.steps", 7),
])
def test_whitespace_around_a_value_is_not_part_of_it(assignment, key, want):
    cfg = _set(assignment)
    section, name = key.split(".")
    assert getattr(getattr(cfg, section), name) == want
    cfg.validate()


@pytest.mark.parametrize("call, message", [
    (lambda: apply_override(get_preset("lyft2nus"), None), "config override must be a string"),
    (lambda: apply_override(get_preset("lyft2nus"), b"train.steps=1"), "config override must be a string"),
    (lambda: get_preset(["lyft2nus"]), "preset name must be a string"),
    (lambda: get_preset(None), "preset name must be a string"),
])
def test_a_non_string_override_or_preset_is_a_type_error_that_says_so(call, message):
    with pytest.raises(TypeError, match=message):
        call()


@pytest.mark.parametrize("method", ["magic", "DGBEV", "", None])
def test_apply_method_refuses_an_unknown_method(method):
    cfg = get_preset("lyft2nus")
    with pytest.raises(ValueError, match=r"method must be one of 'source_only', 'oracle', 'dgbev', 'camconvs'"):
        apply_method(cfg, method)
    assert cfg.method == "dgbev" and cfg.idd.enabled  # untouched


# ---- config files
@pytest.mark.parametrize("text, want", [
    ("method: camconvs\n", dict(cam_convs=True, idd=False, dpa=False, difl=False)),
    ("method: dgbev\ndata: {source: nuscenes, target: lyft}\n", dict(cam_convs=False, idd=True, dpa=True, difl=True)),
    ("method: source_only\n", dict(cam_convs=False, idd=False, dpa=False, difl=False)),
    ("method: dgbev\ndpa: {enabled: false}\n", dict(cam_convs=False, idd=True, dpa=False, difl=True)),  # given: kept
    ("method: source_only\nidd: {enabled: true}\n", dict(cam_convs=False, idd=True, dpa=False, difl=False)),
])
def test_a_config_file_naming_a_method_gets_its_components(tmp_path, text, want):
    # `method: camconvs` trained without CAM-Convs and `method: dgbev` without IDD, DPA or DIFL
    path = tmp_path / "c.yaml"
    path.write_text(text)
    cfg = load_config(path).validate()
    got = dict(cam_convs=cfg.model.cam_convs, idd=cfg.idd.enabled, dpa=cfg.dpa.enabled, difl=cfg.difl.enabled)
    assert got == want
    full = to_dict(get_preset("nus2lyft"))  # a written config.json holds every switch: read as written
    full["idd"]["enabled"] = False
    assert from_dict(full).idd.enabled is False and from_dict(full, stored=True).idd.enabled is False


# ---- validate(): values that type-check but cannot be what was meant
@pytest.mark.parametrize("assignment, key", [
    ("train.device=gpu", "train.device"), ("train.device=cuda:abc", "train.device"),
    ("train.device=cuda:-1", "train.device"), ("train.device=CPU", "train.device"), ("train.device=", "train.device"),
    ("train.device=cuda:0:1", "train.device"),
    ("data.synth_device=gpu", "data.synth_device"), ("data.synth_device=cuda:x", "data.synth_device"),
])
def test_a_device_must_be_auto_cpu_cuda_or_cuda_n(assignment, key):
    # "cuda:abc" reached torch.device on a CUDA machine (a raw RuntimeError); "gpu" failed only once the run began
    with pytest.raises(ValueError, match=rf"{_rx(key)} must be 'auto', 'cpu', 'cuda' or 'cuda:N'"):
        _set(assignment).validate()


@pytest.mark.parametrize("assignment", ["train.device=auto", "train.device=cpu", "train.device=cuda",
                                        "train.device=cuda:3", "data.synth_device=cuda:0", "data.synth_device=auto"])
def test_valid_devices_are_taken(assignment):
    _set(assignment).validate()


@pytest.mark.parametrize("assignment, key, message", [
    ("difl.thresholds=-100,200", "difl.thresholds", "positive"), ("difl.thresholds=0,200", "difl.thresholds", "positive"),
    ("difl.uniform=-100,200,2", "difl.uniform", "alpha > 0"), ("difl.uniform=0,200,2", "difl.uniform", "alpha > 0"),
])
def test_difl_thresholds_are_positive_focal_lengths(assignment, key, message):
    # a rig file's training.difl_thresholds must be positive; the config's were not checked
    with pytest.raises(ValueError, match=rf"{_rx(key)}.*{message}"):
        _set(assignment).validate()


@pytest.mark.parametrize("assignment, key", [
    ("dpa.pitch_range=10", "dpa.pitch_range"), ("dpa.pitch_range=1.6", "dpa.pitch_range"),
    ("dpa.yaw_range=-0.1,1.6", "dpa.yaw_range"), ("dpa.yaw_range=-2,0", "dpa.yaw_range"),
    ("dpa.roll_range=3.2", "dpa.roll_range"),
])
def test_dpa_ranges_are_rotations_the_homography_can_take(assignment, key):
    # pitch 10 rad (degrees typed as radians?) warped every image with the closed form, counted as "applied"
    with pytest.raises(ValueError, match=_rx(key) + ".*radians"):
        _set(assignment).validate()


@pytest.mark.parametrize("assignment", ["dpa.pitch_range=1.5", "dpa.yaw_range=-0.5,0.5", "dpa.roll_range=3.1",
                                        "dpa.roll_range=-3.14,3.14", "dpa.pitch_range=-0.03,-0.01"])
def test_dpa_ranges_within_the_bounds_are_taken(assignment):
    _set(assignment).validate()


@pytest.mark.parametrize("assignment, key", [
    ("model.grid_xbound=-51.2,51.2,0.7", "model.grid_xbound"), ("model.grid_ybound=-51.2,51.2,100", "model.grid_ybound"),
    ("model.grid_zbound=-5,3,3", "model.grid_zbound"),
])
def test_a_grid_step_must_divide_its_range(assignment, key):
    # the grid silently reached past its max (0.7 m cells: 147 cells to 51.7 m)
    with pytest.raises(ValueError, match=_rx(key) + ".*whole number of cells"):
        _set(assignment).validate()


@pytest.mark.parametrize("assignment", ["model.grid_xbound=-51.2,51.2,3.2", "model.grid_zbound=-5,3,1",
                                        "model.grid_ybound=-40,40,1.6", "model.grid_xbound=-51.2,51.2,0.1"])
def test_grids_of_whole_cells_are_taken(assignment):
    _set(assignment).validate()


@pytest.mark.parametrize("assignment", ["data.input_size=100,100", "data.input_size=256,700", "data.input_size=8,704"])
def test_an_explicit_input_size_is_a_multiple_of_16(assignment):
    # it was rounded to another size silently (a rig file's training.input_size is refused the same way)
    with pytest.raises(ValueError, match=r"data\.input_size must be \(H, W\) of multiples of 16"):
        _set(assignment).validate()
    _set("data.input_size=128,352").validate()


def test_a_config_built_in_code_gets_the_same_checks():
    cfg = ExperimentConfig()
    cfg.train.device = "gpu"
    with pytest.raises(ValueError, match="train.device"):
        cfg.validate()
