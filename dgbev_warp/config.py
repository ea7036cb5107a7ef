"""Typed experiment configuration: dataclasses, named presets and command-line overrides.

A run is fully described by one :class:`ExperimentConfig`; the resolved config is written into every run folder
(``config.json``) and can be loaded back with :func:`load_config` (JSON, or YAML through ``yaml.safe_load``).
"""
from __future__ import annotations

import json
import math
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

DATASETS = ("nuscenes", "lyft", "waymo")
METHODS = ("source_only", "oracle", "dgbev")

# Network input size (H, W) per source dataset (paper, Implementation Details).
INPUT_SIZE = {"nuscenes": (256, 704), "waymo": (320, 704), "lyft": (384, 704)}
# Random-resize offsets around W_in / W (paper: [W_in/W - 0.04, W_in/W + 0.18] nuScenes and Lyft, ±0.08 Waymo), W the
# dataset's native image width and W_in = REFERENCE_WIDTH.
RESIZE_DELTA = {"nuscenes": (-0.04, 0.18), "lyft": (-0.04, 0.18), "waymo": (-0.08, 0.08)}
# Native image widths of the paper's datasets (supplement, Table 6), the W of the offsets above.
NATIVE_WIDTH = {"nuscenes": 1600, "lyft": 1224, "waymo": 1920}
# The paper's input width: focal lengths, the IDD reference focal and the DIFL thresholds are in pixels of this width.
REFERENCE_WIDTH = 704


def resize_range(dataset: str, resize_delta: tuple[float, float] | None = None) -> tuple[float, float]:
    """The paper's additive resize offsets as a multiplicative range around ``W_in / W``.

    ``s ∈ [W_in/W + lo, W_in/W + hi]`` at the paper's ``W_in = 704`` and the dataset's native ``W`` is ``(W_in / W) ·
    [1 + lo·W/704, 1 + hi·W/704]``; the multiplicative form holds at any input scale and any stored image resolution
    (a synthetic set rendered at half resolution sees the same input focal lengths as one rendered at full size).
    """
    lo, hi = resize_delta if resize_delta is not None else RESIZE_DELTA[dataset]
    k = NATIVE_WIDTH[dataset] / REFERENCE_WIDTH
    return (1.0 + lo * k, 1.0 + hi * k)
@dataclass
class DataConfig:
    source: str = "lyft"  # dataset (and synthetic rig) trained on
    target: str = "nuscenes"  # dataset evaluated as the unseen domain
    source_root: str | None = None  # real (or pre-generated) data in any of the three formats; None = synthetic
    target_root: str | None = None
    synth_dir: str = "data_cache/synth"  # where synthetic sets are generated (or reused)
    synth_scenes: int = 40  # training scenes per rig
    synth_val_scenes: int = 5
    synth_samples_per_scene: int = 10
    synth_scale: float = 0.5  # render resolution as a fraction of the rig's native resolution
    synth_seed: int = 0
    synth_device: str = "auto"  # renderer device: auto = the training device
    input_size: tuple[int, int] | None = None  # (H, W); None = the paper's size for the source dataset
    input_scale: float = 1.0  # multiplies input_size (CPU presets train on small inputs)
    resize_delta: tuple[float, float] | None = None  # additive offsets at the native width (config.resize_range);
    #                                                  None = the paper's range for the dataset
    rot_range_deg: float = 5.4
    flip: bool = True
    bev_rot_range_deg: float = 22.5
    bev_scale_range: tuple[float, float] = (0.95, 1.05)
    bev_flip: bool = True
    max_val_samples: int | None = None  # evaluate on at most this many validation samples per domain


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


@dataclass
class IDDConfig:
    enabled: bool = False
    f_ref: float = 0.0  # reference focal length in pixels of a 704-wide input; 0 = the documented default
    #                     (dgbev_warp.dg.idd.DEFAULT_F_REF, docs/method.md)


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
    thresholds: tuple[float, ...] | None = None  # pixels of a 704-wide input; None = the paper's for the source
    # (dgbev_warp.dg.difl.DIFL_THRESHOLD_PRESETS; the IDD bin ranges are dgbev_warp.dg.idd.DEPTH_BIN_PRESETS)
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


