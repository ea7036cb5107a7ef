"""The paper's Table 1 on the synthetic cross-rig benchmark: source-only, DG-BEV and Oracle per source → target pair,
each evaluated on source and target, with the target's NDS* along training, the depth error by distance band and the
pseudo-domain label histogram of each run.

``python train/run.py --table1 --scale cpu|gpu [--pairs lyft2nus,...] [--seeds 0,1] [--methods ...] [--out DIR]
[--budget-s S] [--device cpu|cuda|cuda:N]`` writes ``table1.json`` (``{"rows": [...]}``, one row per (pair, method,
seed, domain)), ``table1.md`` and ``table1_curves.png`` into ``--out``. Each (pair, method, seed) cell trains in its
own run folder with checkpoints; a stopped table run continues where it stopped (a finished cell is never re-run,
an unfinished one resumes from its last checkpoint). A cell whose model another finished cell of ``--out`` already
trained (same :func:`training_key`) evaluates that model instead of training it again. ``--collect`` trains nothing:
it writes the same files from every finished cell in ``--out``, so that cells run by separate commands (other pairs,
seeds or methods) end up in one table.

``--device`` trains a scale's cells on another device than the scale's own (the CPU-scale cells on a GPU, say).
The device is not part of a cell's experiment (:data:`CELL_MAY_DIFFER`): cells trained on different devices are
collected into one table, share models, and an unfinished cell resumes on the device asked now; each row records
the device that ran it.

Several processes can share one ``--out``, each with a disjoint share of the cells (``python -m
dgbev_warp.training.table1 --cells ... --share I/N``, :func:`worker_shares`: the cells of one model stay in one
share), after ``--prepare`` rendered the synthetic sets they read (one process renders a set, the others would
collide on it); ``--collect`` then writes the table.
"""
from __future__ import annotations

import functools
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ExperimentConfig, apply_method, from_dict, get_preset, save_config, to_dict
from .checkpoint import load_checkpoint, load_training_checkpoint
from .run_folder import RunFolderError, acquire_lock, release_lock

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
CELL_MAY_DIFFER = ("train.device",)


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


def _donor(out_root: Path, cfg: ExperimentConfig, cell_dir: Path) -> Path | None:
    """A finished cell of ``out_root`` that trained this cell's model itself (same :func:`training_key`) and kept
    its final checkpoint; None if there is none."""
    key = training_key(cfg)
    for done in sorted(out_root.glob("*/cell.json")):
        if done.parent == cell_dir:
            continue
        try:
            cell = json.loads(done.read_text())
            same = training_key(cell["config"]) == key
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        if same and not cell.get("model_from") and (done.parent / "checkpoints" / "last.pt").is_file():
            return done.parent
    return None


def _heading_from_predictions(cell_dir: Path, cell: dict) -> bool:
    """Fill in the heading diagnostic of a finished cell's rows that lack it, from the cell's saved predictions
    (a cell evaluated before the diagnostic existed); returns whether anything changed."""
    from ..eval.metrics import EvalConfig, evaluate_detections
    from ..viz.io import load_predictions

    changed = False
    datasets = {"source": cell["config"]["data"]["source"], "target": cell["config"]["data"]["target"]}
    for row in cell["rows"]:
        f = cell_dir / "predictions" / f"{datasets[row['domain']]}.pt"
        if row.get("heading") is None and f.is_file():
            saved = load_predictions(f)
            rep = evaluate_detections(saved["predictions"], saved["ground_truth"], saved["class_names"],
                                      EvalConfig(max_range=50.0))
            row["heading"] = rep["heading"]
            changed = True
    return changed


def _read_json(path: Path, what: str) -> dict:
    """``path`` parsed as a JSON object; a ``ValueError`` naming the file (``what`` says what it should be) if it is
    not one (truncated by a kill, edited by hand)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc.__class__.__name__}: {exc}); it should hold {what}; "
                         "delete it to redo this cell") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object ({what}), got a {type(data).__name__}; delete it to redo "
                         "this cell")
    return data


def _write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON atomically (a temporary file renamed over ``path``): a kill never leaves half a file."""
    import os

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(obj, indent=1, default=float))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


ROW_NUMBERS = ("map", "mate", "mase", "maoe", "nds_star")  # may be null (e.g. no true positives)


