"""The experiment configuration's schema: the typed dataclasses of one run and the rigs it resolves.

The ``model``, ``dpa`` and ``difl`` sections are the detector's and DG-BEV's own settings classes
(:class:`~dgbev_warp.model.settings.DetectorConfig`, :class:`~dgbev_warp.dg.settings.DPAConfig`,
:class:`~dgbev_warp.dg.settings.DIFLConfig`): the objects the model and the DG parts are built from.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ..constants import METHODS  # noqa: F401 (the Literal annotation)
from ..dg.settings import DIFLConfig, DPAConfig
from ..model.settings import DetectorConfig
from ..rigs import Rig, get_rig
from ..typed_fields import setting as _m
from .validation import validate_config

# Field metadata of the compatibility rules (read by :mod:`.compat`; the settings classes of the sections carry
# theirs too): ``resume`` = why the key may differ when a run is continued (--resume); ``eval`` = an evaluation may
# set it differently from the checkpoint's; ``cell`` = not part of a Table 1 cell's experiment; ``architecture`` =
# shapes the network or its outputs (a section: all its keys); ``stored`` = what a stored config written before
# the key existed stands for.
MOVED = "where the (same) data lies: a moved dataset"
EVAL_ONLY = "evaluation only"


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
    # dataset (and synthetic rig) trained on: nuscenes | lyft | waymo or a rig file (.yaml/.json)
    source: str = _m("lyft", architecture=True)
    target: str = _m("nuscenes", architecture=True)  # dataset evaluated as the unseen domain (same choices)
    # real (or pre-generated) data in any of the three formats; None = synthetic
    source_root: str | None = _m(None, resume=MOVED)
    target_root: str | None = _m(None, resume=MOVED)
    synth_dir: str = _m("data_cache/synth", resume=MOVED)  # where synthetic sets are generated (or reused)
    synth_scenes: int = 40  # training scenes per rig
    synth_val_scenes: int = 5
    synth_samples_per_scene: int = 10
    synth_scale: float = 0.5  # render resolution as a fraction of the rig's native resolution
    synth_seed: int = 0
    # renderer device: auto = the training device
    synth_device: str = _m("auto", resume="the device that renders the (same) synthetic data")
    # (H, W), multiples of 16; None = the rig's input size (training.input_size)
    input_size: tuple[int, int] | None = _m(None, architecture=True)
    input_scale: float = _m(1.0, architecture=True)  # multiplies input_size (CPU presets train on small inputs)
    resize_delta: tuple[float, float] | None = None  # additive offsets at the native width (Rig.resize_range);
    #                                                  None = the rig's offsets (training.resize_delta)
    rot_range_deg: float = 5.4
    flip: bool = True
    bev_rot_range_deg: float = 22.5
    bev_scale_range: tuple[float, float] = (0.95, 1.05)
    # BEVDepth's BEV flip: off by default; it costs heading accuracy (it mirrors where the lifted features land, not
    # what they show; docs/method.md, "BEV flips and the heading"). The benchmark tables keep it on (table_presets)
    bev_flip: bool = _m(False, stored=True)  # (a stored config without the key was trained with it on)
    # evaluate on at most this many validation samples per domain
    max_val_samples: int | None = _m(None, resume=EVAL_ONLY)
    camera_visible_gt: bool = True  # GT boxes that no camera of the rig sees are neither training targets nor
    #                                 evaluated, and predictions no camera sees are dropped (docs/evaluation.md)


@dataclass
class IDDConfig:
    enabled: bool = False
    f_ref: float = 0.0  # reference focal length in pixels of a 704-wide input; 0 = the documented default
    #                     (dgbev_warp.constants.DEFAULT_F_REF, docs/method.md)


@dataclass
class TrainConfig:
    steps: int = _m(2000, resume="extends (or shortens) the run; the schedule follows the new value")
    # per process
    batch_size: int = _m(8, resume="per-process batch: may change with the number of processes, the global batch "
                                   "may not (checked separately)")
    lr: float = 2e-4  # for the reference global batch below; scaled linearly with the global batch
    lr_reference_batch: int = 64  # the paper: lr 2e-4 at a total batch of 64
    weight_decay: float = 1e-2
    warmup_steps: int = 100
    schedule: Literal["cosine", "step"] = "cosine"
    step_milestones: tuple[float, ...] = (0.73, 0.91)  # fractions of steps, for "step"
    grad_clip: float = 5.0
    amp: Literal["bf16", "none"] = "bf16"  # "bf16" on CUDA
    # model weights/activations: "auto" (channels_last on CUDA, contiguous on CPU) | "channels_last" | "contiguous"
    memory_format: Literal["auto", "channels_last", "contiguous"] = _m("auto",
                                                                       resume="the same weights in another layout")
    # "off" | a torch.compile backend ("inductor": fused kernels; "aot_eager": tracing only, as the tests use) for the
    # dense modules (backbone, neck, DepthNet, BEV encoder, head), each compiled on its own; the geometry ops stay
    # eager. The first steps pay the compile time.
    compile: str = _m("off", resume="the same modules, compiled or eager")
    # the next step's host-side batch (items, augmentation, DPA) in a background thread while the GPU runs this step:
    # "auto" (on for CUDA) | "on" | "off"; same batches either way
    prefetch: Literal["auto", "on", "off"] = _m("auto", resume="the same batches, built ahead or not")
    seed: int = 0
    device: str = _m("auto", resume="where the run continues", cell=True)  # "auto" | "cpu" | "cuda" | "cuda:N"
    ckpt_every: int = _m(500, resume="checkpoint cadence")
    log_every: int = _m(10, resume="logging cadence")
    eval_score_threshold: float = _m(0.05, resume=EVAL_ONLY)
    sync_bn: bool = True  # SyncBatchNorm under DDP on CUDA (on CPU/gloo each rank uses its own BN statistics)
    # also keep the newest k checkpoints of ckpt_every as checkpoints/step-<step>.pt; 0 = none
    ckpt_keep: int = _m(0, resume="how many step checkpoints are kept")
    # evaluate the training domain's validation set every N steps (TensorBoard eval/*) and keep the best NDS* as
    # checkpoints/best.pt; 0 = only the final evaluation
    eval_every: int = _m(0, resume="evaluation cadence")


@dataclass
class ExperimentConfig:
    name: str = "lyft2nus"
    method: Literal[METHODS] = _m("dgbev", architecture=True)
    data: DataConfig = field(default_factory=DataConfig)
    model: DetectorConfig = _m(factory=DetectorConfig, architecture=True)
    idd: IDDConfig = _m(factory=IDDConfig, architecture=True)
    dpa: DPAConfig = field(default_factory=DPAConfig)
    difl: DIFLConfig = _m(factory=DIFLConfig, architecture=True)
    train: TrainConfig = field(default_factory=TrainConfig)
    # printed with the results table (e.g. "tiny CPU schedule: numbers are expected to be low")
    note: str = _m("", resume="text printed with the results")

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
        """Check every field's type (as :func:`~dgbev_warp.config.from_dict` does) and value
        (:func:`~dgbev_warp.config.validation.validate_config`); a ``ValueError`` names the key."""
        return validate_config(self)

