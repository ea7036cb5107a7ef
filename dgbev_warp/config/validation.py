"""Checking a config's values: every field's type and range, the rigs it names, the choices of its string fields.

:func:`validate_config` is what :meth:`ExperimentConfig.validate` runs; it reads the config by attribute only
(no import of the schema), so the schema can call it.
"""
from __future__ import annotations

import math
import re
from dataclasses import fields, is_dataclass

from ..constants import DATASETS, REFERENCE_WIDTH
from ..doc_files import short_repr as _r
from ..rigs import rig_digest
from ..rigs.settings import MAX_INPUT_SIDE, STRIDE
from ..typed_fields import check_types as _check_types

_DEVICE = re.compile(r"auto|cpu|cuda(:[0-9]+)?")  # train.device / data.synth_device (cuda:N: a GPU index)


def validate_config(cfg):
    """``cfg`` (an :class:`~dgbev_warp.config.ExperimentConfig`) checked: every field's type (as
    :func:`~dgbev_warp.config.from_dict` does: the choices of the string fields are ``Literal`` annotations) and
    value; a ``ValueError`` names the key. Returns ``cfg``."""
    _check_types(cfg)
    for name in ("source", "target"):
        v = getattr(cfg.data, name)
        if v not in DATASETS and not str(v).endswith((".yaml", ".yml", ".json")):
            raise ValueError(f"data.{name} must be one of {DATASETS} or a rig file (.yaml / .yml / .json), "
                             f"got {v!r}")
    rigs = cfg.resolve_rigs()
    src, tgt = rigs.source, rigs.target
    if src.name == tgt.name and cfg.data.source != cfg.data.target:
        if rig_digest(src) != rig_digest(tgt):
            raise ValueError(f"data.source ({cfg.data.source}) and data.target ({cfg.data.target}) are "
                             f"different rigs with the same name {src.name!r}: predictions, tables and run "
                             f"folders are named by it, so one would overwrite the other; give one rig file "
                             f"another name")
    for key, v in (("train.device", cfg.train.device), ("data.synth_device", cfg.data.synth_device)):
        if not _DEVICE.fullmatch(v):
            raise ValueError(f"{key} must be 'auto', 'cpu', 'cuda' or 'cuda:N' (N a GPU index >= 0), got {v!r}")
    if cfg.train.steps < 1 or cfg.train.batch_size < 1:
        raise ValueError("train.steps and train.batch_size must be >= 1")
    if cfg.train.compile != "off":
        import torch._dynamo

        backends = torch._dynamo.list_backends(exclude_tags=())
        if cfg.train.compile not in backends:
            raise ValueError(f"train.compile must be 'off' or a torch.compile backend ({', '.join(sorted(backends))}), "
                             f"got {cfg.train.compile!r}")
    for name in ("model", "dpa", "difl"):  # the detector's and DG-BEV's settings check their own fields
        getattr(cfg, name).check(name)
    positive = {"train.lr": cfg.train.lr, "train.lr_reference_batch": cfg.train.lr_reference_batch,
                "data.synth_scale": cfg.data.synth_scale, "data.input_scale": cfg.data.input_scale,
                "train.ckpt_every": cfg.train.ckpt_every, "train.log_every": cfg.train.log_every}
    for key, v in positive.items():
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{key} must be a positive finite number, got {v!r}")
    if not (cfg.train.grad_clip > 0 and math.isfinite(cfg.train.grad_clip)):
        raise ValueError(f"train.grad_clip must be a positive finite number (the largest gradient norm kept; 0 "
                         f"would scale every gradient to zero), got {cfg.train.grad_clip!r}")
    for key, v in {"train.weight_decay": cfg.train.weight_decay,
                   "train.warmup_steps": cfg.train.warmup_steps}.items():
        if not (v >= 0 and math.isfinite(v)):
            raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
    _check_values(cfg, rigs)
    return cfg


