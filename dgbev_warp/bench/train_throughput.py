"""End-to-end training throughput: the detector on the Warp ops vs the same model on the pure-torch reference ops
(``model.ops_backend``: frustum, pooling and the batch builder's image warp).

    python -m dgbev_warp.bench.train_throughput --cfg lyft2nus --device cuda --steps 30 --warmup 5 [--windows 3]
        [--set k=v ...]

Both backends train the same preset on the same (synthetic or given) data in one process, one after the other, from
the same seed; each reports samples/s of the median of ``--windows`` windows of ``--steps`` timed steps (and the
windows' range) after ``--warmup`` untimed ones (the whole step:
batch building with the image warp and depth targets, forward, loss, backward, optimizer), after every training
item has been read and decoded into the dataset's cache (the steady state after a run's first epoch). Prints a table and writes
JSON with the device and versions.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from dgbev_warp.bench.timing import device_name, sync_sites


def profile_table(trainer, steps: int) -> str:
    """torch.profiler over ``steps`` training steps: the top ops by device time (CUDA) and by host time."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if trainer.device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for _ in range(steps):
            trainer.train_step()
        if trainer.device.type == "cuda":
            torch.cuda.synchronize(trainer.device)
    ka = prof.key_averages()
    parts = [f"{steps} steps, backend {trainer.cfg.model.ops_backend}"]
    if trainer.device.type == "cuda":
        parts.append(ka.table(sort_by="cuda_time_total", row_limit=30, max_name_column_width=60))
    parts.append(ka.table(sort_by="cpu_time_total", row_limit=30, max_name_column_width=60))
    parts.append(phase_table(ka, steps))
    return "\n".join(parts)


def phase_table(key_averages, steps: int) -> str:
    """The training step's phases (the ``step/`` and ``detector/`` ranges of ``Trainer.train_step`` and
    ``Detector.forward``), one row each: host time per step, the device time of the kernels the range queued, and on
    CUDA the range's span on the GPU's timeline (the profiler's second event of the same name: from the first of its
    kernels to the end of the last, gaps included)."""
    host: dict[str, list] = {}
    for e in key_averages:
        if e.key.startswith(("step/", "detector/")):
            host.setdefault(e.key, []).append(e)
    lines = [f"phases per step (ms; {steps} steps): host, kernels, GPU span"]
    for key in sorted(host):
        events = host[key]
        dev = lambda e: getattr(e, "device_time_total", getattr(e, "cuda_time_total", 0.0))  # noqa: E731
        cpu_side = [e for e in events if e.cpu_time_total > 0] or events[:1]
        gpu_side = [e for e in events if e.cpu_time_total == 0 and dev(e) > 0]
        host_ms = sum(e.cpu_time_total for e in cpu_side) / steps / 1e3
        kernels_ms = sum(dev(e) for e in cpu_side) / steps / 1e3
        span = f"{sum(dev(e) for e in gpu_side) / steps / 1e3:8.2f}" if gpu_side else f"{'-':>8}"
        lines.append(f"  {key:<28} {host_ms:8.2f} {kernels_ms:8.2f} {span}")
    return "\n".join(lines)


def sync_census(trainer, steps: int = 2) -> dict[str, float]:
    """The host syncs per training step on CUDA by source line (:func:`~dgbev_warp.bench.timing.sync_sites`), over
    ``steps`` steps; empty on the CPU."""
    return sync_sites(trainer.train_step, trainer.device, steps)


