"""Host part of a DG-BEV training batch (``Trainer._host_batch``: items, augmentation draws, DPA, boxes), ms a step.

    python scripts/host_batch_time.py [SOURCE_TREE] [--set key=value ...]

The ``cpu_smoke`` preset with ``train.batch_size=8`` (its synthetic data is rendered or reused under
``data_cache/synth``); every item is read once first, then 30 steps are timed one by one and the median and minimum
printed, with DPA's branch counts. ``SOURCE_TREE`` (default: this checkout) is put first on ``sys.path``, so the same
script times another commit's ``dgbev_warp`` (e.g. a ``git worktree`` of it).
"""
import statistics
import sys
import time
from pathlib import Path

args = sys.argv[1:]
tree = args.pop(0) if args and not args[0].startswith("--") else str(Path(__file__).resolve().parents[1])
sys.path.insert(0, tree)

from dgbev_warp.config import apply_method, apply_override, get_preset  # noqa: E402
from dgbev_warp.training.trainer import Trainer  # noqa: E402

cfg = apply_method(get_preset("cpu_smoke"), "dgbev")
if len(args) % 2 or any(flag != "--set" for flag in args[::2]):
    sys.exit("usage: python scripts/host_batch_time.py [SOURCE_TREE] [--set key=value ...]")
for kv in ["train.batch_size=8"] + args[1::2]:
    apply_override(cfg, kv)
trainer = Trainer(cfg, Path("runs/host_batch_time"), log=lambda *a, **k: None)
ds = trainer.train_data.dataset
for i in range(len(ds)):
    ds[i]
times = []
for step in range(30):
    t0 = time.perf_counter()
    trainer._host_batch(step)
    times.append(time.perf_counter() - t0)
print(f"{tree}: host batch of {cfg.train.batch_size} ({cfg.method}), ms a step: median "
      f"{statistics.median(times) * 1e3:.1f}, min {min(times) * 1e3:.1f}; DPA {trainer.builder.dg.dpa.stats.as_dict()}")
