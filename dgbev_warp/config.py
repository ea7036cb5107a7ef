"""Typed experiment configuration: dataclasses, named presets and command-line overrides.

A run is fully described by one :class:`ExperimentConfig`; the resolved config is written into every run folder
(``config.json``) and can be loaded back with :func:`load_config` (JSON, or YAML through ``yaml.safe_load``).
"""
from __future__ import annotations

import json
import math
import os
import numbers
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

from .constants import DATASETS, REFERENCE_WIDTH
from .doc_files import short_repr as _r
from .rigs import Rig, get_rig

METHODS = ("source_only", "oracle", "dgbev", "camconvs")


@dataclass(frozen=True)
class RunRigs:
    """The rigs of a run, resolved once (:meth:`ExperimentConfig.resolve_rigs`): the source, the target and the
    one trained on (the target for ``oracle``, else the source)."""

    source: Rig
    target: Rig
    train: Rig

    def domains(self) -> list[Rig]:
        """The rigs a run evaluates: source and target, once each when they are the same rig."""
        return [self.source] if self.source.spec == self.target.spec else [self.source, self.target]


@dataclass
class DataConfig:
    source: str = "lyft"  # dataset (and synthetic rig) trained on: nuscenes | lyft | waymo or a rig file (.yaml/.json)
    target: str = "nuscenes"  # dataset evaluated as the unseen domain (same choices)
    source_root: str | None = None  # real (or pre-generated) data in any of the three formats; None = synthetic
    target_root: str | None = None
    synth_dir: str = "data_cache/synth"  # where synthetic sets are generated (or reused)
    synth_scenes: int = 40  # training scenes per rig
    synth_val_scenes: int = 5
    synth_samples_per_scene: int = 10
    synth_scale: float = 0.5  # render resolution as a fraction of the rig's native resolution
    synth_seed: int = 0
    synth_device: str = "auto"  # renderer device: auto = the training device
    input_size: tuple[int, int] | None = None  # (H, W); None = the rig's input size (training.input_size)
    input_scale: float = 1.0  # multiplies input_size (CPU presets train on small inputs)
    resize_delta: tuple[float, float] | None = None  # additive offsets at the native width (Rig.resize_range);
    #                                                  None = the rig's offsets (training.resize_delta)
    rot_range_deg: float = 5.4
    flip: bool = True
    bev_rot_range_deg: float = 22.5
    bev_scale_range: tuple[float, float] = (0.95, 1.05)
    bev_flip: bool = True
    max_val_samples: int | None = None  # evaluate on at most this many validation samples per domain
    camera_visible_gt: bool = True  # GT boxes that no camera of the rig sees are neither training targets nor
    #                                 evaluated, and predictions no camera sees are dropped (docs/evaluation.md)


@dataclass
class ModelConfig:
    backbone: str = "resnet50"
    backbone_weights: str | None = None  # local checkpoint file (torchvision layout); nothing is downloaded
    backbone_width: int = 64  # stem width (64 = the standard ResNet); CPU presets use less
    context_channels: int = 80
    depth_step: float = 0.5
    metric_depth_range: tuple[float, float] = (2.0, 58.0)  # bins without IDD (BEVDepth), metres
    grid_xbound: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    grid_ybound: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    grid_zbound: tuple[float, float, float] = (-5.0, 3.0, 8.0)
    bev_channels: int = 0  # BEV encoder base channels; 0 = the detector's default (and for the four below)
    neck_channels: int = 0  # stride-16 image feature channels
    depthnet_channels: int = 0  # DepthNet mid channels
    bev_neck_channels: int = 0  # BEV encoder output = 4 x this
    head_channels: int = 0  # detection head conv channels
    ops_backend: str = "warp"  # "warp" | "torch": the pure-torch reference ops (frustum, pooling and the batch image warp)
    depth_loss_weight: float = 3.0
    freeze_bn: bool = False  # every BatchNorm in eval mode while training (BEVDet's norm_eval): per-sample forward
    cam_convs: bool = False  # CAM-Convs: camera maps into the DepthNet (the camconvs method; model/cam_convs.py)
    heading_frame: str = "ray"  # the head regresses yaw relative to the ego→box ray ("ray") or as is ("ego");
    #                             docs/method.md, model/center_targets.py


