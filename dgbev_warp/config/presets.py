"""The named presets of ``--cfg``: the four Table 1 tasks, the CPU smoke run and the ablations of Tables 2-5."""
from __future__ import annotations

import typing

from ..constants import METHODS
from .schema import DataConfig, ExperimentConfig

_TASKS = {"lyft2nus": ("lyft", "nuscenes"), "nus2lyft": ("nuscenes", "lyft"),
          "nus2waymo": ("nuscenes", "waymo"), "waymo2nus": ("waymo", "nuscenes")}


def _task(name: str, method: str = "dgbev") -> ExperimentConfig:
    src, tgt = _TASKS[name]
    cfg = ExperimentConfig(name=name, method=method, data=DataConfig(source=src, target=tgt))
    return apply_method(cfg, method)


# the (section, key) switches apply_method sets
METHOD_SWITCHES = (("idd", "enabled"), ("dpa", "enabled"), ("difl", "enabled"), ("model", "cam_convs"))


def apply_method(cfg: ExperimentConfig, method: str) -> ExperimentConfig:
    """Switch the DG-BEV components on (``dgbev``) or off (``source_only`` / ``oracle`` / ``camconvs``), and the
    CAM-Convs maps on for ``camconvs`` only (trained on the source, like source only). A ``ValueError`` names an
    unknown method (``cfg`` unchanged)."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")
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
    """A fresh config of the preset ``name`` (a key of :data:`PRESETS`, exactly); a ``ValueError`` lists the known
    presets, a ``TypeError`` refuses a name that is not a string."""
    if not isinstance(name, str):
        raise TypeError(f"preset name must be a string, got {type(name).__name__} {name!r}")
    if name not in PRESETS:
        if str(name).endswith((".json", ".yaml", ".yml")) or "/" in str(name):
            raise ValueError(f"config file --cfg {name} does not exist (nor is it a preset name; known presets: "
                             f"{', '.join(sorted(PRESETS))})")
        raise ValueError(f"unknown preset --cfg {name!r}; known presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()
