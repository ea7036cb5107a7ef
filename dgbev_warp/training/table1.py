"""The paper's Table 1 on the synthetic cross-rig benchmark: source-only, DG-BEV and Oracle per source → target pair,
each evaluated on source and target, with the target's NDS* along training, the depth error by distance band and the
pseudo-domain label histogram of each run.

``python train/run.py --table1 --scale cpu|gpu [--pairs lyft2nus,...] [--seeds 0,1] [--methods ...] [--out DIR]
[--budget-s S]`` writes ``table1.json`` (``{"rows": [...]}``, one row per (pair, method, seed, domain)), ``table1.md``
and ``table1_curves.png`` into ``--out``. Each (pair, method, seed) cell trains in its own run folder with
checkpoints; a stopped table run continues where it stopped (a finished cell is never re-run, an unfinished one
resumes from its last checkpoint). A cell whose model another finished cell of ``--out`` already trained (same
:func:`training_key`) evaluates that model instead of training it again. ``--collect`` trains nothing: it writes the
same files from every finished cell in ``--out``, so that cells run by separate commands (other pairs, seeds or
methods) end up in one table.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ExperimentConfig, apply_method, from_dict, get_preset, save_config, to_dict

PAIRS = ("lyft2nus", "nus2lyft", "nus2waymo", "waymo2nus")
TABLE_METHODS = ("oracle", "source_only", "dgbev")
# The paper's Table 2 steps (none = source_only, then IDD, + DPA, + DIFL = dgbev) and DPA's closed form
# (docs/method.md): (IDD, DPA, DIFL, DPA mode) on the source, as "dgbev" runs with components switched
ABLATION_METHODS = {"idd": (True, False, False, "points"), "idd_dpa": (True, True, False, "points"),
                    "dgbev_closed_form": (True, True, True, "closed_form")}
ALL_METHODS = TABLE_METHODS + tuple(ABLATION_METHODS)
SCALES = ("cpu", "gpu", "tiny")  # tiny: a seconds-long setting for tests of the runner itself


@dataclass(frozen=True)
class Schedule:
    curve_every: int  # steps between target evaluations for the learning curve
    curve_samples: int  # target validation samples of a curve point (the final evaluation uses all of them)


def scale_config(pair: str, method: str, seed: int, scale: str) -> tuple[ExperimentConfig, Schedule]:
    """The experiment of one table cell at ``scale``; ``docs/results.md`` says why each knob is where it is."""
    if pair not in PAIRS:
        raise ValueError(f"--pairs: unknown pair {pair!r}; expected some of {', '.join(PAIRS)}")
    if method not in ALL_METHODS:
        raise ValueError(f"--methods: unknown method {method!r}; expected some of {', '.join(ALL_METHODS)}")
    if scale not in SCALES:
        raise ValueError(f"--scale must be one of {SCALES}, got {scale!r}")
    cfg = apply_method(get_preset(pair), "dgbev" if method in ABLATION_METHODS else method)
    if method in ABLATION_METHODS:
        cfg.idd.enabled, cfg.dpa.enabled, cfg.difl.enabled, cfg.dpa.mode = ABLATION_METHODS[method]
    cfg.name = f"table1_{scale}_{pair}"
    cfg.train.seed = int(seed)
    d, m, t = cfg.data, cfg.model, cfg.train
    if scale == "cpu":
        # 2 CPU cores, <= 30 min a cell (docs/results.md): half the paper's input size, a ResNet-18 of a quarter
        # width, half-width neck, DepthNet and BEV encoder, 1.6 m BEV cells, 700 steps of batch 4
        d.synth_scenes, d.synth_val_scenes, d.synth_samples_per_scene, d.synth_scale = 24, 4, 8, 0.25
        d.input_scale = 0.5
        d.max_val_samples = 32
        m.backbone, m.backbone_width, m.context_channels = "resnet18", 16, 32
        m.neck_channels = m.depthnet_channels = m.bev_channels = 128
        m.bev_neck_channels = m.head_channels = 64
        m.grid_xbound = m.grid_ybound = (-51.2, 51.2, 1.6)
        t.steps, t.batch_size, t.warmup_steps, t.ckpt_every, t.log_every = 700, 4, 50, 50, 25
        t.lr, t.lr_reference_batch = 1e-3, 4
        t.amp = "none"
        t.device = "cpu"
        sched = Schedule(curve_every=175, curve_samples=16)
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
    return cfg.validate(), sched


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _row(pair, method, seed, domain, report, steps, wall_s, device, commit) -> dict:
    return {"pair": pair, "method": method, "seed": int(seed), "domain": domain, "map": report["mAP"],
            "mate": report["mATE"], "mase": report["mASE"], "maoe": report["mAOE"], "nds_star": report["NDS_star"],
            "steps": int(steps), "wall_s": float(wall_s), "device": device, "commit": commit,
            "depth_abs_rel": report.get("depth_abs_rel"), "input_size": report.get("input_size"),
            "heading": report.get("heading")}


def training_key(config: ExperimentConfig | dict) -> str:
    """What a cell's training depends on: its config (an ``ExperimentConfig`` or its stored dict) without the names
    of the evaluated domains, with the one dataset it trains on. Two cells with one key train the same model (the
    Oracle of A→B is the source-only model of B→A; DG-BEV of A→B and of A→C are one model), so a table trains each
    model once."""
    # a stored dict through from_dict: keys added to the config since the cell was written take their defaults
    d = json.loads(json.dumps(to_dict(config if isinstance(config, ExperimentConfig) else from_dict(config))))
    oracle = d.pop("method") == "oracle"
    d.pop("name")
    data = d["data"]
    d["train_dataset"] = data["target"] if oracle else data["source"]
    d["train_root"] = data["target_root"] if oracle else data["source_root"]
    for k in ("source", "target", "source_root", "target_root"):
        data.pop(k)
    return json.dumps(d, sort_keys=True)


def _stored(config) -> dict | None:
    """A cell's stored config as :func:`to_dict` gives it today (keys added since then at their defaults)."""
    try:
        return json.loads(json.dumps(to_dict(from_dict(config))))
    except (ValueError, TypeError):
        return config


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