@dataclass
class IDDConfig:
    enabled: bool = False
    f_ref: float = 0.0  # reference focal length in pixels of a 704-wide input; 0 = the documented default
    #                     (dgbev_warp.constants.DEFAULT_F_REF, docs/method.md)


@dataclass
class DPAOptions:
    enabled: bool = False
    yaw_range: float = 0.0  # radians, sampled uniformly in [-range, range]
    pitch_range: float = 0.02
    roll_range: float = 0.0
    mode: str = "points"  # "points": the paper's homography fit on GT box points | "closed_form": K R' R^-1 K^-1


@dataclass
class DIFLOptions:
    enabled: bool = False
    loss: str = "ordinal"  # "ordinal" | "ce" | "focal"
    thresholds: tuple[float, ...] | None = None  # pixels of a 704-wide input; None = the training rig's
    # (training.difl_thresholds of its rig file, like the IDD bins training.idd_depth_range; the built-in rig files
    # carry the paper's, supplement C)
    grl_lambda: float = 0.1
    lambda_schedule: str = "constant"  # "constant" | "ganin"
    loss_weight: float = 1.0


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 8  # per process
    lr: float = 2e-4  # for the reference global batch below; scaled linearly with the global batch
    lr_reference_batch: int = 64  # the paper: lr 2e-4 at a total batch of 64
    weight_decay: float = 1e-2
    warmup_steps: int = 100
    schedule: str = "cosine"  # "cosine" | "step"
    step_milestones: tuple[float, ...] = (0.73, 0.91)  # fractions of steps, for "step"
    grad_clip: float = 5.0
    amp: str = "bf16"  # "bf16" on CUDA | "none"
    memory_format: str = "auto"  # model weights/activations: "auto" (channels_last on CUDA, contiguous on CPU) |
    #                              "channels_last" | "contiguous"
    compile: str = "off"  # "off" | a torch.compile backend ("inductor": fused kernels; "aot_eager": tracing only, as
    #                       the tests use) for the dense modules (backbone, neck, DepthNet, BEV encoder, head), each
    #                       compiled on its own; the geometry ops stay eager. The first steps pay the compile time.
    prefetch: str = "auto"  # the next step's host-side batch (items, augmentation, DPA) in a background thread while
    #                        the GPU runs this step: "auto" (on for CUDA) | "on" | "off"; same batches either way
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:N"
    ckpt_every: int = 500
    log_every: int = 10
    eval_score_threshold: float = 0.05
    sync_bn: bool = True  # SyncBatchNorm under DDP on CUDA (on CPU/gloo each rank uses its own BN statistics)
    ckpt_keep: int = 0  # also keep the newest k checkpoints of ckpt_every as checkpoints/step-<step>.pt; 0 = none
    eval_every: int = 0  # evaluate the training domain's validation set every N steps (TensorBoard eval/*) and keep
    #                      the best NDS* as checkpoints/best.pt; 0 = only the final evaluation


