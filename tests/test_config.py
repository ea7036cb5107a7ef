import json

import pytest

from dgbev_warp.config import PRESETS, apply_override, from_dict, get_preset, load_config, save_config, to_dict


def test_every_preset_validates_and_round_trips(tmp_path):
    for name in PRESETS:
        cfg = get_preset(name).validate()
        save_config(cfg, tmp_path / "c.json")
        assert to_dict(load_config(tmp_path / "c.json")) == to_dict(cfg), name


def test_task_presets_default_to_dgbev_with_all_three_components():
    for name in ("lyft2nus", "nus2lyft", "nus2waymo", "waymo2nus"):
        cfg = get_preset(name)
        assert cfg.method == "dgbev" and cfg.idd.enabled and cfg.dpa.enabled and cfg.difl.enabled
    assert get_preset("lyft2nus").data.source == "lyft" and get_preset("lyft2nus").data.target == "nuscenes"


def test_ablation_presets_switch_components():
    assert not get_preset("table2_none").idd.enabled
    t = get_preset("table2_idd_dpa")
    assert t.idd.enabled and t.dpa.enabled and not t.difl.enabled
    assert get_preset("table3_pitch0.03").dpa.pitch_range == pytest.approx(0.03)
    assert get_preset("table3_yaw0.02").dpa.pitch_range == 0.0
    assert get_preset("table5_focal").difl.loss == "focal"


def test_override_parses_types():
    cfg = get_preset("lyft2nus")
    apply_override(cfg, "train.steps=7")
    apply_override(cfg, "dpa.enabled=false")
    apply_override(cfg, "data.input_size=(128,352)")
    apply_override(cfg, "data.source_root=none")
    assert cfg.train.steps == 7 and cfg.dpa.enabled is False
    assert cfg.data.input_size == (128, 352) and cfg.data.source_root is None


@pytest.mark.parametrize("bad", ["train.nosuch=1", "nosection.steps=1", "train.steps=abc", "steps"])
def test_bad_override_names_the_key(bad):
    with pytest.raises(ValueError, match="train.nosuch|nosection|train.steps|section.key=value"):
        apply_override(get_preset("lyft2nus"), bad)


def test_unknown_preset_lists_known_ones():
    with pytest.raises(ValueError, match="known presets"):
        get_preset("lyft2mars")


def test_config_file_with_unknown_key_is_rejected(tmp_path):
    d = to_dict(get_preset("lyft2nus"))
    d["train"]["bogus"] = 1
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="bogus"):
        load_config(tmp_path / "c.json")


def test_yaml_config_is_loaded_with_safe_load(tmp_path):
    marker = tmp_path / "hacked"
    (tmp_path / "evil.yaml").write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ValueError, match=r"config file .*evil\.yaml"):  # a clean error naming the file
        load_config(tmp_path / "evil.yaml")
    assert not marker.exists()  # no code ran
    (tmp_path / "ok.yaml").write_text("name: x\ntrain:\n  steps: 3\n")
    assert load_config(tmp_path / "ok.yaml").train.steps == 3


def test_invalid_method_rejected():
    with pytest.raises(ValueError, match="config key method: expected one of"):  # from a file: when read
        from_dict({"method": "magic"})
    cfg = get_preset("lyft2nus")
    cfg.method = "magic"  # set in code: when validated
    with pytest.raises(ValueError, match="config key method: expected one of"):
        cfg.validate()


def test_method_override_switches_components_like_the_flag():
    cfg = get_preset("lyft2nus")  # dgbev: all three on
    apply_override(cfg, "method=source_only")
    assert cfg.method == "source_only" and not (cfg.idd.enabled or cfg.dpa.enabled or cfg.difl.enabled)
    apply_override(cfg, "method=dgbev")
    assert cfg.idd.enabled and cfg.dpa.enabled and cfg.difl.enabled
    apply_override(cfg, "idd.enabled=false")  # a later component override still wins (ablations)
    assert not cfg.idd.enabled and cfg.dpa.enabled
    with pytest.raises(ValueError, match="config key method: expected one of 'source_only', 'oracle', 'dgbev', "
                                         "'camconvs', got 'magic'"):
        apply_override(cfg, "method=magic")