def _check_cell(cell: dict, path: Path, pair: str, method: str, seed: int) -> None:
    """A finished cell's ``cell.json`` has the rows the tables print, of this cell: ``ValueError`` naming the file,
    the row and the key otherwise."""
    rows = cell.get("rows")
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{path}: 'rows' must be a non-empty list of result rows, got {rows!r:.80}")
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise ValueError(f"{path}: rows[{i}] must be an object, got {r!r:.80}")
        want = {"pair": pair, "method": method, "seed": seed}
        for k, v in want.items():
            if r.get(k) != v:
                raise ValueError(f"{path}: rows[{i}].{k} is {r.get(k)!r}, but the cell folder is "
                                 f"{pair}-{method}-s{seed}")
        if r.get("domain") not in ("source", "target"):
            raise ValueError(f"{path}: rows[{i}].domain must be 'source' or 'target', got {r.get('domain')!r}")
        for k in ROW_NUMBERS:
            if k not in r or not (r[k] is None or (_is_num(r[k]) and np.isfinite(r[k]))):
                raise ValueError(f"{path}: rows[{i}].{k} must be a finite number or null, got {r.get(k, '(absent)')!r}")
        if not (isinstance(r.get("steps"), int) and not isinstance(r["steps"], bool) and r["steps"] >= 0):
            raise ValueError(f"{path}: rows[{i}].steps must be an int >= 0, got {r.get('steps')!r}")
        if not (_is_num(r.get("wall_s")) and np.isfinite(r["wall_s"]) and r["wall_s"] >= 0):
            raise ValueError(f"{path}: rows[{i}].wall_s must be a finite number >= 0, got {r.get('wall_s')!r}")
        for k in ("device", "commit"):
            if not isinstance(r.get(k), str):
                raise ValueError(f"{path}: rows[{i}].{k} must be a string, got {r.get(k)!r}")


def _check_state(state: dict, path: Path) -> None:
    """``cell_state.json`` of an unfinished cell: ``wall_s``, the ``curve`` points, the ``labels`` histogram and the
    ``step`` they count up to; ``ValueError`` naming the file and the key otherwise."""
    if not (_is_num(state.get("wall_s")) and np.isfinite(state["wall_s"]) and state["wall_s"] >= 0):
        raise ValueError(f"{path}: wall_s must be a finite number >= 0, got {state.get('wall_s')!r}")
    curve = state.get("curve")
    if not isinstance(curve, list) or not all(isinstance(c, dict) and isinstance(c.get("step"), int)
                                              and _is_num(c.get("target_nds_star")) for c in curve):
        raise ValueError(f"{path}: curve must be a list of {{step, target_nds_star, ...}} points, got {curve!r:.80}")
    labels = state.get("labels")
    if labels is not None and not (isinstance(labels, list) and all(isinstance(v, int) and not isinstance(v, bool)
                                                                      and v >= 0 for v in labels)):
        raise ValueError(f"{path}: labels must be null or a list of counts (ints >= 0), got {labels!r:.80}")
    step = state.get("step", None)
    if step is not None and not (isinstance(step, int) and not isinstance(step, bool) and step >= 0):
        raise ValueError(f"{path}: step must be an int >= 0, got {step!r}")


class BudgetExhausted(Exception):
    """The table run's time budget ran out; the cell was checkpointed and resumes on the next call."""


