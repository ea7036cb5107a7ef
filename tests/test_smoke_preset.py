"""The cpu_smoke preset is a smoke model: every stage narrow (its checkpoints are tens of MB, not hundreds)."""
from types import SimpleNamespace

import torch

from dgbev_warp.config import from_dict, get_preset, to_dict
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.training.table1 import scale_config, training_key
from dgbev_warp.rigs import get_rig


def test_cpu_smoke_model_is_small():
    cfg = get_preset("cpu_smoke")
    model = DGHooks(cfg, get_rig("lyft"), torch.device("cpu")).build_model(
        SimpleNamespace(class_names=["vehicle"], has_velocity=True), cfg)
    per_module = {}
    for name, p in model.named_parameters():
        per_module[name.split(".")[0]] = per_module.get(name.split(".")[0], 0) + p.numel()
    total = sum(per_module.values())
    # a checkpoint holds the weights and AdamW's two moments: 12 bytes a parameter
    assert total * 12 < 40e6, (total, per_module)
    assert per_module["bev_encoder"] < 0.5 * total, per_module  # the BEV encoder is not left at full width


def test_configs_stored_before_a_key_existed_keep_their_table_cell():
    """A finished table1 cell stores its config; keys added to the config since (train.eval_every,
    train.ckpt_keep) take their defaults, so the cell is still the same training."""
    cfg, _ = scale_config("lyft2nus", "dgbev", 0, "tiny")
    old = to_dict(cfg)
    for key in ("eval_every", "ckpt_keep"):
        del old["train"][key]
    assert training_key(old) == training_key(cfg)
    assert to_dict(from_dict(old)) == to_dict(cfg)
