"""Constants every layer shares, torch-free (importing this module imports nothing).

* :data:`RIGS`: the built-in rigs, which are also the three dataset formats a set is read or written in.
* :data:`REFERENCE_WIDTH`: the paper's network input width; focal lengths, the IDD reference focal and the DIFL
  thresholds are in pixels of this width (a camera of width ``W`` and focal ``fx`` has ``f704 = fx · 704 / W``).
* :data:`DEFAULT_F_REF`: IDD's reference focal length in those pixels (``docs/method.md``, "IDD: c and f_ref").
"""
from __future__ import annotations

RIGS: tuple[str, ...] = ("nuscenes", "lyft", "waymo")
DATASETS = RIGS  # the dataset formats: one per built-in rig
REFERENCE_WIDTH = 704
DEFAULT_F_REF = 400.0
