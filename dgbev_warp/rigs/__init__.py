"""Camera rigs: the :class:`Rig` type and its training settings, rig files, the built-in rigs and the rig report.

A rig (cameras, LiDAR, dataset format and training settings) is what distinguishes one domain from another. A run
names its rigs in ``data.source`` / ``data.target`` (a built-in name or a rig file path); :func:`get_rig` resolves a
name once into a :class:`Rig`, which the data setup, batch builder, DG hooks, evaluation and inference receive.

Modules: :mod:`.rig` (the types and camera geometry), :mod:`.settings` (a rig's training settings and their
defaults), :mod:`.file` (the rig-file schema, loader and writer), :mod:`.registry` (resolving a name or path;
digests), :mod:`.report` (``python -m dgbev_warp.rigs show RIG``). ``docs/rigs.md`` documents the schema.
"""
from ..constants import RIGS
from .registry import EXAMPLES_DIR, RIG_FILE_SUFFIXES, RIG_FILES_DIR, builtin_rig_file, get_rig, is_rig_file, \
    rig_digest, rig_label
from .rig import CameraSpec, LidarSpec, Rig, camera_rotation, K_of, pose, quat_to_rot, scale_intrinsics
from .settings import RigSettings, multiplicative_resize, resolve_settings

__all__ = ["RIGS", "EXAMPLES_DIR", "RIG_FILE_SUFFIXES", "RIG_FILES_DIR", "builtin_rig_file", "get_rig", "is_rig_file",
           "rig_digest", "rig_label", "CameraSpec", "LidarSpec", "Rig", "camera_rotation", "K_of", "pose",
           "quat_to_rot", "scale_intrinsics", "RigSettings", "multiplicative_resize", "resolve_settings"]
