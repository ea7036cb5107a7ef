"""Command line of ``python train/run.py``: presets, overrides, train, evaluate on source and target, print Table 1."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..config import METHODS, PRESETS, apply_method, apply_override, get_preset, load_config


def _step_arg(text: str) -> int:
    """--stop-at: a step >= 1 (0 or less would write an untrained model's results)."""
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a step >= 1, got {v}")
    return v


def _seconds_arg(text: str) -> float:
    """--budget-s: a positive finite number of seconds (0 or NaN used to mean no budget at all)."""
    v = float(text)
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="train/run.py",
        description="Train a BEVDepth-style detector on a source camera rig and evaluate it on source and target "
                    "(DG-BEV, source-only or oracle). Without --data-root the synthetic multi-rig world is used.")
    p.add_argument("--cfg", default="lyft2nus", help=f"preset name ({', '.join(sorted(PRESETS))}) or a config file "
                                                     "(.json / .yaml) written by an earlier run")
    p.add_argument("--method", choices=METHODS, help="source_only | oracle (train on the target) | dgbev")
    p.add_argument("--data-root", help="source-domain data (nuScenes, Lyft or Waymo-v2 format)")
    p.add_argument("--target-root", help="target-domain data (nuScenes, Lyft or Waymo-v2 format)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--out", help="run folder (default runs/<cfg>-<method>-<time>)")
    p.add_argument("--resume", help="checkpoint to continue from, or 'auto' = <out>/checkpoints/last.pt")
    p.add_argument("--eval-only", metavar="CKPT", help="skip training; evaluate this checkpoint")
    p.add_argument("--stop-at", type=_step_arg, metavar="STEP", help="stop training at this step (checkpointed; "
                                                                 "--resume continues on the same schedule)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-eval", action="store_true", help="train (and checkpoint) only; skip the evaluation")
    p.add_argument("--table1", action="store_true",
                   help="run the paper's Table 1 (source-only, DG-BEV, Oracle per pair; dgbev_warp.training.table1)")
    p.add_argument("--scale", choices=("cpu", "gpu"), default="cpu", help="--table1: the CPU or the GPU setting")
    p.add_argument("--pairs", help="--table1: comma-separated pairs (lyft2nus,nus2lyft,nus2waymo,waymo2nus)")
    p.add_argument("--seeds", help="--table1: comma-separated training seeds (default 0)")
    p.add_argument("--methods", help="--table1: comma-separated methods (default oracle,source_only,dgbev)")
    p.add_argument("--collect", action="store_true", help="--table1: write the tables from every finished cell in "
                                                          "--out; train nothing")
    p.add_argument("--budget-s", type=_seconds_arg, help="--table1: stop (checkpointed) after this many seconds; the same "
                                                  "command continues")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.steps=100 (repeatable); bare KEY=VALUE "
                        "arguments work too")
    args, rest = p.parse_known_args(argv)
    for r in rest:
        if "=" in r and not r.startswith("-"):
            args.overrides.append(r)
        else:
            p.error(f"unrecognised argument {r!r}")
    return args


def build_config(args: argparse.Namespace):
    path = Path(args.cfg)
    cfg = load_config(path) if path.suffix in (".json", ".yaml", ".yml") and path.exists() else get_preset(args.cfg)
    if args.method:
        apply_method(cfg, args.method)
    if args.data_root:
        cfg.data.source_root = args.data_root
    if args.target_root:
        cfg.data.target_root = args.target_root
    if args.device:
        cfg.train.device = args.device
    for o in args.overrides:
        apply_override(cfg, o)
    return cfg.validate()


def main(argv=None) -> int:
    import torch

    from ..eval.metrics import format_table
    from .distributed import broadcast_object, cleanup, init_distributed
    from .trainer import NonFiniteLossError, Trainer

    args = parse_args(argv)
    if args.table1:
        from .table1 import main as table1_main

        return table1_main(args)
    try:
        cfg = build_config(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    dev_kind = "cuda" if (cfg.train.device.startswith("cuda") or
                          (cfg.train.device == "auto" and torch.cuda.is_available())) else "cpu"
    info = init_distributed(dev_kind)
    # rank 0 names the run folder (the default holds the time, which may differ by a second between ranks)
    out = Path(broadcast_object(args.out or f"runs/{cfg.name}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}", info))
    try:
        trainer = Trainer(cfg, out, info, progress=not args.no_progress)
        if args.eval_only:
            trainer.load_weights(Path(args.eval_only))
        else:
            if args.resume:
                ck = out / "checkpoints" / "last.pt" if args.resume == "auto" else Path(args.resume)
                trainer.resume(ck)
            trainer.train(progress=not args.no_progress, stop_at=args.stop_at)
        reports = {}
        domains = [cfg.data.source, cfg.data.target] if cfg.data.source != cfg.data.target else [cfg.data.source]
        for dom in ([] if args.no_eval else domains):
            reports[dom] = trainer.evaluate(dom)
    except NonFiniteLossError as exc:
        print(f"error: {exc}", file=sys.stderr)
        cleanup(info)
        return 3
    except (ValueError, OSError, KeyError) as exc:  # OSError: a full disk or read-only run folder, named by its file
        print(f"error: {exc}", file=sys.stderr)
        cleanup(info)
        return 2
    if info.is_main:
        metrics = {"config": cfg.name, "method": cfg.method, "source": cfg.data.source, "target": cfg.data.target,
                   "steps": trainer.step, "device": str(trainer.device), "world_size": info.world_size,
                   "train_throughput_samples_per_s": getattr(trainer, "throughput", None), "reports": reports,
                   "replica_state_sha256": getattr(trainer, "replica_hashes", None),
                   # how often each branch of DG-BEV's perspective augmentation was taken (this process)
                   "dpa_branches": trainer.dg.dpa.stats.as_dict() if trainer.dg.dpa is not None else None}
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
        title = f"{cfg.name}: train on {cfg.train_dataset} ({cfg.method}), {trainer.step} steps"
        from ..data.synth.rigs import rig_label

        table = format_table({f"{cfg.method} / {rig_label(dom)}" + (" (source)" if dom == cfg.data.source
                                                                    else " (target)"): r for dom, r in reports.items()})
        text = f"{title}\n{table}\n"
        if cfg.note:
            text += f"\nNote: {cfg.note}\n"
        (out / "results.txt").write_text(text)
        print(text)
        print(f"run folder: {out}")
    cleanup(info)
    return 0
