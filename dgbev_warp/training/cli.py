"""Command line of ``python train/run.py``: presets, overrides, train, evaluate on source and target, print Table 1."""
from __future__ import annotations

import argparse
import functools
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..config import METHODS, PRESETS, apply_method, apply_override, from_dict, get_preset, load_config
from .run_folder import RunFolderError, acquire_lock, check_name, clear_run, evaluation_folder, holds_run, \
    release_lock


def _step_arg(text: str) -> int:
    """--stop-at: a step >= 1 (0 or less would write an untrained model's results)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a step >= 1 (an integer), got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a step >= 1, got {v}")
    return v


def _seconds_arg(text: str) -> float:
    """--budget-s: a positive finite number of seconds (0 or NaN would mean no budget at all)."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return v


def _text_arg(text: str) -> str:
    """A path, name or device: not empty (an empty value, e.g. an unset shell variable, is not the option left
    out)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must not be empty, got {text!r} (leave the option out for its default)")
    return text


def _list_arg(integers: bool = False):
    """--pairs / --methods / --seeds: comma-separated entries, at least one, none twice (``integers``: each an
    integer). Returns the text as given."""
    def parse(text: str) -> str:
        _text_arg(text)
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"no entries in {text!r} (comma-separated)")
        if integers:
            try:
                items = [str(int(t)) for t in items]
            except ValueError:
                raise argparse.ArgumentTypeError(f"must be comma-separated integers, got {text!r}") from None
        twice = sorted({t for t in items if items.count(t) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"lists {', '.join(repr(t) for t in twice)} twice in {text!r}; give each "
                                             "entry once")
        return text

    return parse


# the options of a single run and of --table1: each is refused in the other mode (where nothing reads it).
# --out, --device and --no-progress apply to both.
RUN_ONLY = ("--cfg", "--method", "--data-root", "--target-root", "--resume", "--eval-only", "--overwrite",
            "--stop-at", "--no-eval", "--set")
TABLE1_ONLY = ("--scale", "--pairs", "--seeds", "--methods", "--collect", "--budget-s")


def check_mode(args: argparse.Namespace) -> None:
    """A ``ValueError`` naming the options of ``args`` that its mode (``--table1`` or a single run) does not read."""
    def given(flag: str) -> bool:
        v = getattr(args, flag[2:].replace("-", "_") if flag != "--set" else "overrides")
        return v not in (None, False, [])

    if args.table1:
        bad = [f for f in RUN_ONLY if given(f)]
        if bad:
            raise ValueError(f"{', '.join(bad)} {'does' if len(bad) == 1 else 'do'} not apply to --table1 (its cells "
                             f"are the table1_<scale>_<pair> presets; --out, --device and --no-progress apply)")
    else:
        bad = [f for f in TABLE1_ONLY if given(f)]
        if bad:
            raise ValueError(f"{', '.join(bad)} only {'applies' if len(bad) == 1 else 'apply'} with --table1")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="train/run.py",
        description="Train a BEVDepth-style detector on a source camera rig and evaluate it on source and target "
                    "(DG-BEV, source-only or oracle). Without --data-root the synthetic multi-rig world is used.")
    p.add_argument("--cfg", type=_text_arg,
                   help=f"preset name ({', '.join(sorted(PRESETS))}) or a config file (.json / .yaml) written by an "
                        "earlier run. Default: with --resume / --eval-only the checkpoint's own config, else lyft2nus")
    p.add_argument("--method", choices=METHODS, help="source_only | oracle (train on the target) | camconvs | dgbev")
    p.add_argument("--data-root", type=_text_arg, help="source-domain data (nuScenes, Lyft or Waymo-v2 format)")
    p.add_argument("--target-root", type=_text_arg, help="target-domain data (nuScenes, Lyft or Waymo-v2 format)")
    p.add_argument("--device", type=_text_arg, help="auto | cpu | cuda | cuda:N")
    p.add_argument("--out", type=_text_arg, help="run folder (default runs/<cfg>-<method>-<time>)")
    p.add_argument("--resume", type=_text_arg, help="checkpoint to continue from, or 'auto' = "
                                                    "<out>/checkpoints/last.pt (a new run when there is none)")
    p.add_argument("--eval-only", metavar="CKPT", type=_text_arg,
                   help="skip training; evaluate this checkpoint (into a run folder: its config.json stays, the "
                        "evaluation's is eval_config.json)")
    p.add_argument("--overwrite", action="store_true", help="replace the run an existing --out holds (without it, "
                                                            "such a folder is refused unless --resume continues it)")
    p.add_argument("--stop-at", type=_step_arg, metavar="STEP", help="stop training at this step (checkpointed; "
                                                                 "--resume continues on the same schedule)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-eval", action="store_true", help="train (and checkpoint) only; skip the evaluation")
    p.add_argument("--table1", action="store_true",
                   help="run the paper's Table 1 (source-only, DG-BEV, Oracle per pair; dgbev_warp.training.table1)")
    p.add_argument("--scale", choices=("cpu", "gpu"), help="--table1: the CPU or the GPU setting (default cpu)")
    p.add_argument("--pairs", type=_list_arg(),
                   help="--table1: comma-separated pairs (lyft2nus,nus2lyft,nus2waymo,waymo2nus)")
    p.add_argument("--seeds", type=_list_arg(integers=True), help="--table1: comma-separated training seeds (default 0)")
    p.add_argument("--methods", type=_list_arg(),
                   help="--table1: comma-separated methods (default oracle,source_only,camconvs,dgbev)")
    p.add_argument("--collect", action="store_true", help="--table1: write the tables from every finished cell in "
                                                          "--out; train nothing")
    p.add_argument("--budget-s", type=_seconds_arg, help="--table1: stop (checkpointed) after this many seconds; the "
                                                         "same command continues")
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


DEFAULT_PRESET = "lyft2nus"


def base_config(spec: str):
    """``--cfg``: a config file (a path ending in .json / .yaml / .yml, or naming a folder) or a preset name."""
    path = Path(spec)
    if path.suffix in (".json", ".yaml", ".yml") or "/" in spec or "\\" in spec:
        if path.is_dir():
            raise ValueError(f"--cfg {spec} is a folder, not a config file (a run folder's config is "
                             f"{path / 'config.json'})")
        if not path.is_file():
            raise FileNotFoundError(f"--cfg {spec}: config file {path} does not exist"
                                    + (" (it is not a preset name either)" if spec not in PRESETS else ""))
        return load_config(path)
    return get_preset(spec)


def build_config(args: argparse.Namespace, saved: dict | None = None):
    """The run's config: ``--cfg`` (else the checkpoint's config ``saved``, else the default preset), then
    ``--method``, ``--data-root``, ``--target-root``, ``--device`` and the ``--set`` overrides, validated."""
    if args.cfg:
        cfg = base_config(args.cfg)
    elif saved is not None:
        try:
            cfg = from_dict(saved, stored=True)
        except ValueError as exc:
            raise ValueError(f"the checkpoint's config cannot be used ({exc}); give --cfg") from None
    else:
        cfg = get_preset(DEFAULT_PRESET)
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
    keys = {o.split("=", 1)[0].strip(): o.split("=", 1)[1].strip() for o in args.overrides}
    for flag, value, key in (("--method", args.method, "method"), ("--data-root", args.data_root, "data.source_root"),
                             ("--target-root", args.target_root, "data.target_root"),
                             ("--device", args.device, "train.device")):
        if value and key in keys and functools.reduce(getattr, key.split("."), cfg) != value:
            raise ValueError(f"{flag} {value} and --set {key}={keys[key]} disagree; give one of them")
    _check_switched_off(cfg, keys)
    check_name(cfg.name)
    return cfg.validate()


# settings of a DG component that the run reads with the component off too (the per-camera reports group the
# cameras by the DIFL thresholds)
USED_WHEN_OFF = ("difl.thresholds", "difl.uniform")


def _check_switched_off(cfg, keys) -> None:
    """A ``ValueError`` for an override (of ``keys``) of a setting of IDD, DPA or DIFL that ``cfg`` switches off:
    that component is not built, so the value would change nothing."""
    for key in keys:
        section, _, name = key.partition(".")
        if section in ("idd", "dpa", "difl") and name != "enabled" and key not in USED_WHEN_OFF \
                and not getattr(cfg, section).enabled:
            raise ValueError(f"--set {key}: {section}.enabled is false in this run (method {cfg.method}), so {key} "
                             f"would change nothing; switch it on with --set {section}.enabled=true, or leave "
                             f"{key} out")


@dataclass
class RunPlan:
    """What ``train/run.py`` does, decided before any data, model or run-folder file exists."""
    cfg: object  # ExperimentConfig
    mode: str  # "train" | "resume" | "eval"
    checkpoint: Path | None = None
    content: dict | None = None  # the loaded checkpoint
    note: str = ""  # printed before the run starts


def plan_run(args: argparse.Namespace, out: Path | None) -> RunPlan:
    """Read the checkpoint of ``--resume`` / ``--eval-only`` first and build the config from it (unless ``--cfg``),
    then check what can be checked without data: the resume rule (:func:`~dgbev_warp.training.trainer.check_resume`;
    the global batch with the checkpoint's process count, Trainer.resume checks it again with this run's), the
    evaluation's network
    (:func:`~dgbev_warp.training.trainer.check_eval`). ``out``: the ``--out`` folder (``--resume auto`` reads its
    ``checkpoints/last.pt``; none there: a new run). Errors are ``ValueError`` / ``FileNotFoundError``."""
    from .checkpoint import load_checkpoint
    from .trainer import check_eval

    if args.eval_only and args.resume:
        raise ValueError("--eval-only and --resume exclude each other: --eval-only evaluates a checkpoint, --resume "
                         "continues training it")
    mode, ck_path, note = "train", None, ""
    if args.eval_only:
        mode, ck_path = "eval", Path(args.eval_only)
    elif args.resume:
        if args.resume == "auto":
            if out is None:
                raise ValueError("--resume auto continues the run in --out: give --out (or a checkpoint path)")
            ck_path = out / "checkpoints" / "last.pt"
            if ck_path.is_file():
                mode = "resume"
            else:
                note = f"--resume auto: no checkpoint {ck_path} yet, starting a new run"
                ck_path = None
        else:
            mode, ck_path = "resume", Path(args.resume)
    content = saved = None
    if ck_path is not None:
        content = load_checkpoint(ck_path, map_location="cpu")
        trainer_ck = isinstance(content, dict) and "model" in content
        saved = content.get("config") if trainer_ck and isinstance(content.get("config"), dict) else None
        if saved is None and not args.cfg:
            what = "--resume" if mode == "resume" else "--eval-only"
            raise ValueError(f"{what}: checkpoint {ck_path} holds no config (its 'config' entry is missing): "
                             + ("it is not resumed under any config" if mode == "resume" else
                                "give --cfg with the config it was trained with"))
    cfg = build_config(args, saved)
    if mode == "resume":
        _check_resume_config(content, cfg, ck_path, out)
    elif mode == "eval":
        check_eval(saved, cfg, ck_path)
    check_paths(cfg, evaluates=mode == "eval" or not args.no_eval)
    return RunPlan(cfg, mode, ck_path, content, note)


def check_paths(cfg, evaluates: bool = True) -> None:
    """The files a run reads that the config names, checked before any data is read or rendered: the data roots of
    the domains it reads (the training domain's, and with ``evaluates`` the evaluated domains') and the backbone
    weights. A ``FileNotFoundError`` names the key."""
    d = cfg.data
    domains = [cfg.train_dataset] + ([d.source, d.target] if evaluates else [])
    for spec in dict.fromkeys(domains):
        key, flag = ("source_root", "--data-root") if spec == d.source else ("target_root", "--target-root")
        root = getattr(d, key)
        if root is not None and not Path(root).exists():
            raise FileNotFoundError(f"data.{key} ({flag}) {root} does not exist: the {spec} data is read from there")
    w = cfg.model.backbone_weights
    if w is not None and not Path(w).is_file():
        what = "is a folder, not a file" if Path(w).is_dir() else "does not exist"
        raise FileNotFoundError(f"model.backbone_weights {w} {what}: the backbone is initialised from it")


def _check_resume_config(ck, cfg, path: Path, out) -> None:
    """:func:`~dgbev_warp.training.trainer.check_resume` with the checkpoint's own global batch (the process count
    is not known yet; Trainer.resume checks it)."""
    from .trainer import check_resume

    g = ck.get("global_batch") if isinstance(ck, dict) else None
    if isinstance(g, int) and g % cfg.train.batch_size == 0:
        world = g // cfg.train.batch_size
    else:
        world = 1
    check_resume(ck, cfg, world, path, out)


def check_out(plan: RunPlan, out: Path, overwrite: bool) -> bool:
    """May this command write run folder ``out``? A folder that holds a run (:func:`holds_run`) is refused for a
    new run unless ``overwrite``; ``--resume`` may write into it only to continue a checkpoint of that folder (or
    with ``overwrite``). ``--eval-only`` always may: into a folder that holds a run it writes a new subfolder
    (:func:`~dgbev_warp.training.run_folder.evaluation_folder`). Returns whether the old run's outputs are to be
    removed first."""
    have = holds_run(out)
    if not have or plan.mode == "eval":
        return False
    if plan.mode == "resume":
        inside = plan.checkpoint.resolve().parent == (out / "checkpoints").resolve()
        if inside:
            return False
    if overwrite:
        return True
    if plan.mode == "train" and plan.note:  # --resume auto found no checkpoint there
        raise RunFolderError(f"run folder {out} holds a run ({', '.join(have)}) but no checkpoints/last.pt to "
                             f"resume from: replace that run with --overwrite, or use another --out")
    what = "continue it with --resume auto, " if plan.mode == "train" else ""
    raise RunFolderError(f"run folder {out} already holds a run ({', '.join(have)}); {what}evaluate it with "
                         f"--eval-only {out / 'checkpoints' / 'last.pt'}, use another --out, or replace that run "
                         f"with --overwrite")


def main(argv=None) -> int:
    import torch

    from ..eval.metrics import format_table
    from .distributed import barrier, broadcast_object, cleanup, init_distributed
    from .exports import strict_json
    from .trainer import NonFiniteLossError, Trainer

    args = parse_args(argv)
    try:
        check_mode(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.table1:
        from .table1 import main as table1_main

        args.scale = args.scale or "cpu"
        return table1_main(args)
    try:
        plan = plan_run(args, Path(args.out) if args.out else None)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = plan.cfg
    dev_kind = "cuda" if (cfg.train.device.startswith("cuda") or
                          (cfg.train.device == "auto" and torch.cuda.is_available())) else "cpu"
    info = init_distributed(dev_kind)
    # rank 0 names the run folder (the default holds the time, which may differ by a second between ranks)
    out = Path(broadcast_object(args.out or f"runs/{cfg.name}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}", info))
    try:
        clear = check_out(plan, out, args.overwrite)  # every rank checks before rank 0 changes anything
    except RunFolderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        cleanup(info)
        return 2
    lock, created, refused, held = None, not out.exists(), None, []
    if info.is_main:
        try:
            if plan.mode == "eval":  # never over a run's files: a run folder gets a new evaluation subfolder
                asked = out
                out, held = evaluation_folder(out)
                lock = held.pop()
                if out != asked:
                    created = True  # the new subfolder
                    print(f"--out {asked} holds a run, left as it is; this evaluation writes into {out}")
            else:
                lock = acquire_lock(out)
        except RunFolderError as exc:
            refused = str(exc)
    refused, out = broadcast_object((refused, str(out)), info)  # every rank stops when rank 0 could not take it
    out = Path(out)
    if refused is not None:
        print(f"error: {refused}", file=sys.stderr)
        _release(None, out, created)
        cleanup(info)
        return 2
    try:
        if info.is_main:
            if clear:
                print(f"--overwrite: removed the earlier run's {', '.join(clear_run(out))} from {out}")
            if plan.note:
                print(plan.note)
        trainer = Trainer(cfg, out, info, progress=not args.no_progress)
        domains = [cfg.data.source, cfg.data.target] if cfg.data.source != cfg.data.target else [cfg.data.source]
        if plan.mode == "eval":
            trainer.load_weights(plan.checkpoint, ck=plan.content)
        else:
            if plan.mode == "resume":
                trainer.resume(plan.checkpoint, ck=plan.content)
            plan.content = None  # (not kept in memory while training)
            if not args.no_eval:
                trainer.prepare_evaluation(domains)  # an empty validation split stops the run before it trains
            trainer.train(progress=not args.no_progress, stop_at=args.stop_at)
        reports = {}
        for dom in ([] if args.no_eval else domains):
            reports[dom] = trainer.evaluate(dom)
    except NonFiniteLossError as exc:
        print(f"error: {exc}", file=sys.stderr)
        _release(lock, out, created, held)
        cleanup(info)
        return 3
    except (ValueError, OSError, KeyError) as exc:  # OSError: a full disk or read-only run folder, named by its file
        print(f"error: {exc}", file=sys.stderr)
        _release(lock, out, created, held)
        cleanup(info)
        return 2
    if info.is_main:
        metrics = {"config": cfg.name, "method": cfg.method, "source": cfg.data.source, "target": cfg.data.target,
                   "steps": trainer.step, "device": str(trainer.device), "world_size": info.world_size,
                   "train_throughput_samples_per_s": getattr(trainer, "throughput", None), "reports": reports,
                   "replica_state_sha256": getattr(trainer, "replica_hashes", None),
                   # how often each branch of DG-BEV's perspective augmentation was taken (this process)
                   "dpa_branches": trainer.dg.dpa.stats.as_dict() if trainer.dg.dpa is not None else None}
        (out / "metrics.json").write_text(strict_json(metrics, indent=2))  # NaN -> null: any JSON parser reads it
        title = f"{cfg.name}: train on {cfg.train_dataset} ({cfg.method}), {trainer.step} steps"
        table = format_table({f"{cfg.method} / {trainer.rig_of(dom).name}" + (" (source)" if dom == cfg.data.source
                                                                    else " (target)"): r for dom, r in reports.items()})
        text = f"{title}\n{table}\n"
        if cfg.note:
            text += f"\nNote: {cfg.note}\n"
        (out / "results.txt").write_text(text)
        print(text)
        print(f"run folder: {out}")
    # every rank past its last collective and rank 0 done writing before any rank tears its process group down (a
    # rank that exits while another still holds the group can abort in gloo's teardown)
    barrier(info)
    _release(lock, out, created, held)
    cleanup(info)
    return 0


def _release(lock, out: Path, created: bool, held=()) -> None:
    """Release the run folder's lock (and ``held``: the lock of the run folder an evaluation subfolder is in); a
    folder this command created and left empty is removed again."""
    for other in held:
        release_lock(other)
    if lock is None:
        return
    release_lock(lock)
    if created and out.is_dir() and not any(out.iterdir()):
        out.rmdir()
