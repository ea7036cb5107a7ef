"""The experiment config's ``model``, ``dpa`` and ``difl`` sections are the detector's and DG-BEV's settings classes:
one class each, used by the config and by the modules it builds, typed by one engine (unions included), checked with
errors that name the key, and the DIFL thresholds' null meaning the training rig's."""
import json
import subprocess
import sys
import typing
from dataclasses import fields

import pytest

from dgbev_warp.config import ExperimentConfig, apply_override, from_dict, get_preset, to_dict
from dgbev_warp.dg.settings import DIFLConfig, DPAConfig
from dgbev_warp.model.settings import DetectorConfig
from dgbev_warp.rigs import get_rig
from dgbev_warp.typed_fields import coerce, typed

RANGE = float | tuple[float, float]


def test_the_sections_are_the_modules_own_settings_classes():
    hints = typing.get_type_hints(ExperimentConfig)
    assert (hints["model"], hints["dpa"], hints["difl"]) == (DetectorConfig, DPAConfig, DIFLConfig)
    from dgbev_warp.dg.difl import DIFLConfig as difl_module_class
    from dgbev_warp.dg.dpa import DPAConfig as dpa_module_class
    from dgbev_warp.model.detector import DetectorConfig as detector_module_class
    assert (detector_module_class, dpa_module_class, difl_module_class) == (DetectorConfig, DPAConfig, DIFLConfig)
    # the DG parts are off unless a method turns them on, whichever way the section is made
    assert not DPAConfig().enabled and not DIFLConfig().enabled and not ExperimentConfig().dpa.enabled
    assert from_dict({"dpa": {"pitch_range": 0.03}}).dpa.enabled is False


def test_importing_the_config_loads_no_torch():
    code = "import sys, dgbev_warp.config, dgbev_warp.dg.settings, dgbev_warp.model.settings; " \
           "print(sorted(m for m in ('torch', 'warp') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("text, want", [("0.05", 0.05), ("0", 0.0), ("-0.01,0.03", (-0.01, 0.03)),
                                        ("(-0.01, 0.03)", (-0.01, 0.03)), ("[0.0,0.02]", (0.0, 0.02))])
def test_a_range_is_a_number_or_a_pair_from_the_command_line(text, want):
    assert coerce(text, RANGE, "dpa.pitch_range") == want
    cfg = get_preset("lyft2nus")
    apply_override(cfg, f"dpa.pitch_range={text}")
    assert cfg.dpa.pitch_range == want and type(cfg.dpa.pitch_range) is type(want)
    cfg.validate()
    assert cfg.dpa.ranges()[1] == ((-want, want) if isinstance(want, float) else want)


@pytest.mark.parametrize("value, want", [(0.05, 0.05), (1, 1.0), ([-0.01, 0.03], (-0.01, 0.03))])
def test_a_range_is_a_number_or_a_pair_in_a_file(value, want, tmp_path):
    assert typed(value, RANGE, "dpa.pitch_range") == want
    d = to_dict(get_preset("lyft2nus"))
    d["dpa"]["pitch_range"] = value
    cfg = from_dict(json.loads(json.dumps(d))).validate()
    assert cfg.dpa.pitch_range == want
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))).dpa.pitch_range == want  # round trip


@pytest.mark.parametrize("text", ["abc", "0.1,0.2,0.3", "true", ""])
def test_a_bad_range_on_the_command_line_names_the_key_and_both_forms(text):
    with pytest.raises(ValueError, match=r"dpa\.pitch_range: expected a number or a list of 2 numbers"):
        apply_override(get_preset("lyft2nus"), f"dpa.pitch_range={text}")


@pytest.mark.parametrize("value", ["0.1", [0.1], [0.1, 0.2, 0.3], True, None, {"lo": 0}])
def test_a_bad_range_in_a_file_names_the_key_and_both_forms(value):
    d = to_dict(get_preset("lyft2nus"))
    d["dpa"]["pitch_range"] = value
    with pytest.raises(ValueError, match=r"dpa\.pitch_range: expected a number or a list of 2 numbers"):
        from_dict(d)


def test_a_single_member_union_keeps_its_own_message():
    with pytest.raises(ValueError, match=r"a number in quotes is a string"):
        typed("0.5", float | None, "k")
    assert typed(None, float | None, "k") is None and coerce("none", int | None, "k") is None