def _differing_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two nested config dicts (a key one of them lacks counts)."""
    keys = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "(absent)"), b.get(k, "(absent)")
        if isinstance(va, dict) and isinstance(vb, dict):
            keys += _differing_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            keys.append(f"{prefix}{k}")
    return keys


def run_cell(pair: str, method: str, seed: int, scale: str, out_root: Path, deadline: float | None,
             progress: bool = False, log=print, device: str | None = None) -> list[dict]:
    """Train and evaluate one cell (resuming a stopped one) on ``device`` (default: the scale's); returns its rows
    (source and target). A finished cell is read back whatever device trained it. An unfinished cell is trained
    holding the cell folder's lock (``run_folder.acquire_lock``): a cell another live process trains is a
    :class:`~dgbev_warp.training.run_folder.RunFolderError`, and nothing of it is touched."""
    cell_dir = out_root / f"{pair}-{method}-s{seed}"
    if (cell_dir / "cell.json").is_file():
        return _run_cell(pair, method, seed, scale, out_root, deadline, progress, log, device)
    lock = acquire_lock(cell_dir)
    try:
        return _run_cell(pair, method, seed, scale, out_root, deadline, progress, log, device)
    finally:
        release_lock(lock)


def _run_cell(pair: str, method: str, seed: int, scale: str, out_root: Path, deadline: float | None,
              progress: bool = False, log=print, device: str | None = None) -> list[dict]:
    import torch

    from .distributed import DistInfo
    from .trainer import Trainer, resolve_device

    cell_dir = out_root / f"{pair}-{method}-s{seed}"
    done = cell_dir / "cell.json"
    cfg, sched = scale_config(pair, method, seed, scale, device)
    if done.is_file():
        cell = _read_json(done, "a finished cell's rows and config")
        stored, want = experiment(cell.get("config") or {}), experiment(cfg)
        if stored != want:
            diff = _differing_keys(stored, want)
            raise ValueError(f"{done} holds a cell trained with another configuration than --scale {scale} gives "
                             f"now ({', '.join(diff[:6])}{', ...' if len(diff) > 6 else ''} differ); use another "
                             "--out")
        _check_cell(cell, done, pair, method, seed)
        if _heading_from_predictions(cell_dir, cell):
            _write_json(done, cell)
        return cell["rows"]
    if scale == "cpu" and resolve_device(cfg.train.device, DistInfo()).type == "cpu":  # the CPU setting's 2 cores
        torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    state_path = cell_dir / "cell_state.json"
    if state_path.is_file():
        state = _read_json(state_path, "an unfinished cell's wall time, curve and label histogram")
        _check_state(state, state_path)
    else:
        state = {"wall_s": 0.0, "curve": [], "labels": None, "step": 0}
    trainer = Trainer(cfg, cell_dir, log=log, progress=progress)
    last = cell_dir / "checkpoints" / "last.pt"
    # The state (label histogram, curve) counts the steps up to state["step"], where the runner last stopped the
    # training (a curve point, or a checkpoint step where it looked at the deadline); chunk.pt is the checkpoint of
    # that step. The trainer's own checkpoints (last.pt) also come between those: a run killed after one resumes
    # from chunk.pt, so that no step's labels are lost or counted twice (the steps after it train again,
    # with the same batches).
    chunk = cell_dir / "checkpoints" / "chunk.pt"
    donor = None if last.is_file() else _donor(out_root, cfg, cell_dir)
    if donor is not None:  # another cell trained this model: evaluate it on this cell's domains
        trainer.load_weights(donor / "checkpoints" / "last.pt")
        if trainer.step != cfg.train.steps:
            raise ValueError(f"{donor}/checkpoints/last.pt is at step {trainer.step}, not {cfg.train.steps}")
        given = _read_json(donor / "cell.json", "a finished cell's rows and config")
        _check_cell(given, donor / "cell.json", *_cell_of(donor))
        state = {"wall_s": float(given["rows"][0]["wall_s"]), "curve": [],
                 "labels": given.get("pseudo_domain_histogram"), "step": trainer.step}
        _check_state(state, donor / "cell.json")
        log(f"table1: {cell_dir.name} trains the model {donor.name} trained; evaluating that model")
    elif last.is_file():
        at = state.get("step")
        src_ck = last
        if at is not None and int(load_checkpoint(last)["step"]) != at:
            if at == 0 and not chunk.is_file():
                src_ck = None  # killed inside the first chunk: start again
            elif not chunk.is_file():
                raise ValueError(f"{state_path} counts the steps up to {at} but {last} is at another step and "
                                 f"{chunk} is missing; delete {cell_dir} to redo this cell")
            else:
                src_ck = chunk
            log(f"table1: {cell_dir.name}: {last} is past the last chunk boundary (step {at}); continuing from "
                f"there, the steps after it train again")
        if src_ck is not None:
            # loaded on the CPU whatever device the cell runs on now (the RNG states must be CPU tensors); the
            # trainer copies the weights and the optimizer state onto its device
            trainer.resume(src_ck, load_training_checkpoint(src_ck, map_location="cpu"))
            if at is not None and trainer.step != at:
                raise ValueError(f"{src_ck} is at step {trainer.step} but {state_path} counts the steps up to {at}; "
                                 f"delete {cell_dir} to redo this cell")
    src, tgt = cfg.data.source, cfg.data.target
    trainer.prepare_evaluation([src, tgt] if src != tgt else [src])  # an empty validation split: before training
    label_hist = np.asarray(state["labels"], dtype=np.int64) if state["labels"] is not None else None

    def save_state():
        state["labels"] = label_hist.tolist() if label_hist is not None else None
        state["step"] = trainer.step
        cell_dir.mkdir(parents=True, exist_ok=True)
        _write_json(state_path, state)

    while trainer.step < cfg.train.steps:
        if deadline is not None and time.time() > deadline:
            save_state()
            raise BudgetExhausted(f"{cell_dir.name} stopped at step {trainer.step}")
        point = min(cfg.train.steps, (trainer.step // sched.curve_every + 1) * sched.curve_every)  # next curve point
        # the deadline is looked at every train.ckpt_every steps (a curve chunk can be long: 300 CPU-scale steps)
        stop = min(point, (trainer.step // cfg.train.ckpt_every + 1) * cfg.train.ckpt_every)
        if trainer.step == 0 and not chunk.is_file():
            trainer.save("chunk.pt")  # where a run killed inside the first chunk starts again
        t0 = time.perf_counter()
        trainer.train(progress=progress, stop_at=stop)
        state["wall_s"] += time.perf_counter() - t0
        if trainer.dg.label_counts is not None:  # this chunk's training cameras per pseudo-domain
            h = trainer.dg.label_counts.cpu().numpy().astype(np.int64)
            trainer.dg.label_counts = None
            if label_hist is not None and label_hist.shape != h.shape:
                raise ValueError(f"{state_path}: labels has {label_hist.shape[0]} counts but the run has {h.shape[0]} "
                                 f"pseudo-domains; delete {cell_dir} to redo this cell")
            label_hist = h if label_hist is None else label_hist + h
        if stop == point < cfg.train.steps:  # the last point is the final evaluation below
            rep = trainer.evaluate(tgt, save_predictions=False, max_samples=sched.curve_samples)
            state["curve"].append({"step": trainer.step, "target_nds_star": rep["NDS_star"], "target_map": rep["mAP"],
                                   "samples": rep["num_samples"]})
        trainer.save("chunk.pt")  # the checkpoint of the step the state now counts up to (before the state)
        save_state()
    reports = {dom: trainer.evaluate(dom) for dom in ([src, tgt] if src != tgt else [src])}
    state["curve"].append({"step": trainer.step, "target_nds_star": reports[tgt]["NDS_star"],
                           "target_map": reports[tgt]["mAP"], "samples": reports[tgt]["num_samples"]})
    save_state()
    # can the world be learned at all: the heading of the model's own training samples (unaugmented)
    train_heading = trainer.evaluate(cfg.train_dataset, save_predictions=False, max_samples=TRAIN_SPLIT_SAMPLES,
                                     split="train")["heading"]
    device, commit = _device_label(trainer.device), _commit()
    rows = [_row(pair, method, seed, "source" if dom == src else "target", rep, trainer.step, state["wall_s"], device,
                 commit) for dom, rep in reports.items()]
    for r in rows:
        r["train_heading"] = train_heading
    if src == tgt:  # not a cross-rig pair; kept for completeness
        rows.append({**rows[0], "domain": "target"})
    for r in rows:
        r["model_from"] = donor.name if donor is not None else None
    cell = {"rows": rows, "model_from": donor.name if donor is not None else None, "curve": state["curve"],
            "pseudo_domain_histogram": state["labels"],
            "difl_thresholds": list(trainer.dg.difl_thresholds), "config": to_dict(cfg)}
    _write_json(done, cell)
    return rows


def _cell_of(cell_dir: Path) -> tuple[str, str, int]:
    """(pair, method, seed) of a ``<pair>-<method>-s<seed>`` cell folder."""
    pair, method, seed = cell_dir.name.split("-")
    return pair, method, int(seed[1:])


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def write_table(out_root: Path, rows: list[dict], scale: str) -> None:
    """``table1.json`` / ``table1.md`` (source-only, CAM-Convs, DG-BEV, Oracle) and, when ablation cells ran,
    ``table2.json`` / ``table2.md`` (none → IDD → +DPA → +DIFL, and DPA's closed form)."""
    main = [r for r in rows if r["method"] in TABLE_METHODS]
    _write(out_root, "table1", main, f"Table 1 on the synthetic cross-rig benchmark ({scale} scale)")
    abl = [r for r in rows if r["method"] in ABLATION_METHODS]
    if abl:
        keys = {(r["pair"], r["seed"]) for r in abl}
        steps = [r for r in rows if (r["pair"], r["seed"]) in keys and r["method"] in ("source_only", "dgbev")] + abl
        order = {m: i for i, m in enumerate(("source_only", "idd", "idd_dpa", "dgbev", "dgbev_closed_form"))}
        steps.sort(key=lambda r: (r["pair"], r["seed"], r["domain"], order[r["method"]]))
        _write(out_root, "table2", steps, f"Table 2 ablation on the synthetic cross-rig benchmark ({scale} scale): "
               "source_only = none, idd, idd_dpa = IDD + DPA, dgbev = IDD + DPA + DIFL, dgbev_closed_form = dgbev "
               "with DPA's closed form")
    flips = [r for r in rows if r["method"] in FLIP_METHODS]
    if flips:
        keys = {(r["pair"], r["seed"], FLIP_METHODS[r["method"]][0]) for r in flips}
        runs = [r for r in rows if (r["pair"], r["seed"], r["method"]) in keys] + flips
        order = {m: i for i, m in enumerate(TABLE_METHODS)}
        variant = {m: i for i, m in enumerate(FLIP_METHODS)}
        runs.sort(key=lambda r: (r["pair"], r["seed"], r["domain"],
                                 order[FLIP_METHODS[r["method"]][0] if r["method"] in FLIP_METHODS else r["method"]],
                                 variant.get(r["method"], -1)))
        _write(out_root, "flips", runs, f"Methods with the image and BEV flips switched ({scale} scale): oracle, "
               "source_only, dgbev = both flips (the presets), *_noflip = neither, *_imgflip = the image flip alone, "
               "*_bevflip = the BEV flip alone")


def _write(out_root: Path, stem: str, rows: list[dict], title: str) -> None:
    (out_root / f"{stem}.json").write_text(json.dumps({"rows": rows, "spread": seed_spread(rows)}, indent=1,
                                                      default=float))
    lines = [f"# {title}", "",
             "| pair | method | seed | domain | mAP | mATE | mASE | mAOE | NDS* | steps | wall (min) | device | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['pair']} | {r['method']} | {r['seed']} | {r['domain']} | {_fmt(r['map'])} | "
                     f"{_fmt(r['mate'])} | {_fmt(r['mase'])} | {_fmt(r['maoe'])} | {_fmt(r['nds_star'])} | "
                     f"{r['steps']} | {r['wall_s'] / 60:.1f} | {r['device']} | {r['commit']} |")
    shared = sorted({(r["pair"], r["method"], r["seed"], r["model_from"]) for r in rows if r.get("model_from")})
    if shared:
        lines += ["", "Cells that evaluate a model another cell trained (the same training config; "
                  "`table1.training_key`):", ""]
        lines += [f"* {p} / {m} / seed {sd}: the model of {d}" for p, m, sd, d in shared]
    # target NDS* relative to Oracle, per pair and seed
    rel_lines = []
    for pair in sorted({r["pair"] for r in rows}):
        for seed in sorted({r["seed"] for r in rows if r["pair"] == pair}):
            tgt = {r["method"]: r["nds_star"] for r in rows if r["pair"] == pair and r["seed"] == seed
                   and r["domain"] == "target"}
            if tgt.get("oracle"):
                rel = ", ".join(f"{m} {tgt[m] / tgt['oracle']:.2f}" for m in ALL_METHODS if m in tgt)
                rel_lines.append(f"* {pair}, seed {seed}: {rel}")
    if rel_lines:
        lines += ["", "Target NDS* relative to Oracle (same pair and seed):", ""] + rel_lines
    lines += ["", "Depth abs-rel on the target by distance band (expected depth at LiDAR cells):", "",
              "| pair | method | seed |" + "".join(f" {b} |" for b in _bands(rows)),
              "|---|---|---|" + "---|" * len(_bands(rows))]
    for r in rows:
        if r["domain"] != "target" or not r.get("depth_abs_rel"):
            continue
        d = r["depth_abs_rel"]
        lines.append(f"| {r['pair']} | {r['method']} | {r['seed']} | " +
                     " | ".join(_fmt(d[b]["abs_rel"]) if b in d else "-" for b in _bands(rows)) + " |")
    lines += ["", "Orientation on the target (true positives at 2 m; `dgbev_warp.eval.heading`): the fraction with "
              "front and back swapped, and the axis error in radians; and the swapped fraction on the model's own "
              f"training split (first {TRAIN_SPLIT_SAMPLES} samples, unaugmented):", "",
              "| pair | method | seed | TPs | heading swapped | axis error | swapped on its training split |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        h, th = r.get("heading"), r.get("train_heading")
        if r["domain"] == "target" and h:
            lines.append(f"| {r['pair']} | {r['method']} | {r['seed']} | {h['tp']} | {_fmt(h['flip_rate'])} | "
                         f"{_fmt(h['axis_err'])} | {_fmt(th['flip_rate']) if th else '-'} |")
    lines += spread_lines(rows)
    (out_root / f"{stem}.md").write_text("\n".join(lines) + "\n")


def seed_spread(rows: list[dict]) -> list[dict]:
    """Per (pair, method, domain): the number of seeds, the mean, min and max of NDS* and mAP over them."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["pair"], r["method"], r["domain"]), []).append(r)
    out = []
    for (pair, method, domain), rs in groups.items():
        nds, mp = [r["nds_star"] for r in rs], [r["map"] for r in rs]
        out.append({"pair": pair, "method": method, "domain": domain, "seeds": sorted(r["seed"] for r in rs),
                    "nds_star_mean": float(np.mean(nds)), "nds_star_min": min(nds), "nds_star_max": max(nds),
                    "map_mean": float(np.mean(mp)), "map_min": min(mp), "map_max": max(mp)})
    return out


def spread_lines(rows: list[dict]) -> list[str]:
    lines = ["", "Mean over seeds with the spread (min–max) per cell:", "",
             "| pair | method | domain | seeds | NDS* mean | NDS* min–max | mAP mean | mAP min–max |",
             "|---|---|---|---|---|---|---|---|"]
    for g in seed_spread(rows):
        lines.append(f"| {g['pair']} | {g['method']} | {g['domain']} | {','.join(map(str, g['seeds']))} | "
                     f"{_fmt(g['nds_star_mean'])} | {_fmt(g['nds_star_min'])}–{_fmt(g['nds_star_max'])} | "
                     f"{_fmt(g['map_mean'])} | {_fmt(g['map_min'])}–{_fmt(g['map_max'])} |")
    return lines


def _bands(rows) -> list[str]:
    for r in rows:
        if r.get("depth_abs_rel"):
            return list(r["depth_abs_rel"])
    return []


def plot_curves(out_root: Path, cells: list[tuple[str, str, int]]) -> Path | None:
    """``table1_curves.png``: target NDS* against training steps of the Table 1 cells, one panel per pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [c for c in cells if c[1] in TABLE_METHODS]  # the ablation and flip cells have their own tables
    pairs = sorted({c[0] for c in cells})
    if not pairs:
        return None
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 3.6), squeeze=False)
    colors = {"oracle": "tab:green", "source_only": "tab:red", "camconvs": "tab:brown", "dgbev": "tab:blue"}
    for ax, pair in zip(axes[0], pairs):
        for p, method, seed in cells:
            f = out_root / f"{p}-{method}-s{seed}" / "cell_state.json"
            if p != pair or not f.is_file():
                continue
            curve = _read_json(f, "an unfinished cell's wall time, curve and label histogram")
            _check_state(curve, f)
            curve = curve["curve"]
            if curve:
                ax.plot([c["step"] for c in curve], [c["target_nds_star"] for c in curve], marker="o",
                        color=colors.get(method), linestyle="-" if seed == 0 else "--", label=f"{method} s{seed}")
        ax.set_title(f"{pair}: target NDS*")
        ax.set_xlabel("training step")
        ax.set_ylabel("NDS*")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_root / "table1_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _check_cells(scale: str, cells: list[tuple[str, str, int]], budget_s, device) -> None:
    """Every argument of a table run, checked before anything trains (or is written): ``ValueError`` naming it."""
    if budget_s is not None and not (_is_num(budget_s) and np.isfinite(budget_s) and budget_s > 0):
        raise ValueError(f"--budget-s must be a positive number of seconds (or absent: no budget), got {budget_s!r}")
    for p, m, s in cells:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ValueError(f"--seeds: a seed must be an int >= 0, got {s!r}")
        scale_config(p, m, s, scale, device)
    check_device(device)


def run_table(scale: str, pairs: list[str], seeds: list[int], methods: list[str], out_root: Path,
              budget_s: float | None = None, progress: bool = False, log=print, device: str | None = None) -> int:
    """Every (pair, method, seed) cell, pair by pair and seed by seed, on ``device`` (default: the scale's), then
    the table files of these cells; 0 when all finished, 4 when ``budget_s`` ran out first (the same call
    continues)."""
    cells = [(p, m, s) for p in pairs for s in seeds for m in methods]
    return run_cells(scale, cells, out_root, budget_s, progress, log, device)


def run_cells(scale: str, cells: list[tuple[str, str, int]], out_root: Path, budget_s: float | None = None,
              progress: bool = False, log=print, device: str | None = None, write: bool = True) -> int:
    """:func:`run_table` of an explicit list of ``(pair, method, seed)`` cells, in that order; ``write=False``
    writes no table files (a process that runs a share of the cells while others run the rest into the same
    ``out_root``: ``--collect`` writes the table afterwards)."""
    _check_cells(scale, cells, budget_s, device)
    _commit()  # the code this process trains with, before any cell (commits may land while it runs)
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    deadline = time.time() + budget_s if budget_s is not None else None
    rows: list[dict] = []
    finished = True
    for p, m, s in cells:
        if deadline is not None and time.time() > deadline and not (out_root / f"{p}-{m}-s{s}" / "cell.json").is_file():
            log(f"table1: time budget used up before {p}-{m}-s{s}; the same command continues from there")
            finished = False
            break
        log(f"table1: {p} / {m} / seed {s}")
        t0 = time.perf_counter()
        try:
            rows += run_cell(p, m, s, scale, out_root, deadline, progress, log, device)
        except BudgetExhausted as exc:
            log(f"table1: time budget used up ({exc}); the same command continues from here")
            finished = False
            break
        except RunFolderError as exc:  # another process trains this cell: the others go on
            log(f"table1: {p}-{m}-s{s} skipped: {exc}")
            finished = False
            continue
        log(f"table1: {p}-{m}-s{s} finished ({time.perf_counter() - t0:.0f} s in this call)")
    if write:
        write_table(out_root, rows, scale)
        plot_curves(out_root, cells)
        log((out_root / "table1.md").read_text())
    return 0 if finished else 4


def parse_cells(spec: str) -> list[tuple[str, str, int]]:
    """``lyft2nus-dgbev-s0,nus2lyft-oracle-s1,...`` (the cell folders' names) as ``(pair, method, seed)``; a
    ``ValueError`` naming ``--cells`` and the bad entry otherwise."""
    cells = []
    for name in (n.strip() for n in str(spec).split(",")):
        if not name:
            continue
        parts = name.split("-")
        if len(parts) != 3 or parts[0] not in PAIRS or parts[1] not in ALL_METHODS or parts[2][:1] != "s" \
                or not parts[2][1:].isdigit():
            raise ValueError(f"--cells: {name!r} is not <pair>-<method>-s<seed> with a pair of {', '.join(PAIRS)} "
                             f"and a method of {', '.join(ALL_METHODS)}")
        cell = (parts[0], parts[1], int(parts[2][1:]))
        if cell in cells:
            raise ValueError(f"--cells: {name} is named twice")
        cells.append(cell)
    if not cells:
        raise ValueError(f"--cells must name at least one <pair>-<method>-s<seed> cell, got {spec!r}")
    return cells


def worker_shares(scale: str, cells: list[tuple[str, str, int]], workers: int) -> list[list[tuple[str, str, int]]]:
    """``cells`` split into ``workers`` disjoint shares for processes that run side by side into one ``--out``.
    The cells of one model (one :func:`training_key`) stay together in one share, one after another, so that the
    model trains once and the other cells evaluate it; models go, in the order of their first cell, to the share
    with the fewest models so far. Each share keeps the order of ``cells`` between models (a priority order)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    models: dict[str, list[tuple[str, str, int]]] = {}
    for c in cells:
        models.setdefault(training_key(scale_config(*c, scale)[0]), []).append(c)
    shares: list[list[tuple[str, str, int]]] = [[] for _ in range(workers)]
    load = [0] * workers
    for group in models.values():
        i = load.index(min(load))
        shares[i] += group
        load[i] += 1
    return shares


def prepare_data(scale: str, cells: list[tuple[str, str, int]], device: str | None = None, log=print) -> list[Path]:
    """Render (or find) every synthetic set that ``cells`` train or evaluate on, one after another, with the
    renderer the cells would use on ``device``; returns their folders. Processes that then run the cells side by
    side find the sets complete (two rendering one set at once would collide)."""
    import torch

    from .data_setup import data_root
    from .distributed import DistInfo
    from .trainer import resolve_device

    _check_cells(scale, cells, None, device)
    roots, seen = [], set()
    for c in cells:
        cfg = scale_config(*c, scale, device)[0]
        dev = resolve_device(cfg.train.device, DistInfo())
        d, rigs = cfg.data, cfg.resolve_rigs()
        for rig, given in ((rigs.source, d.source_root), (rigs.target, d.target_root)):
            name = rig.spec
            key = (name, given, d.synth_dir, d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene,
                   d.synth_scale, d.synth_seed, d.synth_device, dev.type)  # what data_root's folder depends on
            if key in seen:
                continue
            seen.add(key)
            t0 = time.perf_counter()
            root, _ = data_root(cfg, rig, torch.device(dev), log=log, progress=False)
            log(f"table1: {name} data ready in {time.perf_counter() - t0:.0f} s: {root}")
            if root not in roots:
                roots.append(root)
    return roots


def collect_table(scale: str, out_root: Path, log=print) -> int:
    """Write the table files from every finished cell (``<pair>-<method>-s<seed>/cell.json``) in ``out_root``;
    trains nothing. Each cell's configuration is checked against ``scale`` as a table run does."""
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    out_root = Path(out_root)
    order = {m: i for i, m in enumerate(ALL_METHODS)}
    cells = []
    for done in sorted(out_root.glob("*/cell.json")):
        parts = done.parent.name.split("-")
        if len(parts) != 3 or parts[0] not in PAIRS or parts[1] not in order or not parts[2][1:].isdigit() \
                or parts[2][0] != "s":
            log(f"table1: {done.parent} is not a <pair>-<method>-s<seed> cell folder; left out")
            continue
        cells.append((parts[0], parts[1], int(parts[2][1:])))
    if not cells:
        raise ValueError(f"{out_root} holds no finished cell (<pair>-<method>-s<seed>/cell.json)")
    cells.sort(key=lambda c: (PAIRS.index(c[0]), c[2], order[c[1]]))
    rows = []
    for p, m, s in cells:
        rows += run_cell(p, m, s, scale, out_root, None, False, log)
    write_table(out_root, rows, scale)
    plot_curves(out_root, cells)
    log((out_root / "table1.md").read_text())
    return 0


def main(args) -> int:
    try:
        pairs = [p.strip() for p in (args.pairs or "lyft2nus").split(",") if p.strip()]
        seeds = [int(s) for s in (args.seeds or "0").split(",") if s.strip()]
        methods = [m.strip() for m in (args.methods or ",".join(TABLE_METHODS)).split(",") if m.strip()]
    except ValueError as exc:
        print(f"error: --seeds must be comma-separated integers ({exc})", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/table1_{args.scale}")
    try:
        if args.collect:
            return collect_table(args.scale, out)
        return run_table(args.scale, pairs, seeds, methods, out, args.budget_s, progress=not args.no_progress,
                         device=getattr(args, "device", None))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _share_arg(text: str) -> tuple[int, int]:
    import argparse

    i, sep, n = text.partition("/")
    if not (sep and i.isdigit() and n.isdigit() and 0 <= int(i) < int(n)):
        raise argparse.ArgumentTypeError(f"must be I/N with 0 <= I < N (the I-th of N shares), got {text!r}")
    return int(i), int(n)


def _budget_arg(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}") from None
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v


def worker_main(argv=None) -> int:
    """``python -m dgbev_warp.training.table1``: an explicit list of cells, or one share of it, for processes that
    run side by side into one ``--out`` (``scripts/gpu.sh table1-cpu``); ``--prepare`` renders their data first,
    ``--collect`` writes the table afterwards. Exit status 0: done, 4: the budget ran out (the same command
    continues), 2: a bad argument."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m dgbev_warp.training.table1", description=worker_main.__doc__)
    p.add_argument("--scale", choices=SCALES, required=True, help="the cells' setting (tiny: for tests)")
    p.add_argument("--out", required=True, type=Path, help="the table folder the cells share")
    p.add_argument("--cells", help="comma-separated <pair>-<method>-s<seed> cells, in priority order")
    p.add_argument("--share", type=_share_arg, default=(0, 1), metavar="I/N",
                   help="run only the I-th of N shares of --cells (worker_shares: a model's cells in one share)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N (default: the scale's)")
    p.add_argument("--budget-s", type=_budget_arg, help="stop (checkpointed) after this many seconds")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--prepare", action="store_true", help="render the synthetic sets of --cells and stop")
    mode.add_argument("--collect", action="store_true", help="write the table files from every finished cell")
    p.add_argument("--progress", action="store_true", help="progress bars (default: a plain line per log step)")
    args = p.parse_args(argv)
    try:
        if args.collect:
            return collect_table(args.scale, args.out)
        if not args.cells:
            p.error("--cells is required (unless --collect)")
        cells = parse_cells(args.cells)
        if args.prepare:
            prepare_data(args.scale, cells, args.device)
            return 0
        i, n = args.share
        mine = worker_shares(args.scale, cells, n)[i]
        print(f"table1: share {i}/{n}: {', '.join(f'{c[0]}-{c[1]}-s{c[2]}' for c in mine) or '(none)'}", flush=True)
        if not mine:
            return 0
        return run_cells(args.scale, mine, args.out, args.budget_s, args.progress, device=args.device, write=False)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(worker_main())