@pytest.mark.parametrize("assignment, key", [
    ("train.amp=fp16", "train.amp"), ("train.memory_format=nhwc", "train.memory_format"), ("train.compile=nosuch", "train.compile"), ("model.backbone=resnet34", "model.backbone"), ("train.lr=-1", "train.lr"),
    ("train.lr=nan", "train.lr"), ("data.synth_scale=-2", "data.synth_scale"), ("data.input_scale=0", "data.input_scale"),
    ("train.grad_clip=-1", "train.grad_clip"), ("train.warmup_steps=-5", "train.warmup_steps"),
    ("model.context_channels=0", "model.context_channels"), ("train.ckpt_every=0", "train.ckpt_every"),
])
def test_validate_rejects_bad_values_naming_the_key(assignment, key):
    cfg = get_preset("lyft2nus")
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        apply_override(cfg, assignment)  # a choice outside its Literal is refused here, a number's range below
        cfg.validate()


def test_truncated_json_config_names_the_file(tmp_path):
    (tmp_path / "cut.json").write_text(json.dumps(to_dict(get_preset("lyft2nus")))[:200])
    with pytest.raises(ValueError, match=r"cut\.json"):
        load_config(tmp_path / "cut.json")


def _file_config(tmp_path, section, key, value, suffix="json"):
    d = to_dict(get_preset("lyft2nus"))
    if key is None:
        d[section] = value
    else:
        d[section][key] = value
    path = tmp_path / f"c.{suffix}"
    if suffix == "json":
        path.write_text(json.dumps(d))
    else:
        import yaml

        path.write_text(yaml.safe_dump(json.loads(json.dumps(d))))
    return path


@pytest.mark.parametrize("suffix", ["json", "yaml"])
@pytest.mark.parametrize("value, expected", [(False, False), (True, True), ("no", False), ("off", False),
                                             ("yes", True), ("TRUE", True)])
def test_config_file_booleans_are_real_booleans(tmp_path, suffix, value, expected):
    assert load_config(_file_config(tmp_path, "data", "flip", value, suffix)).data.flip is expected


@pytest.mark.parametrize("section, key, value, message", [
    ("data", "flip", "nope", "data.flip: expected a boolean"),
    ("data", "flip", 1, "data.flip: expected a boolean"),  # ints are not booleans
    ("train", "batch_size", 2.5, "train.batch_size: expected an integer"),
    ("train", "batch_size", 2.0, "train.batch_size: expected an integer"),  # strict: integral floats too
    ("train", "batch_size", "2", "train.batch_size: expected an integer"),
    ("train", "batch_size", True, "train.batch_size: expected an integer"),
    ("train", "lr", "1e-3", "train.lr: expected a number"),
    ("train", "lr", [1.0], "train.lr: expected a number"),
    ("name", None, 5, "name: expected a string"),
    ("model", "grid_xbound", [-51.2, 51.2], "model.grid_xbound: expected a list of 3 numbers, got 2 values"),
    ("model", "metric_depth_range", [2.0, 30.0, 58.0], "model.metric_depth_range: expected a list of 2 numbers"),
    ("model", "metric_depth_range", 58.0, "model.metric_depth_range: expected a list of 2 numbers"),
    ("data", "input_size", [256, "704"], r"data.input_size\[1\]: expected an integer"),
    ("data", "input_size", [256.0, 704.0], r"data.input_size\[0\]: expected an integer"),
    ("difl", "thresholds", ["a"], r"difl.thresholds\[0\]: expected a number"),
    ("train", None, 5, "config key train: expected a mapping of TrainConfig fields"),
    ("data", "source_root", 3, "data.source_root: expected a string"),
])
def test_config_file_values_are_checked_against_their_types(tmp_path, section, key, value, message):
    with pytest.raises(ValueError, match=r"c\.json: .*" + message.replace(".", r"\.")):
        load_config(_file_config(tmp_path, section, key, value))


