"""Run folders and checkpoints written by the current config layout still load: ``tests/fixtures/stored_config_*.json``
are the ``config.json`` files the ``cpu_smoke`` and ``lyft2nus`` presets write (``save_config``), kept as files so
that a change of the config's layout that would orphan existing runs shows here."""
import json
from pathlib import Path

import pytest

from dgbev_warp.config import from_dict, get_preset, load_config, stored_config_defaults, to_dict
from dgbev_warp.training.checkpoint import config_differences
from dgbev_warp.training.trainer import check_eval, check_resume

FIXTURES = Path(__file__).resolve().parent / "fixtures"
PRESETS = ("cpu_smoke", "lyft2nus")
# the keys the config holds beyond the stored layout, with the values the code that wrote the fixtures used (the
# DPA fit's tolerances, the DIFL head's focal gamma and classifier width, no uniform thresholds)
ADDED = {"dpa.min_pairs": 4, "dpa.collinear_tol": 1e-3, "dpa.rank_tol": 1e-6, "dpa.cond_max": 1e8,
         "dpa.max_rms_px": 1.0, "difl.uniform": None, "difl.focal_gamma": 2.0, "difl.hidden_channels": 128}


def _flat(d, prefix=""):
    """``{dotted key: value}`` of a nested dict."""
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


@pytest.mark.parametrize("name", PRESETS)
def test_a_stored_config_loads_as_the_preset_it_was_written_from(name):
    path = FIXTURES / f"stored_config_{name}.json"
    stored = json.loads(path.read_text())
    cfg = load_config(path).validate()
    assert to_dict(cfg) == to_dict(get_preset(name))
    assert to_dict(from_dict(stored, stored=True)) == to_dict(cfg)
    # every stored key is still a key (nothing renamed, moved or dropped); the keys the config has gained since
    # are the settings the DG parts used then at fixed values, which a stored config without them loads as
    today = _flat(to_dict(get_preset(name)))
    assert set(_flat(stored)) <= set(today)
    assert {k: today[k] for k in set(today) - set(_flat(stored))} == ADDED
    assert config_differences(stored, to_dict(get_preset(name)), stored_config_defaults()) == []


@pytest.mark.parametrize("name", PRESETS)
def test_a_checkpoint_of_a_stored_config_passes_resume_and_eval_checks(name, tmp_path):
    stored = json.loads((FIXTURES / f"stored_config_{name}.json").read_text())
    cfg = get_preset(name)
    ck = {"model": {}, "optimizer": {}, "scheduler": {}, "step": 3, "rng": {}, "config": stored,
          "global_batch": cfg.train.batch_size, "world_size": 1}
    check_resume(ck, cfg, 1, tmp_path / "last.pt", tmp_path)
    check_eval(stored, cfg, tmp_path / "last.pt")
    cfg.model.context_channels += 8  # and a real difference is still refused
    with pytest.raises(ValueError, match="model.context_channels"):
        check_resume(ck, cfg, 1, tmp_path / "last.pt", tmp_path)
    with pytest.raises(ValueError, match="model.context_channels"):
        check_eval(stored, cfg, tmp_path / "last.pt")


def test_a_stored_config_without_a_later_key_takes_the_behaviour_before_it():
    stored = json.loads((FIXTURES / "stored_config_cpu_smoke.json").read_text())
    del stored["model"]["heading_frame"]  # written before the key existed
    assert from_dict(stored, stored=True).model.heading_frame == "ego"
    assert from_dict(stored).model.heading_frame == "ray"


@pytest.mark.parametrize("name", PRESETS)
def test_a_stored_config_builds_the_detector_it_was_trained_as(name):
    """``stored_detectors.json``: what the code that wrote the stored configs built from them (for the classes
    vehicle, pedestrian, cyclist with velocity): every tensor of the state dict with its shape, the input size,
    the depth bins, IDD's reference focal, the DIFL thresholds and the DPA and DIFL settings."""
    from dgbev_warp.pipeline.detector import build_detector

    want = json.loads((FIXTURES / "stored_detectors.json").read_text())[name]
    det = build_detector(load_config(FIXTURES / f"stored_config_{name}.json").validate(),
                         ["vehicle", "pedestrian", "cyclist"], True)
    assert {k: list(v.shape) for k, v in det.model.state_dict().items()} == want["state_dict"]
    h = det.hooks
    assert [list(h.input_size), list(h.depth_bins), h.f_ref, list(h.difl_thresholds)] == \
        [want["input_size"], want["depth_bins"], want["f_ref"], want["difl_thresholds"]]
    assert {k: getattr(h.dpa.cfg, k) for k in want["dpa"]} == want["dpa"]
    assert {k: getattr(det.model.domain_head.cfg, k) for k in want["difl_head"]} == want["difl_head"]