@dataclass
class ExperimentConfig:
    name: str = "lyft2nus"
    method: str = "dgbev"  # "source_only" | "oracle" | "dgbev" | "camconvs"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    idd: IDDConfig = field(default_factory=IDDConfig)
    dpa: DPAOptions = field(default_factory=DPAOptions)
    difl: DIFLOptions = field(default_factory=DIFLOptions)
    train: TrainConfig = field(default_factory=TrainConfig)
    note: str = ""  # printed with the results table (e.g. "tiny CPU schedule: numbers are expected to be low")

    # ---- derived -------------------------------------------------------------------------------------------------
    @property
    def train_dataset(self) -> str:
        return self.data.target if self.method == "oracle" else self.data.source

    def resolve_rigs(self) -> RunRigs:
        """``data.source`` and ``data.target`` as :class:`~dgbev_warp.rigs.Rig` objects: the one place a run
        resolves its rig names (a ``ValueError`` names the field of a bad one)."""
        rigs = {}
        for name in ("source", "target"):
            try:
                rigs[name] = get_rig(getattr(self.data, name))
            except ValueError as exc:
                raise ValueError(f"data.{name}: {exc}") from None
        return RunRigs(rigs["source"], rigs["target"], rigs["target"] if self.method == "oracle" else rigs["source"])

    def resolved_input_size(self, train_rig: Rig | None = None) -> tuple[int, int]:
        """The training input (H, W) (``train_rig``: the resolved training rig, else resolved here)."""
        return self.input_size_for(train_rig if train_rig is not None else self.train_dataset)

    def input_size_for(self, rig: Rig | str) -> tuple[int, int]:
        """Network input (H, W) for ``rig``'s images: ``data.input_size`` when given, else the rig's input size
        (``training.input_size`` of its rig file: the paper's size for the built-in rigs; a target is evaluated at its
        own geometry), times ``data.input_scale``, rounded to multiples of 16."""
        h, w = self.data.input_size or get_rig(rig).training.input_size
        s = self.data.input_scale
        return (max(16, int(round(h * s / 16)) * 16), max(16, int(round(w * s / 16)) * 16))

    def validate(self) -> "ExperimentConfig":
        """Check every field's type (as :func:`from_dict` does) and value; a ``ValueError`` names the key."""
        _check_types(self)
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        for name in ("source", "target"):
            v = getattr(self.data, name)
            if v not in DATASETS and not str(v).endswith((".yaml", ".yml", ".json")):
                raise ValueError(f"data.{name} must be one of {DATASETS} or a rig file (.yaml / .yml / .json), "
                                 f"got {v!r}")
        rigs = self.resolve_rigs()
        src, tgt = rigs.source, rigs.target
        if src.name == tgt.name and self.data.source != self.data.target:
            from .rigs import rig_digest

            if rig_digest(src) != rig_digest(tgt):
                raise ValueError(f"data.source ({self.data.source}) and data.target ({self.data.target}) are "
                                 f"different rigs with the same name {src.name!r}: predictions, tables and run "
                                 f"folders are named by it, so one would overwrite the other; give one rig file "
                                 f"another name")
        if self.model.ops_backend not in ("warp", "torch"):
            raise ValueError(f"model.ops_backend must be 'warp' or 'torch', got {self.model.ops_backend!r}")
        if self.difl.loss not in ("ordinal", "ce", "focal"):
            raise ValueError(f"difl.loss must be 'ordinal', 'ce' or 'focal', got {self.difl.loss!r}")
        if self.dpa.mode not in ("points", "closed_form"):
            raise ValueError(f"dpa.mode must be 'points' or 'closed_form', got {self.dpa.mode!r}")
        if self.train.schedule not in ("cosine", "step"):
            raise ValueError(f"train.schedule must be 'cosine' or 'step', got {self.train.schedule!r}")
        if self.train.steps < 1 or self.train.batch_size < 1:
            raise ValueError("train.steps and train.batch_size must be >= 1")
        if self.train.amp not in ("bf16", "none"):
            raise ValueError(f"train.amp must be 'bf16' or 'none', got {self.train.amp!r}")
        if self.train.compile != "off":
            import torch._dynamo

            backends = torch._dynamo.list_backends(exclude_tags=())
            if self.train.compile not in backends:
                raise ValueError(f"train.compile must be 'off' or a torch.compile backend ({', '.join(sorted(backends))}), "
                                 f"got {self.train.compile!r}")
        if self.train.memory_format not in ("auto", "channels_last", "contiguous"):
            raise ValueError(f"train.memory_format must be 'auto', 'channels_last' or 'contiguous', "
                             f"got {self.train.memory_format!r}")
        if self.train.prefetch not in ("auto", "on", "off"):
            raise ValueError(f"train.prefetch must be 'auto', 'on' or 'off', got {self.train.prefetch!r}")
        if self.model.heading_frame not in ("ray", "ego"):
            raise ValueError(f"model.heading_frame must be 'ray' or 'ego', got {self.model.heading_frame!r}")
        if self.model.backbone not in ("resnet18", "resnet50"):
            raise ValueError(f"model.backbone must be 'resnet18' or 'resnet50', got {self.model.backbone!r}")
        positive = {"train.lr": self.train.lr, "train.lr_reference_batch": self.train.lr_reference_batch,
                    "data.synth_scale": self.data.synth_scale, "data.input_scale": self.data.input_scale,
                    "model.backbone_width": self.model.backbone_width,
                    "model.context_channels": self.model.context_channels, "model.depth_step": self.model.depth_step,
                    "train.ckpt_every": self.train.ckpt_every, "train.log_every": self.train.log_every}
        for key, v in positive.items():
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{key} must be a positive finite number, got {v!r}")
        if not (self.train.grad_clip > 0 and math.isfinite(self.train.grad_clip)):
            raise ValueError(f"train.grad_clip must be a positive finite number (the largest gradient norm kept; 0 "
                             f"would scale every gradient to zero), got {self.train.grad_clip!r}")
        for key, v in {"train.weight_decay": self.train.weight_decay,
                       "train.warmup_steps": self.train.warmup_steps}.items():
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
        _check_values(self, rigs)
        return self


