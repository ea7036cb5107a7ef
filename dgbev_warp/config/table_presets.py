"""The Table 1 and Table 2 matrix as presets: the settings of each scale, the methods a cell can run, and the config
of one (pair, method, seed, scale) cell. ``--cfg table1_<scale>_<pair>`` (e.g. ``table1_gpu_lyft2nus``) is the
DG-BEV cell of that pair and scale; ``--method`` switches it to another of the four Table 1 methods, and
``--set train.seed=1`` picks the seed, so one cell of the table is one ``train/run.py`` call. ``docs/results.md``
says why each knob of a scale is where it is.
"""
from __future__ import annotations

from .presets import _TASKS, apply_method, get_preset
from .schema import ExperimentConfig

PAIRS = tuple(_TASKS)  # lyft2nus, nus2lyft, nus2waymo, waymo2nus
TABLE_METHODS = ("oracle", "source_only", "camconvs", "dgbev")
# The paper's Table 2 steps (none = source_only, then IDD, + DPA, + DIFL = dgbev) and DPA's closed form
# (docs/method.md): (IDD, DPA, DIFL, DPA mode) on the source, as "dgbev" runs with components switched
ABLATION_METHODS = {"idd": (True, False, False, "points"), "idd_dpa": (True, True, False, "points"),
                    "dgbev_closed_form": (True, True, True, "closed_form")}
# The flip check (docs/results.md): a method with the image flip and the BEV flip switched, (method, image flip,
# BEV flip). On the Oracle, a flip that corrupted the yaw label would show in the swap rate on its training split;
# source only and DG-BEV with the image flip alone ask what the BEV flip costs across rigs
FLIP_METHODS = {"oracle_noflip": ("oracle", False, False), "oracle_imgflip": ("oracle", True, False),
                "oracle_bevflip": ("oracle", False, True), "source_only_imgflip": ("source_only", True, False),
                "dgbev_imgflip": ("dgbev", True, False)}
ALL_METHODS = TABLE_METHODS + tuple(ABLATION_METHODS) + tuple(FLIP_METHODS)


def _cpu(cfg: ExperimentConfig) -> None:
    # 2 CPU cores, <= 30 min a cell: half the paper's input size, a ResNet-18 of a quarter width, half-width neck,
    # DepthNet and BEV encoder, 1.6 m BEV cells, 1200 steps of batch 4
    d, m, t = cfg.data, cfg.model, cfg.train
    d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 24, 4, 8, 0.25
    d.input_scale = 0.5
    d.max_val_samples = 32
    m.backbone, m.backbone_width, m.context_channels = "resnet18", 16, 32
    m.neck_channels = m.depthnet_channels = m.bev_channels = 128
    m.bev_neck_channels = m.head_channels = 64
    m.grid_xbound = m.grid_ybound = (-51.2, 51.2, 1.6)
    t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 1200, 4, 50, 100, 25
    t.lr, t.lr_reference_batch = 1e-3, 4
    t.amp = "none"
    t.device = "cpu"


def _gpu(cfg: ExperimentConfig) -> None:
    # one GPU, four to six cells side by side in about 6 min each (resumable across <= 9 min commands with
    # --budget-s): the paper's input sizes, a full-width ResNet-18, the detector's default widths, 0.8 m BEV cells
    d, m, t = cfg.data, cfg.model, cfg.train
    d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 30, 5, 10, 0.5
    d.max_val_samples = 50
    m.backbone = "resnet18"
    t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 1000, 8, 100, 250, 50
    t.lr, t.lr_reference_batch = 4e-4, 8
    t.device = "cuda"


def _tiny(cfg: ExperimentConfig) -> None:
    # seconds on a CPU: the setting of the runner's own tests
    d, m, t = cfg.data, cfg.model, cfg.train
    d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 1, 1, 2, 0.0625
    d.input_scale, d.max_val_samples = 0.25, 2
    m.backbone, m.backbone_width, m.context_channels = "resnet18", 8, 8
    m.neck_channels = m.depthnet_channels = m.bev_channels = 16
    m.bev_neck_channels = m.head_channels = 8
    m.grid_xbound = m.grid_ybound = (-51.2, 51.2, 3.2)
    t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 2, 1, 1, 1, 1
    t.amp, t.device = "none", "cpu"


SCALE_SETTINGS = {"cpu": _cpu, "gpu": _gpu, "tiny": _tiny}
SCALES = tuple(SCALE_SETTINGS)


def apply_cell_method(cfg: ExperimentConfig, method: str) -> ExperimentConfig:
    """``cfg`` switched to a table method: one of the four of Table 1 (:func:`apply_method`), a Table 2 step of
    ``ABLATION_METHODS`` (DG-BEV with components off) or a flip variant of ``FLIP_METHODS``."""
    if method not in ALL_METHODS:
        raise ValueError(f"--methods: unknown method {method!r}; expected some of {', '.join(ALL_METHODS)}")
    base = "dgbev" if method in ABLATION_METHODS else FLIP_METHODS[method][0] if method in FLIP_METHODS else method
    apply_method(cfg, base)
    if method in ABLATION_METHODS:
        cfg.idd.enabled, cfg.dpa.enabled, cfg.difl.enabled, cfg.dpa.mode = ABLATION_METHODS[method]
    if method in FLIP_METHODS:
        cfg.data.flip, cfg.data.bev_flip = FLIP_METHODS[method][1:]
    return cfg


def table_preset(scale: str, pair: str) -> ExperimentConfig:
    """The DG-BEV cell of ``pair`` at ``scale``, seed 0: the preset ``table1_<scale>_<pair>``."""
    if pair not in PAIRS:
        raise ValueError(f"--pairs: unknown pair {pair!r}; expected some of {', '.join(PAIRS)}")
    if scale not in SCALE_SETTINGS:
        raise ValueError(f"--scale must be one of {SCALES}, got {scale!r}")
    cfg = get_preset(pair)
    cfg.name = f"table1_{scale}_{pair}"
    # BEVDepth's BEV flip, off in the presets: every committed cell of the tables was trained with it (the flip check
    # of docs/results.md measures what it costs)
    cfg.data.bev_flip = True
    SCALE_SETTINGS[scale](cfg)
    return cfg


def cell_config(pair: str, method: str, seed: int, scale: str) -> ExperimentConfig:
    """The experiment of one table cell: the ``table1_<scale>_<pair>`` preset, switched to ``method`` (any of
    ``ALL_METHODS``), with ``train.seed = seed``; validated."""
    cfg = apply_cell_method(table_preset(scale, pair), method)
    cfg.train.seed = int(seed)
    return cfg.validate()


TABLE_PRESETS = {f"table1_{scale}_{pair}": (lambda s=scale, p=pair: table_preset(s, p))
                 for scale in SCALES if scale != "tiny" for pair in PAIRS}
