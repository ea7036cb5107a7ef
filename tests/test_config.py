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
    (tmp_path / "evil.yaml").write_text("!!python/object/apply:os.system ['echo hacked']\n")
    import yaml

    with pytest.raises(yaml.constructor.ConstructorError):
        load_config(tmp_path / "evil.yaml")
    (tmp_path / "ok.yaml").write_text("name: x\ntrain:\n  steps: 3\n")
    assert load_config(tmp_path / "ok.yaml").train.steps == 3


def test_invalid_method_rejected():
    cfg = from_dict({"method": "magic"})
    with pytest.raises(ValueError, match="method"):
        cfg.validate()


def test_method_override_switches_components_like_the_flag():
    cfg = get_preset("lyft2nus")  # dgbev: all three on
    apply_override(cfg, "method=source_only")
    assert cfg.method == "source_only" and not (cfg.idd.enabled or cfg.dpa.enabled or cfg.difl.enabled)
    apply_override(cfg, "method=dgbev")
    assert cfg.idd.enabled and cfg.dpa.enabled and cfg.difl.enabled
    apply_override(cfg, "idd.enabled=false")  # a later component override still wins (ablations)
    assert not cfg.idd.enabled and cfg.dpa.enabled
    with pytest.raises(ValueError, match="method must be one of"):
        apply_override(cfg, "method=magic")


@pytest.mark.parametrize("assignment, key", [
    ("train.amp=fp16", "train.amp"), ("train.memory_format=nhwc", "train.memory_format"), ("train.compile=nosuch", "train.compile"), ("model.backbone=resnet34", "model.backbone"), ("train.lr=-1", "train.lr"),
    ("train.lr=nan", "train.lr"), ("data.synth_scale=-2", "data.synth_scale"), ("data.input_scale=0", "data.input_scale"),
    ("train.grad_clip=-1", "train.grad_clip"), ("train.warmup_steps=-5", "train.warmup_steps"),
    ("model.context_channels=0", "model.context_channels"), ("train.ckpt_every=0", "train.ckpt_every"),
])
def test_validate_rejects_bad_values_naming_the_key(assignment, key):
    cfg = get_preset("lyft2nus")
    apply_override(cfg, assignment)  # parses: the value has the right type
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        cfg.validate()
