"""The Table 1 experiment matrix: its pairs, methods and scales, the config of each (pair, method, seed) cell
(:func:`scale_config`) and what makes two cells the same experiment (:func:`training_key`; the device is not part of
it, :data:`CELL_MAY_DIFFER`)."""
from __future__ import annotations

import functools
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

from ..config import ExperimentConfig, apply_method, from_dict, get_preset, to_dict
from ..config.compat import keys_with


PAIRS = ("lyft2nus", "nus2lyft", "nus2waymo", "waymo2nus")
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
SCALES = ("cpu", "gpu", "tiny")  # tiny: a seconds-long setting for tests of the runner itself
TRAIN_SPLIT_SAMPLES = 32  # training samples of the own-training-split heading diagnostic (``train_heading``)
# config keys (dotted) that are not part of a cell's experiment: a cell trained with another value is the same cell
CELL_MAY_DIFFER = keys_with("cell")  # the fields' ``cell`` metadata


@dataclass(frozen=True)
class Schedule:
    curve_every: int  # steps between target evaluations for the learning curve
    curve_samples: int  # target validation samples of a curve point (the final evaluation uses all of them)


def _check_device_name(device) -> None:
    if not (isinstance(device, str) and (device in ("auto", "cpu", "cuda") or (
            device.startswith("cuda:") and device[5:].isdigit()))):
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")


def check_device(device: str | None) -> None:
    """``None`` (the scale's own device), ``auto``, ``cpu``, ``cuda`` or ``cuda:N``; a ``ValueError`` naming
    ``--device`` otherwise, or for CUDA on a machine without it."""
    if device is None:
        return
    _check_device_name(device)
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {device} was requested but CUDA is not available on this machine "
                             "(torch.cuda.is_available() is False); use --device cpu")


def scale_config(pair: str, method: str, seed: int, scale: str,
                 device: str | None = None) -> tuple[ExperimentConfig, Schedule]:
    """The experiment of one table cell at ``scale``; ``docs/results.md`` says why each knob is where it is.
    ``device`` (``auto``, ``cpu``, ``cuda``, ``cuda:N``) replaces the scale's ``train.device`` and nothing else."""
    if pair not in PAIRS:
        raise ValueError(f"--pairs: unknown pair {pair!r}; expected some of {', '.join(PAIRS)}")
    if method not in ALL_METHODS:
        raise ValueError(f"--methods: unknown method {method!r}; expected some of {', '.join(ALL_METHODS)}")
    if scale not in SCALES:
        raise ValueError(f"--scale must be one of {SCALES}, got {scale!r}")
    base = "dgbev" if method in ABLATION_METHODS else FLIP_METHODS[method][0] if method in FLIP_METHODS else method
    cfg = apply_method(get_preset(pair), base)
    if method in ABLATION_METHODS:
        cfg.idd.enabled, cfg.dpa.enabled, cfg.difl.enabled, cfg.dpa.mode = ABLATION_METHODS[method]
    if method in FLIP_METHODS:
        cfg.data.flip, cfg.data.bev_flip = FLIP_METHODS[method][1:]
    cfg.name = f"table1_{scale}_{pair}"
    cfg.train.seed = int(seed)
    d, m, t = cfg.data, cfg.model, cfg.train
    if scale == "cpu":
        # 2 CPU cores, <= 30 min a cell (docs/results.md): half the paper's input size, a ResNet-18 of a quarter
        # width, half-width neck, DepthNet and BEV encoder, 1.6 m BEV cells, 1200 steps of batch 4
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
        sched = Schedule(curve_every=300, curve_samples=16)
    elif scale == "tiny":
        d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 1, 1, 2, 0.0625
        d.input_scale, d.max_val_samples = 0.25, 2
        m.backbone, m.backbone_width, m.context_channels = "resnet18", 8, 8
        m.neck_channels = m.depthnet_channels = m.bev_channels = 16
        m.bev_neck_channels = m.head_channels = 8
        m.grid_xbound = m.grid_ybound = (-51.2, 51.2, 3.2)
        t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 2, 1, 1, 1, 1
        t.amp, t.device = "none", "cpu"
        sched = Schedule(curve_every=1, curve_samples=1)
    else:
        # one H100, a trio in about 15 min of GPU time (resumable across <= 9 min commands with --budget-s): the
        # paper's input sizes, a full-width ResNet-18, the detector's default widths, 0.8 m BEV cells
        d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 30, 5, 10, 0.5
        d.max_val_samples = 50
        m.backbone = "resnet18"
        t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 1000, 8, 100, 250, 50
        t.lr, t.lr_reference_batch = 4e-4, 8
        t.device = "cuda"
        sched = Schedule(curve_every=250, curve_samples=25)
    if device is not None:
        _check_device_name(device)
        t.device = device
    return cfg.validate(), sched


