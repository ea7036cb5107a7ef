"""Running one Table 1 cell: train (or reuse the model of an equal finished cell), evaluate on source and target
with the target's NDS* along training, and keep the cell's state so that a stopped cell continues where it stopped."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..config import ExperimentConfig, to_dict
from .checkpoint import load_checkpoint, load_training_checkpoint
from .run_folder import acquire_lock, release_lock
from .table1_matrix import TRAIN_SPLIT_SAMPLES, _commit, _device_label, _row, experiment, scale_config, training_key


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


def check_curve(curve, path: Path) -> None:
    """A learning curve as a cell's files hold it: a list of ``{step, target_nds_star, ...}`` points; ``ValueError``
    naming the file otherwise."""
    if not isinstance(curve, list) or not all(isinstance(c, dict) and isinstance(c.get("step"), int)
                                              and _is_num(c.get("target_nds_star")) for c in curve):
        raise ValueError(f"{path}: curve must be a list of {{step, target_nds_star, ...}} points, got {curve!r:.80}")


def _check_state(state: dict, path: Path) -> None:
    """``cell_state.json`` of an unfinished cell: ``wall_s``, the ``curve`` points, the ``labels`` histogram and the
    ``step`` they count up to; ``ValueError`` naming the file and the key otherwise."""
    if not (_is_num(state.get("wall_s")) and np.isfinite(state["wall_s"]) and state["wall_s"] >= 0):
        raise ValueError(f"{path}: wall_s must be a finite number >= 0, got {state.get('wall_s')!r}")
    check_curve(state.get("curve"), path)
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
