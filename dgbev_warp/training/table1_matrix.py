"""The Table 1 experiment matrix as the runner uses it: each (pair, method, seed) cell's config and learning-curve
schedule (:func:`scale_config`; the pairs, methods and scales are presets, :mod:`dgbev_warp.config.table_presets`)
and what makes two cells the same experiment (:func:`training_key`; the device is not part of
it, :data:`CELL_MAY_DIFFER`)."""
from __future__ import annotations

import functools
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

from ..config import ExperimentConfig, from_dict, to_dict
from ..config.compat import keys_with
from ..config.table_presets import (ABLATION_METHODS, ALL_METHODS, FLIP_METHODS, PAIRS, SCALES,  # noqa: F401
                                    TABLE_METHODS, cell_config)


TRAIN_SPLIT_SAMPLES = 32  # training samples of the own-training-split heading diagnostic (``train_heading``)
# config keys (dotted) that are not part of a cell's experiment: a cell trained with another value is the same cell
CELL_MAY_DIFFER = keys_with("cell")  # the fields' ``cell`` metadata


@dataclass(frozen=True)
class Schedule:
    curve_every: int  # steps between target evaluations for the learning curve
    curve_samples: int  # target validation samples of a curve point (the final evaluation uses all of them)


SCHEDULES = {"cpu": Schedule(curve_every=300, curve_samples=16), "gpu": Schedule(curve_every=250, curve_samples=25),
             "tiny": Schedule(curve_every=1, curve_samples=1)}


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
    """The experiment of one table cell at ``scale`` (:func:`~dgbev_warp.config.table_presets.cell_config`: the
    ``table1_<scale>_<pair>`` preset switched to ``method``, with ``train.seed``) and the scale's learning-curve
    schedule. ``device`` (``auto``, ``cpu``, ``cuda``, ``cuda:N``) replaces the scale's ``train.device`` and nothing
    else."""
    cfg = cell_config(pair, method, seed, scale)
    if device is not None:
        _check_device_name(device)
        cfg.train.device = device
    return cfg.validate(), SCHEDULES[scale]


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
