"""Throughput of the synthetic-world generator: ``python -m dgbev_warp.data.synth.bench_render --rig nuscenes
--scale 0.5 --device cuda --samples 20``. Reports samples/s of the whole :func:`generate_samples` loop (scene build,
posing + refit, all cameras in one launch, LiDAR sweep, device -> host copies, boxes), plus the render-only time
per sample measured with :func:`dgbev_warp.bench.timing.measure`.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from dgbev_warp.bench.timing import measure

from .camera_render import render_cameras
from .device_scene import DeviceScene, as_torch_device
from .generate import generate_samples
from dgbev_warp.rigs import get_rig
from .world import build_scene


def bench(rig: str = "nuscenes", scale: float = 0.5, device="cpu", samples: int = 8, samples_per_scene: int = 4, iters: int = 5) -> dict:
    dev = as_torch_device(device)
    if not isinstance(samples, int) or samples < 1:
        raise ValueError(f"bench: samples must be a positive int, got {samples!r}")
    scenes = max(1, -(-samples // samples_per_scene))
    # warm-up (kernel compilation / module load)
    for _ in generate_samples(rig, scenes=1, samples_per_scene=1, scale=scale, seed=12345, device=dev):
        pass
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    n = 0
    for _ in generate_samples(rig, scenes=scenes, samples_per_scene=samples_per_scene, scale=scale, seed=1, device=dev):
        n += 1
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    dt = time.perf_counter() - t0
    r = get_rig(rig).scaled(scale)
    ds = DeviceScene(build_scene(1, 0), dev).set_time(0.0)
    E = ds.scene.ego2global(0.0)
    args = ([c.intrinsics for c in r.cameras], [E @ c.sensor2ego for c in r.cameras], [c.width for c in r.cameras], [c.height for c in r.cameras])
    m = measure(lambda: render_cameras(ds, *args), dev, warmup=1, iters=iters)
    pixels = int(sum(c.width * c.height for c in r.cameras))
    return {"rig": rig, "scale": scale, "device": str(dev), "samples": n, "samples_per_s": n / dt, "render_only_ms": m["median_us"] / 1e3,
            "pixels_per_sample": pixels, "mrays_per_s_render": pixels / m["median_us"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="nuscenes")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--samples-per-scene", type=int, default=4)
    a = ap.parse_args(argv)
    print(json.dumps(bench(a.rig, a.scale, a.device, a.samples, a.samples_per_scene), indent=1))


if __name__ == "__main__":
    main()
