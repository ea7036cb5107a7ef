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

The matrix is :mod:`.table1_matrix`, a cell's run :mod:`.table1_runner`, the table files :mod:`.table1_report`;
this module runs a table (or a share of its cells) from the command line.

Several processes can share one ``--out``, each with a disjoint share of the cells (``python -m
dgbev_warp.training.table1 --cells ... --share I/N``, :func:`worker_shares`: the cells of one model stay in one
share), after ``--prepare`` rendered the synthetic sets they read (one process renders a set, the others would
collide on it); ``--collect`` then writes the table.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .run_folder import RunFolderError
# the experiment matrix, the cell runner and the table files, each in its module; named here as this module's API
from .table1_matrix import (ABLATION_METHODS, ALL_METHODS, CELL_MAY_DIFFER, FLIP_METHODS, PAIRS,  # noqa: F401
                            SCALES, TABLE_METHODS, TRAIN_SPLIT_SAMPLES, Schedule, _commit, check_device, experiment,
                            normalised_config, scale_config, training_key)
from .table1_report import collect_table, plot_curves, seed_spread, spread_lines, write_table  # noqa: F401
from .table1_runner import BudgetExhausted, _check_cell, _check_state, _is_num, run_cell  # noqa: F401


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
