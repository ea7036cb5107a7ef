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


@pytest.mark.parametrize("name", PRESETS)
def test_a_stored_config_loads_as_the_preset_it_was_written_from(name):
    path = FIXTURES / f"stored_config_{name}.json"
    stored = json.loads(path.read_text())
    cfg = load_config(path).validate()
    assert to_dict(cfg) == to_dict(get_preset(name))
    assert to_dict(from_dict(stored, stored=True)) == to_dict(cfg)
    # the stored file and the config written today hold the same keys (nothing renamed, moved or dropped)
    flat = lambda d, p="": {k2: v2 for k, v in d.items()  # noqa: E731
                            for k2, v2 in (flat(v, f"{p}{k}.").items() if isinstance(v, dict) else [(p + k, v)])}
    assert set(flat(stored)) == set(flat(to_dict(get_preset(name))))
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