# ---- presets ---------------------------------------------------------------------------------------------------
_TASKS = {"lyft2nus": ("lyft", "nuscenes"), "nus2lyft": ("nuscenes", "lyft"),
          "nus2waymo": ("nuscenes", "waymo"), "waymo2nus": ("waymo", "nuscenes")}


def _task(name: str, method: str = "dgbev") -> ExperimentConfig:
    src, tgt = _TASKS[name]
    cfg = ExperimentConfig(name=name, method=method, data=DataConfig(source=src, target=tgt))
    return apply_method(cfg, method)


def apply_method(cfg: ExperimentConfig, method: str) -> ExperimentConfig:
    """Switch the DG-BEV components on (``dgbev``) or off (``source_only`` / ``oracle`` / ``camconvs``), and the
    CAM-Convs maps on for ``camconvs`` only (trained on the source, like source only)."""
    cfg.method = method
    on = method == "dgbev"
    cfg.idd.enabled = on
    cfg.dpa.enabled = on
    cfg.difl.enabled = on
    cfg.model.cam_convs = method == "camconvs"
    return cfg


def _cpu_smoke() -> ExperimentConfig:
    cfg = _task("lyft2nus", "dgbev")
    cfg.name = "cpu_smoke"
    cfg.note = ("CPU smoke preset: a tiny synthetic world, small inputs and a few hundred steps on 2 cores. "
                "It proves the pipeline end to end; its numbers are expected to be low and say nothing about DG-BEV.")
    d = cfg.data
    d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 6, 2, 4, 0.125
    d.input_scale = 0.25
    d.max_val_samples = 8
    m = cfg.model
    m.backbone, m.backbone_width, m.context_channels = "resnet18", 16, 32
    # every stage at a width that fits the quarter-width backbone (the detector's defaults are those of a full
    # ResNet: a 110 MB model, 330 MB checkpoints); about 2.3 M parameters, a checkpoint of about 30 MB
    m.neck_channels, m.depthnet_channels, m.bev_channels, m.bev_neck_channels, m.head_channels = 64, 64, 32, 16, 32
    m.grid_xbound = m.grid_ybound = (-51.2, 51.2, 1.6)
    t = cfg.train
    t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 60, 2, 10, 30, 5
    t.lr, t.lr_reference_batch = 1e-3, 2
    t.amp = "none"
    return cfg


def _ablation(name: str, idd: bool, dpa: bool, difl: bool, **kw) -> ExperimentConfig:
    """Ablations of the paper's Tables 2-5 run on nuScenes -> Waymo, as the paper does."""
    cfg = _task("nus2waymo", "dgbev")
    cfg.name = name
    cfg.idd.enabled, cfg.dpa.enabled, cfg.difl.enabled = idd, dpa, difl
    for key, value in kw.items():
        section, attr = key.split("__")
        setattr(getattr(cfg, section), attr, value)
    return cfg


