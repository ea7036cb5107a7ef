"""``python -m dgbev_warp.bench [--device cpu|cuda] [--quick] [--only pool,frustum,warp] [--json PATH]``.

Runs each benchmark module's ``run(device, quick) -> list[dict]`` (modules ``dgbev_warp.bench.bench_<name>``),
prints one table and writes JSON (``--json``, default ``runs/bench/bench_<device>[_quick].json``) with the rows and the environment (device name, versions, git commit,
command line). A module that does not exist yet is skipped with a printed note. An entry with a ``skipped`` key (the
reason rows were not measured, e.g. a baseline that needs CUDA) goes to the JSON's ``skipped`` list and is printed
after the table instead of as a row.
"""
from __future__ import annotations

import argparse
import importlib
import json
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from dgbev_warp.bench.timing import device_name

MODULES = ("pool", "frustum", "warp")  # dgbev_warp.bench.bench_<name>
# ``speedup`` is always "baseline median / this median" against the row named in ``baseline`` (each op has its own:
# the torch reference for pooling and frustum, grid_sample for the warp); the ``vs_*`` columns are "this median /
# that one's" (below 1: this row is faster)
COLUMNS = ("op", "impl", "B", "pass", "dtype", "mode", "median_us", "p10_us", "p90_us", "floor_us", "peak_extra_mb",
           "speedup", "baseline", "vs_plan", "vs_bevpoolv2", "vs_cv2", "vs_cv2_interleaved", "hom")


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _fmt(v, column: str = "") -> str:
    """A cell: times (``*_us``) with one decimal (µs to 0.1), other floats with 3 significant digits."""
    if v is None:
        return "-"
    if isinstance(v, float):
        if column.endswith("_us"):
            return f"{v:.1f}"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def split_skipped(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """``(measured rows, skipped entries)``."""
    return [r for r in rows if "skipped" not in r], [r for r in rows if "skipped" in r]


def print_table(rows: list[dict]) -> None:
    rows, skipped = split_skipped(rows)
    cells = [[_fmt(r.get(c), c) for c in COLUMNS] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(COLUMNS)]
    print(" | ".join(c.ljust(w) for c, w in zip(COLUMNS, widths)))
    print("-+-".join("-" * w for w in widths))
    for x in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(x, widths)))
    for r in skipped:
        where = " ".join(f"{k}={v}" for k, v in r.items() if k != "skipped")
        print(f"skipped: {where}: {r['skipped']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench", description=__doc__.split("\n\n")[1])
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true", help="fewer iterations and B=1 only")
    ap.add_argument("--only", default=",".join(MODULES), help=f"comma-separated subset of {','.join(MODULES)}")
    ap.add_argument("--json", type=Path, default=None,
                    help="write rows + environment here (default: runs/bench/bench_<device>[_quick].json)")
    args = ap.parse_args(argv)
    if args.json is None:
        args.json = Path("runs") / "bench" / f"bench_{args.device}{'_quick' if args.quick else ''}.json"
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        ap.error(f"--only: unknown benchmark(s) {unknown}; choose from {list(MODULES)}")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device available")
    device = torch.device(args.device)
    rows: list[dict] = []
    for name in names:
        modname = f"dgbev_warp.bench.bench_{name}"
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name != modname:
                raise
            print(f"note: {modname} does not exist yet; skipped")
            continue
        print(f"running {modname} on {device} ({'quick' if args.quick else 'full'}) ...", flush=True)
        rows.extend(mod.run(device, args.quick))
        write_json(args, device, rows)  # after every module: a run cut short still leaves what it measured
    print_table(rows)
    return 0


def write_json(args, device: torch.device, rows: list[dict]) -> None:
    if args.json is not None:
        import warp as wp

        meta = {
            "device": device_name(device),
            "device_type": device.type,
            "torch": torch.__version__,
            "warp": wp.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "git_commit": git_commit(),
            "command": " ".join([Path(sys.executable).name, "-m", "dgbev_warp.bench", *args.argv]),
            "quick": args.quick,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        measured, skipped = split_skipped(rows)
        args.json.write_text(json.dumps({"meta": meta, "rows": measured, "skipped": skipped}, indent=2))
        print(f"wrote {args.json}", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
