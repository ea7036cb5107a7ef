"""``python -m dgbev_warp.eval CKPT --rig RIG [--samples N]``: how does a trained model do on this rig?

Reads the training checkpoint ``CKPT`` (its config comes with it), renders the synthetic world for ``RIG`` (a
built-in rig or a rig file, ``docs/rigs.md``) with the checkpoint's world settings if that set does not exist yet
(the same set a training run with ``data.target=RIG`` uses), evaluates the validation split at the rig's own input
geometry and prints the table training prints, then the per-camera numbers (:mod:`dgbev_warp.eval.per_camera`).
The run folder (``--out``) receives ``config.json``, ``metrics.json`` (strict JSON: NaN is written as null),
``results.txt`` and ``predictions/<rig name>.pt``; an ``--out`` that holds a run (a training's or an earlier
evaluation's) is left as it is and the evaluation goes into a new subfolder ``eval-<rig>-<time>`` of it, while this
process holds the run's lock (a live trainer of that folder refuses the evaluation).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dgbev_warp.eval", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path, help="a checkpoint written by train/run.py (checkpoints/*.pt)")
    p.add_argument("--rig", required=True, help="a built-in rig (nuscenes, lyft, waymo) or a rig file (.yaml/.json)")
    p.add_argument("--samples", type=int, default=None, help="evaluate this many validation samples of the rig: "
                   "its validation world gets more scenes when the checkpoint's world settings hold fewer "
                   "(default: the checkpoint's data.max_val_samples of its world)")
    p.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N (default: the checkpoint's)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/eval-<rig>-<time>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field of the checkpoint's config (e.g. data.synth_dir=DIR); repeatable")
    return p


def eval_config(ck: dict, path: Path, rig: str, samples: int | None, device: str | None, overrides=()):
    """The config that evaluates checkpoint ``ck`` on ``rig``, and the method it was trained with.

    The training rig stays the checkpoint's (it fixes the input size, IDD bins and DIFL head the model was built
    with): ``data.source`` becomes the rig trained on and ``data.target`` the rig evaluated; an Oracle model (trained
    on its target, every DG-BEV part off) is evaluated as the source-only model of its training rig, which it is."""
    from ..config import apply_method, apply_override, from_dict

    saved = ck.get("config") if isinstance(ck, dict) else None
    if not isinstance(saved, dict):
        raise ValueError(f"checkpoint {path} holds no config: python -m dgbev_warp.eval needs a checkpoint written "
                         f"by train/run.py (checkpoints/*.pt)")
    cfg = from_dict(saved, stored=True)
    method = cfg.method
    train_rig = cfg.train_dataset
    if method == "oracle":
        apply_method(cfg, "source_only")
    cfg.data.source, cfg.data.target = train_rig, rig
    cfg.data.source_root = cfg.data.target_root = None
    if samples is not None:
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"--samples must be an int >= 1, got {samples!r}")
        cfg.data.max_val_samples = samples
        # the rig's validation world is rendered with the checkpoint's world settings; one too small for the
        # samples asked gets more validation scenes (they follow the training scenes, so none is a training scene)
        per_scene = cfg.data.synth_samples_per_scene
        cfg.data.synth_val_scenes = max(cfg.data.synth_val_scenes, -(-samples // per_scene))
    if device is not None:
        cfg.train.device = device
    for o in overrides:
        apply_override(cfg, o)
    cfg.validate()
    from ..training.trainer import check_eval

    check_eval(saved, cfg, path)  # --set of the grid, depth bins or widths: refused like --eval-only does
    return cfg, method


def main(argv=None) -> int:
    from ..config import save_config
    from ..data.formats.classes import CLASS_MAPS
    from ..pipeline.detector import WeightsMismatch, build_detector, load_weights
    from ..pipeline.evaluate import evaluate
    from ..training.checkpoint import load_checkpoint
    from ..training.data_setup import build_domain
    from ..training.distributed import DistInfo
    from ..training.exports import strict_json, write_predictions
    from ..training.run_folder import RunFolderError, evaluation_folder, release_lock
    from ..training.trainer import resolve_device
    from ..viz.io import load_predictions
    from .per_camera import per_camera_reports

    a = build_parser().parse_args(argv)
    locks, out, created = [], a.out, False
    try:
        ck = load_checkpoint(a.checkpoint, map_location="cpu")
        cfg, method = eval_config(ck, a.checkpoint, a.rig, a.samples, a.device, a.overrides)
        rigs = cfg.resolve_rigs()
        label, train_label = rigs.target.name, rigs.source.name
        asked = a.out or Path(f"runs/eval-{label}-{time.strftime('%Y%m%d-%H%M%S')}")
        existed = asked.exists()
        out, locks = evaluation_folder(asked, f"eval-{label}")
        created = out != asked or not existed
        if out != asked:
            print(f"--out {asked} holds a run, left as it is; this evaluation writes into {out}")
        state = ck["model"]
        if not isinstance(state, dict):
            raise ValueError(f"checkpoint {a.checkpoint} holds no model state dict (found a {type(state).__name__})")
        device = resolve_device(cfg.train.device, DistInfo())
        # the training domain's class names and velocity flag, without its images: the model's head has one output
        # channel group per class (the readers' default vehicle class map) and a velocity branch or not
        class_names = list(CLASS_MAPS["vehicle"][rigs.source.format].classes)
        with_vel = any(".vel." in k for k in state)
        try:
            det = load_weights(build_detector(cfg, class_names, with_vel, rigs.source, device), state)
        except WeightsMismatch as exc:
            raise ValueError(f"checkpoint {a.checkpoint}: {exc}") from None
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.json")
        domain = build_domain(cfg, rigs.target, "val", device, progress=not a.no_progress)
        amp = device.type == "cuda" and cfg.train.amp == "bf16"
        report, preds = evaluate(det.model, domain, cfg, det.hooks, device,
                                 autocast=lambda: torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp))
        write_predictions(out, domain, preds, bool(det.model.dims.with_velocity))
        saved = load_predictions(out / "predictions" / f"{label}.pt")
        cams = per_camera_reports(saved["predictions"], saved["ground_truth"], saved["samples_meta"],
                                  saved["class_names"])
        steps = int(ck.get("step", 0))
        text, metrics = _results(a, cfg, method, steps, label, train_label, report, cams, device)
        _write(out / "metrics.json", strict_json(metrics, indent=2))  # NaN -> null: any JSON parser reads it
        _write(out / "results.txt", text)
    except (ValueError, FileNotFoundError, KeyError, RunFolderError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only or full run folder
        print(f"error: the evaluation could not write its run folder {out}: {exc}", file=sys.stderr)
        return 2
    finally:
        for lock in locks:
            release_lock(lock)
        if created and out.is_dir() and not any(out.iterdir()):  # a folder this command made and left empty
            out.rmdir()
    print(text)
    print(f"run folder: {out}")
    return 0


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise OSError(exc.errno, f"{path} could not be written ({exc.strerror or exc})") from None


def _results(a, cfg, method, steps, label, train_label, report, cams, device) -> tuple[str, dict]:
    """The text of ``results.txt`` and the content of ``metrics.json``."""
    from .metrics import format_table

    role = "source" if cfg.data.target == cfg.data.source or label == train_label else "target"
    title = (f"{a.checkpoint}: trained on {train_label} ({method}), {steps} steps; evaluated on {label}, "
             f"{report['num_samples']} samples at input {report['input_size'][1]}x{report['input_size'][0]}")
    table = format_table({f"{method} / {label} ({role})": report})
    cam_table = format_table({f"camera {n} ({r['num_gt']} GT)": r for n, r in cams.items()})
    text = f"{title}\n{table}\n\nPer camera (boxes whose centre projects into the camera's image):\n{cam_table}\n"
    metrics = {"checkpoint": str(a.checkpoint), "method": method, "trained_on": train_label, "rig": label,
               "rig_spec": cfg.data.target, "steps": steps, "device": str(device), "report": report,
               "per_camera": cams}
    return text, metrics