PRESETS: dict[str, typing.Callable[[], ExperimentConfig]] = {
    **{name: (lambda n=name: _task(n)) for name in _TASKS},
    "cpu_smoke": _cpu_smoke,
    # Table 2: main ablations
    "table2_none": lambda: _ablation("table2_none", False, False, False),
    "table2_idd": lambda: _ablation("table2_idd", True, False, False),
    "table2_idd_dpa": lambda: _ablation("table2_idd_dpa", True, True, False),
    "table2_all": lambda: _ablation("table2_all", True, True, True),
    # Table 3: DPA ranges (IDD on, one perturbation axis at a time)
    **{f"table3_pitch{r:.2f}": (lambda r=r: _ablation(f"table3_pitch{r:.2f}", True, True, False, dpa__pitch_range=r,
                                                      dpa__yaw_range=0.0, dpa__roll_range=0.0))
       for r in (0.01, 0.02, 0.03, 0.04)},
    **{f"table3_yaw{r:.2f}": (lambda r=r: _ablation(f"table3_yaw{r:.2f}", True, True, False, dpa__yaw_range=r,
                                                    dpa__pitch_range=0.0, dpa__roll_range=0.0))
       for r in (0.02, 0.04, 0.06, 0.08)},
    **{f"table3_roll{r:.2f}": (lambda r=r: _ablation(f"table3_roll{r:.2f}", True, True, False, dpa__roll_range=r,
                                                     dpa__pitch_range=0.0, dpa__yaw_range=0.0))
       for r in (0.02, 0.04, 0.06, 0.08)},
    # Table 4: domain classifier with and without IDD (source domain only; the paper's target-domain rows need
    # target images, which domain generalisation does not have)
    "table4_dc": lambda: _ablation("table4_dc", False, False, True),
    "table4_idd": lambda: _ablation("table4_idd", True, False, False),
    "table4_dc_idd": lambda: _ablation("table4_dc_idd", True, False, True),
    # Table 5: domain-classification loss (with IDD)
    "table5_ce": lambda: _ablation("table5_ce", True, False, True, difl__loss="ce"),
    "table5_focal": lambda: _ablation("table5_focal", True, False, True, difl__loss="focal"),
    "table5_ordinal": lambda: _ablation("table5_ordinal", True, False, True, difl__loss="ordinal"),
}