def test_config_file_types_are_normalised(tmp_path):
    cfg = load_config(_file_config(tmp_path, "train", "lr", 1))  # an integer where a float is declared: 1.0
    assert isinstance(cfg.train.lr, float) and cfg.train.lr == 1.0
    cfg = from_dict({"data": {"input_size": [128, 352]}, "difl": {"thresholds": [300, 600]}})
    assert cfg.data.input_size == (128, 352) and cfg.difl.thresholds == (300.0, 600.0)
    assert all(isinstance(v, float) for v in cfg.difl.thresholds)


@pytest.mark.parametrize("assignment, message", [
    ("model.grid_xbound=-51.2,51.2", "model.grid_xbound: expected a list of 3 numbers"),
    ("model.metric_depth_range=2", "model.metric_depth_range: expected a list of 2 numbers"),
    ("data.bev_scale_range=1,2,3", "data.bev_scale_range: expected a list of 2 numbers"),
    ("data.input_size=(128,)", "data.input_size: expected a list of 2 integers"),
    ("train.batch_size=2.5", "train.batch_size: expected int"),
])
def test_override_tuple_lengths_and_integers_are_checked(assignment, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        apply_override(get_preset("lyft2nus"), assignment)


def test_validate_checks_types_of_fields_set_in_code():
    cfg = get_preset("lyft2nus")
    cfg.model.grid_xbound = (-51.2, 51.2)
    with pytest.raises(ValueError, match=r"model\.grid_xbound"):
        cfg.validate()
    cfg = get_preset("lyft2nus")
    cfg.data.flip = "no"
    with pytest.raises(ValueError, match=r"data\.flip: expected a boolean"):
        cfg.validate()


@pytest.mark.parametrize("assignment, key", [
    ("model.depth_loss_weight=nan", "model.depth_loss_weight"), ("model.depth_loss_weight=-1", "model.depth_loss_weight"),
    ("model.depth_loss_weight=inf", "model.depth_loss_weight"), ("difl.loss_weight=-0.5", "difl.loss_weight"),
    ("difl.loss_weight=nan", "difl.loss_weight"), ("difl.grl_lambda=inf", "difl.grl_lambda"),
    ("difl.grl_lambda=-0.1", "difl.grl_lambda"), ("dpa.yaw_range=-0.1", "dpa.yaw_range"),
    ("dpa.pitch_range=nan", "dpa.pitch_range"), ("dpa.roll_range=inf", "dpa.roll_range"),
    ("data.rot_range_deg=-5", "data.rot_range_deg"), ("data.bev_rot_range_deg=nan", "data.bev_rot_range_deg"),
    ("train.eval_score_threshold=1", "train.eval_score_threshold"),
    ("train.eval_score_threshold=-0.1", "train.eval_score_threshold"),
    ("train.eval_score_threshold=nan", "train.eval_score_threshold"),
    ("model.metric_depth_range=58,2", "model.metric_depth_range"),
    ("model.metric_depth_range=-1,58", "model.metric_depth_range"),
    ("model.metric_depth_range=2,2.2", "model.metric_depth_range"),  # fewer than two bins of depth_step 0.5
    ("model.metric_depth_range=2,inf", "model.metric_depth_range"),
    ("data.bev_scale_range=2,1", "data.bev_scale_range"), ("data.bev_scale_range=0,1", "data.bev_scale_range"),
    ("data.resize_delta=0.2,-0.1", "data.resize_delta"), ("data.resize_delta=-0.9,0.1", "data.resize_delta"),
    ("data.resize_delta=nan,0.1", "data.resize_delta"),
    ("model.grid_xbound=51.2,-51.2,0.8", "model.grid_xbound"), ("model.grid_ybound=-51.2,51.2,0", "model.grid_ybound"),
    ("model.grid_zbound=-5,nan,8", "model.grid_zbound"),
    ("data.max_val_samples=0", "data.max_val_samples"), ("data.max_val_samples=-3", "data.max_val_samples"),
    ("idd.f_ref=-100", "idd.f_ref"), ("idd.f_ref=nan", "idd.f_ref"), ("idd.f_ref=inf", "idd.f_ref"),
    ("difl.thresholds=600,300", "difl.thresholds"), ("difl.thresholds=300,300", "difl.thresholds"),
    ("difl.thresholds=300,inf", "difl.thresholds"),
    ("model.bev_channels=-1", "model.bev_channels"), ("model.neck_channels=-8", "model.neck_channels"),
    ("model.depthnet_channels=-1", "model.depthnet_channels"),
    ("model.bev_neck_channels=-1", "model.bev_neck_channels"), ("model.head_channels=-2", "model.head_channels"),
    ("data.input_size=0,704", "data.input_size"),
])
def test_validate_rejects_bad_ranges_naming_the_key(assignment, key):
    cfg = get_preset("lyft2nus")
    apply_override(cfg, assignment)  # parses: the value has the right type
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        cfg.validate()


@pytest.mark.parametrize("assignment", ["idd.f_ref=0", "idd.f_ref=1200", "data.max_val_samples=1",
                                        "data.max_val_samples=none", "difl.thresholds=300,600",
                                        "data.bev_scale_range=1,1", "model.bev_channels=0",
                                        "train.eval_score_threshold=0", "data.resize_delta=-0.1,0.1"])
def test_validate_accepts_edge_values(assignment):
    cfg = get_preset("lyft2nus")
    apply_override(cfg, assignment)
    cfg.validate()


# ------------------------------------------------------------------ values that used to break training silently
@pytest.mark.parametrize("assignment, message", [
    ("train.grad_clip=0", r"train\.grad_clip must be a positive finite number .*0 would scale every gradient"),
    ("train.step_milestones=nan,0.9", r"train\.step_milestones must be fractions of train\.steps in \(0, 1\]"),
    ("train.step_milestones=-0.2,0.9", r"train\.step_milestones"),
    ("train.step_milestones=0.9,0.7", r"train\.step_milestones .*strictly increasing"),
    ("train.step_milestones=0.5,1.5", r"train\.step_milestones"),
    ("train.seed=-1", r"train\.seed must be an integer in \[0, 2\*\*32\)"),
    ("train.seed=4294967296", r"train\.seed must be an integer in \[0, 2\*\*32\)"),
    ("data.synth_seed=-3", r"data\.synth_seed must be an integer in \[0, 2\*\*32\)"),
    ("data.synth_val_scenes=0", r"data\.synth_val_scenes must be an integer >= 1"),
    ("data.synth_scale=inf", r"data\.synth_scale must be a positive finite number"),
    ("difl.thresholds=300,inf", r"difl\.thresholds"),
    ("data.bev_scale_range=0.9,inf", r"data\.bev_scale_range"),
    ("idd.f_ref=nan", r"idd\.f_ref"),
])
def test_values_that_break_training_silently_are_refused(assignment, message):
    cfg = get_preset("lyft2nus")
    apply_override(cfg, assignment)
    with pytest.raises(ValueError, match=message):
        cfg.validate()


def test_every_float_of_the_config_must_be_finite():
    # a property over all float fields: NaN in any of them (in a tuple too) is refused naming that key
    from dataclasses import fields, is_dataclass

    def floats(obj, prefix=""):
        for f in fields(obj):
            v = getattr(obj, f.name)
            if is_dataclass(v):
                yield from floats(v, prefix + f.name + ".")
            elif isinstance(v, float):
                yield prefix + f.name, None
            elif isinstance(v, tuple) and v and all(isinstance(x, float) for x in v):
                yield prefix + f.name, len(v)

    keys = list(floats(get_preset("lyft2nus")))
    assert len(keys) > 20
    for key, n in keys:
        cfg = get_preset("lyft2nus")
        value = "nan" if n is None else ",".join(["nan"] * n)
        apply_override(cfg, f"{key}={value}")
        with pytest.raises(ValueError, match=key.replace(".", r"\.")):
            cfg.validate()


def test_eval_config_refuses_a_nan_box_limit():
    from dgbev_warp.eval.metrics import EvalConfig

    with pytest.raises(ValueError, match="max_boxes_per_sample must be >= 1"):
        EvalConfig(max_boxes_per_sample=float("nan"))


# ------------------------------------------------------------------ config files: YAML numbers, errors that name the file
@pytest.mark.parametrize("text, check", [
    ("train:\n  steps: 1:30\n", r"train\.steps: expected an integer .*got '1:30'"),  # YAML 1.1: the integer 90
    ("train:\n  lr: 1e-3\n", None),  # YAML 1.1: the string '1e-3'
    ("train:\n  steps: 012\n", None),  # YAML 1.1: octal, 10
    ("train:\n  lr: 1.0e400\n", r"train\.lr must be a positive finite number, got inf"),
    ("train:\n  lr: '0.001'\n", r"train\.lr: expected a number, got '0\.001' \(a number in quotes is a string"),
])
def test_yaml_numbers_are_read_as_yaml_1_2_reads_them(tmp_path, text, check):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    if check is None:
        cfg = load_config(path).validate()
        assert (cfg.train.lr, cfg.train.steps) in ((1e-3, 2000), (2e-4, 12))
        return
    with pytest.raises(ValueError, match=check):
        load_config(path).validate()


def test_config_file_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"config file --cfg .*nope\.yaml does not exist \(nor is it a preset"):
        get_preset(str(tmp_path / "nope.yaml"))
    with pytest.raises(FileNotFoundError, match=r"config file .*gone\.json does not exist"):
        load_config(tmp_path / "gone.json")
    (tmp_path / "bad.json").write_bytes(b'{"name": "\xff\xfe"}')
    with pytest.raises(ValueError, match=r"config file .*bad\.json is not UTF-8 text"):
        load_config(tmp_path / "bad.json")
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"config file .*deep\.json is nested too deeply"):
        load_config(tmp_path / "deep.json")
    (tmp_path / "deep.yaml").write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError, match=r"config file .*deep\.yaml is nested too deeply"):
        load_config(tmp_path / "deep.yaml")