@dataclass
class ExperimentConfig:
    name: str = "lyft2nus"
    method: str = "dgbev"  # "source_only" | "oracle" | "dgbev"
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

    def resolved_input_size(self) -> tuple[int, int]:
        """The training input (H, W)."""
        return self.input_size_for(self.train_dataset)

    def input_size_for(self, dataset: str) -> tuple[int, int]:
        """Network input (H, W) for ``dataset``'s images: ``data.input_size`` when given, else the paper's size for
        that dataset's aspect ratio (a target is evaluated at its own geometry), times ``data.input_scale``, rounded
        to multiples of 16."""
        h, w = self.data.input_size or INPUT_SIZE[dataset]
        s = self.data.input_scale
        return (max(16, int(round(h * s / 16)) * 16), max(16, int(round(w * s / 16)) * 16))

    def validate(self) -> "ExperimentConfig":
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        for name in ("source", "target"):
            v = getattr(self.data, name)
            if v not in DATASETS:
                raise ValueError(f"data.{name} must be one of {DATASETS}, got {v!r}")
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
        for key, v in {"train.weight_decay": self.train.weight_decay, "train.grad_clip": self.train.grad_clip,
                       "train.warmup_steps": self.train.warmup_steps}.items():
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
        return self


# ---- presets ---------------------------------------------------------------------------------------------------
_TASKS = {"lyft2nus": ("lyft", "nuscenes"), "nus2lyft": ("nuscenes", "lyft"),
          "nus2waymo": ("nuscenes", "waymo"), "waymo2nus": ("waymo", "nuscenes")}


def _task(name: str, method: str = "dgbev") -> ExperimentConfig:
    src, tgt = _TASKS[name]
    cfg = ExperimentConfig(name=name, method=method, data=DataConfig(source=src, target=tgt))
    return apply_method(cfg, method)


def apply_method(cfg: ExperimentConfig, method: str) -> ExperimentConfig:
    """Switch the DG-BEV components on (``dgbev``) or off (``source_only`` / ``oracle``)."""
    cfg.method = method
    on = method == "dgbev"
    cfg.idd.enabled = on
    cfg.dpa.enabled = on
    cfg.difl.enabled = on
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
        raise ValueError(f"unknown preset --cfg {name!r}; known presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


# ---- overrides and (de)serialisation ---------------------------------------------------------------------------
def _coerce(value: str, typ, key: str):
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", typing.Union)):
        if value.lower() in ("none", "null", ""):
            if type(None) in args:
                return None
        non_none = [a for a in args if a is not type(None)]
        return _coerce(value, non_none[0], key)
    if typ is bool:
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"config key {key}: expected a boolean, got {value!r}")
    if typ in (int, float, str):
        try:
            return typ(value)
        except ValueError:
            raise ValueError(f"config key {key}: expected {typ.__name__}, got {value!r}") from None
    if origin is tuple:
        parts = [p for p in value.strip("()[] ").split(",") if p.strip()]
        elem = args[0] if args else float
        return tuple(_coerce(p.strip(), elem, key) for p in parts)
    raise ValueError(f"config key {key}: cannot parse {value!r} as {typ}")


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
    hints = typing.get_type_hints(type(obj))
    name = parts[-1]
    if name not in hints or name not in {f.name for f in fields(obj)}:
        raise ValueError(f"unknown config key {key!r}; {type(obj).__name__} has {[f.name for f in fields(obj)]}")
    coerced = _coerce(value, hints[name], key)
    if obj is cfg and name == "method":  # `method=` switches the DG-BEV components like --method does
        if coerced not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {coerced!r}")
        apply_method(cfg, coerced)
        return
    setattr(obj, name, coerced)


def to_dict(cfg: ExperimentConfig) -> dict:
    return asdict(cfg)


def from_dict(d: dict) -> ExperimentConfig:
    def build(cls, values: dict):
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for f in fields(cls):
            if f.name not in values:
                continue
            v = values[f.name]
            t = hints[f.name]
            if is_dataclass(t):
                v = build(t, v)
            elif isinstance(v, list):
                v = tuple(v)
            kwargs[f.name] = v
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown config keys for {cls.__name__}: {sorted(unknown)}")
        return cls(**kwargs)

    return build(ExperimentConfig, d)


def save_config(cfg: ExperimentConfig, path: Path) -> None:
    Path(path).write_text(json.dumps(to_dict(cfg), indent=2))


def load_config(path: Path) -> ExperimentConfig:
    """Load a config written by :func:`save_config` (JSON) or a YAML file (``yaml.safe_load``: no code runs)."""
    text = Path(path).read_text()
    if str(path).endswith((".yaml", ".yml")):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    return from_dict(data)