@pytest.mark.parametrize("assignment, key, what", [
    ("dpa.pitch_range=-0.1", "dpa.pitch_range", "non-negative"),
    ("dpa.roll_range=0.03,-0.01", "dpa.roll_range", "lo <= hi"),
    ("dpa.yaw_range=nan,0.1", "dpa.yaw_range", "finite"),
    ("dpa.min_pairs=3", "dpa.min_pairs", ">= 4"),
    ("dpa.max_rms_px=0", "dpa.max_rms_px", "positive"),
    ("dpa.mode=exact", "dpa.mode", "one of 'points', 'closed_form'"),
    ("difl.hidden_channels=0", "difl.hidden_channels", ">= 1"),
    ("difl.focal_gamma=-1", "difl.focal_gamma", ">= 0"),
    ("difl.uniform=650,500,3", "difl.uniform", "alpha < beta"),
    ("difl.uniform=500,650,300", "difl.uniform", "at most"),
    ("model.heading_frame=polar", "model.heading_frame", "one of 'ray', 'ego'"),
    ("model.backbone_width=0", "model.backbone_width", "positive"),
    ("model.grid_zbound=3,-5,8", "model.grid_zbound", "max > min"),
])
def test_a_bad_value_names_the_key_and_what_it_must_be(assignment, key, what):
    cfg = get_preset("cpu_smoke")
    try:
        apply_override(cfg, assignment)
        cfg.validate()
    except ValueError as exc:
        assert str(exc).startswith((key, f"config key {key}")), exc
        assert what in str(exc), exc
    else:
        pytest.fail(f"{assignment} was accepted")


def test_the_settings_classes_refuse_bad_values_when_built_directly():
    with pytest.raises(ValueError, match=r"DetectorConfig\.heading_frame: expected one of 'ray', 'ego'"):
        DetectorConfig(heading_frame="polar")
    with pytest.raises(ValueError, match=r"DPAConfig\.pitch_range"):
        DPAConfig(pitch_range=(0.1, -0.1))
    with pytest.raises(ValueError, match=r"DIFLConfig\.loss: expected one of"):
        DIFLConfig(loss="hinge")


def test_difl_thresholds_null_means_the_training_rigs():
    lyft = get_rig("lyft").training.difl_thresholds
    assert tuple(lyft) == (500.0, 550.0, 600.0, 650.0)  # the paper's Lyft thresholds (supplement C)
    assert DIFLConfig().resolved_thresholds(lyft) == (500.0, 550.0, 600.0, 650.0)
    assert DIFLConfig(thresholds=(300.0, 400.0)).resolved_thresholds(lyft) == (300.0, 400.0)
    assert DIFLConfig(uniform=(600.0, 900.0, 2)).resolved_thresholds(lyft) == (600.0, 750.0, 900.0)
    assert DIFLConfig(uniform=(600.0, 900.0, 2), thresholds=(1.0,)).resolved_thresholds() == (600.0, 750.0, 900.0)
    with pytest.raises(ValueError, match="training rig"):
        DIFLConfig().resolved_thresholds()


@pytest.mark.parametrize("overrides, want", [
    ([], (500.0, 550.0, 600.0, 650.0)),  # null: lyft's, the training rig of lyft2nus
    (["method=oracle"], (500.0, 550.0, 600.0, 650.0, 700.0, 750.0)),  # oracle trains on nuScenes: its rig's
    (["difl.thresholds=300,400"], (300.0, 400.0)),
    (["difl.uniform=500,650,3"], (500.0, 550.0, 600.0, 650.0)),
])
def test_the_run_and_its_domain_head_use_the_resolved_thresholds(overrides, want):
    from dgbev_warp.pipeline.detector import build_detector

    cfg = get_preset("cpu_smoke")
    for o in overrides:
        apply_override(cfg, o)
    cfg.difl.enabled = True
    det = build_detector(cfg.validate(), ["vehicle"], False)
    assert tuple(det.hooks.difl_thresholds) == want
    assert tuple(det.model.domain_head.thresholds.tolist()) == want
    outputs = det.model.domain_head.classifier.fc.out_features
    assert outputs == 2 * len(want)  # ordinal: two logits per threshold
    assert det.model.domain_head.in_channels == cfg.model.neck_channels == 64
    # the built modules hold their own copies: a later edit of the experiment's sections does not reach them
    cfg.model.heading_frame, cfg.difl.loss_weight = "ego", 5.0
    assert det.model.cfg.heading_frame == "ray" and det.model.domain_head.cfg.loss_weight == 1.0


def test_a_stage_width_of_zero_is_the_detectors_default():
    from dgbev_warp.model.detector import BEVDepthDetector, DetectorDims

    base = dict(backbone="resnet18", backbone_width=8, context_channels=8)
    a = BEVDepthDetector(DetectorConfig(**base), DetectorDims(input_size=(64, 176)))
    b = BEVDepthDetector(DetectorConfig(**base, neck_channels=256, depthnet_channels=256, bev_channels=160,
                                        bev_neck_channels=64, head_channels=64), DetectorDims(input_size=(64, 176)))
    assert {k: v.shape for k, v in a.state_dict().items()} == {k: v.shape for k, v in b.state_dict().items()}
    assert a.img_channels == 256


def test_every_section_field_is_a_config_key():
    keys = set(to_dict(ExperimentConfig())["dpa"]) | {f"difl.{k}" for k in to_dict(ExperimentConfig())["difl"]}
    assert {f.name for f in fields(DPAConfig)} <= keys
    assert {f"difl.{f.name}" for f in fields(DIFLConfig)} <= keys