def test_save_config_is_atomic(tmp_path, monkeypatch):
    import os

    path = tmp_path / "config.json"
    save_config(get_preset("lyft2nus"), path)
    before = path.read_text()

    def disk_full(*a, **k):  # the write fails half way (ENOSPC)
        raise OSError(28, "No space left on device")
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", disk_full)
    with pytest.raises(OSError, match=r"config file .*config\.json could not be written \(No space left on device\)"):
        save_config(get_preset("nus2lyft"), path)
    monkeypatch.setattr(os, "replace", real_replace)
    assert path.read_text() == before and json.loads(before)["name"] == "lyft2nus"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]  # no temporary file left


@pytest.mark.parametrize("argv, message", [
    (["--stop-at", "-1"], "--stop-at: must be a step >= 1, got -1"),  # trained 0 steps, wrote results, rc 0
    (["--stop-at", "0"], "--stop-at: must be a step >= 1, got 0"),
    (["--table1", "--budget-s", "0"], "--budget-s: must be a positive number of seconds"),  # meant: no budget
    (["--table1", "--budget-s", "nan"], "--budget-s: must be a positive number of seconds"),
])
def test_command_line_values_that_meant_something_else(argv, message, capsys):
    from dgbev_warp.training.cli import parse_args

    with pytest.raises(SystemExit):
        parse_args(argv)
    assert message in capsys.readouterr().err
    assert parse_args(["--stop-at", "3", "--budget-s", "1.5"]).stop_at == 3