def get_preset(name: str) -> ExperimentConfig:
    if name not in PRESETS:
        if str(name).endswith((".json", ".yaml", ".yml")) or "/" in str(name):
            raise ValueError(f"config file --cfg {name} does not exist (nor is it a preset name; known presets: "
                             f"{', '.join(sorted(PRESETS))})")
        raise ValueError(f"unknown preset --cfg {name!r}; known presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


# ---- overrides and (de)serialisation ---------------------------------------------------------------------------
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_UNION = (typing.Union, types.UnionType)


def _type_name(typ) -> str:
    """``typ`` as the error messages write it: ``a boolean``, ``an integer``, ``a list of 2 numbers``, ..."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in _UNION:
        non_none = [a for a in args if a is not type(None)]
        return " or ".join(_type_name(a) for a in non_none) + (" or null" if type(None) in args else "")
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).split(' ', 1)[1]}s"
        kinds = {_type_name(a).split(" ", 1)[1] for a in args}
        return f"a list of {len(args)} {kinds.pop() if len(kinds) == 1 else 'values'}s"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(typ, str(typ))


def _tuple_types(typ, n: int, key: str) -> tuple:
    """Element types of a ``tuple[...]`` annotation for a value of ``n`` elements (fixed lengths checked)."""
    args = typing.get_args(typ)
    if len(args) == 2 and args[1] is Ellipsis:
        return (args[0],) * n
    if n != len(args):
        raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {n} value{'s' if n != 1 else ''}")
    return args


def _coerce(value: str, typ, key: str):
    """A command-line string as the field type ``typ``: booleans from 1/true/yes/on and 0/false/no/off, numbers as
    Python parses them (``int`` refuses ``2.5``), tuples as ``a,b`` or ``(a,b)`` with the annotation's length."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in _UNION:
        if value.lower() in ("none", "null", ""):
            if type(None) in args:
                return None
        non_none = [a for a in args if a is not type(None)]
        return _coerce(value, non_none[0], key)
    if typ is bool:
        if value.lower() in _TRUE:
            return True
        if value.lower() in _FALSE:
            return False
        raise ValueError(f"config key {key}: expected a boolean, got {value!r}")
    if typ in (int, float, str):
        try:
            return typ(value)
        except ValueError:
            raise ValueError(f"config key {key}: expected {typ.__name__}, got {value!r}") from None
    if origin is tuple:
        parts = [p.strip() for p in value.strip("()[] ").split(",") if p.strip()]
        return tuple(_coerce(p, t, key) for p, t in zip(parts, _tuple_types(typ, len(parts), key)))
    raise ValueError(f"config key {key}: cannot parse {value!r} as {typ}")


def _typed(value, typ, key: str, bool_strings: bool = True):
    """A value from a config file (or a config object) checked against the field type ``typ``, strictly:

    * ``bool``: ``true``/``false``, or (``bool_strings``: a file's values) the strings the command line takes
      (1/true/yes/on, 0/false/no/off);
    * ``int``: integers only (``2.5``, ``2.0`` and ``"2"`` are refused; booleans are not integers);
    * ``float``: integers or floats (``"1e-3"`` is refused: YAML reads ``1e-3`` without a dot as a string);
    * ``str``: strings only; ``X | None``: ``null`` or an ``X``;
    * ``tuple[...]``: a list (or tuple) with the annotation's length (``tuple[float, ...]``: any length), each
      element of its type.

    Returns the value as the field holds it (floats as ``float``, lists as tuples); a ``ValueError`` names the key.
    """
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in _UNION:
        if value is None and type(None) in args:
            return None
        return _typed(value, [a for a in args if a is not type(None)][0], key, bool_strings)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if bool_strings and isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError(f"config key {key}: expected a boolean (true/false"
                         + (f", or one of the strings {'/'.join(_TRUE)} and {'/'.join(_FALSE)}" if bool_strings else "")
                         + f"), got {_r(value)}")
    if typ is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            if not -2**63 <= int(value) < 2**63:
                raise ValueError(f"config key {key}: expected an integer of at most 64 bits, got {_r(value)}")
            return int(value)
        raise ValueError(f"config key {key}: expected an integer (integers only, no floats or strings), got "
                         f"{_r(value)}")
    if typ is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:
                raise ValueError(f"config key {key}: expected a finite number, got {_r(value)} (too large for a "
                                 "float)") from None
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (a number in quotes is a string: write it without quotes)"
            except ValueError:
                pass
        raise ValueError(f"config key {key}: expected a number, got {_r(value)}{hint}")
    if typ is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"config key {key}: expected a string, got {_r(value)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {_r(value)}")
        return tuple(_typed(v, t, f"{key}[{i}]", bool_strings)
                     for i, (v, t) in enumerate(zip(value, _tuple_types(typ, len(value), key))))
    raise ValueError(f"config key {key}: unsupported field type {typ}")


