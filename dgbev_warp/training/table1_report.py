"""The Table 1 files from finished cells: ``table1.json`` (one row per pair, method, seed and domain),
``table1.md`` (with the seed spread and the depth error by band) and ``table1_curves.png``."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .table1_matrix import (ABLATION_METHODS, ALL_METHODS, FLIP_METHODS, PAIRS, SCALES, TABLE_METHODS,
                            TRAIN_SPLIT_SAMPLES)
from .table1_runner import _check_state, _read_json, check_curve, run_cell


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


def cell_curve(out_root: Path, cell: tuple[str, str, int]) -> list[dict]:
    """A cell's learning curve (``{step, target_nds_star, ...}`` points): a finished cell's from its ``cell.json``,
    an unfinished one's from ``cell_state.json``; ``[]`` for a cell with neither."""
    folder = Path(out_root) / f"{cell[0]}-{cell[1]}-s{cell[2]}"
    done, state = folder / "cell.json", folder / "cell_state.json"
    if done.is_file():
        curve = _read_json(done, "a finished cell's rows and curve").get("curve", [])
        check_curve(curve, done)
        return curve
    if state.is_file():
        data = _read_json(state, "an unfinished cell's wall time, curve and label histogram")
        _check_state(data, state)
        return data["curve"]
    return []


def plot_curves(out_root: Path, cells: list[tuple[str, str, int]]) -> Path | None:
    """``table1_curves.png``: target NDS* against training steps of the Table 1 cells (:func:`cell_curve`), one
    panel per pair."""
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
            if p != pair:
                continue
            curve = cell_curve(out_root, (p, method, seed))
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
