"""The five camera names of the Waymo format (its camera enum): a rig written as a Waymo set names its cameras so."""
from __future__ import annotations

CAMERA_NAMES = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}


def camera_enum(name: str) -> int:
    """Waymo camera enum for ``FRONT`` / ``CAM_FRONT`` / ``front`` style names."""
    key = str(name).upper()
    key = key[4:] if key.startswith("CAM_") else key
    for v, n in CAMERA_NAMES.items():
        if n == key:
            return v
    raise ValueError(f"camera name {name!r} has no Waymo camera enum; expected one of {list(CAMERA_NAMES.values())}")