class BudgetExhausted(Exception):
    """The table run's time budget ran out; the cell was checkpointed and resumes on the next call."""


def run_cell(pair: str, method: str, seed: int, scale: str, out_root: Path, deadline: float | None,
             progress: bool = False, log=print) -> list[dict]:
    """Train and evaluate one cell (resuming a stopped one); returns its rows (source and target)."""
    import torch

    from .trainer import Trainer

    cell_dir = out_root / f"{pair}-{method}-s{seed}"
    done = cell_dir / "cell.json"
    cfg, sched = scale_config(pair, method, seed, scale)
    if done.is_file():
        cell = json.loads(done.read_text())
        if _stored(cell.get("config")) != json.loads(json.dumps(to_dict(cfg))):
            raise ValueError(f"{done} holds a cell trained with another configuration than --scale {scale} gives "
                             "now; use another --out")
        if _heading_from_predictions(cell_dir, cell):
            done.write_text(json.dumps(cell, indent=1, default=float))
        return cell["rows"]
    if scale == "cpu":
        torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    state_path = cell_dir / "cell_state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"wall_s": 0.0, "curve": [],
                                                                               "labels": None}
    trainer = Trainer(cfg, cell_dir, log=log, progress=progress)
    last = cell_dir / "checkpoints" / "last.pt"
    donor = None if last.is_file() else _donor(out_root, cfg, cell_dir)
    if donor is not None:  # another cell trained this model: evaluate it on this cell's domains
        trainer.load_weights(donor / "checkpoints" / "last.pt")
        if trainer.step != cfg.train.steps:
            raise ValueError(f"{donor}/checkpoints/last.pt is at step {trainer.step}, not {cfg.train.steps}")
        given = json.loads((donor / "cell.json").read_text())
        state = {"wall_s": float(given["rows"][0]["wall_s"]), "curve": [],
                 "labels": given["pseudo_domain_histogram"]}
        log(f"table1: {cell_dir.name} trains the model {donor.name} trained; evaluating that model")
    elif last.is_file():
        trainer.resume(last)
    src, tgt = cfg.data.source, cfg.data.target
    label_hist = np.asarray(state["labels"], dtype=np.int64) if state["labels"] is not None else None

    def save_state():
        state["labels"] = label_hist.tolist() if label_hist is not None else None
        cell_dir.mkdir(parents=True, exist_ok=True)
        state_path.write_text(json.dumps(state, indent=1))

    while trainer.step < cfg.train.steps:
        if deadline is not None and time.time() > deadline:
            save_state()
            raise BudgetExhausted(f"{cell_dir.name} stopped at step {trainer.step}")
        stop = min(cfg.train.steps, (trainer.step // sched.curve_every + 1) * sched.curve_every)
        t0 = time.perf_counter()
        trainer.train(progress=progress, stop_at=stop)
        state["wall_s"] += time.perf_counter() - t0
        if trainer.dg.label_counts is not None:  # this chunk's training cameras per pseudo-domain
            h = trainer.dg.label_counts.cpu().numpy().astype(np.int64)
            trainer.dg.label_counts = None
            label_hist = h if label_hist is None else label_hist + h
        if stop < cfg.train.steps:  # the last point is the final evaluation below
            rep = trainer.evaluate(tgt, save_predictions=False, max_samples=sched.curve_samples)
            state["curve"].append({"step": trainer.step, "target_nds_star": rep["NDS_star"], "target_map": rep["mAP"],
                                   "samples": rep["num_samples"]})
        save_state()
    reports = {dom: trainer.evaluate(dom) for dom in ([src, tgt] if src != tgt else [src])}
    state["curve"].append({"step": trainer.step, "target_nds_star": reports[tgt]["NDS_star"],
                           "target_map": reports[tgt]["mAP"], "samples": reports[tgt]["num_samples"]})
    save_state()
    device, commit = str(trainer.device), _commit()
    rows = [_row(pair, method, seed, "source" if dom == src else "target", rep, trainer.step, state["wall_s"], device,
                 commit) for dom, rep in reports.items()]
    if src == tgt:  # not a cross-rig pair; kept for completeness
        rows.append({**rows[0], "domain": "target"})
    for r in rows:
        r["model_from"] = donor.name if donor is not None else None
    cell = {"rows": rows, "model_from": donor.name if donor is not None else None, "curve": state["curve"],
            "pseudo_domain_histogram": state["labels"],
            "difl_thresholds": list(trainer.dg.difl_thresholds), "config": to_dict(cfg)}
    done.write_text(json.dumps(cell, indent=1, default=float))
    return rows


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def write_table(out_root: Path, rows: list[dict], scale: str) -> None:
    """``table1.json`` / ``table1.md`` (source-only, DG-BEV, Oracle) and, when ablation cells ran,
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


def _write(out_root: Path, stem: str, rows: list[dict], title: str) -> None:
    (out_root / f"{stem}.json").write_text(json.dumps({"rows": rows}, indent=1, default=float))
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
    lines += ["", "Target NDS* relative to Oracle (same pair and seed):", ""]
    for pair in sorted({r["pair"] for r in rows}):
        for seed in sorted({r["seed"] for r in rows if r["pair"] == pair}):
            tgt = {r["method"]: r["nds_star"] for r in rows if r["pair"] == pair and r["seed"] == seed
                   and r["domain"] == "target"}
            if tgt.get("oracle"):
                rel = ", ".join(f"{m} {tgt[m] / tgt['oracle']:.2f}" for m in ALL_METHODS if m in tgt)
                lines.append(f"* {pair}, seed {seed}: {rel}")
    lines += ["", "Depth abs-rel on the target by distance band (expected depth at LiDAR cells):", "",
              "| pair | method | seed | " + " | ".join(_bands(rows)) + " |",
              "|---|---|---|" + "---|" * len(_bands(rows))]
    for r in rows:
        if r["domain"] != "target" or not r.get("depth_abs_rel"):
            continue
        d = r["depth_abs_rel"]
        lines.append(f"| {r['pair']} | {r['method']} | {r['seed']} | " +
                     " | ".join(_fmt(d[b]["abs_rel"]) if b in d else "-" for b in _bands(rows)) + " |")
    lines += ["", "Orientation on the target (true positives at 2 m; `dgbev_warp.eval.heading`): the fraction with "
              "front and back swapped, and the axis error in radians:", "",
              "| pair | method | seed | TPs | heading swapped | axis error |", "|---|---|---|---|---|---|"]
    for r in rows:
        h = r.get("heading")
        if r["domain"] == "target" and h:
            lines.append(f"| {r['pair']} | {r['method']} | {r['seed']} | {h['tp']} | {_fmt(h['flip_rate'])} | "
                         f"{_fmt(h['axis_err'])} |")
    (out_root / f"{stem}.md").write_text("\n".join(lines) + "\n")


def _bands(rows) -> list[str]:
    for r in rows:
        if r.get("depth_abs_rel"):
            return list(r["depth_abs_rel"])
    return []


def plot_curves(out_root: Path, cells: list[tuple[str, str, int]]) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = sorted({c[0] for c in cells})
    if not pairs:
        return None
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 3.6), squeeze=False)
    colors = {"oracle": "tab:green", "source_only": "tab:red", "dgbev": "tab:blue", "idd": "tab:orange",
              "idd_dpa": "tab:purple", "dgbev_closed_form": "tab:cyan"}
    for ax, pair in zip(axes[0], pairs):
        for p, method, seed in cells:
            f = out_root / f"{p}-{method}-s{seed}" / "cell_state.json"
            if p != pair or not f.is_file():
                continue
            curve = json.loads(f.read_text())["curve"]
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


def run_table(scale: str, pairs: list[str], seeds: list[int], methods: list[str], out_root: Path,
              budget_s: float | None = None, progress: bool = False, log=print) -> int:
    out_root.mkdir(parents=True, exist_ok=True)
    deadline = time.time() + budget_s if budget_s else None
    cells = [(p, m, s) for p in pairs for s in seeds for m in methods]
    for p, m, s in cells:  # every argument checked before anything trains
        scale_config(p, m, s, scale)
    rows: list[dict] = []
    finished = True
    for p, m, s in cells:
        log(f"table1: {p} / {m} / seed {s}")
        try:
            rows += run_cell(p, m, s, scale, out_root, deadline, progress, log)
        except BudgetExhausted as exc:
            log(f"table1: time budget used up ({exc}); the same command continues from here")
            finished = False
            break
    write_table(out_root, rows, scale)
    plot_curves(out_root, cells)
    log((out_root / "table1.md").read_text())
    return 0 if finished else 4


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
        return run_table(args.scale, pairs, seeds, methods, out, args.budget_s, progress=not args.no_progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