def measure(cfg, out_dir: Path, steps: int, warmup: int, profile_to: Path | None = None, windows: int = 1) -> dict:
    from ..training.trainer import Trainer

    trainer = Trainer(cfg, out_dir, log=lambda *a, **k: None, progress=False)
    # steady state: every item read and decoded once (the dataset caches them, as after a run's first epoch); without
    # this the timed steps mostly measure JPEG decoding and table/LiDAR reading of samples seen for the first time
    t_cache = time.perf_counter()
    ds = trainer.train_data.dataset
    for i in range(len(ds)):
        ds[i]
    t_cache = time.perf_counter() - t_cache
    for _ in range(warmup):
        trainer.train_step()
    if trainer.device.type == "cuda":
        torch.cuda.synchronize(trainer.device)
        torch.cuda.reset_peak_memory_stats(trainer.device)
    window_s = []
    for _ in range(windows):  # each window: steps back to back, then a sync
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        if trainer.device.type == "cuda":
            torch.cuda.synchronize(trainer.device)
        window_s.append(time.perf_counter() - t0)
    dt = statistics.median(window_s)
    peak = torch.cuda.max_memory_allocated(trainer.device) / 2**30 if trainer.device.type == "cuda" else None
    syncs = sync_census(trainer)
    if profile_to is not None:
        with profile_to.open("a") as f:
            f.write(profile_table(trainer, 5) + "\n\n")
            f.write(f"host syncs per step, backend {cfg.model.ops_backend}: {sum(syncs.values()):g}\n"
                    + "".join(f"  {n:g}  {site}\n" for site, n in syncs.items()) + "\n")
    from ..model.view_transform import plan_kind

    return {"backend": cfg.model.ops_backend, "pool_plan": plan_kind(cfg.model.ops_backend, torch.device(trainer.device)),
            "steps": steps, "batch_size": cfg.train.batch_size,
            "seconds": dt, "samples_per_s": steps * cfg.train.batch_size / dt, "peak_gib": peak,
            "windows_samples_per_s": [steps * cfg.train.batch_size / w for w in window_s],
            "cache_fill_s": t_cache, "dataset_samples": len(ds),
            "host_syncs_per_step": sum(syncs.values()) if syncs else None}


def main(argv=None) -> int:
    from ..config import apply_override, get_preset

    p = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.train_throughput", description=__doc__.split("\n")[0])
    p.add_argument("--cfg", default="lyft2nus")
    p.add_argument("--device", default="auto")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--windows", type=int, default=3, help="timed windows of --steps steps; the median is reported")
    p.add_argument("--out", default="runs/train_throughput")
    p.add_argument("--json")
    p.add_argument("--profile", help="after timing, profile 5 steps of each backend; tables appended to this file")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args(argv)
    for name in ("steps", "windows"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        p.error(f"--warmup must be >= 0, got {args.warmup}")
    rows = []
    for backend in ("warp", "torch"):
        cfg = get_preset(args.cfg)
        cfg.train.device = args.device
        for o in args.overrides:
            apply_override(cfg, o)
        cfg.model.ops_backend = backend
        prof = Path(args.profile) if args.profile else None
        rows.append(measure(cfg.validate(), Path(args.out) / backend, args.steps, args.warmup, prof, args.windows))
        per = rows[-1]["windows_samples_per_s"]
        print(f"{backend:>5}: {rows[-1]['samples_per_s']:.2f} samples/s "
              f"(median of {len(per)} windows, {min(per):.2f}–{max(per):.2f}; "
              f"{rows[-1]['steps']} steps x {rows[-1]['batch_size']} in {rows[-1]['seconds']:.1f} s"
              + (f"; {rows[-1]['host_syncs_per_step']:g} host syncs a step" if rows[-1]["host_syncs_per_step"] is not None
                 else "") + ")", flush=True)
    speedup = rows[0]["samples_per_s"] / rows[1]["samples_per_s"]
    lo = min(rows[0]["windows_samples_per_s"]) / max(rows[1]["windows_samples_per_s"])
    hi = max(rows[0]["windows_samples_per_s"]) / min(rows[1]["windows_samples_per_s"])
    dev = device_name(torch.device("cuda" if torch.cuda.is_available() and args.device != "cpu" else "cpu"))
    print(f"warp / torch-reference end-to-end training speed-up: {speedup:.2f}x on {dev} (windows: {lo:.2f}–{hi:.2f}x)")
    if args.json:
        import warp

        Path(args.json).write_text(json.dumps({"rows": rows, "speedup": speedup, "speedup_range": [lo, hi],
                                               "device": dev,
                                               "torch": torch.__version__, "warp": warp.__version__,
                                               "command": " ".join(sys.argv)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