def experiment(config: ExperimentConfig | dict) -> dict:
    """A cell's config (an ``ExperimentConfig`` or its stored dict, normalised as :func:`normalised_config` does)
    without the keys of :data:`CELL_MAY_DIFFER`: two cells with equal experiments are the same cell."""
    d = json.loads(json.dumps(to_dict(config))) if isinstance(config, ExperimentConfig) else normalised_config(config)
    for key in CELL_MAY_DIFFER:
        *parents, leaf = key.split(".")
        node = d
        for k in parents:
            node = node.get(k, {})
        node.pop(leaf, None)
    return d


def _device_label(device) -> str:
    """The device a row records: ``cpu``, or ``cuda:N (card name)``."""
    import torch

    device = torch.device(device)
    if device.type != "cuda":
        return str(device)
    index = torch.cuda.current_device() if device.index is None else device.index
    return f"cuda:{index} ({torch.cuda.get_device_name(index)})"


@functools.lru_cache(maxsize=1)
def _commit() -> str:
    """The commit of the code this process runs: HEAD when it is first asked (a table run asks before its first
    cell, so a cell that trains for an hour while commits land records the code it trained with), ``+modified``
    when tracked files differ from it."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                              timeout=10).stdout.strip()
        if not head:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=here, timeout=10).stdout.strip()
        return head + ("+modified" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _row(pair, method, seed, domain, report, steps, wall_s, device, commit) -> dict:
    return {"pair": pair, "method": method, "seed": int(seed), "domain": domain, "map": report["mAP"],
            "mate": report["mATE"], "mase": report["mASE"], "maoe": report["mAOE"], "nds_star": report["NDS_star"],
            "steps": int(steps), "wall_s": float(wall_s), "device": device, "commit": commit,
            "depth_abs_rel": report.get("depth_abs_rel"), "input_size": report.get("input_size"),
            "heading": report.get("heading")}


def normalised_config(config: dict) -> dict:
    """A stored config dict as this code's :func:`to_dict` gives it: keys added since it was written take their
    defaults, so a cell stays comparable when the config gains a field with a default that keeps its behaviour."""
    return json.loads(json.dumps(to_dict(from_dict(config, stored=True))))


def training_key(config: ExperimentConfig | dict) -> str:
    """What a cell's training depends on: its config (an ``ExperimentConfig`` or its stored dict) without the names
    of the evaluated domains, with the one dataset it trains on. Two cells with one key train the same model (the
    Oracle of A→B is the source-only model of B→A; DG-BEV of A→B and of A→C are one model), so a table trains each
    model once. The keys of :data:`CELL_MAY_DIFFER` (the device) are left out: a model trained on one device serves
    a cell run on another."""
    d = experiment(config)
    oracle = d.pop("method") == "oracle"
    d.pop("name")
    data = d["data"]
    d["train_dataset"] = data["target"] if oracle else data["source"]
    d["train_root"] = data["target_root"] if oracle else data["source_root"]
    for k in ("source", "target", "source_root", "target_root"):
        data.pop(k)
    return json.dumps(d, sort_keys=True)
