"""nuScenes reader (real nuScenes or the synthetic nuScenes-format data), built on nuscenes-devkit.

Convention: see :mod:`dgbev_warp.data.formats.devkit_reader`. Splits are the devkit's
(``nuscenes.utils.splits.create_splits_scenes()``): ``train``/``val``/``test`` for v1.0-trainval/test,
``mini_train``/``mini_val`` for v1.0-mini (``train``/``val`` are accepted there and mean the mini splits); ``all``
selects every scene of the version.
"""
from __future__ import annotations

from pathlib import Path

from .classes import get_class_map
from .devkit_reader import SchemaReader, open_devkit_db
from .devkit_tables import TABLES


def find_nuscenes_version(root: Path, split: str) -> str:
    versions = sorted(p.parent.name for p in Path(root).glob("v1.0-*/sample.json"))
    if not versions:
        raise ValueError(f"nuScenes root {root}: no v1.0-*/sample.json found")
    if len(versions) == 1:
        return versions[0]
    pref = "v1.0-mini" if split.startswith("mini") else "v1.0-test" if split == "test" else "v1.0-trainval"
    if pref not in versions:
        raise ValueError(f"nuScenes root {root} has versions {versions}; pass version= for split {split!r}")
    return pref


class NuScenesReader(SchemaReader):
    dataset = "nuscenes"

    def __init__(self, root, split: str = "train", version: str | None = None, classes="vehicle",
                 verbose: bool = False):
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils.data_classes import LidarPointCloud
        from nuscenes.utils.splits import create_splits_scenes

        root = Path(root)
        version = version or find_nuscenes_version(root, split)
        for name in TABLES:
            path = root / version / f"{name}.json"
            if not path.is_file():
                raise FileNotFoundError(f"nuScenes root {root}: table file {path} is missing")
        splits = create_splits_scenes()
        key = split
        if version.endswith("mini") and split in ("train", "val"):
            key = f"mini_{split}"
        if key != "all" and key not in splits:
            raise ValueError(f"split={split!r} is not a nuScenes split; expected one of {sorted(splits) + ['all']}")
        db = open_devkit_db(lambda: NuScenes(version=version, dataroot=str(root), verbose=verbose), root / version,
                            f"nuScenes root {root}")
        names = [s["name"] for s in db.scene] if key == "all" else splits[key]
        self.version = version
        self.split = split
        super().__init__(db, root, names, get_class_map(classes, "nuscenes"), LidarPointCloud,
                         table_dir=root / version)
