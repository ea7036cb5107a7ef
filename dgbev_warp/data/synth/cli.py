"""Command line / trainer entry point: render synthetic train+val splits in the rig's own dataset format.

``python -m dgbev_warp.data.synth --rig nuscenes|lyft|waymo|RIG_FILE --out DIR --scenes S [--val-scenes V]
--samples-per-scene K --scale 0.5 [--format nuscenes|lyft|waymo] [--seed 0] [--device cpu|cuda] [--overwrite]
[--no-progress]``

A rig is a built-in name or a rig file (``docs/rigs.md``). The nuscenes rig writes nuScenes format, lyft -> Lyft,
waymo -> Waymo v2, a rig file the ``format`` it names (nuScenes when it names none); ``--format`` overrides.
``DIR/dgbev_synth_manifest.json`` records the arguments (with the rig's name and camera digest, not the file's path,
and the world version); re-running with the same arguments on a complete dataset does nothing; different arguments
into a non-empty DIR is an error unless ``--overwrite``. Replacing a dataset (``--overwrite``, or an incomplete
earlier run) removes only what the renderer writes (:data:`RENDERED`: the format's table, image and LiDAR folders,
and the manifest); a DIR that holds anything else is refused and left untouched.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
from collections.abc import Mapping
from pathlib import Path

from dgbev_warp.constants import DATASETS as FORMATS

MANIFEST = "dgbev_synth_manifest.json"
MAX_RENDER_SIDE = 4096
MAX_RENDER_PIXELS = MAX_RENDER_SIDE**2  # pixels of one rendered camera image (the renderer's buffers grow with them)
# the top-level entries each format's writer creates in DIR (besides the manifest): all a re-render may delete
RENDERED = {"nuscenes": ("v1.0-trainval", "samples", "maps"),
            "lyft": ("train_data", "train_images", "train_lidar", "maps", "split.json"),
            "waymo": ("training", "validation", "testing")}


def read_manifest(mpath: Path) -> dict | None:
    """The manifest at ``mpath`` (None if there is none); ``ValueError`` naming the file if it is not a JSON object."""
    if not mpath.exists():
        return None
    if not mpath.is_file():
        raise ValueError(f"{mpath} is not a regular file: expected the JSON manifest of a synthetic dataset")
    try:
        old = json.loads(mpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{mpath} is not a valid JSON manifest ({e}); delete it if the folder is a synthetic "
                         "dataset to render again") from None
    if not isinstance(old, dict):
        raise ValueError(f"{mpath} must hold a JSON object (the manifest of a synthetic dataset), got a "
                         f"{type(old).__name__}")
    return old


def _remove_rendered(out: Path, old: dict, mpath: Path) -> None:
    """Delete what the renderer wrote into ``out`` (by the format in the old manifest), nothing else: refuse (before
    deleting anything) if ``out`` holds other entries."""
    fmt = old.get("args", {}).get("format") if isinstance(old.get("args"), dict) else None
    if fmt not in RENDERED:
        raise ValueError(f"{mpath} names no known dataset format (args.format={fmt!r}, expected one of "
                         f"{sorted(RENDERED)}): cannot tell which files in {out} the renderer wrote; refusing to "
                         "delete anything")
    owned = set(RENDERED[fmt]) | {MANIFEST}
    foreign = sorted(p.name for p in out.iterdir() if p.name not in owned)
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ValueError(f"--out {out} holds a {fmt} synthetic dataset to replace but also entries the renderer "
                         f"does not write ({shown}); refusing to delete anything: move them or use another --out")
    for name in RENDERED[fmt]:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    mpath.unlink()


class _SplitByOrder(Mapping):
    """Scene -> split, assigned in order of first appearance: the first ``n_train`` scenes are train, then val."""

    def __init__(self, n_train: int):
        self.n_train, self._d = n_train, {}

    def __contains__(self, scene) -> bool:
        return True

    def __getitem__(self, scene) -> str:
        if scene not in self._d:
            self._d[scene] = "train" if len(self._d) < self.n_train else "val"
        return self._d[scene]

    def __iter__(self):
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)


def prefetch(items, depth: int = 4):
    """Iterate ``items`` in a background thread, ``depth`` ahead: rendering (GPU, and the GIL-free parts of scene
    building) overlaps with JPEG encoding and table writing in the caller. Same items, same order; an exception of
    the producer is re-raised in the caller; stopping early (an exception in the caller) stops the producer."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done, stop = object(), threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((done, None))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            put((done, e))

    t = threading.Thread(target=produce, name="synth-prefetch", daemon=True)
    t.start()
    try:
        while True:
            item, err = q.get()
            if item is done:
                if err is not None:
                    raise err
                return
            yield item
    finally:
        stop.set()
        t.join(timeout=10)


def _progress(items, total: int, desc: str, enabled: bool = True):
    from tqdm import tqdm

    return tqdm(items, total=total, desc=desc, unit="sample", disable=not enabled)


