"""Host part of a DG-BEV training batch (``Trainer._host_batch``: items, augmentation draws, DPA's homography fits,
boxes), in ms a step.

    python -m dgbev_warp.bench.host_batch [--steps 30] [--set key=value ...]

The ``cpu_smoke`` preset (DG-BEV) with ``train.batch_size=8`` on its synthetic data (rendered or reused under
``data_cache/synth``); every item is read once first (the dataset caches it, as after a run's first epoch), then
``--steps`` host batches are timed one by one. Prints the median and minimum and how often each of DPA's branches
was taken. To compare two commits, run it from a ``git worktree`` of each (``python -m`` imports the package of the
current directory).
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path


def main(argv=None) -> int:
    from dgbev_warp.config import apply_method, apply_override, get_preset
    from dgbev_warp.training.trainer import Trainer

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.bench.host_batch", description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args(argv)
    cfg = apply_method(get_preset("cpu_smoke"), "dgbev")
    for kv in ["train.batch_size=8"] + a.overrides:
        apply_override(cfg, kv)
    trainer = Trainer(cfg, Path("runs/host_batch"), log=lambda *x, **k: None, progress=False)
    ds = trainer.train_data.dataset
    for i in range(len(ds)):
        ds[i]
    times = []
    for step in range(a.steps):
        t0 = time.perf_counter()
        trainer._host_batch(step)
        times.append(time.perf_counter() - t0)
    import dgbev_warp

    print(f"{Path(dgbev_warp.__file__).parent}: host batch of {cfg.train.batch_size} ({cfg.method}), ms a step: "
          f"median {statistics.median(times) * 1e3:.1f}, min {min(times) * 1e3:.1f}; "
          f"DPA {trainer.builder.dg.dpa.stats.as_dict()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
