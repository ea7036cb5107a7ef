"""Lyft Level 5 reader (real Kaggle/Level 5 release or the synthetic Lyft-format data), built on lyft-dataset-sdk.

Splits: Lyft has no official val split. If ``ROOT/split.json`` (``{"train": [...], "val": [...]}`` scene names)
exists it defines ``train``/``val``; without it ``train`` and ``all`` select every scene and ``val`` is an error.

Paths: sample_data filenames are resolved against ROOT; a real release's ``images/...``, ``lidar/...`` names that do
not exist there are looked up in ``<prefix>_images/``, ``<prefix>_lidar/`` (``<prefix>`` from the table folder,
e.g. ``train_data`` -> ``train``). The SDK itself needs ``maps/`` to resolve the map raster (symlink
``train_maps`` to ``maps`` for the Kaggle release).

Convention: see :mod:`dgbev_warp.data.formats.devkit_reader`.
"""
from __future__ import annotations

import json
from pathlib import Path

from .classes import get_class_map
from .devkit_reader import SchemaReader, open_devkit_db
from .devkit_tables import TABLES

OPTIONAL_TABLES = ("instance", "sample_annotation")  # the SDK treats these as optional (test set)


def find_lyft_tables(root: Path) -> Path:
    cands = sorted(p.parent for p in Path(root).glob("*_data/sample.json"))
    if not cands:
        raise ValueError(f"Lyft root {root}: no *_data/sample.json found")
    return cands[0]


class LyftReader(SchemaReader):
    dataset = "lyft"

    @staticmethod
    def _lidar_arg(path: Path):
        return Path(path)

    def __init__(self, root, split: str = "train", json_dir=None, classes="vehicle", verbose: bool = False):
        from lyft_dataset_sdk.lyftdataset import LyftDataset
        from lyft_dataset_sdk.utils.data_classes import LidarPointCloud

        root = Path(root)
        json_dir = Path(json_dir) if json_dir is not None else find_lyft_tables(root)
        for name in TABLES:
            path = json_dir / f"{name}.json"
            if name not in OPTIONAL_TABLES and not path.is_file():
                raise FileNotFoundError(f"Lyft root {root}: table file {path} is missing")
        split_file = root / "split.json"
        if split_file.is_file():
            try:
                split_def = json.loads(split_file.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{split_file} is not valid JSON ({exc})") from None
            if not isinstance(split_def, dict) or not all(isinstance(v, list) for v in split_def.values()):
                raise ValueError(f"{split_file}: expected {{split name: [scene names]}}")
        else:
            split_def = None
        if split != "all" and split_def is not None and split not in split_def:
            raise ValueError(f"split={split!r} is not in {split_file} (it has {sorted(split_def)}) nor 'all'")
        if split not in ("train", "all") and split_def is None:
            raise ValueError(f"Lyft has no official {split!r} split and {split_file} does not exist; use split='train'"
                             f" or 'all', or write {split_file} as {{\"train\": [...], \"val\": [...]}}")
        db = open_devkit_db(lambda: LyftDataset(data_path=str(root), json_path=str(json_dir), verbose=verbose),
                            json_dir, f"Lyft root {root}")
        if split == "all" or split_def is None:
            names = [s["name"] for s in db.scene]
        else:
            names = split_def[split]
        prefix = json_dir.name[: -len("_data")] if json_dir.name.endswith("_data") else ""
        self.split = split

        def resolve(fn: str) -> Path:
            p = root / fn
            if not p.exists() and prefix and "/" in fn:
                alt = root / f"{prefix}_{fn}"
                if alt.exists():
                    return alt
            return p

        super().__init__(db, root, names, get_class_map(classes, "lyft"), LidarPointCloud, resolve=resolve,
                         table_dir=json_dir)