def ensure_synthetic_dataset(rig: str, out, scenes: int, val_scenes: int, samples_per_scene: int, scale: float,
                             seed: int = 0, device: str = "cpu", overwrite: bool = False, generator=None,
                             progress: bool = True, format: str | None = None) -> Path:
    """Make sure ``out`` holds the synthetic dataset for these arguments; generate it if needed. Returns ``out``.

    ``rig``: a built-in rig name or a rig file path. ``format``: the dataset format to write (default: the rig's,
    ``Rig.format``). ``progress=False`` turns the rendering progress bar off.

    ``generator`` (default :func:`dgbev_warp.data.synth.generate.generate_samples`) is called as
    ``generator(rig=, scenes=, samples_per_scene=, scale=, seed=, device=)`` and yields ``(Sample, images)``.
    """
    from dgbev_warp.rigs import get_rig, rig_digest

    rig_spec = get_rig(rig)  # a ValueError names an unknown rig, or the file / camera / field of a bad rig file
    if isinstance(scale, (int, float)) and not isinstance(scale, bool) and 0 < scale < float("inf"):
        for c in rig_spec.cameras:  # what the renderer allocates grows with the rendered pixels
            w, h = max(1, round(c.width * scale)), max(1, round(c.height * scale))
            if w * h > MAX_RENDER_PIXELS:
                raise ValueError(f"rig {rig_spec.name}, camera {c.name!r}: {c.width}x{c.height} at scale {scale:g} "
                                 f"renders {w}x{h} = {w * h} pixels; at most {MAX_RENDER_PIXELS} ({MAX_RENDER_SIDE}^2) "
                                 f"pixels per camera image: use a smaller scale (data.synth_scale / --scale)")
    fmt = rig_spec.format if format is None else format
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "waymo" and rig_spec.format != "waymo":
        from dgbev_warp.rigs.waymo_names import camera_enum
        from dgbev_warp.rigs.file import check_waymo_names

        for c in rig_spec.cameras:
            camera_enum(c.name)  # the Waymo format knows five camera names only
        check_waymo_names([c.name for c in rig_spec.cameras], camera_enum, rig)  # each its own Waymo camera
    for name, v in (("scenes", scenes), ("samples_per_scene", samples_per_scene)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    if not isinstance(val_scenes, int) or val_scenes < 0:
        raise ValueError(f"val_scenes must be an int >= 0, got {val_scenes!r}")
    if not (isinstance(scale, (int, float)) and scale > 0):
        raise ValueError(f"scale must be > 0, got {scale!r}")
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    out = Path(out)
    from dgbev_warp.data.synth.world import WORLD_VERSION

    args = {"rig": rig_spec.name, "format": fmt, "scenes": scenes, "val_scenes": val_scenes,
            "samples_per_scene": samples_per_scene, "scale": float(scale), "seed": int(seed),
            "rig_digest": rig_digest(rig_spec), "world": WORLD_VERSION}  # other cameras or world: not reused
    mpath = out / MANIFEST
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is not a directory (a file of that name exists)")
    if out.exists() and any(out.iterdir()):
        old = read_manifest(mpath)
        if old is not None and old.get("args") == args and old.get("complete") is True:
            print(f"synthetic dataset in {out} already matches {args}; reusing it")
            return out
        if old is None:
            raise ValueError(f"--out {out} is not empty and holds no {MANIFEST}: refusing to write into it")
        if not overwrite and old.get("complete") is True:
            raise ValueError(f"--out {out} holds a synthetic dataset made with {old.get('args')}, not {args}; "
                             f"use another directory or --overwrite")
        _remove_rendered(out, old, mpath)  # different arguments with overwrite, or an incomplete earlier run
    for parent in out.parents:  # mkdir would fail with a bare errno if a parent is a file
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--out {out}: {parent} is a file, not a directory")
            break
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"args": args, "device": str(device), "complete": False}
    mpath.write_text(json.dumps(manifest, indent=1))

    from dgbev_warp.data.formats import get_writer

    if generator is None:
        from dgbev_warp.data.synth.generate import generate_samples as generator
    rig_obj = rig_spec.scaled(scale)
    total = scenes + val_scenes
    stream = generator(rig=rig, scenes=total, samples_per_scene=samples_per_scene, scale=scale, seed=seed,
                       device=device)
    splits = _SplitByOrder(scenes)
    samples = _progress(prefetch(stream), total * samples_per_scene, f"{rig_spec.name} synth", progress)
    get_writer(fmt)(out, samples, splits, rig_obj)
    manifest.update(complete=True, splits={k: [s for s, v in splits.items() if v == k] for k in ("train", "val")})
    mpath.write_text(json.dumps(manifest, indent=1))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dgbev_warp.data.synth", description=__doc__.splitlines()[0])
    p.add_argument("--rig", required=True, metavar="RIG",
                   help="a built-in rig (nuscenes, lyft, waymo) or a rig file (.yaml / .json; docs/rigs.md)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="dataset format to write (default: the rig's; nuScenes for a rig file that names none)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--scenes", required=True, type=int, help="train scenes")
    p.add_argument("--val-scenes", type=int, default=None,
                   help="validation scenes (default: ceil(scenes / 8), the benchmark's 4,000 : 500 split)")
    p.add_argument("--samples-per-scene", required=True, type=int)
    p.add_argument("--scale", type=float, default=0.5, help="image scale relative to the rig's native resolution")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    if a.val_scenes is None:
        a.val_scenes = max(1, math.ceil(a.scenes / 8))
    try:
        ensure_synthetic_dataset(a.rig, a.out, a.scenes, a.val_scenes, a.samples_per_scene, a.scale, a.seed,
                                 a.device, overwrite=a.overwrite, progress=not a.no_progress, format=a.format)
    except (ValueError, OSError) as e:  # OSError: a read-only or full disk, named by its file
        raise SystemExit(f"error: {e}")
    return 0
