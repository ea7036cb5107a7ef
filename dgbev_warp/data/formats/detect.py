"""Detect which dataset format a root directory holds.

Looked for: nuScenes ``ROOT/v1.0-*/sample.json``; Lyft ``ROOT/*_data/sample.json``; Waymo v2
``ROOT/<split dir>/camera_image/*.parquet``.
"""
from __future__ import annotations

from pathlib import Path

from dgbev_warp.constants import DATASETS as FORMATS


def detect_format(root) -> str:
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"dataset root {root} is not a directory")
    if any(root.glob("v1.0-*/sample.json")):
        return "nuscenes"
    if any(root.glob("*_data/sample.json")):
        return "lyft"
    if any(root.glob("*/camera_image/*.parquet")):
        return "waymo"
    raise ValueError(f"dataset root {root} is in no known format: looked for nuScenes v1.0-*/sample.json, "
                     f"Lyft *_data/sample.json and Waymo v2 <split>/camera_image/*.parquet")