def _check_types(cfg: ExperimentConfig) -> None:
    """Every field of ``cfg`` against its declared type (:func:`_typed`; a boolean field must hold a real ``bool``);
    a ``ValueError`` names the key."""
    def walk(obj, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in fields(obj):
            v, key = getattr(obj, f.name), prefix + f.name
            if is_dataclass(hints[f.name]):
                if not isinstance(v, hints[f.name]):
                    raise ValueError(f"config key {key}: expected a {hints[f.name].__name__}, got {v!r}")
                walk(v, key + ".")
            else:
                _typed(v, hints[f.name], key, bool_strings=False)

    walk(cfg, "")


def _check_values(cfg: ExperimentConfig, rigs: RunRigs) -> None:
    """Ranges and orders of the numeric fields (after :func:`_check_types`); a ``ValueError`` names the key."""
    d, m, t = cfg.data, cfg.model, cfg.train
    finite_nonneg = {"model.depth_loss_weight": m.depth_loss_weight, "difl.loss_weight": cfg.difl.loss_weight,
                     "difl.grl_lambda": cfg.difl.grl_lambda, "dpa.yaw_range": cfg.dpa.yaw_range,
                     "dpa.pitch_range": cfg.dpa.pitch_range, "dpa.roll_range": cfg.dpa.roll_range,
                     "data.rot_range_deg": d.rot_range_deg, "data.bev_rot_range_deg": d.bev_rot_range_deg}
    for key, v in finite_nonneg.items():
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
    for k in ("bev_channels", "neck_channels", "depthnet_channels", "bev_neck_channels", "head_channels"):
        if getattr(m, k) < 0:
            raise ValueError(f"model.{k} must be an integer >= 0 (0 = the detector's default), got {getattr(m, k)!r}")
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
    th = cfg.difl.thresholds
    if th is not None and (len(th) < 1 or not all(math.isfinite(v) for v in th)
                           or any(b <= a for a, b in zip(th, th[1:]))):
        raise ValueError(f"difl.thresholds must be null (the paper's) or at least one finite number, strictly "
                         f"increasing, got {th!r}")
    from .rigs.settings import MAX_DIFL_THRESHOLDS, MAX_INPUT_SIDE

    if d.input_size is not None and not all(1 <= v <= MAX_INPUT_SIDE for v in d.input_size):
        raise ValueError(f"data.input_size must be (H, W) of integers in [1, {MAX_INPUT_SIDE}], got "
                         f"{_r(d.input_size)}")
    for rig in rigs.domains():
        hw = cfg.input_size_for(rig)
        if max(hw) > MAX_INPUT_SIDE:
            raise ValueError(f"data.input_scale {d.input_scale!r} makes the network input of {rig.spec} {hw[0]}x{hw[1]} "
                             f"px; at most {MAX_INPUT_SIDE} px a side")
    if th is not None and len(th) > MAX_DIFL_THRESHOLDS:
        raise ValueError(f"difl.thresholds: at most {MAX_DIFL_THRESHOLDS} thresholds, got {len(th)}")
    for key, (lo, hi, step) in (("model.grid_xbound", m.grid_xbound), ("model.grid_ybound", m.grid_ybound),
                                ("model.grid_zbound", m.grid_zbound)):
        if not (all(math.isfinite(v) for v in (lo, hi, step)) and hi > lo and step > 0):
            raise ValueError(f"{key} must be (min, max, step) of finite numbers with max > min and step > 0, "
                             f"got {(lo, hi, step)!r}")
    lo, hi = m.metric_depth_range
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo and hi - lo >= m.depth_step):
        raise ValueError(f"model.metric_depth_range must be (min, max) in metres, finite, 0 <= min and max - min >= "
                         f"model.depth_step ({m.depth_step}: at least two bins), got {(lo, hi)!r}")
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


def apply_override(cfg: ExperimentConfig, assignment: str) -> None:
    """Apply one ``section.field=value`` (or ``field=value`` for top-level fields) override in place."""
    if "=" not in assignment:
        raise ValueError(f"config override must look like section.key=value, got {assignment!r}")
    key, value = assignment.split("=", 1)
    obj = cfg
    parts = key.strip().split(".")
    for p in parts[:-1]:
        if not is_dataclass(obj) or p not in {f.name for f in fields(obj)}:
            raise ValueError(f"unknown config key {key!r} (no section {p!r}); sections: "
                             f"{[f.name for f in fields(ExperimentConfig) if is_dataclass(getattr(cfg, f.name))]}")
        obj = getattr(obj, p)
    if not is_dataclass(obj):
        raise ValueError(f"unknown config key {key!r}: {'.'.join(parts[:-1])} is a field, not a section")
    hints = typing.get_type_hints(type(obj))
    name = parts[-1]
    if name not in hints or name not in {f.name for f in fields(obj)}:
        raise ValueError(f"unknown config key {key!r}; {type(obj).__name__} has {[f.name for f in fields(obj)]}")
    if is_dataclass(hints[name]):
        raise ValueError(f"config key {key!r} is a section; set its fields ({key}.<field>=value)")
    coerced = _coerce(value, hints[name], key)
    if obj is cfg and name == "method":  # `method=` switches the DG-BEV components like --method does
        if coerced not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {coerced!r}")
        apply_method(cfg, coerced)
        return
    setattr(obj, name, coerced)