def _check_values(cfg, rigs) -> None:
    """Ranges and orders of the numeric fields (after :func:`_check_types`); a ``ValueError`` names the key."""
    d, t = cfg.data, cfg.train
    for key, v in {"data.rot_range_deg": d.rot_range_deg, "data.bev_rot_range_deg": d.bev_rot_range_deg}.items():
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
    ms = t.step_milestones
    if not all(math.isfinite(v) and 0 < v <= 1 for v in ms) or any(b <= a for a, b in zip(ms, ms[1:])):
        raise ValueError(f"train.step_milestones must be fractions of train.steps in (0, 1], strictly increasing, "
                         f"got {ms!r}")
    for key, v in (("train.seed", t.seed), ("data.synth_seed", d.synth_seed)):
        if not 0 <= v < 2**32:
            raise ValueError(f"{key} must be an integer in [0, 2**32) (numpy's seed range), got {v!r}")
    for key in ("synth_scenes", "synth_val_scenes", "synth_samples_per_scene"):
        if getattr(d, key) < 1:
            raise ValueError(f"data.{key} must be an integer >= 1 (the evaluation needs validation scenes of both "
                             f"domains), got {getattr(d, key)!r}")
    for k in ("ckpt_keep", "eval_every"):
        if getattr(t, k) < 0:
            raise ValueError(f"train.{k} must be an integer >= 0 (0 = off), got {getattr(t, k)!r}")
    if not (0.0 <= t.eval_score_threshold < 1.0):
        raise ValueError(f"train.eval_score_threshold must be in [0, 1), got {t.eval_score_threshold!r}")
    if d.max_val_samples is not None and d.max_val_samples < 1:
        raise ValueError(f"data.max_val_samples must be null (all samples) or >= 1, got {d.max_val_samples!r}")
    if not (cfg.idd.f_ref == 0 or (math.isfinite(cfg.idd.f_ref) and cfg.idd.f_ref > 0)):
        raise ValueError(f"idd.f_ref must be 0 (the documented default) or a positive finite focal length in "
                         f"pixels, got {cfg.idd.f_ref!r}")
    if d.input_size is not None and not all(1 <= v <= MAX_INPUT_SIDE for v in d.input_size):
        raise ValueError(f"data.input_size must be (H, W) of integers in [1, {MAX_INPUT_SIDE}], got "
                         f"{_r(d.input_size)}")
    if d.input_size is not None and any(v % STRIDE for v in d.input_size):
        raise ValueError(f"data.input_size must be (H, W) of multiples of {STRIDE} (the network stride; a rig "
                         f"file's training.input_size too), got {_r(d.input_size)}")
    for rig in rigs.domains():
        hw = cfg.input_size_for(rig)
        if max(hw) > MAX_INPUT_SIDE:
            raise ValueError(f"data.input_scale {d.input_scale!r} makes the network input of {rig.spec} {hw[0]}x{hw[1]} "
                             f"px; at most {MAX_INPUT_SIDE} px a side")
    lo, hi = d.bev_scale_range
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"data.bev_scale_range must be (min, max), finite, 0 < min <= max, got {(lo, hi)!r}")
    if d.resize_delta is not None:
        lo, hi = d.resize_delta
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"data.resize_delta must be (lo, hi), finite, lo <= hi, got {(lo, hi)!r}")
        if rigs.train.resize_range(d.resize_delta)[0] <= 0:
            native = rigs.train.native_width
            raise ValueError(f"data.resize_delta {(lo, hi)!r} gives a resize factor <= 0 at {cfg.train_dataset}'s "
                             f"native width ({native}): lo must be > {-REFERENCE_WIDTH / native:.4f}")
    for key, v in _float_leaves(cfg):  # whatever the checks above do not cover: no NaN or infinity anywhere
        if not math.isfinite(v):
            raise ValueError(f"{key} must be a finite number, got {v!r}")


def _float_leaves(obj, prefix: str = ""):
    """``(dotted key, value)`` of every float in ``obj`` (a config dataclass), tuples element by element."""
    for f in fields(obj):
        v, key = getattr(obj, f.name), prefix + f.name
        if is_dataclass(v):
            yield from _float_leaves(v, key + ".")
        elif isinstance(v, float):
            yield key, v
        elif isinstance(v, tuple):
            yield from ((f"{key}[{i}]", x) for i, x in enumerate(v) if isinstance(x, float))
