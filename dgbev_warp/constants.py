"""Constants every layer shares, torch-free (importing this module imports nothing).

* :data:`RIGS`: the built-in rigs, which are also the three dataset formats a set is read or written in.
* :data:`REFERENCE_WIDTH`: the paper's network input width; focal lengths, the IDD reference focal and the DIFL
  thresholds are in pixels of this width (a camera of width ``W`` and focal ``fx`` has ``f704 = fx · 704 / W``).
* :data:`DEFAULT_F_REF`: IDD's reference focal length in those pixels (``docs/method.md``, "IDD: c and f_ref").
* the choices of the model's and DG-BEV's string settings, declared once: the config's annotations
  (``typing.Literal`` of these tuples) and the modules that take the settings both read them here.
"""
from __future__ import annotations

RIGS: tuple[str, ...] = ("nuscenes", "lyft", "waymo")
DATASETS = RIGS  # the dataset formats: one per built-in rig
REFERENCE_WIDTH = 704
DEFAULT_F_REF = 400.0

METHODS = ("source_only", "oracle", "dgbev", "camconvs")  # ExperimentConfig.method
BACKBONES = ("resnet18", "resnet50")
OPS_BACKENDS = ("warp", "torch")  # the Warp ops, or their pure-torch references
HEADING_FRAMES = ("ray", "ego")  # the head's yaw code: relative to the ego->box ray, or as is (docs/method.md)
DPA_MODES = ("points", "closed_form")  # the paper's homography fit on box points, or the exact rotation homography
DIFL_LOSSES = ("ordinal", "ce", "focal")
DIFL_SCHEDULES = ("constant", "ganin")  # the gradient-reversal lambda: constant, or Ganin's ramp