def to_dict(cfg: ExperimentConfig) -> dict:
    return asdict(cfg)


# A stored config (a run folder's config.json, a checkpoint's "config") written before a field existed was trained
# with the behaviour it had then: those keys take these values instead of today's defaults when absent.
STORED_DEFAULTS = {("model", "heading_frame"): "ego"}


def stored_config_defaults() -> dict:
    """What a key absent from a stored config stands for (:func:`to_dict`'s layout): today's defaults, except the
    keys of ``STORED_DEFAULTS``, which take the behaviour of the code before they existed. Comparisons of a stored
    config with a requested one (resume, ``--eval-only``) fill the gaps from this."""
    d = to_dict(ExperimentConfig())
    for (section, key), value in STORED_DEFAULTS.items():
        d[section][key] = value
    return d


def from_dict(d: dict, stored: bool = False) -> ExperimentConfig:
    """An :class:`ExperimentConfig` from nested mappings (a parsed config file): every value is checked against its
    field's declared type (:func:`_typed`: strict, no silent conversions), unknown keys are refused; a
    ``ValueError`` names the key. Missing keys take the dataclass defaults, or with ``stored=True`` (the config a
    run or checkpoint was trained with) the behaviour of the code before the key existed (``STORED_DEFAULTS``)."""
    if stored and isinstance(d, dict):
        d = dict(d)
        for (section, key), value in STORED_DEFAULTS.items():
            if isinstance(d.get(section), dict) and key not in d[section]:
                d[section] = {**d[section], key: value}
    def build(cls, values, prefix: str):
        if not isinstance(values, dict):
            where = f"config key {prefix[:-1]}" if prefix else "the config"
            raise ValueError(f"{where}: expected a mapping of {cls.__name__} fields, got {_r(values)}")
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown config keys for {cls.__name__}"
                             f"{f' (section {prefix[:-1]})' if prefix else ''}: {_r(sorted(map(str, unknown)))}")
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for f in fields(cls):
            if f.name not in values:
                continue
            t = hints[f.name]
            key = prefix + f.name
            kwargs[f.name] = build(t, values[f.name], key + ".") if is_dataclass(t) else _typed(values[f.name], t, key)
        return cls(**kwargs)

    return build(ExperimentConfig, d, "")


def save_config(cfg: ExperimentConfig, path: Path) -> None:
    """Write ``cfg`` as JSON to ``path`` atomically: a temporary file in the same folder, flushed to disk and renamed
    over ``path``, so a failed write (a full disk) leaves the old file whole. An ``OSError`` names ``path``."""
    path = Path(path)
    text = json.dumps(to_dict(cfg), indent=2)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise OSError(exc.errno, f"config file {path} could not be written ({exc.strerror or exc}); an earlier "
                                 "file of that name, if any, is unchanged") from None


def load_config(path: Path) -> ExperimentConfig:
    """Load a config written by :func:`save_config` (JSON) or a YAML file (``yaml.load`` with a safe loader: no code
    runs, a tag that would construct a Python object is refused; numbers as YAML 1.2 reads them, so ``1:30`` is a
    string, not 90), through :mod:`dgbev_warp.doc_files`: a duplicate key, a YAML alias expansion beyond its limits,
    an integer of more than 40 digits is refused. Every error is a ``ValueError`` naming the file (and the key); a missing file is a
    ``FileNotFoundError`` naming it."""
    from .doc_files import load_document, load_json, read_text

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"config file {path} does not exist")
    if path.suffix in (".yaml", ".yml", ".json"):  # aliases bounded, duplicate keys refused, YAML 1.2 numbers
        data = load_document(path, "config file")
    else:  # a config.json-like file of another name: JSON
        data = load_json(read_text(path, "config file"), path, "config file")
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    try:
        return from_dict(data)
    except ValueError as exc:
        raise ValueError(f"config file {path}: {exc}") from None
