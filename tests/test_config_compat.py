"""The compatibility rules read from the config fields' metadata (``dgbev_warp.config.compat``) act where they are
used: ``--eval-only``'s check, the Table 1 cell identity, the architecture keys named when weights do not fit, and
the stored-config defaults."""
import pytest

from dgbev_warp.config import from_dict, get_preset, stored_config_defaults, to_dict
from dgbev_warp.config.compat import keys_with, resume_may_differ, stored_defaults


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield prefix + k


KEYS = set(_leaves(to_dict(get_preset("lyft2nus"))))


@pytest.mark.parametrize("flag", ["architecture", "eval", "cell"])
def test_every_flagged_key_is_a_config_key_or_section(flag):
    keys = keys_with(flag)
    assert keys, flag
    for k in keys:
        assert (k in KEYS) if not k.endswith(".") else any(x.startswith(k) for x in KEYS), (flag, k)
    assert set(resume_may_differ()) <= KEYS


def test_an_evaluation_may_change_how_the_network_runs_not_what_it_is(tmp_path):
    from dgbev_warp.training.trainer import check_eval

    saved = to_dict(get_preset("cpu_smoke"))
    for key, value in (("ops_backend", "torch"), ("freeze_bn", True), ("depth_loss_weight", 1.0)):
        cfg = get_preset("cpu_smoke")
        setattr(cfg.model, key, value)
        check_eval(saved, cfg, tmp_path / "last.pt")  # an eval key: accepted
    cfg = get_preset("cpu_smoke")
    cfg.model.grid_xbound = (-40.0, 40.0, 1.6)
    with pytest.raises(ValueError, match=r"model\.grid_xbound"):
        check_eval(saved, cfg, tmp_path / "last.pt")


def test_a_table1_cell_is_the_same_cell_on_another_device_only():
    from dgbev_warp.training.table1 import scale_config, training_key

    a = scale_config("lyft2nus", "dgbev", 0, "tiny")[0]
    b = scale_config("lyft2nus", "dgbev", 0, "tiny")[0]
    b.train.device = "cuda:3"
    assert training_key(a) == training_key(b)
    b.train.lr *= 2
    assert training_key(a) != training_key(b)


def test_the_architecture_keys_are_the_sections_and_fields_that_shape_the_network():
    arch = keys_with("architecture")
    assert {"model.", "idd.", "difl.", "method"} <= set(arch)
    assert not any(k.startswith(("train.", "dpa.")) for k in arch)  # optimisation and augmentation do not


def test_stored_defaults_fill_the_keys_a_stored_config_lacks():
    assert stored_defaults() == {("model", "heading_frame"): "ego", ("data", "bev_flip"): True}
    d = to_dict(get_preset("cpu_smoke"))
    assert d["data"]["bev_flip"] is False  # today's default, which a stored config without the key did not train with
    del d["model"]["heading_frame"], d["data"]["bev_flip"]
    assert from_dict(d, stored=True).model.heading_frame == stored_config_defaults()["model"]["heading_frame"]
    assert from_dict(d, stored=True).data.bev_flip is True
    assert from_dict(d).data.bev_flip is False  # (a config file, not a stored run: today's default)
